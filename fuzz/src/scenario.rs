//! `scenario_parse`: TOML text through `vehicle_sim::scenario::parse_file`, what
//! `vehicle-sim --scenario-file` reads. Invariants: no panic; a refusal names the field at fault
//! (a key of the file, the entry it is in, or the line of a TOML syntax error); an accepted
//! scenario passes the simulator's own checks of each vehicle (`validate_spec`) and of the run
//! (`SimConfig::validate_simulation`), and a small one flies 0.2 s in lockstep with a finite
//! state: nothing the parser accepts makes the simulator fail later.

use vehicle_sim::scenario::{parse_file, validate_spec};
use vehicle_sim::{Lockstep, SimConfig};

/// What a refusal may name: the file's keys (vehicle-sim/scenarios/example.toml), its entries,
/// the place of a syntax error, or the file as a whole (a problem no line holds).
const NAMES: &[&str] = &[
    "line ",
    "the file: ",
    "vehicle",
    "fault",
    "wind",
    "defaults",
    "local_origin",
    "airframe",
    "preset",
    "mass_kg",
    "inertia",
    "thrust_max_n",
    "torque_max_nm",
    "motor_tau_s",
    "drag_n_per_mps",
    "angular_drag",
    "ground",
    "gravity_mps2",
    "rate_p",
    "rate_i",
    "rate_d",
    "rate_ff",
    "position_ned_m",
    "velocity_ned_mps",
    "yaw_deg",
    "rates_radps",
    "origin_ned_m",
    "frozen_until_offboard",
    "armed",
    "mode",
    "kind",
    "at_s",
    "duration_s",
    "field",
];

/// Lockstep flights are only tried on scenarios this small (each input must stay cheap).
const MAX_FLOWN_VEHICLES: usize = 8;

pub fn scenario_parse(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let file = match parse_file(text) {
        Err(e) => {
            assert!(
                NAMES.iter().any(|n| e.contains(n)),
                "a refusal that names no field: {e:?}"
            );
            return;
        }
        Ok(f) => f,
    };
    for (i, spec) in file.vehicles.iter().enumerate() {
        if let Err(e) = validate_spec(spec, &format!("vehicle {i}")) {
            panic!("accepted by parse_file, refused by validate_spec: {e}");
        }
    }
    let n = file.vehicles.len();
    let cfg = SimConfig {
        vehicles: file.vehicles,
        wind: file.wind.unwrap_or_default(),
        faults: file.faults,
        ..SimConfig::default()
    };
    if let Err(e) = cfg.validate_simulation() {
        panic!("accepted by parse_file, refused by validate_simulation: {e}");
    }
    if n > MAX_FLOWN_VEHICLES {
        return;
    }
    let mut sim = match Lockstep::new(cfg) {
        Ok(s) => s,
        Err(e) => panic!("accepted by parse_file, refused by Lockstep::new: {e:#}"),
    };
    sim.step_until(0.2);
    for t in sim.truth() {
        assert!(
            t.p_ned_m
                .iter()
                .chain(t.v_ned_mps.iter())
                .all(|x| x.is_finite())
                && t.q.coords.iter().all(|x| x.is_finite()),
            "vehicle {} has a non-finite state after 0.2 s: {t:?}",
            t.index
        );
    }
}
