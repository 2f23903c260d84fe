//! The telemetry store: the latest position, attitude and body rates of every vehicle with their
//! arrival time, its heartbeat and landed state, and the per-vehicle counters of dropped input.
//!
//! Only validated values get in (finite, unit quaternion, in order), so the control tick can take
//! one consistent snapshot of all vehicles under a single lock and hand it to the law as is.
//! Nothing here stores or reads a velocity.

use std::sync::Mutex;
use std::time::Instant;

use nalgebra::Vector3;
use serde::Serialize;

use super::machine::{Heartbeat, Landed, Seen};
use crate::law::Quat;

/// Largest `|‖q‖ − 1|` accepted from ATTITUDE_QUATERNION (f32 rounding is far below it).
pub const QUATERNION_NORM_TOLERANCE: f64 = 1e-3;

/// Counts of input dropped before it could reach the law, per vehicle.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, utoipa::ToSchema)]
pub struct DropCounts {
    /// Bytes or frames that do not decode (garbage, truncated, bad CRC).
    pub undecodable: u64,
    /// Frames of a message id the common dialect does not know.
    pub unknown_message: u64,
    /// Intact frames holding a value the common dialect does not know (an enum value: PX4
    /// v1.15's CURRENT_MODE in Takeoff). None of them is a message the service reads.
    pub unknown_value: u64,
    /// Frames from a system id other than the configured one.
    pub wrong_system: u64,
    /// Datagrams from an address other than the vehicle's while the vehicle is heard (another
    /// process with the same system id on the same port).
    pub other_source: u64,
    /// Position or attitude with a NaN or infinite value.
    pub non_finite: u64,
    /// ATTITUDE_QUATERNION whose quaternion is not unit.
    pub non_unit: u64,
    /// Samples older than one already held (reordered or duplicated).
    pub out_of_order: u64,
    /// With signing on: frames without a signature (docs/signing.md).
    pub unsigned: u64,
    /// With signing on: frames whose signature the key does not give.
    pub bad_signature: u64,
    /// With signing on: correctly signed frames not newer than their stream's last.
    pub replayed: u64,
}

impl DropCounts {
    pub fn total(&self) -> u64 {
        self.undecodable
            + self.unknown_message
            + self.unknown_value
            + self.wrong_system
            + self.other_source
            + self.non_finite
            + self.non_unit
            + self.out_of_order
            + self.unsigned
            + self.bad_signature
            + self.replayed
    }

    /// Adds another vehicle's counts.
    pub fn add(&mut self, o: &DropCounts) {
        self.undecodable += o.undecodable;
        self.unknown_message += o.unknown_message;
        self.unknown_value += o.unknown_value;
        self.wrong_system += o.wrong_system;
        self.other_source += o.other_source;
        self.non_finite += o.non_finite;
        self.non_unit += o.non_unit;
        self.out_of_order += o.out_of_order;
        self.unsigned += o.unsigned;
        self.bad_signature += o.bad_signature;
        self.replayed += o.replayed;
    }
}

/// What the vehicle's last HEARTBEAT said.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct HeartbeatInfo {
    pub base_mode: u8,
    pub custom_mode: u32,
    pub system_status: u8,
}

impl HeartbeatInfo {
    pub fn armed(&self) -> bool {
        self.base_mode & 0x80 != 0
    }

    /// PX4's main mode (bits 16-23 of `custom_mode`).
    pub fn px4_main_mode(&self) -> u8 {
        ((self.custom_mode >> 16) & 0xFF) as u8
    }

    /// PX4's sub mode (bits 24-31 of `custom_mode`).
    pub fn px4_sub_mode(&self) -> u8 {
        ((self.custom_mode >> 24) & 0xFF) as u8
    }

    pub fn mode_name(&self) -> &'static str {
        px4_mode_name(self.px4_main_mode(), self.px4_sub_mode())
    }
}

/// PX4's names for its modes.
pub fn px4_mode_name(main: u8, sub: u8) -> &'static str {
    match (main, sub) {
        (1, _) => "MANUAL",
        (2, _) => "ALTCTL",
        (3, _) => "POSCTL",
        (4, 2) => "TAKEOFF",
        (4, 3) => "HOLD",
        (4, 4) => "MISSION",
        (4, 5) => "RTL",
        (4, 6) => "LAND",
        (4, _) => "AUTO",
        (5, _) => "ACRO",
        (6, _) => "OFFBOARD",
        (7, _) => "STABILIZED",
        _ => "UNKNOWN",
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stamped<T> {
    pub value: T,
    pub at: Instant,
    /// The vehicle's `time_boot_ms` of the sample.
    pub boot_ms: u32,
}

/// Attitude and body rate from ATTITUDE_QUATERNION.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Attitude {
    pub q: Quat,
    pub omega_radps: Vector3<f64>,
}

/// Everything known of one vehicle's telemetry.
#[derive(Debug, Clone, Default)]
pub struct VehicleTelemetry {
    /// Position in the vehicle's own local NED frame, m.
    pub position_local_m: Option<Stamped<Vector3<f64>>>,
    pub attitude: Option<Stamped<Attitude>>,
    pub heartbeat: Option<Stamped<HeartbeatInfo>>,
    /// MAV_LANDED_STATE from EXTENDED_SYS_STATE.
    pub landed_state: Option<u8>,
    pub frames_received: u64,
    pub drops: DropCounts,
    /// COMMAND_ACKs not yet taken by the control tick: (command id, result).
    pub acks: std::collections::VecDeque<(u32, mavlink::dialects::common::MavResult)>,
}

/// Acks kept per vehicle until the tick takes them: a vehicle answers a command with at most
/// an IN_PROGRESS or two and a final result, so anything beyond is a misbehaving peer's and the
/// oldest is dropped.
pub const ACK_MAILBOX: usize = 16;

/// What a snapshot holds for one vehicle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VehicleSnapshot {
    pub position_local_m: Option<Vector3<f64>>,
    pub attitude: Option<Attitude>,
    /// Age of the older of position and attitude, s (infinite when one is missing).
    pub age_s: f64,
    /// Age of the attitude sample alone, s (infinite when missing).
    pub attitude_age_s: f64,
    /// Age of the position sample alone, s (infinite when missing).
    pub position_age_s: f64,
    pub heartbeat: Option<HeartbeatInfo>,
    pub heartbeat_age_s: f64,
    pub landed_state: Option<u8>,
    pub frames_received: u64,
    pub drops: DropCounts,
}

impl VehicleSnapshot {
    /// What the flight sequence (`machine::Machine::on_tick`) sees of this vehicle at `now_s`:
    /// the service's tick and `gcs agent` build it the same way.
    pub fn seen(&self, now_s: f64) -> Seen {
        Seen {
            now_s,
            heartbeat: self.heartbeat.map(|h| Heartbeat {
                main_mode: h.px4_main_mode(),
                sub_mode: h.px4_sub_mode(),
                armed: h.armed(),
                age_s: self.heartbeat_age_s,
                mode_name: h.mode_name(),
            }),
            telemetry_age_s: self.age_s,
            position_seen: self.position_local_m.is_some(),
            attitude_seen: self.attitude.is_some(),
            landed: self.landed_state.map(Landed::from_mav),
            altitude_m: self.position_local_m.map(|p| -p.z),
        }
    }
}

/// The telemetry of all vehicles under one lock.
#[derive(Debug)]
pub struct Store {
    vehicles: Mutex<Vec<VehicleTelemetry>>,
}

fn finite3(v: &[f32]) -> bool {
    v.iter().all(|x| x.is_finite())
}

impl Store {
    pub fn new(n: usize) -> Self {
        Self {
            vehicles: Mutex::new(vec![VehicleTelemetry::default(); n]),
        }
    }

    pub fn len(&self) -> usize {
        self.lock().len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Vec<VehicleTelemetry>> {
        // A panic elsewhere while holding the lock leaves plain data behind: keep flying on it.
        self.vehicles.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Runs `f` on vehicle `j`'s record.
    pub fn with<R>(&self, j: usize, f: impl FnOnce(&mut VehicleTelemetry) -> R) -> R {
        f(&mut self.lock()[j])
    }

    /// A copy of vehicle `j`'s record.
    pub fn get(&self, j: usize) -> VehicleTelemetry {
        self.lock()[j].clone()
    }

    /// LOCAL_POSITION_NED's `x, y, z`; a non-finite or older sample is dropped and counted.
    pub fn put_position(&self, j: usize, boot_ms: u32, xyz: [f32; 3], at: Instant) -> bool {
        let mut g = self.lock();
        let v = &mut g[j];
        if !finite3(&xyz) {
            v.drops.non_finite += 1;
            return false;
        }
        if v.position_local_m
            .is_some_and(|p| boot_ms <= p.boot_ms && !rebooted(p.boot_ms, boot_ms))
        {
            v.drops.out_of_order += 1;
            return false;
        }
        v.position_local_m = Some(Stamped {
            value: Vector3::new(xyz[0] as f64, xyz[1] as f64, xyz[2] as f64),
            at,
            boot_ms,
        });
        true
    }

    /// ATTITUDE_QUATERNION's quaternion `(w, x, y, z)` and body rates; a non-finite, non-unit or
    /// older sample is dropped and counted.
    pub fn put_attitude(
        &self,
        j: usize,
        boot_ms: u32,
        wxyz: [f32; 4],
        rates: [f32; 3],
        at: Instant,
    ) -> bool {
        let mut g = self.lock();
        let v = &mut g[j];
        if !finite3(&wxyz) || !finite3(&rates) {
            v.drops.non_finite += 1;
            return false;
        }
        let q = Quat::from_wxyz(
            wxyz[0] as f64,
            wxyz[1] as f64,
            wxyz[2] as f64,
            wxyz[3] as f64,
        );
        let n = q.norm();
        if (n - 1.0).abs() > QUATERNION_NORM_TOLERANCE {
            v.drops.non_unit += 1;
            return false;
        }
        if v.attitude
            .is_some_and(|a| boot_ms <= a.boot_ms && !rebooted(a.boot_ms, boot_ms))
        {
            v.drops.out_of_order += 1;
            return false;
        }
        v.attitude = Some(Stamped {
            value: Attitude {
                q: Quat::new(q.v / n, q.eta / n),
                omega_radps: Vector3::new(rates[0] as f64, rates[1] as f64, rates[2] as f64),
            },
            at,
            boot_ms,
        });
        true
    }

    pub fn put_heartbeat(&self, j: usize, hb: HeartbeatInfo, at: Instant) {
        self.lock()[j].heartbeat = Some(Stamped {
            value: hb,
            at,
            boot_ms: 0,
        });
    }

    pub fn put_landed_state(&self, j: usize, state: u8) {
        self.lock()[j].landed_state = Some(state);
    }

    /// Files a COMMAND_ACK for the tick.
    pub fn put_ack(&self, j: usize, command: u32, result: mavlink::dialects::common::MavResult) {
        let mut g = self.lock();
        let acks = &mut g[j].acks;
        if acks.len() == ACK_MAILBOX {
            acks.pop_front();
        }
        acks.push_back((command, result));
    }

    /// Takes every vehicle's acks, oldest first, as (vehicle, command, result).
    pub fn take_acks_into(
        &self,
        out: &mut Vec<(usize, u32, mavlink::dialects::common::MavResult)>,
    ) {
        out.clear();
        let mut g = self.lock();
        for (j, v) in g.iter_mut().enumerate() {
            out.extend(v.acks.drain(..).map(|(c, r)| (j, c, r)));
        }
    }

    pub fn count_frame(&self, j: usize) {
        self.lock()[j].frames_received += 1;
    }

    pub fn count_drop(&self, j: usize, f: impl FnOnce(&mut DropCounts)) {
        f(&mut self.lock()[j].drops);
    }

    /// One consistent view of every vehicle at `now`.
    pub fn snapshot_into(&self, now: Instant, out: &mut Vec<VehicleSnapshot>) {
        let g = self.lock();
        out.clear();
        out.extend(g.iter().map(|v| {
            let age = |at: Instant| now.saturating_duration_since(at).as_secs_f64();
            let age_s = match (&v.position_local_m, &v.attitude) {
                (Some(p), Some(a)) => age(p.at).max(age(a.at)),
                _ => f64::INFINITY,
            };
            VehicleSnapshot {
                position_local_m: v.position_local_m.map(|p| p.value),
                attitude: v.attitude.map(|a| a.value),
                age_s,
                attitude_age_s: v.attitude.map_or(f64::INFINITY, |a| age(a.at)),
                position_age_s: v.position_local_m.map_or(f64::INFINITY, |p| age(p.at)),
                heartbeat: v.heartbeat.map(|h| h.value),
                heartbeat_age_s: v.heartbeat.map_or(f64::INFINITY, |h| age(h.at)),
                landed_state: v.landed_state,
                frames_received: v.frames_received,
                drops: v.drops,
            }
        }));
    }
}

/// A `time_boot_ms` far below the last one means the vehicle restarted, not a reordering.
fn rebooted(last_ms: u32, new_ms: u32) -> bool {
    last_ms.saturating_sub(new_ms) > 10_000
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bad_values_are_dropped_counted_and_never_stored() {
        let s = Store::new(2);
        let t = Instant::now();
        assert!(s.put_position(0, 10, [1.0, 2.0, -3.0], t));
        assert!(!s.put_position(0, 11, [f32::NAN, 0.0, 0.0], t));
        assert!(!s.put_position(0, 9, [5.0, 5.0, 5.0], t));
        assert!(!s.put_attitude(0, 10, [0.5, 0.0, 0.0, 0.0], [0.0; 3], t));
        assert!(!s.put_attitude(0, 10, [1.0, 0.0, 0.0, 0.0], [f32::INFINITY, 0.0, 0.0], t));
        assert!(s.put_attitude(0, 10, [1.0, 0.0, 0.0, 0.0], [0.1, 0.0, 0.0], t));
        let v = s.get(0);
        assert_eq!(
            v.position_local_m.unwrap().value,
            Vector3::new(1.0, 2.0, -3.0)
        );
        assert_eq!(v.drops.non_finite, 2);
        assert_eq!(v.drops.out_of_order, 1);
        assert_eq!(v.drops.non_unit, 1);
        assert_eq!(s.get(1).drops.total(), 0, "the other vehicle is untouched");
    }

    #[test]
    fn snapshot_ages_and_a_reboot_are_handled() {
        let s = Store::new(1);
        let t0 = Instant::now();
        let mut out = Vec::new();
        s.snapshot_into(t0, &mut out);
        assert!(out[0].age_s.is_infinite());
        s.put_position(0, 50_000, [0.0; 3], t0);
        s.put_attitude(0, 50_000, [1.0, 0.0, 0.0, 0.0], [0.0; 3], t0);
        s.snapshot_into(t0 + std::time::Duration::from_millis(300), &mut out);
        assert!((out[0].age_s - 0.3).abs() < 1e-9);
        // After a reboot time_boot_ms restarts near zero and must be accepted.
        assert!(s.put_position(0, 100, [1.0, 0.0, 0.0], t0));
    }

    #[test]
    fn px4_modes_decode() {
        let hb = HeartbeatInfo {
            base_mode: 0x80 | 0x01,
            custom_mode: (4 << 16) | (6 << 24),
            system_status: 4,
        };
        assert!(hb.armed());
        assert_eq!(hb.mode_name(), "LAND");
        assert_eq!(px4_mode_name(6, 0), "OFFBOARD");
    }
}
