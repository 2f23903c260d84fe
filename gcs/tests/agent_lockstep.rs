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

#[path = "support/agent_run.rs"]
mod agent_run;

use agent_run::*;
use gcs::agent::step::{Agent, Extrapolation};
use gcs::agent::transport::{Inbound, MemoryBus, MemoryTransport};
use gcs::law::{Common, CtrlState, Measurement, OutputMode};
use gcs::paper::{measure, table_i};
use vehicle_sim::model::RigidBodyState;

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

#[test]
fn a_plan_change_reaches_every_agent_and_switches_at_the_same_law_time() {
    agent_run::a_plan_change_reaches_every_agent_and_switches_at_the_same_law_time(
        &mut MemoryNet::default(),
    );
}

#[test]
fn a_plan_arriving_after_its_switch_applies_as_of_its_switch_time() {
    agent_run::a_plan_arriving_after_its_switch_applies_as_of_its_switch_time(
        &mut MemoryNet::default(),
    );
}

#[test]
fn an_agent_killed_and_restarted_rejoins_and_the_formation_reforms() {
    agent_run::an_agent_killed_and_restarted_rejoins_and_the_formation_reforms(
        &mut MemoryNet::default(),
    );
}

#[test]
fn the_fleets_plan_comes_back_from_the_agents_to_a_restarted_agent_and_station() {
    agent_run::the_fleets_plan_comes_back_from_the_agents_to_a_restarted_agent_and_station(
        &mut MemoryNet::default(),
    );
}

#[test]
fn the_station_killed_mid_flight_changes_nothing_and_a_new_one_shows_every_vehicle() {
    agent_run::the_station_killed_mid_flight_changes_nothing_and_a_new_one_shows_every_vehicle(
        &mut MemoryNet::default(),
    );
}
