//! The simulator started in-process (as the gcs crate does), driven over real UDP sockets on
//! 127.0.0.1. Every socket is OS-chosen (port 0), so these tests never collide with each other
//! or with anything else running.

use std::net::{Ipv4Addr, SocketAddr, UdpSocket};
use std::time::{Duration, Instant};

use mavlink::dialects::common::{
    AttitudeTargetTypemask, MavMessage, COMMAND_LONG_DATA, SET_ATTITUDE_TARGET_DATA,
};
use mavlink::MessageData;
use nalgebra::Vector3;
use vehicle_sim::frame::{self, FrameHeader, RxCounters};
use vehicle_sim::{Fault, PortScheme, SimConfig, Simulator};

/// A minimal ground station on an OS-chosen port.
struct Gcs {
    sock: UdpSocket,
    seq: u8,
}

impl Gcs {
    fn new() -> Self {
        let sock = UdpSocket::bind((Ipv4Addr::LOCALHOST, 0)).unwrap();
        sock.set_read_timeout(Some(Duration::from_millis(20)))
            .unwrap();
        Self { sock, seq: 0 }
    }

    fn addr(&self) -> SocketAddr {
        self.sock.local_addr().unwrap()
    }

    fn send<D: MessageData>(&mut self, msg: &D, to: SocketAddr) {
        let mut out = Vec::new();
        frame::encode(
            &mut out,
            FrameHeader {
                system_id: 255,
                component_id: 190,
                sequence: self.seq,
            },
            msg,
        );
        self.seq = self.seq.wrapping_add(1);
        self.sock.send_to(&out, to).unwrap();
    }

    /// Everything received within `window`.
    fn collect(&self, window: Duration) -> Vec<(FrameHeader, MavMessage)> {
        let end = Instant::now() + window;
        let mut got = Vec::new();
        let mut buf = [0u8; 2048];
        let mut rx = RxCounters::default();
        while Instant::now() < end {
            if let Ok((n, _)) = self.sock.recv_from(&mut buf) {
                frame::for_each_frame(&buf[..n], &mut rx, |f| {
                    if let Ok(m) = frame::parse(&f) {
                        got.push((f.header, m));
                    }
                });
            }
        }
        got
    }
}

fn config_for(mut cfg: SimConfig, gcs: &Gcs) -> SimConfig {
    cfg.ports = PortScheme {
        onboard_remotes: Some(vec![gcs.addr(); cfg.vehicles.len()]),
        ..PortScheme::ephemeral(0)
    };
    cfg.ready_delay_s = 0.2;
    cfg
}

fn command(command: u16, p1: f32, p2: f32, p3: f32) -> COMMAND_LONG_DATA {
    COMMAND_LONG_DATA {
        command: mav_cmd(command),
        param1: p1,
        param2: p2,
        param3: p3,
        target_system: 1,
        target_component: 1,
        ..COMMAND_LONG_DATA::default()
    }
}

fn mav_cmd(id: u16) -> mavlink::dialects::common::MavCmd {
    use mavlink::dialects::common::MavCmd;
    match id {
        176 => MavCmd::MAV_CMD_DO_SET_MODE,
        400 => MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
        _ => panic!("command {id} not used here"),
    }
}

#[test]
fn pacing_keeps_simulated_time_within_one_percent_of_wall_time_over_ten_seconds() {
    let gcs = Gcs::new();
    let sim = Simulator::spawn(config_for(SimConfig::ground(4), &gcs)).unwrap();
    assert!(sim.wait_for_sim_time(0.5, Duration::from_secs(5)));
    let (sim0, wall0) = (sim.sim_time_s(), Instant::now());
    std::thread::sleep(Duration::from_secs(10));
    let (sim1, wall1) = (sim.sim_time_s(), Instant::now());
    let wall = (wall1 - wall0).as_secs_f64();
    let ratio = (sim1 - sim0) / wall;
    assert!(
        (ratio - 1.0).abs() < 0.01,
        "simulated {:.4} s in {wall:.4} s",
        sim1 - sim0
    );
    let report = sim.stop().unwrap();
    assert_eq!(report.slips, 0, "{report}");
}

#[test]
fn the_paper_vehicle_is_held_until_flown_in_offboard_then_released_with_its_velocity() {
    let mut gcs = Gcs::new();
    let cfg = config_for(SimConfig::paper(1).unwrap(), &gcs);
    let thrust = (3.0 * 9.8 / cfg.vehicles[0].airframe.params.thrust_max_n) as f32;
    let sim = Simulator::spawn(cfg).unwrap();
    let to = sim.endpoints()[0].onboard_local;
    let p0 = Vector3::new(14.0, 0.0, 2.0);
    let v0 = Vector3::new(-0.1, 0.9, -0.1);

    let setpoint = SET_ATTITUDE_TARGET_DATA {
        time_boot_ms: 0,
        q: [1.0, 0.0, 0.0, 0.0],
        body_roll_rate: 0.0,
        body_pitch_rate: 0.0,
        body_yaw_rate: 0.0,
        thrust,
        target_system: 1,
        target_component: 1,
        type_mask: AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE,
    };
    let start = Instant::now();
    while start.elapsed() < Duration::from_millis(1500) {
        gcs.send(&setpoint, to);
        std::thread::sleep(Duration::from_millis(20));
    }
    let before = sim.vehicle_truth(0).unwrap();
    assert!(before.frozen && !before.armed);
    assert_eq!(before.p_ned_m, p0);
    assert_eq!(before.v_ned_mps, v0);

    gcs.send(&command(176, 1.0, 6.0, 0.0), to);
    gcs.send(&setpoint, to);
    gcs.send(&command(400, 1.0, 0.0, 0.0), to);
    let mut acks = Vec::new();
    let until = Instant::now() + Duration::from_millis(600);
    while Instant::now() < until {
        gcs.send(&setpoint, to);
        for (h, m) in gcs.collect(Duration::from_millis(20)) {
            if let MavMessage::COMMAND_ACK(a) = m {
                assert_eq!(h.system_id, 1);
                acks.push((a.command as u16, a.result as u8));
            }
        }
    }
    assert_eq!(acks, vec![(176, 0), (400, 0)], "both accepted");

    let t_release = sim.vehicle_truth(0).unwrap();
    assert!(!t_release.frozen && t_release.armed && t_release.main_mode == 6);
    let until = Instant::now() + Duration::from_millis(500);
    while Instant::now() < until {
        gcs.send(&setpoint, to);
        std::thread::sleep(Duration::from_millis(20));
    }
    let later = sim.vehicle_truth(0).unwrap();
    // Hover thrust and zero rates: the vehicle coasts on its initial velocity.
    let dt = later.t_s - t_release.t_s;
    let moved = later.p_ned_m - t_release.p_ned_m;
    assert!(
        (later.v_ned_mps - v0).norm() < 0.02,
        "v {}",
        later.v_ned_mps
    );
    assert!((moved - v0 * dt).norm() < 0.02, "moved {moved} in {dt} s");
}

#[test]
fn an_injected_link_cut_silences_the_vehicle_and_then_it_comes_back() {
    let gcs = Gcs::new();
    let sim = Simulator::spawn(config_for(SimConfig::ground(1), &gcs)).unwrap();
    assert!(!gcs.collect(Duration::from_millis(600)).is_empty());
    sim.inject(Fault::LinkCut {
        vehicle: 0,
        duration_s: Some(1.0),
    })
    .unwrap();
    std::thread::sleep(Duration::from_millis(50));
    // What was sent before the cut took effect may still wait in our socket.
    gcs.collect(Duration::from_millis(30));
    assert!(
        gcs.collect(Duration::from_millis(600)).is_empty(),
        "silent while cut"
    );
    std::thread::sleep(Duration::from_millis(400));
    assert!(
        !gcs.collect(Duration::from_millis(500)).is_empty(),
        "back after the cut"
    );
    assert!(sim.inject(Fault::LinkRestore { vehicle: 5 }).is_err());
}
