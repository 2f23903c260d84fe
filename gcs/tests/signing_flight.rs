//! MAVLink 2 signing on both sides of the loop (docs/signing.md), in lockstep with the
//! simulator: the service's links sign what they send and drop what is not signed with the key,
//! the simulated vehicles do the same as PX4 v1.18 does once it has a key. What must hold:
//! - a signed flight is the unsigned flight, bit for bit (signing adds bytes, never a change);
//! - forged commands and setpoints (COMMAND_LONG arm/disarm and set mode, SET_ATTITUDE_TARGET),
//!   unsigned or signed with another key, never reach a vehicle: the flight stays bit for bit
//!   the one without them, and the vehicle counts each one it dropped;
//! - a captured frame replayed to the vehicle, or to the service, is dropped as `replayed`;
//! - the service counts what it dropped per vehicle in `dropped.*`.

mod support;

use std::path::PathBuf;

use gcs::service::config::Config;
use gcs::service::frame::encode;
use gcs::service::signing::{Signer, SigningKey};
use gcs::service::telemetry::DropCounts;
use mavlink::dialects::common::{
    AttitudeTargetTypemask, MavCmd, MavMessage, COMMAND_LONG_DATA, SET_ATTITUDE_TARGET_DATA,
};
use mavlink::{MAVLinkV2MessageRaw, MavHeader};
use support::demo_config_ephemeral;
use support::lockstep::LockstepFlight;
use vehicle_sim::SimConfig;

const FLIGHT_S: f64 = 20.0;

/// A directory of its own per call, removed when dropped: the tests run in parallel threads of
/// one process, and a key file shared between them could be read while another rewrites it
/// (empty, seen once).
struct TempDir(PathBuf);

impl std::ops::Deref for TempDir {
    type Target = std::path::Path;
    fn deref(&self) -> &std::path::Path {
        &self.0
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn temp_dir(name: &str) -> TempDir {
    static NEXT: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
    let k = NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let dir = std::env::temp_dir().join(format!("gcs-signing-{name}-{}-{k}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    TempDir(dir)
}

/// A key file of `key` (64 hex digits) in `dir` that only its owner may read, as both sides
/// require.
fn key_file_in(dir: &std::path::Path, name: &str, key: &SigningKey) -> PathBuf {
    use std::os::unix::fs::PermissionsExt;
    let path = dir.join(name);
    let hex: String = key.as_bytes().iter().map(|b| format!("{b:02x}")).collect();
    std::fs::write(&path, hex).unwrap();
    std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o600)).unwrap();
    path
}

fn key(seed: u8) -> SigningKey {
    SigningKey::from_bytes(std::array::from_fn(|i| seed.wrapping_add(i as u8 * 7))).unwrap()
}

/// The demo's square against the paper scenario, signed with `key` on every link if given.
fn flight(key: Option<&SigningKey>) -> LockstepFlight {
    let mut cfg: Config = demo_config_ephemeral();
    let mut sim = SimConfig::paper(4).unwrap();
    sim.ready_delay_s = 0.2;
    let dir = key.map(|k| {
        for v in &mut cfg.vehicles {
            v.signing_key = Some(k.clone());
        }
        let dir = temp_dir("flight");
        sim.signing.key_file = Some(key_file_in(&dir, "fleet.key", k));
        dir
    });
    let mut f = LockstepFlight::new(cfg, sim);
    // The simulator read its key when it was built.
    drop(dir);
    f.engage(5.0);
    f
}

fn positions(f: &LockstepFlight) -> Vec<[f64; 3]> {
    f.truth()
        .iter()
        .map(|t| [t.p_ned_m.x, t.p_ned_m.y, t.p_ned_m.z])
        .collect()
}

fn drops(f: &LockstepFlight, j: usize) -> DropCounts {
    f.store.get(j).drops
}

/// What an attacker without the key sends vehicle `j` (system id `sysid`): disarm (forced),
/// a switch to Land, and a zero-thrust setpoint.
fn forgeries(sysid: u8) -> Vec<MavMessage> {
    let command = |command, param1, param2, param3| {
        MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            param1,
            param2,
            param3,
            param4: 0.0,
            param5: 0.0,
            param6: 0.0,
            param7: 0.0,
            command,
            target_system: sysid,
            target_component: 1,
            confirmation: 0,
        })
    };
    vec![
        command(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, 0.0, 21196.0, 0.0),
        // PX4's custom mode AUTO (4) / LAND (6).
        command(MavCmd::MAV_CMD_DO_SET_MODE, 1.0, 4.0, 6.0),
        MavMessage::SET_ATTITUDE_TARGET(SET_ATTITUDE_TARGET_DATA {
            time_boot_ms: 0,
            q: [1.0, 0.0, 0.0, 0.0],
            body_roll_rate: 0.0,
            body_pitch_rate: 0.0,
            body_yaw_rate: 0.0,
            thrust: 0.0,
            target_system: sysid,
            target_component: 1,
            type_mask: AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE,
        }),
    ]
}

/// Every vehicle of `f` flown to law time `t_s`; the forgeries of `attack` sent to each
/// vehicle at every whole second of law time, from the service's own system id (so only the
/// signature tells them apart).
fn fly_with(f: &mut LockstepFlight, t_s: f64, attack: Option<&dyn Fn(&MavMessage) -> Vec<u8>>) {
    let mut next_s = 1.0;
    let give_up_s = f.sim.t_s() + t_s + 10.0;
    while f.t_law_s().unwrap_or(0.0) < t_s {
        assert!(
            f.sim.t_s() < give_up_s,
            "law time stopped at {:?} s: {:?}",
            f.t_law_s(),
            f.controller.phases()
        );
        f.step();
        let now = f.t_law_s().unwrap_or(0.0);
        if let Some(forge) = attack {
            if now >= next_s {
                next_s += 1.0;
                for j in 0..4 {
                    let sysid = f.cfg.vehicles[j].system_id;
                    for m in forgeries(sysid) {
                        f.deliver_to_vehicle(j, &forge(&m));
                    }
                }
            }
        }
    }
}

fn header() -> MavHeader {
    MavHeader {
        system_id: 255,
        component_id: 190,
        sequence: 0,
    }
}

#[test]
fn the_shipped_signed_config_reads_its_key_next_to_itself_and_refuses_one_others_may_read() {
    use std::os::unix::fs::PermissionsExt;
    let dir = temp_dir("config");
    let path = dir.join("demo-signed.toml");
    std::fs::write(&path, include_str!("../../config/demo-signed.toml")).unwrap();
    let key_path = dir.join("demo-signing.key");
    let _ = std::fs::remove_file(&key_path);
    let missing = Config::load(&path).unwrap_err();
    assert_eq!(missing.key, "service.signing_key_file", "{missing:?}");
    assert!(
        missing.reason.contains("demo-signing.key"),
        "{}",
        missing.reason
    );

    let k = key(9);
    key_file_in(&dir, "demo-signing.key", &k);
    let cfg = Config::load(&path).unwrap();
    assert_eq!(cfg.vehicles.len(), 4);
    for v in &cfg.vehicles {
        assert_eq!(
            v.signing_key.as_ref().map(|k| *k.as_bytes()),
            Some(*k.as_bytes())
        );
    }

    std::fs::set_permissions(&key_path, std::fs::Permissions::from_mode(0o644)).unwrap();
    let readable = Config::load(&path).unwrap_err();
    assert_eq!(readable.key, "service.signing_key_file", "{readable:?}");
    assert!(readable.reason.contains("chmod 600"), "{}", readable.reason);
}

#[test]
fn a_signed_flight_is_the_unsigned_flight_bit_for_bit() {
    let mut plain = flight(None);
    let mut signed = flight(Some(&key(1)));
    fly_with(&mut plain, FLIGHT_S, None);
    fly_with(&mut signed, FLIGHT_S, None);
    assert_eq!(positions(&plain), positions(&signed));
    assert!(
        signed.formation_error_m() < 0.05,
        "{}",
        signed.formation_error_m()
    );
    for j in 0..4 {
        let c = signed.sim.signing_counters(j).unwrap();
        assert_eq!(
            (c.unsigned, c.bad_signature, c.replayed),
            (0, 0, 0),
            "vehicle {j} dropped some of the service's frames: {c:?}"
        );
        assert!(signed.sim.signing_active(j).unwrap());
        assert_eq!(drops(&signed, j).total(), 0, "{:?}", drops(&signed, j));
    }
}

#[test]
fn forged_commands_and_setpoints_never_reach_a_vehicle_and_are_counted() {
    let fleet_key = key(1);
    let mut honest = flight(Some(&fleet_key));
    fly_with(&mut honest, FLIGHT_S, None);

    let unsigned = |m: &MavMessage| encode(&mut MAVLinkV2MessageRaw::new(), header(), m).to_vec();
    let mut f = flight(Some(&fleet_key));
    fly_with(&mut f, FLIGHT_S, Some(&unsigned));
    assert_eq!(
        positions(&f),
        positions(&honest),
        "unsigned forgeries changed the flight"
    );
    let sent = 3 * FLIGHT_S.floor() as u64;
    for j in 0..4 {
        let c = f.sim.signing_counters(j).unwrap();
        assert!(c.unsigned >= sent - 3, "vehicle {j}: {c:?}");
        assert!(f.truth()[j].armed, "vehicle {j} was disarmed");
    }

    let wrong = Signer::new(key(2), 0);
    let wrongly_signed = |m: &MavMessage| {
        wrong
            .encode(&mut MAVLinkV2MessageRaw::new(), header(), m)
            .to_vec()
    };
    let mut f = flight(Some(&fleet_key));
    fly_with(&mut f, FLIGHT_S, Some(&wrongly_signed));
    assert_eq!(
        positions(&f),
        positions(&honest),
        "forgeries signed with another key changed the flight"
    );
    for j in 0..4 {
        let c = f.sim.signing_counters(j).unwrap();
        assert!(c.bad_signature >= sent - 3, "vehicle {j}: {c:?}");
        assert_eq!(c.unsigned, 0);
    }
}

#[test]
fn a_replayed_frame_is_dropped_by_the_vehicle_and_by_the_service() {
    let mut f = flight(Some(&key(1)));
    fly_with(&mut f, 5.0, None);
    let captured = f.last_delivered(0).unwrap().to_vec();
    assert_eq!(
        captured[2] & 0x01,
        0x01,
        "the service's frames carry the signed flag"
    );
    let before = f.sim.signing_counters(0).unwrap();
    f.deliver_to_vehicle(0, &captured);
    f.step();
    let after = f.sim.signing_counters(0).unwrap();
    assert_eq!(after.replayed, before.replayed + 1, "{after:?}");

    // The other way: a vehicle's frame the service has read, sent to it again.
    f.step_plant_unread();
    let (j, frame) = f.unread()[0].clone();
    f.read_backlog();
    let before = drops(&f, j);
    f.deliver_to_service(j, &frame);
    let after = drops(&f, j);
    assert_eq!(after.replayed, before.replayed + 1, "{after:?}");

    // And frames without the key: unsigned and wrongly signed telemetry.
    let pos = MavMessage::LOCAL_POSITION_NED(Default::default());
    let from = MavHeader {
        system_id: f.cfg.vehicles[0].system_id as u32,
        component_id: 1,
        sequence: 0,
    };
    f.deliver_to_service(0, encode(&mut MAVLinkV2MessageRaw::new(), from, &pos));
    f.deliver_to_service(
        0,
        Signer::new(key(2), 0).encode(&mut MAVLinkV2MessageRaw::new(), from, &pos),
    );
    let d = drops(&f, 0);
    assert!(d.unsigned >= 1 && d.bad_signature >= 1, "{d:?}");
    fly_with(&mut f, 15.0, None);
    assert!(f.formation_error_m() < 0.2, "{}", f.formation_error_m());
}
