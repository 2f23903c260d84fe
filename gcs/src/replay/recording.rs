//! A recording (`flight.tlog` and, when there, `law.csv`) read into per-vehicle time series,
//! and the [`Snapshot`] the live service would have published at any instant of it.
//!
//! Positions come from each vehicle's LOCAL_POSITION_NED `x, y, z` (never a velocity field) and
//! attitude from its ATTITUDE_QUATERNION, as in the live service; the law's internals from
//! `law.csv`. `law.csv` stamps its rows in law time only: its clock is found in the tlog, where
//! each row's setpoint went out as a SET_ATTITUDE_TARGET with the same thrust and rates (f32),
//! which also tells which system id a row's vehicle name had.

use std::collections::HashMap;
use std::path::Path;

use anyhow::Context;
use mavlink::dialects::common::MavMessage;
use serde::Serialize;

use super::law::{self, LawCounts, LawRow};
use super::tlog::{self, ReadCounts};
use crate::law::ReferenceKind;
use crate::service::config::Config;
use crate::service::fleet::Phase;
use crate::service::snapshot::{EdgeView, LinkState, Snapshot, VehicleView, LINK_LOST_S};
use crate::service::telemetry::HeartbeatInfo;

/// Telemetry older than this shows the link stale (the service's default `stale_after_s`), µs.
const STALE_US: u64 = 500_000;
/// A vehicle whose last law row is older than this is out of the law, µs.
const LAW_GAP_US: u64 = 250_000;
/// The component id of an autopilot (MAV_COMP_ID_AUTOPILOT1) when no configuration says.
const AUTOPILOT_COMPONENT: u8 = 1;
/// Law rows tried per vehicle to find the law's clock in the tlog.
const ALIGN_ROWS: usize = 200;

/// One vehicle's series; times in µs since the recording's first record.
#[derive(Debug, Clone, Default)]
pub struct Track {
    pub name: String,
    pub system_id: u8,
    pub component_id: u8,
    /// Common = local + origin, m (from the configuration, else 0).
    pub origin_ned_m: [f64; 3],
    /// LOCAL_POSITION_NED `x, y, z`, local NED, m.
    pub positions: Vec<(u64, [f64; 3])>,
    pub attitudes: Vec<(u64, [f64; 4], [f64; 3])>,
    pub heartbeats: Vec<(u64, HeartbeatInfo)>,
    /// Every frame this system sent.
    pub frames: Vec<u64>,
    /// Law rows on the tlog's clock, with the clamps counted up to each.
    pub law: Vec<(u64, LawRow, u64)>,
}

/// How the recording was read.
#[derive(Debug, Clone, Default, PartialEq, Serialize, utoipa::ToSchema)]
pub struct ReadReport {
    pub tlog: ReadCounts,
    /// `None`: no `law.csv`.
    pub law: Option<LawCounts>,
    /// Law rows placed on the tlog's clock.
    pub law_rows_placed: u64,
    /// Why the law's views are empty or partial, if they are.
    pub law_note: Option<String>,
}

/// A whole recording.
#[derive(Debug, Clone)]
pub struct Recording {
    pub dir: String,
    /// The first record's time, µs since the Unix epoch.
    pub start_unix_us: u64,
    pub duration_us: u64,
    pub tracks: Vec<Track>,
    /// The formation graph's edges by track index (the configuration's; without one every pair
    /// of vehicles in `law.csv`).
    pub edges: Vec<(usize, usize, f64)>,
    pub reference: ReferenceKind,
    pub rate_hz: f64,
    /// `observer.max_mps2` of the configuration: the disturbance estimate's limit.
    pub observer_max_mps2: Option<f64>,
    /// Whether any law row has a disturbance compensation (else the views show none).
    pub has_disturbance: bool,
    pub report: ReadReport,
}

fn v3(x: f32, y: f32, z: f32) -> [f64; 3] {
    [x.into(), y.into(), z.into()]
}

/// The last entry at or before `t` of a series sorted by time.
fn latest<T>(xs: &[T], t: u64, time: impl Fn(&T) -> u64) -> Option<&T> {
    let n = xs.partition_point(|x| time(x) <= t);
    n.checked_sub(1).map(|i| &xs[i])
}

type SetpointKey = (u32, u32, u32, u32);

fn key(thrust: f32, rates: [f32; 3]) -> SetpointKey {
    (
        thrust.to_bits(),
        rates[0].to_bits(),
        rates[1].to_bits(),
        rates[2].to_bits(),
    )
}

fn median(xs: &mut [i64]) -> Option<i64> {
    xs.sort_unstable();
    xs.get(xs.len() / 2).copied()
}

impl Recording {
    /// Reads `dir/flight.tlog` and `dir/law.csv` (if there); `config` names the vehicles and
    /// gives their origins and the graph.
    pub fn load(dir: &Path, config: Option<&Config>) -> anyhow::Result<Self> {
        let tlog_path = dir.join("flight.tlog");
        let bytes = std::fs::read(&tlog_path)
            .with_context(|| format!("cannot read {}", tlog_path.display()))?;
        let (records, tlog_counts) = tlog::read(&bytes);
        anyhow::ensure!(
            !records.is_empty(),
            "{} holds no MAVLink record ({} bytes skipped, {} cut off)",
            tlog_path.display(),
            tlog_counts.garbage_bytes,
            tlog_counts.truncated_bytes
        );
        let law_text = match std::fs::read_to_string(dir.join("law.csv")) {
            Ok(t) => Some(t),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => None,
            Err(e) => anyhow::bail!("cannot read {}: {e}", dir.join("law.csv").display()),
        };
        let (rows, law_counts) = match &law_text {
            Some(t) => {
                let (r, c) = law::read(t);
                (r, Some(c))
            }
            None => (Vec::new(), None),
        };
        let mut rec = Self::build(&records, rows, config);
        rec.dir = dir.display().to_string();
        rec.report.tlog = tlog_counts;
        rec.report.law = law_counts;
        if law_counts.is_none() {
            rec.report.law_note = Some("no law.csv: the law's views are empty".into());
        }
        Ok(rec)
    }

    /// The recording of `records` (not empty) and `rows`.
    pub fn build(records: &[tlog::Record], rows: Vec<LawRow>, config: Option<&Config>) -> Self {
        let start = records.first().map_or(0, |r| r.t_us);
        let end = records.last().map_or(0, |r| r.t_us);
        let gcs_id = config.map(|c| c.gcs_system_id);
        let mut by_sys: HashMap<u8, Track> = HashMap::new();
        let mut setpoints: HashMap<SetpointKey, Vec<(u8, u64)>> = HashMap::new();
        let component_of = |sys: u8| {
            config
                .and_then(|c| c.vehicles.iter().find(|v| v.system_id == sys))
                .map_or(AUTOPILOT_COMPONENT, |v| v.component_id)
        };
        for r in records {
            let t = r.t_us - start;
            let sys = r.frame.header.system_id as u8;
            if let MavMessage::SET_ATTITUDE_TARGET(d) = &r.frame.msg {
                let rates = [d.body_roll_rate, d.body_pitch_rate, d.body_yaw_rate];
                setpoints
                    .entry(key(d.thrust, rates))
                    .or_default()
                    .push((d.target_system, t));
                continue;
            }
            if Some(sys) == gcs_id {
                continue;
            }
            let from_autopilot = r.frame.header.component_id == component_of(sys);
            let track = || Track {
                system_id: sys,
                component_id: component_of(sys),
                ..Default::default()
            };
            match &r.frame.msg {
                MavMessage::LOCAL_POSITION_NED(d) if from_autopilot => {
                    let p = v3(d.x, d.y, d.z);
                    if p.iter().all(|x| x.is_finite()) {
                        by_sys
                            .entry(sys)
                            .or_insert_with(track)
                            .positions
                            .push((t, p));
                    }
                }
                MavMessage::ATTITUDE_QUATERNION(d) if from_autopilot => {
                    let q = [d.q1, d.q2, d.q3, d.q4].map(f64::from);
                    let w = v3(d.rollspeed, d.pitchspeed, d.yawspeed);
                    if q.iter().chain(&w).all(|x| x.is_finite()) {
                        by_sys
                            .entry(sys)
                            .or_insert_with(track)
                            .attitudes
                            .push((t, q, w));
                    }
                }
                MavMessage::HEARTBEAT(h) if from_autopilot => {
                    let info = HeartbeatInfo {
                        base_mode: h.base_mode.bits(),
                        custom_mode: h.custom_mode,
                        system_status: h.system_status as u8,
                    };
                    by_sys
                        .entry(sys)
                        .or_insert_with(track)
                        .heartbeats
                        .push((t, info));
                }
                _ => {}
            }
            if let Some(tr) = by_sys.get_mut(&sys) {
                tr.frames.push(t);
            }
        }
        // A system that never sent a position or an attitude is not a vehicle here (another
        // ground station's heartbeat, a camera).
        by_sys.retain(|_, t| !(t.positions.is_empty() && t.attitudes.is_empty()));

        // The law's clock and each row's system id, from the setpoints the rows sent.
        let mut offsets_us = Vec::new();
        let mut sys_votes: HashMap<String, HashMap<u8, usize>> = HashMap::new();
        let mut tried: HashMap<&str, usize> = HashMap::new();
        for row in &rows {
            let n = tried.entry(&row.vehicle).or_default();
            if *n >= ALIGN_ROWS {
                continue;
            }
            *n += 1;
            let (Some(thrust), Some(r)) = (row.thrust_norm, row.rate_sp_radps) else {
                continue;
            };
            let k = key(thrust as f32, r.map(|x| x as f32));
            if let Some(hits) = setpoints.get(&k) {
                if let [(sys, t)] = hits.as_slice() {
                    offsets_us.push(*t as i64 - (row.t_law_s * 1e6).round() as i64);
                    *sys_votes
                        .entry(row.vehicle.clone())
                        .or_default()
                        .entry(*sys)
                        .or_default() += 1;
                }
            }
        }
        let offset_us = median(&mut offsets_us);

        // The vehicles: the configuration's, else every system seen, named by law.csv.
        let mut tracks: Vec<Track> = match config {
            Some(c) => c
                .vehicles
                .iter()
                .map(|v| {
                    let mut t = by_sys.remove(&v.system_id).unwrap_or_else(|| Track {
                        system_id: v.system_id,
                        component_id: v.component_id,
                        ..Default::default()
                    });
                    t.name = v.name.clone();
                    t.origin_ned_m = v.origin_ned_m.into();
                    t
                })
                .collect(),
            None => {
                let mut ids: Vec<u8> = by_sys.keys().copied().collect();
                ids.sort_unstable();
                ids.into_iter()
                    .filter_map(|id| by_sys.remove(&id))
                    .map(|mut t| {
                        t.name = sys_votes
                            .iter()
                            .filter_map(|(name, votes)| votes.get(&t.system_id).map(|n| (n, name)))
                            .max()
                            .map_or_else(|| format!("sys{}", t.system_id), |(_, n)| n.clone());
                        t
                    })
                    .collect()
            }
        };

        let mut report = ReadReport::default();
        let has_disturbance = rows
            .iter()
            .any(|r| r.d_comp_mps2.is_some_and(|d| d.iter().any(|&x| x != 0.0)));
        let law_names: Vec<String> = {
            let mut seen = Vec::new();
            for r in &rows {
                if !seen.contains(&r.vehicle) {
                    seen.push(r.vehicle.clone());
                }
            }
            seen
        };
        match offset_us {
            Some(off) => {
                let mut clamps: HashMap<String, u64> = HashMap::new();
                let index: HashMap<&str, usize> = tracks
                    .iter()
                    .enumerate()
                    .map(|(i, t)| (t.name.as_str(), i))
                    .collect();
                let mut placed = Vec::new();
                for row in rows {
                    let t = (row.t_law_s * 1e6).round() as i64 + off;
                    let Some(&j) = index.get(row.vehicle.as_str()) else {
                        continue;
                    };
                    if t < 0 {
                        continue;
                    }
                    let c = clamps.entry(row.vehicle.clone()).or_default();
                    *c += u64::from(row.clamped);
                    placed.push((j, t as u64, row, *c));
                }
                report.law_rows_placed = placed.len() as u64;
                for (j, t, row, c) in placed {
                    tracks[j].law.push((t, row, c));
                }
                for t in &mut tracks {
                    t.law.sort_by_key(|(t, ..)| *t);
                }
                let unnamed: Vec<&String> = law_names
                    .iter()
                    .filter(|n| !tracks.iter().any(|t| &&t.name == n))
                    .collect();
                if !unnamed.is_empty() {
                    report.law_note = Some(format!(
                        "law.csv rows of {} matched no vehicle of the tlog",
                        unnamed
                            .iter()
                            .map(|s| s.as_str())
                            .collect::<Vec<_>>()
                            .join(", ")
                    ));
                }
            }
            None if !law_names.is_empty() => {
                report.law_note = Some(
                    "no setpoint of law.csv was found in flight.tlog: the law's clock is unknown \
                     and its views are empty"
                        .into(),
                );
            }
            None => {}
        }

        let edges = match config {
            Some(c) => c.graph.edges().iter().map(|e| (e.a, e.b, e.k)).collect(),
            None => {
                let with_law: Vec<usize> = (0..tracks.len())
                    .filter(|&j| !tracks[j].law.is_empty())
                    .collect();
                let mut e = Vec::new();
                for (i, &a) in with_law.iter().enumerate() {
                    for &b in &with_law[i + 1..] {
                        e.push((a, b, 1.0));
                    }
                }
                e
            }
        };
        let rate_hz = config.map_or_else(|| law_rate_hz(&tracks), |c| c.rate_hz);
        Self {
            dir: String::new(),
            start_unix_us: start,
            duration_us: end - start,
            tracks,
            edges,
            reference: config.map_or(ReferenceKind::Hold, |c| c.reference.clone()),
            rate_hz,
            observer_max_mps2: config.and_then(|c| c.observer.map(|o| o.max_mps2)),
            has_disturbance,
            report,
        }
    }

    /// The vehicles' names, in track order.
    pub fn names(&self) -> Vec<String> {
        self.tracks.iter().map(|t| t.name.clone()).collect()
    }

    /// A snapshot for before anything plays.
    pub fn empty_snapshot(&self) -> Snapshot {
        let mut s = Snapshot::new(&self.names(), self.rate_hz);
        s.reference = self.reference.clone();
        s.edges = self
            .edges
            .iter()
            .map(|&(a, b, k)| EdgeView {
                a: self.tracks[a].name.clone(),
                b: self.tracks[b].name.clone(),
                k,
            })
            .collect();
        s
    }

    /// Fills `out` (made by [`Self::empty_snapshot`]) with the state at `t_us` since the start.
    pub fn fill_snapshot(&self, out: &mut Snapshot, t_us: u64, seq: u64) {
        out.seq = seq;
        out.t_s = t_us as f64 / 1e6;
        let mut t_law: Option<f64> = None;
        let (mut centroid, mut in_law_n) = ([0.0; 3], 0usize);
        let mut v_d = [0.0; 3];
        for (tr, v) in self.tracks.iter().zip(out.vehicles.iter_mut()) {
            fill_vehicle(self, tr, v, t_us);
            let row = latest(&tr.law, t_us, |r| r.0);
            if let (true, Some((_, row, _))) = (v.in_law, row) {
                t_law = Some(t_law.map_or(row.t_law_s, |x: f64| x.max(row.t_law_s)));
                if let Some(p) = v.p_m {
                    (0..3).for_each(|a| centroid[a] += p[a]);
                }
                (0..3).for_each(|a| v_d[a] += v.v_ref_mps[a]);
                in_law_n += 1;
            }
        }
        out.t_law_s = t_law;
        let n = in_law_n.max(1) as f64;
        out.v_d_mps = v_d.map(|x| x / n);
        out.centroid_m = (in_law_n > 0).then(|| centroid.map(|x| x / n));
        let mut fe: Option<f64> = None;
        for &(a, b, _) in &self.edges {
            let (va, vb) = (&out.vehicles[a], &out.vehicles[b]);
            let fresh = |v: &VehicleView| v.link == LinkState::Ok && v.in_law;
            if let (true, true, Some(pa), Some(pb)) = (fresh(va), fresh(vb), va.p_m, vb.p_m) {
                let d: f64 = (0..3)
                    .map(|k| (pa[k] - pb[k] - (va.offset_m[k] - vb.offset_m[k])).powi(2))
                    .sum::<f64>()
                    .sqrt();
                fe = Some(fe.map_or(d, |x| x.max(d)));
            }
        }
        out.formation_error_m = fe;
    }
}

/// The tick rate the law rows were written at (their median spacing), 0 without rows.
fn law_rate_hz(tracks: &[Track]) -> f64 {
    let Some(t) = tracks.iter().find(|t| t.law.len() > 1) else {
        return 0.0;
    };
    let mut dt: Vec<f64> = t
        .law
        .windows(2)
        .map(|w| w[1].1.t_law_s - w[0].1.t_law_s)
        .filter(|d| *d > 0.0)
        .collect();
    dt.sort_by(f64::total_cmp);
    dt.get(dt.len() / 2).map_or(0.0, |d| 1.0 / d)
}

fn fill_vehicle(rec: &Recording, tr: &Track, v: &mut VehicleView, t: u64) {
    let pos = latest(&tr.positions, t, |p| p.0);
    let att = latest(&tr.attitudes, t, |a| a.0);
    let hb = latest(&tr.heartbeats, t, |h| h.0);
    let o = tr.origin_ned_m;
    v.p_m = pos.map(|(_, p)| [p[0] + o[0], p[1] + o[1], p[2] + o[2]]);
    v.q_wxyz = att.map(|a| a.1);
    v.omega_radps = att.map(|a| a.2);
    let last_telemetry = pos.map(|p| p.0).max(att.map(|a| a.0));
    v.telemetry_age_s = last_telemetry.map(|x| (t - x) as f64 / 1e6);
    v.mode = hb.map(|h| h.1.mode_name());
    v.armed = hb.is_some_and(|h| h.1.armed());
    v.link = match (hb, last_telemetry) {
        (None, _) => LinkState::Waiting,
        (Some(h), _) if (t - h.0) as f64 / 1e6 > LINK_LOST_S => LinkState::Lost,
        (_, Some(x)) if t - x <= STALE_US => LinkState::Ok,
        _ => LinkState::Stale,
    };
    v.frames_received = tr.frames.partition_point(|&x| x <= t) as u64;
    let n = tr.law.partition_point(|r| r.0 <= t);
    let row = n.checked_sub(1).map(|i| &tr.law[i]);
    v.in_law = row.is_some_and(|r| t - r.0 <= LAW_GAP_US);
    if let Some((_, r, clamps)) = row {
        v.offset_m = r.offset_m.unwrap_or(v.offset_m);
        v.thrust_clamps = *clamps;
    }
    let live = row.filter(|_| v.in_law).map(|r| &r.1);
    v.v_ref_mps = live.and_then(|r| r.v_ref_mps).unwrap_or([0.0; 3]);
    v.rate_sp_radps = live.and_then(|r| r.rate_sp_radps);
    v.thrust_norm = live.and_then(|r| r.thrust_norm);
    v.thrust_n = live.and_then(|r| r.thrust_n);
    v.clamped = live.is_some_and(|r| r.clamped);
    v.omega_err_radps = live.and_then(|r| r.omega_err_radps);
    v.disturbance_mps2 = live
        .filter(|_| rec.has_disturbance || rec.observer_max_mps2.is_some())
        .and_then(|r| r.d_comp_mps2);
    v.disturbance_fraction = v
        .disturbance_mps2
        .zip(rec.observer_max_mps2)
        .map(|(d, m)| (d.iter().map(|x| x * x).sum::<f64>()).sqrt() / m);
    // The law's estimate as the tick forms it: the step's increment of ξ̂ plus θ̇.
    let prev = n.checked_sub(2).map(|i| &tr.law[i].1);
    v.v_est_mps = match (live, prev) {
        (Some(r), Some(p)) => match (r.xi_hat, p.xi_hat, r.theta_dot) {
            (Some(x), Some(xp), Some(td)) if r.t_law_s > p.t_law_s => {
                let h = r.t_law_s - p.t_law_s;
                Some([0, 1, 2].map(|a| (x[a] - xp[a]) / h + td[a]))
            }
            _ => None,
        },
        _ => None,
    };
    v.v_err_mps = v.v_est_mps.map(|e| {
        (0..3)
            .map(|a| (e[a] - v.v_ref_mps[a]).powi(2))
            .sum::<f64>()
            .sqrt()
    });
    v.phase = if hb.is_none() {
        Phase::Connecting
    } else if v.in_law {
        Phase::Flying
    } else if v.armed {
        Phase::Ready
    } else if tr.law.first().is_some_and(|r| r.0 < t) {
        Phase::Landed
    } else {
        Phase::WaitingReady
    };
}
