//! The lockstep API through its public surface: the command handshake over in-memory links,
//! bit-identical repeat runs (with noise, impairments and faults drawing random numbers), NaN
//! velocity fields that change nothing but the velocity fields, system ids of a large fleet, and
//! the shortcut into OFFBOARD.

use mavlink::dialects::common::{
    AttitudeTargetTypemask, MavCmd, MavMessage, COMMAND_LONG_DATA, PARAM_REQUEST_READ_DATA,
    SET_ATTITUDE_TARGET_DATA,
};
use mavlink::MessageData;
use vehicle_sim::frame::{self, FrameHeader, RxCounters};
use vehicle_sim::lockstep::Lockstep;
use vehicle_sim::{Fault, Impairment, SimConfig, VehicleTruth, VelocityFields};

/// The ground station's side: encodes what it sends as system 255, component 190.
struct Gcs {
    seq: u8,
}

impl Gcs {
    fn frame<D: MessageData>(&mut self, msg: &D) -> Vec<u8> {
        let mut out = Vec::new();
        let header = FrameHeader {
            system_id: 255,
            component_id: 190,
            sequence: self.seq,
        };
        self.seq = self.seq.wrapping_add(1);
        frame::encode(&mut out, header, msg);
        out
    }
}

fn command(cmd: MavCmd, target: u8, p: [f32; 3]) -> COMMAND_LONG_DATA {
    COMMAND_LONG_DATA {
        command: cmd,
        param1: p[0],
        param2: p[1],
        param3: p[2],
        target_system: target,
        target_component: 1,
        ..COMMAND_LONG_DATA::default()
    }
}

fn rates_setpoint(target: u8, thrust: f32) -> SET_ATTITUDE_TARGET_DATA {
    SET_ATTITUDE_TARGET_DATA {
        time_boot_ms: 0,
        q: [1.0, 0.0, 0.0, 0.0],
        body_roll_rate: 0.0,
        body_pitch_rate: 0.0,
        body_yaw_rate: 0.0,
        thrust,
        target_system: target,
        target_component: 1,
        type_mask: AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE,
    }
}

/// Every message drained, as (vehicle, sender header, message).
fn drain_messages(sim: &mut Lockstep) -> Vec<(usize, FrameHeader, MavMessage)> {
    let mut got = Vec::new();
    let mut rx = RxCounters::default();
    sim.drain_outgoing(|v, d| {
        frame::for_each_frame(d, &mut rx, |f| {
            if let Ok(m) = frame::parse(&f) {
                got.push((v, f.header, m));
            }
        })
    });
    got
}

fn paper_config() -> SimConfig {
    let mut cfg = SimConfig::paper(4).unwrap();
    cfg.ready_delay_s = 0.2;
    cfg
}

#[test]
fn commands_are_acknowledged_through_deliver_and_drain_outgoing() {
    let mut sim = Lockstep::new(paper_config()).unwrap();
    let mut gcs = Gcs { seq: 0 };
    sim.step_until(0.3);
    drain_messages(&mut sim);
    let sp = gcs.frame(&rates_setpoint(2, 0.46));
    sim.deliver(1, &sp).unwrap();
    let mode = gcs.frame(&command(MavCmd::MAV_CMD_DO_SET_MODE, 2, [1.0, 6.0, 0.0]));
    sim.deliver(1, &mode).unwrap();
    let arm = gcs.frame(&command(
        MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
        2,
        [1.0, 0.0, 0.0],
    ));
    sim.deliver(1, &arm).unwrap();
    let acks: Vec<_> = drain_messages(&mut sim)
        .into_iter()
        .filter_map(|(v, h, m)| match m {
            MavMessage::COMMAND_ACK(a) => Some((v, h.system_id, a.command, a.result as u8)),
            _ => None,
        })
        .collect();
    assert_eq!(
        acks,
        vec![
            (1, 2, MavCmd::MAV_CMD_DO_SET_MODE, 0),
            (1, 2, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, 0)
        ]
    );
    sim.deliver(1, &sp).unwrap();
    sim.step();
    let t = sim.vehicle_truth(1).unwrap();
    assert!(t.armed && t.main_mode == 6 && !t.frozen, "{t:?}");
    assert!(sim
        .truth()
        .iter()
        .enumerate()
        .all(|(i, t)| i == 1 || t.frozen));
    assert!(sim.deliver(4, &sp).is_err(), "no vehicle 4");
}

/// Every truth snapshot of a flight, and every datagram drained as (vehicle, bytes).
type Flight = (Vec<Vec<VehicleTruth>>, Vec<(usize, Vec<u8>)>);

/// One lockstep flight of the paper scenario with everything that draws random numbers switched
/// on.
fn noisy_flight(velocity_fields: VelocityFields) -> Flight {
    let mut cfg = paper_config();
    cfg.velocity_fields = velocity_fields;
    cfg.noise.position_std_m = 0.05;
    cfg.noise.attitude_std_rad = 0.01;
    cfg.noise.rate_std_radps = 0.02;
    let link = Impairment {
        loss: 0.1,
        latency_s: 0.02,
        jitter_s: 0.01,
        duplicate: 0.05,
    };
    cfg.uplink = link;
    cfg.downlink = link;
    cfg.wind.gust_std_mps = 0.5;
    cfg.faults.push(vehicle_sim::ScheduledFault {
        at_s: 1.0,
        fault: Fault::LinkCut {
            vehicle: 3,
            duration_s: Some(0.5),
        },
    });
    for v in &mut cfg.vehicles {
        v.airframe.drag_n_per_mps = 0.3;
    }
    let mut sim = Lockstep::new(cfg).unwrap();
    let mut gcs = Gcs { seq: 0 };
    let mut truth = Vec::new();
    let mut bytes = Vec::new();
    while sim.t_s() < 3.0 {
        if sim.steps().is_multiple_of(5) {
            for v in 0..4 {
                let sp = gcs.frame(&rates_setpoint(v as u8 + 1, 0.46));
                sim.deliver(v, &sp).unwrap();
            }
        }
        // Retried as MAVSDK does: the uplink loses a tenth of the datagrams.
        if (100..=160).contains(&sim.steps()) && sim.steps().is_multiple_of(10) {
            for v in 0..4 {
                let id = v as u8 + 1;
                let mode = gcs.frame(&command(MavCmd::MAV_CMD_DO_SET_MODE, id, [1.0, 6.0, 0.0]));
                sim.deliver(v, &mode).unwrap();
                let arm = gcs.frame(&command(
                    MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
                    id,
                    [1.0, 0.0, 0.0],
                ));
                sim.deliver(v, &arm).unwrap();
            }
        }
        sim.step();
        truth.push(sim.truth().to_vec());
        sim.drain_outgoing(|v, d| bytes.push((v, d.to_vec())));
    }
    (truth, bytes)
}

#[test]
fn the_same_configuration_and_inputs_give_bit_identical_truth_and_bytes() {
    let (truth_a, bytes_a) = noisy_flight(VelocityFields::Real);
    let (truth_b, bytes_b) = noisy_flight(VelocityFields::Real);
    assert!(
        truth_a.last().unwrap().iter().all(|t| t.armed && !t.frozen),
        "the flight happened"
    );
    assert!(bytes_a.len() > 1000, "{} datagrams", bytes_a.len());
    assert_eq!(truth_a.len(), truth_b.len());
    for (a, b) in truth_a.iter().zip(&truth_b) {
        for (ta, tb) in a.iter().zip(b) {
            let bits = |t: &VehicleTruth| {
                let q = t.q.quaternion();
                [
                    t.p_ned_m.x,
                    t.p_ned_m.y,
                    t.p_ned_m.z,
                    t.v_ned_mps.x,
                    t.v_ned_mps.y,
                    t.v_ned_mps.z,
                    q.w,
                    q.i,
                    q.j,
                    q.k,
                    t.w_frd_radps.x,
                    t.w_frd_radps.y,
                    t.w_frd_radps.z,
                    t.thrust_n,
                ]
                .map(f64::to_bits)
            };
            assert_eq!(bits(ta), bits(tb), "truth differs at {} s", ta.t_s);
            assert_eq!(ta, tb);
        }
    }
    assert!(bytes_a == bytes_b, "the drained datagrams differ");
}

/// LOCAL_POSITION_NED of every datagram, and every other datagram's bytes.
type Split = (Vec<(usize, [u32; 4], [f32; 3])>, Vec<(usize, Vec<u8>)>);

fn split_local_position(bytes: &[(usize, Vec<u8>)]) -> Split {
    let mut positions = Vec::new();
    let mut others = Vec::new();
    for (v, d) in bytes {
        let mut rx = RxCounters::default();
        let mut position = None;
        frame::for_each_frame(d, &mut rx, |f| {
            if let Ok(MavMessage::LOCAL_POSITION_NED(p)) = frame::parse(&f) {
                let xyz = [p.time_boot_ms, p.x.to_bits(), p.y.to_bits(), p.z.to_bits()];
                position = Some((*v, xyz, [p.vx, p.vy, p.vz]));
            }
        });
        match position {
            Some(p) => positions.push(p),
            None => others.push((*v, d.clone())),
        }
    }
    (positions, others)
}

#[test]
fn nan_velocity_fields_change_the_velocity_fields_and_nothing_else() {
    let (truth_real, bytes_real) = noisy_flight(VelocityFields::Real);
    let (truth_nan, bytes_nan) = noisy_flight(VelocityFields::Nan);
    assert_eq!(truth_real, truth_nan, "the flights are the same");
    let (pos_real, other_real) = split_local_position(&bytes_real);
    let (pos_nan, other_nan) = split_local_position(&bytes_nan);
    assert!(
        pos_real.len() > 400,
        "{} LOCAL_POSITION_NED",
        pos_real.len()
    );
    assert_eq!(pos_real.len(), pos_nan.len());
    for (r, n) in pos_real.iter().zip(&pos_nan) {
        assert_eq!(
            (r.0, r.1),
            (n.0, n.1),
            "vehicle, time and x, y, z bit for bit"
        );
        assert!(
            n.2.iter().all(|v| v.is_nan()),
            "NaN velocity fields: {:?}",
            n.2
        );
        assert!(
            r.2.iter().all(|v| v.is_finite()),
            "real velocity fields: {:?}",
            r.2
        );
    }
    assert!(
        pos_real.iter().any(|r| r.2.iter().any(|v| *v != 0.0)),
        "the real run publishes a moving vehicle's velocity"
    );
    assert!(
        other_real == other_nan,
        "every other datagram is byte-identical"
    );
}

#[test]
fn a_thousand_vehicles_publish_ids_in_1_to_254_that_wrap_at_254() {
    let mut cfg = SimConfig::ground(1000);
    cfg.ready_delay_s = 0.0;
    let mut sim = Lockstep::new(cfg).unwrap();
    sim.step_until(1.1);
    let mut heartbeat_ids = vec![None; 1000];
    for (v, h, m) in drain_messages(&mut sim) {
        if let MavMessage::HEARTBEAT(_) = m {
            heartbeat_ids[v] = Some(h.system_id);
        }
    }
    let ids: Vec<u8> = heartbeat_ids
        .iter()
        .map(|id| id.expect("every vehicle sent a HEARTBEAT"))
        .collect();
    assert!(
        ids.iter().all(|id| (1..=254).contains(id)),
        "an id outside 1..=254"
    );
    assert_eq!((ids[0], ids[253], ids[254], ids[999]), (1, 254, 1, 238));
    for (i, t) in sim.truth().iter().enumerate() {
        assert_eq!(t.system_id, ids[i]);
    }
    let mut gcs = Gcs { seq: 0 };
    let read = PARAM_REQUEST_READ_DATA {
        param_index: -1,
        target_system: 1,
        target_component: 1,
        param_id: "MAV_SYS_ID".into(),
    };
    sim.deliver(254, &gcs.frame(&read)).unwrap();
    let value = drain_messages(&mut sim)
        .into_iter()
        .find_map(|(v, _, m)| match m {
            MavMessage::PARAM_VALUE(p) if v == 254 => Some(p.param_value.to_bits()),
            _ => None,
        })
        .expect("vehicle 254 answers as system 1");
    assert_eq!(
        value, 1,
        "MAV_SYS_ID of vehicle 254, an int32 sent byte-wise"
    );
}

#[test]
fn arm_offboard_skips_the_handshake_but_needs_a_setpoint() {
    let mut sim = Lockstep::new(paper_config()).unwrap();
    let mut gcs = Gcs { seq: 0 };
    let e = sim.arm_offboard(0).unwrap_err();
    assert!(e.to_string().contains("SET_ATTITUDE_TARGET"), "{e}");
    sim.deliver(0, &gcs.frame(&rates_setpoint(1, 0.46)))
        .unwrap();
    sim.arm_offboard(0).unwrap();
    sim.step();
    let t = sim.vehicle_truth(0).unwrap();
    assert!(t.armed && t.main_mode == 6 && !t.frozen, "{t:?}");
    assert!(sim.arm_offboard(9).is_err());
}

#[test]
fn an_injected_link_cut_silences_the_drained_output_until_it_ends() {
    let mut cfg = paper_config();
    cfg.vehicles.truncate(1);
    let mut sim = Lockstep::new(cfg).unwrap();
    sim.step_until(0.5);
    assert!(!drain_messages(&mut sim).is_empty());
    sim.inject(Fault::LinkCut {
        vehicle: 0,
        duration_s: Some(0.4),
    })
    .unwrap();
    sim.step_until(0.85);
    assert!(drain_messages(&mut sim).is_empty(), "silent while cut");
    sim.step_until(1.5);
    assert!(!drain_messages(&mut sim).is_empty(), "back after the cut");
    assert!(sim
        .inject(Fault::LinkCut {
            vehicle: 0,
            duration_s: Some(f64::NAN)
        })
        .is_err());
    assert!(sim.set_param(Some(0), "COM_OF_LOSS_T", 99.0).is_err());
    sim.set_param(Some(0), "COM_OF_LOSS_T", 0.5).unwrap();
}

#[test]
fn a_lockstep_simulator_can_move_to_another_thread() {
    fn assert_send<T: Send + 'static>(_: &T) {}
    let sim = Lockstep::new(paper_config()).unwrap();
    assert_send(&sim);
    let t = std::thread::spawn(move || {
        let mut sim = sim;
        sim.step();
        sim.t_s()
    })
    .join()
    .unwrap();
    assert!(t > 0.0);
}

/// `noise.position_drift_*` makes LOCAL_POSITION_NED wander from the truth as an estimator does:
/// the published minus the true position has the configured std per axis (down its own) and
/// the correlation `(1 + lag/τ) exp(−lag/τ)` of a second-order Gauss-Markov process; the truth
/// stays exact.
#[test]
fn position_drift_has_the_configured_spread_and_correlation_time() {
    let mut cfg = paper_config();
    cfg.noise.position_drift_std_m = 0.05;
    cfg.noise.position_drift_down_std_m = 0.1;
    cfg.noise.position_drift_tau_s = 0.5;
    let mut sim = Lockstep::new(cfg).unwrap();
    let start: Vec<_> = sim.truth().iter().map(|t| t.p_ned_m).collect();
    // errors[vehicle] = one published-minus-true sample every 0.1 s.
    let mut errors = vec![Vec::new(); 4];
    let mut t_next = 1.0;
    while sim.t_s() < 120.0 {
        sim.step();
        let msgs = drain_messages(&mut sim);
        if sim.t_s() < t_next {
            continue;
        }
        for (v, _, m) in msgs {
            if let MavMessage::LOCAL_POSITION_NED(p) = m {
                if errors[v].len() as f64 * 0.1 + 1.0 <= sim.t_s() {
                    let truth = sim.truth()[v].local_p_ned_m();
                    errors[v].push([
                        p.x as f64 - truth.x,
                        p.y as f64 - truth.y,
                        p.z as f64 - truth.z,
                    ]);
                }
            }
        }
        t_next = 1.0 + errors.iter().map(Vec::len).min().unwrap() as f64 * 0.1;
    }
    for (t, p0) in sim.truth().iter().zip(&start) {
        assert_eq!(t.p_ned_m, *p0, "the truth moved (the vehicles are frozen)");
    }
    for (axis, want) in [0.05, 0.05, 0.1].into_iter().enumerate() {
        let xs: Vec<Vec<f64>> = errors
            .iter()
            .map(|e| e.iter().map(|s| s[axis]).collect())
            .collect();
        let n: usize = xs.iter().map(Vec::len).sum();
        let var = xs.iter().flatten().map(|x| x * x).sum::<f64>() / n as f64;
        let std = var.sqrt();
        assert!(
            (std - want).abs() < 0.15 * want,
            "axis {axis}: std {std} m, configured {want}"
        );
        // Lag 5 samples = 0.5 s = τ: correlation 2/e.
        let lagged: f64 = xs
            .iter()
            .map(|x| x.windows(6).map(|w| w[0] * w[5]).sum::<f64>())
            .sum();
        let pairs: usize = xs.iter().map(|x| x.len() - 5).sum();
        let rho = lagged / pairs as f64 / var;
        eprintln!("axis {axis}: {n} samples, std {std:.4} m, correlation over τ {rho:.3}");
        assert!(
            (rho - 2.0 * (-1.0f64).exp()).abs() < 0.1,
            "axis {axis}: correlation {rho} over τ, expected 2/e"
        );
    }
}
