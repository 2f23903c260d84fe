//! The control tick's published state: what `GET /api/state` returns and the WebSocket pushes
//! (docs/api.md §3), the status lines print and the tests read.
//!
//! The tick fills a snapshot in place and publishes it through a `watch` channel as an
//! `Arc<Snapshot>` taken from a small pool: a buffer is reused once no reader holds it any
//! longer, so publishing allocates nothing in steady state and never waits for a reader
//! (readers clone the `Arc` and let go of the channel at once).

use std::sync::Arc;

use serde::Serialize;
use tokio::sync::watch;

use super::fleet::{HoldCause, Phase};
use super::telemetry::DropCounts;
use crate::law::ReferenceKind;

/// A blend under way.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, utoipa::ToSchema)]
pub struct Transition {
    pub start_law_s: f64,
    pub duration_s: f64,
    /// From 0 to 1.
    pub progress: f64,
}

impl Transition {
    pub fn at(t_law_s: f64, (start, duration): (f64, f64)) -> Self {
        Self {
            start_law_s: start,
            duration_s: duration,
            progress: ((t_law_s - start) / duration).clamp(0.0, 1.0),
        }
    }
}

/// An edge of the formation graph by vehicle name.
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct EdgeView {
    pub a: String,
    pub b: String,
    pub k: f64,
}

/// The link as the operator sees it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, utoipa::ToSchema, Default)]
#[serde(rename_all = "snake_case")]
pub enum LinkState {
    /// Nothing heard yet.
    #[default]
    Waiting,
    Ok,
    /// Telemetry older than `service.stale_after_s`.
    Stale,
    /// No heartbeat for [`LINK_LOST_S`].
    Lost,
}

/// Heartbeat silence after which a link is shown lost, s (MAVSDK's disconnect threshold).
pub const LINK_LOST_S: f64 = 3.0;

/// A few figures of the control loop for the dashboard.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, utoipa::ToSchema, Default)]
pub struct StatsView {
    pub ticks: u64,
    pub compute_p99_ms: f64,
    pub jitter_p99_ms: f64,
}

/// One vehicle in the snapshot.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct VehicleView {
    pub name: String,
    pub phase: Phase,
    /// Why it holds (while `phase` is `holding`): `operator`, `pilot`, `lone`, `law_error` or
    /// `safety`; the first, second and last come back only when resumed.
    pub hold: Option<HoldCause>,
    /// PX4's mode name from the last heartbeat.
    #[schema(value_type = Option<String>)]
    pub mode: Option<&'static str>,
    pub armed: bool,
    pub link: LinkState,
    pub telemetry_age_s: Option<f64>,
    pub in_law: bool,
    /// Position in the common NED frame, m.
    pub p_m: Option<[f64; 3]>,
    pub q_wxyz: Option<[f64; 4]>,
    pub omega_radps: Option<[f64; 3]>,
    /// `δ_j(t)` now, m.
    pub offset_m: [f64; 3],
    /// The law's velocity estimate (the tick's increment of `ξ̂` plus `θ̇`), from controller
    /// states only, m/s.
    pub v_est_mps: Option<[f64; 3]>,
    /// The vehicle's own reference `v_d + δ̇_j`, m/s.
    pub v_ref_mps: [f64; 3],
    /// `‖v_est − v_ref‖`, m/s.
    pub v_err_mps: Option<f64>,
    pub rate_sp_radps: Option<[f64; 3]>,
    pub thrust_n: Option<f64>,
    pub thrust_norm: Option<f64>,
    pub clamped: bool,
    pub thrust_clamps: u64,
    /// `Ω = ω̃ − β`: the rate loop's tracking error, rad/s.
    pub omega_err_radps: Option<[f64; 3]>,
    /// `sat(d̂)` when the disturbance estimate is on, m/s².
    pub disturbance_mps2: Option<[f64; 3]>,
    /// `‖sat(d̂)‖ / max_mps2`: 1 when the estimate is at its limit.
    pub disturbance_fraction: Option<f64>,
    /// A warning while the estimate or the thrust has sat at its limit (the `saturated` event
    /// says more).
    pub saturated: Option<String>,
    /// The safety guard's estimate from the vehicle's own positions, m/s (in the law only).
    pub speed_mps: Option<f64>,
    pub frames_received: u64,
    pub dropped: DropCounts,
}

impl VehicleView {
    pub fn new(name: &str) -> Self {
        Self {
            name: name.to_string(),
            phase: Phase::Connecting,
            hold: None,
            mode: None,
            armed: false,
            link: LinkState::Waiting,
            telemetry_age_s: None,
            in_law: false,
            p_m: None,
            q_wxyz: None,
            omega_radps: None,
            offset_m: [0.0; 3],
            v_est_mps: None,
            v_ref_mps: [0.0; 3],
            v_err_mps: None,
            rate_sp_radps: None,
            thrust_n: None,
            thrust_norm: None,
            clamped: false,
            thrust_clamps: 0,
            omega_err_radps: None,
            disturbance_mps2: None,
            disturbance_fraction: None,
            saturated: None,
            speed_mps: None,
            frames_received: 0,
            dropped: DropCounts::default(),
        }
    }
}

/// The whole published state.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct Snapshot {
    /// Tick counter.
    pub seq: u64,
    /// Seconds since the service started.
    pub t_s: f64,
    /// Law time since the formation engaged (`None` before).
    pub t_law_s: Option<f64>,
    pub rate_hz: f64,
    pub v_d_mps: [f64; 3],
    /// The reference held or blended to.
    #[schema(value_type = crate::api::schema::ReferenceKind)]
    pub reference: ReferenceKind,
    pub reference_transition: Option<Transition>,
    pub formation_transition: Option<Transition>,
    /// `max ‖p_a − p_b − (δ_a(t) − δ_b(t))‖` over the graph's edges between airborne vehicles,
    /// in the law or not (a vehicle held away from the formation shows in it), m.
    pub formation_error_m: Option<f64>,
    /// Mean position of the vehicles in the law, m.
    pub centroid_m: Option<[f64; 3]>,
    pub edges: Vec<EdgeView>,
    pub stats: StatsView,
    pub vehicles: Vec<VehicleView>,
    /// Bumped whenever the graph changes, so a reused buffer knows its edges are outdated.
    #[serde(skip)]
    pub graph_version: u64,
}

impl Snapshot {
    pub fn new(names: &[String], rate_hz: f64) -> Self {
        Self {
            seq: 0,
            t_s: 0.0,
            t_law_s: None,
            rate_hz,
            v_d_mps: [0.0; 3],
            reference: ReferenceKind::Hold,
            reference_transition: None,
            formation_transition: None,
            formation_error_m: None,
            centroid_m: None,
            edges: Vec::new(),
            stats: StatsView::default(),
            vehicles: names.iter().map(|n| VehicleView::new(n)).collect(),
            graph_version: u64::MAX,
        }
    }
}

/// Buffers kept for reuse; beyond them a slow reader costs one allocation per tick it holds on.
const POOL: usize = 4;

/// The tick's side of the snapshot channel.
pub struct Publisher {
    tx: watch::Sender<Arc<Snapshot>>,
    pool: Vec<Arc<Snapshot>>,
    allocations: u64,
}

impl Publisher {
    pub fn new(first: Snapshot) -> (Self, watch::Receiver<Arc<Snapshot>>) {
        let (tx, rx) = watch::channel(Arc::new(first.clone()));
        let pool = (0..POOL).map(|_| Arc::new(first.clone())).collect();
        (
            Self {
                tx,
                pool,
                allocations: 0,
            },
            rx,
        )
    }

    /// Fills a free buffer with `fill` and publishes it.
    pub fn publish(&mut self, fill: impl FnOnce(&mut Snapshot)) {
        let idx = self.pool.iter_mut().position(|a| Arc::get_mut(a).is_some());
        let mut buf = match idx {
            Some(i) => self.pool.swap_remove(i),
            None => {
                self.allocations += 1;
                Arc::new((**self.tx.borrow()).clone())
            }
        };
        let s = Arc::get_mut(&mut buf).expect("a buffer nobody else holds");
        fill(s);
        let old = self.tx.send_replace(buf);
        if self.pool.len() < POOL {
            self.pool.push(old);
        }
    }

    /// Buffers allocated because every pooled one was still held by a reader.
    pub fn allocations(&self) -> u64 {
        self.allocations
    }

    pub fn subscribe(&self) -> watch::Receiver<Arc<Snapshot>> {
        self.tx.subscribe()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn publishing_reuses_buffers_and_a_held_one_is_never_written() {
        let names: Vec<String> = (0..3).map(|i| format!("v{i}")).collect();
        let (mut p, rx) = Publisher::new(Snapshot::new(&names, 50.0));
        for seq in 1..=100 {
            p.publish(|s| s.seq = seq);
        }
        assert_eq!(rx.borrow().seq, 100);
        assert_eq!(p.allocations(), 0, "steady state allocates");
        // A reader that keeps a snapshot keeps exactly what it saw.
        let held = rx.borrow().clone();
        for seq in 101..=110 {
            p.publish(|s| s.seq = seq);
        }
        assert_eq!(held.seq, 100);
        assert_eq!(rx.borrow().seq, 110);
        assert_eq!(p.allocations(), 0, "one held buffer leaves others free");
        // Non-finite numbers become null in JSON.
        let mut s = Snapshot::new(&names, 50.0);
        s.formation_error_m = Some(f64::NAN);
        let j = serde_json::to_value(&s).unwrap();
        assert!(j["formation_error_m"].is_null());
        assert_eq!(j["vehicles"][1]["name"], "v1");
        assert_eq!(j["vehicles"][0]["phase"], "connecting");
    }
}
