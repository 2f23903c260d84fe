//! The service's control tick and receive path in lockstep with `vehicle_sim::Lockstep`: the
//! simulator's datagrams go through the service's own [`Ingest`] into its telemetry store, the
//! [`Controller`] ticks every `1/rate_hz` of simulated time on that store's snapshot, and its
//! setpoints are encoded as on the wire and delivered back, optionally after a fixed latency.
//! Only the sockets, the clock and the flight sequence's command handshake are left out (the
//! vehicles are put in OFFBOARD directly), so two runs with the same inputs are bit-identical
//! and a 60 s flight takes well under a second per vehicle.

use std::collections::VecDeque;
use std::sync::Arc;
use std::time::{Duration, Instant};

use gcs::service::control::{setpoint_message, Controller};
use gcs::service::events::Events;
use gcs::service::fleet::{Fleet, Phase};
use gcs::service::frame::{encode, parse_datagram};
use gcs::service::link::Ingest;
use gcs::service::snapshot::{Snapshot, StatsView};
use gcs::service::telemetry::{Store, VehicleSnapshot};
use gcs::service::Config;
use mavlink::dialects::common::MavMessage;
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
        let fleet = Arc::new(Fleet::new(n, t0));
        let events = Arc::new(Events::new(t0));
        let controller =
            Controller::new(cfg.clone(), fleet.clone(), events.clone(), Vec::new()).unwrap();
        let sim = Lockstep::new(sim_cfg).unwrap();
        let ingest = cfg
            .vehicles
            .iter()
            .enumerate()
            .map(|(j, v)| Ingest::new(j, &v.name, v.system_id, v.component_id))
            .collect();
        Self {
            sim,
            controller,
            store,
            fleet,
            events,
            cfg,
            ingest,
            snap: Vec::with_capacity(n),
            t0,
            steps_per_tick: steps.round() as u64,
            uplink: VecDeque::new(),
            uplink_latency_s: 0.0,
            velocity_fields: VelocityFieldCounts::default(),
            unread: Vec::new(),
            raw: MAVLinkV2MessageRaw::new(),
            seq: 0,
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
            self.ingest[j].datagram(&bytes, now, &self.store, &self.events, None, |_, _| {});
        }
    }

    fn read_datagrams(&mut self) {
        let now = self.now();
        let (store, events, ingest, counts) = (
            &self.store,
            &self.events,
            &mut self.ingest,
            &mut self.velocity_fields,
        );
        self.sim.drain_outgoing(|j, bytes| {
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
            ingest[j].datagram(bytes, now, store, events, None, |_, _| {});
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
        }
    }

    /// One control tick now, `dt_s` after the previous one (as the service's loop would run it).
    pub fn tick(&mut self, dt_s: f64) {
        let now = self.now();
        self.store.snapshot_into(now, &mut self.snap);
        self.controller.tick(now, dt_s, &self.snap);
        let boot_ms = (self.sim.t_s() * 1e3) as u32;
        for j in 0..self.cfg.vehicles.len() {
            if let Some(sp) = self.controller.outbox()[j] {
                let msg = setpoint_message(&self.cfg.vehicles[j], &sp, boot_ms);
                let header = MavHeader {
                    system_id: self.cfg.gcs_system_id as u32,
                    component_id: self.cfg.gcs_component_id,
                    sequence: self.seq,
                };
                self.seq = self.seq.wrapping_add(1);
                let bytes = encode(&mut self.raw, header, &msg).to_vec();
                self.uplink
                    .push_back((self.sim.t_s() + self.uplink_latency_s, j, bytes));
            }
        }
    }

    /// Brings every vehicle into the law as the flight sequence would: waits for its
    /// telemetry, streams hover setpoints, puts it in OFFBOARD armed, and lets the policy engage
    /// it at the next tick. Panics after `timeout_s` of simulated time.
    pub fn engage(&mut self, timeout_s: f64) {
        let n = self.cfg.vehicles.len();
        let until = self.sim.t_s() + timeout_s;
        let fresh = |s: &Self| {
            let mut snap = Vec::new();
            s.store.snapshot_into(s.now(), &mut snap);
            snap.iter().all(|v| v.age_s < 0.1)
        };
        while !fresh(self) {
            assert!(self.sim.t_s() < until, "no telemetry from every vehicle");
            self.step();
        }
        for j in 0..n {
            self.fleet.set(j, Phase::Warmup);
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
        // As the flight sequence does: Ready once the heartbeat shows OFFBOARD.
        let offboard = |s: &Self| {
            (0..n).all(|j| {
                s.store
                    .get(j)
                    .heartbeat
                    .is_some_and(|h| h.value.px4_main_mode() == 6 && h.value.armed())
            })
        };
        while !offboard(self) {
            assert!(self.sim.t_s() < until, "no heartbeat showed OFFBOARD");
            self.step();
        }
        for j in 0..n {
            self.fleet.set(j, Phase::Ready);
        }
        while !self.fleet.phases().iter().all(|p| *p == Phase::Flying) {
            assert!(self.sim.t_s() < until, "not every vehicle engaged");
            self.step();
        }
    }

    /// Law time (`None` before the formation engaged).
    pub fn t_law_s(&self) -> Option<f64> {
        self.controller.t_law_s()
    }

    /// Steps until the law has run `t_law_s`, calling `each_tick` after every control tick.
    pub fn run_until(&mut self, t_law_s: f64, mut each_tick: impl FnMut(&Self)) {
        while self.t_law_s().unwrap_or(0.0) < t_law_s - 1e-9 {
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
            .fill_snapshot(&mut s, &snap, self.sim.t_s(), StatsView::default());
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
