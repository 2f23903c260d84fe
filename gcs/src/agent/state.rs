//! The law-state message of the decentralised mode (docs/design.md, "Decentralised mode"): what
//! vehicle `j` publishes each tick so that its neighbours can evaluate their own law, in a
//! compact, versioned binary form. Pure: no I/O, no clock.
//!
//! What a neighbour's law reads of vehicle `j` (gcs/law `formation.rs`): `ξ_j = p_j − θ_j` in
//! the formation sum of (13) (both modes), and in torque mode also `χ_jᵀ Ω_j` (the coupling of
//! (21)) and `ẑ_j + L_v ξ̃_j` (the formation term of the torque (24)). Nothing else of `j`
//! enters a neighbour's evaluation.
//!
//! Layout, little-endian, version 3:
//!
//! | bytes | field |
//! | --- | --- |
//! | 2 | magic `"FS"` |
//! | 1 | version (3) |
//! | 1 | flags: bit 0 torque terms follow `ξ`, bit 1 the vehicle is in the law, bit 2 the position follows, bit 3 a clock echo follows, bit 4 the plan's sequence number follows, bit 5 the law's internals follow; others 0 |
//! | 1 | exchange within the step, 0..=4 (see below) |
//! | 2 | vehicle index in the formation graph |
//! | 1 | fleet id length `L` (1..=32), then `L` bytes `[A-Za-z0-9_-]` |
//! | 8 | sequence number, u64: the step (tick) the message belongs to |
//! | 8 | law time `t_s`, f64 |
//! | 8 | sender's clock at publication, ns since the UNIX epoch, u64 (latency, not the law) |
//! | 24 | `ξ_j`, 3 × f64 |
//! | 48 | torque mode only: `χ_jᵀ Ω_j`, then `ẑ_j + L_v ξ̃_j`, 3 × f64 each |
//! | 24 | flag bit 2: the vehicle's position `p_j`, NED, 3 × f64 (for the operator's station) |
//! | 18 | flag bit 3: a clock echo: the echoed vehicle's index (u16), the `sent_unix_ns` of its message (u64), and when this sender received it by its own clock (u64, ns) |
//! | 8 | flag bit 4: the sequence number of the newest plan the vehicle has (u64) |
//! | 80 | flag bit 5: the law's internals for the station: thrust (f64, N), body-rate setpoint, velocity estimate, disturbance estimate (3 × f64 each) |
//!
//! 56 + L bytes in rate mode, 104 + L in torque mode, plus 24 with the position, 18 with an
//! echo, 8 with the plan's sequence number and 80 with the internals. Decoding refuses anything else: a wrong magic or version, unknown flags, an exchange
//! above 4, a truncated or over-long buffer, a non-finite number.
//!
//! Version 2 added the position and the echo, version 3 the plan's sequence number; an older
//! receiver refuses them by version, with its own error, not as garbage: every agent and the
//! station of a fleet run one build.
//!
//! The plan's sequence number tells who lacks the fleet's newest plan: a restarted station or
//! agent that hears a higher one than its own asks for that plan, and whoever has it answers
//! (docs/design.md §19.4, [`super::plan::PlanAsk`]).
//!
//! The position is not the law's (a neighbour's law reads only `ξ`): it is what the station
//! shows, as are the internals (an agent sends them in one state of every
//! [`INTERNALS_EVERY`], so that they cost the neighbours little). The echo is the clock offset estimation's (docs/design.md §17.2): with the four
//! times of a round trip, the echoed vehicle learns its offset to this one.
//!
//! A rate-mode step of the formation is one RK4 over every vehicle, and each of its stages reads
//! the neighbours' `ξ` of the same stage (gcs-law `FormationLaw::begin_vehicle_step`): a vehicle
//! publishes five messages per step, exchange 0 to 3 the `ξ` of RK4 stage 1 to 4 (exchange 0 is
//! `p − θ` at the tick, the vehicle's state for anyone watching), exchange 4 that of the new
//! state. Law time, then `(seq, exchange)`, orders a vehicle's messages (a restarted sender
//! counts its steps from 0 again).

use nalgebra::Vector3;

type V3 = Vector3<f64>;

/// The first bytes of every message.
pub const MAGIC: [u8; 2] = *b"FS";
/// The layout this module writes and reads.
pub const VERSION: u8 = 3;
/// The longest fleet id, bytes.
pub const FLEET_MAX_LEN: usize = 32;

const FLAG_TORQUE: u8 = 1;
const FLAG_ACTIVE: u8 = 2;
const FLAG_POSITION: u8 = 4;
const FLAG_ECHO: u8 = 8;
const FLAG_PLAN: u8 = 16;
const FLAG_INTERNALS: u8 = 32;
const KNOWN_FLAGS: u8 =
    FLAG_TORQUE | FLAG_ACTIVE | FLAG_POSITION | FLAG_ECHO | FLAG_PLAN | FLAG_INTERNALS;
/// An agent in the law sends its internals in the state of every this many steps: 5 Hz at the
/// law's 50 Hz, the station's history rate (docs/api.md §4).
pub const INTERNALS_EVERY: u64 = 10;
/// Bytes before the fleet id.
const HEAD_LEN: usize = 8;
/// Exchanges per step: the largest `exchange` is one less.
pub const EXCHANGES: u8 = 5;
/// Bytes after the fleet id in rate mode: sequence, law time, clock, `ξ`.
const BODY_LEN: usize = 8 + 8 + 8 + 24;
const TORQUE_LEN: usize = 48;
const POSITION_LEN: usize = 24;
const ECHO_LEN: usize = 2 + 8 + 8;
const PLAN_LEN: usize = 8;
const INTERNALS_LEN: usize = 80;

/// What the law computed for the vehicle at its last step, for the station to show (no
/// neighbour's law reads it).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Internals {
    /// The law's thrust, N (before the autopilot's limits).
    pub thrust_n: f64,
    /// The law's body-rate setpoint, rad/s (before the limits).
    pub rate_sp_radps: V3,
    /// The law's own velocity estimate, m/s (from its states, never a velocity field).
    pub v_est_mps: V3,
    /// The disturbance estimate the law compensates, m/s² (zero without one).
    pub d_comp_mps2: V3,
}

/// One received message handed back to its sender with the time it arrived: the round trip
/// that clock offset estimation needs (gcs/src/agent/clock.rs).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ClockEcho {
    /// The vehicle whose message this echoes.
    pub peer: u16,
    /// That message's `sent_unix_ns`, by the peer's clock.
    pub peer_sent_ns: u64,
    /// When this sender received it, by its own clock, ns since the UNIX epoch.
    pub received_ns: u64,
}

/// The neighbour terms only torque mode needs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TorqueTerms {
    /// `χ_jᵀ Ω_j`, the coupling term of (21).
    pub chi_t_omega: V3,
    /// `ẑ_j + L_v ξ̃_j`, the formation term of the torque (24).
    pub z_lv: V3,
}

/// One vehicle's law state as its neighbours receive it.
#[derive(Debug, Clone, PartialEq)]
pub struct LawState {
    pub fleet: String,
    /// The vehicle's index in the formation graph.
    pub vehicle: u16,
    /// The step (tick) of the vehicle's law this state belongs to.
    pub seq: u64,
    /// Which of the step's [`EXCHANGES`] this is.
    pub exchange: u8,
    /// Law time of the state, s.
    pub law_time_s: f64,
    /// Sender's clock when it published, ns since the UNIX epoch.
    pub sent_unix_ns: u64,
    /// Whether the vehicle is in the law: a neighbour that is not is left out of the sums, as
    /// the centralised law leaves out an inactive vehicle.
    pub active: bool,
    /// `ξ_j = p_j − θ_j`, m.
    pub xi_m: V3,
    /// Present in torque mode.
    pub torque: Option<TorqueTerms>,
    /// The vehicle's position, NED, m: for the station to show, not for the law.
    pub position_m: Option<V3>,
    /// A neighbour's message echoed back, for the clock offset estimation.
    pub echo: Option<ClockEcho>,
    /// The sequence number of the newest plan the vehicle has (`None`: it flies the
    /// configuration's plan, no plan received).
    pub plan_seq: Option<u64>,
    /// The law's internals, for the station (see [`INTERNALS_EVERY`]).
    pub internals: Option<Internals>,
}

/// Why a buffer is not a law-state message.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DecodeError {
    #[error("truncated: {got} bytes, at least {need} needed")]
    Truncated { need: usize, got: usize },
    #[error("not a law-state message (magic {0:02x?})")]
    Magic([u8; 2]),
    #[error("law-state version {got} (this build reads {VERSION})")]
    Version { got: u8 },
    #[error("unknown flags {0:#04x}")]
    Flags(u8),
    #[error("exchange {0} (a step has {EXCHANGES}, numbered from 0)")]
    Exchange(u8),
    #[error("fleet id: {0}")]
    Fleet(FleetError),
    #[error("{0} is not finite")]
    NonFinite(&'static str),
    #[error("{extra} bytes after the message")]
    Trailing { extra: usize },
}

/// Why a fleet id or vehicle name cannot name a key.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum FleetError {
    #[error("must be 1 to {FLEET_MAX_LEN} bytes, is {0}")]
    Length(usize),
    #[error("{0:?}: only letters, digits, '_' and '-' are allowed")]
    Chars(String),
}

/// Checks that `id` can be one chunk of a key expression: non-empty, at most
/// [`FLEET_MAX_LEN`] bytes, no `/`, wildcard or other special character.
pub fn check_id(id: &str) -> Result<(), FleetError> {
    if id.is_empty() || id.len() > FLEET_MAX_LEN {
        return Err(FleetError::Length(id.len()));
    }
    if !id
        .bytes()
        .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-')
    {
        return Err(FleetError::Chars(id.to_string()));
    }
    Ok(())
}

/// The key vehicle `vehicle` of fleet `fleet` publishes its state on.
pub fn state_key(fleet: &str, vehicle: &str) -> Result<String, FleetError> {
    check_id(fleet)?;
    check_id(vehicle)?;
    Ok(format!("formation/{fleet}/{vehicle}/state"))
}

/// The key expression matching every vehicle's state of `fleet`.
pub fn fleet_states_key(fleet: &str) -> Result<String, FleetError> {
    check_id(fleet)?;
    Ok(format!("formation/{fleet}/*/state"))
}

impl LawState {
    /// The encoded length of this message.
    pub fn encoded_len(&self) -> usize {
        HEAD_LEN
            + self.fleet.len()
            + BODY_LEN
            + if self.torque.is_some() { TORQUE_LEN } else { 0 }
            + if self.position_m.is_some() {
                POSITION_LEN
            } else {
                0
            }
            + if self.echo.is_some() { ECHO_LEN } else { 0 }
            + if self.plan_seq.is_some() { PLAN_LEN } else { 0 }
            + if self.internals.is_some() {
                INTERNALS_LEN
            } else {
                0
            }
    }

    /// Appends the message to `out`. Refuses what the receiver would refuse, so that a sender
    /// never publishes a message its neighbours drop.
    pub fn encode_into(&self, out: &mut Vec<u8>) -> Result<(), EncodeError> {
        check_id(&self.fleet).map_err(EncodeError::Fleet)?;
        if self.exchange >= EXCHANGES {
            return Err(EncodeError::Exchange(self.exchange));
        }
        self.check_finite().map_err(EncodeError::NonFinite)?;
        out.reserve(self.encoded_len());
        out.extend_from_slice(&MAGIC);
        out.push(VERSION);
        let mut flags = 0;
        if self.torque.is_some() {
            flags |= FLAG_TORQUE;
        }
        if self.active {
            flags |= FLAG_ACTIVE;
        }
        if self.position_m.is_some() {
            flags |= FLAG_POSITION;
        }
        if self.echo.is_some() {
            flags |= FLAG_ECHO;
        }
        if self.plan_seq.is_some() {
            flags |= FLAG_PLAN;
        }
        if self.internals.is_some() {
            flags |= FLAG_INTERNALS;
        }
        out.push(flags);
        out.push(self.exchange);
        out.extend_from_slice(&self.vehicle.to_le_bytes());
        // check_id bounds the length by FLEET_MAX_LEN, which fits a byte.
        out.push(self.fleet.len() as u8);
        out.extend_from_slice(self.fleet.as_bytes());
        out.extend_from_slice(&self.seq.to_le_bytes());
        out.extend_from_slice(&self.law_time_s.to_le_bytes());
        out.extend_from_slice(&self.sent_unix_ns.to_le_bytes());
        put_v3(out, &self.xi_m);
        if let Some(t) = &self.torque {
            put_v3(out, &t.chi_t_omega);
            put_v3(out, &t.z_lv);
        }
        if let Some(p) = &self.position_m {
            put_v3(out, p);
        }
        if let Some(e) = &self.echo {
            out.extend_from_slice(&e.peer.to_le_bytes());
            out.extend_from_slice(&e.peer_sent_ns.to_le_bytes());
            out.extend_from_slice(&e.received_ns.to_le_bytes());
        }
        if let Some(seq) = self.plan_seq {
            out.extend_from_slice(&seq.to_le_bytes());
        }
        if let Some(i) = &self.internals {
            out.extend_from_slice(&i.thrust_n.to_le_bytes());
            put_v3(out, &i.rate_sp_radps);
            put_v3(out, &i.v_est_mps);
            put_v3(out, &i.d_comp_mps2);
        }
        Ok(())
    }

    pub fn encode(&self) -> Result<Vec<u8>, EncodeError> {
        let mut out = Vec::with_capacity(self.encoded_len());
        self.encode_into(&mut out)?;
        Ok(out)
    }

    /// Decodes one message that fills `buf` exactly.
    pub fn decode(buf: &[u8]) -> Result<Self, DecodeError> {
        let mut r = Reader { buf, at: 0 };
        let magic = [r.u8()?, r.u8()?];
        if magic != MAGIC {
            return Err(DecodeError::Magic(magic));
        }
        let version = r.u8()?;
        if version != VERSION {
            return Err(DecodeError::Version { got: version });
        }
        let flags = r.u8()?;
        if flags & !KNOWN_FLAGS != 0 {
            return Err(DecodeError::Flags(flags));
        }
        let exchange = r.u8()?;
        if exchange >= EXCHANGES {
            return Err(DecodeError::Exchange(exchange));
        }
        let vehicle = u16::from_le_bytes(r.take::<2>()?);
        let fleet_len = r.u8()? as usize;
        let fleet_bytes = r.slice(fleet_len)?;
        let fleet = std::str::from_utf8(fleet_bytes)
            .map_err(|_| {
                DecodeError::Fleet(FleetError::Chars(
                    String::from_utf8_lossy(fleet_bytes).into(),
                ))
            })?
            .to_string();
        check_id(&fleet).map_err(DecodeError::Fleet)?;
        let seq = u64::from_le_bytes(r.take::<8>()?);
        let law_time_s = f64::from_le_bytes(r.take::<8>()?);
        let sent_unix_ns = u64::from_le_bytes(r.take::<8>()?);
        let xi_m = r.v3()?;
        let torque = if flags & FLAG_TORQUE != 0 {
            Some(TorqueTerms {
                chi_t_omega: r.v3()?,
                z_lv: r.v3()?,
            })
        } else {
            None
        };
        let position_m = if flags & FLAG_POSITION != 0 {
            Some(r.v3()?)
        } else {
            None
        };
        let echo = if flags & FLAG_ECHO != 0 {
            Some(ClockEcho {
                peer: u16::from_le_bytes(r.take::<2>()?),
                peer_sent_ns: u64::from_le_bytes(r.take::<8>()?),
                received_ns: u64::from_le_bytes(r.take::<8>()?),
            })
        } else {
            None
        };
        let plan_seq = (flags & FLAG_PLAN != 0)
            .then(|| r.take::<8>().map(u64::from_le_bytes))
            .transpose()?;
        let internals = if flags & FLAG_INTERNALS != 0 {
            Some(Internals {
                thrust_n: f64::from_le_bytes(r.take::<8>()?),
                rate_sp_radps: r.v3()?,
                v_est_mps: r.v3()?,
                d_comp_mps2: r.v3()?,
            })
        } else {
            None
        };
        if r.at != buf.len() {
            return Err(DecodeError::Trailing {
                extra: buf.len() - r.at,
            });
        }
        let msg = Self {
            fleet,
            vehicle,
            seq,
            exchange,
            law_time_s,
            sent_unix_ns,
            active: flags & FLAG_ACTIVE != 0,
            xi_m,
            torque,
            position_m,
            echo,
            plan_seq,
            internals,
        };
        msg.check_finite().map_err(DecodeError::NonFinite)?;
        Ok(msg)
    }

    fn check_finite(&self) -> Result<(), &'static str> {
        let finite = |v: &V3| v.iter().all(|x| x.is_finite());
        if !self.law_time_s.is_finite() {
            return Err("law time");
        }
        if !finite(&self.xi_m) {
            return Err("ξ");
        }
        if self.position_m.as_ref().is_some_and(|p| !finite(p)) {
            return Err("position");
        }
        if let Some(t) = &self.torque {
            if !finite(&t.chi_t_omega) {
                return Err("χᵀΩ");
            }
            if !finite(&t.z_lv) {
                return Err("ẑ + L_v ξ̃");
            }
        }
        if let Some(i) = &self.internals {
            if !(i.thrust_n.is_finite()
                && finite(&i.rate_sp_radps)
                && finite(&i.v_est_mps)
                && finite(&i.d_comp_mps2))
            {
                return Err("internals");
            }
        }
        Ok(())
    }
}

/// Why a state cannot be encoded.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EncodeError {
    #[error("fleet id: {0}")]
    Fleet(FleetError),
    #[error("{0} is not finite")]
    NonFinite(&'static str),
    #[error("exchange {0} (a step has {EXCHANGES}, numbered from 0)")]
    Exchange(u8),
}

fn put_v3(out: &mut Vec<u8>, v: &V3) {
    for x in v.iter() {
        out.extend_from_slice(&x.to_le_bytes());
    }
}

struct Reader<'a> {
    buf: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    fn slice(&mut self, n: usize) -> Result<&'a [u8], DecodeError> {
        let end = self.at + n;
        if end > self.buf.len() {
            return Err(DecodeError::Truncated {
                need: end,
                got: self.buf.len(),
            });
        }
        let s = &self.buf[self.at..end];
        self.at = end;
        Ok(s)
    }

    fn take<const N: usize>(&mut self) -> Result<[u8; N], DecodeError> {
        let mut a = [0; N];
        a.copy_from_slice(self.slice(N)?);
        Ok(a)
    }

    fn u8(&mut self) -> Result<u8, DecodeError> {
        Ok(self.take::<1>()?[0])
    }

    fn v3(&mut self) -> Result<V3, DecodeError> {
        let mut v = V3::zeros();
        for x in v.iter_mut() {
            *x = f64::from_le_bytes(self.take::<8>()?);
        }
        Ok(v)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rate_msg() -> LawState {
        LawState {
            fleet: "paper".into(),
            vehicle: 3,
            seq: 41,
            exchange: 3,
            law_time_s: 12.34,
            sent_unix_ns: 1_798_000_000_123_456_789,
            active: true,
            xi_m: V3::new(1.5, -2.25, -10.0),
            torque: None,
            position_m: None,
            echo: None,
            plan_seq: None,
            internals: None,
        }
    }

    /// Every optional part at once: torque terms, the position, an echo, the plan and the
    /// internals.
    fn full_msg() -> LawState {
        LawState {
            position_m: Some(V3::new(3.0, -4.5, -9.75)),
            echo: Some(ClockEcho {
                peer: 2,
                peer_sent_ns: 1_798_000_000_100_000_000,
                received_ns: 1_798_000_000_101_234_567,
            }),
            plan_seq: Some(1_798_000_000_000),
            internals: Some(Internals {
                thrust_n: 14.7,
                rate_sp_radps: V3::new(0.1, -0.2, 0.05),
                v_est_mps: V3::new(1.0, 0.5, -0.1),
                d_comp_mps2: V3::new(0.3, 0.0, -0.2),
            }),
            ..torque_msg()
        }
    }

    fn torque_msg() -> LawState {
        LawState {
            torque: Some(TorqueTerms {
                chi_t_omega: V3::new(0.1, -0.2, 0.3),
                z_lv: V3::new(-4.0, 5.0, 6e-9),
            }),
            active: false,
            ..rate_msg()
        }
    }

    #[test]
    fn both_modes_round_trip_to_the_bit_at_their_documented_length() {
        let with_position = LawState {
            position_m: Some(V3::new(1.0, 2.0, -3.0)),
            ..rate_msg()
        };
        for (m, len) in [
            (rate_msg(), 56 + 5),
            (torque_msg(), 104 + 5),
            (with_position, 56 + 5 + 24),
            (full_msg(), 104 + 5 + 24 + 18 + 8 + 80),
        ] {
            let bytes = m.encode().unwrap();
            assert_eq!(bytes.len(), len);
            assert_eq!(bytes.len(), m.encoded_len());
            assert_eq!(LawState::decode(&bytes).unwrap(), m);
        }
    }

    #[test]
    fn every_truncation_is_refused_as_truncated() {
        for m in [rate_msg(), torque_msg(), full_msg()] {
            let bytes = m.encode().unwrap();
            for cut in 0..bytes.len() {
                match LawState::decode(&bytes[..cut]) {
                    Err(DecodeError::Truncated { got, .. }) => assert_eq!(got, cut),
                    other => panic!("cut at {cut}: {other:?}"),
                }
            }
        }
    }

    #[test]
    fn trailing_bytes_are_refused() {
        let mut bytes = rate_msg().encode().unwrap();
        bytes.push(0);
        assert_eq!(
            LawState::decode(&bytes),
            Err(DecodeError::Trailing { extra: 1 })
        );
    }

    #[test]
    fn wrong_magic_version_and_flags_are_refused_by_name() {
        let good = rate_msg().encode().unwrap();
        let mut b = good.clone();
        b[0] = b'X';
        assert_eq!(LawState::decode(&b), Err(DecodeError::Magic(*b"XS")));
        let mut b = good.clone();
        b[2] = 1;
        let e = LawState::decode(&b).unwrap_err();
        assert_eq!(e, DecodeError::Version { got: 1 });
        assert_eq!(e.to_string(), "law-state version 1 (this build reads 3)");
        let mut b = good.clone();
        b[3] |= 0x80;
        assert!(matches!(LawState::decode(&b), Err(DecodeError::Flags(_))));
        let mut b = good;
        b[4] = EXCHANGES;
        assert_eq!(LawState::decode(&b), Err(DecodeError::Exchange(5)));
        let mut m = rate_msg();
        m.exchange = EXCHANGES;
        assert_eq!(m.encode(), Err(EncodeError::Exchange(5)));
    }

    /// A NaN or infinity in any number field is refused on decode, and never encoded.
    #[test]
    fn non_finite_numbers_are_refused_both_ways() {
        let bytes = torque_msg().encode().unwrap();
        let fleet_end = HEAD_LEN + 5;
        // Law time, then the nine vector components.
        let offsets = std::iter::once(fleet_end + 8).chain((0..9).map(|i| fleet_end + 24 + 8 * i));
        for at in offsets {
            for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
                let mut b = bytes.clone();
                b[at..at + 8].copy_from_slice(&bad.to_le_bytes());
                assert!(
                    matches!(LawState::decode(&b), Err(DecodeError::NonFinite(_))),
                    "offset {at}"
                );
            }
        }
        let mut m = rate_msg();
        m.xi_m.y = f64::NAN;
        assert_eq!(m.encode(), Err(EncodeError::NonFinite("ξ")));
        let full = full_msg().encode().unwrap();
        let position_at = fleet_end + 24 + 24 + 48;
        for i in 0..3 {
            let mut b = full.clone();
            let at = position_at + 8 * i;
            b[at..at + 8].copy_from_slice(&f64::NAN.to_le_bytes());
            assert_eq!(
                LawState::decode(&b),
                Err(DecodeError::NonFinite("position"))
            );
        }
        let mut m = full_msg();
        m.position_m = Some(V3::new(0.0, f64::INFINITY, 0.0));
        assert_eq!(m.encode(), Err(EncodeError::NonFinite("position")));
        // The internals: the last 80 bytes, ten numbers.
        for i in 0..10 {
            let mut b = full.clone();
            let at = full.len() - 80 + 8 * i;
            b[at..at + 8].copy_from_slice(&f64::NAN.to_le_bytes());
            assert_eq!(
                LawState::decode(&b),
                Err(DecodeError::NonFinite("internals")),
                "internals number {i}"
            );
        }
        let mut m = full_msg();
        m.internals.as_mut().unwrap().v_est_mps.z = f64::NAN;
        assert_eq!(m.encode(), Err(EncodeError::NonFinite("internals")));
    }

    #[test]
    fn fleet_ids_and_keys_accept_only_one_plain_key_chunk() {
        assert_eq!(
            state_key("paper", "uav1").unwrap(),
            "formation/paper/uav1/state"
        );
        assert_eq!(
            fleet_states_key("paper").unwrap(),
            "formation/paper/*/state"
        );
        for bad in ["", "a/b", "*", "a b", "x$", &"f".repeat(33)] {
            assert!(check_id(bad).is_err(), "{bad:?}");
            assert!(state_key("paper", bad).is_err(), "{bad:?}");
        }
        let mut m = rate_msg();
        m.fleet = "a/b".into();
        assert!(matches!(m.encode(), Err(EncodeError::Fleet(_))));
        // A fleet id that is not UTF-8 or not a plain chunk is refused on decode too.
        let mut b = rate_msg().encode().unwrap();
        b[HEAD_LEN] = b'/';
        assert!(matches!(LawState::decode(&b), Err(DecodeError::Fleet(_))));
        b[HEAD_LEN] = 0xff;
        assert!(matches!(LawState::decode(&b), Err(DecodeError::Fleet(_))));
        let mut b = rate_msg().encode().unwrap();
        b[HEAD_LEN - 1] = 0;
        assert!(LawState::decode(&b).is_err());
    }

    /// Arbitrary bytes never panic the decoder (the fuzz-style sweep the receiver relies on).
    #[test]
    fn corrupted_bytes_never_panic() {
        let good = full_msg().encode().unwrap();
        let mut x: u64 = 0x9e37_79b9_7f4a_7c15;
        for _ in 0..20_000 {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            let mut b = good.clone();
            let at = (x as usize) % b.len();
            b[at] ^= (x >> 32) as u8 | 1;
            let _ = LawState::decode(&b);
            let _ = LawState::decode(&b[..(x as usize >> 8) % b.len()]);
        }
    }
}
