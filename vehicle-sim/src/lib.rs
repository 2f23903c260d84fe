//! `vehicle_sim`: a multirotor simulator that speaks MAVLink 2 over UDP the way PX4 SITL does,
//! for any number of vehicles in one process, paced to the wall clock — or stepped by the caller
//! in lockstep, without sockets ([`Lockstep`]).
//!
//! # Using it from code
//!
//! ```no_run
//! use std::time::Duration;
//! use vehicle_sim::{Fault, PortScheme, SimConfig, Simulator};
//!
//! // The paper's four vehicles, PX4's port scheme moved by 2000 (onboard links send from
//! // 16580+i to 16540+i), no monitoring link.
//! let mut config = SimConfig::paper(4).unwrap();
//! config.ports = PortScheme { gcs_link: false, ..PortScheme::with_offset(2000) };
//! config.ready_delay_s = 0.5;
//! let sim = Simulator::spawn(config).unwrap();          // sockets are bound when this returns
//! for e in sim.endpoints() {
//!     println!("sys {} on {} -> {}", e.system_id, e.onboard_local, e.onboard_remote);
//! }
//! sim.wait_for_sim_time(1.0, Duration::from_secs(5));
//! for t in sim.truth() {
//!     println!("{} at {:.2} s: p {:?} v {:?} armed {}", t.system_id, t.t_s, t.p_ned_m, t.v_ned_mps, t.armed);
//! }
//! sim.inject(Fault::LinkCut { vehicle: 2, duration_s: Some(3.0) }).unwrap();
//! let report = sim.stop().unwrap();                       // also happens on drop
//! println!("{report}");
//! ```
//!
//! The same vehicles without sockets or a clock, one physics step per call (see [`lockstep`]):
//!
//! ```
//! use vehicle_sim::{Lockstep, SimConfig};
//!
//! let mut sim = Lockstep::new(SimConfig::paper(4).unwrap()).unwrap();
//! sim.step_until(0.5);
//! let mut telemetry = 0;
//! sim.drain_outgoing(|_vehicle, _datagram| telemetry += 1);   // what the onboard links sent
//! assert!(telemetry > 0 && sim.truth().iter().all(|t| t.frozen));
//! ```
//!
//! # Layout
//!
//! One concern per file; the pure pieces (no sockets, no clock) carry their own unit tests.
//!
//! - [`model`]: the rigid body of the paper's eqs. (1)-(2), fixed-step RK4. Pure.
//! - [`vehicle`]: the airframe around it: motor lag, thrust/torque limits, linear drag against
//!   the wind, angular damping, ground contact and the landed state. Pure.
//! - [`px4_sih`]: PX4 v1.15 SIH's default quadrotor (`--airframe px4-sih`) and PX4's default
//!   rate gains converted through PX4's control allocation into this simulator's units. Pure.
//! - [`wind`]: mean wind plus Ornstein-Uhlenbeck gusts. Pure.
//! - [`drift`]: an estimator's slow error of the published position (`--position-drift-*`). Pure.
//! - [`rate_control`]: PX4-like body-rate PID with feed-forward (`RateControl`). Pure.
//! - [`attitude_control`]: PX4-like quaternion attitude controller (tilt first, then yaw). Pure.
//! - [`position_control`]: hold/takeoff/land position and velocity control, thrust-to-attitude
//!   math, the per-step limits of the takeoff ramp. Pure.
//! - [`takeoff`]: PX4 v1.15's takeoff below the commander: the navigator's takeoff item (altitude,
//!   reached) and mc_pos_control's smooth takeoff (spool-up, ramp). Pure.
//! - [`commander`]: arming, PX4 modes and their custom-mode encoding, NAV_TAKEOFF as a mode change
//!   and Takeoff → Hold when the takeoff is done, PX4 v1.15's offboard signal (a setpoint within
//!   COM_OF_LOSS_T), offboard-loss failsafe (hold, then land), takeoff/landing detection texts,
//!   disarm after landing or without takeoff. Pure.
//! - [`autopilot`]: picks the controller chain for the mode and produces the rotor command; plays
//!   the navigator's takeoff and PX4's multicopter land detector. Pure.
//! - [`params`]: the parameters exposed over the parameter protocol (PX4 names where they exist).
//! - [`bounds`]: the accepted range of every number a run takes, shared by the command line,
//!   [`SimConfig::validate`] and scenario files. Pure.
//! - [`scenario`]: `ground`, `hover`, `paper`, the airframes (`quad`, `paper`, `px4-sih`) and TOML
//!   scenario files → per-vehicle specs.
//! - [`config`]: [`SimConfig`], everything a run is started with, its validation, and
//!   [`system_id_for`], the one rule for system ids.
//! - [`faults`]: link impairments, link cuts, NaN attitude, velocity-field modes.
//! - [`frame`]: MAVLink 1/2 framing into reusable buffers; tolerant decoding with counters.
//! - [`signing`]: MAVLink 2 signing as PX4 does it with a key: keys from SETUP_SIGNING or a key
//!   file kept in a state directory, signed output, unsigned/bad/replayed input dropped and
//!   counted per vehicle.
//! - [`streams`]: per-link message intervals (SET_MESSAGE_INTERVAL semantics) and staggering.
//! - [`link`]: one endpoint: its transport (UDP socket or in-memory outbox), peer tracking,
//!   sequence numbers, impairments, delay queue.
//! - [`instance`]: one vehicle = physics + flight stack + params + links + faults.
//! - [`telemetry`]: the periodic messages, built from the truth through the "estimator".
//! - [`protocol`]: what a vehicle answers: commands and ACKs, setpoints, params, timesync.
//! - [`truth`]: [`VehicleTruth`] snapshots and the CSV truth log.
//! - [`world`]: every vehicle and its one-step advance (faults, delayed datagrams, readiness,
//!   flight stacks, physics, telemetry, truth), with no clock and no sockets: shared by the two
//!   drivers below.
//! - [`sim`]: the single-threaded paced loop over UDP, [`Simulator::spawn`] and [`SimHandle`].
//! - [`lockstep`]: [`Lockstep`], the same world stepped by the caller: no sockets, no wall clock,
//!   no threads, bit-identical repeats.
//! - [`report`]: [`RunReport`] (real-time factor, CPU and peak memory from getrusage, the fleet's
//!   state at the end, link counters).
//! - [`cli`]: the command line → [`SimConfig`]; [`shutdown`]: Ctrl-C handling for the binary.
//!
//! # Wire behaviour
//!
//! Vehicle `i` is system [`system_id_for`]`(i, base)` = `1 + ((base - 1 + i) mod 254)` with
//! `base` = [`SimConfig::system_id_base`] (1 by default), component 1: ids stay in 1..=254 and
//! repeat every 254 vehicles, each on its own link. Its onboard link binds `14580+i` and sends to
//! `14540+i`; its monitoring link binds `18570+i` and sends to `14550`; both answer whoever last
//! sent them a valid frame ([`PortScheme`] moves every port). HEARTBEAT 1 Hz (quadrotor, PX4,
//! custom mode = main << 16 | sub << 24); ATTITUDE_QUATERNION, ATTITUDE, LOCAL_POSITION_NED at
//! 50 Hz on the onboard link and 10 Hz on the monitoring link (PX4's GCS link is also slower, and
//! 1000 vehicles would otherwise double the send load); SYS_STATUS 2 Hz (with PX4's
//! MAV_SYS_STATUS_PREARM_CHECK health bit while arming would be allowed), EXTENDED_SYS_STATE
//! 1 Hz, HOME_POSITION 0.5 Hz. The state streams start only once the vehicle is ready
//! ([`SimConfig::ready_delay_s`]).

pub mod attitude_control;
pub mod autopilot;
pub mod bounds;
pub mod cli;
pub mod commander;
pub mod config;
pub mod drift;
pub mod faults;
pub mod frame;
pub mod instance;
pub mod link;
pub mod lockstep;
pub mod model;
pub mod params;
pub mod position_control;
pub mod protocol;
pub mod px4_sih;
pub mod rate_control;
pub mod report;
pub mod rng;
pub mod scenario;
pub mod shutdown;
pub mod signing;
pub mod sim;
pub mod streams;
pub mod takeoff;
pub mod telemetry;
pub mod truth;
pub mod vehicle;
pub mod wind;
pub mod world;

pub use commander::FlightMode;
pub use config::{
    system_id_for, NoiseConfig, PortScheme, SimConfig, TelemetryRates, TruthLogConfig,
};
pub use faults::{Fault, Impairment, ScheduledFault, VelocityFields};
pub use lockstep::Lockstep;
pub use report::RunReport;
pub use scenario::{AirframeKind, LocalOrigin, VehicleSpec};
pub use signing::{SigningConfig, SigningCounters};
pub use sim::{SimHandle, Simulator, VehicleEndpoints};
pub use truth::VehicleTruth;
pub use vehicle::Airframe;
pub use wind::WindConfig;
