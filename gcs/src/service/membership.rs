//! Who is in the law, decided in one place after every change of phases or edges: the
//! vehicles that are ready join together (everyone at the first engagement, or after a short
//! window in which the others on their way back may catch up), a connected group of two or
//! more flies, a vehicle without a neighbour in the law is held, and a vehicle held alone
//! comes back once a neighbour flies or is on its way. Splits and re-joins of the graph are
//! reported.
//!
//! Pure: no clock (the caller passes `now_s`), no I/O; it reads phases and answers with
//! [`Decision`]s, which the control tick hands to each vehicle's [`super::machine::Machine`].

use super::machine::{HoldCause, Phase};
use crate::law::FormationGraph;

/// How long after the first vehicle is ready the formation waits for the others before it
/// engages those it has, at the first engagement, s.
pub const ENGAGE_GRACE_S: f64 = 10.0;
/// The same for vehicles coming back later (a fleet resume, the end of a stall, a rejoin), s:
/// long enough for the others to warm up and switch to OFFBOARD.
pub const REJOIN_WINDOW_S: f64 = 5.0;

/// What the membership needs to know of one vehicle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Member {
    pub phase: Phase,
    pub hold: Option<HoldCause>,
    /// Position and attitude within `stale_after_s`.
    pub fresh: bool,
    /// A landing was asked for (its leaving is not a split worth reporting).
    pub landing: bool,
}

/// One thing to carry out.
#[derive(Debug, Clone, PartialEq)]
pub enum Decision {
    /// The first engagement: law time starts now.
    FormationStart,
    /// Ready: into the law with its neighbours.
    Engage(usize),
    /// No neighbour in the law: held.
    Lone(usize),
    /// Held alone, a neighbour flies or is on its way: back.
    Rejoin(usize),
    /// The vehicles in the law fell apart into these groups (not because of a landing).
    Split { components: Vec<Vec<usize>> },
    /// One group again.
    Joined,
}

/// The membership's memory between ticks.
#[derive(Debug, Clone, Default)]
pub struct Membership {
    engaged_once: bool,
    /// When the first vehicle of the batch now forming became ready.
    batch_since_s: Option<f64>,
    /// Groups flying after the last round.
    components: usize,
    /// How many flew when the formation last split (until it joins again).
    split_at: Option<usize>,
    in_law: Vec<bool>,
    /// Who was in the law after the last round.
    prev: Vec<bool>,
    scratch: Vec<bool>,
}

impl Membership {
    pub fn new(n: usize) -> Self {
        Self {
            engaged_once: false,
            batch_since_s: None,
            components: 1,
            split_at: None,
            in_law: vec![false; n],
            prev: vec![false; n],
            scratch: vec![false; n],
        }
    }

    /// Whether the formation has engaged at least once.
    pub fn engaged_once(&self) -> bool {
        self.engaged_once
    }

    /// Decides this round's changes from every vehicle's phase; `out` is cleared first. The
    /// decisions are to be carried out in order (engagements before the holds they imply).
    pub fn decide(
        &mut self,
        now_s: f64,
        members: &[Member],
        graph: &FormationGraph,
        out: &mut Vec<Decision>,
    ) {
        out.clear();
        let n = members.len();
        let alone_ok = n == 1;
        for (j, m) in members.iter().enumerate() {
            self.in_law[j] = m.phase == Phase::Flying;
        }
        let candidate = |m: &Member| m.phase == Phase::Ready && m.fresh;
        let on_its_way = |m: &Member, first: bool| {
            m.phase.returning()
                || (first && matches!(m.phase, Phase::Connecting | Phase::WaitingReady))
        };

        // Held alone, with a neighbour that flies, is ready or is on its way: back.
        for (j, m) in members.iter().enumerate() {
            if m.hold == Some(HoldCause::Lone)
                && m.fresh
                && graph.neighbours(j).iter().any(|&(k, _)| {
                    let o = &members[k];
                    o.phase == Phase::Flying || candidate(o) || on_its_way(o, false)
                })
            {
                out.push(Decision::Rejoin(j));
            }
        }

        // The ready ones join as one batch.
        if members.iter().any(candidate) {
            let since = *self.batch_since_s.get_or_insert(now_s);
            let window = if self.engaged_once {
                REJOIN_WINDOW_S
            } else {
                ENGAGE_GRACE_S
            };
            let first = !self.engaged_once;
            let rejoining: Vec<usize> = out
                .iter()
                .filter_map(|d| match d {
                    Decision::Rejoin(j) => Some(*j),
                    _ => None,
                })
                .collect();
            let waiting = (members.iter().any(|m| on_its_way(m, first)) || !rejoining.is_empty())
                && now_s - since < window;
            if !waiting {
                self.batch_since_s = None;
                for (j, m) in members.iter().enumerate() {
                    self.scratch[j] = self.in_law[j] || candidate(m);
                }
                let comps = graph.components(&self.scratch);
                for c in &comps {
                    for &j in c {
                        if !candidate(&members[j]) {
                            continue;
                        }
                        if c.len() >= 2 || alone_ok {
                            if !self.engaged_once {
                                self.engaged_once = true;
                                out.push(Decision::FormationStart);
                            }
                            out.push(Decision::Engage(j));
                            self.in_law[j] = true;
                        } else {
                            out.push(Decision::Lone(j));
                        }
                    }
                }
            }
        } else {
            self.batch_since_s = None;
        }

        // Whoever flies without a neighbour in the law is held; a split is reported with every
        // part (the vehicles left alone included), and the join once one group holds at least
        // as many vehicles as flew when it split.
        if n >= 2 {
            let comps = graph.components(&self.in_law);
            let left_unplanned =
                (0..n).any(|j| self.prev[j] && !self.in_law[j] && !members[j].landing);
            let flying = self.in_law.iter().filter(|&&x| x).count();
            if comps.len() > 1 && left_unplanned && comps.len() > self.components {
                out.push(Decision::Split {
                    components: comps.clone(),
                });
                self.split_at = Some(flying);
            } else if comps.len() == 1 && self.split_at.is_some_and(|k| flying >= k) {
                out.push(Decision::Joined);
                self.split_at = None;
            }
            for c in &comps {
                if c.len() == 1 && members[c[0]].phase == Phase::Flying {
                    out.push(Decision::Lone(c[0]));
                    self.in_law[c[0]] = false;
                }
            }
            if self.in_law.iter().any(|&x| x) {
                self.components = graph.components(&self.in_law).len();
            }
        }
        self.prev.copy_from_slice(&self.in_law);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::law::Edge;
    use nalgebra::Vector3;

    /// Table I's graph: 1-2, 1-3, 2-3, 2-4 (uav2 is the hub; uav4 hangs on it alone).
    fn graph() -> FormationGraph {
        let names = (1..=4).map(|i| format!("uav{i}")).collect();
        let edges = [(0, 1), (0, 2), (1, 2), (1, 3)]
            .iter()
            .map(|&(a, b)| Edge { a, b, k: 3.0 })
            .collect();
        FormationGraph::new(names, vec![Vector3::zeros(); 4], edges).unwrap()
    }

    fn m(phase: Phase) -> Member {
        Member {
            phase,
            hold: None,
            fresh: true,
            landing: false,
        }
    }

    fn held(cause: HoldCause) -> Member {
        Member {
            phase: Phase::Holding,
            hold: Some(cause),
            fresh: true,
            landing: false,
        }
    }

    fn engaged(out: &[Decision]) -> Vec<usize> {
        out.iter()
            .filter_map(|d| match d {
                Decision::Engage(j) => Some(*j),
                _ => None,
            })
            .collect()
    }

    #[test]
    fn the_first_engagement_waits_for_everyone_then_engages_together() {
        let g = graph();
        let mut p = Membership::new(4);
        let mut out = Vec::new();
        let mut s = [
            m(Phase::Ready),
            m(Phase::Ready),
            m(Phase::Arming),
            m(Phase::Ready),
        ];
        p.decide(0.0, &s, &g, &mut out);
        assert!(out.is_empty(), "engaged before uav3 was ready: {out:?}");
        s[2] = m(Phase::Ready);
        p.decide(1.0, &s, &g, &mut out);
        assert_eq!(out[0], Decision::FormationStart);
        assert_eq!(engaged(&out), [0, 1, 2, 3]);
    }

    #[test]
    fn a_late_vehicle_does_not_hold_up_the_others_past_the_grace_period() {
        let g = graph();
        let mut p = Membership::new(4);
        let mut out = Vec::new();
        let s = [
            m(Phase::Ready),
            m(Phase::Ready),
            m(Phase::Ready),
            m(Phase::Connecting),
        ];
        p.decide(0.0, &s, &g, &mut out);
        assert!(out.is_empty());
        p.decide(ENGAGE_GRACE_S, &s, &g, &mut out);
        assert_eq!(engaged(&out), [0, 1, 2]);
    }

    /// Regression (fails on 2fcdaa8's policy.rs): after a fleet hold, a resume brought the
    /// vehicles back one per tick once the formation had engaged; each was found alone and
    /// held again, and the fleet never re-formed.
    #[test]
    fn a_fleet_coming_back_at_slightly_different_times_is_engaged_as_one() {
        let g = graph();
        let mut p = Membership::new(4);
        let mut out = Vec::new();
        p.decide(0.0, &[m(Phase::Ready); 4], &g, &mut out);
        // Held, then resumed: they become ready over 0.3 s.
        let mut s = [m(Phase::Warmup); 4];
        for (k, t) in [(0, 10.0), (1, 10.1), (2, 10.2), (3, 10.3)] {
            s[k] = m(Phase::Ready);
            p.decide(t, &s, &g, &mut out);
            if k < 3 {
                assert!(engaged(&out).is_empty(), "engaged {k} alone: {out:?}");
                assert!(!out.iter().any(|d| matches!(d, Decision::Lone(_))));
            }
        }
        assert_eq!(engaged(&out), [0, 1, 2, 3]);
        assert!(
            !out.iter().any(|d| matches!(d, Decision::Lone(_))),
            "{out:?}"
        );
    }

    #[test]
    fn the_window_bounds_the_wait_for_a_vehicle_that_does_not_come() {
        let g = graph();
        let mut p = Membership::new(4);
        let mut out = Vec::new();
        p.decide(0.0, &[m(Phase::Ready); 4], &g, &mut out);
        let s = [
            m(Phase::Ready),
            m(Phase::Ready),
            m(Phase::Ready),
            m(Phase::Arming),
        ];
        p.decide(20.0, &s, &g, &mut out);
        assert!(engaged(&out).is_empty());
        p.decide(20.0 + REJOIN_WINDOW_S, &s, &g, &mut out);
        assert_eq!(engaged(&out), [0, 1, 2]);
    }

    /// Regression (fails on 2fcdaa8): holding the hub left uav4, whose only edge is to it,
    /// flying in the law alone.
    #[test]
    fn holding_the_hub_holds_the_vehicle_left_alone_and_reports_the_split() {
        let g = graph();
        let mut p = Membership::new(4);
        let mut out = Vec::new();
        p.decide(0.0, &[m(Phase::Ready); 4], &g, &mut out);
        let mut s = [m(Phase::Flying); 4];
        p.decide(0.1, &s, &g, &mut out);
        assert!(out.is_empty(), "{out:?}");
        s[1] = held(HoldCause::Operator);
        p.decide(0.2, &s, &g, &mut out);
        assert!(out.contains(&Decision::Lone(3)), "{out:?}");
        assert!(
            out.contains(&Decision::Split {
                components: vec![vec![0, 2], vec![3]]
            }),
            "{out:?}"
        );
        s[3] = held(HoldCause::Lone);
        p.decide(0.3, &s, &g, &mut out);
        assert!(
            out.is_empty(),
            "nothing more until something changes: {out:?}"
        );
        assert!(!out.contains(&Decision::Lone(0)) && !out.contains(&Decision::Lone(2)));
        // uav4 held alone; the hub resumed and ready: uav4 comes back, and both join once
        // uav4 is ready too.
        s[3] = held(HoldCause::Lone);
        s[1] = m(Phase::Ready);
        p.decide(1.0, &s, &g, &mut out);
        assert!(out.contains(&Decision::Rejoin(3)), "{out:?}");
        assert!(engaged(&out).is_empty(), "waits for the rejoining uav4");
        s[3] = m(Phase::Warmup);
        p.decide(2.0, &s, &g, &mut out);
        assert!(engaged(&out).is_empty());
        s[3] = m(Phase::Ready);
        p.decide(3.0, &s, &g, &mut out);
        assert_eq!(engaged(&out), [1, 3]);
        assert!(out.contains(&Decision::Joined), "{out:?}");
    }

    #[test]
    fn a_ready_vehicle_with_no_neighbour_in_reach_is_held_not_engaged() {
        let g = graph();
        let mut p = Membership::new(4);
        let mut out = Vec::new();
        p.decide(0.0, &[m(Phase::Ready); 4], &g, &mut out);
        // Only uav4 is back; its neighbour uav2 is held by the operator.
        let s = [
            held(HoldCause::Operator),
            held(HoldCause::Operator),
            held(HoldCause::Operator),
            m(Phase::Ready),
        ];
        p.decide(5.0, &s, &g, &mut out);
        assert_eq!(out, [Decision::Lone(3)]);
    }

    #[test]
    fn two_vehicles_held_alone_come_back_when_one_neighbour_is_ready() {
        // A two-vehicle formation: one lost, the other held alone; the lost one comes back.
        let g = FormationGraph::new(
            vec!["a".into(), "b".into()],
            vec![Vector3::zeros(); 2],
            vec![Edge { a: 0, b: 1, k: 3.0 }],
        )
        .unwrap();
        let mut p = Membership::new(2);
        let mut out = Vec::new();
        p.decide(0.0, &[m(Phase::Ready); 2], &g, &mut out);
        let s = [held(HoldCause::Lone), m(Phase::Ready)];
        p.decide(10.0, &s, &g, &mut out);
        assert_eq!(out, [Decision::Rejoin(0)], "b waits for a, is not held");
        let s = [m(Phase::Ready), m(Phase::Ready)];
        p.decide(12.0, &s, &g, &mut out);
        assert_eq!(engaged(&out), [0, 1]);
    }

    #[test]
    fn a_landing_asked_for_is_not_reported_as_a_split() {
        let g = graph();
        let mut p = Membership::new(4);
        let mut out = Vec::new();
        p.decide(0.0, &[m(Phase::Ready); 4], &g, &mut out);
        let mut s = [m(Phase::Flying); 4];
        s[1] = Member {
            landing: true,
            ..m(Phase::Landing)
        };
        p.decide(1.0, &s, &g, &mut out);
        assert!(
            !out.iter().any(|d| matches!(d, Decision::Split { .. })),
            "{out:?}"
        );
        assert!(
            out.contains(&Decision::Lone(3)),
            "uav4 is still alone: {out:?}"
        );
    }

    #[test]
    fn a_single_vehicle_formation_flies_alone() {
        let g = FormationGraph::new(vec!["solo".into()], vec![Vector3::zeros()], vec![]).unwrap();
        let mut p = Membership::new(1);
        let mut out = Vec::new();
        p.decide(0.0, &[m(Phase::Ready)], &g, &mut out);
        assert_eq!(out, [Decision::FormationStart, Decision::Engage(0)]);
        p.decide(1.0, &[m(Phase::Flying)], &g, &mut out);
        assert!(out.is_empty());
    }
}
