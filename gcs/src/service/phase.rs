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
//! concentrated (resultant length below [`MIN_RESULTANT`], or [`KEEP_RESULTANT`] once locked, so
//! that a fleet near the threshold does not lock and unlock every tick: streams spread over the
//! period, as the simulator's default or independent clocks give) no phase is better than
//! another and the tick keeps its grid.

/// How old the newest sample of the burst should be when the tick reads it, s: the time its
/// datagram takes from the socket to the store, with room for a little jitter.
pub const MARGIN_S: f64 = 0.000_5;
/// Largest shift of one deadline, s.
pub const MAX_STEP_S: f64 = 0.000_2;
/// Below this resultant length (1: every phase equal, 0: spread evenly) the tick does not lock.
pub const MIN_RESULTANT: f64 = 0.6;
/// Once locked, the tick stays locked down to this resultant length.
pub const KEEP_RESULTANT: f64 = 0.4;
/// The fraction of the phase error corrected per tick (before the [`MAX_STEP_S`] bound).
const GAIN: f64 = 0.5;

/// The shift of the next deadline, s (positive: later), for samples of `ages_s` at a tick of
/// period `period_s`; `None` when there is nothing to lock to (no sample younger than a
/// period, or the phases not concentrated; `locked`: the last tick was locked). Ages that are
/// not finite or not younger than a period (a vehicle that missed samples) are left out.
pub fn deadline_shift_s(
    ages_s: impl Iterator<Item = f64>,
    period_s: f64,
    locked: bool,
) -> Option<f64> {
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
    if n == 0 {
        return None;
    }
    let r = (s * s + c * c).sqrt() / n as f64;
    if r < if locked {
        KEEP_RESULTANT
    } else {
        MIN_RESULTANT
    } {
        return None;
    }
    let centre_s = s.atan2(c) / w;
    let sigma_s = (-2.0 * r.ln()).sqrt() / w;
    let newest_s = centre_s - 3f64.sqrt() * sigma_s;
    // Samples older than wanted: the tick is late, its next deadline comes earlier.
    Some((-(newest_s - MARGIN_S) * GAIN).clamp(-MAX_STEP_S, MAX_STEP_S))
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

    /// The tick's phase after `ticks` ticks of the lock, starting at `phase_s`.
    fn settle(mut phase_s: f64, arrivals_s: &[f64], ticks: usize) -> (f64, Vec<f64>) {
        let mut shifts = Vec::new();
        let mut locked = false;
        for _ in 0..ticks {
            let shift = deadline_shift_s(ages(phase_s, arrivals_s).into_iter(), T, locked);
            locked = shift.is_some();
            shifts.push(shift.unwrap_or(0.0));
            phase_s += shift.unwrap_or(0.0);
        }
        (phase_s, shifts)
    }

    #[test]
    fn a_tick_locks_just_after_a_burst_from_any_phase_and_stays_there() {
        // 100 vehicles whose samples arrive within 2 ms, from 7 ms into the period on.
        let burst: Vec<f64> = (0..100).map(|j| 0.007 + 0.002 * j as f64 / 99.0).collect();
        for start_s in [0.0, 0.005, 0.008, 0.0085, 0.012, 0.019] {
            let (phase_s, shifts) = settle(start_s, &burst, 200);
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
                shifts[190..].iter().all(|s| s.abs() < 2e-5),
                "{:?}",
                &shifts[190..]
            );
        }
    }

    #[test]
    fn streams_spread_over_the_period_leave_the_tick_on_its_grid() {
        // The simulator's default: phases by the golden-ratio sequence.
        let spread: Vec<f64> = (0..1000)
            .map(|j| (j as f64 * 0.618_033_988_749_894_9).fract() * T)
            .collect();
        for tick_s in [0.0, 0.003, 0.011] {
            for locked in [false, true] {
                assert_eq!(
                    deadline_shift_s(ages(tick_s, &spread).into_iter(), T, locked),
                    None
                );
            }
        }
    }

    #[test]
    fn missing_and_stale_samples_are_left_out() {
        assert_eq!(deadline_shift_s([].into_iter(), T, false), None);
        assert_eq!(
            deadline_shift_s([f64::INFINITY, f64::NAN, 0.5, -1.0].into_iter(), T, true),
            None
        );
        // One fresh sample 5 ms old among stale ones: the tick is late, it moves earlier.
        let s = deadline_shift_s([f64::INFINITY, 0.005, 0.3].into_iter(), T, false).unwrap();
        assert_eq!(s, -MAX_STEP_S);
    }

    #[test]
    fn a_fleet_between_the_thresholds_keeps_the_state_it_had() {
        // Two equal clusters 0.3 periods apart: resultant length cos(0.3 π) = 0.59.
        let two: Vec<f64> = (0..20)
            .map(|j| if j % 2 == 0 { 0.0 } else { 0.3 * T })
            .collect();
        let a = ages(0.001, &two);
        assert_eq!(deadline_shift_s(a.iter().copied(), T, false), None);
        assert!(deadline_shift_s(a.iter().copied(), T, true).is_some());
    }
}
