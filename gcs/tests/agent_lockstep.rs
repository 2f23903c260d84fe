//! The decentralised mode in lockstep: four agents (`gcs::agent::step::Agent`), each with the law
//! of its own vehicle only, exchanging law-state messages over the in-memory transport, fly the
//! paper's Section VII scenario (Table I, rate mode at 50 Hz around an ideal inner loop, as
//! `rate_mode.rs`), against the centralised law flying the same plants from the same engagement.
//!
//! - Engagement: each agent's error from its place in the formation goes into `θ` (as the
//!   centralised service does), from its neighbours' announced positions; flown centrally from
//!   those states the start tilts the vehicles far less than `θ = 0` does.
//! - Five exchanges per step, no delay, no loss: the trajectories are the centralised ones
//!   (1e-9 m; in fact the same bits, since every exchange hands each agent the neighbours' ξ of
//!   the same RK4 stage).
//! - One exchange per tick, no delay: within the bound docs/design.md §16.4 derives.
//! - Agent 0's inbound messages delayed 20 ms (one tick) and 10 % lost, in both modes: the
//!   formation still converges, truth < 5 cm over the last 20 s.

use gcs::agent::plan::{AgentPlan, FleetMode};
use gcs::agent::station::Station;
use gcs::agent::step::{Agent, Extrapolation};
use gcs::agent::transport::{Inbound, MemoryBus, MemoryTransport};
use gcs::law::{Common, CtrlState, FormationLaw, Measurement, OutputMode, VehicleModel};
use gcs::paper::{measure, table_i};
use gcs::plan::FlightPlan;
use nalgebra::{Quaternion, Vector3};
use vehicle_sim::model::{RigidBodyState, VehicleParams};

type V3 = Vector3<f64>;

const TICK_S: f64 = 0.02;
const SUB: usize = 20;
const SECONDS: f64 = 60.0;

/// Plant kinematics with the rate imposed: `ṗ = v`, `v̇ = g e3 − (T/m) R(q)ᵀ e3`, `q̇ = ½ q ⊙ ω`.
fn step_plant(s: &mut RigidBodyState, thrust_n: f64, rate: &V3, params: &VehicleParams, dt: f64) {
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

fn formation_law() -> FormationLaw {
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

fn blank_meas() -> Vec<Measurement> {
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

/// The engagement states the agents compute at the formation's first engagement when every one
/// has announced its position (docs/design.md §8, §16.4): `ξ_j = c_j + δ_j` with `c_j` the mean
/// of `p − δ` over `j` and its graph neighbours, `θ = p − ξ`. Written out here independently of
/// the agent's code, in the same order of operations.
fn group_fit(meas: &[Measurement]) -> Vec<CtrlState> {
    let sc = table_i();
    let g = sc.graph;
    let v_d0 = sc.reference.sample(0.0).v;
    let d = g.offsets();
    (0..4)
        .map(|j| {
            let (mut c, mut n) = (meas[j].p_m - d[j], 1.0);
            for &(k, _) in g.neighbours(j) {
                c += meas[k].p_m - d[k];
                n += 1.0;
            }
            let place = c / n + d[j];
            let p = meas[j].p_m;
            let mut s = CtrlState {
                theta: p - place,
                psi: place,
                xi_hat: place,
                ..CtrlState::engage(&p)
            };
            s.obs.v_hat = v_d0;
            s
        })
        .collect()
}

/// The largest tilt of a plant from level, rad.
fn tilt_rad(s: &RigidBodyState) -> f64 {
    let down = s.attitude() * V3::new(0.0, 0.0, 1.0);
    down.z.clamp(-1.0, 1.0).acos()
}

/// A centralised flight: the positions after every tick, and the largest tilt over the first
/// 5 s.
struct Flight {
    track: Vec<Vec<V3>>,
    tilt_5s_rad: f64,
    /// `sup_t max_k |θ̇_k|`, m/s.
    theta_dot_max_mps: f64,
}

/// The plants' positions after every tick, flown by the centralised law from the agents'
/// engagement.
fn centralised() -> Vec<Vec<V3>> {
    let mut meas = blank_meas();
    measure(&table_i().plants, &mut meas);
    centralised_from(group_fit(&meas)).track
}

/// The centralised flight from engagement states `states`.
fn centralised_from(mut states: Vec<CtrlState>) -> Flight {
    let sc = table_i();
    let params = sc.vehicles[0].clone();
    let reference = sc.reference.clone();
    let plan = Common(|s| reference.sample(s));
    let mut law = formation_law();
    let mut plants = sc.plants.clone();
    let mut meas = blank_meas();
    measure(&plants, &mut meas);
    law.evaluate_plan(OutputMode::Rate, 0.0, &plan, &meas, &states)
        .unwrap();
    let mut track = Vec::new();
    let mut tilt_5s_rad: f64 = 0.0;
    let mut theta_dot_max_mps: f64 = 0.0;
    let mut t = 0.0;
    for _ in 0..(SECONDS / TICK_S) as usize {
        let sp: Vec<(f64, V3)> = law
            .evals()
            .iter()
            .map(|e| (e.thrust_n, e.rate_sp))
            .collect();
        for (j, p) in plants.iter_mut().enumerate() {
            for _ in 0..SUB {
                step_plant(p, sp[j].0, &sp[j].1, &params, TICK_S / SUB as f64);
            }
        }
        track.push(plants.iter().map(|p| p.p_m).collect());
        if t < 5.0 {
            tilt_5s_rad = plants.iter().map(tilt_rad).fold(tilt_5s_rad, f64::max);
        }
        measure(&plants, &mut meas);
        law.step_rate(t, TICK_S, &plan, &meas, &mut states).unwrap();
        theta_dot_max_mps = states
            .iter()
            .map(|s| s.theta_dot.norm())
            .fold(theta_dot_max_mps, f64::max);
        t += TICK_S;
    }
    Flight {
        track,
        tilt_5s_rad,
        theta_dot_max_mps,
    }
}

/// How the agents step.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Mode {
    /// One exchange per RK4 stage and one for the new state.
    FiveExchanges,
    /// One exchange per tick, neighbours' ξ carried as said.
    OneExchange(Extrapolation),
}

/// The same flight with four agents; `inbound[j]` degrades agent `j`'s received messages.
fn decentralised(
    inbound: [Inbound; 4],
    mode: Mode,
) -> (Vec<Vec<V3>>, Vec<Agent<MemoryTransport>>, MemoryBus) {
    fly(inbound, mode, SECONDS)
}

/// [`decentralised`] for `seconds` (0: engaged, not stepped).
fn fly(
    inbound: [Inbound; 4],
    mode: Mode,
    seconds: f64,
) -> (Vec<Vec<V3>>, Vec<Agent<MemoryTransport>>, MemoryBus) {
    let sc = table_i();
    let params = sc.vehicles[0].clone();
    let reference = sc.reference.clone();
    let plan = Common(|s| reference.sample(s));
    let bus = MemoryBus::new();
    // Five ticks: a neighbour heard from that recently is used, older ones are missing.
    let max_age_s = 5.0 * TICK_S;
    let mut agents: Vec<Agent<MemoryTransport>> = (0..4)
        .map(|j| {
            Agent::new(
                "paper",
                j,
                formation_law(),
                bus.endpoint(inbound[j]),
                max_age_s,
            )
            .unwrap()
        })
        .collect();
    let mut plants = sc.plants.clone();
    let mut meas = blank_meas();
    measure(&plants, &mut meas);
    bus.set_time(0.0);
    // Every agent announces its position, hears the others', and engages on its place.
    for (a, m) in agents.iter_mut().zip(&meas) {
        a.announce(0.0, *m).unwrap();
    }
    for a in agents.iter_mut() {
        a.receive();
    }
    for (a, m) in agents.iter_mut().zip(&meas) {
        a.engage_in(0.0, &plan, *m).unwrap();
    }
    for a in agents.iter_mut() {
        a.receive();
        a.evaluate_engaged(0.0, &plan).unwrap();
    }
    let mut track = Vec::new();
    let mut t = 0.0;
    for _ in 0..(seconds / TICK_S).round() as usize {
        for (j, p) in plants.iter_mut().enumerate() {
            let e = &agents[j].law().evals()[j];
            let (thrust_n, rate) = (e.thrust_n, e.rate_sp);
            for _ in 0..SUB {
                step_plant(p, thrust_n, &rate, &params, TICK_S / SUB as f64);
            }
        }
        track.push(plants.iter().map(|p| p.p_m).collect());
        measure(&plants, &mut meas);
        bus.set_time(t);
        for (a, m) in agents.iter_mut().zip(&meas) {
            a.begin_step(t, TICK_S, &plan, *m).unwrap();
        }
        // Every agent receives before any publishes the next exchange, as a round of a
        // synchronous network would have it.
        match mode {
            Mode::FiveExchanges => {
                for exchange in 0..5 {
                    for a in agents.iter_mut() {
                        a.receive();
                    }
                    for a in agents.iter_mut() {
                        let done = a.exchange().unwrap();
                        assert_eq!(done, exchange == 4);
                    }
                }
            }
            Mode::OneExchange(e) => {
                for a in agents.iter_mut() {
                    a.set_extrapolation(e);
                    a.receive();
                }
                for a in agents.iter_mut() {
                    a.end_step(&plan).unwrap();
                }
            }
        }
        t += TICK_S;
    }
    (track, agents, bus)
}

/// max over pairs of `|p_j − p_k − δ_jk|`, m.
fn formation_error_m(p: &[V3]) -> f64 {
    let g = table_i().graph;
    let mut worst: f64 = 0.0;
    for j in 0..4 {
        for k in 0..4 {
            worst = worst.max((p[j] - p[k] - g.delta_jk(j, k)).norm());
        }
    }
    worst
}

/// The largest distance between two flights' positions, m.
fn largest_distance_m(a: &[Vec<V3>], b: &[Vec<V3>]) -> f64 {
    let mut worst: f64 = 0.0;
    for (pa, pb) in a.iter().zip(b) {
        for (x, y) in pa.iter().zip(pb) {
            worst = worst.max((x - y).norm());
        }
    }
    worst
}

fn late_and_lossy() -> [Inbound; 4] {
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
fn settled_error_m(track: &[Vec<V3>]) -> f64 {
    let settled = (40.0 / TICK_S) as usize;
    track[settled..]
        .iter()
        .map(|p| formation_error_m(p))
        .fold(0.0, f64::max)
}

/// Engagement puts each vehicle's error from its place into `θ` (docs/design.md §8): the
/// agents' states are the group fit from their neighbours' announced positions, the places are
/// far closer to a formation than the positions are, and flown from them the start tilts the
/// vehicles far less than the paper's `θ = 0`.
#[test]
fn engagement_puts_the_error_into_theta_and_starts_gently() {
    let mut meas = blank_meas();
    measure(&table_i().plants, &mut meas);
    let (_, agents, _) = fly([Inbound::PERFECT; 4], Mode::FiveExchanges, 0.0);
    let want = group_fit(&meas);
    let mut places = Vec::new();
    for (j, a) in agents.iter().enumerate() {
        assert_eq!(a.state(), &want[j], "agent {j}");
        assert!(
            a.state().theta.norm() > 1.0,
            "agent {j}: θ {}",
            a.state().theta
        );
        places.push(meas[j].p_m - a.state().theta);
    }
    let (from_p, from_places) = (
        formation_error_m(&meas.iter().map(|m| m.p_m).collect::<Vec<_>>()),
        formation_error_m(&places),
    );
    eprintln!("formation error of the positions {from_p:.2} m, of the places {from_places:.2} m");
    assert!(from_places < 0.5 * from_p, "{from_places} m of {from_p} m");

    let gentle = centralised_from(want).tilt_5s_rad.to_degrees();
    let paper = centralised_from(meas.iter().map(|m| CtrlState::engage(&m.p_m)).collect())
        .tilt_5s_rad
        .to_degrees();
    eprintln!("largest tilt over the first 5 s: {gentle:.1}° (error in θ), {paper:.1}° (θ = 0)");
    assert!(gentle < 0.5 * paper, "{gentle}° against {paper}°");
}

/// An agent that engages while its neighbours are in the law takes its place from their `ξ`
/// (`Σ kjk (ξ_k + δ_j − δ_k) / Σ kjk`), not from its own position or their announcements.
#[test]
fn an_agent_engaging_beside_engaged_neighbours_takes_its_place_from_them() {
    let mut meas = blank_meas();
    measure(&table_i().plants, &mut meas);
    let (_, mut agents, bus) = fly([Inbound::PERFECT; 4], Mode::FiveExchanges, 0.0);
    let sc = table_i();
    // A fresh agent 1 (neighbours 0, 2, 3 engaged, starting their first step) engages 5 m off.
    let t = 0.0;
    let mut late = Agent::new(
        "paper",
        1,
        formation_law(),
        bus.endpoint(Inbound::PERFECT),
        0.1,
    )
    .unwrap();
    for a in agents.iter_mut().filter(|a| a.vehicle() != 1) {
        let j = a.vehicle();
        a.begin_step(t, TICK_S, &Common(|s| sc.reference.sample(s)), meas[j])
            .unwrap();
    }
    late.receive();
    let m = Measurement {
        p_m: meas[1].p_m + V3::new(5.0, 0.0, 0.0),
        ..meas[1]
    };
    let plan = Common(|s| sc.reference.sample(s));
    late.engage_in(t, &plan, m).unwrap();
    let d = sc.graph.offsets();
    let (mut sum, mut w) = (V3::zeros(), 0.0);
    for &(k, kjk) in sc.graph.neighbours(1) {
        let xk = meas[k].p_m - agents[k].state().theta;
        sum += (xk + d[1] - d[k]) * kjk;
        w += kjk;
    }
    let place = sum / w;
    assert!((m.p_m - late.state().theta - place).norm() < 1e-12);
    assert_eq!(late.state().xi_hat, m.p_m - late.state().theta);
}

#[test]
fn four_agents_without_delay_fly_the_centralised_trajectories() {
    let central = centralised();
    let (dec, agents, _) = decentralised([Inbound::PERFECT; 4], Mode::FiveExchanges);
    let worst = largest_distance_m(&central, &dec);
    eprintln!("five exchanges: largest distance to the centralised trajectory: {worst:.3e} m");
    assert!(worst <= 1e-9, "{worst} m");
    // It flew the paper's formation (not two equal wrong flights).
    let last = central.last().unwrap();
    assert!(
        formation_error_m(last) < 1e-3,
        "{}",
        formation_error_m(last)
    );
    for a in &agents {
        let d = a.neighbours().dropped();
        assert_eq!(d.stale + d.undecodable + d.other_fleet, 0, "{d:?}");
    }
}

/// One exchange per tick, no delay: the step's first stage sees the neighbours' `ξ` the
/// centralised step does, the later stages and the evaluation at the new state see it held
/// where the centralised step sees it moved by `−s θ̇_k` (s up to a tick): docs/design.md §16.4
/// derives the bound from the centralised flight's `θ̇`.
#[test]
fn one_exchange_per_tick_without_delay_stays_within_the_derived_bound() {
    let mut meas = blank_meas();
    measure(&table_i().plants, &mut meas);
    let flight = centralised_from(group_fit(&meas));
    let bound_m = TICK_S * flight.theta_dot_max_mps;
    let central = flight.track;
    let (dec, agents, _) = decentralised(
        [Inbound::PERFECT; 4],
        Mode::OneExchange(Extrapolation::ToTick),
    );
    let worst = largest_distance_m(&central, &dec);
    let settled = settled_error_m(&dec);
    eprintln!(
        "one exchange: largest distance to the centralised trajectory {worst:.4} m \
         (bound h sup|θ̇| = {bound_m:.4} m), formation error over 40-60 s {settled:.2e} m"
    );
    assert!(worst <= bound_m, "{worst} m, bound {bound_m} m");
    assert!(settled < 1e-3, "{settled} m");
    for a in &agents {
        let d = a.neighbours().dropped();
        assert_eq!(d.stale + d.undecodable + d.other_fleet, 0, "{d:?}");
    }
}

fn check_late_and_lossy(mode: Mode) {
    let (dec, agents, bus) = decentralised(late_and_lossy(), mode);
    let worst = settled_error_m(&dec);
    let start = formation_error_m(&dec[0]);
    eprintln!(
        "{mode:?}: formation error (truth): {start:.3} m at the start, {worst:.4} m at worst over 40-60 s"
    );
    assert!(worst < 0.05, "{worst} m");
    // The degradation happened: agent 0 lost about a tenth of its inbound messages, and used
    // states a tick old (the others' states reach it only on the next tick).
    let (passed, lost) = bus.counts(agents[0].transport().index());
    let fraction = lost as f64 / (passed + lost) as f64;
    assert!((0.08..0.12).contains(&fraction), "lost {fraction}");
}

#[test]
fn one_agent_hearing_late_and_lossy_still_converges() {
    check_late_and_lossy(Mode::FiveExchanges);
}

/// The test in the mode a network can carry: one exchange per tick, agent 0's inbound
/// 20 ms late and 10 % lost: truth < 5 cm. Carrying the neighbours' `ξ` along `v_dk` removes
/// the `|v_d| τ` error that holding it leaves (docs/design.md §16.4).
#[test]
fn one_exchange_per_tick_late_and_lossy_still_converges() {
    check_late_and_lossy(Mode::OneExchange(Extrapolation::ToTick));
    let held =
        settled_error_m(&decentralised(late_and_lossy(), Mode::OneExchange(Extrapolation::Hold)).0);
    let staged = settled_error_m(
        &decentralised(late_and_lossy(), Mode::OneExchange(Extrapolation::ToStage)).0,
    );
    eprintln!(
        "the same flight with ξ held: {held:.4} m; carried to each stage's time: {staged:.4} m"
    );
}

/// A plan change the station publishes during a [`Run`].
#[derive(Debug, Clone)]
struct Change {
    publish_at_s: f64,
    switch_at_s: f64,
    transition_s: f64,
    offsets_m: Vec<V3>,
}

/// A lockstep flight with the operator's station, one exchange per tick, each agent flying its
/// own plan: plan changes, an agent killed and restarted, the station killed and restarted.
#[derive(Debug, Clone)]
struct Run {
    inbound: [Inbound; 4],
    seconds: f64,
    changes: Vec<Change>,
    /// (vehicle, killed at, restarted at): its agent and messages gone, its plant stopped where
    /// it is (the autopilot's failsafe hold, idealised), then a fresh `Agent`.
    kill_agent: Option<(usize, f64, f64)>,
    /// (killed at, restarted at): the station dropped, then a fresh one with its sequence
    /// numbers starting at 100.
    kill_station: Option<(f64, f64)>,
}

struct Flown {
    track: Vec<Vec<V3>>,
    agents: Vec<Agent<MemoryTransport>>,
    station: Station<MemoryTransport>,
    /// Law time from the station's restart until it showed every vehicle, s.
    station_shows_all_after_s: Option<f64>,
    /// Law time of every tick.
    times: Vec<f64>,
}

const REPUBLISH_S: f64 = 0.2;

fn flight_plan() -> FlightPlan {
    let sc = table_i();
    FlightPlan::new(
        sc.reference.clone(),
        2.5,
        sc.graph.names().to_vec(),
        sc.graph.offsets().to_vec(),
    )
    .unwrap()
}

fn new_agent(bus: &MemoryBus, j: usize, inbound: Inbound) -> Agent<MemoryTransport> {
    let mut a = Agent::new(
        "paper",
        j,
        formation_law(),
        bus.endpoint(inbound),
        5.0 * TICK_S,
    )
    .unwrap();
    a.set_plan(AgentPlan::new("paper", flight_plan()).unwrap());
    a
}

fn fly_run(run: &Run) -> Flown {
    let sc = table_i();
    let params = sc.vehicles[0].clone();
    let bus = MemoryBus::new();
    let mut agents: Vec<Option<Agent<MemoryTransport>>> = (0..4)
        .map(|j| Some(new_agent(&bus, j, run.inbound[j])))
        .collect();
    let station_endpoint = |bus: &MemoryBus| bus.endpoint(Inbound::PERFECT);
    let mut station =
        Some(Station::new("paper", 4, station_endpoint(&bus), 1, REPUBLISH_S).unwrap());
    let mut plants = sc.plants.clone();
    let mut meas = blank_meas();
    measure(&plants, &mut meas);
    bus.set_time(0.0);
    for (a, m) in agents.iter_mut().flatten().zip(&meas) {
        a.announce(0.0, *m).unwrap();
    }
    for a in agents.iter_mut().flatten() {
        a.receive();
    }
    for (a, m) in agents.iter_mut().flatten().zip(&meas) {
        a.engage(0.0, *m).unwrap();
    }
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
        bus.set_time(t);
        let at = |x: f64| (t - x).abs() < 0.5 * TICK_S;
        if let Some((killed, restarted)) = run.kill_station {
            if at(killed) {
                station = None;
            }
            if at(restarted) {
                station = Some(
                    Station::new("paper", 4, station_endpoint(&bus), 100, REPUBLISH_S).unwrap(),
                );
                station_restarted_at = Some(t);
            }
        }
        if let Some(s) = station.as_mut() {
            s.tick(t).unwrap();
            if let (Some(t0), None) = (station_restarted_at, station_shows_all_after_s) {
                if s.shown_fresh(t, 2.0 * TICK_S) == 4 {
                    station_shows_all_after_s = Some(t - t0);
                }
            }
            for c in run.changes.iter().filter(|c| at(c.publish_at_s)) {
                s.publish_plan(
                    t,
                    c.switch_at_s,
                    c.transition_s,
                    FleetMode::Fly,
                    sc.reference.clone(),
                    c.offsets_m.clone(),
                )
                .unwrap();
            }
        }
        // A fresh agent's endpoint opens before the others publish this tick's states.
        let mut restarted = None;
        if let Some((j, killed, back)) = run.kill_agent {
            if at(killed) {
                agents[j] = None;
            }
            if at(back) {
                restarted = Some(new_agent(&bus, j, run.inbound[j]));
            }
        }
        for a in agents.iter_mut().flatten() {
            let j = a.vehicle();
            a.begin_planned_step(t, TICK_S, meas[j]).unwrap();
        }
        for a in agents.iter_mut().flatten() {
            a.receive();
        }
        for a in agents.iter_mut().flatten() {
            a.end_planned_step().unwrap();
        }
        if let Some(mut a) = restarted {
            // It hears its neighbours' states of this tick, engages on its place among them and
            // evaluates its first setpoints; it steps from the next tick.
            let j = a.vehicle();
            a.receive();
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
fn error_to_m(p: &[V3], d: &[V3]) -> f64 {
    let mut worst: f64 = 0.0;
    for j in 0..p.len() {
        for k in 0..p.len() {
            worst = worst.max((p[j] - p[k] - (d[j] - d[k])).norm());
        }
    }
    worst
}

/// Worst error to `d` over the ticks whose law time is in `[from_s, to_s)`, m.
fn worst_over(f: &Flown, d: &[V3], from_s: f64, to_s: f64) -> f64 {
    f.times
        .iter()
        .zip(&f.track)
        .filter(|(t, _)| **t >= from_s && **t < to_s)
        .map(|(_, p)| error_to_m(p, d))
        .fold(0.0, f64::max)
}

/// The square of Table I, 1.5 times as wide.
fn wide_square() -> Vec<V3> {
    table_i().graph.offsets().iter().map(|d| d * 1.5).collect()
}

/// A diamond: every vehicle on an axis, 3 m out.
fn diamond() -> Vec<V3> {
    vec![
        V3::new(3.0, 0.0, 0.0),
        V3::new(0.0, 3.0, 0.0),
        V3::new(-3.0, 0.0, 0.0),
        V3::new(0.0, -3.0, 0.0),
    ]
}

/// A plan change published by the station 1 s before its switch reaches every agent (agent 0's
/// inbound 20 ms late and 10 % lost, the station republishing every 0.2 s) and every agent
/// applies it at the same law time, in time; the old formation is flown until then and the new
/// one after (truth < 5 cm).
#[test]
fn a_plan_change_reaches_every_agent_and_switches_at_the_same_law_time() {
    let run = Run {
        inbound: late_and_lossy(),
        seconds: 60.0,
        changes: vec![Change {
            publish_at_s: 30.0,
            switch_at_s: 31.0,
            transition_s: 5.0,
            offsets_m: wide_square(),
        }],
        kill_agent: None,
        kill_station: None,
    };
    let f = fly_run(&run);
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
    assert!(f.agents[1].plan().unwrap().dropped().old > 50);
}

/// A plan whose switch time has passed when it arrives is applied as of its switch time: agent
/// 0 (inbound 20 ms late) gets the first change a tick after its switch and every agent gets
/// the second one after it; each is recorded at the same switch instant on every agent, late
/// where it was, and from then on every agent samples the same plan: the new formation is flown.
#[test]
fn a_plan_arriving_after_its_switch_applies_as_of_its_switch_time() {
    let run = Run {
        inbound: late_and_lossy(),
        seconds: 60.0,
        changes: vec![
            Change {
                publish_at_s: 24.96,
                switch_at_s: 24.99,
                transition_s: 3.0,
                offsets_m: wide_square(),
            },
            Change {
                publish_at_s: 35.0,
                switch_at_s: 34.0,
                transition_s: 4.0,
                offsets_m: diamond(),
            },
        ],
        kill_agent: None,
        kill_station: None,
    };
    let f = fly_run(&run);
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
    let sample = |a: &Agent<MemoryTransport>, t: f64| {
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
#[test]
fn an_agent_killed_and_restarted_rejoins_and_the_formation_reforms() {
    let run = Run {
        inbound: [Inbound::PERFECT; 4],
        seconds: 60.0,
        changes: vec![Change {
            publish_at_s: 10.0,
            switch_at_s: 11.0,
            transition_s: 3.0,
            offsets_m: wide_square(),
        }],
        kill_agent: Some((1, 25.0, 28.0)),
        kill_station: None,
    };
    let f = fly_run(&run);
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

/// The station killed mid-flight: the agents keep the formation (truth < 5 cm throughout); a
/// fresh station shows every vehicle again on its second tick, and its plan (sequence
/// numbers from 100) is applied by every agent.
#[test]
fn the_station_killed_mid_flight_changes_nothing_and_a_new_one_shows_every_vehicle() {
    let run = Run {
        inbound: [Inbound::PERFECT; 4],
        seconds: 60.0,
        changes: vec![Change {
            publish_at_s: 45.0,
            switch_at_s: 45.5,
            transition_s: 3.0,
            offsets_m: diamond(),
        }],
        kill_agent: None,
        kill_station: Some((30.0, 40.0)),
    };
    let f = fly_run(&run);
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
