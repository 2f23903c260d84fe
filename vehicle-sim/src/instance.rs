//! One simulated vehicle, as much as a PX4 SITL instance is: physics, flight stack, parameters,
//! its MAVLink links, its faults and its random numbers. The world (`world.rs`) owns a list of
//! these and lends each one an [`Env`] for the shared pieces (time, impairments, delay queue).

use mavlink::MessageData;
use nalgebra::Vector3;

use crate::autopilot::Autopilot;
use crate::commander::{Commander, CommanderParams, Notice};
use crate::config::{NoiseConfig, SimConfig};
use crate::drift::Drift;
use crate::faults::{Impairment, VelocityFields};
use crate::link::{DelayQueue, Link, Sign, TxPath};
use crate::params::{ParamId, Params};
use crate::position_control::{PositionControl, PositionGains};
use crate::rate_control::RateControl;
use crate::scenario::VehicleSpec;
use crate::signing::{SigningClock, VehicleSigning};
use crate::takeoff::TakeoffParams;
use crate::truth::VehicleTruth;
use crate::vehicle::VehiclePhysics;
use crate::wind::{Gust, WindConfig};

/// PX4 SITL's default home (Zurich), which the local frames are pinned to.
pub const HOME_LAT_DEG: f64 = 47.397_742;
pub const HOME_LON_DEG: f64 = 8.545_594;
pub const HOME_ALT_M: f64 = 488.0;
const EARTH_RADIUS_M: f64 = 6_371_000.0;

/// The shared pieces a vehicle needs while handling a message or sending telemetry.
pub struct Env {
    /// Current simulated time, s.
    pub t_s: f64,
    pub uplink: Impairment,
    pub downlink: Impairment,
    pub delay: DelayQueue,
    pub velocity_fields: VelocityFields,
    pub noise: NoiseConfig,
    /// Load of the simulator loop, ‰ of its time budget (SYS_STATUS.load).
    pub load_permille: u16,
    /// What signing timestamps are taken from.
    pub signing_clock: SigningClock,
}

/// Global position (degE7, degE7, mm AMSL) of a common-frame NED point, flat-earth around home.
pub fn global_of(p_ned_m: &Vector3<f64>) -> (i32, i32, i32) {
    let lat = HOME_LAT_DEG + (p_ned_m.x / EARTH_RADIUS_M).to_degrees();
    let lon = HOME_LON_DEG
        + (p_ned_m.y / (EARTH_RADIUS_M * HOME_LAT_DEG.to_radians().cos())).to_degrees();
    let alt = HOME_ALT_M - p_ned_m.z;
    (
        (lat * 1e7).round() as i32,
        (lon * 1e7).round() as i32,
        (alt * 1e3).round() as i32,
    )
}

pub struct Instance {
    pub index: usize,
    pub system_id: u8,
    pub physics: VehiclePhysics,
    pub autopilot: Autopilot,
    pub params: Params,
    pub links: Vec<Link>,
    pub origin_ned_m: Vector3<f64>,
    /// Home in the local frame (the spawn point).
    pub home_local_m: Vector3<f64>,
    /// Home as latitude, longitude (degE7) and altitude (mm).
    pub home_global: (i32, i32, i32),
    /// The local frame's origin as latitude, longitude (degE7) and altitude (mm).
    pub origin_global: (i32, i32, i32),
    pub rng: fastrand::Rng,
    gust: Gust,
    /// The estimator's slow error of the published position.
    pub drift: Drift,
    /// The links are silent (both ways) while `t_s < link_cut_until_s`.
    pub link_cut_until_s: f64,
    pub link_cut_from_s: f64,
    pub nan_attitude_until_s: f64,
    pub nan_attitude_from_s: f64,
    pub notices: Vec<Notice>,
    pub last_wind_mps: Vector3<f64>,
    /// The signing key, timestamps and counters (inactive: nothing signed, nothing checked).
    pub signing: VehicleSigning,
}

impl Instance {
    pub fn new(index: usize, spec: &VehicleSpec, cfg: &SimConfig, links: Vec<Link>) -> Self {
        let system_id = cfg.system_id(index);
        let airframe = spec.airframe.clone();
        let physics = VehiclePhysics::new(airframe.clone(), spec.spawn, spec.frozen_until_offboard);
        let c = CommanderParams::default();
        let t = TakeoffParams::default();
        let mut params = Params::new(|id| match id {
            ParamId::ComOfLossT => c.of_loss_t_s,
            ParamId::ComDisarmLand => c.disarm_land_s,
            ParamId::ComDisarmPrflt => c.disarm_preflight_s,
            ParamId::SimOblHoldT => c.obl_hold_t_s,
            ParamId::MpcThrHover => airframe.hover_thrust().clamp(0.05, 0.95),
            ParamId::MpcLandSpeed => 0.7,
            ParamId::McRollP => 6.5,
            ParamId::McPitchP => 6.5,
            ParamId::McYawP => 2.8,
            ParamId::MavSysId => f64::from(system_id),
            ParamId::SimMass => airframe.params.mass_kg,
            ParamId::SimThrustMax => airframe.params.thrust_max_n,
            ParamId::SimTorqMaxXy => airframe.params.torque_max_nm.x,
            ParamId::SimTorqMaxZ => airframe.params.torque_max_nm.z,
            ParamId::SimMotorTau => airframe.motor_tau_s,
            ParamId::SimDrag => airframe.drag_n_per_mps,
            ParamId::SimAngDrag => airframe.angular_drag_nm_per_radps,
            ParamId::SimRateP => spec.rate_gains.p.x,
            ParamId::SimRateI => spec.rate_gains.i.x,
            ParamId::SimRateD => spec.rate_gains.d.x,
            ParamId::SimRateFf => spec.rate_gains.ff.x,
            ParamId::SimYawrateP => spec.rate_gains.p.z,
            ParamId::SimYawrateI => spec.rate_gains.i.z,
            ParamId::MisTakeoffAlt => t.mis_takeoff_alt_m,
            ParamId::MpcTkoSpeed => t.tko_speed_mps,
            ParamId::MpcTkoRampT => t.tko_ramp_t_s,
            ParamId::ComSpoolupTime => t.spoolup_time_s,
            ParamId::NavMcAltRad => t.alt_acceptance_m,
        });
        for (name, value) in &cfg.params {
            // Validated with the configuration; a failure here cannot happen.
            let _ = params.set(name, *value);
        }
        let commander = Commander::new(c, spec.mode, spec.armed);
        let autopilot = Autopilot::new(
            commander,
            RateControl::new(spec.rate_gains),
            PositionControl::new(PositionGains::default()),
            airframe.hover_thrust(),
        );
        let home_common = {
            let mut h = spec.spawn.p_m;
            if let Some(z) = airframe.ground_z_m {
                h.z = z;
            }
            h
        };
        let mut autopilot = autopilot;
        autopilot.home_ned_m = home_common;
        let mut inst = Self {
            index,
            system_id,
            physics,
            autopilot,
            params,
            links,
            origin_ned_m: spec.origin_ned_m,
            home_local_m: home_common - spec.origin_ned_m,
            home_global: global_of(&home_common),
            origin_global: global_of(&spec.origin_ned_m),
            rng: fastrand::Rng::with_seed(
                cfg.seed
                    .wrapping_mul(0x9E37_79B9_7F4A_7C15)
                    .wrapping_add(index as u64),
            ),
            gust: Gust::default(),
            drift: Drift::default(),
            link_cut_until_s: f64::NEG_INFINITY,
            link_cut_from_s: f64::NEG_INFINITY,
            nan_attitude_until_s: f64::NEG_INFINITY,
            nan_attitude_from_s: f64::NEG_INFINITY,
            notices: Vec::new(),
            last_wind_mps: Vector3::zeros(),
            signing: VehicleSigning::default(),
        };
        inst.apply_params();
        inst
    }

    /// Pushes the parameter values into the physics and the controllers.
    pub fn apply_params(&mut self) {
        let p = &self.params;
        let mut airframe = self.physics.airframe.clone();
        airframe.params.mass_kg = p.get(ParamId::SimMass);
        airframe.params.thrust_max_n = p.get(ParamId::SimThrustMax);
        airframe.params.torque_max_nm = Vector3::new(
            p.get(ParamId::SimTorqMaxXy),
            p.get(ParamId::SimTorqMaxXy),
            p.get(ParamId::SimTorqMaxZ),
        );
        airframe.motor_tau_s = p.get(ParamId::SimMotorTau);
        airframe.drag_n_per_mps = p.get(ParamId::SimDrag);
        airframe.angular_drag_nm_per_radps = p.get(ParamId::SimAngDrag);
        self.physics.set_airframe(airframe);

        let ap = &mut self.autopilot;
        ap.commander.params = CommanderParams {
            of_loss_t_s: p.get(ParamId::ComOfLossT),
            obl_hold_t_s: p.get(ParamId::SimOblHoldT),
            disarm_land_s: p.get(ParamId::ComDisarmLand),
            disarm_preflight_s: p.get(ParamId::ComDisarmPrflt),
        };
        ap.hover_thrust = p.get(ParamId::MpcThrHover);
        ap.land_speed_mps = p.get(ParamId::MpcLandSpeed);
        ap.takeoff_params = TakeoffParams {
            mis_takeoff_alt_m: p.get(ParamId::MisTakeoffAlt),
            tko_speed_mps: p.get(ParamId::MpcTkoSpeed),
            tko_ramp_t_s: p.get(ParamId::MpcTkoRampT),
            spoolup_time_s: p.get(ParamId::ComSpoolupTime),
            alt_acceptance_m: p.get(ParamId::NavMcAltRad),
        };
        ap.attitude.p = Vector3::new(
            p.get(ParamId::McRollP),
            p.get(ParamId::McPitchP),
            p.get(ParamId::McYawP),
        );
        let g = &mut ap.rate.gains;
        g.p = Vector3::new(
            p.get(ParamId::SimRateP),
            p.get(ParamId::SimRateP),
            p.get(ParamId::SimYawrateP),
        );
        g.i = Vector3::new(
            p.get(ParamId::SimRateI),
            p.get(ParamId::SimRateI),
            p.get(ParamId::SimYawrateI),
        );
        g.d = Vector3::new(p.get(ParamId::SimRateD), p.get(ParamId::SimRateD), g.d.z);
        g.ff = Vector3::new(p.get(ParamId::SimRateFf), p.get(ParamId::SimRateFf), g.ff.z);
    }

    pub fn link_cut(&self, t_s: f64) -> bool {
        t_s >= self.link_cut_from_s && t_s < self.link_cut_until_s
    }

    pub fn nan_attitude(&self, t_s: f64) -> bool {
        t_s >= self.nan_attitude_from_s && t_s < self.nan_attitude_until_s
    }

    /// One physics step from `t_s`: flight stack, release of a frozen vehicle, wind, physics.
    pub fn step(
        &mut self,
        t_s: f64,
        dt_s: f64,
        wind: &WindConfig,
        calm: bool,
        noise: &NoiseConfig,
    ) {
        let command = self
            .autopilot
            .update(t_s, dt_s, &self.physics, &mut self.notices);
        if self.physics.is_frozen() {
            let c = &self.autopilot.commander;
            if c.armed()
                && c.mode() == crate::commander::FlightMode::Offboard
                && self.autopilot.has_setpoint()
            {
                self.physics.release(&command);
            }
        }
        let wind_mps = if calm {
            Vector3::zeros()
        } else {
            self.gust.step(wind, &mut self.rng, dt_s)
        };
        self.last_wind_mps = wind_mps;
        self.drift.step(noise, &mut self.rng, dt_s);
        let info = self.physics.step(&command, &wind_mps, dt_s);
        self.autopilot.after_step(&info);
    }

    /// The truth at `t_s`.
    pub fn truth(&self, t_s: f64) -> VehicleTruth {
        let s = self.physics.state();
        let c = &self.autopilot.commander;
        let (main_mode, sub_mode) = c.mode().px4_modes();
        VehicleTruth {
            index: self.index,
            system_id: self.system_id,
            t_s,
            p_ned_m: s.p_m,
            v_ned_mps: s.v_mps,
            q: s.attitude(),
            w_frd_radps: s.w_radps,
            thrust_n: self.physics.actuator().thrust_n,
            thrust_cmd_n: self.autopilot.output().command.thrust_n,
            armed: c.armed(),
            main_mode,
            sub_mode,
            landed: self.physics.landed(),
            frozen: self.physics.is_frozen(),
            ready: c.ready(),
            origin_ned_m: self.origin_ned_m,
        }
    }

    /// Sends `msg` on link `l`, through the downlink impairments.
    pub fn send<D: MessageData>(&mut self, l: usize, msg: &D, env: &mut Env) {
        let cut = self.link_cut(env.t_s);
        let sign = signer(&mut self.signing, env);
        let mut tx = TxPath {
            t_s: env.t_s,
            impairment: &env.downlink,
            cut,
            rng: &mut self.rng,
            delay: &mut env.delay,
            vehicle: self.index,
            link: l,
            sign,
        };
        self.links[l].send(msg, &mut tx);
    }

    /// Sends a COMMAND_ACK on link `l` to the commander `to` (system, component).
    pub fn send_ack(&mut self, l: usize, command: u16, result: u8, to: (u8, u8), env: &mut Env) {
        let cut = self.link_cut(env.t_s);
        let sign = signer(&mut self.signing, env);
        let mut tx = TxPath {
            t_s: env.t_s,
            impairment: &env.downlink,
            cut,
            rng: &mut self.rng,
            delay: &mut env.delay,
            vehicle: self.index,
            link: l,
            sign,
        };
        self.links[l].send_command_ack(command, result, to, &mut tx);
    }

    /// Sends what packing has queued on every link.
    pub fn flush(&mut self, env: &mut Env) {
        let cut = self.link_cut(env.t_s);
        for (l, link) in self.links.iter_mut().enumerate() {
            let mut tx = TxPath {
                t_s: env.t_s,
                impairment: &env.downlink,
                cut,
                rng: &mut self.rng,
                delay: &mut env.delay,
                vehicle: self.index,
                link: l,
                sign: None,
            };
            link.flush(&mut tx);
        }
    }
}

/// The signing half of a send path: only a vehicle with a key reads the signing clock.
fn signer<'a>(signing: &'a mut VehicleSigning, env: &Env) -> Option<Sign<'a>> {
    if !signing.is_active() {
        return None;
    }
    let now = env.signing_clock.now(env.t_s);
    Some(Sign {
        state: signing,
        now,
    })
}
