//! The decentralised mode in lockstep: four agents (`gcs::agent::step::Agent`), each with the law
//! of its own vehicle only, exchanging law-state messages over the in-memory transport, fly the
//! paper's Section VII scenario (Table I, rate mode at 50 Hz around an ideal inner loop, as
//! `rate_mode.rs`), against the centralised law flying the same plants.
//!
//! - No delay, no loss: the trajectories are the centralised ones (1e-9 m; in fact the same bits,
//!   since every exchange hands each agent the neighbours' ξ of the same RK4 stage).
//! - Agent 0's inbound messages delayed 20 ms (one tick) and 10 % lost: the formation still
//!   converges, truth < 5 cm over the last 20 s.

use gcs::agent::step::Agent;
use gcs::agent::transport::{Inbound, MemoryBus, MemoryTransport};
use gcs::law::{Common, CtrlState, FormationLaw, Measurement, OutputMode, VehicleModel};
use gcs::paper::{measure, table_i};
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

/// The plants' positions after every tick, flown by the centralised law.
fn centralised() -> Vec<Vec<V3>> {
    let sc = table_i();
    let params = sc.vehicles[0].clone();
    let reference = sc.reference.clone();
    let plan = Common(|s| reference.sample(s));
    let mut law = formation_law();
    let mut plants = sc.plants.clone();
    let mut meas = blank_meas();
    measure(&plants, &mut meas);
    let mut states: Vec<CtrlState> = meas.iter().map(|m| CtrlState::engage(&m.p_m)).collect();
    law.evaluate_plan(OutputMode::Rate, 0.0, &plan, &meas, &states)
        .unwrap();
    let mut track = Vec::new();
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
        measure(&plants, &mut meas);
        law.step_rate(t, TICK_S, &plan, &meas, &mut states).unwrap();
        t += TICK_S;
    }
    track
}

/// The same flight with four agents; `inbound[j]` degrades agent `j`'s received messages.
fn decentralised(inbound: [Inbound; 4]) -> (Vec<Vec<V3>>, Vec<Agent<MemoryTransport>>, MemoryBus) {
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
    for (a, m) in agents.iter_mut().zip(&meas) {
        a.engage(0.0, *m).unwrap();
    }
    for a in agents.iter_mut() {
        a.receive();
        a.evaluate_engaged(0.0, &plan).unwrap();
    }
    let mut track = Vec::new();
    let mut t = 0.0;
    for _ in 0..(SECONDS / TICK_S) as usize {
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
        for exchange in 0..5 {
            for a in agents.iter_mut() {
                a.receive();
            }
            for a in agents.iter_mut() {
                let done = a.exchange().unwrap();
                assert_eq!(done, exchange == 4);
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

#[test]
fn four_agents_without_delay_fly_the_centralised_trajectories() {
    let central = centralised();
    let (dec, agents, _) = decentralised([Inbound::PERFECT; 4]);
    let mut worst: f64 = 0.0;
    for (c, d) in central.iter().zip(&dec) {
        for (pc, pd) in c.iter().zip(d) {
            worst = worst.max((pc - pd).norm());
        }
    }
    eprintln!("largest distance to the centralised trajectory: {worst:.3e} m");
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

#[test]
fn one_agent_hearing_late_and_lossy_still_converges() {
    let degraded = Inbound {
        delay_s: 0.02,
        loss: 0.1,
        seed: 18,
    };
    let (dec, agents, bus) = decentralised([
        degraded,
        Inbound::PERFECT,
        Inbound::PERFECT,
        Inbound::PERFECT,
    ]);
    let settled = (40.0 / TICK_S) as usize;
    let worst = dec[settled..]
        .iter()
        .map(|p| formation_error_m(p))
        .fold(0.0, f64::max);
    let start = formation_error_m(&dec[0]);
    eprintln!(
        "formation error (truth): {start:.3} m at the start, {worst:.4} m at worst over 40-60 s"
    );
    assert!(worst < 0.05, "{worst} m");
    // The degradation happened: agent 0 lost about a tenth of its inbound messages, and used
    // states a tick old (the others' states reach it only on the next tick).
    let (passed, lost) = bus.counts(agents[0].transport().index());
    let fraction = lost as f64 / (passed + lost) as f64;
    assert!((0.08..0.12).contains(&fraction), "lost {fraction}");
}
