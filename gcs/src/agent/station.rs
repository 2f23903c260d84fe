//! The operator's station of the decentralised mode (docs/design.md §16.5): it hears every
//! agent's law state (for the API and the dashboard) and publishes the plan changes, each with a
//! switch-over law time. Not in the control loop: the agents fly the formation without it, and a
//! station that dies and comes back only stops and resumes showing them and republishing the
//! plan. Pure, like the agent: no clock and no sockets of its own; the caller says the law time.
//!
//! The station republishes its newest plan every `republish_s` of law time, so that an agent
//! that lost the message, or started after it (a restarted agent), still gets it; agents drop a
//! republication as not newer. A restarted station is told where its sequence numbers start
//! (its process starts from its clock, in ms since the UNIX epoch, above anything an earlier
//! station can have sent at one plan per ms), and learns the fleet's plan back from the agents
//! (docs/design.md §19.4): every law state carries the sequence number of the newest plan its
//! vehicle has; a station with no plan of its own that hears one asks a vehicle carrying it
//! ([`PlanAsk`]) every [`PLAN_ASK_GAP_S`], and adopts the plan that vehicle publishes. It also
//! adopts any plan it hears that is newer than its own (another station's): the agents fly the
//! newest.

use nalgebra::Vector3;

use super::plan::{FleetMode, PlanAsk, PlanMsg, ASK_MAGIC, PLAN_ASK_GAP_S, PLAN_MAGIC};
use super::state::{check_id, FleetError, Internals, LawState, MAGIC};
use super::transport::{StateTransport, TransportError};
use gcs_law::{Gains, ReferenceKind};

type V3 = Vector3<f64>;

/// What the station shows of one vehicle: its newest law state.
#[derive(Debug, Clone, PartialEq)]
pub struct Shown {
    pub state: LawState,
    /// Law time at which the station received it, s.
    pub received_at_s: f64,
    /// The newest internals the vehicle sent (one state in [`super::state::INTERNALS_EVERY`] carries
    /// them), with the law time of their state.
    pub internals: Option<(Internals, f64)>,
}

/// Messages the station dropped, by reason.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct StationDropped {
    /// Neither a law state nor a plan of this layout, or a law state that does not decode.
    pub undecodable: u64,
    pub other_fleet: u64,
    /// A vehicle index outside the fleet.
    pub unknown_vehicle: u64,
    /// Not newer than the state shown.
    pub stale: u64,
    /// Plans not newer than the station's own (its own echoed, a republication, an agent's
    /// answer to an ask already answered), or for another fleet or graph.
    pub plans_not_newer: u64,
    /// Plan asks heard (agents asking each other).
    pub asks: u64,
}

/// The operator's station: every vehicle's newest state, and the plan it publishes.
pub struct Station<T: StateTransport> {
    fleet: String,
    transport: T,
    shown: Vec<Option<Shown>>,
    next_seq: u64,
    newest: Option<PlanMsg>,
    republish_s: f64,
    last_published_s: f64,
    dropped: StationDropped,
    plans_heard: u64,
    /// A plan heard from elsewhere and made the station's own, not yet taken by the caller.
    adopted: Option<PlanMsg>,
    last_ask_s: f64,
    asks_sent: u64,
    plans_adopted: u64,
}

impl<T: StateTransport> Station<T> {
    /// A station for `vehicles` vehicles whose first plan gets sequence number `first_seq`.
    pub fn new(
        fleet: &str,
        vehicles: usize,
        transport: T,
        first_seq: u64,
        republish_s: f64,
    ) -> Result<Self, FleetError> {
        check_id(fleet)?;
        Ok(Self {
            fleet: fleet.to_string(),
            transport,
            shown: vec![None; vehicles],
            next_seq: first_seq,
            newest: None,
            republish_s,
            last_published_s: f64::NEG_INFINITY,
            dropped: StationDropped::default(),
            plans_heard: 0,
            adopted: None,
            last_ask_s: f64::NEG_INFINITY,
            asks_sent: 0,
            plans_adopted: 0,
        })
    }

    /// Takes in what the transport received at law time `now_s`, then republishes the newest
    /// plan if `republish_s` has passed since it last went out.
    pub fn tick(&mut self, now_s: f64) -> Result<(), TransportError> {
        let (shown, dropped, fleet, plans) = (
            &mut self.shown,
            &mut self.dropped,
            &self.fleet,
            &mut self.plans_heard,
        );
        let mut heard: Option<PlanMsg> = None;
        self.transport.poll(&mut |b| {
            if b.get(..2) == Some(&PLAN_MAGIC[..]) {
                *plans += 1;
                match PlanMsg::decode(b) {
                    Ok(m) if &m.fleet == fleet && m.offsets_m.len() == shown.len() => {
                        if heard.as_ref().is_none_or(|h| m.seq > h.seq) {
                            heard = Some(m);
                        }
                    }
                    Ok(_) => dropped.plans_not_newer += 1,
                    Err(_) => dropped.undecodable += 1,
                }
                return;
            }
            if b.get(..2) == Some(&ASK_MAGIC[..]) {
                dropped.asks += 1;
                return;
            }
            if b.get(..2) != Some(&MAGIC[..]) {
                dropped.undecodable += 1;
                return;
            }
            let Ok(m) = LawState::decode(b) else {
                dropped.undecodable += 1;
                return;
            };
            if &m.fleet != fleet {
                dropped.other_fleet += 1;
                return;
            }
            let Some(slot) = shown.get_mut(m.vehicle as usize) else {
                dropped.unknown_vehicle += 1;
                return;
            };
            if let Some(kept) = slot {
                let k = &kept.state;
                let newer = m.law_time_s > k.law_time_s
                    || (m.law_time_s == k.law_time_s && (m.seq, m.exchange) > (k.seq, k.exchange));
                if !newer {
                    dropped.stale += 1;
                    return;
                }
            }
            let internals = match m.internals {
                Some(i) => Some((i, m.law_time_s)),
                None => slot.as_ref().and_then(|k| k.internals),
            };
            *slot = Some(Shown {
                state: m,
                received_at_s: now_s,
                internals,
            });
        });
        if let Some(m) = heard {
            if self.newest.as_ref().is_none_or(|n| m.seq > n.seq) {
                self.next_seq = self.next_seq.max(m.seq + 1);
                self.newest = Some(m.clone());
                self.adopted = Some(m);
                self.plans_adopted += 1;
            } else {
                self.dropped.plans_not_newer += 1;
            }
        }
        if self.newest.is_some() && now_s - self.last_published_s >= self.republish_s {
            self.send(now_s)?;
        }
        if self.newest.is_none() {
            self.ask(now_s)?;
        }
        Ok(())
    }

    /// With no plan of its own: asks a vehicle whose state carries the fleet's newest plan for
    /// it (the vehicles carrying it in turn, one per ask).
    fn ask(&mut self, now_s: f64) -> Result<(), TransportError> {
        if now_s - self.last_ask_s < PLAN_ASK_GAP_S {
            return Ok(());
        }
        let carriers = self
            .shown
            .iter()
            .flatten()
            .filter_map(|s| s.state.plan_seq.map(|seq| (seq, s.state.vehicle)));
        let Some(ask) = PlanAsk::to_carrier(&self.fleet, carriers, self.asks_sent) else {
            return Ok(());
        };
        self.last_ask_s = now_s;
        self.asks_sent += 1;
        self.transport.publish_ask(&ask)
    }

    /// A plan heard and made the station's own since the last call (see the module).
    pub fn take_adopted(&mut self) -> Option<PlanMsg> {
        self.adopted.take()
    }

    /// Plan asks this station sent.
    pub fn asks_sent(&self) -> u64 {
        self.asks_sent
    }

    /// Plans heard and made the station's own (the fleet's, asked for; another station's).
    pub fn plans_adopted(&self) -> u64 {
        self.plans_adopted
    }

    /// Publishes a plan that takes over at law time `switch_at_s`, blending over
    /// `transition_s` (`gains`: new gains from the first tick at or after the switch, `None`
    /// unchanged); returns its sequence number. Checks nothing of the law's conditions ((26),
    /// (28), separations): the caller plans with `gcs::plan::FlightPlan`'s checks first.
    #[allow(clippy::too_many_arguments)]
    pub fn publish_plan(
        &mut self,
        now_s: f64,
        switch_at_s: f64,
        transition_s: f64,
        mode: FleetMode,
        reference: ReferenceKind,
        offsets_m: Vec<V3>,
        gains: Option<Gains>,
    ) -> Result<u64, TransportError> {
        let msg = PlanMsg {
            fleet: self.fleet.clone(),
            seq: self.next_seq,
            switch_at_s,
            transition_s,
            sent_unix_ns: 0,
            mode,
            reference,
            offsets_m,
            gains,
        };
        msg.encode()?;
        self.newest = Some(msg);
        self.next_seq += 1;
        self.send(now_s)?;
        Ok(self.next_seq - 1)
    }

    fn send(&mut self, now_s: f64) -> Result<(), TransportError> {
        let Some(m) = &mut self.newest else {
            return Ok(());
        };
        m.sent_unix_ns = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos() as u64);
        self.transport.publish_plan(m)?;
        self.last_published_s = now_s;
        Ok(())
    }

    /// Every vehicle's newest state, by graph index (`None`: never heard).
    pub fn shown(&self) -> &[Option<Shown>] {
        &self.shown
    }

    /// How many vehicles the station has heard from within `max_age_s` of law time `now_s`.
    pub fn shown_fresh(&self, now_s: f64, max_age_s: f64) -> usize {
        self.shown
            .iter()
            .flatten()
            .filter(|s| (now_s - s.state.law_time_s).abs() <= max_age_s)
            .count()
    }

    pub fn fleet(&self) -> &str {
        &self.fleet
    }

    /// The newest plan published, if any.
    pub fn newest_plan(&self) -> Option<&PlanMsg> {
        self.newest.as_ref()
    }

    pub fn dropped(&self) -> StationDropped {
        self.dropped
    }

    /// Plan messages heard (our own echoed, or another station's): not shown.
    pub fn plans_heard(&self) -> u64 {
        self.plans_heard
    }

    pub fn transport(&self) -> &T {
        &self.transport
    }
}
