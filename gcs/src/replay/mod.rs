//! `gcs replay DIR`: the dashboard and the API served from a recording (`flight.tlog` and
//! `law.csv`, what `--record DIR` writes) instead of a flight, read-only (docs/api.md §11).
//!
//! The replay builds the same [`Snapshot`]s the live tick publishes, from the recording at the
//! playback cursor, and serves them through the same [`ServiceHandle`], routes and WebSocket, so
//! that the dashboard is the live one. Every request that would change a flight is refused by
//! the handle ([`ServiceHandle::refuse_in_replay`]); only the cursor changes (`PUT /api/replay`).
//!
//! Layout: [`tlog`] reads the MAVLink log, [`law`] the law's CSV, [`recording`] puts them on one
//! clock and projects a snapshot at any instant, [`player`] is the cursor (pure).

pub mod law;
pub mod player;
pub mod recording;
pub mod tlog;

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde::Serialize;
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;

use crate::service::config::Config;
use crate::service::events::Events;
use crate::service::handle::{
    ErrorKind, FormationState, GainsState, ReferenceState, ServiceError, ServiceInfo,
};
use crate::service::history::{History, SAMPLE_HZ, WINDOW_S};
use crate::service::projection::by_name;
use crate::service::snapshot::{Publisher, Snapshot};
use crate::service::ServiceHandle;
use player::{Cursor, ReplayPatch};
use recording::{ReadReport, Recording};

/// One vehicle of the recording.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct ReplayVehicle {
    pub name: String,
    pub system_id: u8,
    /// LOCAL_POSITION_NED samples.
    pub positions: usize,
    /// `law.csv` rows placed on the tlog's clock.
    pub law_rows: usize,
}

/// `GET /api/replay`.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct ReplayState {
    /// The recording's directory.
    pub dir: String,
    pub playing: bool,
    /// Times real time.
    pub speed: f64,
    /// The cursor: seconds after the recording's first record (the snapshots' `t_s`).
    pub t_s: f64,
    pub duration_s: f64,
    /// The first record's time, s since the Unix epoch.
    pub start_unix_s: f64,
    pub vehicles: Vec<ReplayVehicle>,
    /// What was read and skipped.
    pub read: ReadReport,
}

struct Playback {
    cursor: Cursor,
    publisher: Publisher,
    seq: u64,
    /// The cursor the last snapshot showed, µs.
    shown_us: Option<u64>,
    /// The last history sample's time, µs.
    sampled_us: Option<u64>,
}

/// A replay being served.
pub struct Replay {
    recording: Arc<Recording>,
    config: Option<Config>,
    clock: Instant,
    history: Arc<History>,
    playback: Mutex<Playback>,
}

impl std::fmt::Debug for Replay {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Replay({})", self.dir())
    }
}

/// History samples this far apart in recording time, µs.
const SAMPLE_US: u64 = (1e6 / SAMPLE_HZ) as u64;

impl Replay {
    /// Serves `recording` from the cursor's start (playing unless `paused`, at `speed`), with
    /// snapshots at `ws_rate_hz`; the handle's tasks stop when `cancel` fires. Needs a tokio
    /// runtime.
    pub fn start(
        recording: Recording,
        config: Option<Config>,
        speed: f64,
        paused: bool,
        ws_rate_hz: f64,
    ) -> (Arc<Replay>, ServiceHandle) {
        let clock = Instant::now();
        let names = recording.names();
        let (publisher, snapshots) = Publisher::new(recording.empty_snapshot());
        let cursor = Cursor::new(recording.duration_us, speed, !paused, 0.0);
        let history = Arc::new(History::new(names.clone()));
        let replay = Arc::new(Replay {
            recording: Arc::new(recording),
            config,
            clock,
            history: history.clone(),
            playback: Mutex::new(Playback {
                cursor,
                publisher,
                seq: 0,
                shown_us: None,
                sampled_us: None,
            }),
        });
        replay.step(true);
        // Nothing is ever asked of a control task: the handle answers or refuses every request
        // itself in a replay, and a request that got through would fail at once.
        let (requests, _) = mpsc::channel(1);
        let handle = ServiceHandle {
            requests,
            snapshot: snapshots,
            events: Arc::new(Events::new(clock)),
            history,
            cancel: CancellationToken::new(),
            info: Arc::new(ServiceInfo {
                names,
                rate_hz: replay.recording.rate_hz,
                ws_rate_hz,
                command_wait: Duration::ZERO,
                auth_required: Default::default(),
                replay: Some(replay.clone()),
                station: false,
            }),
        };
        tokio::spawn(play(replay.clone(), handle.clone(), ws_rate_hz));
        (replay, handle)
    }

    fn now_s(&self) -> f64 {
        self.clock.elapsed().as_secs_f64()
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Playback> {
        self.playback.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Publishes the snapshot at the cursor if it moved; after a seek the history is made again
    /// from the recording (the window before the cursor), else sampled as it plays.
    fn step(&self, seeked: bool) {
        let now_s = self.now_s();
        let mut pb = self.lock();
        let t_us = pb.cursor.at(now_s);
        if !seeked && pb.shown_us == Some(t_us) {
            return;
        }
        let rec = &self.recording;
        if seeked || pb.sampled_us.is_some_and(|s| s > t_us) {
            self.history.clear();
            let from = t_us.saturating_sub((WINDOW_S * 1e6) as u64);
            let mut s = rec.empty_snapshot();
            let mut at = from - from % SAMPLE_US;
            while at <= t_us {
                pb.seq += 1;
                rec.fill_snapshot(&mut s, at, pb.seq);
                self.history.push(&s);
                pb.sampled_us = Some(at);
                at += SAMPLE_US;
            }
        }
        pb.seq += 1;
        let seq = pb.seq;
        pb.publisher.publish(|s| rec.fill_snapshot(s, t_us, seq));
        pb.shown_us = Some(t_us);
        if pb.sampled_us.is_none_or(|s| t_us >= s + SAMPLE_US) {
            let mut s = rec.empty_snapshot();
            rec.fill_snapshot(&mut s, t_us, seq);
            self.history.push(&s);
            pb.sampled_us = Some(t_us);
        }
    }

    /// `GET /api/replay`.
    pub fn state(&self) -> ReplayState {
        let now_s = self.now_s();
        let mut pb = self.lock();
        let t_us = pb.cursor.at(now_s);
        let rec = &self.recording;
        ReplayState {
            dir: rec.dir.clone(),
            playing: pb.cursor.playing(),
            speed: pb.cursor.speed(),
            t_s: t_us as f64 / 1e6,
            duration_s: rec.duration_us as f64 / 1e6,
            start_unix_s: rec.start_unix_us as f64 / 1e6,
            vehicles: rec
                .tracks
                .iter()
                .map(|t| ReplayVehicle {
                    name: t.name.clone(),
                    system_id: t.system_id,
                    positions: t.positions.len(),
                    law_rows: t.law.len(),
                })
                .collect(),
            read: rec.report.clone(),
        }
    }

    /// `PUT /api/replay`: moves the cursor (nothing else), or refuses the patch whole.
    pub fn set(&self, patch: &ReplayPatch) -> Result<ReplayState, ServiceError> {
        let now_s = self.now_s();
        self.lock().cursor.apply(patch, now_s)?;
        self.step(patch.t_s.is_some());
        Ok(self.state())
    }

    /// Why nothing can be changed.
    pub fn refusal(&self) -> ServiceError {
        ServiceError::new(
            ErrorKind::Conflict,
            "replay",
            format!(
                "this is a replay of {}; nothing can be changed (only the playback: PUT /api/replay)",
                self.recording.dir
            ),
        )
    }

    pub fn dir(&self) -> &str {
        &self.recording.dir
    }

    /// `GET /api/formation`: the offsets the recording shows at the cursor.
    pub fn formation(&self, snap: &Snapshot) -> FormationState {
        let names: Vec<String> = snap.vehicles.iter().map(|v| v.name.clone()).collect();
        let offsets: Vec<nalgebra::Vector3<f64>> = snap
            .vehicles
            .iter()
            .map(|v| nalgebra::Vector3::from(v.offset_m))
            .collect();
        FormationState {
            offsets_m: by_name(&names, &offsets),
            current_offsets_m: by_name(&names, &offsets),
            edges: snap.edges.clone(),
            transition: None,
            min_separation_m: self.config.as_ref().map_or(0.0, |c| c.min_separation_m),
            max_transition_s: self.config.as_ref().map_or(0.0, |c| c.max_transition_s),
            presets: Vec::new(),
        }
    }

    /// `GET /api/reference`: the configuration's reference (the recording does not hold it)
    /// with `v_d` as the recording shows it at the cursor.
    pub fn reference(&self, snap: &Snapshot) -> ReferenceState {
        ReferenceState {
            reference: snap.reference.clone(),
            v_d_mps: snap.v_d_mps,
            transition: None,
            limit_mps2: self.config.as_ref().map_or(0.0, |c| c.accel_limit_mps2()),
            max_transition_s: self.config.as_ref().map_or(0.0, |c| c.max_transition_s),
            kinds: Vec::new(),
        }
    }

    /// `GET /api/gains`: the configuration's, if one was given.
    pub fn gains(&self) -> Result<GainsState, ServiceError> {
        let c = self.config.as_ref().ok_or_else(|| {
            ServiceError::new(
                ErrorKind::NotFound,
                "gains",
                format!(
                    "the recording {} holds no gains: give `gcs replay --config FILE` to show a \
                     configuration's",
                    self.recording.dir
                ),
            )
        })?;
        Ok(GainsState {
            gains: c.gains,
            report: crate::service::gain_report(c),
        })
    }
}

/// Moves the cursor and publishes at `ws_rate_hz` until the handle shuts down.
async fn play(replay: Arc<Replay>, h: ServiceHandle, ws_rate_hz: f64) {
    let mut every = tokio::time::interval(Duration::from_secs_f64(1.0 / ws_rate_hz));
    every.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    loop {
        tokio::select! {
            _ = h.shut_down() => break,
            _ = every.tick() => replay.step(false),
        }
    }
}
