//! How a run went: the counters and timings [`RunReport`] carries back from the simulator
//! thread, CPU time and peak resident memory from `getrusage`, the fleet's state at the end, and
//! the text `--report` prints.

use std::fmt;

use crate::frame::RxCounters;
use crate::link::LinkStats;
use crate::protocol::ProtocolCounters;
use crate::signing::SigningCounters;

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

/// Peak resident set size of the whole process so far, bytes (`ru_maxrss`; 0 if unknown).
pub fn peak_rss_bytes() -> u64 {
    let Some(u) = rusage(libc::RUSAGE_SELF) else {
        return 0;
    };
    let max_rss = u64::try_from(u.ru_maxrss).unwrap_or(0);
    // Linux reports kibibytes, macOS bytes.
    if cfg!(target_os = "macos") {
        max_rss
    } else {
        max_rss * 1024
    }
}

fn rusage(who: libc::c_int) -> Option<libc::rusage> {
    let mut u = std::mem::MaybeUninit::<libc::rusage>::zeroed();
    // SAFETY: getrusage writes a complete rusage into the buffer it is given.
    let r = unsafe { libc::getrusage(who, u.as_mut_ptr()) };
    if r != 0 {
        return None;
    }
    // SAFETY: initialised by the successful call above.
    Some(unsafe { u.assume_init() })
}

fn rusage_s(who: libc::c_int) -> f64 {
    let Some(u) = rusage(who) else {
        return f64::NAN;
    };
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
    /// Vehicles armed when the run ended.
    pub armed_at_end: usize,
    /// Vehicles armed and off the ground when the run ended.
    pub airborne_at_end: usize,
    /// Peak resident memory of the process (`getrusage` ru_maxrss), bytes.
    pub peak_rss_bytes: u64,
    /// What signing dropped and accepted, per vehicle (in vehicle order).
    pub signing: Vec<SigningCounters>,
    /// Vehicles with a signing key when the run ended.
    pub signing_active_at_end: usize,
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
            "peak memory         {:.1} MiB resident (ru_maxrss of the process)",
            self.peak_rss_bytes as f64 / (1024.0 * 1024.0)
        )?;
        writeln!(
            f,
            "at the end          {} of {} armed, {} airborne",
            self.armed_at_end, self.vehicles, self.airborne_at_end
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
        )?;
        self.fmt_signing(f)
    }
}

/// Vehicles named one by one in the signing lines, then a total.
const SIGNING_LINES_MAX: usize = 16;

impl RunReport {
    /// The signing lines: only for a run where signing did something.
    fn fmt_signing(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let mut total = SigningCounters::default();
        for c in &self.signing {
            total.add(c);
        }
        if self.signing_active_at_end == 0 && total == SigningCounters::default() {
            return Ok(());
        }
        let line = |c: &SigningCounters| {
            format!(
                "dropped {} unsigned, {} bad signature, {} replayed; {} accepted unsigned; \
                 SETUP_SIGNING {} accepted, {} refused",
                c.unsigned,
                c.bad_signature,
                c.replayed,
                c.accepted_unsigned,
                c.setup_accepted,
                c.setup_refused
            )
        };
        write!(
            f,
            "\nsigning             {} of {} vehicles with a key; {}",
            self.signing_active_at_end,
            self.vehicles,
            line(&total)
        )?;
        for (i, c) in self.signing.iter().enumerate().take(SIGNING_LINES_MAX) {
            write!(f, "\n  vehicle {i:<10} {}", line(c))?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn peak_rss_grows_with_what_the_process_touches() {
        let before = peak_rss_bytes();
        assert!(before > 0, "ru_maxrss is reported");
        let touched_bytes = 64 * 1024 * 1024;
        let block = vec![1u8; touched_bytes];
        let after = peak_rss_bytes();
        assert!(block.iter().all(|b| *b == 1));
        assert!(
            after >= before.max(touched_bytes as u64),
            "peak {after} B after touching {touched_bytes} B (was {before} B)"
        );
    }

    #[test]
    fn signing_lines_appear_only_when_signing_did_something_and_name_each_vehicle() {
        let quiet = RunReport {
            vehicles: 2,
            signing: vec![SigningCounters::default(); 2],
            ..RunReport::default()
        };
        assert!(!quiet.to_string().contains("signing"), "{quiet}");
        let r = RunReport {
            vehicles: 2,
            signing_active_at_end: 2,
            signing: vec![
                SigningCounters::default(),
                SigningCounters {
                    unsigned: 3,
                    bad_signature: 2,
                    replayed: 1,
                    ..SigningCounters::default()
                },
            ],
            ..RunReport::default()
        };
        let text = r.to_string();
        assert!(text.contains("2 of 2 vehicles with a key"), "{text}");
        assert!(
            text.contains("vehicle 1          dropped 3 unsigned, 2 bad signature, 1 replayed"),
            "{text}"
        );
    }

    #[test]
    fn the_printed_report_carries_memory_and_the_fleet_state() {
        let r = RunReport {
            vehicles: 4,
            armed_at_end: 4,
            airborne_at_end: 3,
            peak_rss_bytes: 3 * 1024 * 1024,
            ..RunReport::default()
        };
        let text = r.to_string();
        assert!(text.contains("peak memory         3.0 MiB"), "{text}");
        assert!(text.contains("4 of 4 armed, 3 airborne"), "{text}");
    }
}
