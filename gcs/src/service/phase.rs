//! Phase lock of the control tick to the telemetry it uses (issue 18: telemetry-in to
//! setpoint-out latency). The tick samples the newest attitude of every vehicle; if the vehicles
//! stream at the tick's rate and at about the same phase (PX4 instances whose streams started
//! together, `vehicle-sim --aligned-streams`), a tick placed just after their samples arrive uses
//! them fresh, where a free-running tick uses them on average half a period old.
//!
//! Each tick, the ages of the samples it used are read as phases on the circle of one period
//! (a sample that arrived just after the tick is a period old at the next one, so plain
//! statistics of the ages would mistake a tick inside the burst for a late one). Their circular
//! mean `c` (signed, in (-T/2, T/2]) is where the burst is, their circular spread `σ` how wide
//! it is; the newest sample of a burst of width `W` is `√3 σ ≈ W/2` younger than its middle. The
//! tick moves its next deadline so that the newest sample is [`MARGIN_S`] old, at most
//! [`MAX_STEP_S`] per tick (so that the interval between two ticks never changes by more, and a
//! sample that arrives late once moves the tick very little). When the phases are not
//! concentrated (their resultant length, averaged over [`AVERAGE_TICKS`] ticks, below
//! [`MIN_RESULTANT`], or [`KEEP_RESULTANT`] once locked, so that a fleet near the threshold does
//! not lock and unlock every tick: streams spread over the period, as the simulator's default or
//! independent clocks give) no phase is better than another and the tick keeps its grid.

/// How old the newest sample of the burst should be when the tick reads it, s: the time its
/// datagram takes from the socket to the store, with room for a little jitter.
pub const MARGIN_S: f64 = 0.000_5;
/// Largest shift of one deadline, s.
pub const MAX_STEP_S: f64 = 0.000_2;
/// Below this resultant length (1: every phase equal, 0: spread evenly), averaged over about
/// [`AVERAGE_TICKS`] ticks, the tick does not lock.
pub const MIN_RESULTANT: f64 = 0.6;
/// Once locked, the tick stays locked down to this averaged resultant length.
pub const KEEP_RESULTANT: f64 = 0.4;
/// Ticks over which the phases' resultant is averaged (exponentially) before the lock decides:
/// samples that bunch at a different phase every tick (a simulator catching up after a late
/// step) average out, a fleet that streams in phase does not.
pub const AVERAGE_TICKS: f64 = 25.0;
/// The fraction of the phase error corrected per tick (before the [`MAX_STEP_S`] bound).
const GAIN: f64 = 0.5;

/// The lock's state between ticks.
#[derive(Debug, Clone, Default)]
pub struct PhaseLock {
    /// The averaged resultant vector of the phases (sine, cosine).
    mean: (f64, f64),
    locked: bool,
}

impl PhaseLock {
    pub fn locked(&self) -> bool {
        self.locked
    }

    /// The shift of the next deadline, s (positive: later), for the samples of `ages_s` at a
    /// tick of period `period_s`; `None` when there is nothing to lock to (no sample younger
    /// than a period, or the phases not concentrated). Ages that are not finite or not younger
    /// than a period (a vehicle that missed samples) are left out.
    pub fn update(&mut self, ages_s: impl Iterator<Item = f64>, period_s: f64) -> Option<f64> {
        let w = std::f64::consts::TAU / period_s;
        let (mut s, mut c, mut n) = (0.0, 0.0, 0usize);
        for a in ages_s {
            if a.is_finite() && (0.0..period_s).contains(&a) {
                let (si, co) = (w * a).sin_cos();
                s += si;
                c += co;
                n += 1;
            }
        }
        let (s, c) = if n == 0 {
            (0.0, 0.0)
        } else {
            (s / n as f64, c / n as f64)
        };
        let k = 1.0 / AVERAGE_TICKS;
        self.mean.0 += k * (s - self.mean.0);
        self.mean.1 += k * (c - self.mean.1);
        let r_mean = self.mean.0.hypot(self.mean.1);
        self.locked = n > 0
            && r_mean
                >= if self.locked {
                    KEEP_RESULTANT
                } else {
                    MIN_RESULTANT
                };
        if !self.locked {
            return None;
        }
        let r = s.hypot(c).max(f64::MIN_POSITIVE);
        let centre_s = s.atan2(c) / w;
        let sigma_s = (-2.0 * r.ln()).sqrt() / w;
        let newest_s = centre_s - 3f64.sqrt() * sigma_s;
        // Samples older than wanted: the tick is late, its next deadline comes earlier.
        Some((-(newest_s - MARGIN_S) * GAIN).clamp(-MAX_STEP_S, MAX_STEP_S))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const T: f64 = 0.02;

    /// Ages at a tick at time `tick_s` of samples arriving every `T` at `arrivals_s` (mod T).
    fn ages(tick_s: f64, arrivals_s: &[f64]) -> Vec<f64> {
        arrivals_s
            .iter()
            .map(|&p| (tick_s - p).rem_euclid(T))
            .collect()
    }

    /// The tick's phase after `ticks` ticks of the lock, starting at `phase_s`, and its shifts.
    fn settle(
        lock: &mut PhaseLock,
        mut phase_s: f64,
        arrivals_s: &[f64],
        ticks: usize,
    ) -> (f64, Vec<f64>) {
        let mut shifts = Vec::new();
        for _ in 0..ticks {
            let shift = lock
                .update(ages(phase_s, arrivals_s).into_iter(), T)
                .unwrap_or(0.0);
            shifts.push(shift);
            phase_s += shift;
        }
        (phase_s, shifts)
    }

    #[test]
    fn a_tick_locks_just_after_a_burst_from_any_phase_and_stays_there() {
        // 100 vehicles whose samples arrive within 2 ms, from 7 ms into the period on.
        let burst: Vec<f64> = (0..100).map(|j| 0.007 + 0.002 * j as f64 / 99.0).collect();
        for start_s in [0.0, 0.005, 0.008, 0.0085, 0.012, 0.019] {
            let mut lock = PhaseLock::default();
            let (phase_s, shifts) = settle(&mut lock, start_s, &burst, 300);
            assert!(lock.locked());
            let a = ages(phase_s, &burst);
            let newest = a.iter().cloned().fold(f64::INFINITY, f64::min);
            let oldest = a.iter().cloned().fold(0.0, f64::max);
            assert!(
                (0.000_2..0.001_2).contains(&newest) && oldest < 0.003_5,
                "from {start_s}: newest sample {newest} s, oldest {oldest} s old"
            );
            assert!(shifts.iter().all(|s| s.abs() <= MAX_STEP_S));
            // Locked: the last ticks hardly move.
            assert!(
                shifts[290..].iter().all(|s| s.abs() < 2e-5),
                "{:?}",
                &shifts[290..]
            );
        }
    }

    #[test]
    fn streams_spread_over_the_period_leave_the_tick_on_its_grid() {
        // The simulator's default: phases by the golden-ratio sequence.
        let spread: Vec<f64> = (0..1000)
            .map(|j| (j as f64 * 0.618_033_988_749_894_9).fract() * T)
            .collect();
        let mut lock = PhaseLock::default();
        for k in 0..200 {
            let tick_s = 0.003 * k as f64;
            assert_eq!(lock.update(ages(tick_s, &spread).into_iter(), T), None);
        }
    }

    #[test]
    fn samples_bunched_at_a_new_phase_every_tick_do_not_lock() {
        // A late simulator sends in clumps, each tick at another phase (golden-ratio steps).
        let mut lock = PhaseLock::default();
        for k in 0..500 {
            let p = (k as f64 * 0.618_033_988_749_894_9).fract() * T;
            let clump: Vec<f64> = (0..64).map(|j| p + 1e-5 * j as f64).collect();
            assert_eq!(
                lock.update(ages(0.0, &clump).into_iter(), T),
                None,
                "tick {k}"
            );
        }
    }

    #[test]
    fn missing_and_stale_samples_are_left_out() {
        let mut lock = PhaseLock::default();
        assert_eq!(lock.update([].into_iter(), T), None);
        assert_eq!(
            lock.update([f64::INFINITY, f64::NAN, 0.5, -1.0].into_iter(), T),
            None
        );
        // One fresh sample 5 ms old among stale ones, tick after tick: the lock takes it, the
        // tick is late and moves earlier.
        let mut shift = None;
        for _ in 0..100 {
            shift = lock.update([f64::INFINITY, 0.005, 0.3].into_iter(), T);
        }
        assert_eq!(shift, Some(-MAX_STEP_S));
        // Then no fresh sample at all: unlocked at once.
        assert_eq!(lock.update([f64::INFINITY].into_iter(), T), None);
        assert!(!lock.locked());
    }

    #[test]
    fn a_fleet_between_the_thresholds_keeps_the_state_it_had() {
        // Two equal clusters 0.3 periods apart: resultant length cos(0.3 π) = 0.59.
        let two: Vec<f64> = (0..20)
            .map(|j| if j % 2 == 0 { 0.0 } else { 0.3 * T })
            .collect();
        let a = ages(0.001, &two);
        let mut unlocked = PhaseLock::default();
        for _ in 0..200 {
            assert_eq!(unlocked.update(a.iter().copied(), T), None);
        }
        let mut locked = PhaseLock::default();
        for _ in 0..200 {
            locked.update([0.001].into_iter(), T);
        }
        assert!(locked.locked());
        for _ in 0..200 {
            assert!(locked.update(a.iter().copied(), T).is_some());
        }
    }
}
