//! Who is in the law, decided once per tick from every vehicle's phase and telemetry age: the
//! engagement of ready vehicles (everyone together, or those that are ready after a grace
//! period), the exit of a vehicle whose telemetry went stale or that left its flying phase, the
//! report of a graph split, the hold of a vehicle left without a neighbour, and its return.
//!
//! Pure: no clock (the caller passes `now`), no I/O, no shared state. The control task carries
//! the decisions out (phase changes, events, the law's active set, engagement states).

use std::time::{Duration, Instant};

use super::fleet::Phase;
use crate::law::FormationGraph;

/// How long after the first vehicle is ready the formation waits for the others before it
/// engages those it has.
pub const ENGAGE_GRACE: Duration = Duration::from_secs(10);

/// What the policy needs to know of one vehicle this tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VehicleStatus {
    pub phase: Phase,
    /// Age of the older of position and attitude, s.
    pub age_s: f64,
    pub land_requested: bool,
}

/// One thing to carry out, in the order given.
#[derive(Debug, Clone, PartialEq)]
pub enum Decision {
    /// Flying with stale telemetry: out of the law, phase Flying → Lost.
    Stale { vehicle: usize, age_s: f64 },
    /// No longer Flying (held, landing, failed...): out of the law.
    Leave { vehicle: usize },
    /// The first engagement of the formation: the law's time starts now.
    FormationStart,
    /// Ready with fresh telemetry: phase Ready → Flying, engagement state, into the law.
    Engage { vehicle: usize },
    /// The engaged vehicles fell apart (not because of a landing asked for).
    Split { components: Vec<Vec<usize>> },
    /// The engaged vehicles form one component again.
    Joined,
    /// Alone in its component: out of the law, phase Flying → Holding.
    LoneHold { vehicle: usize },
    /// Held alone, and a neighbour flies again: phase Holding → Warmup (it will re-engage).
    Rejoin { vehicle: usize },
}

/// The policy's memory between ticks.
#[derive(Debug, Clone)]
pub struct Policy {
    stale_after_s: f64,
    in_law: Vec<bool>,
    lone_hold: Vec<bool>,
    engaged_at: Option<Instant>,
    first_ready_at: Option<Instant>,
    last_components: usize,
}

impl Policy {
    pub fn new(n: usize, stale_after_s: f64) -> Self {
        Self {
            stale_after_s,
            in_law: vec![false; n],
            lone_hold: vec![false; n],
            engaged_at: None,
            first_ready_at: None,
            last_components: 1,
        }
    }

    pub fn in_law(&self) -> &[bool] {
        &self.in_law
    }

    pub fn engaged_at(&self) -> Option<Instant> {
        self.engaged_at
    }

    /// Takes a vehicle out for a reason of the caller's (the law failed for it): it holds, and
    /// rejoins like a vehicle left alone.
    pub fn take_out_and_hold(&mut self, j: usize) {
        self.in_law[j] = false;
        self.lone_hold[j] = true;
    }

    /// Takes a vehicle out of the law (an operator's hold): it rejoins only when asked.
    pub fn take_out(&mut self, j: usize) {
        self.in_law[j] = false;
        self.lone_hold[j] = false;
    }

    /// Decides this tick's changes; `out` is cleared first.
    pub fn decide(
        &mut self,
        now: Instant,
        status: &[VehicleStatus],
        graph: &FormationGraph,
        out: &mut Vec<Decision>,
    ) {
        out.clear();
        let n = status.len();
        let stale = self.stale_after_s;
        let mut changed = false;
        let mut unplanned = false;
        for (j, st) in status.iter().enumerate() {
            if !self.in_law[j] {
                continue;
            }
            match st.phase {
                Phase::Flying if st.age_s > stale => {
                    out.push(Decision::Stale {
                        vehicle: j,
                        age_s: st.age_s,
                    });
                }
                Phase::Flying => continue,
                _ => out.push(Decision::Leave { vehicle: j }),
            }
            // A landing asked for is not a loss worth a split report.
            unplanned |= !st.land_requested;
            self.in_law[j] = false;
            changed = true;
        }
        let ready = |st: &VehicleStatus| st.phase == Phase::Ready && st.age_s <= stale;
        if self.first_ready_at.is_none() && status.iter().any(ready) {
            self.first_ready_at = Some(now);
        }
        let waiting_for_others = self.engaged_at.is_none()
            && status.iter().any(|st| {
                matches!(
                    st.phase,
                    Phase::Connecting
                        | Phase::WaitingReady
                        | Phase::Warmup
                        | Phase::TakingOff
                        | Phase::Arming
                )
            })
            && self
                .first_ready_at
                .is_some_and(|t| now.duration_since(t) < ENGAGE_GRACE);
        if !waiting_for_others {
            for (j, st) in status.iter().enumerate() {
                if !ready(st) {
                    continue;
                }
                if self.engaged_at.is_none() {
                    self.engaged_at = Some(now);
                    out.push(Decision::FormationStart);
                }
                self.in_law[j] = true;
                self.lone_hold[j] = false;
                out.push(Decision::Engage { vehicle: j });
                changed = true;
            }
        }
        if changed && n >= 2 {
            self.check_graph(graph, status, unplanned, out);
        }
        for (j, st) in status.iter().enumerate() {
            if self.lone_hold[j]
                && st.phase == Phase::Holding
                && st.age_s <= stale
                && graph.neighbours(j).iter().any(|&(k, _)| self.in_law[k])
            {
                self.lone_hold[j] = false;
                out.push(Decision::Rejoin { vehicle: j });
            }
        }
    }

    fn check_graph(
        &mut self,
        graph: &FormationGraph,
        status: &[VehicleStatus],
        unplanned: bool,
        out: &mut Vec<Decision>,
    ) {
        let comps = graph.components(&self.in_law);
        if unplanned && comps.len() > 1 && comps.len() != self.last_components {
            out.push(Decision::Split {
                components: comps.clone(),
            });
        } else if comps.len() == 1 && self.last_components > 1 {
            out.push(Decision::Joined);
        }
        self.last_components = comps.len().max(1);
        for c in &comps {
            if c.len() == 1 && !status[c[0]].land_requested {
                let j = c[0];
                self.in_law[j] = false;
                self.lone_hold[j] = true;
                out.push(Decision::LoneHold { vehicle: j });
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::law::Edge;
    use nalgebra::Vector3;

    /// Table I's graph: 1-2, 1-3, 2-3, 2-4 (vehicle 2 is the hub; 4 hangs on it alone).
    fn graph() -> FormationGraph {
        let names = (1..=4).map(|i| format!("uav{i}")).collect();
        let edges = [(0, 1), (0, 2), (1, 2), (1, 3)]
            .iter()
            .map(|&(a, b)| Edge { a, b, k: 3.0 })
            .collect();
        FormationGraph::new(names, vec![Vector3::zeros(); 4], edges).unwrap()
    }

    fn st(phase: Phase) -> VehicleStatus {
        VehicleStatus {
            phase,
            age_s: 0.01,
            land_requested: false,
        }
    }

    #[test]
    fn the_formation_waits_for_everyone_then_engages_together() {
        let g = graph();
        let mut p = Policy::new(4, 0.5);
        let mut out = Vec::new();
        let t0 = Instant::now();
        let mut s = [
            st(Phase::Ready),
            st(Phase::Ready),
            st(Phase::Arming),
            st(Phase::Ready),
        ];
        p.decide(t0, &s, &g, &mut out);
        assert!(out.is_empty(), "engaged before uav3 was ready: {out:?}");
        s[2] = st(Phase::Ready);
        p.decide(t0 + Duration::from_secs(1), &s, &g, &mut out);
        assert_eq!(out[0], Decision::FormationStart);
        assert_eq!(out.len(), 5);
        assert!(p.in_law().iter().all(|&x| x));
    }

    #[test]
    fn a_late_vehicle_does_not_hold_up_the_others_past_the_grace_period() {
        let g = graph();
        let mut p = Policy::new(4, 0.5);
        let mut out = Vec::new();
        let t0 = Instant::now();
        let s = [
            st(Phase::Ready),
            st(Phase::Ready),
            st(Phase::Ready),
            st(Phase::Connecting),
        ];
        p.decide(t0, &s, &g, &mut out);
        assert!(out.is_empty());
        p.decide(t0 + ENGAGE_GRACE, &s, &g, &mut out);
        assert_eq!(p.in_law(), &[true, true, true, false]);
    }

    #[test]
    fn losing_the_hub_reports_the_split_and_holds_the_vehicle_left_alone_until_it_is_back() {
        let g = graph();
        let mut p = Policy::new(4, 0.5);
        let mut out = Vec::new();
        let t0 = Instant::now();
        let mut s = [st(Phase::Ready); 4];
        p.decide(t0, &s, &g, &mut out);
        s = [st(Phase::Flying); 4];
        p.decide(t0, &s, &g, &mut out);
        assert!(out.is_empty(), "{out:?}");
        // uav2's telemetry goes stale.
        s[1].age_s = 0.8;
        p.decide(t0, &s, &g, &mut out);
        assert_eq!(
            out[0],
            Decision::Stale {
                vehicle: 1,
                age_s: 0.8
            }
        );
        assert!(out.contains(&Decision::Split {
            components: vec![vec![0, 2], vec![3]]
        }));
        assert!(out.contains(&Decision::LoneHold { vehicle: 3 }));
        assert_eq!(p.in_law(), &[true, false, true, false]);
        // The control task moved uav2 to Lost and uav4 to Holding; uav2 comes back and engages.
        s[1] = st(Phase::Ready);
        s[3] = st(Phase::Holding);
        p.decide(t0, &s, &g, &mut out);
        assert!(out.contains(&Decision::Engage { vehicle: 1 }));
        assert!(out.contains(&Decision::Joined));
        assert!(out.contains(&Decision::Rejoin { vehicle: 3 }));
    }

    #[test]
    fn a_landing_asked_for_is_not_reported_as_a_split() {
        let g = graph();
        let mut p = Policy::new(4, 0.5);
        let mut out = Vec::new();
        let t0 = Instant::now();
        p.decide(t0, &[st(Phase::Ready); 4], &g, &mut out);
        let mut s = [st(Phase::Flying); 4];
        s[1] = VehicleStatus {
            phase: Phase::Landing,
            age_s: 0.01,
            land_requested: true,
        };
        p.decide(t0, &s, &g, &mut out);
        assert!(out.contains(&Decision::Leave { vehicle: 1 }));
        assert!(!out.iter().any(|d| matches!(d, Decision::Split { .. })));
        // uav4 is still alone and still holds (it is not landing).
        assert!(out.contains(&Decision::LoneHold { vehicle: 3 }));
    }

    #[test]
    fn an_operator_hold_does_not_rejoin_on_its_own() {
        let g = graph();
        let mut p = Policy::new(4, 0.5);
        let mut out = Vec::new();
        let t0 = Instant::now();
        p.decide(t0, &[st(Phase::Ready); 4], &g, &mut out);
        p.take_out(0);
        let mut s = [st(Phase::Flying); 4];
        s[0] = st(Phase::Holding);
        p.decide(t0, &s, &g, &mut out);
        assert!(!out.contains(&Decision::Rejoin { vehicle: 0 }), "{out:?}");
    }
}
