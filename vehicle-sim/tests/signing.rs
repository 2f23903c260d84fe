//! MAVLink 2 signing as a vehicle with a key does it: forged setpoints and commands (unsigned,
//! or signed with another key) and replayed signed frames never act on the vehicle and are
//! counted; correctly signed ones do; what the vehicle sends is signed; SETUP_SIGNING provisions
//! and rotates the key, and the key outlives the simulator process through its state directory;
//! a key file others may read is refused by name and mode. Lockstep where no socket is needed,
//! the `vehicle-sim` binary (two processes in turn, OS-chosen ports) for the restart.

use std::fs;
use std::io::{BufRead, BufReader};
use std::net::{Ipv4Addr, SocketAddr, UdpSocket};
use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use mavlink::dialects::common::{
    AttitudeTargetTypemask, MavCmd, MavMessage, MavResult, COMMAND_LONG_DATA, SETUP_SIGNING_DATA,
    SET_ATTITUDE_TARGET_DATA,
};
use mavlink::MessageData;
use vehicle_sim::frame::{self, FrameHeader, RxCounters};
use vehicle_sim::lockstep::Lockstep;
use vehicle_sim::signing::{self, SecretKey, SigningConfig, Verdict, KEY_LEN};
use vehicle_sim::SimConfig;

const KEY: [u8; KEY_LEN] = [0x5a; KEY_LEN];
const WRONG_KEY: [u8; KEY_LEN] = [0xa5; KEY_LEN];
/// Signing timestamp at simulated time 0 in the lockstep runs: 2026, in 10 µs ticks.
const EPOCH: u64 = 35_000_000_000_000;

/// A sender on one link: a ground station with the key, or an attacker without it.
struct Sender {
    system_id: u8,
    seq: u8,
    key: Option<SecretKey>,
    link_id: u8,
    last_ts: u64,
}

impl Sender {
    fn new(key: Option<[u8; KEY_LEN]>) -> Self {
        Self {
            system_id: 255,
            seq: 0,
            key: key.map(SecretKey::new),
            link_id: 0,
            last_ts: 0,
        }
    }

    /// One frame carrying `msg`, signed at `now` (or just after the last one) if there is a key.
    fn frame<D: MessageData>(&mut self, msg: &D, now: u64) -> Vec<u8> {
        let mut out = Vec::new();
        let header = FrameHeader {
            system_id: self.system_id,
            component_id: 190,
            sequence: self.seq,
        };
        self.seq = self.seq.wrapping_add(1);
        frame::encode(&mut out, header, msg);
        if let Some(key) = &self.key {
            self.last_ts = now.max(self.last_ts + 1);
            out = signing::signed_copy(&out, D::EXTRA_CRC, key, self.link_id, self.last_ts);
        }
        out
    }
}

fn command(cmd: MavCmd, p: [f32; 3]) -> COMMAND_LONG_DATA {
    COMMAND_LONG_DATA {
        command: cmd,
        param1: p[0],
        param2: p[1],
        param3: p[2],
        target_system: 1,
        target_component: 1,
        ..COMMAND_LONG_DATA::default()
    }
}

fn arm() -> COMMAND_LONG_DATA {
    command(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, [1.0, 0.0, 0.0])
}

/// Forced (param2 = 21196), so that the land detector's verdict does not matter here.
fn disarm() -> COMMAND_LONG_DATA {
    command(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, [0.0, 21196.0, 0.0])
}

fn offboard() -> COMMAND_LONG_DATA {
    command(MavCmd::MAV_CMD_DO_SET_MODE, [1.0, 6.0, 0.0])
}

fn setpoint(thrust: f32) -> SET_ATTITUDE_TARGET_DATA {
    SET_ATTITUDE_TARGET_DATA {
        q: [1.0, 0.0, 0.0, 0.0],
        thrust,
        target_system: 1,
        target_component: 1,
        type_mask: AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE,
        ..SET_ATTITUDE_TARGET_DATA::default()
    }
}

fn setup_signing(key: [u8; KEY_LEN], initial_timestamp: u64) -> SETUP_SIGNING_DATA {
    SETUP_SIGNING_DATA {
        initial_timestamp,
        target_system: 1,
        target_component: 1,
        secret_key: key,
    }
}

/// What the vehicle sent since the last call: the acknowledged commands and the verdict on
/// every frame under `key`.
#[derive(Default)]
struct Drained {
    acks: Vec<(MavCmd, MavResult)>,
    verdicts: Vec<Verdict>,
}

fn drain(sim: &mut Lockstep, key: [u8; KEY_LEN]) -> Drained {
    let key = SecretKey::new(key);
    let mut d = Drained::default();
    let mut rx = RxCounters::default();
    sim.drain_outgoing(|_, datagram| {
        d.verdicts.extend(
            signing::check_datagram(datagram, &key)
                .into_iter()
                .map(|(v, _)| v),
        );
        frame::for_each_frame(datagram, &mut rx, |f| {
            if let Ok(MavMessage::COMMAND_ACK(a)) = frame::parse(&f) {
                d.acks.push((a.command, a.result));
            }
        });
    });
    d
}

fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("vs-signing-it-{name}-{}", std::process::id()));
    let _ = fs::remove_dir_all(&d);
    fs::create_dir_all(&d).unwrap();
    d
}

fn key_file(dir: &Path, key: [u8; KEY_LEN], mode: u32) -> PathBuf {
    let p = dir.join("gcs.key");
    let hex: String = key.iter().map(|b| format!("{b:02x}")).collect();
    fs::write(&p, hex + "\n").unwrap();
    fs::set_permissions(&p, fs::Permissions::from_mode(mode)).unwrap();
    p
}

fn signed_paper_vehicle(dir: &Path) -> Lockstep {
    let mut cfg = SimConfig::paper(1).unwrap();
    cfg.ready_delay_s = 0.2;
    cfg.signing = SigningConfig {
        key_file: Some(key_file(dir, KEY, 0o600)),
        lockstep_epoch: Some(EPOCH),
        ..SigningConfig::default()
    };
    Lockstep::new(cfg).unwrap()
}

#[test]
fn forged_setpoints_and_commands_never_reach_a_vehicle_with_a_key_and_signed_ones_do() {
    let dir = temp_dir("forged");
    let mut sim = signed_paper_vehicle(&dir);
    sim.step_until(0.3);
    let before = drain(&mut sim, KEY);
    assert!(
        !before.verdicts.is_empty() && before.verdicts.iter().all(|v| *v == Verdict::Ok),
        "everything the vehicle sends is signed with its key: {:?}",
        before.verdicts
    );

    for forger in [Sender::new(None), Sender::new(Some(WRONG_KEY))] {
        let mut forger = forger;
        for _ in 0..5 {
            let now = sim.signing_now();
            for bytes in [
                forger.frame(&setpoint(0.9), now),
                forger.frame(&offboard(), now),
                forger.frame(&arm(), now),
            ] {
                sim.deliver(0, &bytes).unwrap();
            }
            sim.step_until(sim.t_s() + 0.05);
        }
    }
    sim.step_until(sim.t_s() + 0.5);
    let t = *sim.vehicle_truth(0).unwrap();
    assert!(
        !t.armed && t.main_mode != 6 && t.frozen,
        "forgeries acted: {t:?}"
    );
    let p = sim.protocol_counters();
    assert_eq!((p.setpoints, p.commands), (0, 0), "{p:?}");
    let forged = drain(&mut sim, KEY);
    assert!(
        forged.acks.is_empty(),
        "a forgery was answered: {:?}",
        forged.acks
    );
    let c = sim.signing_counters(0).unwrap();
    assert_eq!(
        (c.unsigned, c.bad_signature, c.replayed),
        (15, 15, 0),
        "{c:?}"
    );

    let mut gcs = Sender::new(Some(KEY));
    for msg in [
        gcs.frame(&setpoint(0.46), sim.signing_now()),
        gcs.frame(&offboard(), sim.signing_now()),
        gcs.frame(&arm(), sim.signing_now()),
    ] {
        sim.deliver(0, &msg).unwrap();
    }
    let sp = gcs.frame(&setpoint(0.46), sim.signing_now());
    sim.deliver(0, &sp).unwrap();
    sim.step();
    let t = *sim.vehicle_truth(0).unwrap();
    assert!(t.armed && t.main_mode == 6 && !t.frozen, "{t:?}");
    let answered = drain(&mut sim, KEY);
    assert_eq!(
        answered.acks,
        vec![
            (MavCmd::MAV_CMD_DO_SET_MODE, MavResult::MAV_RESULT_ACCEPTED),
            (
                MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
                MavResult::MAV_RESULT_ACCEPTED
            )
        ]
    );
    assert!(answered.verdicts.iter().all(|v| *v == Verdict::Ok));
    assert_eq!(sim.signing_counters(0).unwrap().dropped(), 30);
    let _ = fs::remove_dir_all(&dir);
}

#[test]
fn a_replayed_signed_command_is_dropped_and_counted() {
    let dir = temp_dir("replay");
    let mut cfg = SimConfig::ground(1);
    cfg.ready_delay_s = 0.2;
    cfg.signing = SigningConfig {
        key_file: Some(key_file(&dir, KEY, 0o400)),
        lockstep_epoch: Some(EPOCH),
        ..SigningConfig::default()
    };
    let mut sim = Lockstep::new(cfg).unwrap();
    sim.step_until(0.3);
    let mut gcs = Sender::new(Some(KEY));
    let captured_arm = gcs.frame(&arm(), sim.signing_now());
    sim.deliver(0, &captured_arm).unwrap();
    sim.step();
    assert!(sim.vehicle_truth(0).unwrap().armed);
    let d = gcs.frame(&disarm(), sim.signing_now());
    sim.deliver(0, &d).unwrap();
    sim.step();
    assert!(!sim.vehicle_truth(0).unwrap().armed);
    drain(&mut sim, KEY);

    sim.step_until(sim.t_s() + 1.0);
    sim.deliver(0, &captured_arm).unwrap();
    sim.step_until(sim.t_s() + 0.2);
    assert!(
        !sim.vehicle_truth(0).unwrap().armed,
        "the replayed arm command armed the vehicle"
    );
    assert!(drain(&mut sim, KEY).acks.is_empty());
    let c = sim.signing_counters(0).unwrap();
    assert_eq!(
        (c.replayed, c.unsigned, c.bad_signature),
        (1, 0, 0),
        "{c:?}"
    );
    let _ = fs::remove_dir_all(&dir);
}

#[test]
fn setup_signing_provisions_then_rotates_the_key_and_a_blank_key_turns_signing_off() {
    let dir = temp_dir("rotate");
    let mut cfg = SimConfig::ground(1);
    cfg.ready_delay_s = 0.2;
    cfg.signing = SigningConfig {
        key_dir: Some(dir.clone()),
        lockstep_epoch: Some(EPOCH),
        ..SigningConfig::default()
    };
    let mut sim = Lockstep::new(cfg).unwrap();
    sim.step_until(0.3);
    assert_eq!(sim.signing_active(0), Some(false));
    assert!(drain(&mut sim, KEY)
        .verdicts
        .iter()
        .all(|v| *v == Verdict::Unsigned));

    // No key yet: the first SETUP_SIGNING is taken unsigned, as PX4 v1.18 takes it.
    let mut setup = Sender::new(None);
    let now = sim.signing_now();
    sim.deliver(0, &setup.frame(&setup_signing(KEY, now), now))
        .unwrap();
    sim.step_until(sim.t_s() + 0.3);
    assert_eq!(sim.signing_active(0), Some(true));
    let stored = dir.join("vehicle-0-mavlink-signing-key.bin");
    assert_eq!(
        fs::metadata(&stored).unwrap().permissions().mode() & 0o777,
        0o600
    );
    assert_eq!(
        signing::load_key_file(&stored).unwrap().key,
        SecretKey::new(KEY)
    );
    let signed = drain(&mut sim, KEY);
    assert!(signed.verdicts.contains(&Verdict::Ok));
    assert_eq!(signed.verdicts.last(), Some(&Verdict::Ok));

    // With a key, an unsigned SETUP_SIGNING (to take the vehicle over) is dropped ...
    let now = sim.signing_now();
    sim.deliver(0, &setup.frame(&setup_signing(WRONG_KEY, now), now))
        .unwrap();
    sim.step();
    assert_eq!(sim.signing_counters(0).unwrap().unsigned, 1);
    // ... one signed with the key rotates it ...
    let mut gcs = Sender::new(Some(KEY));
    let new_key = [0x33; KEY_LEN];
    let now = sim.signing_now();
    sim.deliver(0, &gcs.frame(&setup_signing(new_key, now), now))
        .unwrap();
    sim.step();
    drain(&mut sim, KEY);
    sim.step_until(sim.t_s() + 0.3);
    assert!(drain(&mut sim, new_key)
        .verdicts
        .iter()
        .all(|v| *v == Verdict::Ok));
    // ... after which the old key is a wrong key.
    let now = sim.signing_now();
    sim.deliver(0, &gcs.frame(&arm(), now)).unwrap();
    sim.step();
    assert!(!sim.vehicle_truth(0).unwrap().armed);
    assert_eq!(sim.signing_counters(0).unwrap().bad_signature, 1);

    // Refused while armed, taken once disarmed: a blank key signed with the current one.
    let mut gcs2 = Sender::new(Some(new_key));
    let now = sim.signing_now();
    sim.deliver(0, &gcs2.frame(&arm(), now)).unwrap();
    sim.step();
    assert!(sim.vehicle_truth(0).unwrap().armed);
    let now = sim.signing_now();
    sim.deliver(0, &gcs2.frame(&setup_signing([0; KEY_LEN], 0), now))
        .unwrap();
    sim.step();
    assert_eq!(sim.signing_active(0), Some(true), "changed while armed");
    let now = sim.signing_now();
    sim.deliver(0, &gcs2.frame(&disarm(), now)).unwrap();
    let now = sim.signing_now();
    sim.deliver(0, &gcs2.frame(&setup_signing([0; KEY_LEN], 0), now))
        .unwrap();
    sim.step();
    assert_eq!(sim.signing_active(0), Some(false));
    let c = sim.signing_counters(0).unwrap();
    assert_eq!((c.setup_accepted, c.setup_refused), (3, 1), "{c:?}");
    sim.step_until(sim.t_s() + 0.3);
    drain(&mut sim, KEY);
    sim.step_until(sim.t_s() + 1.1);
    assert!(drain(&mut sim, KEY)
        .verdicts
        .iter()
        .all(|v| *v == Verdict::Unsigned));
    let _ = fs::remove_dir_all(&dir);
}

#[test]
fn without_a_state_directory_or_key_file_nothing_is_signed_and_setup_signing_is_refused() {
    let mut cfg = SimConfig::ground(1);
    cfg.ready_delay_s = 0.2;
    let mut sim = Lockstep::new(cfg).unwrap();
    sim.step_until(0.3);
    let mut gcs = Sender::new(None);
    sim.deliver(0, &gcs.frame(&setup_signing(KEY, EPOCH), 0))
        .unwrap();
    sim.deliver(0, &gcs.frame(&arm(), 0)).unwrap();
    sim.step();
    assert_eq!(sim.signing_active(0), Some(false));
    assert!(sim.vehicle_truth(0).unwrap().armed, "unsigned commands act");
    let c = sim.signing_counters(0).unwrap();
    assert_eq!((c.setup_refused, c.dropped()), (1, 0), "{c:?}");
    let d = drain(&mut sim, KEY);
    assert!(!d.verdicts.is_empty() && d.verdicts.iter().all(|v| *v == Verdict::Unsigned));
}

/// The `vehicle-sim` binary with one ground vehicle on OS-chosen ports, sending to `gcs`.
fn spawn_binary(gcs: SocketAddr, extra: &[&str]) -> std::process::Child {
    Command::new(env!("CARGO_BIN_EXE_vehicle-sim"))
        .args([
            "--vehicles",
            "1",
            "--onboard-local-base",
            "0",
            "--onboard-remote-base",
            &gcs.port().to_string(),
            "--no-gcs-link",
            "--status-period-s",
            "0",
            "--ready-delay-s",
            "0.2",
            "--report",
        ])
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

/// The vehicle's address from the start banner ("  vehicle 0 (sys 1): 127.0.0.1:P <-> ...").
fn vehicle_addr(
    child: &mut std::process::Child,
) -> (SocketAddr, BufReader<std::process::ChildStdout>) {
    let mut out = BufReader::new(child.stdout.take().unwrap());
    let mut line = String::new();
    while out.read_line(&mut line).unwrap() > 0 {
        if let Some(rest) = line.trim().strip_prefix("vehicle 0 (sys 1): ") {
            let addr = rest.split_whitespace().next().unwrap().parse().unwrap();
            return (addr, out);
        }
        line.clear();
    }
    panic!("no banner line for vehicle 0");
}

/// Every frame that arrives within `window`: (verdict under KEY, message).
fn collect(sock: &UdpSocket, window: Duration) -> Vec<(Verdict, MavMessage)> {
    let key = SecretKey::new(KEY);
    let end = Instant::now() + window;
    let mut buf = [0u8; 2048];
    let mut got = Vec::new();
    while Instant::now() < end {
        if let Ok((n, _)) = sock.recv_from(&mut buf) {
            for (verdict, bytes) in signing::check_datagram(&buf[..n], &key) {
                let mut rx = RxCounters::default();
                frame::for_each_frame(&bytes, &mut rx, |f| {
                    if let Ok(m) = frame::parse(&f) {
                        got.push((verdict, m));
                    }
                });
            }
        }
    }
    got
}

fn acks(got: &[(Verdict, MavMessage)]) -> Vec<MavCmd> {
    got.iter()
        .filter_map(|(_, m)| match m {
            MavMessage::COMMAND_ACK(a) => Some(a.command),
            _ => None,
        })
        .collect()
}

fn request_version() -> COMMAND_LONG_DATA {
    command(MavCmd::MAV_CMD_REQUEST_MESSAGE, [148.0, 0.0, 0.0])
}

#[test]
fn a_key_provisioned_by_setup_signing_outlives_the_simulator_process() {
    let dir = temp_dir("restart");
    let state = dir.join("state");
    let gcs_sock = UdpSocket::bind((Ipv4Addr::LOCALHOST, 0)).unwrap();
    gcs_sock
        .set_read_timeout(Some(Duration::from_millis(20)))
        .unwrap();
    let gcs_addr = gcs_sock.local_addr().unwrap();
    let state_arg = state.to_str().unwrap();

    let mut first = spawn_binary(
        gcs_addr,
        &["--duration-s", "3", "--signing-key-dir", state_arg],
    );
    let (vehicle, _out) = vehicle_addr(&mut first);
    let before = collect(&gcs_sock, Duration::from_millis(600));
    assert!(
        !before.is_empty() && before.iter().all(|(v, _)| *v == Verdict::Unsigned),
        "no key yet: unsigned telemetry"
    );
    let mut setup = Sender::new(None);
    let now = signing::wall_timestamp();
    gcs_sock
        .send_to(&setup.frame(&setup_signing(KEY, now), now), vehicle)
        .unwrap();
    // What was sent before the key arrived is still queued on the socket: let it go by.
    collect(&gcs_sock, Duration::from_millis(300));
    let after = collect(&gcs_sock, Duration::from_millis(600));
    assert!(
        !after.is_empty() && after.iter().all(|(v, _)| *v == Verdict::Ok),
        "provisioned: signed telemetry"
    );
    let status = first.wait().unwrap();
    assert!(status.success(), "first run: {status}");
    let record = state.join("vehicle-0-mavlink-signing-key.bin");
    assert_eq!(
        signing::load_key_file(&record).unwrap().key,
        SecretKey::new(KEY)
    );

    let mut second = spawn_binary(
        gcs_addr,
        &["--duration-s", "3", "--signing-key-dir", state_arg],
    );
    let (vehicle, mut out) = vehicle_addr(&mut second);
    let mut attacker = Sender::new(None);
    let mut gcs = Sender::new(Some(KEY));
    std::thread::sleep(Duration::from_millis(300));
    gcs_sock
        .send_to(&attacker.frame(&arm(), 0), vehicle)
        .unwrap();
    gcs_sock
        .send_to(
            &gcs.frame(&request_version(), signing::wall_timestamp()),
            vehicle,
        )
        .unwrap();
    let got = collect(&gcs_sock, Duration::from_millis(800));
    assert!(!got.is_empty() && got.iter().all(|(v, _)| *v == Verdict::Ok));
    assert_eq!(acks(&got), vec![MavCmd::MAV_CMD_REQUEST_MESSAGE]);
    let status = second.wait().unwrap();
    assert!(status.success(), "second run: {status}");
    let mut report = String::new();
    let mut line = String::new();
    while out.read_line(&mut line).unwrap() > 0 {
        report.push_str(&line);
        line.clear();
    }
    assert!(report.contains("1 of 1 vehicles with a key"), "{report}");
    assert!(
        report.contains("vehicle 0          dropped 1 unsigned, 0 bad signature, 0 replayed"),
        "{report}"
    );
    assert!(
        report.contains("at the end          0 of 1 armed"),
        "{report}"
    );
    let _ = fs::remove_dir_all(&dir);
}

#[test]
fn a_key_file_others_may_read_is_refused_naming_the_file_and_its_mode() {
    let dir = temp_dir("mode");
    let path = key_file(&dir, KEY, 0o640);
    let sock = UdpSocket::bind((Ipv4Addr::LOCALHOST, 0)).unwrap();
    let child = spawn_binary(
        sock.local_addr().unwrap(),
        &[
            "--duration-s",
            "1",
            "--signing-key-file",
            path.to_str().unwrap(),
        ],
    );
    let out = child.wait_with_output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains(path.to_str().unwrap()) && err.contains("0640") && err.contains("chmod 600"),
        "{err}"
    );
    let mut cfg = SimConfig::ground(1);
    cfg.signing.key_file = Some(path.clone());
    let e = Lockstep::new(cfg).err().expect("refused").to_string();
    assert!(e.contains("0640"), "{e}");
    let _ = fs::remove_dir_all(&dir);
}
