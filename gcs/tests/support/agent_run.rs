//! The decentralised flights of docs/design.md §16 shared by the in-memory lockstep tests
//! (`agent_lockstep.rs`) and the same flights over Zenoh (`agent_zenoh.rs`): the paper's Section
//! VII scenario (Table I, rate mode at 50 Hz around an ideal inner loop) flown by four agents,
//! one exchange per tick, each with its own plan, the operator's station publishing plan
//! changes, agents and the station killed and restarted. Generic over what carries the messages
//! ([`Net`]): lockstep either way (every message of a round is in before anyone steps on), so
//! the two nets fly the same flight.

#![allow(dead_code)]

use gcs::agent::plan::{AgentPlan, FleetMode};
use gcs::agent::station::Station;
use gcs::agent::step::Agent;
use gcs::agent::transport::{Inbound, MemoryBus, MemoryTransport, StateTransport};
use gcs::law::{FormationLaw, Gains, Measurement, VehicleModel};
use gcs::paper::{measure, table_i};
use gcs::plan::FlightPlan;
use nalgebra::{Quaternion, Vector3};
use vehicle_sim::model::{RigidBodyState, VehicleParams};

pub type V3 = Vector3<f64>;

pub const TICK_S: f64 = 0.02;
pub const SUB: usize = 20;
pub const SECONDS: f64 = 60.0;

/// Plant kinematics with the rate imposed: `ṗ = v`, `v̇ = g e3 − (T/m) R(q)ᵀ e3`, `q̇ = ½ q ⊙ ω`.
pub fn step_plant(
    s: &mut RigidBodyState,
    thrust_n: f64,
    rate: &V3,
    params: &VehicleParams,
    dt: f64,
) {
    let f = |s: &RigidBodyState| {
        let thrust_dir = s.attitude() * V3::new(0.0, 0.0, -1.0);
        RigidBodyState {
            p_m: s.v_mps,
            v_mps: V3::new(0.0, 0.0, params.gravity_mps2)
                + thrust_dir * (thrust_n / params.mass_kg),
            q: s.q * Quaternion::new(0.0, rate.x, rate.y, rate.z) * 0.5,
            w_radps: V3::zeros(),
        }
    };
    *s = vehicle_sim::model::rk4_step(s, dt, f);
    s.w_radps = *rate;
}

pub fn formation_law() -> FormationLaw {
    let sc = table_i();
    let p = &sc.vehicles[0];
    let models = vec![
        VehicleModel {
            mass_kg: p.mass_kg,
            inertia_kgm2: p.inertia_kgm2,
            thrust_max_n: f64::INFINITY,
        };
        4
    ];
    FormationLaw::new(sc.graph.clone(), sc.gains, models).unwrap()
}

pub fn blank_meas() -> Vec<Measurement> {
    vec![
        Measurement {
            p_m: V3::zeros(),
            q: gcs::law::Quat::IDENTITY,
            omega_radps: V3::zeros(),
            position_age_s: None,
        };
        4
    ]
}

/// max over pairs of `|p_j − p_k − δ_jk|`, m.
pub fn formation_error_m(p: &[V3]) -> f64 {
    let g = table_i().graph;
    let mut worst: f64 = 0.0;
    for j in 0..4 {
        for k in 0..4 {
            worst = worst.max((p[j] - p[k] - g.delta_jk(j, k)).norm());
        }
    }
    worst
}

pub fn late_and_lossy() -> [Inbound; 4] {
    let degraded = Inbound {
        delay_s: 0.02,
        loss: 0.1,
        seed: 18,
    };
    [
        degraded,
        Inbound::PERFECT,
        Inbound::PERFECT,
        Inbound::PERFECT,
    ]
}

/// Worst truth formation error over 40-60 s, m.
pub fn settled_error_m(track: &[Vec<V3>]) -> f64 {
    let settled = (40.0 / TICK_S) as usize;
    track[settled..]
        .iter()
        .map(|p| formation_error_m(p))
        .fold(0.0, f64::max)
}

/// A plan change the station publishes during a [`Run`].
#[derive(Debug, Clone)]
pub struct Change {
    pub publish_at_s: f64,
    pub switch_at_s: f64,
    pub transition_s: f64,
    pub offsets_m: Vec<V3>,
    /// New gains (`None`: unchanged).
    pub gains: Option<Gains>,
}

/// A lockstep flight with the operator's station, one exchange per tick, each agent flying its
/// own plan: plan changes, an agent killed and restarted, the station killed and restarted.
#[derive(Debug, Clone)]
pub struct Run {
    pub inbound: [Inbound; 4],
    pub seconds: f64,
    pub changes: Vec<Change>,
    /// (vehicle, killed at, restarted at): its agent and messages gone, its plant stopped where
    /// it is (the autopilot's failsafe hold, idealised), then a fresh `Agent`.
    pub kill_agent: Option<(usize, f64, f64)>,
    /// (killed at, restarted at): the station dropped, then a fresh one with its sequence
    /// numbers starting at 100.
    pub kill_station: Option<(f64, f64)>,
}

pub struct Flown<T: StateTransport> {
    pub track: Vec<Vec<V3>>,
    pub agents: Vec<Agent<T>>,
    pub station: Station<T>,
    /// Law time from the station's restart until it showed every vehicle, s.
    pub station_shows_all_after_s: Option<f64>,
    /// Law time of every tick.
    pub times: Vec<f64>,
}

pub const REPUBLISH_S: f64 = 0.2;

pub fn flight_plan() -> FlightPlan {
    let sc = table_i();
    FlightPlan::new(
        sc.reference.clone(),
        2.5,
        sc.graph.names().to_vec(),
        sc.graph.offsets().to_vec(),
    )
    .unwrap()
}

/// What carries the messages of a [`Run`]: the in-memory bus, or Zenoh sessions.
pub trait Net {
    type T: StateTransport;
    /// Vehicle `vehicle`'s endpoint (`None`: the station's), its inbound degraded as said.
    fn endpoint(&mut self, vehicle: Option<usize>, inbound: Inbound) -> Self::T;
    /// Law time now, s.
    fn set_time(&mut self, t_s: f64);
    /// Returns once each `(transport, vehicles)` has had from the network a state of every one
    /// of `vehicles` published at or after `since_unix_ns` (lockstep: every message of a round
    /// in before anyone steps on), or a budget has passed; what it then delivers is the
    /// transport's to degrade.
    fn settle(&mut self, waiting: &[(&Self::T, Vec<usize>)], since_unix_ns: u64);
    /// Returns once each of `waiting` has had from the network a plan numbered `seq` or
    /// above, or a budget has passed (lockstep: a plan published at a tick is in before anyone
    /// receives, as on the in-memory bus; it travels on the station's links, the states on the
    /// agents', so settling on the states alone does not order it).
    fn settle_plan(&mut self, waiting: &[&Self::T], seq: u64);
    /// Returns once every one of `transports` can hear every other (new sessions connected).
    fn ready(&mut self, transports: &[&Self::T]);
    /// (passed, lost) of `t`'s inbound messages.
    fn counts(&self, t: &Self::T) -> (u64, u64);
}

/// The in-memory bus: delivery is immediate (after the receiver's delay), nothing to wait for.
#[derive(Default)]
pub struct MemoryNet(pub MemoryBus);

impl Net for MemoryNet {
    type T = MemoryTransport;
    fn endpoint(&mut self, _vehicle: Option<usize>, inbound: Inbound) -> MemoryTransport {
        self.0.endpoint(inbound)
    }
    fn set_time(&mut self, t_s: f64) {
        self.0.set_time(t_s);
    }
    fn settle(&mut self, _waiting: &[(&MemoryTransport, Vec<usize>)], _since_unix_ns: u64) {}
    fn settle_plan(&mut self, _waiting: &[&MemoryTransport], _seq: u64) {}
    fn ready(&mut self, _transports: &[&MemoryTransport]) {}
    fn counts(&self, t: &MemoryTransport) -> (u64, u64) {
        self.0.counts(t.index())
    }
}

pub fn new_agent<N: Net>(net: &mut N, j: usize, inbound: Inbound) -> Agent<N::T> {
    let mut a = Agent::new(
        "paper",
        j,
        formation_law(),
        net.endpoint(Some(j), inbound),
        5.0 * TICK_S,
    )
    .unwrap();
    a.set_plan(AgentPlan::new("paper", flight_plan()).unwrap());
    a
}

pub fn now_unix_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_nanos() as u64
}

/// Every alive agent waits for its alive neighbours, the station for every alive agent.
fn settle_all<N: Net>(
    net: &mut N,
    agents: &[Option<Agent<N::T>>],
    extra: Option<&Agent<N::T>>,
    station: Option<&Station<N::T>>,
    lists: &[Vec<usize>],
    since_unix_ns: u64,
) {
    let alive: Vec<usize> = agents.iter().flatten().map(|a| a.vehicle()).collect();
    let mut waiting: Vec<(&N::T, Vec<usize>)> = agents
        .iter()
        .flatten()
        .chain(extra)
        .map(|a| {
            let from = lists[a.vehicle()]
                .iter()
                .copied()
                .filter(|k| alive.contains(k))
                .collect();
            (a.transport(), from)
        })
        .collect();
    if let Some(s) = station {
        waiting.push((s.transport(), alive.clone()));
    }
    net.settle(&waiting, since_unix_ns);
}

fn all_transports<'a, N: Net>(
    agents: &'a [Option<Agent<N::T>>],
    extra: Option<&'a Agent<N::T>>,
    station: Option<&'a Station<N::T>>,
) -> Vec<&'a N::T> {
    agents
        .iter()
        .flatten()
        .chain(extra)
        .map(|a| a.transport())
        .chain(station.map(|s| s.transport()))
        .collect()
}

/// The graph neighbours of every vehicle.
fn neighbour_lists() -> Vec<Vec<usize>> {
    let g = table_i().graph;
    (0..4)
        .map(|j| g.neighbours(j).iter().map(|&(k, _)| k).collect())
        .collect()
}

/// Flies `run` over `net`, lockstep: every agent publishes, the net settles, every agent steps.
pub fn fly_run<N: Net>(net: &mut N, run: &Run) -> Flown<N::T> {
    let sc = table_i();
    let params = sc.vehicles[0].clone();
    let lists = neighbour_lists();
    let mut agents: Vec<Option<Agent<N::T>>> = (0..4)
        .map(|j| Some(new_agent(net, j, run.inbound[j])))
        .collect();
    let mut station = Some(
        Station::new(
            "paper",
            4,
            net.endpoint(None, Inbound::PERFECT),
            1,
            REPUBLISH_S,
        )
        .unwrap(),
    );
    net.ready(&all_transports::<N>(&agents, None, station.as_ref()));
    let mut plants = sc.plants.clone();
    let mut meas = blank_meas();
    measure(&plants, &mut meas);
    net.set_time(0.0);
    let mark = now_unix_ns();
    for (a, m) in agents.iter_mut().flatten().zip(&meas) {
        a.announce(0.0, *m).unwrap();
    }
    settle_all(net, &agents, None, None, &lists, mark);
    for a in agents.iter_mut().flatten() {
        a.receive();
    }
    let mark = now_unix_ns();
    for (a, m) in agents.iter_mut().flatten().zip(&meas) {
        a.engage(0.0, *m).unwrap();
    }
    settle_all(net, &agents, None, None, &lists, mark);
    for a in agents.iter_mut().flatten() {
        a.receive();
        a.evaluate_engaged_planned(0.0).unwrap();
    }
    let mut track = Vec::new();
    let mut times = Vec::new();
    let mut station_restarted_at = None;
    let mut station_shows_all_after_s = None;
    for i in 0..(run.seconds / TICK_S).round() as usize {
        for (j, p) in plants.iter_mut().enumerate() {
            let Some(a) = &agents[j] else {
                // The autopilot's failsafe holds where it is: stopped and level (idealised).
                *p = RigidBodyState::at_rest(p.p_m);
                continue;
            };
            let (thrust_n, rate) = (a.law().evals()[j].thrust_n, a.law().evals()[j].rate_sp);
            for _ in 0..SUB {
                step_plant(p, thrust_n, &rate, &params, TICK_S / SUB as f64);
            }
        }
        track.push(plants.iter().map(|p| p.p_m).collect());
        let t = i as f64 * TICK_S;
        times.push(t);
        measure(&plants, &mut meas);
        net.set_time(t);
        let at = |x: f64| (t - x).abs() < 0.5 * TICK_S;
        if let Some((killed, restarted)) = run.kill_station {
            if at(killed) {
                station = None;
            }
            if at(restarted) {
                let s = Station::new(
                    "paper",
                    4,
                    net.endpoint(None, Inbound::PERFECT),
                    100,
                    REPUBLISH_S,
                )
                .unwrap();
                net.ready(&all_transports::<N>(&agents, None, Some(&s)));
                station = Some(s);
                station_restarted_at = Some(t);
            }
        }
        let mut published = None;
        if let Some(s) = station.as_mut() {
            s.tick(t).unwrap();
            if let (Some(t0), None) = (station_restarted_at, station_shows_all_after_s) {
                if s.shown_fresh(t, 2.0 * TICK_S) == 4 {
                    station_shows_all_after_s = Some(t - t0);
                }
            }
            for c in run.changes.iter().filter(|c| at(c.publish_at_s)) {
                published = Some(
                    s.publish_plan(
                        t,
                        c.switch_at_s,
                        c.transition_s,
                        FleetMode::Fly,
                        sc.reference.clone(),
                        c.offsets_m.clone(),
                        c.gains,
                    )
                    .unwrap(),
                );
            }
        }
        // A fresh agent's endpoint opens before the others publish this tick's states.
        let mut restarted = None;
        if let Some((j, killed, back)) = run.kill_agent {
            if at(killed) {
                agents[j] = None;
            }
            if at(back) {
                let a = new_agent(net, j, run.inbound[j]);
                net.ready(&all_transports::<N>(&agents, Some(&a), station.as_ref()));
                restarted = Some(a);
            }
        }
        let mark = now_unix_ns();
        for a in agents.iter_mut().flatten() {
            let j = a.vehicle();
            a.begin_planned_step(t, TICK_S, meas[j]).unwrap();
        }
        settle_all(
            net,
            &agents,
            restarted.as_ref(),
            station.as_ref(),
            &lists,
            mark,
        );
        if let Some(seq) = published {
            let waiting: Vec<&N::T> = agents.iter().flatten().map(|a| a.transport()).collect();
            net.settle_plan(&waiting, seq);
        }
        for a in agents.iter_mut().flatten() {
            a.receive();
            a.exchange_plans(t).unwrap();
        }
        for a in agents.iter_mut().flatten() {
            a.end_planned_step().unwrap();
        }
        if let Some(mut a) = restarted {
            // It hears its neighbours' states of this tick, engages on its place among them and
            // evaluates its first setpoints; it steps from the next tick.
            let j = a.vehicle();
            a.receive();
            a.exchange_plans(t).unwrap();
            a.engage(t, meas[j]).unwrap();
            a.evaluate_engaged_planned(t).unwrap();
            agents[j] = Some(a);
        }
    }
    Flown {
        track,
        agents: agents
            .into_iter()
            .map(|a| a.expect("every agent is back"))
            .collect(),
        station: station.expect("a station at the end"),
        station_shows_all_after_s,
        times,
    }
}

/// max over pairs of `|p_j − p_k − (δ_j − δ_k)|` for the offsets `d`, m.
pub fn error_to_m(p: &[V3], d: &[V3]) -> f64 {
    let mut worst: f64 = 0.0;
    for j in 0..p.len() {
        for k in 0..p.len() {
            worst = worst.max((p[j] - p[k] - (d[j] - d[k])).norm());
        }
    }
    worst
}

/// Worst error to `d` over the ticks whose law time is in `[from_s, to_s)`, m.
pub fn worst_over<T: StateTransport>(f: &Flown<T>, d: &[V3], from_s: f64, to_s: f64) -> f64 {
    f.times
        .iter()
        .zip(&f.track)
        .filter(|(t, _)| **t >= from_s && **t < to_s)
        .map(|(_, p)| error_to_m(p, d))
        .fold(0.0, f64::max)
}

/// The square of Table I, 1.5 times as wide.
pub fn wide_square() -> Vec<V3> {
    table_i().graph.offsets().iter().map(|d| d * 1.5).collect()
}

/// A diamond: every vehicle on an axis, 3 m out.
pub fn diamond() -> Vec<V3> {
    vec![
        V3::new(3.0, 0.0, 0.0),
        V3::new(0.0, 3.0, 0.0),
        V3::new(-3.0, 0.0, 0.0),
        V3::new(0.0, -3.0, 0.0),
    ]
}

/// Table I's gains with `k_d` of (13) 1.5 times as large.
pub fn faster_gains() -> Gains {
    let g = Gains::paper();
    Gains {
        k_d: 1.5 * g.k_d,
        ..g
    }
}

/// A plan change published by the station 1 s before its switch reaches every agent (agent 0's
/// inbound 20 ms late and 10 % lost, the station republishing every 0.2 s) and every agent
/// applies it at the same law time, in time; the old formation is flown until then and the new
/// one after (truth < 5 cm), with the plan's gains.
pub fn a_plan_change_reaches_every_agent_and_switches_at_the_same_law_time<N: Net>(net: &mut N) {
    let run = Run {
        inbound: late_and_lossy(),
        seconds: 60.0,
        changes: vec![Change {
            publish_at_s: 30.0,
            switch_at_s: 31.0,
            transition_s: 5.0,
            offsets_m: wide_square(),
            gains: Some(faster_gains()),
        }],
        kill_agent: None,
        kill_station: None,
    };
    let f = fly_run(net, &run);
    let switches: Vec<_> = f
        .agents
        .iter()
        .map(|a| a.plan().unwrap().switches().to_vec())
        .collect();
    for (j, s) in switches.iter().enumerate() {
        assert_eq!(s.len(), 1, "agent {j}: {s:?}");
        assert_eq!(
            (s[0].seq, s[0].switch_at_s, s[0].late),
            (1, 31.0, false),
            "agent {j}"
        );
    }
    let old = table_i().graph.offsets().to_vec();
    let before = worst_over(&f, &old, 25.0, 31.0);
    let after = worst_over(&f, &wide_square(), 45.0, 60.0);
    eprintln!(
        "truth to the old square over 25-31 s {before:.4} m, to the new over 45-60 s {after:.4} m"
    );
    assert!(before < 0.05, "{before} m");
    assert!(after < 0.05, "{after} m");
    assert!(
        worst_over(&f, &old, 45.0, 60.0) > 1.0,
        "the new formation is not the old"
    );
    // The station showed every vehicle and republished the plan: agents dropped the copies.
    assert_eq!(f.station.shown_fresh(59.98, 0.1), 4);
    // With the law's internals of each (one state in ten): a thrust near the hover's, the
    // law's velocity estimate near the truth's (a central difference of the track).
    for (j, shown) in f.station.shown().iter().enumerate() {
        let (i, at) = shown.as_ref().unwrap().internals.expect("internals shown");
        assert!(
            59.98 - at <= 10.0 * TICK_S + 1e-9,
            "vehicle {j}: internals of {at} s"
        );
        let k = f.times.iter().position(|t| (t - at).abs() < 1e-9).unwrap();
        let v_true = (f.track[k + 1][j] - f.track[k - 1][j]) / (2.0 * TICK_S);
        let err = (i.v_est_mps - v_true).norm();
        eprintln!(
            "vehicle {j}: thrust {:.2} N, v_est {:.3?} m/s, truth {:.3?} m/s ({err:.4} m/s apart)",
            i.thrust_n,
            i.v_est_mps.as_slice(),
            v_true.as_slice()
        );
        assert!(err < 0.01, "vehicle {j}: v_est {err} m/s from the truth");
        let hover_n = table_i().vehicles[j].mass_kg * 9.81;
        assert!(
            (i.thrust_n - hover_n).abs() < 0.2 * hover_n,
            "vehicle {j}: {} N",
            i.thrust_n
        );
    }
    assert!(f.agents[1].plan().unwrap().dropped().old > 50);
    for a in &f.agents {
        assert_eq!(a.law().gains(), &faster_gains());
    }
    // The degradation happened: agent 0 lost about a tenth of its inbound messages.
    let (passed, lost) = net.counts(f.agents[0].transport());
    let fraction = lost as f64 / (passed + lost) as f64;
    assert!((0.07..0.13).contains(&fraction), "lost {fraction}");
}

/// A plan whose switch time has passed when it arrives is applied as of its switch time: agent
/// 0 (inbound 20 ms late) gets the first change a tick after its switch and every agent gets
/// the second one after it; each is recorded at the same switch instant on every agent, late
/// where it was, and from then on every agent samples the same plan: the new formation is flown.
pub fn a_plan_arriving_after_its_switch_applies_as_of_its_switch_time<N: Net>(net: &mut N) {
    let run = Run {
        inbound: late_and_lossy(),
        seconds: 60.0,
        changes: vec![
            Change {
                publish_at_s: 24.96,
                switch_at_s: 24.99,
                transition_s: 3.0,
                offsets_m: wide_square(),
                gains: None,
            },
            Change {
                publish_at_s: 35.0,
                switch_at_s: 34.0,
                transition_s: 4.0,
                offsets_m: diamond(),
                gains: None,
            },
        ],
        kill_agent: None,
        kill_station: None,
    };
    let f = fly_run(net, &run);
    for (j, a) in f.agents.iter().enumerate() {
        let s = a.plan().unwrap().switches();
        assert_eq!(s.len(), 2, "agent {j}: {s:?}");
        assert_eq!((s[0].seq, s[0].switch_at_s), (1, 24.99), "agent {j}");
        assert_eq!(s[0].late, j == 0, "agent {j}: {:?}", s[0]);
        assert_eq!(
            (s[1].seq, s[1].switch_at_s, s[1].late),
            (2, 34.0, true),
            "agent {j}"
        );
    }
    // Every agent's plan is the same function of law time after the late commits.
    let sample = |a: &Agent<N::T>, t: f64| {
        let mut refs = vec![gcs::law::RefSample::default(); 4];
        let mut offsets = table_i().graph.offsets().to_vec();
        gcs::law::Plan::sample_into(a.plan().unwrap(), t, &mut refs, &mut offsets);
        (refs, offsets)
    };
    for t in [36.0, 37.3, 50.0] {
        for a in &f.agents[1..] {
            assert_eq!(sample(a, t), sample(&f.agents[0], t), "t = {t}");
        }
    }
    let after = worst_over(&f, &diamond(), 50.0, 60.0);
    eprintln!("truth to the diamond over 50-60 s {after:.4} m");
    assert!(after < 0.05, "{after} m");
}

/// An agent killed (its state and messages gone for 3 s, its plant holding still while the
/// formation flies on at about 1.1 m/s) and restarted as a
/// fresh `Agent` (steps counted from 0, the configuration's plan) rejoins: it engages on its
/// place among its neighbours, gets the station's newest plan from its republication (late, so
/// applied as of its switch) and the formation re-forms (truth < 5 cm).
pub fn an_agent_killed_and_restarted_rejoins_and_the_formation_reforms<N: Net>(net: &mut N) {
    let run = Run {
        inbound: [Inbound::PERFECT; 4],
        seconds: 60.0,
        changes: vec![Change {
            publish_at_s: 10.0,
            switch_at_s: 11.0,
            transition_s: 3.0,
            offsets_m: wide_square(),
            gains: None,
        }],
        kill_agent: Some((1, 25.0, 28.0)),
        kill_station: None,
    };
    let f = fly_run(net, &run);
    let gone = worst_over(&f, &wide_square(), 27.9, 28.0);
    let reformed = worst_over(&f, &wide_square(), 45.0, 60.0);
    // Re-formed: the first tick after the restart from which the truth stays below 5 cm.
    let last_out = f
        .times
        .iter()
        .zip(&f.track)
        .filter(|(_, p)| error_to_m(p, &wide_square()) >= 0.05)
        .map(|(t, _)| *t)
        .fold(28.0, f64::max);
    eprintln!(
        "truth {gone:.2} m when agent 1 restarts at 28 s, below 5 cm from {last_out:.2} s on, \
         {reformed:.4} m over 45-60 s"
    );
    assert!(gone > 0.5, "the outage moved it: {gone} m");
    assert!(reformed < 0.05, "{reformed} m");
    let s = f.agents[1].plan().unwrap().switches();
    assert_eq!(s.len(), 1, "{s:?}");
    assert_eq!((s[0].seq, s[0].switch_at_s, s[0].late), (1, 11.0, true));
    // Its neighbours hear the restarted agent (law time orders its messages, not its steps).
    let n = f.agents[0].neighbours();
    let slot = n.indices().iter().position(|&k| k == 1).unwrap();
    let heard = n.fresh(slot, 59.98).expect("agent 1 heard");
    assert!(
        heard.seq < 2000,
        "seq {} counts from the restart",
        heard.seq
    );
}

/// The fleet's plan comes back without the station that sent it (docs/design.md §19.4): plan 1
/// (the wide square) is flown; the station dies at 15 s; agent 2 is killed at 20 s and
/// restarted at 23 s as a fresh agent (the configuration's plan, Table I's square) while no
/// station publishes. Its neighbours' states carry plan 1, its own none: it asks one of them,
/// gets plan 1 within a second (applied late, as of its switch) and the formation re-forms to
/// the wide square (truth < 5 cm) before any station is back. Without the asks it would fly
/// Table I's square among neighbours flying the wide one. A fresh station at 40 s (numbering
/// from 100) adopts plan 1 from the agents, and its change at 45 s is applied by every agent.
pub fn the_fleets_plan_comes_back_from_the_agents_to_a_restarted_agent_and_station<N: Net>(
    net: &mut N,
) {
    let run = Run {
        inbound: [Inbound::PERFECT; 4],
        seconds: 60.0,
        changes: vec![
            Change {
                publish_at_s: 5.0,
                switch_at_s: 6.0,
                transition_s: 3.0,
                offsets_m: wide_square(),
                gains: None,
            },
            Change {
                publish_at_s: 45.0,
                switch_at_s: 45.5,
                transition_s: 3.0,
                offsets_m: diamond(),
                gains: None,
            },
        ],
        kill_agent: Some((2, 20.0, 23.0)),
        kill_station: Some((15.0, 40.0)),
    };
    let f = fly_run(net, &run);
    let s = f.agents[2].plan().unwrap().switches();
    eprintln!(
        "the restarted agent's plans: {s:?}; asks {:?}",
        f.agents[2].plan_asks()
    );
    assert_eq!(s.len(), 2, "{s:?}");
    assert_eq!((s[0].seq, s[0].switch_at_s, s[0].late), (1, 6.0, true));
    assert!(
        (23.0..24.0).contains(&s[0].committed_at_s),
        "plan 1 back at {} s",
        s[0].committed_at_s
    );
    assert!(f.agents[2].plan_asks().sent >= 1);
    let answered: u64 = f.agents.iter().map(|a| a.plan_asks().answered).sum();
    assert!(answered >= 1, "nobody answered");
    let reformed = worst_over(&f, &wide_square(), 35.0, 40.0);
    eprintln!("truth to the wide square over 35-40 s (no station since 15 s): {reformed:.4} m");
    assert!(reformed < 0.05, "{reformed} m");
    // The station restarted at 40 s adopted plan 1 (it published none before 45 s), and its own
    // change is numbered from 100, above the fleet's.
    assert!(f.station.asks_sent() >= 1);
    assert_eq!(f.station.plans_adopted(), 1);
    for (j, a) in f.agents.iter().enumerate() {
        let s = a.plan().unwrap().switches();
        let last = s.last().unwrap();
        assert_eq!(
            (last.seq, last.switch_at_s, last.late),
            (100, 45.5, false),
            "agent {j}"
        );
    }
    let after = worst_over(&f, &diamond(), 52.0, 60.0);
    assert!(after < 0.05, "{after} m");
}

/// The station killed mid-flight: the agents keep the formation (truth < 5 cm throughout); a
/// fresh station shows every vehicle again on its second tick, and its plan (sequence
/// numbers from 100) is applied by every agent.
pub fn the_station_killed_mid_flight_changes_nothing_and_a_new_one_shows_every_vehicle<N: Net>(
    net: &mut N,
) {
    let run = Run {
        inbound: [Inbound::PERFECT; 4],
        seconds: 60.0,
        changes: vec![Change {
            publish_at_s: 45.0,
            switch_at_s: 45.5,
            transition_s: 3.0,
            offsets_m: diamond(),
            gains: None,
        }],
        kill_agent: None,
        kill_station: Some((30.0, 40.0)),
    };
    let f = fly_run(net, &run);
    let old = table_i().graph.offsets().to_vec();
    let without = worst_over(&f, &old, 25.0, 45.5);
    eprintln!("truth over 25-45.5 s (station gone 30-40 s) {without:.4} m");
    assert!(without < 0.05, "{without} m");
    let shown_after = f
        .station_shows_all_after_s
        .expect("the new station shows every vehicle");
    eprintln!("the new station showed every vehicle {shown_after:.2} s after it started");
    // Its first tick polls before the agents publish that tick's states: it shows them on its
    // second.
    assert!(shown_after < 1.5 * TICK_S, "{shown_after} s");
    for (j, a) in f.agents.iter().enumerate() {
        let s = a.plan().unwrap().switches();
        assert_eq!(s.len(), 1, "agent {j}: {s:?}");
        assert_eq!((s[0].seq, s[0].switch_at_s, s[0].late), (100, 45.5, false));
    }
    let after = worst_over(&f, &diamond(), 52.0, 60.0);
    assert!(after < 0.05, "{after} m");
}
