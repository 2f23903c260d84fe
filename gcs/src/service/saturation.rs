//! Saturation, said out loud: a vehicle whose disturbance estimate sits at its limit
//! (`[disturbance] max_mps2`), or whose thrust is clamped at `T_max`, for longer than
//! [`SATURATED_AFTER_S`] gets one event that names the value, the limit and what to change, and a
//! warning in its snapshot until it has been clear for [`CLEAR_AFTER_S`]. A formation that settles off
//! because the estimate cannot follow the vehicle then says why (docs/disturbance.md §7).
//!
//! Pure: the tick passes the time and the figures of each vehicle in the law.

/// How long a limit must hold before it is reported, s.
pub const SATURATED_AFTER_S: f64 = 1.0;
/// How long it must then be clear before the warning goes, s: a formation still settling comes
/// off the limit and back within a few seconds, and one saturation is one report.
pub const CLEAR_AFTER_S: f64 = 5.0;
/// The estimate counts as at its limit from this fraction of it (`sat` makes it exactly 1).
const AT_LIMIT: f64 = 0.999;

/// What saturates.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Limit {
    Disturbance,
    Thrust,
}

/// A saturation that has lasted [`SATURATED_AFTER_S`]: report it once.
#[derive(Debug, Clone, PartialEq)]
pub struct Report {
    pub vehicle: usize,
    pub limit: Limit,
    /// The value at the limit (m/s² for the estimate, N for the thrust asked for).
    pub value: f64,
    /// The limit (m/s², N).
    pub bound: f64,
    /// What the operator can change.
    pub advice: String,
}

#[derive(Debug, Clone, Copy, Default)]
struct Track {
    /// Since when at the limit (or, once reported, since when clear).
    since_s: Option<f64>,
    reported: bool,
}

/// The monitor's memory, per vehicle and limit.
#[derive(Debug, Clone)]
pub struct Monitor {
    tracks: Vec<[Track; 2]>,
}

impl Monitor {
    pub fn new(n: usize) -> Self {
        Self {
            tracks: vec![[Track::default(); 2]; n],
        }
    }

    /// The warning shown for vehicle `j` while a saturation it was reported for lasts.
    pub fn warning(&self, j: usize) -> Option<&'static str> {
        let [d, t] = &self.tracks[j];
        match (d.reported, t.reported) {
            (true, _) => Some("disturbance estimate at its limit"),
            (false, true) => Some("thrust clamped at T_max"),
            _ => None,
        }
    }

    /// Vehicle `j` out of the law: nothing of it is judged, and its warning goes.
    pub fn clear(&mut self, j: usize) {
        self.tracks[j] = Default::default();
    }

    /// One vehicle in the law at `now_s`: the estimate's size and limit (when on), the thrust
    /// asked for and `T_max`, and whether the thrust was clamped. A report comes once per
    /// saturation.
    #[allow(clippy::too_many_arguments)]
    pub fn observe(
        &mut self,
        now_s: f64,
        j: usize,
        estimate: Option<(f64, f64)>,
        thrust_n: f64,
        thrust_max_n: f64,
        clamped: bool,
        out: &mut Vec<Report>,
    ) {
        let at = [
            estimate.is_some_and(|(d, max)| d >= AT_LIMIT * max),
            clamped,
        ];
        for (k, limit) in [Limit::Disturbance, Limit::Thrust].into_iter().enumerate() {
            let t = &mut self.tracks[j][k];
            // Before a report `since_s` times the saturation; after it, the clear spell.
            let timing = at[k] != t.reported;
            if !timing {
                t.since_s = None;
                continue;
            }
            let since = *t.since_s.get_or_insert(now_s);
            let wait_s = if t.reported {
                CLEAR_AFTER_S
            } else {
                SATURATED_AFTER_S
            };
            if now_s - since < wait_s - 1e-9 {
                continue;
            }
            t.since_s = None;
            t.reported = at[k];
            if !at[k] {
                continue;
            }
            out.push(match limit {
                Limit::Disturbance => {
                    let (d, max) = estimate.unwrap_or_default();
                    Report {
                        vehicle: j,
                        limit,
                        value: d,
                        bound: max,
                        advice: format!(
                            "the disturbance estimate has sat at disturbance.max_mps2 = {max} m/s² \
                             for {SATURATED_AFTER_S} s: what acts on the vehicle (drag, wind, a wrong \
                             mass_kg or thrust_max_n) is larger, and the formation will settle off. \
                             Correct mass_kg and thrust_max_n, or raise max_mps2 (it needs room in \
                             condition (26): lower k_theta1 and k_theta2; `gcs gains --config FILE` \
                             chooses them)"
                        ),
                    }
                }
                Limit::Thrust => Report {
                    vehicle: j,
                    limit,
                    value: thrust_n,
                    bound: thrust_max_n,
                    advice: format!(
                        "the law has asked {thrust_n:.1} N, beyond thrust_max_n = {thrust_max_n} N, \
                         for {SATURATED_AFTER_S} s: the vehicle cannot follow the reference. Check \
                         mass_kg and thrust_max_n, or fly a slower reference"
                    ),
                },
            });
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(m: &mut Monitor, from_s: f64, to_s: f64, d: f64, clamped: bool) -> Vec<Report> {
        let mut out = Vec::new();
        let mut t = from_s;
        while t < to_s {
            m.observe(t, 0, Some((d, 1.5)), 20.0, 19.0, clamped, &mut out);
            t += 0.02;
        }
        out
    }

    #[test]
    fn a_second_at_the_limit_is_reported_once_with_the_values_and_a_way_out() {
        let mut m = Monitor::new(1);
        assert!(
            run(&mut m, 0.0, 0.9, 1.5, false).is_empty(),
            "not yet a second"
        );
        let r = run(&mut m, 0.9, 10.0, 1.5, false);
        assert_eq!(r.len(), 1, "once, however long it lasts: {r:?}");
        assert_eq!(
            (r[0].limit, r[0].value, r[0].bound),
            (Limit::Disturbance, 1.5, 1.5)
        );
        assert!(r[0].advice.contains("max_mps2 = 1.5") && r[0].advice.contains("gcs gains"));
        assert_eq!(m.warning(0), Some("disturbance estimate at its limit"));
        // The warning stays through dips of a few seconds and goes after CLEAR_AFTER_S.
        assert!(run(&mut m, 10.0, 13.0, 1.0, false).is_empty());
        assert!(
            run(&mut m, 13.0, 14.0, 1.5, false).is_empty(),
            "the same saturation"
        );
        assert!(m.warning(0).is_some());
        run(&mut m, 14.0, 14.0 + CLEAR_AFTER_S + 0.1, 1.0, false);
        assert_eq!(m.warning(0), None);
        assert_eq!(
            run(&mut m, 20.0, 21.5, 1.5, false).len(),
            1,
            "a new saturation"
        );
    }

    #[test]
    fn within_the_limit_nothing_is_said_and_a_clamped_thrust_has_its_own_report() {
        let mut m = Monitor::new(1);
        assert!(run(&mut m, 0.0, 30.0, 1.49, false).is_empty());
        let r = run(&mut m, 30.0, 32.0, 1.0, true);
        assert_eq!(r.len(), 1);
        assert_eq!(r[0].limit, Limit::Thrust);
        assert!(r[0].advice.contains("thrust_max_n = 19"));
        assert_eq!(m.warning(0), Some("thrust clamped at T_max"));
        m.clear(0);
        assert_eq!(m.warning(0), None);
    }
}
