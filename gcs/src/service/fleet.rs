//! Where each vehicle is in its flight sequence, shared by its flight task (which moves it through
//! connection, readiness, offboard and arming, and landing) and the control tick (which engages
//! it into the law, takes it out when its telemetry goes stale or it is left alone, and lets it
//! back in).

use std::sync::Mutex;
use std::time::Instant;

use serde::Serialize;

/// A vehicle's phase.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum Phase {
    /// Waiting for the vehicle's first HEARTBEAT.
    Connecting,
    /// Streams requested; waiting for position and attitude (PX4 sends attitude only once its
    /// estimator has aligned).
    WaitingReady,
    /// Ready, waiting for `fleet/start` (`service.autostart = false`).
    Idle,
    /// On the ground: armed and climbing in PX4's Takeoff mode before the offboard switch.
    TakingOff,
    /// Hover setpoints streaming before the offboard switch.
    Warmup,
    /// Switching to offboard and arming (setpoints still streaming).
    Arming,
    /// Armed in offboard, hover setpoints, about to be engaged.
    Ready,
    /// In the law.
    Flying,
    /// Telemetry stale: out of the law, no setpoints (the vehicle's own failsafe acts).
    Lost,
    /// Holding position on the vehicle (left alone by a split graph, or asked to).
    Holding,
    Landing,
    Landed,
    /// Gave up; the reason is in the events.
    Failed,
}

impl Phase {
    /// Phases in which the tick streams hover setpoints.
    pub fn streams_hover(self) -> bool {
        matches!(self, Phase::Warmup | Phase::Arming | Phase::Ready)
    }

    /// Phases in which the vehicle may be in the air under our control or its own.
    pub fn airborne_possible(self) -> bool {
        !matches!(
            self,
            Phase::Connecting | Phase::WaitingReady | Phase::Idle | Phase::Landed | Phase::Failed
        )
    }

    /// PX4-style name for logs and the API.
    pub fn name(self) -> &'static str {
        match self {
            Phase::Connecting => "connecting",
            Phase::WaitingReady => "waiting_ready",
            Phase::Idle => "idle",
            Phase::TakingOff => "taking_off",
            Phase::Warmup => "warmup",
            Phase::Arming => "arming",
            Phase::Ready => "ready",
            Phase::Flying => "flying",
            Phase::Lost => "lost",
            Phase::Holding => "holding",
            Phase::Landing => "landing",
            Phase::Landed => "landed",
            Phase::Failed => "failed",
        }
    }
}

#[derive(Debug, Clone)]
pub struct VehicleState {
    pub phase: Phase,
    pub since: Instant,
    pub land_requested: bool,
    /// Reached Flying at least once.
    pub flown: bool,
    /// Was lost (stale telemetry) or failed at least once.
    pub troubled: bool,
}

/// Every vehicle's phase under one lock.
#[derive(Debug)]
pub struct Fleet {
    v: Mutex<Vec<VehicleState>>,
}

impl Fleet {
    pub fn new(n: usize, now: Instant) -> Self {
        Self {
            v: Mutex::new(vec![
                VehicleState {
                    phase: Phase::Connecting,
                    since: now,
                    land_requested: false,
                    flown: false,
                    troubled: false,
                };
                n
            ]),
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Vec<VehicleState>> {
        self.v.lock().unwrap_or_else(|p| p.into_inner())
    }

    pub fn phase(&self, j: usize) -> Phase {
        self.lock()[j].phase
    }

    pub fn get(&self, j: usize) -> VehicleState {
        self.lock()[j].clone()
    }

    pub fn phases(&self) -> Vec<Phase> {
        self.lock().iter().map(|v| v.phase).collect()
    }

    pub fn phases_into(&self, out: &mut Vec<Phase>) {
        out.clear();
        out.extend(self.lock().iter().map(|v| v.phase));
    }

    pub fn set(&self, j: usize, phase: Phase) {
        let mut g = self.lock();
        if g[j].phase != phase {
            g[j].phase = phase;
            g[j].since = Instant::now();
            g[j].flown |= phase == Phase::Flying;
            g[j].troubled |= matches!(phase, Phase::Lost | Phase::Failed);
        }
    }

    /// Moves `j` to `to` only if it is in `from` (so the tick and the flight task never undo
    /// each other's move).
    pub fn transition(&self, j: usize, from: Phase, to: Phase) -> bool {
        let mut g = self.lock();
        if g[j].phase == from {
            g[j].phase = to;
            g[j].since = Instant::now();
            g[j].flown |= to == Phase::Flying;
            g[j].troubled |= matches!(to, Phase::Lost | Phase::Failed);
            true
        } else {
            false
        }
    }

    pub fn request_land(&self, j: usize) {
        self.lock()[j].land_requested = true;
    }

    pub fn request_land_all(&self) {
        for v in self.lock().iter_mut() {
            v.land_requested = true;
        }
    }

    pub fn land_requested(&self, j: usize) -> bool {
        self.lock()[j].land_requested
    }

    /// True when no vehicle can still be in the air under a sequence of ours.
    pub fn all_settled(&self) -> bool {
        self.lock().iter().all(|v| !v.phase.airborne_possible())
    }

    /// Vehicles that were lost or failed at some point, or never flew.
    pub fn troubled(&self) -> Vec<usize> {
        self.lock()
            .iter()
            .enumerate()
            .filter(|(_, v)| v.troubled || !v.flown)
            .map(|(j, _)| j)
            .collect()
    }

    /// How many vehicles reached Flying at least once.
    pub fn ever_flown(&self) -> usize {
        self.lock().iter().filter(|v| v.flown).count()
    }

    /// Every vehicle's phase and whether a landing was asked for, under one lock.
    pub fn statuses_into(&self, out: &mut Vec<(Phase, bool)>) {
        out.clear();
        out.extend(self.lock().iter().map(|v| (v.phase, v.land_requested)));
    }
}
