//! The simulator driven step by step from the caller's own thread: the same vehicles, flight
//! stacks, physics, telemetry, faults, impairments and truth as the paced simulator (both run
//! [`crate::world::World`]), but no sockets, no wall clock and no threads. A test advances it in
//! lockstep with its own control loop, so that two runs with the same configuration and the same
//! inputs give bit-identical truth and bytes, and a 60 s flight takes as long as its computing.
//!
//! ```
//! use vehicle_sim::lockstep::Lockstep;
//! use vehicle_sim::SimConfig;
//!
//! let mut sim = Lockstep::new(SimConfig::paper(4).unwrap()).unwrap();
//! while sim.t_s() < 1.0 {
//!     sim.step();                                   // one physics step, dt = 1/physics_hz
//!     sim.drain_outgoing(|vehicle, datagram| {
//!         // Every datagram vehicle `vehicle`'s onboard link sent, in send order.
//!         let _ = (vehicle, datagram);
//!     });
//! }
//! assert!(sim.truth().iter().all(|t| t.frozen));
//! ```
//!
//! The API:
//! - [`Lockstep::new`] validates the configuration as [`crate::Simulator::spawn`] does, except
//!   the ports, which are ignored: each vehicle has one link, its onboard link, with an in-memory
//!   transport (no monitoring link, whatever `ports.gcs_link` says).
//! - [`Lockstep::step`] runs exactly one physics step; [`Lockstep::t_s`] is the simulated time
//!   after it and [`Lockstep::dt_s`] the step.
//! - [`Lockstep::deliver`] hands in a datagram arriving on a vehicle's onboard link from the
//!   ground station at the current time, through the uplink impairment (the vehicle's seeded
//!   random numbers) and link cuts; commands, setpoints and parameter requests are answered as
//!   over UDP (a COMMAND_LONG gets its COMMAND_ACK in the next [`Lockstep::drain_outgoing`]).
//! - [`Lockstep::drain_outgoing`] hands over every datagram each onboard link has sent since the
//!   last call (after the downlink impairment and latency), vehicle by vehicle, in send order.
//! - [`Lockstep::truth`], [`Lockstep::inject`], [`Lockstep::set_param`] as on
//!   [`crate::SimHandle`], but applied at once (at the current time, which is when the next step
//!   starts); [`Lockstep::arm_offboard`] arms a vehicle in OFFBOARD as if the arm and mode
//!   commands had been accepted.
//! - Signing ([`crate::signing`], `SimConfig::signing`): as in the paced simulator, except that
//!   the signing clock is `signing.lockstep_epoch` plus the simulated time (the wall clock is
//!   read once, when the simulator is built, if no epoch is given), and the timestamps are not
//!   written back to the state directory at the end (there is no end; SETUP_SIGNING writes its
//!   record at once). [`Lockstep::signing_counters`] says what each vehicle dropped.
//!
//! Not here: the truth log and the status lines (read [`Lockstep::truth`]), and SYS_STATUS.load
//! (always 0: there is no loop to measure).

use std::net::{IpAddr, Ipv4Addr, SocketAddr};

use anyhow::{anyhow, bail, Result};

use crate::config::SimConfig;
use crate::faults::Fault;
use crate::link::{Link, LinkKind, LinkStats};
use crate::protocol::ProtocolCounters;
use crate::signing::{wall_timestamp, SigningClock, SigningCounters};
use crate::truth::VehicleTruth;
use crate::world::{Control, World};

/// Where delivered datagrams come from, as the vehicles see it (their reply address).
pub const GROUND_STATION_ADDR: SocketAddr =
    SocketAddr::new(IpAddr::V4(Ipv4Addr::LOCALHOST), 14_540);

/// A simulator that advances only when told to.
pub struct Lockstep {
    world: World,
}

impl Lockstep {
    /// Builds every vehicle of `config` (validated like [`crate::Simulator::spawn`]; the ports
    /// are ignored).
    pub fn new(config: SimConfig) -> Result<Self> {
        config
            .validate_simulation()
            .map_err(|e| anyhow!("invalid configuration: {e}"))?;
        let pack = config.pack_datagrams;
        let epoch = match config.signing.lockstep_epoch {
            Some(e) => e,
            None if config.signing.is_configured() => wall_timestamp(),
            None => 0,
        };
        let mut world = World::new(config, |plan| {
            Ok(vec![Link::in_memory(
                LinkKind::Onboard,
                GROUND_STATION_ADDR,
                plan.onboard_streams,
                plan.system_id,
                pack,
            )])
        })?;
        world.env.signing_clock = SigningClock::SimTime { epoch };
        Ok(Self { world })
    }

    /// Exactly one physics step of [`Lockstep::dt_s`].
    pub fn step(&mut self) {
        self.world.step();
    }

    /// Steps until the simulated time reaches `t_s` (at least `t_s`, at most one step past).
    pub fn step_until(&mut self, t_s: f64) {
        while self.world.t_s() < t_s - 1e-9 {
            self.world.step();
        }
    }

    /// Simulated time after the last step, s (0 before the first).
    pub fn t_s(&self) -> f64 {
        self.world.t_s()
    }

    /// The physics step, s.
    pub fn dt_s(&self) -> f64 {
        self.world.cfg.dt_s()
    }

    /// Steps done so far.
    pub fn steps(&self) -> u64 {
        self.world.tick
    }

    pub fn vehicle_count(&self) -> usize {
        self.world.vehicles.len()
    }

    /// The configuration the simulator was built from.
    pub fn config(&self) -> &SimConfig {
        &self.world.cfg
    }

    /// The system id of vehicle `vehicle`.
    pub fn system_id(&self, vehicle: usize) -> Option<u8> {
        self.world.vehicles.get(vehicle).map(|v| v.system_id)
    }

    fn check_vehicle(&self, vehicle: usize) -> Result<()> {
        let n = self.world.vehicles.len();
        if vehicle >= n {
            bail!("no vehicle {vehicle}: there are {n} (indices from 0)");
        }
        Ok(())
    }

    /// A datagram from the ground station arriving now on vehicle `vehicle`'s onboard link.
    pub fn deliver(&mut self, vehicle: usize, datagram: &[u8]) -> Result<()> {
        self.check_vehicle(vehicle)?;
        self.world
            .receive(vehicle, 0, datagram, GROUND_STATION_ADDR);
        Ok(())
    }

    /// Every datagram the onboard links sent since the last call, as `f(vehicle, datagram)`,
    /// vehicle by vehicle, each vehicle's in send order.
    pub fn drain_outgoing(&mut self, mut f: impl FnMut(usize, &[u8])) {
        for (i, v) in self.world.vehicles.iter_mut().enumerate() {
            if let Some(outbox) = v.links[0].outbox_mut() {
                outbox.drain(|d| f(i, d));
            }
        }
    }

    /// The truth of every vehicle after the last step.
    pub fn truth(&self) -> &[VehicleTruth] {
        &self.world.truth
    }

    /// The truth of vehicle `index` after the last step.
    pub fn vehicle_truth(&self, index: usize) -> Option<&VehicleTruth> {
        self.world.truth.get(index)
    }

    /// Applies a fault now (checked like [`crate::SimHandle::inject`]).
    pub fn inject(&mut self, fault: Fault) -> Result<()> {
        if let Some(k) = fault.vehicle() {
            self.check_vehicle(k)?;
        }
        fault
            .validate(self.world.vehicles.len())
            .map_err(|e| anyhow!(e))?;
        self.world.apply(Control::Inject(fault));
        Ok(())
    }

    /// Sets a parameter now on one vehicle (`Some(index)`) or on all, as PARAM_SET would; an
    /// unknown name, a read-only parameter or a value out of range is refused.
    pub fn set_param(&mut self, vehicle: Option<usize>, name: &str, value: f64) -> Result<()> {
        if let Some(k) = vehicle {
            self.check_vehicle(k)?;
        }
        let mut probe = crate::params::Params::new(|_| 0.0);
        probe.set(name, value).map_err(|e| anyhow!("{e}"))?;
        self.world.apply(Control::SetParam {
            vehicle,
            name: name.to_string(),
            value,
        });
        Ok(())
    }

    /// Arms vehicle `vehicle` in OFFBOARD now, as if COMPONENT_ARM_DISARM and DO_SET_MODE had
    /// been accepted (readiness is not waited for). It needs a valid offboard setpoint delivered
    /// within COM_OF_LOSS_T, as PX4 does; a vehicle of the paper scenario is released from its
    /// frozen state at the next step.
    pub fn arm_offboard(&mut self, vehicle: usize) -> Result<()> {
        self.check_vehicle(vehicle)?;
        let t = self.world.t_s();
        self.world.vehicles[vehicle]
            .autopilot
            .commander
            .force_arm_offboard(t)
            .map_err(|e| {
                anyhow!("vehicle {vehicle}: cannot arm in offboard: {e}; deliver a SET_ATTITUDE_TARGET first")
            })
    }

    /// The counters of vehicle `vehicle`'s onboard link.
    pub fn link_stats(&self, vehicle: usize) -> Option<LinkStats> {
        self.world.vehicles.get(vehicle).map(|v| v.links[0].stats)
    }

    /// What signing dropped and accepted on vehicle `vehicle`.
    pub fn signing_counters(&self, vehicle: usize) -> Option<SigningCounters> {
        self.world.vehicles.get(vehicle).map(|v| v.signing.counters)
    }

    /// Whether vehicle `vehicle` has a signing key (signs what it sends, checks what it gets).
    pub fn signing_active(&self, vehicle: usize) -> Option<bool> {
        self.world
            .vehicles
            .get(vehicle)
            .map(|v| v.signing.is_active())
    }

    /// The signing timestamp of the simulated time now.
    pub fn signing_now(&self) -> u64 {
        self.world.env.signing_clock.now(self.world.t_s())
    }

    /// What the vehicles did with what they received, summed over the fleet.
    pub fn protocol_counters(&self) -> ProtocolCounters {
        self.world.counters
    }
}
