//! Per-tick figures of the control loop (interval, jitter, compute time, telemetry age) kept over
//! a sliding window, with percentiles for status lines, the API and the benchmark.

use serde::Serialize;

use super::telemetry::VehicleSnapshot;

const WINDOW: usize = 3000;
/// Latency samples kept (one per vehicle per tick): 5 s of 1000 vehicles at 50 Hz.
const LATENCY_WINDOW: usize = 250_000;

#[derive(Debug, Clone, Copy, Default)]
struct Tick {
    interval_s: f64,
    jitter_s: f64,
    compute_s: f64,
    /// Largest telemetry age among the vehicles in the law at that tick, s.
    max_age_s: f64,
    mean_age_s: f64,
}

/// The last `cap` values pushed.
#[derive(Debug, Clone)]
struct Ring<T> {
    items: Vec<T>,
    next: usize,
    cap: usize,
}

impl<T> Ring<T> {
    fn new(cap: usize) -> Self {
        Self {
            items: Vec::new(),
            next: 0,
            cap,
        }
    }

    fn push(&mut self, x: T) {
        if self.items.len() < self.cap {
            self.items.push(x);
        } else {
            self.items[self.next] = x;
        }
        self.next = (self.next + 1) % self.cap;
    }
}

/// A sliding window of ticks.
#[derive(Debug, Clone)]
pub struct TickStats {
    ticks: Ring<Tick>,
    pub total_ticks: u64,
    latency_s: Ring<f64>,
    pub latency_samples: u64,
}

impl Default for TickStats {
    fn default() -> Self {
        Self {
            ticks: Ring::new(WINDOW),
            total_ticks: 0,
            latency_s: Ring::new(LATENCY_WINDOW),
            latency_samples: 0,
        }
    }
}

/// Percentiles over the window.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Percentiles {
    pub p50: f64,
    pub p99: f64,
    pub max: f64,
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct StatsSummary {
    pub ticks: u64,
    pub window: usize,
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

fn percentiles(mut xs: Vec<f64>) -> Percentiles {
    if xs.is_empty() {
        return Percentiles::default();
    }
    xs.sort_by(f64::total_cmp);
    let at = |q: f64| xs[((xs.len() - 1) as f64 * q).round() as usize];
    Percentiles {
        p50: at(0.5),
        p99: at(0.99),
        max: xs[xs.len() - 1],
    }
}

impl TickStats {
    pub fn record(
        &mut self,
        interval_s: f64,
        period_s: f64,
        compute_s: f64,
        snap: &[VehicleSnapshot],
        in_law: &[bool],
    ) {
        let ages = snap
            .iter()
            .zip(in_law)
            .filter(|(_, &a)| a)
            .map(|(s, _)| s.age_s);
        let (mut max, mut sum, mut n) = (0.0f64, 0.0, 0usize);
        for a in ages {
            max = max.max(a);
            sum += a;
            n += 1;
        }
        let t = Tick {
            interval_s,
            jitter_s: (interval_s - period_s).abs(),
            compute_s,
            max_age_s: max,
            mean_age_s: if n > 0 { sum / n as f64 } else { 0.0 },
        };
        self.ticks.push(t);
        self.total_ticks += 1;
    }

    /// One telemetry-in to setpoint-out latency, s.
    pub fn record_latency(&mut self, latency_s: f64) {
        if !latency_s.is_finite() {
            return;
        }
        self.latency_s.push(latency_s);
        self.latency_samples += 1;
    }

    pub fn summary(&self) -> StatsSummary {
        let ticks = &self.ticks.items;
        let col = |f: fn(&Tick) -> f64| percentiles(ticks.iter().map(f).collect());
        let n = ticks.len().max(1) as f64;
        StatsSummary {
            ticks: self.total_ticks,
            window: ticks.len(),
            interval_s: col(|t| t.interval_s),
            jitter_s: col(|t| t.jitter_s),
            compute_s: col(|t| t.compute_s),
            telemetry_age_s: col(|t| t.max_age_s),
            mean_telemetry_age_s: ticks.iter().map(|t| t.mean_age_s).sum::<f64>() / n,
            latency_s: percentiles(self.latency_s.items.clone()),
            latency_samples: self.latency_samples,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_and_window() {
        let mut s = TickStats::default();
        for i in 0..(WINDOW + 10) {
            s.record(0.02 + (i % 100) as f64 * 1e-5, 0.02, 1e-4, &[], &[]);
        }
        let sum = s.summary();
        assert_eq!(sum.window, WINDOW);
        assert_eq!(sum.ticks, (WINDOW + 10) as u64);
        assert!((sum.interval_s.max - (0.02 + 99e-5)).abs() < 1e-12);
        assert!(sum.jitter_s.p50 > 4e-4 && sum.jitter_s.p50 < 6e-4);
    }
}
