//! Every vehicle and its one-step advance, with no clock and no sockets of its own: the part the
//! paced loop (`sim.rs`) and the lockstep API (`lockstep.rs`) share, so that both fly exactly
//! the same vehicles, flight stacks, physics, telemetry, faults and impairments.
//!
//! [`World::step`] runs one physics step of `dt = 1/physics_hz` from `t = tick·dt`, in order:
//! scheduled faults, queued controls, delayed datagrams that are due, readiness, every vehicle's
//! flight stack and physics (and the notices it raised), then at `t + dt` the telemetry that is
//! due and the truth snapshot. [`World::receive`] takes a datagram that arrived on a link at the
//! current time, through the uplink impairments and link cuts. What the links send goes to their
//! transports (sockets or outboxes), which the owner reads.

use std::net::SocketAddr;

use anyhow::{anyhow, Result};

use crate::config::SimConfig;
use crate::faults::{Fault, ScheduledFault};
use crate::instance::{Env, Instance};
use crate::link::{DelayQueue, Direction, Link};
use crate::protocol::{self, ProtocolCounters};
use crate::signing::{self, SigningClock, SigningCounters, VehicleSigning};
use crate::streams::{interval_for_hz, stagger_phase, StreamTable, STREAM_COUNT};
use crate::telemetry;
use crate::truth::VehicleTruth;

/// A request applied between steps: from a [`crate::SimHandle`] (queued across threads) or a
/// [`crate::lockstep::Lockstep`] (applied at once).
#[derive(Debug, Clone)]
pub enum Control {
    Inject(Fault),
    SetParam {
        vehicle: Option<usize>,
        name: String,
        value: f64,
    },
}

/// What a transport needs to build the links of vehicle `index`.
pub struct LinkPlan {
    pub index: usize,
    pub system_id: u8,
    /// Stream table of the onboard link (full-rate state streams).
    pub onboard_streams: StreamTable,
    /// Stream table of the monitoring link (slower state streams).
    pub gcs_streams: StreamTable,
}

/// The default message intervals of the onboard and monitoring links, s.
fn stream_defaults(cfg: &SimConfig) -> ([f64; STREAM_COUNT], [f64; STREAM_COUNT]) {
    let tel = cfg.telemetry;
    let onboard = [
        1.0,
        interval_for_hz(tel.onboard_state_hz),
        interval_for_hz(tel.onboard_state_hz),
        interval_for_hz(tel.onboard_state_hz),
        interval_for_hz(tel.sys_status_hz),
        interval_for_hz(tel.extended_sys_state_hz),
        interval_for_hz(tel.home_position_hz),
    ];
    let mut gcs = onboard;
    for slot in &mut gcs[1..=3] {
        *slot = interval_for_hz(tel.gcs_state_hz);
    }
    (onboard, gcs)
}

/// The simulated fleet.
pub struct World {
    pub cfg: SimConfig,
    pub vehicles: Vec<Instance>,
    pub env: Env,
    /// Physics steps done; simulated time is `tick · dt`.
    pub tick: u64,
    faults: Vec<ScheduledFault>,
    next_fault: usize,
    /// The truth of every vehicle after the last step.
    pub truth: Vec<VehicleTruth>,
    ready_done: bool,
    pub counters: ProtocolCounters,
    pending: Vec<Control>,
    wind_calm: bool,
}

impl World {
    /// Builds every vehicle of a validated `cfg`, asking `make_links` for each one's links
    /// (index 0 must be the onboard link).
    pub fn new(
        cfg: SimConfig,
        mut make_links: impl FnMut(LinkPlan) -> Result<Vec<Link>>,
    ) -> Result<Self> {
        let (onboard_defaults, gcs_defaults) = stream_defaults(&cfg);
        if let Some(dir) = &cfg.signing.key_dir {
            signing::prepare_key_dir(dir).map_err(|e| anyhow!("--signing-key-dir: {e}"))?;
        }
        let key_file = match &cfg.signing.key_file {
            Some(path) => Some(signing::load_key_file(path).map_err(|e| anyhow!(e))?),
            None => None,
        };
        let mut vehicles = Vec::with_capacity(cfg.vehicles.len());
        for (i, spec) in cfg.vehicles.iter().enumerate() {
            let phase = if cfg.aligned_streams {
                0.0
            } else {
                stagger_phase(i)
            };
            let links = make_links(LinkPlan {
                index: i,
                system_id: cfg.system_id(i),
                onboard_streams: StreamTable::new(onboard_defaults, phase, 0.0),
                gcs_streams: StreamTable::new(gcs_defaults, (phase + 0.5).fract(), 0.0),
            })?;
            let mut inst = Instance::new(i, spec, &cfg, links);
            inst.signing = VehicleSigning::start(&cfg.signing, i, key_file.as_ref())
                .map_err(|e| anyhow!("vehicle {i}: {e}"))?;
            vehicles.push(inst);
        }
        let mut faults = cfg.faults.clone();
        faults.sort_by(|a, b| a.at_s.total_cmp(&b.at_s));
        let truth = vehicles.iter().map(|v| v.truth(0.0)).collect();
        let env = Env {
            t_s: 0.0,
            uplink: cfg.uplink,
            downlink: cfg.downlink,
            delay: DelayQueue::default(),
            velocity_fields: cfg.velocity_fields,
            noise: cfg.noise,
            load_permille: 0,
            signing_clock: SigningClock::Wall,
        };
        Ok(Self {
            wind_calm: cfg.wind.is_calm(),
            cfg,
            vehicles,
            env,
            tick: 0,
            faults,
            next_fault: 0,
            truth,
            ready_done: false,
            counters: ProtocolCounters::default(),
            pending: Vec::new(),
        })
    }

    /// Simulated time now (after the last step), s.
    pub fn t_s(&self) -> f64 {
        self.env.t_s
    }

    /// Queues a control for the start of the next step.
    pub fn queue(&mut self, c: Control) {
        self.pending.push(c);
    }

    /// Applies a control now.
    pub fn apply(&mut self, c: Control) {
        match c {
            Control::Inject(f) => self.apply_fault(f),
            Control::SetParam {
                vehicle,
                name,
                value,
            } => {
                for v in &mut self.vehicles {
                    if vehicle.is_none_or(|k| k == v.index) && v.params.set(&name, value).is_ok() {
                        v.apply_params();
                    }
                }
            }
        }
    }

    /// A datagram arrived on link `l` of vehicle `v` from `from` at the current time: cut links
    /// drop it, the uplink impairments may drop, delay or duplicate it, else it is handled now.
    pub fn receive(&mut self, v: usize, l: usize, bytes: &[u8], from: SocketAddr) {
        let World {
            vehicles,
            env,
            counters,
            ..
        } = self;
        let Some(inst) = vehicles.get_mut(v) else {
            return;
        };
        if l >= inst.links.len() {
            return;
        }
        if inst.link_cut(env.t_s) {
            inst.links[l].stats.rx_impaired += 1;
            return;
        }
        let imp = env.uplink;
        if imp.is_none() {
            protocol::handle_datagram(inst, l, bytes, from, env, counters);
            return;
        }
        if imp.loss > 0.0 && inst.rng.f64() < imp.loss {
            inst.links[l].stats.rx_impaired += 1;
            return;
        }
        let copies = if imp.duplicate > 0.0 && inst.rng.f64() < imp.duplicate {
            2
        } else {
            1
        };
        for _ in 0..copies {
            let delay = imp.latency_s + imp.jitter_s * inst.rng.f64();
            if delay > 0.0 {
                env.delay
                    .push(env.t_s + delay, v, l, Direction::Up, from, bytes);
            } else {
                protocol::handle_datagram(inst, l, bytes, from, env, counters);
            }
        }
    }

    /// Applies `fault` now; one naming a vehicle that does not exist is ignored (the owners
    /// refuse it before it gets here).
    fn apply_fault(&mut self, fault: Fault) {
        let t = self.env.t_s;
        let vehicle = fault.vehicle().and_then(|k| self.vehicles.get_mut(k));
        match (fault, vehicle) {
            (Fault::LinkCut { duration_s, .. }, Some(v)) => {
                v.link_cut_from_s = t;
                v.link_cut_until_s = duration_s.map_or(f64::INFINITY, |d| t + d);
            }
            (Fault::LinkRestore { .. }, Some(v)) => {
                v.link_cut_until_s = f64::NEG_INFINITY;
            }
            (Fault::NanAttitude { duration_s, .. }, Some(v)) => {
                v.nan_attitude_from_s = t;
                v.nan_attitude_until_s = t + duration_s;
            }
            (
                Fault::LinkCut { .. } | Fault::LinkRestore { .. } | Fault::NanAttitude { .. },
                None,
            ) => {}
            (Fault::Impair { uplink, downlink }, _) => {
                self.env.uplink = uplink;
                self.env.downlink = downlink;
            }
            (Fault::VelocityFields(vf), _) => self.env.velocity_fields = vf,
        }
    }

    /// One physics step (see the module header).
    pub fn step(&mut self) {
        let dt = self.cfg.dt_s();
        let t = self.tick as f64 * dt;
        self.env.t_s = t;

        while self.next_fault < self.faults.len() && self.faults[self.next_fault].at_s <= t + 1e-9 {
            let f = self.faults[self.next_fault].fault;
            self.apply_fault(f);
            self.next_fault += 1;
        }
        let pending = std::mem::take(&mut self.pending);
        for c in pending {
            self.apply(c);
        }
        self.release_delayed(t);

        if !self.ready_done && t >= self.cfg.ready_delay_s {
            self.ready_done = true;
            for v in &mut self.vehicles {
                v.autopilot.commander.set_ready();
            }
        }

        let wind = self.cfg.wind;
        let noise = self.env.noise;
        for v in &mut self.vehicles {
            v.step(t, dt, &wind, self.wind_calm, &noise);
            protocol::send_notices(v, &mut self.env);
        }

        self.tick += 1;
        let t1 = self.tick as f64 * dt;
        self.env.t_s = t1;

        let pack = self.cfg.pack_datagrams;
        for v in &mut self.vehicles {
            telemetry::send_due(v, &mut self.env);
            if pack {
                v.flush(&mut self.env);
            }
        }
        for (slot, v) in self.truth.iter_mut().zip(&self.vehicles) {
            *slot = v.truth(t1);
        }
    }

    fn release_delayed(&mut self, t: f64) {
        while let Some(d) = self.env.delay.pop_due(t) {
            match d.direction {
                Direction::Down => {
                    if let Some(link) = self
                        .vehicles
                        .get_mut(d.vehicle)
                        .and_then(|v| v.links.get_mut(d.link))
                    {
                        link.send_raw(&d.bytes, d.addr);
                    }
                }
                Direction::Up => {
                    let World {
                        vehicles,
                        env,
                        counters,
                        ..
                    } = self;
                    if let Some(inst) = vehicles.get_mut(d.vehicle) {
                        protocol::handle_datagram(inst, d.link, &d.bytes, d.addr, env, counters);
                    }
                }
            }
            self.env.delay.recycle(d);
        }
    }

    /// Every vehicle's signing counters, in vehicle order.
    pub fn signing_counters(&self) -> Vec<SigningCounters> {
        self.vehicles.iter().map(|v| v.signing.counters).collect()
    }

    /// How many vehicles have a signing key now.
    pub fn signing_active(&self) -> usize {
        self.vehicles
            .iter()
            .filter(|v| v.signing.is_active())
            .count()
    }

    /// Writes every vehicle's key and last timestamp back to the state directory.
    pub fn persist_signing(&self) -> Result<()> {
        for v in &self.vehicles {
            v.signing
                .persist()
                .map_err(|e| anyhow!("vehicle {}: {e}", v.index))?;
        }
        Ok(())
    }

    /// How many vehicles are armed, and how many of those are flying (off the ground), now.
    pub fn armed_and_airborne(&self) -> (usize, usize) {
        let armed = self.truth.iter().filter(|t| t.armed).count();
        let airborne = self
            .vehicles
            .iter()
            .zip(&self.truth)
            .filter(|(v, t)| t.armed && !v.physics.in_contact())
            .count();
        (armed, airborne)
    }
}
