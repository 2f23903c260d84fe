//! The flight so far, for a dashboard opened mid-flight: a bounded ring of compact samples of
//! the snapshot series (the figures the plots draw), taken at [`SAMPLE_HZ`] over the last
//! [`WINDOW_S`], served by `GET /api/history` (docs/api.md §4).
//!
//! A tokio task samples the snapshot `watch` ([`record`]); the control tick never sees it. The
//! memory is bounded twice: at most [`MAX_SAMPLES`] samples, and at most [`BUDGET_BYTES`] for
//! all of them (a large fleet keeps a shorter window; [`History::capacity`] says how long).
//! Values are kept as `f32` (a plot needs no more), times as `f64` rounded to 1 ms.

use std::collections::VecDeque;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use serde::Serialize;
use tokio::sync::watch;

use super::snapshot::Snapshot;

/// Samples a second.
pub const SAMPLE_HZ: f64 = 5.0;
/// How far back the history reaches, s.
pub const WINDOW_S: f64 = 600.0;
/// `WINDOW_S` at `SAMPLE_HZ`.
pub const MAX_SAMPLES: usize = 3000;
/// Most memory the samples may take together, bytes.
pub const BUDGET_BYTES: usize = 4 * 1024 * 1024;

/// One vehicle at one instant; NaN where the snapshot has `null`.
#[derive(Debug, Clone, Copy, PartialEq)]
struct VehicleSample {
    p_m: [f32; 3],
    v_err_mps: f32,
    thrust_norm: f32,
    rate_sp_radps: [f32; 3],
    disturbance_mps2: [f32; 3],
    disturbance_fraction: f32,
}

impl VehicleSample {
    const NONE: Self = Self {
        p_m: [f32::NAN; 3],
        v_err_mps: f32::NAN,
        thrust_norm: f32::NAN,
        rate_sp_radps: [f32::NAN; 3],
        disturbance_mps2: [f32::NAN; 3],
        disturbance_fraction: f32::NAN,
    };
}

#[derive(Debug, Clone)]
struct Sample {
    seq: u64,
    t_s: f64,
    /// NaN before the formation engaged.
    t_law_s: f64,
    formation_error_m: f32,
    vehicles: Vec<VehicleSample>,
}

fn f(x: Option<f64>) -> f32 {
    x.map_or(f32::NAN, |x| x as f32)
}

fn v3(x: Option<[f64; 3]>) -> [f32; 3] {
    x.map_or([f32::NAN; 3], |v| v.map(|a| a as f32))
}

/// Times to 1 ms: `35.212`, not `35.212000000000003`, in the JSON.
fn ms(t: f64) -> f64 {
    (t * 1e3).round() / 1e3
}

fn opt_v3(v: [f32; 3]) -> Option<[f32; 3]> {
    v.iter().all(|x| x.is_finite()).then_some(v)
}

/// One vehicle's series in `GET /api/history`, one entry per sample (`null` where the snapshot
/// had none).
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct VehicleSeries {
    pub name: String,
    /// Position, common NED, m.
    pub p_m: Vec<Option<[f32; 3]>>,
    /// `‖v_est − v_ref‖`, m/s.
    #[schema(value_type = Vec<Option<f32>>)]
    pub v_err_mps: Vec<f32>,
    /// `T / T_max` as sent.
    #[schema(value_type = Vec<Option<f32>>)]
    pub thrust_norm: Vec<f32>,
    /// Body rates sent, FRD, rad/s.
    pub rate_sp_radps: Vec<Option<[f32; 3]>>,
    /// `sat(d̂)`, m/s².
    pub disturbance_mps2: Vec<Option<[f32; 3]>>,
    /// `‖sat(d̂)‖ / max_mps2`.
    #[schema(value_type = Vec<Option<f32>>)]
    pub disturbance_fraction: Vec<f32>,
}

/// `GET /api/history`: the samples in columns, oldest first.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct HistoryPage {
    pub sample_hz: f64,
    /// The longest stretch kept, s: [`WINDOW_S`], less for a fleet too large for the budget.
    pub window_s: f64,
    /// Samples kept at most.
    pub capacity: usize,
    /// Seconds since the service started, per sample.
    pub t_s: Vec<f64>,
    /// Law time per sample (`null` before the formation engaged).
    #[schema(value_type = Vec<Option<f64>>)]
    pub t_law_s: Vec<f64>,
    /// The snapshot's `formation_error_m` per sample.
    #[schema(value_type = Vec<Option<f32>>)]
    pub formation_error_m: Vec<f32>,
    pub vehicles: Vec<VehicleSeries>,
}

#[derive(Debug)]
struct Ring {
    samples: VecDeque<Sample>,
    last_seq: Option<u64>,
}

/// The history of one service.
#[derive(Debug)]
pub struct History {
    names: Vec<String>,
    capacity: usize,
    ring: Mutex<Ring>,
}

impl History {
    /// Room for the vehicles `names`, within [`MAX_SAMPLES`] and [`BUDGET_BYTES`].
    pub fn new(names: Vec<String>) -> Self {
        let capacity = Self::capacity_for(names.len());
        Self {
            names,
            capacity,
            ring: Mutex::new(Ring {
                samples: VecDeque::with_capacity(capacity),
                last_seq: None,
            }),
        }
    }

    /// Memory one sample of `n` vehicles takes, bytes.
    pub fn sample_bytes(n: usize) -> usize {
        std::mem::size_of::<Sample>() + n * std::mem::size_of::<VehicleSample>()
    }

    /// Samples kept for `n` vehicles: [`MAX_SAMPLES`], fewer when they would not fit in
    /// [`BUDGET_BYTES`], at least one.
    pub fn capacity_for(n: usize) -> usize {
        (BUDGET_BYTES / Self::sample_bytes(n)).clamp(1, MAX_SAMPLES)
    }

    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// The most the samples can take, bytes (at most [`BUDGET_BYTES`]).
    pub fn bytes_bound(&self) -> usize {
        self.capacity * Self::sample_bytes(self.names.len())
    }

    /// Longest answer of [`History::page`] as JSON, bytes: every number at its longest (an
    /// `f64` time 24 characters, an `f32` 15, with its separator), every name and key once
    /// per vehicle.
    pub fn max_answer_bytes(&self) -> usize {
        let per_vehicle_sample = 3 * (3 * 15 + 2) + 3 * 15;
        let header = 512 + self.names.iter().map(|n| n.len() * 6 + 192).sum::<usize>();
        header + self.capacity * (2 * 25 + 15 + self.names.len() * per_vehicle_sample)
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Ring> {
        self.ring.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Samples held now.
    pub fn len(&self) -> usize {
        self.lock().samples.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Forgets every sample (a replay that seeks starts its history again).
    pub fn clear(&self) {
        let mut ring = self.lock();
        ring.samples.clear();
        ring.last_seq = None;
    }

    /// Keeps `snap` unless it is the one kept last, or from before the first tick; the oldest
    /// sample goes when the ring is full (its buffer is reused).
    pub fn push(&self, snap: &Snapshot) {
        if snap.seq == 0 || !snap.t_s.is_finite() {
            return;
        }
        let mut ring = self.lock();
        if ring.last_seq == Some(snap.seq) {
            return;
        }
        ring.last_seq = Some(snap.seq);
        let mut sample = if ring.samples.len() == self.capacity {
            ring.samples.pop_front().expect("a full ring has a sample")
        } else {
            Sample {
                seq: 0,
                t_s: 0.0,
                t_law_s: 0.0,
                formation_error_m: 0.0,
                vehicles: Vec::with_capacity(self.names.len()),
            }
        };
        sample.seq = snap.seq;
        sample.t_s = ms(snap.t_s);
        sample.t_law_s = snap.t_law_s.map_or(f64::NAN, ms);
        sample.formation_error_m = f(snap.formation_error_m);
        sample.vehicles.clear();
        sample
            .vehicles
            .extend((0..self.names.len()).map(|j| match snap.vehicles.get(j) {
                Some(v) => VehicleSample {
                    p_m: v3(v.p_m),
                    v_err_mps: f(v.v_err_mps),
                    thrust_norm: f(v.thrust_norm),
                    rate_sp_radps: v3(v.rate_sp_radps),
                    disturbance_mps2: v3(v.disturbance_mps2),
                    disturbance_fraction: f(v.disturbance_fraction),
                },
                None => VehicleSample::NONE,
            }));
        ring.samples.push_back(sample);
    }

    /// The samples with `t_s > since_s` (all with `None`), oldest first. The samples are copied
    /// under the lock and laid out in columns after it, so the sampler never waits for a
    /// serialisation.
    pub fn page(&self, since_s: Option<f64>) -> HistoryPage {
        let picked: Vec<Sample> = {
            let ring = self.lock();
            let start = match since_s {
                Some(s) => ring.samples.partition_point(|x| x.t_s <= s),
                None => 0,
            };
            ring.samples.range(start..).cloned().collect()
        };
        let n = picked.len();
        let vehicles = self
            .names
            .iter()
            .enumerate()
            .map(|(j, name)| {
                let col = |g: &dyn Fn(&VehicleSample) -> f32| -> Vec<f32> {
                    picked.iter().map(|s| g(&s.vehicles[j])).collect()
                };
                let vec_col = |g: &dyn Fn(&VehicleSample) -> [f32; 3]| {
                    picked.iter().map(|s| opt_v3(g(&s.vehicles[j]))).collect()
                };
                VehicleSeries {
                    name: name.clone(),
                    p_m: vec_col(&|v| v.p_m),
                    v_err_mps: col(&|v| v.v_err_mps),
                    thrust_norm: col(&|v| v.thrust_norm),
                    rate_sp_radps: vec_col(&|v| v.rate_sp_radps),
                    disturbance_mps2: vec_col(&|v| v.disturbance_mps2),
                    disturbance_fraction: col(&|v| v.disturbance_fraction),
                }
            })
            .collect();
        let mut t_s = Vec::with_capacity(n);
        let mut t_law_s = Vec::with_capacity(n);
        let mut formation_error_m = Vec::with_capacity(n);
        for s in &picked {
            t_s.push(s.t_s);
            t_law_s.push(s.t_law_s);
            formation_error_m.push(s.formation_error_m);
        }
        HistoryPage {
            sample_hz: SAMPLE_HZ,
            window_s: self.capacity as f64 / SAMPLE_HZ,
            capacity: self.capacity,
            t_s,
            t_law_s,
            formation_error_m,
            vehicles,
        }
    }
}

/// Samples the latest snapshot [`SAMPLE_HZ`] times a second into `history`, forever (the
/// supervisor aborts it on shutdown). It holds a snapshot only while copying it.
pub async fn record(history: Arc<History>, snapshots: watch::Receiver<Arc<Snapshot>>) {
    let mut tick = tokio::time::interval(Duration::from_secs_f64(1.0 / SAMPLE_HZ));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    loop {
        tick.tick().await;
        let snap = snapshots.borrow().clone();
        history.push(&snap);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn names(n: usize) -> Vec<String> {
        (1..=n).map(|i| format!("uav{i}")).collect()
    }

    fn snap(n: usize, seq: u64) -> Snapshot {
        let mut s = Snapshot::new(&names(n), 50.0);
        s.seq = seq;
        s.t_s = seq as f64 * 0.2 + 0.000_123_4;
        s.t_law_s = (seq > 10).then(|| (seq - 10) as f64 * 0.2);
        s.formation_error_m = Some(1.0 / seq as f64);
        for (j, v) in s.vehicles.iter_mut().enumerate() {
            let x = seq as f64 + j as f64 / 10.0;
            v.p_m = Some([x, -x, -10.0]);
            v.v_err_mps = Some(0.5 * x);
            v.thrust_norm = Some(0.46);
            v.rate_sp_radps = (j != 2).then_some([0.01, -0.02, x]);
            v.disturbance_mps2 = Some([0.0, 1.5, 0.0]);
            v.disturbance_fraction = Some(1.0);
        }
        s
    }

    #[test]
    fn a_full_ring_keeps_the_newest_samples_in_order_and_never_grows() {
        let h = History::new(names(4));
        assert_eq!(h.capacity(), MAX_SAMPLES, "4 vehicles fit the whole window");
        assert!(h.bytes_bound() <= BUDGET_BYTES);
        // Before the first tick, and the same snapshot twice: nothing new.
        h.push(&Snapshot::new(&names(4), 50.0));
        assert!(h.is_empty());
        for seq in 1..=(MAX_SAMPLES as u64 + 500) {
            h.push(&snap(4, seq));
            h.push(&snap(4, seq));
            assert!(h.len() <= MAX_SAMPLES);
        }
        assert_eq!(h.len(), MAX_SAMPLES);
        let p = h.page(None);
        assert_eq!(p.t_s.len(), MAX_SAMPLES);
        assert!(
            (p.t_s[0] - 100.2).abs() < 1e-9,
            "the oldest 500 went: {}",
            p.t_s[0]
        );
        assert!(p.t_s.windows(2).all(|w| w[0] < w[1]), "in time order");
        assert_eq!(p.window_s, WINDOW_S);
        // Only what came after `since_s`.
        let last = *p.t_s.last().unwrap();
        let tail = h.page(Some(last - 0.9));
        assert_eq!(tail.t_s.len(), 5, "{:?}", tail.t_s);
        assert!(tail.t_s.iter().all(|t| *t > last - 0.9));
        assert!(h.page(Some(last)).t_s.is_empty());
        assert_eq!(tail.vehicles.len(), 4);
        assert!(tail.vehicles.iter().all(|v| v.p_m.len() == 5));
    }

    #[test]
    fn a_sample_holds_the_snapshot_figures_and_null_where_it_had_none() {
        let h = History::new(names(3));
        for seq in [5, 20] {
            h.push(&snap(3, seq));
        }
        let j = serde_json::to_value(h.page(None)).unwrap();
        assert_eq!(j["t_s"], serde_json::json!([1.0, 4.0]), "rounded to 1 ms");
        assert_eq!(j["t_law_s"], serde_json::json!([null, 2.0]));
        assert_eq!(j["formation_error_m"][1], 1.0f32 / 20.0f32);
        let v2 = &j["vehicles"][1];
        assert_eq!(v2["name"], "uav2");
        assert_eq!(v2["p_m"][1], serde_json::json!([20.1f32, -20.1f32, -10.0]));
        assert_eq!(v2["v_err_mps"][0], 0.5f32 * 5.1f32);
        assert_eq!(v2["thrust_norm"][1], 0.46f32);
        assert_eq!(
            v2["disturbance_mps2"][0],
            serde_json::json!([0.0, 1.5, 0.0])
        );
        assert_eq!(v2["disturbance_fraction"][1], 1.0);
        assert_eq!(
            j["vehicles"][2]["rate_sp_radps"],
            serde_json::json!([null, null])
        );
        // A vehicle the snapshot lacks is all null, not a panic.
        let mut short = snap(3, 21);
        short.vehicles.truncate(1);
        h.push(&short);
        let j = serde_json::to_value(h.page(Some(4.0))).unwrap();
        assert_eq!(j["vehicles"][2]["p_m"], serde_json::json!([null]));
        assert_eq!(j["vehicles"][2]["v_err_mps"], serde_json::json!([null]));
    }

    #[test]
    fn a_large_fleet_keeps_a_shorter_window_within_the_budget_and_the_answer_within_its_bound() {
        for n in [1, 4, 100, 1000, 65_000] {
            let h = History::new(names(n));
            assert!(h.capacity() >= 1);
            assert!(
                h.bytes_bound() <= BUDGET_BYTES.max(History::sample_bytes(n)),
                "{n} vehicles: {} bytes",
                h.bytes_bound()
            );
        }
        let h = History::new(names(100));
        assert!(h.capacity() < MAX_SAMPLES, "{}", h.capacity());
        // Filled with the longest numbers there are, the answer stays within its stated bound.
        let mut s = snap(100, 1);
        for v in &mut s.vehicles {
            let x = -1.234_567_8e-30;
            v.p_m = Some([x; 3]);
            v.v_err_mps = Some(x);
            v.thrust_norm = Some(x);
            v.rate_sp_radps = Some([x; 3]);
            v.disturbance_mps2 = Some([x; 3]);
            v.disturbance_fraction = Some(x);
        }
        s.formation_error_m = Some(-1.234_567_8e-30);
        for seq in 1..=(h.capacity() as u64 + 3) {
            s.seq = seq;
            s.t_s = 1.0e6 + seq as f64 * 0.2 + 1.0 / 3.0;
            s.t_law_s = Some(s.t_s - 1.0);
            h.push(&s);
        }
        assert_eq!(h.len(), h.capacity());
        let bytes = serde_json::to_vec(&h.page(None)).unwrap().len();
        eprintln!(
            "100 vehicles: {} samples ({:.0} s), {} bytes of JSON, bound {}",
            h.capacity(),
            h.capacity() as f64 / SAMPLE_HZ,
            bytes,
            h.max_answer_bytes()
        );
        assert!(bytes <= h.max_answer_bytes(), "{bytes}");
    }
}
