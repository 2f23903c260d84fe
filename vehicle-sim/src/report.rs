//! How a run went: the counters and timings [`RunReport`] carries back from the simulator
//! thread, CPU time from `getrusage`, and the text `--report` prints.

use std::fmt;

use crate::frame::RxCounters;
use crate::link::LinkStats;
use crate::protocol::ProtocolCounters;

/// CPU seconds (user + system) used by the calling thread (Linux) or process (elsewhere).
pub fn thread_cpu_s() -> f64 {
    #[cfg(target_os = "linux")]
    let who = libc::RUSAGE_THREAD;
    #[cfg(not(target_os = "linux"))]
    let who = libc::RUSAGE_SELF;
    rusage_s(who)
}

/// CPU seconds (user + system) used by the whole process.
pub fn process_cpu_s() -> f64 {
    rusage_s(libc::RUSAGE_SELF)
}

fn rusage_s(who: libc::c_int) -> f64 {
    let mut u = std::mem::MaybeUninit::<libc::rusage>::zeroed();
    // SAFETY: getrusage writes a complete rusage into the buffer it is given.
    let r = unsafe { libc::getrusage(who, u.as_mut_ptr()) };
    if r != 0 {
        return f64::NAN;
    }
    // SAFETY: initialised by the successful call above.
    let u = unsafe { u.assume_init() };
    let tv = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
    tv(u.ru_utime) + tv(u.ru_stime)
}

/// The outcome of a run.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RunReport {
    pub vehicles: usize,
    pub physics_hz: f64,
    pub sim_time_s: f64,
    pub wall_s: f64,
    /// Simulated seconds per wall second.
    pub realtime_factor: f64,
    /// CPU seconds of the simulator thread.
    pub cpu_s: f64,
    /// Physics steps that started more than one step late.
    pub late_steps: u64,
    /// Times the loop fell so far behind that it gave up catching up (simulated time lost).
    pub slips: u64,
    pub slipped_s: f64,
    pub max_lag_s: f64,
    pub links: LinkStats,
    pub protocol: ProtocolCounters,
}

impl RunReport {
    /// Fraction of one core used, on average.
    pub fn cpu_fraction(&self) -> f64 {
        if self.wall_s > 0.0 {
            self.cpu_s / self.wall_s
        } else {
            0.0
        }
    }

    /// CPU microseconds spent per vehicle per simulated second.
    pub fn cpu_us_per_vehicle_sim_s(&self) -> f64 {
        if self.sim_time_s > 0.0 && self.vehicles > 0 {
            self.cpu_s * 1e6 / self.vehicles as f64 / self.sim_time_s
        } else {
            0.0
        }
    }
}

impl fmt::Display for RunReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let rx: &RxCounters = &self.links.rx;
        writeln!(f, "vehicles            {}", self.vehicles)?;
        writeln!(f, "physics             {} Hz", self.physics_hz)?;
        writeln!(f, "simulated time      {:.3} s", self.sim_time_s)?;
        writeln!(f, "wall time           {:.3} s", self.wall_s)?;
        writeln!(f, "real-time factor    {:.4}", self.realtime_factor)?;
        writeln!(
            f,
            "cpu (sim thread)    {:.3} s = {:.1} % of one core",
            self.cpu_s,
            100.0 * self.cpu_fraction()
        )?;
        writeln!(
            f,
            "cpu per vehicle     {:.1} us per simulated s ({:.4} % of a core)",
            self.cpu_us_per_vehicle_sim_s(),
            100.0 * self.cpu_fraction() / self.vehicles.max(1) as f64
        )?;
        writeln!(
            f,
            "late steps          {} (max lag {:.1} ms), slips {} ({:.3} s lost)",
            self.late_steps,
            self.max_lag_s * 1e3,
            self.slips,
            self.slipped_s
        )?;
        writeln!(
            f,
            "sent                {} datagrams, {} bytes, {} send errors, {} dropped by impairments",
            self.links.tx_datagrams,
            self.links.tx_bytes,
            self.links.tx_errors,
            self.links.tx_impaired
        )?;
        writeln!(
            f,
            "received            {} datagrams, {} frames, {} malformed ({} bad CRC, {} truncated, {} unknown id, {} undecodable), {} junk bytes",
            rx.datagrams,
            rx.frames,
            rx.errors(),
            rx.bad_crc,
            rx.truncated,
            rx.unknown_id,
            rx.undecodable,
            rx.junk_bytes
        )?;
        write!(
            f,
            "protocol            {} commands, {} setpoints ({} ignored), {} not addressed to us",
            self.protocol.commands,
            self.protocol.setpoints,
            self.protocol.setpoints_ignored,
            self.protocol.not_for_us
        )
    }
}
