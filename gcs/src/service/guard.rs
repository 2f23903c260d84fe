//! The safety guard: limits on what a vehicle in the law may do, checked every tick on what is
//! measured, independently of the law's own checks (as PX4's failsafe is independent of its
//! controllers). A vehicle found beyond a limit for `persist_s` is reported with the rule and
//! the values, and held (or landed, `[safety] action`); only the operator brings it back.
//!
//! The rules (docs/design.md §13.9): the law's state finite and within `max_law_state_m` of the
//! vehicle; its speed, estimated from its own positions over [`SPEED_WINDOW_S`], within
//! `max_speed_mps`; its tilt within `max_tilt_deg`; its altitude above the floor and below the
//! ceiling; its position inside the geofence box; and no two airborne vehicles closer than
//! `min_separation_m`.
//!
//! A vehicle the operator resumes outside the altitude range or the geofence (a failsafe landing
//! took it below the floor, say) would be held again at once, and could never come back. So the
//! envelope judges a vehicle by where it entered the law: it may be out by what it was out then
//! plus [`RETURN_SLACK_M`] (the momentum it entered with: one still sinking from a landing),
//! less [`RETURN_MPS`] for every second since: it must come back, at least that fast, and may
//! not go further out.
//!
//! Pure: the caller passes the time, the measurements and the states.

use nalgebra::Vector3;

use crate::law::{CtrlState, Quat};

type V3 = Vector3<f64>;

/// Positions this far apart in time give the speed estimate, s.
pub const SPEED_WINDOW_S: f64 = 0.25;
/// The slowest average return into the envelope allowed of a vehicle that entered the law
/// outside it, m/s.
pub const RETURN_MPS: f64 = 0.25;
/// How much further out than where it entered the law a vehicle may swing (the momentum it
/// entered with and the law's transient at engagement), m.
pub const RETURN_SLACK_M: f64 = 1.0;

/// The `[safety]` section.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SafetyConfig {
    pub enabled: bool,
    /// Land instead of hold on a breach.
    pub land: bool,
    pub max_speed_mps: f64,
    pub max_tilt_deg: f64,
    /// Altitude (−z in the common frame) below which a vehicle in the law is out, m.
    pub min_altitude_m: f64,
    pub max_altitude_m: f64,
    /// The geofence box in the common NED frame: north and east ranges, m.
    pub north_m: [f64; 2],
    pub east_m: [f64; 2],
    /// Closest two airborne vehicles may come, m (0: no check).
    pub min_separation_m: f64,
    /// Largest `‖θ‖`, `‖ξ̂ − p‖`, `‖ψ − p‖`, `‖u‖` of the law's state, m (m/s for `u`).
    pub max_law_state_m: f64,
    /// How long a limit must be exceeded before it counts, s (noise is not a breach).
    pub persist_s: f64,
}

impl Default for SafetyConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            land: false,
            max_speed_mps: 15.0,
            max_tilt_deg: 60.0,
            min_altitude_m: 0.5,
            max_altitude_m: 120.0,
            north_m: [-1000.0, 1000.0],
            east_m: [-1000.0, 1000.0],
            min_separation_m: 0.5,
            max_law_state_m: 100.0,
            persist_s: 0.1,
        }
    }
}

/// One limit exceeded.
#[derive(Debug, Clone, PartialEq)]
pub struct Breach {
    pub vehicle: usize,
    /// `law_state`, `speed`, `tilt`, `altitude`, `geofence`, `separation`.
    pub rule: &'static str,
    /// The values and the limit, in words.
    pub detail: String,
}

/// What the guard reads of one vehicle this tick.
#[derive(Debug, Clone, Copy)]
pub struct GuardInput<'a> {
    /// In the law (the rules apply).
    pub in_law: bool,
    /// Airborne and measured (counts for the separation of the others).
    pub airborne: bool,
    pub p_m: Option<&'a V3>,
    pub q: Option<&'a Quat>,
    pub state: Option<&'a CtrlState>,
}

#[derive(Debug, Clone, Default)]
struct Track {
    /// (time, position) samples covering at least the speed window.
    samples: std::collections::VecDeque<(f64, V3)>,
    /// Since when each rule has been exceeded (index: [`RULES`]).
    exceeded_since_s: [Option<f64>; RULES.len()],
    /// When it entered the law and how far outside the altitude range and the geofence it was
    /// then, m.
    entry: Option<(f64, [f64; 2])>,
}

/// How far outside `[lo, hi]` the value is, m (0 inside).
fn outside(x: f64, [lo, hi]: [f64; 2]) -> f64 {
    (lo - x).max(x - hi).max(0.0)
}

const RULES: [&str; 6] = [
    "law_state",
    "speed",
    "tilt",
    "altitude",
    "geofence",
    "separation",
];

/// The guard's memory between ticks.
#[derive(Debug, Clone)]
pub struct Guard {
    cfg: SafetyConfig,
    tracks: Vec<Track>,
    cells: Vec<([i64; 3], usize)>,
}

/// `acos` of the body z axis' NED-down component: the tilt of a body FRD to NED attitude, rad.
pub fn tilt_rad(q: &Quat) -> f64 {
    let (x, y) = (q.v.x, q.v.y);
    (1.0 - 2.0 * (x * x + y * y)).clamp(-1.0, 1.0).acos()
}

impl Guard {
    pub fn new(cfg: SafetyConfig, n: usize) -> Self {
        Self {
            cfg,
            tracks: vec![Track::default(); n],
            cells: Vec::with_capacity(n),
        }
    }

    pub fn config(&self) -> &SafetyConfig {
        &self.cfg
    }

    /// The vehicle's speed estimated from its positions, m/s (`None` before a window's worth).
    pub fn speed_mps(&self, j: usize) -> Option<f64> {
        let s = &self.tracks[j].samples;
        let (t1, p1) = s.back()?;
        let (t0, p0) = s.front()?;
        (t1 - t0 >= SPEED_WINDOW_S * 0.99).then(|| (p1 - p0).norm() / (t1 - t0))
    }

    /// Checks every vehicle at `now_s`; breaches found this tick go to `out` (cleared first).
    /// A vehicle's speed track restarts whenever it is not in the law, so a rejoin is judged
    /// on its own flight.
    pub fn check(&mut self, now_s: f64, vehicles: &[GuardInput<'_>], out: &mut Vec<Breach>) {
        out.clear();
        if !self.cfg.enabled {
            return;
        }
        let c = self.cfg;
        let mut exceeded: Vec<[Option<String>; RULES.len()]> =
            vec![Default::default(); vehicles.len()];
        for (j, v) in vehicles.iter().enumerate() {
            let track = &mut self.tracks[j];
            if !v.in_law {
                track.samples.clear();
                track.exceeded_since_s = [None; RULES.len()];
                track.entry = None;
                continue;
            }
            if let Some(p) = v.p_m {
                track.samples.push_back((now_s, *p));
                while track
                    .samples
                    .get(1)
                    .is_some_and(|(t, _)| now_s - t >= SPEED_WINDOW_S)
                {
                    track.samples.pop_front();
                }
            }
            let e = &mut exceeded[j];
            if let Some(s) = v.state {
                let p = v.p_m.copied().unwrap_or(s.xi_hat);
                let sizes = [
                    ("‖θ‖", s.theta.norm()),
                    ("‖ξ̂ − p‖", (s.xi_hat - p).norm()),
                    ("‖ψ − p‖", (s.psi - p).norm()),
                    ("‖u‖", s.u.norm()),
                ];
                if !s.is_finite() {
                    e[0] = Some("the law's state is not finite".into());
                } else if let Some((name, x)) = sizes.iter().find(|(_, x)| *x > c.max_law_state_m) {
                    e[0] = Some(format!(
                        "{name} = {x:.3e} exceeds max_law_state_m = {}",
                        c.max_law_state_m
                    ));
                }
            }
            if let Some(speed) = self.speed_mps(j).filter(|s| *s > c.max_speed_mps) {
                exceeded[j][1] = Some(format!(
                    "speed {speed:.2} m/s (from its positions over {SPEED_WINDOW_S} s) exceeds max_speed_mps = {}",
                    c.max_speed_mps
                ));
            }
            let e = &mut exceeded[j];
            if let Some(q) = v.q {
                let tilt = tilt_rad(q).to_degrees();
                if tilt > c.max_tilt_deg {
                    e[2] = Some(format!(
                        "tilt {tilt:.1}° exceeds max_tilt_deg = {}°",
                        c.max_tilt_deg
                    ));
                }
            }
            if let Some(p) = v.p_m {
                let alt = -p.z;
                let out_m = [
                    outside(alt, [c.min_altitude_m, c.max_altitude_m]),
                    outside(p.x, c.north_m).hypot(outside(p.y, c.east_m)),
                ];
                let (t0, out0_m) = *self.tracks[j].entry.get_or_insert((now_s, out_m));
                let e = &mut exceeded[j];
                for (k, rule) in [3, 4].into_iter().enumerate() {
                    let allowed_m =
                        (out0_m[k] + RETURN_SLACK_M - RETURN_MPS * (now_s - t0)).max(0.0);
                    if out_m[k] <= allowed_m {
                        continue;
                    }
                    let what = if k == 0 {
                        format!(
                            "altitude {alt:.2} m is outside [{}, {}] m (min_altitude_m, max_altitude_m)",
                            c.min_altitude_m, c.max_altitude_m
                        )
                    } else {
                        format!(
                            "position north {:.1} m, east {:.1} m is outside the geofence (north {:?} m, east {:?} m)",
                            p.x, p.y, c.north_m, c.east_m
                        )
                    };
                    e[rule] = Some(if out0_m[k] > 0.0 {
                        format!(
                            "{what} and not coming back: it entered the law {:.2} m outside {:.1} s ago, \
                             {:.2} m is allowed now (a return of at least {RETURN_MPS} m/s)",
                            out0_m[k],
                            now_s - t0,
                            allowed_m
                        )
                    } else {
                        what
                    });
                }
            }
        }
        if c.min_separation_m > 0.0 {
            self.separation(vehicles, &mut exceeded);
        }
        for (j, e) in exceeded.iter_mut().enumerate() {
            let track = &mut self.tracks[j];
            for (r, detail) in e.iter_mut().enumerate() {
                match detail.take() {
                    None => track.exceeded_since_s[r] = None,
                    Some(d) => {
                        let since = *track.exceeded_since_s[r].get_or_insert(now_s);
                        // A non-finite state is never noise.
                        let immediate = r == 0 && d.contains("not finite");
                        if immediate || now_s - since >= c.persist_s - 1e-9 {
                            out.push(Breach {
                                vehicle: j,
                                rule: RULES[r],
                                detail: d,
                            });
                            track.exceeded_since_s[r] = None;
                        }
                    }
                }
            }
        }
    }

    /// Pairs of airborne vehicles closer than the minimum separation, found through a grid of
    /// cells one separation wide (each vehicle is compared with its own and the 26 adjacent
    /// cells, so the cost grows with the number of vehicles, not with its square).
    fn separation(&mut self, vehicles: &[GuardInput<'_>], exceeded: &mut [[Option<String>; 6]]) {
        let d_min = self.cfg.min_separation_m;
        self.cells.clear();
        for (j, v) in vehicles.iter().enumerate() {
            if let (true, Some(p)) = (v.airborne || v.in_law, v.p_m) {
                let cell = [
                    (p.x / d_min).floor() as i64,
                    (p.y / d_min).floor() as i64,
                    (p.z / d_min).floor() as i64,
                ];
                self.cells.push((cell, j));
            }
        }
        self.cells.sort_unstable();
        for i in 0..self.cells.len() {
            let (c, j) = self.cells[i];
            let pj = vehicles[j].p_m.copied().unwrap_or_default();
            for dx in -1..=1 {
                for dy in -1..=1 {
                    for dz in -1..=1 {
                        let key = [c[0] + dx, c[1] + dy, c[2] + dz];
                        let start = self.cells.partition_point(|(k, _)| *k < key);
                        for &(k, other) in &self.cells[start..] {
                            if k != key {
                                break;
                            }
                            if other == j {
                                continue;
                            }
                            let po = vehicles[other].p_m.copied().unwrap_or_default();
                            let d = (pj - po).norm();
                            if d < d_min && vehicles[j].in_law {
                                exceeded[j][5] = Some(format!(
                                    "{d:.3} m from vehicle {other}, closer than min_separation_m = {d_min} m"
                                ));
                            }
                        }
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn level() -> Quat {
        Quat::IDENTITY
    }

    fn inputs<'a>(ps: &'a [V3], q: &'a Quat) -> Vec<GuardInput<'a>> {
        ps.iter()
            .map(|p| GuardInput {
                in_law: true,
                airborne: true,
                p_m: Some(p),
                q: Some(q),
                state: None,
            })
            .collect()
    }

    fn run(g: &mut Guard, ps: &[V3], q: &Quat, t: f64) -> Vec<Breach> {
        let mut out = Vec::new();
        g.check(t, &inputs(ps, q), &mut out);
        out
    }

    #[test]
    fn within_every_limit_nothing_is_reported() {
        let mut g = Guard::new(SafetyConfig::default(), 2);
        let q = level();
        for k in 0..100 {
            let t = k as f64 * 0.02;
            let ps = [V3::new(t, 0.0, -10.0), V3::new(t, 3.0, -10.0)];
            assert!(run(&mut g, &ps, &q, t).is_empty());
        }
        assert!((g.speed_mps(0).unwrap() - 1.0).abs() < 1e-9);
    }

    #[test]
    fn a_speed_beyond_the_limit_for_persist_s_is_a_breach_naming_the_values() {
        let mut g = Guard::new(SafetyConfig::default(), 1);
        let q = level();
        let mut found = None;
        for k in 0..100 {
            let t = k as f64 * 0.02;
            let out = run(&mut g, &[V3::new(0.0, 0.0, -10.0 - 20.0 * t)], &q, t);
            if let Some(b) = out.first() {
                found = Some((t, b.clone()));
                break;
            }
        }
        let (t, b) = found.expect("a 20 m/s climb must breach 15 m/s");
        assert_eq!(b.rule, "speed");
        assert!(
            b.detail.contains("20.00 m/s") && b.detail.contains("15"),
            "{}",
            b.detail
        );
        // A window to estimate the speed, then persist_s.
        assert!(
            t >= SPEED_WINDOW_S + 0.1 - 1e-9 && t <= SPEED_WINDOW_S + 0.15,
            "{t}"
        );
    }

    #[test]
    fn one_noisy_sample_is_not_a_breach() {
        let cfg = SafetyConfig::default();
        let mut g = Guard::new(cfg, 1);
        let q = level();
        assert!(run(&mut g, &[V3::new(0.0, 0.0, -0.3)], &q, 0.0).is_empty());
        assert!(run(&mut g, &[V3::new(0.0, 0.0, -10.0)], &q, 0.02).is_empty());
        for k in 2..20 {
            assert!(run(&mut g, &[V3::new(0.0, 0.0, -10.0)], &q, k as f64 * 0.02).is_empty());
        }
    }

    #[test]
    fn tilt_altitude_geofence_and_law_state_each_name_their_rule() {
        let cfg = SafetyConfig::default();
        let tilted =
            Quat::from_nalgebra(&nalgebra::UnitQuaternion::from_euler_angles(1.3, 0.0, 0.0));
        let cases: Vec<(V3, Quat, Option<CtrlState>, &str)> = vec![
            (V3::new(0.0, 0.0, -10.0), tilted, None, "tilt"),
            (V3::new(0.0, 0.0, -0.2), level(), None, "altitude"),
            (V3::new(0.0, 0.0, -130.0), level(), None, "altitude"),
            (V3::new(1500.0, 0.0, -10.0), level(), None, "geofence"),
            (
                V3::new(0.0, 0.0, -10.0),
                level(),
                Some(CtrlState {
                    theta: V3::new(2.4e306, 0.0, 0.0),
                    ..CtrlState::engage(&V3::new(0.0, 0.0, -10.0))
                }),
                "law_state",
            ),
        ];
        for (p, q, state, rule) in cases {
            let mut g = Guard::new(cfg, 1);
            let mut out = Vec::new();
            // Entered the law inside the envelope, then beyond the limit.
            let start = V3::new(0.0, 0.0, -10.0);
            let first = [GuardInput {
                in_law: true,
                airborne: true,
                p_m: Some(&start),
                q: Some(&level()),
                state: None,
            }];
            g.check(0.0, &first, &mut out);
            assert!(out.is_empty());
            let input = [GuardInput {
                in_law: true,
                airborne: true,
                p_m: Some(&p),
                q: Some(&q),
                state: state.as_ref(),
            }];
            // Long enough after the entry that its slack has gone.
            for k in 0..10 {
                g.check(10.0 + k as f64 * 0.02, &input, &mut out);
                if !out.is_empty() {
                    break;
                }
            }
            // The jump from the entry point is a speed too: only the rule under test counts.
            out.retain(|b| b.rule != "speed" || rule == "speed");
            assert_eq!(out.len(), 1, "{rule}: {out:?}");
            assert_eq!(out[0].rule, rule, "{out:?}");
        }
    }

    /// A vehicle resumed 16 m below the floor (a failsafe landing in a world with no ground)
    /// may climb back; one that stays there, or sinks further, is held.
    #[test]
    fn a_vehicle_resumed_outside_the_envelope_may_return_but_not_stay_or_go_further() {
        let cfg = SafetyConfig {
            min_altitude_m: -20.0,
            ..SafetyConfig::default()
        };
        let q = level();
        let fly = |z_of_t: &dyn Fn(f64) -> f64| {
            let mut g = Guard::new(cfg, 1);
            for k in 0..3000 {
                let t = k as f64 * 0.02;
                let out = run(&mut g, &[V3::new(0.0, 0.0, z_of_t(t))], &q, t);
                if let Some(b) = out.first() {
                    return Some((t, b.clone()));
                }
            }
            None
        };
        // Climbing back at 1 m/s from 36 m below the origin to 11 m below it: no breach.
        assert_eq!(fly(&|t| (36.0 - t).max(11.0)), None);
        // Staying 16 m below the floor: held once the allowance has shrunk past it.
        let (t, b) = fly(&|_| 36.0).expect("a vehicle that does not return is held");
        assert_eq!(b.rule, "altitude");
        assert!(
            (t - RETURN_SLACK_M / RETURN_MPS).abs() < 0.2,
            "held {t} s after entry"
        );
        assert!(b.detail.contains("not coming back"), "{}", b.detail);
        // Sinking further: held within the slack.
        let (t, b) = fly(&|t| 36.0 + 2.0 * t).expect("sinking further is held");
        assert_eq!(b.rule, "altitude");
        assert!(t < 1.0, "{t}");
        // Entering just inside while still sinking at 0.7 m/s (a landing taken back): the law
        // stops it 0.2 m past the floor; that is the slack's, not a breach.
        let stop = |t: f64| 19.9 + 0.7 * t.min(0.43) - 0.35 * t.min(0.43).powi(2) / 0.43;
        assert_eq!(fly(&|t| stop(t) - (t - 2.0).max(0.0)), None);
        // The geofence the same way: 30 m beyond the north edge, coming back at 2 m/s.
        let fence = SafetyConfig {
            north_m: [-100.0, 100.0],
            ..SafetyConfig::default()
        };
        let mut g = Guard::new(fence, 1);
        for k in 0..1500 {
            let t = k as f64 * 0.02;
            let n = (130.0 - 2.0 * t).max(50.0);
            assert!(
                run(&mut g, &[V3::new(n, 0.0, -10.0)], &q, t).is_empty(),
                "{t}"
            );
        }
        let mut g = Guard::new(fence, 1);
        let mut held = false;
        for k in 0..1500 {
            let t = k as f64 * 0.02;
            held |= !run(&mut g, &[V3::new(130.0 + t, 0.0, -10.0)], &q, t).is_empty();
        }
        assert!(held, "flying further out of the fence is held");
    }

    #[test]
    fn a_non_finite_law_state_is_a_breach_at_once() {
        let mut g = Guard::new(SafetyConfig::default(), 1);
        let p = V3::new(0.0, 0.0, -10.0);
        let mut s = CtrlState::engage(&p);
        s.u.x = f64::NAN;
        let q = level();
        let mut out = Vec::new();
        g.check(
            0.0,
            &[GuardInput {
                in_law: true,
                airborne: true,
                p_m: Some(&p),
                q: Some(&q),
                state: Some(&s),
            }],
            &mut out,
        );
        assert_eq!(out.len(), 1);
        assert_eq!(out[0].rule, "law_state");
    }

    #[test]
    fn the_separation_finds_close_pairs_among_many_and_only_those() {
        let cfg = SafetyConfig::default();
        let n = 400;
        let mut g = Guard::new(cfg, n);
        let q = level();
        // A 20 × 20 grid 2 m apart, and vehicle 7 moved to within 0.3 m of vehicle 8.
        let mut ps: Vec<V3> = (0..n)
            .map(|i| V3::new((i % 20) as f64 * 2.0, (i / 20) as f64 * 2.0, -10.0))
            .collect();
        ps[7] = ps[8] + V3::new(-0.3, 0.0, 0.0);
        let mut out = Vec::new();
        for k in 0..10 {
            g.check(k as f64 * 0.02, &inputs(&ps, &q), &mut out);
            if !out.is_empty() {
                break;
            }
        }
        let mut who: Vec<usize> = out.iter().map(|b| b.vehicle).collect();
        who.sort_unstable();
        assert_eq!(who, [7, 8], "{out:?}");
        assert!(out.iter().all(|b| b.rule == "separation"));
    }

    #[test]
    fn a_vehicle_out_of_the_law_is_not_judged_and_its_track_restarts() {
        let mut g = Guard::new(SafetyConfig::default(), 1);
        let q = level();
        let p = V3::new(0.0, 0.0, -0.1);
        let mut out = Vec::new();
        let off = [GuardInput {
            in_law: false,
            airborne: true,
            p_m: Some(&p),
            q: Some(&q),
            state: None,
        }];
        for k in 0..20 {
            g.check(k as f64 * 0.02, &off, &mut out);
            assert!(out.is_empty());
        }
        assert_eq!(g.speed_mps(0), None);
        let mut disabled = Guard::new(
            SafetyConfig {
                enabled: false,
                ..SafetyConfig::default()
            },
            1,
        );
        for k in 0..20 {
            disabled.check(k as f64 * 0.02, &inputs(&[p], &q), &mut out);
            assert!(out.is_empty());
        }
    }
}
