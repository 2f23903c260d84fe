//! The service's control tick and receive path in lockstep with `vehicle_sim::Lockstep`: the
//! simulator's datagrams go through the service's own [`Ingest`] into its telemetry store, the
//! [`Controller`] ticks every `1/rate_hz` of simulated time on that store's snapshot, and its
//! setpoints are encoded as on the wire and delivered back, optionally after a fixed latency.
//! The whole flight sequence runs as in the service (streams asked for, commands sent to the
//! simulator and acknowledged by it); only the sockets and the clock are left out, and
//! [`LockstepFlight::engage`] arms the vehicles in OFFBOARD directly, so two runs with the same
//! inputs are bit-identical and a 60 s flight takes well under a second per vehicle.

use std::collections::VecDeque;
use std::sync::Arc;
use std::time::{Duration, Instant};

use gcs::service::events::Events;
use gcs::service::fleet::{Fleet, Phase};
use gcs::service::frame::{encode, parse_datagram};
use gcs::service::handle::VehicleAction;
use gcs::service::link::{link_signer, Ingest};
use gcs::service::signing::Signer;
use gcs::service::snapshot::{Snapshot, StatsView};
use gcs::service::telemetry::{Store, VehicleSnapshot};
use gcs::service::tick::{Controller, Wire};
use gcs::service::Config;
use mavlink::dialects::common::{MavMessage, MavResult};
use mavlink::{MAVLinkV2MessageRaw, MavHeader};
use nalgebra::Vector3;
use vehicle_sim::lockstep::Lockstep;
use vehicle_sim::{SimConfig, VehicleTruth};

type V3 = Vector3<f64>;

/// What the harness saw of the velocity fields on the wire (the service must not read them).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct VelocityFieldCounts {
    pub position_frames: u64,
    /// LOCAL_POSITION_NED frames whose vx, vy or vz was NaN.
    pub nan_velocity_frames: u64,
}

/// `n` vehicles of the px4-sih airframe hovering on the one spot where PX4 SIH spawns them,
/// ready at once, at a physics rate that `config/px4-sitl.toml`'s 100 Hz tick divides (a
/// lockstep run skips the takeoff, which the UDP flight tests cover).
pub fn px4_sih_hover(n: usize) -> SimConfig {
    SimConfig {
        vehicles: vehicle_sim::scenario::hover_with(n, vehicle_sim::scenario::AirframeKind::Px4Sih),
        ready_delay_s: 0.2,
        physics_hz: 500.0,
        ..SimConfig::default()
    }
}

pub struct LockstepFlight {
    pub sim: Lockstep,
    pub controller: Controller,
    pub store: Arc<Store>,
    pub fleet: Arc<Fleet>,
    pub events: Arc<Events>,
    pub cfg: Config,
    ingest: Vec<Ingest>,
    /// Per vehicle: signs its setpoints and commands when it has a key, as the service's link.
    signers: Vec<Option<Signer>>,
    /// Per vehicle: the last frame delivered to it (a capture to replay).
    last_delivered: Vec<Option<Vec<u8>>>,
    snap: Vec<VehicleSnapshot>,
    t0: Instant,
    steps_per_tick: u64,
    /// Setpoints on their way: (due at sim time, vehicle, bytes).
    uplink: VecDeque<(f64, usize, Vec<u8>)>,
    pub uplink_latency_s: f64,
    pub velocity_fields: VelocityFieldCounts,
    raw: MAVLinkV2MessageRaw,
    seq: u8,
    /// Datagrams the service has not read yet (its socket's backlog during a hold-up).
    unread: Vec<(usize, Vec<u8>)>,
    /// Simulated time of the last control tick.
    last_tick_s: f64,
    /// Faults the harness applies to the vehicles' datagrams on their way to the service.
    pub downlink: DownlinkFaults,
}

/// What the harness does to a vehicle's datagrams before the service reads them (faults the
/// simulator does not model itself).
#[derive(Debug, Clone, Default)]
pub struct DownlinkFaults {
    /// Added to each vehicle's LOCAL_POSITION_NED (an estimator's jump), m.
    pub position_jump_m: Vec<V3>,
    /// ATTITUDE_QUATERNION of these vehicles is scaled to a non-unit quaternion until then, s.
    pub non_unit_until_s: Vec<f64>,
}

impl LockstepFlight {
    /// The service on `cfg` and the simulator on `sim_cfg` (its ports are ignored). The control
    /// rate must divide the physics rate.
    pub fn new(cfg: Config, mut sim_cfg: SimConfig) -> Self {
        // What the service asks for with SET_MESSAGE_INTERVAL over a real link.
        sim_cfg.telemetry.onboard_state_hz = cfg.telemetry_rate_hz;
        let n = cfg.vehicles.len();
        assert_eq!(
            n,
            sim_cfg.vehicles.len(),
            "one simulated vehicle per configured one"
        );
        let steps = sim_cfg.physics_hz / cfg.rate_hz;
        assert!(
            (steps - steps.round()).abs() < 1e-9,
            "rate_hz must divide physics_hz"
        );
        let t0 = Instant::now();
        let store = Arc::new(Store::new(n));
        let fleet = Arc::new(Fleet::new(n));
        let events = Arc::new(Events::new(t0));
        let controller = Controller::new(cfg.clone(), t0, fleet.clone(), events.clone()).unwrap();
        let sim = Lockstep::new(sim_cfg).unwrap();
        let ingest = cfg
            .vehicles
            .iter()
            .enumerate()
            .map(|(j, v)| {
                Ingest::new(j, &v.name, v.system_id, v.component_id).with_key(v.signing_key.clone())
            })
            .collect();
        let signers = cfg
            .vehicles
            .iter()
            .enumerate()
            .map(|(j, v)| link_signer(j, v))
            .collect();
        Self {
            sim,
            controller,
            store,
            fleet,
            events,
            cfg,
            ingest,
            signers,
            last_delivered: vec![None; n],
            snap: Vec::with_capacity(n),
            t0,
            steps_per_tick: steps.round() as u64,
            uplink: VecDeque::new(),
            uplink_latency_s: 0.0,
            velocity_fields: VelocityFieldCounts::default(),
            unread: Vec::new(),
            raw: MAVLinkV2MessageRaw::new(),
            seq: 0,
            last_tick_s: 0.0,
            downlink: DownlinkFaults {
                position_jump_m: vec![V3::zeros(); n],
                non_unit_until_s: vec![f64::NEG_INFINITY; n],
            },
        }
    }

    fn now(&self) -> Instant {
        self.t0 + Duration::from_secs_f64(self.sim.t_s())
    }

    /// One physics step: the vehicles' datagrams into the store, due setpoints to the vehicles,
    /// and every `steps_per_tick` steps a control tick.
    pub fn step(&mut self) {
        self.step_plant();
        if self.sim.steps() % self.steps_per_tick == 0 {
            self.tick(1.0 / self.cfg.rate_hz);
        }
    }

    /// As [`Self::step`] without the control tick: the service is held up (a stall).
    pub fn step_plant(&mut self) {
        self.sim.step();
        self.read_datagrams();
        self.deliver_setpoints();
    }

    /// As [`Self::step_plant`], and the service does not even read its sockets: the vehicles'
    /// datagrams wait until [`Self::read_backlog`].
    pub fn step_plant_unread(&mut self) {
        self.sim.step();
        let unread = &mut self.unread;
        self.sim
            .drain_outgoing(|j, bytes| unread.push((j, bytes.to_vec())));
        self.deliver_setpoints();
    }

    /// The service reads what queued on its sockets, all of it now.
    pub fn read_backlog(&mut self) {
        let now = self.now();
        for (j, bytes) in std::mem::take(&mut self.unread) {
            self.ingest[j].datagram(&bytes, now, &self.store, &self.events, None);
        }
    }

    fn read_datagrams(&mut self) {
        let now = self.now();
        let t_s = self.sim.t_s();
        let (store, events, ingest, counts, faults) = (
            &self.store,
            &self.events,
            &mut self.ingest,
            &mut self.velocity_fields,
            &self.downlink,
        );
        self.sim.drain_outgoing(|j, bytes| {
            let altered = faults.apply(j, t_s, bytes);
            let bytes = altered.as_deref().unwrap_or(bytes);
            parse_datagram(bytes, |r| {
                if let Ok((f, _)) = r {
                    if let MavMessage::LOCAL_POSITION_NED(d) = f.msg {
                        counts.position_frames += 1;
                        if d.vx.is_nan() || d.vy.is_nan() || d.vz.is_nan() {
                            counts.nan_velocity_frames += 1;
                        }
                    }
                }
            });
            ingest[j].datagram(bytes, now, store, events, None);
        });
    }

    fn deliver_setpoints(&mut self) {
        while self
            .uplink
            .front()
            .is_some_and(|(due, _, _)| *due <= self.sim.t_s() + 1e-12)
        {
            let (_, j, bytes) = self.uplink.pop_front().unwrap();
            let _ = self.sim.deliver(j, &bytes);
            self.last_delivered[j] = Some(bytes);
        }
    }

    /// The most events about one vehicle within any second of the flight (a vehicle that
    /// retries in a loop shows here).
    pub fn busiest_second(&self) -> usize {
        let h = self.events.history();
        let mut worst = 0;
        for (i, e) in h.iter().enumerate() {
            let Some(v) = &e.vehicle else { continue };
            let n = h[i..]
                .iter()
                .take_while(|x| x.t_s < e.t_s + 1.0)
                .filter(|x| x.vehicle.as_ref() == Some(v))
                .count();
            worst = worst.max(n);
        }
        worst
    }

    /// The last frame the service delivered to vehicle `j`, as it went on the wire.
    pub fn last_delivered(&self, j: usize) -> Option<&[u8]> {
        self.last_delivered[j].as_deref()
    }

    /// A datagram from someone else into vehicle `j`'s port (a forgery, a replay).
    pub fn deliver_to_vehicle(&mut self, j: usize, bytes: &[u8]) {
        let _ = self.sim.deliver(j, bytes);
    }

    /// A datagram from someone else into the service's socket of vehicle `j`.
    pub fn deliver_to_service(&mut self, j: usize, bytes: &[u8]) {
        let now = self.now();
        self.ingest[j].datagram(bytes, now, &self.store, &self.events, None);
    }

    /// What the vehicles sent and the service has not read yet (see [`Self::step_plant_unread`]).
    pub fn unread(&self) -> &[(usize, Vec<u8>)] {
        &self.unread
    }

    /// One control tick now, `dt_s` after the previous one (as the service's loop would run it).
    pub fn tick(&mut self, dt_s: f64) {
        self.last_tick_s = self.sim.t_s();
        let now = self.now();
        self.store.snapshot_into(now, &mut self.snap);
        let mut acks: Vec<(usize, u32, MavResult)> = Vec::new();
        self.store.take_acks_into(&mut acks);
        let mut wire = Uplink {
            queue: &mut self.uplink,
            raw: &mut self.raw,
            seq: &mut self.seq,
            due_s: self.sim.t_s() + self.uplink_latency_s,
            signers: &self.signers,
            system_id: self.cfg.gcs_system_id,
            component_id: self.cfg.gcs_component_id,
        };
        self.controller
            .tick(now, dt_s, &self.snap, &acks, &mut wire);
    }

    /// Brings every vehicle into the law as the service would, with the arming done by hand:
    /// the sequence asks for the streams and warms up with hover setpoints; the vehicles are
    /// then put in OFFBOARD armed directly (skipping the offboard switch's command round trip),
    /// the sequence sees it in their heartbeats and the membership engages them together.
    /// Panics after `timeout_s` of simulated time.
    pub fn engage(&mut self, timeout_s: f64) {
        let n = self.cfg.vehicles.len();
        let until = self.sim.t_s() + timeout_s;
        while !(0..n).all(|j| self.controller.phase(j) == Phase::Warmup) {
            assert!(
                self.sim.t_s() < until,
                "not every vehicle warmed up: {:?}",
                self.controller.phases()
            );
            self.step();
        }
        // A tick's worth of hover setpoints reaches the vehicles, then they go to OFFBOARD.
        for _ in 0..2 * self.steps_per_tick {
            self.step();
        }
        for j in 0..n {
            self.sim
                .arm_offboard(j)
                .expect("a setpoint arrived: OFFBOARD is available");
        }
        while !self.controller.phases().iter().all(|p| *p == Phase::Flying) {
            assert!(
                self.sim.t_s() < until,
                "not every vehicle engaged: {:?}",
                self.controller.phases()
            );
            self.step();
        }
    }

    /// The service is held up for `seconds` (a stopped process): the vehicles fly on, nothing
    /// is read or sent; then the backlog is read and the late tick runs.
    pub fn stall(&mut self, seconds: f64) {
        let steps = (seconds * self.sim.config().physics_hz).round() as u64;
        for _ in 0..steps {
            self.step_plant_unread();
        }
        while self.sim.steps() % self.steps_per_tick != 0 {
            self.step_plant_unread();
        }
        self.read_backlog();
        let dt = self.sim.t_s() - self.last_tick_s;
        self.tick(dt);
    }

    /// An operator's command to vehicle `j`, as the API would send it; the refusal if any.
    pub fn command(&mut self, j: usize, action: VehicleAction) -> Result<(), String> {
        self.controller
            .vehicle_command(j, action)
            .map(|_| ())
            .map_err(|e| e.reason)
    }

    /// The same to every vehicle at once, as the API's fleet command; the refusals by vehicle.
    pub fn fleet(&mut self, action: VehicleAction) -> Vec<(usize, String)> {
        self.controller
            .fleet_command(action)
            .into_iter()
            .filter_map(|(j, r)| r.err().map(|e| (j, e.reason)))
            .collect()
    }

    /// Someone other than the service (a pilot's RC, another ground station) switches vehicle
    /// `j` to PX4 mode (main, sub): a DO_SET_MODE from system 200.
    pub fn pilot_mode(&mut self, j: usize, main: u8, sub: u8) {
        let v = &self.cfg.vehicles[j];
        let msg = MavMessage::COMMAND_LONG(mavlink::dialects::common::COMMAND_LONG_DATA {
            param1: 1.0,
            param2: main as f32,
            param3: sub as f32,
            param4: 0.0,
            param5: 0.0,
            param6: 0.0,
            param7: 0.0,
            command: mavlink::dialects::common::MavCmd::MAV_CMD_DO_SET_MODE,
            target_system: v.system_id,
            target_component: v.component_id,
            confirmation: 0,
        });
        let header = MavHeader {
            system_id: 200,
            component_id: 190,
            sequence: 0,
        };
        let bytes = encode(&mut self.raw, header, &msg).to_vec();
        let _ = self.sim.deliver(j, &bytes);
    }

    /// Steps for `seconds` of simulated time.
    pub fn run_for(&mut self, seconds: f64) {
        let steps = (seconds * self.sim.config().physics_hz).round() as u64;
        for _ in 0..steps {
            self.step();
        }
    }

    /// Law time (`None` before the formation engaged).
    pub fn t_law_s(&self) -> Option<f64> {
        self.controller.t_law_s()
    }

    /// Steps until the law has run `t_law_s`, calling `each_tick` after every control tick.
    /// Panics when law time stands still for a minute of simulated time (nobody in the law).
    pub fn run_until(&mut self, t_law_s: f64, mut each_tick: impl FnMut(&Self)) {
        let mut moved = (self.t_law_s(), self.sim.t_s());
        while self.t_law_s().unwrap_or(0.0) < t_law_s - 1e-9 {
            if self.t_law_s() != moved.0 {
                moved = (self.t_law_s(), self.sim.t_s());
            }
            assert!(
                self.sim.t_s() - moved.1 < 60.0,
                "law time stands still at {:?}: phases {:?}",
                self.t_law_s(),
                self.controller.phases()
            );
            self.step();
            if self.sim.steps() % self.steps_per_tick == 0 {
                each_tick(self);
            }
        }
    }

    pub fn truth(&self) -> &[VehicleTruth] {
        self.sim.truth()
    }

    /// The snapshot the API would publish now.
    pub fn snapshot(&self) -> Snapshot {
        let names: Vec<String> = self.cfg.vehicles.iter().map(|v| v.name.clone()).collect();
        let mut s = Snapshot::new(&names, self.cfg.rate_hz);
        let mut snap = Vec::new();
        self.store.snapshot_into(self.now(), &mut snap);
        self.controller
            .fill_snapshot(&mut s, self.sim.t_s(), StatsView::default());
        s
    }

    /// `max ‖p_j − p_k − (δ_j(t) − δ_k(t))‖` over every pair, from truth, against the offsets the
    /// law flies now.
    pub fn formation_error_m(&self) -> f64 {
        let offsets = self.controller.law().offsets();
        let t = self.truth();
        let mut worst: f64 = 0.0;
        for j in 0..t.len() {
            for k in 0..t.len() {
                let d = t[j].p_ned_m - t[k].p_ned_m - (offsets[j] - offsets[k]);
                worst = worst.max(d.norm());
            }
        }
        worst
    }

    /// `max ‖p_a − p_b − (δ_a − δ_b)‖` over the configured edges, from the positions the
    /// vehicles publish (their LOCAL_POSITION_NED, each moved into the common frame by its
    /// configured origin): what docs/px4.md measures on PX4 from its logs. With an estimator's
    /// drift it differs from the truth's.
    pub fn measured_formation_error_m(&self) -> f64 {
        let offsets = self.controller.law().offsets();
        let mut snap = Vec::new();
        self.store.snapshot_into(self.now(), &mut snap);
        let p: Vec<V3> = snap
            .iter()
            .zip(&self.cfg.vehicles)
            .map(|(s, v)| s.position_local_m.expect("a position") + v.origin_ned_m)
            .collect();
        self.cfg
            .graph
            .edges()
            .iter()
            .map(|e| (p[e.a] - p[e.b] - (offsets[e.a] - offsets[e.b])).norm())
            .fold(0.0, f64::max)
    }

    /// Every vehicle's own reference velocity now.
    pub fn references(&self) -> Vec<V3> {
        self.controller
            .law()
            .references()
            .iter()
            .map(|r| r.v)
            .collect()
    }

    /// `max_j ‖v_j − v_dj‖` from truth.
    pub fn velocity_error_mps(&self) -> f64 {
        let r = self.references();
        self.truth()
            .iter()
            .zip(&r)
            .map(|(t, v)| (t.v_ned_mps - v).norm())
            .fold(0.0, f64::max)
    }
}

impl DownlinkFaults {
    /// The datagram as the service receives it, when a fault changes it.
    fn apply(&self, j: usize, t_s: f64, bytes: &[u8]) -> Option<Vec<u8>> {
        let jump = self.position_jump_m[j];
        let non_unit = t_s < self.non_unit_until_s[j];
        if jump == V3::zeros() && !non_unit {
            return None;
        }
        let mut out = Vec::with_capacity(bytes.len());
        let mut raw = MAVLinkV2MessageRaw::new();
        parse_datagram(bytes, |r| {
            let Ok((mut f, original)) = r else { return };
            match &mut f.msg {
                MavMessage::LOCAL_POSITION_NED(d) if jump != V3::zeros() => {
                    d.x += jump.x as f32;
                    d.y += jump.y as f32;
                    d.z += jump.z as f32;
                }
                MavMessage::ATTITUDE_QUATERNION(d) if non_unit => {
                    d.q1 *= 1.5;
                    d.q2 *= 1.5;
                    d.q3 *= 1.5;
                    d.q4 *= 1.5;
                }
                _ => {
                    out.extend_from_slice(original);
                    return;
                }
            }
            out.extend_from_slice(encode(&mut raw, f.header, &f.msg));
        });
        Some(out)
    }
}

/// The harness's wire: frames encoded as on the link and queued for the simulator.
struct Uplink<'a> {
    queue: &'a mut VecDeque<(f64, usize, Vec<u8>)>,
    raw: &'a mut MAVLinkV2MessageRaw,
    seq: &'a mut u8,
    due_s: f64,
    signers: &'a [Option<Signer>],
    system_id: u8,
    component_id: u8,
}

impl Wire for Uplink<'_> {
    fn send(&mut self, j: usize, msg: &MavMessage) -> bool {
        let header = MavHeader {
            system_id: self.system_id as u32,
            component_id: self.component_id,
            sequence: *self.seq,
        };
        *self.seq = self.seq.wrapping_add(1);
        let bytes = match &self.signers[j] {
            Some(s) => s.encode(self.raw, header, msg).to_vec(),
            None => encode(self.raw, header, msg).to_vec(),
        };
        self.queue.push_back((self.due_s, j, bytes));
        true
    }
}
