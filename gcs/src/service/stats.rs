//! Per-tick figures of the control loop (interval, jitter, compute time, telemetry age, and the
//! telemetry-in to setpoint-out latency per vehicle) as HDR histograms.
//!
//! Recording is O(1) per value and allocation-free, so the tick records under a lock held for
//! microseconds; a reader copies the histograms out (a few tens of KiB) and computes percentiles
//! after releasing the lock, so no summary ever makes the tick wait for a sort. Two sets are
//! kept: the whole run (for `gcs run`'s summary and the benchmarks) and a recent window that
//! rotates every [`WINDOW_S`] (for status lines and the API).

use std::sync::Mutex;

use hdrhistogram::Histogram;
use serde::Serialize;

use super::telemetry::VehicleSnapshot;

/// Length of the recent window, s of ticks (the window reports the last one or two of them).
pub const WINDOW_S: f64 = 10.0;
/// Histograms cover 1 ns .. 1000 s at two significant digits (1 % resolution).
const HIGHEST_NS: u64 = 1_000_000_000_000;

fn histogram() -> Histogram<u64> {
    Histogram::new_with_bounds(1, HIGHEST_NS, 2).expect("static bounds are valid")
}

fn record_s(h: &mut Histogram<u64>, x_s: f64) {
    if x_s.is_finite() && x_s >= 0.0 {
        h.saturating_record(((x_s * 1e9) as u64).min(HIGHEST_NS));
    }
}

/// One histogram per figure.
#[derive(Debug, Clone)]
struct Set {
    interval: Histogram<u64>,
    jitter: Histogram<u64>,
    compute: Histogram<u64>,
    max_age: Histogram<u64>,
    latency: Histogram<u64>,
    mean_age_sum_s: f64,
    ticks: u64,
}

impl Set {
    fn new() -> Self {
        Self {
            interval: histogram(),
            jitter: histogram(),
            compute: histogram(),
            max_age: histogram(),
            latency: histogram(),
            mean_age_sum_s: 0.0,
            ticks: 0,
        }
    }

    fn clear(&mut self) {
        for h in [
            &mut self.interval,
            &mut self.jitter,
            &mut self.compute,
            &mut self.max_age,
            &mut self.latency,
        ] {
            h.reset();
        }
        self.mean_age_sum_s = 0.0;
        self.ticks = 0;
    }

    fn add(&mut self, o: &Set) {
        for (a, b) in [
            (&mut self.interval, &o.interval),
            (&mut self.jitter, &o.jitter),
            (&mut self.compute, &o.compute),
            (&mut self.max_age, &o.max_age),
            (&mut self.latency, &o.latency),
        ] {
            // Same bounds on both sides: adding cannot fail.
            let _ = a.add(b);
        }
        self.mean_age_sum_s += o.mean_age_sum_s;
        self.ticks += o.ticks;
    }
}

/// The recorded figures.
#[derive(Debug, Clone)]
pub struct TickStats {
    total: Set,
    window_prev: Set,
    window_cur: Set,
    window_cur_s: f64,
    /// Ticks in which every vehicle that had reached Flying was in the law.
    pub ticks_all_in_law: u64,
    /// Ticks since the formation engaged.
    pub ticks_engaged: u64,
    /// Fewest vehicles in the law over the ticks after the whole fleet first flew.
    pub min_in_law_after_all_flew: Option<usize>,
}

impl Default for TickStats {
    fn default() -> Self {
        Self {
            total: Set::new(),
            window_prev: Set::new(),
            window_cur: Set::new(),
            window_cur_s: 0.0,
            ticks_all_in_law: 0,
            ticks_engaged: 0,
            min_in_law_after_all_flew: None,
        }
    }
}

/// Percentiles of one figure, s.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, utoipa::ToSchema)]
pub struct Percentiles {
    pub p50: f64,
    pub p99: f64,
    pub max: f64,
}

fn percentiles(h: &Histogram<u64>) -> Percentiles {
    if h.is_empty() {
        return Percentiles::default();
    }
    let s = |ns: u64| ns as f64 * 1e-9;
    Percentiles {
        p50: s(h.value_at_quantile(0.5)),
        p99: s(h.value_at_quantile(0.99)),
        max: s(h.max()),
    }
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, utoipa::ToSchema)]
pub struct StatsSummary {
    pub ticks: u64,
    pub interval_s: Percentiles,
    pub jitter_s: Percentiles,
    pub compute_s: Percentiles,
    /// Age of the telemetry the law used (worst vehicle per tick), s.
    pub telemetry_age_s: Percentiles,
    pub mean_telemetry_age_s: f64,
    /// From the arrival of the attitude sample a setpoint was computed from to that setpoint
    /// leaving, per vehicle per tick, s.
    pub latency_s: Percentiles,
    pub latency_samples: u64,
}

fn summarise(s: &Set) -> StatsSummary {
    StatsSummary {
        ticks: s.ticks,
        interval_s: percentiles(&s.interval),
        jitter_s: percentiles(&s.jitter),
        compute_s: percentiles(&s.compute),
        telemetry_age_s: percentiles(&s.max_age),
        mean_telemetry_age_s: if s.ticks > 0 {
            s.mean_age_sum_s / s.ticks as f64
        } else {
            0.0
        },
        latency_s: percentiles(&s.latency),
        latency_samples: s.latency.len(),
    }
}

impl TickStats {
    /// One tick: its interval, the nominal period, its compute time and the ages of the
    /// telemetry of the vehicles in the law.
    pub fn record(
        &mut self,
        interval_s: f64,
        period_s: f64,
        compute_s: f64,
        snap: &[VehicleSnapshot],
        in_law: &[bool],
    ) {
        let (mut max, mut sum, mut n) = (0.0f64, 0.0, 0usize);
        for (s, _) in snap.iter().zip(in_law).filter(|(_, &a)| a) {
            max = max.max(s.age_s);
            sum += s.age_s;
            n += 1;
        }
        let mean = if n > 0 { sum / n as f64 } else { 0.0 };
        if self.window_cur_s >= WINDOW_S {
            std::mem::swap(&mut self.window_prev, &mut self.window_cur);
            self.window_cur.clear();
            self.window_cur_s = 0.0;
        }
        self.window_cur_s += interval_s.max(0.0);
        for set in [&mut self.total, &mut self.window_cur] {
            record_s(&mut set.interval, interval_s);
            record_s(&mut set.jitter, (interval_s - period_s).abs());
            record_s(&mut set.compute, compute_s);
            record_s(&mut set.max_age, max);
            set.mean_age_sum_s += mean;
            set.ticks += 1;
        }
    }

    /// One telemetry-in to setpoint-out latency, s.
    pub fn record_latency(&mut self, latency_s: f64) {
        record_s(&mut self.total.latency, latency_s);
        record_s(&mut self.window_cur.latency, latency_s);
    }

    /// Whether the law ran for every vehicle that had flown, this tick (the benchmarks' check).
    pub fn record_coverage(
        &mut self,
        engaged: bool,
        all_in_law: bool,
        in_law: usize,
        all_flew: bool,
    ) {
        if engaged {
            self.ticks_engaged += 1;
            if all_in_law {
                self.ticks_all_in_law += 1;
            }
        }
        if all_flew {
            self.min_in_law_after_all_flew = Some(
                self.min_in_law_after_all_flew
                    .map_or(in_law, |m| m.min(in_law)),
            );
        }
    }
}

/// Where the tick records and readers summarise.
#[derive(Debug, Default)]
pub struct SharedStats {
    inner: Mutex<TickStats>,
}

impl SharedStats {
    /// Runs `f` on the figures under the lock (the tick's side: keep it short).
    pub fn with(&self, f: impl FnOnce(&mut TickStats)) {
        f(&mut self.inner.lock().unwrap_or_else(|p| p.into_inner()));
    }

    /// The whole run so far: copied out under the lock, summarised after it.
    pub fn summary(&self) -> (StatsSummary, TickStats) {
        let copy = self.inner.lock().unwrap_or_else(|p| p.into_inner()).clone();
        (summarise(&copy.total), copy)
    }

    /// The recent window (last one to two [`WINDOW_S`]).
    pub fn recent(&self) -> StatsSummary {
        let (mut w, cur) = {
            let g = self.inner.lock().unwrap_or_else(|p| p.into_inner());
            (g.window_prev.clone(), g.window_cur.clone())
        };
        w.add(&cur);
        summarise(&w)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_come_from_the_histograms_to_one_percent() {
        let s = SharedStats::default();
        for i in 0..3000 {
            s.with(|t| t.record(0.02 + (i % 100) as f64 * 1e-5, 0.02, 1e-4, &[], &[]));
        }
        let (sum, _) = s.summary();
        assert_eq!(sum.ticks, 3000);
        assert!((sum.interval_s.max - (0.02 + 99e-5)).abs() < 0.01 * 0.021);
        assert!(
            sum.jitter_s.p50 > 4.5e-4 && sum.jitter_s.p50 < 5.5e-4,
            "{:?}",
            sum.jitter_s
        );
        assert!((sum.compute_s.p99 - 1e-4).abs() < 1e-6);
        let recent = s.recent();
        assert!(recent.ticks > 0 && recent.ticks <= 3000);
    }

    #[test]
    fn latency_percentiles_of_250k_samples_in_constant_memory() {
        // What a summary copies out under the lock is O(buckets), not O(samples).
        let s = SharedStats::default();
        s.with(|t| {
            for i in 0..250_000 {
                t.record_latency(0.01 + (i % 1000) as f64 * 1e-6);
            }
        });
        let copy_bytes = {
            let g = s.inner.lock().unwrap();
            g.total.latency.distinct_values() * 8
        };
        assert!(copy_bytes < 1 << 20, "{copy_bytes} bytes per histogram");
        let (sum, _) = s.summary();
        assert_eq!(sum.latency_samples, 250_000);
        assert!((sum.latency_s.p50 - 0.0105).abs() < 2e-4);
    }
}
