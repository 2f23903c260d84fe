//! Ground truth, for tests and plots: the snapshot [`VehicleTruth`] that
//! [`crate::SimHandle::truth`] returns and the CSV truth log written from the same values.
//! Positions are in the common NED frame (not shifted by a vehicle's local origin).

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::Path;

use nalgebra::{UnitQuaternion, Vector3};

/// The true state of one vehicle at `t_s`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VehicleTruth {
    /// Index from 0.
    pub index: usize,
    /// [`crate::config::system_id_for`] of the index.
    pub system_id: u8,
    /// Simulated time, s.
    pub t_s: f64,
    pub p_ned_m: Vector3<f64>,
    pub v_ned_mps: Vector3<f64>,
    /// Body-to-NED attitude (what ATTITUDE_QUATERNION carries).
    pub q: UnitQuaternion<f64>,
    /// Body FRD rates, rad/s.
    pub w_frd_radps: Vector3<f64>,
    /// Thrust the rotors produce (after lag and limits), N.
    pub thrust_n: f64,
    /// Thrust commanded by the autopilot, N.
    pub thrust_cmd_n: f64,
    pub armed: bool,
    /// PX4 main and sub mode (HEARTBEAT custom_mode).
    pub main_mode: u8,
    pub sub_mode: u8,
    pub landed: bool,
    /// Still held at its spawn state (paper scenario).
    pub frozen: bool,
    pub ready: bool,
    /// Position of the vehicle's local frame origin in the common frame.
    pub origin_ned_m: Vector3<f64>,
}

impl VehicleTruth {
    /// Position as LOCAL_POSITION_NED reports it (before noise).
    pub fn local_p_ned_m(&self) -> Vector3<f64> {
        self.p_ned_m - self.origin_ned_m
    }
}

/// Header of the truth log CSV.
pub const CSV_HEADER: &str = "t_s,vehicle,system_id,x_m,y_m,z_m,vx_mps,vy_mps,vz_mps,qw,qx,qy,qz,\
wx_radps,wy_radps,wz_radps,thrust_n,thrust_cmd_n,main_mode,sub_mode,armed,landed,frozen";

/// Buffered CSV writer of truth rows.
pub struct TruthLog {
    out: BufWriter<File>,
}

impl TruthLog {
    pub fn create(path: &Path) -> std::io::Result<Self> {
        let mut out = BufWriter::with_capacity(1 << 20, File::create(path)?);
        writeln!(out, "{CSV_HEADER}")?;
        Ok(Self { out })
    }

    pub fn write(&mut self, t: &VehicleTruth) -> std::io::Result<()> {
        let q = t.q.quaternion();
        writeln!(
            self.out,
            "{:.4},{},{},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.7},{:.7},{:.7},{:.7},{:.6},{:.6},{:.6},{:.4},{:.4},{},{},{},{},{}",
            t.t_s,
            t.index,
            t.system_id,
            t.p_ned_m.x,
            t.p_ned_m.y,
            t.p_ned_m.z,
            t.v_ned_mps.x,
            t.v_ned_mps.y,
            t.v_ned_mps.z,
            q.w,
            q.i,
            q.j,
            q.k,
            t.w_frd_radps.x,
            t.w_frd_radps.y,
            t.w_frd_radps.z,
            t.thrust_n,
            t.thrust_cmd_n,
            t.main_mode,
            t.sub_mode,
            u8::from(t.armed),
            u8::from(t.landed),
            u8::from(t.frozen),
        )
    }

    pub fn flush(&mut self) -> std::io::Result<()> {
        self.out.flush()
    }
}
