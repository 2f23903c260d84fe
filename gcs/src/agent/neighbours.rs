//! What one vehicle keeps of its neighbours' law states: the newest message of each neighbour
//! in the formation graph, and how many messages it dropped and why. A neighbour whose newest
//! state is missing or older (in law time) than the allowed age is treated as missing
//! telemetry is: left out, never guessed. Pure: the caller says what the law time is.

use super::state::{check_id, FleetError, LawState};

/// Messages dropped, by reason.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Dropped {
    /// Not a law-state message of this layout (`state::DecodeError`).
    pub undecodable: u64,
    /// Another fleet's.
    pub other_fleet: u64,
    /// This vehicle's own, echoed back (a Zenoh session sees its own publications).
    pub own: u64,
    /// From a vehicle that is not a neighbour in the graph, or an index outside it.
    pub not_neighbour: u64,
    /// Not newer than the state already kept (by law time, then `(seq, exchange)`): a
    /// duplicate or a reordered, older message.
    pub stale: u64,
}

/// The neighbours of one vehicle and their newest states.
#[derive(Debug, Clone)]
pub struct Neighbours {
    fleet: String,
    own: u16,
    /// Graph index of each neighbour, in the graph's order (the order of the law's sums).
    indices: Vec<usize>,
    newest: Vec<Option<LawState>>,
    /// A state older than this (law time) is treated as missing, s.
    max_age_s: f64,
    accepted: u64,
    dropped: Dropped,
}

impl Neighbours {
    /// `indices`: the graph indices of vehicle `own`'s neighbours.
    pub fn new(
        fleet: &str,
        own: u16,
        indices: Vec<usize>,
        max_age_s: f64,
    ) -> Result<Self, FleetError> {
        check_id(fleet)?;
        let n = indices.len();
        Ok(Self {
            fleet: fleet.to_string(),
            own,
            indices,
            newest: vec![None; n],
            max_age_s,
            accepted: 0,
            dropped: Dropped::default(),
        })
    }

    /// Decodes and keeps one received message, or drops and counts it.
    pub fn receive_bytes(&mut self, bytes: &[u8]) -> bool {
        match LawState::decode(bytes) {
            Ok(m) => self.receive(m),
            Err(_) => {
                self.dropped.undecodable += 1;
                false
            }
        }
    }

    /// Keeps `m` if it is a neighbour's and newer than what is kept; counts it otherwise.
    pub fn receive(&mut self, m: LawState) -> bool {
        if m.fleet != self.fleet {
            self.dropped.other_fleet += 1;
            return false;
        }
        if m.vehicle == self.own {
            self.dropped.own += 1;
            return false;
        }
        let Some(slot) = self.indices.iter().position(|&k| k == m.vehicle as usize) else {
            self.dropped.not_neighbour += 1;
            return false;
        };
        if let Some(kept) = &self.newest[slot] {
            // Law time first: a sender that restarted counts its steps from 0 again, and its
            // messages are newer all the same. Decoding guarantees finite times.
            let newer = m.law_time_s > kept.law_time_s
                || (m.law_time_s == kept.law_time_s
                    && (m.seq, m.exchange) > (kept.seq, kept.exchange));
            if !newer {
                self.dropped.stale += 1;
                return false;
            }
        }
        self.newest[slot] = Some(m);
        self.accepted += 1;
        true
    }

    /// The graph indices of the neighbours, in the graph's order.
    pub fn indices(&self) -> &[usize] {
        &self.indices
    }

    /// The newest state of the `slot`-th neighbour if it is fresh at law time `now_s`: at most
    /// the allowed age old, and not from further ahead than that (a sender whose law time
    /// disagrees with ours by more is not one we can use).
    pub fn fresh(&self, slot: usize, now_s: f64) -> Option<&LawState> {
        self.newest[slot]
            .as_ref()
            .filter(|m| (now_s - m.law_time_s).abs() <= self.max_age_s)
    }

    pub fn accepted(&self) -> u64 {
        self.accepted
    }

    pub fn dropped(&self) -> Dropped {
        self.dropped
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    fn msg(vehicle: u16, seq: u64, t: f64) -> LawState {
        LawState {
            fleet: "f".into(),
            vehicle,
            seq,
            exchange: 0,
            law_time_s: t,
            sent_unix_ns: 0,
            active: true,
            xi_m: Vector3::new(vehicle as f64, 0.0, 0.0),
            torque: None,
            position_m: None,
            echo: None,
            plan_seq: None,
            internals: None,
        }
    }

    #[test]
    fn keeps_the_newest_neighbour_state_and_counts_every_drop() {
        let mut n = Neighbours::new("f", 0, vec![1, 3], 0.1).unwrap();
        assert!(n.receive(msg(1, 5, 1.0)));
        assert!(!n.receive(msg(1, 5, 1.0)), "duplicate");
        assert!(n.receive(LawState {
            exchange: 2,
            ..msg(1, 5, 1.0)
        }));
        assert!(
            !n.receive(LawState {
                exchange: 1,
                ..msg(1, 5, 1.0)
            }),
            "an earlier exchange of the same step"
        );
        assert!(!n.receive(msg(1, 4, 0.98)), "reordered, older");
        assert!(!n.receive(msg(0, 9, 1.0)), "own");
        assert!(!n.receive(msg(2, 9, 1.0)), "not a neighbour");
        assert!(!n.receive(LawState {
            fleet: "g".into(),
            ..msg(1, 9, 1.0)
        }));
        assert!(!n.receive_bytes(b"FS\x01"));
        assert!(n.receive_bytes(&msg(3, 1, 1.0).encode().unwrap()));
        assert_eq!(n.accepted(), 3);
        assert_eq!(
            n.dropped(),
            Dropped {
                undecodable: 1,
                other_fleet: 1,
                own: 1,
                not_neighbour: 1,
                stale: 3,
            }
        );
        assert_eq!(n.fresh(0, 1.0).unwrap().seq, 5);
        assert_eq!(n.fresh(1, 1.0).unwrap().vehicle, 3);
    }

    /// A neighbour that restarted (its steps counted from 0 again) is heard again.
    #[test]
    fn a_restarted_neighbour_is_heard_again() {
        let mut n = Neighbours::new("f", 0, vec![1], 0.1).unwrap();
        assert!(n.receive(msg(1, 900, 18.0)));
        assert!(!n.receive(msg(1, 1000, 17.9)), "older law time");
        assert!(n.receive(msg(1, 1, 20.0)), "restarted");
        assert_eq!(n.fresh(0, 20.0).unwrap().seq, 1);
    }

    /// A neighbour's state older than the allowed age is missing, as a stale position is.
    #[test]
    fn a_late_state_is_missing() {
        let mut n = Neighbours::new("f", 0, vec![1], 0.1).unwrap();
        assert!(n.fresh(0, 0.0).is_none(), "nothing received");
        n.receive(msg(1, 1, 2.0));
        assert!(n.fresh(0, 2.09).is_some());
        assert!(n.fresh(0, 2.11).is_none(), "late");
        assert!(n.fresh(0, 1.85).is_none(), "from too far ahead");
    }
}
