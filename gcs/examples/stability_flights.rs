//! The comparison of docs/stability.md §4: where the linearisation of `gcs::law::stability`
//! puts the onsets of instability, with vehicle-sim's own plants and with the check's, against
//! lockstep flights on either side. Run:
//! `cargo run --release -p gcs --example stability_flights` (a few seconds).
//!
//! Each flight is the service's control tick in lockstep with vehicle-sim
//! (gcs/tests/support/lockstep.rs): Table I's square from its initial positions on the paper
//! airframe at 50 Hz (config/demo.toml), or config/px4-sitl.toml's formation hovering on the
//! px4-sih airframe, for 60 s of law time, kicked at 10 s by a 1 m jump of uav2's position
//! estimate for 0.5 s: the service engages with each vehicle's error in `θ`
//! (docs/design.md §8), which excites the formation modes far less than a kick does.

#[path = "../tests/support/mod.rs"]
mod support;

use gcs::law::stability::{self, PlantModel};
use gcs::law::{DisturbanceModel, Edge, FormationGraph, Gains, ObserverConfig, VehicleModel};
use gcs::service::Config;
use support::lockstep::{px4_sih_hover, LockstepFlight};
use vehicle_sim::{SimConfig, VehicleSpec};

const PX4_SITL: &str = include_str!("../../config/px4-sitl.toml");

/// vehicle-sim's plant for `spec`, the sample half a tick old and the setpoint flown 0.7 tick
/// after it (the lockstep's telemetry at the control rate, one 4 ms physics step of uplink).
fn sim_plant(spec: &VehicleSpec) -> PlantModel {
    let a = &spec.airframe;
    let g = &spec.rate_gains;
    let inertia = a.params.inertia_kgm2.diagonal();
    PlantModel {
        rate_p_per_s: g.p.into(),
        rate_i_per_s2: g.i.into(),
        rate_d: g.d.into(),
        torque_tau_s: a.motor_tau_s,
        thrust_tau_s: a.motor_tau_s,
        drag_per_s: a.drag_n_per_mps / a.params.mass_kg,
        angular_drag_per_s: (inertia.map(|i| a.angular_drag_nm_per_radps / i)).into(),
        measurement_age_ticks: 0.5,
        setpoint_delay_ticks: 0.7,
        sub_step_s: 0.002,
    }
}

fn stable(
    g: &Gains,
    m: &VehicleModel,
    o: Option<&ObserverConfig>,
    p: &PlantModel,
    rate_hz: f64,
    mus: &[f64],
) -> bool {
    mus.iter().all(|&mu| {
        stability::modal_spectrum(g, m, o, p, rate_hz, mu)
            .map(|z| z.iter().all(|z| z.norm() < 1.0))
            .unwrap_or(false)
    })
}

/// The first value, up from `from` by 1 %, where `ok` fails.
fn onset(from: f64, ok: impl Fn(f64) -> bool) -> f64 {
    let mut v = from;
    while ok(v * 1.01) && v < 1e4 {
        v *= 1.01;
    }
    v * 1.005
}

fn uniform(cfg: &mut Config, k: f64) {
    let edges = cfg.graph.edges().iter().map(|e| Edge { k, ..*e }).collect();
    cfg.graph = FormationGraph::new(
        cfg.graph.names().to_vec(),
        cfg.graph.offsets().to_vec(),
        edges,
    )
    .unwrap();
}

/// Worst formation error over law time 30-60 s, and largest yaw rate over 50-60 s.
fn fly(cfg: Config, sim: SimConfig) -> (f64, f64) {
    let mut f = LockstepFlight::new(cfg, sim);
    f.engage(5.0);
    f.run_until(10.0, |_| {});
    f.downlink.position_jump_m[1] = nalgebra::Vector3::new(1.0, 0.0, 0.0);
    f.run_until(10.5, |_| {});
    f.downlink.position_jump_m[1] = nalgebra::Vector3::zeros();
    let (mut fe, mut yaw): (f64, f64) = (0.0, 0.0);
    f.run_until(60.0, |f| {
        let t = f.t_law_s().unwrap();
        if t > 30.0 {
            fe = fe.max(f.formation_error_m());
        }
        if t > 50.0 {
            for v in f.truth() {
                yaw = yaw.max(v.w_frd_radps.z.abs());
            }
        }
    });
    (fe, yaw)
}

fn paper_sim() -> SimConfig {
    let mut sim = SimConfig::paper(4).unwrap();
    sim.ready_delay_s = 0.2;
    sim
}

fn main() {
    let ramp = ObserverConfig {
        bandwidth_radps: 9.0,
        max_mps2: 2.5,
        model: DisturbanceModel::Ramp,
        rate_feedforward: false,
    };
    let default = PlantModel::default();

    let demo = support::demo_config_ephemeral();
    let paper = sim_plant(&paper_sim().vehicles[0]);
    let m = &demo.models()[0];
    let square = |k: f64| [k, 3.0 * k, 4.0 * k];
    println!("Table I's square, paper airframe, 50 Hz: every edge at k");
    for (label, o) in [
        ("without the estimate", None),
        ("ramp model 9 rad/s", Some(ramp)),
    ] {
        let on = |p: &PlantModel| {
            onset(0.5, |k| {
                stable(&demo.gains, m, o.as_ref(), p, 50.0, &square(k))
            })
        };
        println!(
            "  {label}: onset with the airframe's plant k = {:.2}, with the check's plant {:.2}, \
             with it {}x slower {:.2}",
            on(&paper),
            on(&default),
            stability::MARGIN,
            on(&default.slowed(stability::MARGIN))
        );
        for k in [3.0, 6.0, 8.0, 12.0, 14.0, 16.0, 18.0, 20.0] {
            let mut cfg = demo.clone();
            cfg.observer = o;
            uniform(&mut cfg, k);
            let (fe, _) = fly(cfg, paper_sim());
            println!("    flown at k = {k}: worst formation error 30-60 s {fe:.4} m");
        }
    }

    let px4 = Config::parse(PX4_SITL).unwrap();
    let sih = sim_plant(&px4_sih_hover(1).vehicles[0]);
    let m = &px4.models()[0];
    println!("px4-sitl.toml's formation, px4-sih airframe, 100 Hz: every edge at k");
    for (label, o) in [
        ("without the estimate", None),
        ("ramp model 9 rad/s (shipped)", px4.observer),
    ] {
        let on = |p: &PlantModel| {
            onset(0.5, |k| {
                stable(&px4.gains, m, o.as_ref(), p, 100.0, &square(k))
            })
        };
        println!(
            "  {label}: onset with the airframe's plant k = {:.2}, with the check's plant {:.2}, \
             with it {}x slower {:.2}",
            on(&sih),
            on(&default),
            stability::MARGIN,
            on(&default.slowed(stability::MARGIN))
        );
        for k in [3.0, 6.0, 10.0, 15.0, 20.0, 25.0, 30.0] {
            let mut cfg = px4.clone();
            cfg.observer = o;
            uniform(&mut cfg, k);
            let (fe, _) = fly(cfg, px4_sih_hover(4));
            println!("    flown at k = {k}: worst formation error 30-60 s {fe:.4} m");
        }
    }

    println!("px4-sitl.toml's formation without the estimate, px4-sih airframe: k_beta");
    for rate_hz in [25.0, 50.0, 100.0] {
        let on = |p: &PlantModel| {
            onset(5.0, |kb| {
                let g = Gains {
                    k_beta: kb,
                    ..px4.gains
                };
                stable(&g, m, None, p, rate_hz, &[0.0])
            })
        };
        println!(
            "  {rate_hz} Hz: onset with the airframe's plant k_beta = {:.2}, with the check's \
             plant {:.2}, with it {}x slower {:.2}",
            on(&sih),
            on(&default),
            stability::MARGIN,
            on(&default.slowed(stability::MARGIN))
        );
        for kb in [15.0, 20.0, 25.0, 30.0, 35.0] {
            let mut cfg = px4.clone();
            cfg.rate_hz = rate_hz;
            cfg.telemetry_rate_hz = rate_hz;
            cfg.observer = None;
            cfg.gains.k_beta = kb;
            let (_, yaw) = fly(cfg, px4_sih_hover(4));
            println!("    flown at k_beta = {kb}: largest yaw rate 50-60 s {yaw:.2e} rad/s");
        }
    }
}
