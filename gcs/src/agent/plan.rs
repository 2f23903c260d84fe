//! The plan of the decentralised mode (docs/design.md §16.5): the operator's station publishes
//! plan changes on `formation/<fleet>/plan`, each with a sequence number and a switch-over law
//! time `switch_at_s`, and every agent applies each at exactly that law time, so that the whole
//! formation blends at the same instant. Pure: no I/O, no clock.
//!
//! A plan message carries the whole plan from its switch on (not a difference), so that one
//! received after others were lost still says everything: the fleet's mode (fly, hold, land:
//! the law flies only `Fly`; the others are for the agent's process to carry out), the
//! reference `v_d`, every vehicle's offset `δ_j`, how long the blend to them lasts, and
//! optionally the law's gains (which take over at the first tick at or after the switch: a
//! gain is not a function of law time inside a step).
//!
//! Layout, little-endian, version 1:
//!
//! | bytes | field |
//! | --- | --- |
//! | 2 | magic `"FP"` |
//! | 1 | version (1) |
//! | 1 | fleet mode: 0 fly, 1 hold, 2 land |
//! | 1 | reference kind: 0 hold, 1 constant, 2 the paper's sinusoid, 3 a sinusoid |
//! | 1 | flags: bit 0 gains follow the reference's parameters; others 0 |
//! | 1 | fleet id length `L` (1..=32), then `L` bytes `[A-Za-z0-9_-]` |
//! | 8 | sequence number, u64, strictly increasing over the fleet's plans |
//! | 8 | `switch_at_s`, law time, f64 |
//! | 8 | `transition_s`, the blend's duration, f64 (0: offsets stepped; the reference needs > 0 to change) |
//! | 8 | sender's clock at publication, ns since the UNIX epoch, u64 (not the law's) |
//! | 0, 24, 0, 96 | the reference's parameters by kind: none; `v` (3 × f64); none; offset, amplitude, ω, phase (4 × 3 × f64) |
//! | 0 or 80 | gains (flag bit 0): λ, L_p, L_v, k_d, k_β, k_q, k_Ω, k_θ1, k_θ2, g (10 × f64) |
//! | 2 | vehicles `N` (1..=[`PLAN_MAX_VEHICLES`]) |
//! | 24 N | `δ_j`, 3 × f64 each, in the graph's order |
//!
//! Decoding refuses anything else, each with its own error.
//!
//! A plan ask ([`PlanAsk`], magic `"FQ"`) travels on the same key: who lacks the fleet's newest
//! plan (a restarted station, or an agent restarted while no station publishes) asks for it by
//! its sequence number, which every law state carries, naming one vehicle whose state carries
//! it; that vehicle publishes the plan again (docs/design.md §19.4). One answerer, not every
//! vehicle that has it: N answers heard by N agents would be N² messages. Layout, version 1:
//! magic `"FQ"`, version (1), fleet id length `L` then `L` bytes, the sequence number asked for
//! (u64), the answerer's graph index (u16): 14 + L bytes.

use gcs_law::{Gains, Plan, RefSample, ReferenceKind};
use nalgebra::Vector3;

use super::state::{check_id, FleetError};
use crate::plan::FlightPlan;

type V3 = Vector3<f64>;

pub const PLAN_MAGIC: [u8; 2] = *b"FP";
pub const PLAN_VERSION: u8 = 1;
pub const ASK_MAGIC: [u8; 2] = *b"FQ";
pub const ASK_VERSION: u8 = 1;
/// The most vehicles one plan message carries.
pub const PLAN_MAX_VEHICLES: usize = 4096;
/// The least law time between two asks for a plan, and between two answers, from one vehicle
/// or station, s: an answer is one round trip away (a few ms on a LAN), and a lost ask or
/// answer is retried this much later; 0.5 s keeps a fleet of restarted agents from flooding
/// the plan key while bringing a plan back within a second.
pub const PLAN_ASK_GAP_S: f64 = 0.5;
/// The longest blend a plan message may ask for, s (the centralised plan's maximum).
pub const PLAN_MAX_TRANSITION_S: f64 = 3600.0;

/// What the fleet does from a plan's switch on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FleetMode {
    /// In the law.
    Fly,
    /// Out of the law, holding where they are (the agent's process switches the autopilot).
    Hold,
    /// Out of the law, landing.
    Land,
}

/// One plan change as it travels.
#[derive(Debug, Clone, PartialEq)]
pub struct PlanMsg {
    pub fleet: String,
    /// Strictly increasing over the fleet's plans; a plan not above the newest one known is
    /// dropped (a duplicate or a republication).
    pub seq: u64,
    /// The law time at which the plan takes over, s.
    pub switch_at_s: f64,
    /// The blend's duration from `switch_at_s`, s.
    pub transition_s: f64,
    pub sent_unix_ns: u64,
    pub mode: FleetMode,
    pub reference: ReferenceKind,
    /// `δ_j`, m, one per vehicle of the graph.
    pub offsets_m: Vec<V3>,
    /// The law's gains from the switch on (`None`: unchanged).
    pub gains: Option<Gains>,
}

const FLAG_GAINS: u8 = 1;

fn gains_array(g: &Gains) -> [f64; 10] {
    [
        g.lambda, g.l_p, g.l_v, g.k_d, g.k_beta, g.k_q, g.k_omega, g.k_theta1, g.k_theta2, g.g_mps2,
    ]
}

fn gains_of(a: [f64; 10]) -> Gains {
    Gains {
        lambda: a[0],
        l_p: a[1],
        l_v: a[2],
        k_d: a[3],
        k_beta: a[4],
        k_q: a[5],
        k_omega: a[6],
        k_theta1: a[7],
        k_theta2: a[8],
        g_mps2: a[9],
    }
}

/// Why a buffer is not a plan message.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PlanDecodeError {
    #[error("truncated: {got} bytes, at least {need} needed")]
    Truncated { need: usize, got: usize },
    #[error("not a plan message (magic {0:02x?})")]
    Magic([u8; 2]),
    #[error("plan version {got} (this build reads {PLAN_VERSION})")]
    Version { got: u8 },
    #[error("unknown fleet mode {0}")]
    Mode(u8),
    #[error("unknown reference kind {0}")]
    ReferenceKind(u8),
    #[error("unknown flags {0:#04x}")]
    Flags(u8),
    #[error("gains: {0}")]
    Gains(String),
    #[error("fleet id: {0}")]
    Fleet(FleetError),
    #[error("{0} is not finite")]
    NonFinite(&'static str),
    #[error("transition {0} s is outside [0, {PLAN_MAX_TRANSITION_S}] s")]
    Transition(f64),
    #[error("{0} vehicles (1 to {PLAN_MAX_VEHICLES})")]
    Vehicles(usize),
    #[error("{extra} bytes after the message")]
    Trailing { extra: usize },
}

/// "Vehicle `answerer`, publish plan `seq` of `fleet` (or your newer one)": see the module.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PlanAsk {
    pub fleet: String,
    pub seq: u64,
    /// The graph index of the vehicle asked to answer.
    pub answerer: u16,
}

impl PlanAsk {
    /// The ask for the newest plan among `carriers` (each heard state's plan number and
    /// vehicle), to the `turn`-th vehicle carrying it by graph index, so that successive asks
    /// go to the carriers in turn (`None`: no carrier). Collects only when there is one.
    pub fn to_carrier<I>(fleet: &str, carriers: I, turn: u64) -> Option<PlanAsk>
    where
        I: Iterator<Item = (u64, u16)> + Clone,
    {
        let seq = carriers.clone().map(|(seq, _)| seq).max()?;
        let mut at: Vec<u16> = carriers
            .filter(|(s, _)| *s == seq)
            .map(|(_, vehicle)| vehicle)
            .collect();
        at.sort_unstable();
        Some(PlanAsk {
            fleet: fleet.to_string(),
            seq,
            answerer: at[(turn % at.len() as u64) as usize],
        })
    }

    pub fn encode(&self) -> Result<Vec<u8>, PlanDecodeError> {
        check_id(&self.fleet).map_err(PlanDecodeError::Fleet)?;
        let mut out = Vec::with_capacity(14 + self.fleet.len());
        out.extend_from_slice(&ASK_MAGIC);
        out.push(ASK_VERSION);
        // check_id bounds the length by FLEET_MAX_LEN, which fits a byte.
        out.push(self.fleet.len() as u8);
        out.extend_from_slice(self.fleet.as_bytes());
        out.extend_from_slice(&self.seq.to_le_bytes());
        out.extend_from_slice(&self.answerer.to_le_bytes());
        Ok(out)
    }

    /// Decodes one ask that fills `buf` exactly.
    pub fn decode(buf: &[u8]) -> Result<Self, PlanDecodeError> {
        let mut r = Reader { buf, at: 0 };
        let magic = [r.u8()?, r.u8()?];
        if magic != ASK_MAGIC {
            return Err(PlanDecodeError::Magic(magic));
        }
        let version = r.u8()?;
        if version != ASK_VERSION {
            return Err(PlanDecodeError::Version { got: version });
        }
        let fleet = r.fleet()?;
        let seq = r.u64()?;
        let answerer = u16::from_le_bytes(r.take(2)?.try_into().expect("2 bytes"));
        if r.at != buf.len() {
            return Err(PlanDecodeError::Trailing {
                extra: buf.len() - r.at,
            });
        }
        Ok(Self {
            fleet,
            seq,
            answerer,
        })
    }
}

/// The key the station publishes plans on.
pub fn plan_key(fleet: &str) -> Result<String, FleetError> {
    check_id(fleet)?;
    Ok(format!("formation/{fleet}/plan"))
}

fn put_v3(out: &mut Vec<u8>, v: &V3) {
    for x in v.iter() {
        out.extend_from_slice(&x.to_le_bytes());
    }
}

impl PlanMsg {
    /// Encodes the message; refuses what decoding would refuse.
    pub fn encode(&self) -> Result<Vec<u8>, PlanDecodeError> {
        check_id(&self.fleet).map_err(PlanDecodeError::Fleet)?;
        self.check()?;
        let mut out = Vec::with_capacity(48 + self.fleet.len() + 24 * self.offsets_m.len());
        out.extend_from_slice(&PLAN_MAGIC);
        out.push(PLAN_VERSION);
        out.push(match self.mode {
            FleetMode::Fly => 0,
            FleetMode::Hold => 1,
            FleetMode::Land => 2,
        });
        let params: Vec<f64> = match &self.reference {
            ReferenceKind::Hold => {
                out.push(0);
                vec![]
            }
            ReferenceKind::Constant { velocity_mps } => {
                out.push(1);
                velocity_mps.to_vec()
            }
            ReferenceKind::PaperSinusoid => {
                out.push(2);
                vec![]
            }
            ReferenceKind::Sinusoid {
                offset_mps,
                amplitude_mps,
                omega_radps,
                phase_rad,
            } => {
                out.push(3);
                [offset_mps, amplitude_mps, omega_radps, phase_rad]
                    .iter()
                    .flat_map(|a| a.iter().copied())
                    .collect()
            }
        };
        out.push(if self.gains.is_some() { FLAG_GAINS } else { 0 });
        // check_id bounds the length by FLEET_MAX_LEN, which fits a byte.
        out.push(self.fleet.len() as u8);
        out.extend_from_slice(self.fleet.as_bytes());
        out.extend_from_slice(&self.seq.to_le_bytes());
        out.extend_from_slice(&self.switch_at_s.to_le_bytes());
        out.extend_from_slice(&self.transition_s.to_le_bytes());
        out.extend_from_slice(&self.sent_unix_ns.to_le_bytes());
        let gains = self.gains.as_ref().map(gains_array);
        for x in params.into_iter().chain(gains.into_iter().flatten()) {
            out.extend_from_slice(&x.to_le_bytes());
        }
        // check() bounds the count by PLAN_MAX_VEHICLES, which fits two bytes.
        out.extend_from_slice(&(self.offsets_m.len() as u16).to_le_bytes());
        for d in &self.offsets_m {
            put_v3(&mut out, d);
        }
        Ok(out)
    }

    fn check(&self) -> Result<(), PlanDecodeError> {
        if !self.switch_at_s.is_finite() {
            return Err(PlanDecodeError::NonFinite("switch_at_s"));
        }
        if !self.transition_s.is_finite() {
            return Err(PlanDecodeError::NonFinite("transition_s"));
        }
        if !(0.0..=PLAN_MAX_TRANSITION_S).contains(&self.transition_s) {
            return Err(PlanDecodeError::Transition(self.transition_s));
        }
        let n = self.offsets_m.len();
        if n == 0 || n > PLAN_MAX_VEHICLES {
            return Err(PlanDecodeError::Vehicles(n));
        }
        if !self
            .offsets_m
            .iter()
            .all(|d| d.iter().all(|x| x.is_finite()))
        {
            return Err(PlanDecodeError::NonFinite("offset"));
        }
        let finite = match &self.reference {
            ReferenceKind::Hold | ReferenceKind::PaperSinusoid => true,
            ReferenceKind::Constant { velocity_mps } => velocity_mps.iter().all(|x| x.is_finite()),
            ReferenceKind::Sinusoid {
                offset_mps,
                amplitude_mps,
                omega_radps,
                phase_rad,
            } => [offset_mps, amplitude_mps, omega_radps, phase_rad]
                .iter()
                .all(|a| a.iter().all(|x| x.is_finite())),
        };
        if !finite {
            return Err(PlanDecodeError::NonFinite("reference"));
        }
        if let Some(g) = &self.gains {
            g.validate()
                .map_err(|e| PlanDecodeError::Gains(e.to_string()))?;
        }
        Ok(())
    }

    /// Decodes one message that fills `buf` exactly.
    pub fn decode(buf: &[u8]) -> Result<Self, PlanDecodeError> {
        let mut r = Reader { buf, at: 0 };
        let magic = [r.u8()?, r.u8()?];
        if magic != PLAN_MAGIC {
            return Err(PlanDecodeError::Magic(magic));
        }
        let version = r.u8()?;
        if version != PLAN_VERSION {
            return Err(PlanDecodeError::Version { got: version });
        }
        let mode = match r.u8()? {
            0 => FleetMode::Fly,
            1 => FleetMode::Hold,
            2 => FleetMode::Land,
            m => return Err(PlanDecodeError::Mode(m)),
        };
        let kind = r.u8()?;
        if kind > 3 {
            return Err(PlanDecodeError::ReferenceKind(kind));
        }
        let flags = r.u8()?;
        if flags & !FLAG_GAINS != 0 {
            return Err(PlanDecodeError::Flags(flags));
        }
        let fleet = r.fleet()?;
        let seq = r.u64()?;
        let switch_at_s = r.f64()?;
        let transition_s = r.f64()?;
        let sent_unix_ns = r.u64()?;
        let a3 = |r: &mut Reader| -> Result<[f64; 3], PlanDecodeError> {
            Ok([r.f64()?, r.f64()?, r.f64()?])
        };
        let reference = match kind {
            0 => ReferenceKind::Hold,
            1 => ReferenceKind::Constant {
                velocity_mps: a3(&mut r)?,
            },
            2 => ReferenceKind::PaperSinusoid,
            _ => ReferenceKind::Sinusoid {
                offset_mps: a3(&mut r)?,
                amplitude_mps: a3(&mut r)?,
                omega_radps: a3(&mut r)?,
                phase_rad: a3(&mut r)?,
            },
        };
        let gains = if flags & FLAG_GAINS != 0 {
            let mut a = [0.0; 10];
            for x in a.iter_mut() {
                *x = r.f64()?;
            }
            Some(gains_of(a))
        } else {
            None
        };
        let n = u16::from_le_bytes([r.u8()?, r.u8()?]) as usize;
        if n == 0 || n > PLAN_MAX_VEHICLES {
            return Err(PlanDecodeError::Vehicles(n));
        }
        let mut offsets_m = Vec::with_capacity(n);
        for _ in 0..n {
            let [x, y, z] = a3(&mut r)?;
            offsets_m.push(V3::new(x, y, z));
        }
        if r.at != buf.len() {
            return Err(PlanDecodeError::Trailing {
                extra: buf.len() - r.at,
            });
        }
        let m = PlanMsg {
            fleet,
            seq,
            switch_at_s,
            transition_s,
            sent_unix_ns,
            mode,
            reference,
            offsets_m,
            gains,
        };
        m.check()?;
        Ok(m)
    }
}

struct Reader<'a> {
    buf: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], PlanDecodeError> {
        let end = self.at + n;
        if end > self.buf.len() {
            return Err(PlanDecodeError::Truncated {
                need: end,
                got: self.buf.len(),
            });
        }
        let s = &self.buf[self.at..end];
        self.at = end;
        Ok(s)
    }
    fn u8(&mut self) -> Result<u8, PlanDecodeError> {
        Ok(self.take(1)?[0])
    }
    /// A fleet id: its length, then its bytes.
    fn fleet(&mut self) -> Result<String, PlanDecodeError> {
        let len = self.u8()? as usize;
        let fleet = std::str::from_utf8(self.take(len)?)
            .map_err(|_| PlanDecodeError::Fleet(FleetError::Chars("(not UTF-8)".into())))?
            .to_string();
        check_id(&fleet).map_err(PlanDecodeError::Fleet)?;
        Ok(fleet)
    }
    fn u64(&mut self) -> Result<u64, PlanDecodeError> {
        Ok(u64::from_le_bytes(
            self.take(8)?.try_into().expect("8 bytes"),
        ))
    }
    fn f64(&mut self) -> Result<f64, PlanDecodeError> {
        Ok(f64::from_le_bytes(
            self.take(8)?.try_into().expect("8 bytes"),
        ))
    }
}

/// Plan messages an agent did not apply, by reason.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PlanDropped {
    /// Not a plan message of this layout.
    pub undecodable: u64,
    pub other_fleet: u64,
    /// Not above the newest plan known (a republication, a duplicate, a reordered older one).
    pub old: u64,
    /// Offsets for another number of vehicles than the graph's.
    pub wrong_len: u64,
    /// Switching before the plan applied before it, changing the offsets or the reference while
    /// the offsets move, or a reference change the reference generator refuses (every agent
    /// refuses it alike: they hold the same plan).
    pub refused: u64,
}

/// One plan applied by an agent.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Switch {
    pub seq: u64,
    /// The law time it took over at (the message's, to the bit, on every agent).
    pub switch_at_s: f64,
    /// The law time the agent committed it at: at or before `switch_at_s` when it arrived in
    /// time; later when it arrived late (`late`).
    pub committed_at_s: f64,
    pub late: bool,
}

/// What an agent flies: the plan it started with and the changes received since, each applied
/// at its switch time. A [`Plan`] for the law.
#[derive(Debug, Clone)]
pub struct AgentPlan {
    fleet: String,
    flight: FlightPlan,
    /// The newest plan known (applied or waiting for its switch), by seq.
    newest_seq: Option<u64>,
    /// That plan as received, with the gains it flies (its own, else the newest plan's that
    /// carried gains): what this agent publishes when asked for it.
    newest: Option<PlanMsg>,
    /// Received, not yet applied, in seq order.
    pending: Vec<PlanMsg>,
    last_switch_s: f64,
    /// (from law time, mode), in order.
    modes: Vec<(f64, FleetMode)>,
    /// (from law time, gains), in order, for plans that carry gains.
    gains: Vec<(f64, Gains)>,
    switches: Vec<Switch>,
    dropped: PlanDropped,
}

impl AgentPlan {
    /// Starts on `flight` (the configuration's plan, as every agent of the fleet has it).
    pub fn new(fleet: &str, flight: FlightPlan) -> Result<Self, FleetError> {
        check_id(fleet)?;
        Ok(Self {
            fleet: fleet.to_string(),
            flight,
            newest_seq: None,
            newest: None,
            pending: Vec::new(),
            last_switch_s: f64::NEG_INFINITY,
            modes: vec![(f64::NEG_INFINITY, FleetMode::Fly)],
            gains: Vec::new(),
            switches: Vec::new(),
            dropped: PlanDropped::default(),
        })
    }

    /// Decodes and keeps one received plan message, or drops and counts it.
    pub fn receive_bytes(&mut self, bytes: &[u8]) -> bool {
        match PlanMsg::decode(bytes) {
            Ok(m) => self.receive(m),
            Err(_) => {
                self.dropped.undecodable += 1;
                false
            }
        }
    }

    /// Keeps `m` to apply at its switch time if it is this fleet's and newer than every plan
    /// known; counts it otherwise.
    pub fn receive(&mut self, m: PlanMsg) -> bool {
        if m.fleet != self.fleet {
            self.dropped.other_fleet += 1;
            return false;
        }
        if self.newest_seq.is_some_and(|s| m.seq <= s) {
            self.dropped.old += 1;
            return false;
        }
        if m.offsets_m.len() != self.flight.offsets.len() {
            self.dropped.wrong_len += 1;
            return false;
        }
        self.newest_seq = Some(m.seq);
        let mut kept = m.clone();
        if kept.gains.is_none() {
            kept.gains = self.newest.as_ref().and_then(|n| n.gains);
        }
        self.newest = Some(kept);
        self.pending.push(m);
        true
    }

    /// The sequence number of the newest plan received (`None`: the configuration's plan).
    pub fn newest_seq(&self) -> Option<u64> {
        self.newest_seq
    }

    /// The newest plan received, whole: with the gains it flies when it carries none itself
    /// and an earlier plan did (`None` gains: the configuration's), so that a station or agent
    /// that adopts it flies what this agent flies. What an agent publishes when asked.
    pub fn newest_plan(&self) -> Option<&PlanMsg> {
        self.newest.as_ref()
    }

    /// Applies, before a step from `t_now_s` to `t_end_s`, every plan received whose switch
    /// falls by the step's end: committed at `t_now_s` to take over at exactly its
    /// `switch_at_s`, so that a switch inside the step is seen by the stages after it. A plan
    /// whose switch has already passed (it arrived late) is applied as of its switch time:
    /// from now on this agent samples the same plan as every other, and its own offsets jump
    /// by what the blend has covered since (docs/design.md §16.5).
    pub fn advance(&mut self, t_now_s: f64, t_end_s: f64) {
        while self
            .pending
            .first()
            .is_some_and(|m| m.switch_at_s <= t_end_s)
        {
            let m = self.pending.remove(0);
            if m.switch_at_s < self.last_switch_s || self.apply(&m, t_now_s).is_err() {
                self.dropped.refused += 1;
                continue;
            }
            self.last_switch_s = m.switch_at_s;
            self.modes.push((m.switch_at_s, m.mode));
            if let Some(g) = m.gains {
                self.gains.push((m.switch_at_s, g));
            }
            self.switches.push(Switch {
                seq: m.seq,
                switch_at_s: m.switch_at_s,
                committed_at_s: t_now_s,
                late: t_now_s > m.switch_at_s,
            });
        }
        self.flight.prune(t_now_s.min(self.last_switch_s));
    }

    fn apply(&mut self, m: &PlanMsg, t_now_s: f64) -> Result<(), ()> {
        let t0 = m.switch_at_s;
        // The generators commit only at or before a start: a late plan is committed as of its
        // switch, which gives the same function of law time as a commit in time.
        let at = t_now_s.min(t0);
        let offsets_change = m.offsets_m.as_slice() != self.flight.offsets.target();
        let reference_change = &m.reference != self.flight.reference.target();
        // As the centralised plan: no change of the offsets or the reference while the offsets
        // move (a blend from the sampled offsets would break (26)'s check); a plan that changes
        // only the mode or the gains goes through, the blend under way going on.
        if (offsets_change || reference_change) && self.flight.offsets.transition(t0).is_some() {
            return Err(());
        }
        if reference_change {
            let planned = self
                .flight
                .reference
                .plan_request(t0, m.reference.clone(), Some(m.transition_s))
                .map_err(|_| ())?;
            self.flight.reference.commit(at, planned).map_err(|_| ())?;
        }
        if offsets_change {
            let next = self
                .flight
                .offsets
                .planned_smooth(t0, m.offsets_m.clone(), m.transition_s);
            self.flight.offsets.commit(at, next);
        }
        Ok(())
    }

    /// The fleet's mode at law time `t_s`.
    pub fn mode_at(&self, t_s: f64) -> FleetMode {
        self.modes
            .iter()
            .rev()
            .find(|(from, _)| *from <= t_s)
            .map_or(FleetMode::Fly, |(_, m)| *m)
    }

    /// The gains of the newest plan carrying gains that switched at or before `t_s` (`None`:
    /// the configuration's).
    pub fn gains_at(&self, t_s: f64) -> Option<&Gains> {
        self.gains
            .iter()
            .rev()
            .find(|(from, _)| *from <= t_s)
            .map(|(_, g)| g)
    }

    /// The plans applied, in order.
    pub fn switches(&self) -> &[Switch] {
        &self.switches
    }

    pub fn dropped(&self) -> PlanDropped {
        self.dropped
    }

    /// The plan as flown (reference and offset programs).
    pub fn flight(&self) -> &FlightPlan {
        &self.flight
    }
}

impl Plan for AgentPlan {
    #[inline]
    fn sample_into(&self, t_s: f64, refs: &mut [RefSample], offsets: &mut [V3]) {
        self.flight.sample_into(t_s, refs, offsets);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn msg() -> PlanMsg {
        PlanMsg {
            fleet: "f".into(),
            seq: 3,
            switch_at_s: 12.5,
            transition_s: 4.0,
            sent_unix_ns: 7,
            mode: FleetMode::Fly,
            reference: ReferenceKind::Sinusoid {
                offset_mps: [0.1, 0.2, 0.3],
                amplitude_mps: [1.0, 0.0, 0.0],
                omega_radps: [0.1, 0.0, 0.0],
                phase_rad: [0.0, 0.5, 0.0],
            },
            offsets_m: vec![V3::new(1.0, 2.0, 3.0), V3::new(-1.0, 0.0, 0.5)],
            gains: None,
        }
    }

    #[test]
    fn every_kind_and_mode_round_trips() {
        for reference in [
            ReferenceKind::Hold,
            ReferenceKind::Constant {
                velocity_mps: [1.0, -2.0, 0.5],
            },
            ReferenceKind::PaperSinusoid,
            msg().reference,
        ] {
            for mode in [FleetMode::Fly, FleetMode::Hold, FleetMode::Land] {
                for gains in [None, Some(Gains::paper())] {
                    let m = PlanMsg {
                        reference: reference.clone(),
                        mode,
                        gains,
                        ..msg()
                    };
                    let bytes = m.encode().unwrap();
                    assert_eq!(PlanMsg::decode(&bytes).unwrap(), m);
                    // The documented length: 41 bytes, the fleet id, the reference's parameters,
                    // the gains, 24 per vehicle.
                    let params = match &m.reference {
                        ReferenceKind::Constant { .. } => 24,
                        ReferenceKind::Sinusoid { .. } => 96,
                        _ => 0,
                    };
                    let g = if gains.is_some() { 80 } else { 0 };
                    assert_eq!(bytes.len(), 41 + 1 + params + g + 24 * 2);
                }
            }
        }
    }

    /// An ask round-trips at its documented length (14 + L bytes); every truncation, a
    /// trailing byte, a wrong magic or version and a bad fleet id are refused; a plan is not
    /// an ask nor an ask a plan.
    #[test]
    fn a_plan_ask_round_trips_and_refuses_bad_input() {
        let a = PlanAsk {
            fleet: "paper".into(),
            seq: 1_798_000_000_123,
            answerer: 3,
        };
        let bytes = a.encode().unwrap();
        assert_eq!(bytes.len(), 14 + 5);
        assert_eq!(PlanAsk::decode(&bytes).unwrap(), a);
        for cut in 0..bytes.len() {
            assert!(
                matches!(
                    PlanAsk::decode(&bytes[..cut]),
                    Err(PlanDecodeError::Truncated { .. })
                ),
                "cut at {cut}"
            );
        }
        let mut long = bytes.clone();
        long.push(0);
        assert_eq!(
            PlanAsk::decode(&long),
            Err(PlanDecodeError::Trailing { extra: 1 })
        );
        let mut v = bytes.clone();
        v[2] = 2;
        assert_eq!(
            PlanAsk::decode(&v),
            Err(PlanDecodeError::Version { got: 2 })
        );
        let mut v = bytes.clone();
        v[5] = b'/';
        assert!(matches!(
            PlanAsk::decode(&v),
            Err(PlanDecodeError::Fleet(_))
        ));
        assert!(matches!(
            PlanAsk::decode(&msg().encode().unwrap()),
            Err(PlanDecodeError::Magic(m)) if m == PLAN_MAGIC
        ));
        assert!(matches!(
            PlanMsg::decode(&bytes),
            Err(PlanDecodeError::Magic(m)) if m == ASK_MAGIC
        ));
        assert!(PlanAsk {
            fleet: "a b".into(),
            ..a
        }
        .encode()
        .is_err());
    }

    /// The plan an agent publishes when asked is its newest, with the gains it flies: its own,
    /// else those of the newest earlier plan that carried gains.
    #[test]
    fn the_newest_plan_carries_the_gains_flown() {
        let flight = crate::plan::FlightPlan::new(
            ReferenceKind::Hold,
            2.5,
            vec!["a".into(), "b".into()],
            vec![V3::zeros(), V3::new(3.0, 0.0, 0.0)],
        )
        .unwrap();
        let mut p = AgentPlan::new("f", flight).unwrap();
        assert_eq!((p.newest_seq(), p.newest_plan()), (None, None));
        let fast = Gains {
            k_d: 2.0 * Gains::paper().k_d,
            ..Gains::paper()
        };
        assert!(p.receive(PlanMsg {
            seq: 3,
            gains: Some(fast),
            ..msg()
        }));
        assert!(p.receive(PlanMsg {
            seq: 4,
            mode: FleetMode::Hold,
            gains: None,
            ..msg()
        }));
        let n = p.newest_plan().unwrap();
        assert_eq!((n.seq, n.mode, n.gains), (4, FleetMode::Hold, Some(fast)));
        assert_eq!(p.newest_seq(), Some(4));
        assert!(!p.receive(PlanMsg { seq: 2, ..msg() }), "older");
        assert_eq!(p.newest_plan().unwrap().seq, 4);
    }

    #[test]
    fn decoding_refuses_bad_input_each_with_its_reason() {
        let good = msg().encode().unwrap();
        let with = |i: usize, b: u8| {
            let mut v = good.clone();
            v[i] = b;
            v
        };
        let err = |b: &[u8]| PlanMsg::decode(b).unwrap_err();
        assert!(matches!(err(&good[..1]), PlanDecodeError::Truncated { .. }));
        assert!(matches!(
            err(&good[..good.len() - 1]),
            PlanDecodeError::Truncated { .. }
        ));
        assert_eq!(err(&with(0, b'X')), PlanDecodeError::Magic(*b"XP"));
        assert_eq!(err(&with(2, 2)), PlanDecodeError::Version { got: 2 });
        assert_eq!(err(&with(3, 3)), PlanDecodeError::Mode(3));
        assert_eq!(err(&with(4, 9)), PlanDecodeError::ReferenceKind(9));
        assert_eq!(err(&with(5, 2)), PlanDecodeError::Flags(2));
        assert!(matches!(err(&with(6, 0)), PlanDecodeError::Fleet(_)));
        assert!(matches!(err(&with(7, b'/')), PlanDecodeError::Fleet(_)));
        let mut long = good.clone();
        long.push(0);
        assert_eq!(err(&long), PlanDecodeError::Trailing { extra: 1 });
        // Fields: magic 2, version, mode, kind, flags, len, "f" = 8 bytes, then seq at 8, switch
        // at 16, transition at 24.
        let mut nan = good.clone();
        nan[16..24].copy_from_slice(&f64::NAN.to_le_bytes());
        assert_eq!(err(&nan), PlanDecodeError::NonFinite("switch_at_s"));
        let mut negative = good.clone();
        negative[24..32].copy_from_slice(&(-1.0f64).to_le_bytes());
        assert_eq!(err(&negative), PlanDecodeError::Transition(-1.0));
        let mut inf_offset = good.clone();
        let at = good.len() - 8;
        inf_offset[at..].copy_from_slice(&f64::INFINITY.to_le_bytes());
        assert_eq!(err(&inf_offset), PlanDecodeError::NonFinite("offset"));
        let bad_gains = PlanMsg {
            gains: Some(Gains {
                k_d: -1.0,
                ..Gains::paper()
            }),
            ..msg()
        };
        assert!(matches!(
            bad_gains.encode().unwrap_err(),
            PlanDecodeError::Gains(_)
        ));
        let mut bytes = PlanMsg {
            gains: Some(Gains::paper()),
            ..msg()
        }
        .encode()
        .unwrap();
        // k_d is the fourth gain, after the 96 bytes of the sinusoid's parameters from 40 on.
        let at = 40 + 96 + 3 * 8;
        bytes[at..at + 8].copy_from_slice(&(-1.0f64).to_le_bytes());
        assert!(matches!(err(&bytes), PlanDecodeError::Gains(_)));
        let none = PlanMsg {
            offsets_m: vec![],
            ..msg()
        };
        assert_eq!(none.encode().unwrap_err(), PlanDecodeError::Vehicles(0));
        let bad_ref = PlanMsg {
            reference: ReferenceKind::Constant {
                velocity_mps: [f64::NAN, 0.0, 0.0],
            },
            ..msg()
        };
        assert_eq!(
            bad_ref.encode().unwrap_err(),
            PlanDecodeError::NonFinite("reference")
        );
        assert!(matches!(
            PlanMsg {
                fleet: "a/b".into(),
                ..msg()
            }
            .encode()
            .unwrap_err(),
            PlanDecodeError::Fleet(_)
        ));
    }

    /// Every truncation is refused as truncated, and corrupted bytes never panic (they decode to
    /// an error or to a message that passes every check).
    #[test]
    fn truncated_or_corrupted_bytes_never_panic() {
        let good = msg().encode().unwrap();
        for n in 0..good.len() {
            assert!(
                matches!(
                    PlanMsg::decode(&good[..n]),
                    Err(PlanDecodeError::Truncated { .. })
                ),
                "{n} bytes"
            );
        }
        let mut rng = 0x9e37_79b9_7f4a_7c15u64;
        let mut next = || {
            rng ^= rng << 13;
            rng ^= rng >> 7;
            rng ^= rng << 17;
            rng
        };
        for _ in 0..20_000 {
            let mut b = good.clone();
            for _ in 0..1 + next() % 4 {
                let i = (next() % b.len() as u64) as usize;
                b[i] = next() as u8;
            }
            if let Ok(m) = PlanMsg::decode(&b) {
                assert_eq!(m.check(), Ok(()));
            }
        }
    }

    fn agent_plan() -> AgentPlan {
        let flight = FlightPlan::new(
            ReferenceKind::Hold,
            2.5,
            vec!["a".into(), "b".into()],
            vec![V3::zeros(), V3::new(3.0, 0.0, 0.0)],
        )
        .unwrap();
        AgentPlan::new("f", flight).unwrap()
    }

    fn offsets_at(p: &AgentPlan, t: f64) -> Vec<V3> {
        let mut refs = vec![RefSample::default(); 2];
        let mut offsets = vec![V3::zeros(); 2];
        p.sample_into(t, &mut refs, &mut offsets);
        offsets
    }

    /// In time or late, a plan takes over at its switch time: the two agents' plans are the same
    /// function of law time from the late one's commit on.
    #[test]
    fn a_plan_applies_at_its_switch_time_whenever_it_arrived() {
        let change = PlanMsg {
            seq: 1,
            switch_at_s: 10.0,
            transition_s: 2.0,
            reference: ReferenceKind::Hold,
            offsets_m: vec![V3::zeros(), V3::new(0.0, 5.0, 0.0)],
            ..msg()
        };
        let (mut early, mut late) = (agent_plan(), agent_plan());
        assert!(early.receive(change.clone()));
        early.advance(9.98, 10.0);
        assert_eq!(offsets_at(&early, 9.99)[1], V3::new(3.0, 0.0, 0.0));
        late.advance(10.5, 10.52);
        assert!(late.receive(change.clone()));
        late.advance(10.52, 10.54);
        for t in [10.52, 11.0, 12.0, 20.0] {
            assert_eq!(offsets_at(&early, t), offsets_at(&late, t), "t = {t}");
        }
        assert_eq!(offsets_at(&early, 20.0)[1], V3::new(0.0, 5.0, 0.0));
        let (e, l) = (early.switches()[0], late.switches()[0]);
        assert_eq!((e.switch_at_s, e.late), (10.0, false));
        assert_eq!(
            (l.switch_at_s, l.late, l.committed_at_s),
            (10.0, true, 10.52)
        );
        // A republication is dropped as old; another fleet's and a wrong length are counted.
        assert!(!late.receive(change.clone()));
        assert!(!late.receive(PlanMsg {
            fleet: "g".into(),
            seq: 9,
            ..change.clone()
        }));
        assert!(!late.receive(PlanMsg {
            seq: 9,
            offsets_m: vec![V3::zeros()],
            ..change.clone()
        }));
        assert!(!late.receive_bytes(b"FP"));
        assert_eq!(
            late.dropped(),
            PlanDropped {
                undecodable: 1,
                other_fleet: 1,
                old: 1,
                wrong_len: 1,
                refused: 0,
            }
        );
    }

    /// A plan changing the offsets while they move is refused, as the centralised plan refuses
    /// it; one that changes only the mode goes through and the blend goes on.
    #[test]
    fn no_new_offsets_while_they_move_but_a_mode_change_goes_through() {
        let mut p = agent_plan();
        let base = PlanMsg {
            reference: ReferenceKind::Hold,
            transition_s: 5.0,
            offsets_m: vec![V3::zeros(), V3::new(0.0, 5.0, 0.0)],
            ..msg()
        };
        p.receive(PlanMsg {
            seq: 1,
            switch_at_s: 10.0,
            ..base.clone()
        });
        p.advance(10.0, 10.02);
        let blend_at_14 = offsets_at(&p, 14.0);
        p.receive(PlanMsg {
            seq: 2,
            switch_at_s: 12.0,
            offsets_m: vec![V3::zeros(), V3::new(9.0, 0.0, 0.0)],
            ..base.clone()
        });
        p.advance(12.0, 12.02);
        assert_eq!(p.dropped().refused, 1);
        p.receive(PlanMsg {
            seq: 3,
            switch_at_s: 13.0,
            mode: FleetMode::Land,
            ..base.clone()
        });
        p.advance(13.0, 13.02);
        assert_eq!(p.dropped().refused, 1);
        assert_eq!(p.mode_at(13.0), FleetMode::Land);
        assert_eq!(offsets_at(&p, 14.0), blend_at_14);
        assert_eq!(offsets_at(&p, 20.0)[1], V3::new(0.0, 5.0, 0.0));
    }

    /// A plan switching before the one applied before it is refused (counted), and the fleet
    /// mode and the gains follow the switches.
    #[test]
    fn plans_switch_in_order_and_carry_the_mode() {
        let mut p = agent_plan();
        let base = PlanMsg {
            reference: ReferenceKind::Hold,
            offsets_m: vec![V3::zeros(), V3::new(3.0, 0.0, 0.0)],
            ..msg()
        };
        p.receive(PlanMsg {
            seq: 1,
            switch_at_s: 5.0,
            mode: FleetMode::Hold,
            gains: Some(Gains {
                k_d: 7.0,
                ..Gains::paper()
            }),
            ..base.clone()
        });
        p.advance(5.0, 5.02);
        p.receive(PlanMsg {
            seq: 2,
            switch_at_s: 4.0,
            mode: FleetMode::Land,
            ..base.clone()
        });
        p.advance(5.02, 5.04);
        assert_eq!(p.dropped().refused, 1);
        assert_eq!(p.mode_at(4.9), FleetMode::Fly);
        assert_eq!(p.mode_at(5.0), FleetMode::Hold);
        assert_eq!(p.switches().len(), 1);
        assert_eq!(p.gains_at(4.9), None);
        assert_eq!(p.gains_at(5.0).map(|g| g.k_d), Some(7.0));
    }
}
