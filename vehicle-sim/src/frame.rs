//! MAVLink framing: encoding messages into a reusable datagram buffer and finding the frames in a
//! received datagram.
//!
//! Encoding uses rust-mavlink's generated payload serialisers (`MessageData::ser`) and writes the
//! MAVLink 2 header and checksum here, so that a frame is appended to the caller's buffer without
//! any allocation. Decoding scans for MAVLink 1 and 2 start bytes, checks length and CRC, and
//! hands the valid frames on; anything else is skipped byte by byte and counted, never fatal.
//! A signed MAVLink 2 frame is handed on with its signature bytes; whether the signature counts
//! is for `signing.rs` to say (a vehicle without a key does not look, as PX4 without a key).

use mavlink::dialects::common::MavMessage;
use mavlink::{calculate_crc, MavlinkVersion, Message, MessageData};

/// Largest MAVLink 2 frame: 10 header + 255 payload + 2 CRC + 13 signature bytes.
pub const MAX_FRAME_LEN: usize = 280;
const V2_HEADER_LEN: usize = 10;
const V1_HEADER_LEN: usize = 6;
const STX_V1: u8 = 0xFE;
const STX_V2: u8 = 0xFD;
const IFLAG_SIGNED: u8 = 0x01;
const SIGNATURE_LEN: usize = 13;

/// Sender and sequence of a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameHeader {
    pub system_id: u8,
    pub component_id: u8,
    pub sequence: u8,
}

/// A frame whose checksum is valid, payload still encoded.
#[derive(Debug, Clone, Copy)]
pub struct RawFrame<'a> {
    pub version: MavlinkVersion,
    pub header: FrameHeader,
    pub message_id: u32,
    /// As received: MAVLink 2 payloads may be truncated (trailing zeros removed).
    pub payload: &'a [u8],
    /// The whole frame, start byte to the end of its signature if it has one.
    pub bytes: &'a [u8],
}

/// What the decoder saw, cumulatively.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RxCounters {
    pub datagrams: u64,
    pub frames: u64,
    pub bad_crc: u64,
    pub truncated: u64,
    pub unknown_id: u64,
    pub junk_bytes: u64,
    /// Frames with a valid CRC whose payload did not decode (bad enum value, ...).
    pub undecodable: u64,
    /// Frames with incompatibility flags this decoder does not understand.
    pub unsupported_flags: u64,
}

impl RxCounters {
    /// Frames or bytes that were dropped as malformed.
    pub fn errors(&self) -> u64 {
        self.bad_crc + self.truncated + self.unknown_id + self.undecodable + self.unsupported_flags
    }

    pub fn add(&mut self, o: &RxCounters) {
        self.datagrams += o.datagrams;
        self.frames += o.frames;
        self.bad_crc += o.bad_crc;
        self.truncated += o.truncated;
        self.unknown_id += o.unknown_id;
        self.junk_bytes += o.junk_bytes;
        self.undecodable += o.undecodable;
        self.unsupported_flags += o.unsupported_flags;
    }
}

/// CRC_EXTRA of a message id, or `None` if the dialect does not know it.
fn extra_crc(message_id: u32) -> Option<u8> {
    let extra = MavMessage::extra_crc(message_id);
    if extra == 0 && MavMessage::default_message_from_id(message_id).is_none() {
        None
    } else {
        Some(extra)
    }
}

/// Calls `on_frame` for each valid frame in `datagram`, counting everything else.
pub fn for_each_frame(
    datagram: &[u8],
    rx: &mut RxCounters,
    mut on_frame: impl FnMut(RawFrame<'_>),
) {
    rx.datagrams += 1;
    let mut i = 0;
    while i < datagram.len() {
        let rest = &datagram[i..];
        let advance = match rest[0] {
            STX_V2 => decode_v2(rest, rx, &mut on_frame),
            STX_V1 => decode_v1(rest, rx, &mut on_frame),
            _ => {
                rx.junk_bytes += 1;
                1
            }
        };
        i += advance;
    }
}

/// Returns how many bytes to advance past the start byte at `buf[0]`.
fn decode_v2(buf: &[u8], rx: &mut RxCounters, on_frame: &mut impl FnMut(RawFrame<'_>)) -> usize {
    if buf.len() < V2_HEADER_LEN + 2 {
        rx.truncated += 1;
        return buf.len();
    }
    let payload_len = buf[1] as usize;
    let incompat = buf[2];
    if incompat & !IFLAG_SIGNED != 0 {
        rx.unsupported_flags += 1;
        return 1;
    }
    let signature = if incompat & IFLAG_SIGNED != 0 {
        SIGNATURE_LEN
    } else {
        0
    };
    let frame_len = V2_HEADER_LEN + payload_len + 2 + signature;
    if buf.len() < frame_len {
        rx.truncated += 1;
        return 1;
    }
    let message_id = u32::from_le_bytes([buf[7], buf[8], buf[9], 0]);
    let Some(extra) = extra_crc(message_id) else {
        rx.unknown_id += 1;
        return 1;
    };
    let crc_at = V2_HEADER_LEN + payload_len;
    let crc = u16::from_le_bytes([buf[crc_at], buf[crc_at + 1]]);
    if calculate_crc(&buf[1..crc_at], extra) != crc {
        rx.bad_crc += 1;
        return 1;
    }
    rx.frames += 1;
    on_frame(RawFrame {
        version: MavlinkVersion::V2,
        header: FrameHeader {
            sequence: buf[4],
            system_id: buf[5],
            component_id: buf[6],
        },
        message_id,
        payload: &buf[V2_HEADER_LEN..crc_at],
        bytes: &buf[..frame_len],
    });
    frame_len
}

fn decode_v1(buf: &[u8], rx: &mut RxCounters, on_frame: &mut impl FnMut(RawFrame<'_>)) -> usize {
    if buf.len() < V1_HEADER_LEN + 2 {
        rx.truncated += 1;
        return buf.len();
    }
    let payload_len = buf[1] as usize;
    let frame_len = V1_HEADER_LEN + payload_len + 2;
    if buf.len() < frame_len {
        rx.truncated += 1;
        return 1;
    }
    let message_id = u32::from(buf[5]);
    let Some(extra) = extra_crc(message_id) else {
        rx.unknown_id += 1;
        return 1;
    };
    let crc_at = V1_HEADER_LEN + payload_len;
    let crc = u16::from_le_bytes([buf[crc_at], buf[crc_at + 1]]);
    if calculate_crc(&buf[1..crc_at], extra) != crc {
        rx.bad_crc += 1;
        return 1;
    }
    rx.frames += 1;
    on_frame(RawFrame {
        version: MavlinkVersion::V1,
        header: FrameHeader {
            sequence: buf[2],
            system_id: buf[3],
            component_id: buf[4],
        },
        message_id,
        payload: &buf[V1_HEADER_LEN..crc_at],
        bytes: &buf[..frame_len],
    });
    frame_len
}

/// Appends one MAVLink 2 frame carrying `msg` to `out`.
pub fn encode<D: MessageData>(out: &mut Vec<u8>, header: FrameHeader, msg: &D) {
    let start = out.len();
    out.resize(start + V2_HEADER_LEN + 255, 0);
    let payload_len = msg.ser(
        MavlinkVersion::V2,
        &mut out[start + V2_HEADER_LEN..start + V2_HEADER_LEN + 255],
    );
    out.truncate(start + V2_HEADER_LEN + payload_len);
    finish_v2(out, start, header, D::ID, payload_len, D::EXTRA_CRC);
}

/// Appends one MAVLink 2 frame with a payload built by hand (for messages whose generated type
/// cannot carry the value, e.g. a COMMAND_ACK for a command id the dialect does not know).
pub fn encode_raw(
    out: &mut Vec<u8>,
    header: FrameHeader,
    message_id: u32,
    extra_crc: u8,
    payload: &[u8],
) {
    let start = out.len();
    out.resize(start + V2_HEADER_LEN, 0);
    let mut len = payload.len().min(255);
    while len > 1 && payload[len - 1] == 0 {
        len -= 1;
    }
    out.extend_from_slice(&payload[..len]);
    finish_v2(out, start, header, message_id, len, extra_crc);
}

fn finish_v2(
    out: &mut Vec<u8>,
    start: usize,
    header: FrameHeader,
    message_id: u32,
    payload_len: usize,
    extra_crc: u8,
) {
    let id = message_id.to_le_bytes();
    out[start..start + V2_HEADER_LEN].copy_from_slice(&[
        STX_V2,
        payload_len as u8,
        0,
        0,
        header.sequence,
        header.system_id,
        header.component_id,
        id[0],
        id[1],
        id[2],
    ]);
    let crc = calculate_crc(&out[start + 1..], extra_crc);
    out.extend_from_slice(&crc.to_le_bytes());
}

/// Decodes the payload of a frame into the typed message.
pub fn parse(frame: &RawFrame<'_>) -> Result<MavMessage, mavlink::error::ParserError> {
    MavMessage::parse(frame.version, frame.message_id, frame.payload)
}

/// The fields of a COMMAND_LONG (76) or COMMAND_INT (75), read by hand so that a command id the
/// dialect does not know still gets an answer (rust-mavlink rejects unknown `MavCmd` values).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CommandFields {
    pub command: u16,
    pub target_system: u8,
    pub target_component: u8,
    /// param1..param7; for COMMAND_INT, x and y are given as their integer values.
    pub params: [f32; 7],
}

pub const COMMAND_INT_ID: u32 = 75;
pub const COMMAND_LONG_ID: u32 = 76;
pub const COMMAND_ACK_ID: u32 = 77;

/// Reads a COMMAND_LONG or COMMAND_INT payload (zero-extended if truncated).
pub fn command_fields(frame: &RawFrame<'_>) -> Option<CommandFields> {
    let mut p = [0u8; 35];
    let n = frame.payload.len().min(p.len());
    p[..n].copy_from_slice(&frame.payload[..n]);
    let f = |at: usize| f32::from_le_bytes([p[at], p[at + 1], p[at + 2], p[at + 3]]);
    let i = |at: usize| i32::from_le_bytes([p[at], p[at + 1], p[at + 2], p[at + 3]]);
    match frame.message_id {
        COMMAND_LONG_ID => Some(CommandFields {
            params: [f(0), f(4), f(8), f(12), f(16), f(20), f(24)],
            command: u16::from_le_bytes([p[28], p[29]]),
            target_system: p[30],
            target_component: p[31],
        }),
        COMMAND_INT_ID => Some(CommandFields {
            params: [f(0), f(4), f(8), f(12), i(16) as f32, i(20) as f32, f(24)],
            command: u16::from_le_bytes([p[28], p[29]]),
            target_system: p[30],
            target_component: p[31],
        }),
        _ => None,
    }
}

/// Appends a COMMAND_ACK with the MAVLink 2 extension fields PX4 fills (target system and
/// component = the commander), built by hand for any command id.
pub fn encode_command_ack(
    out: &mut Vec<u8>,
    header: FrameHeader,
    command: u16,
    result: u8,
    target_system: u8,
    target_component: u8,
) {
    let c = command.to_le_bytes();
    let payload = [
        c[0],
        c[1],
        result,
        0,
        0,
        0,
        0,
        0,
        target_system,
        target_component,
    ];
    encode_raw(
        out,
        header,
        COMMAND_ACK_ID,
        mavlink::dialects::common::COMMAND_ACK_DATA::EXTRA_CRC,
        &payload,
    );
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::common::{MavAutopilot, MavModeFlag, MavState, MavType, HEARTBEAT_DATA};

    fn hb() -> HEARTBEAT_DATA {
        HEARTBEAT_DATA {
            custom_mode: 0x0006_0000,
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
            base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            system_status: MavState::MAV_STATE_STANDBY,
            mavlink_version: 3,
        }
    }

    const H: FrameHeader = FrameHeader {
        system_id: 3,
        component_id: 1,
        sequence: 9,
    };

    #[test]
    fn encoded_frames_are_read_back_by_rust_mavlink() {
        let mut out = Vec::new();
        encode(&mut out, H, &hb());
        let mut reader = mavlink::MavlinkReader::new(&out[..]);
        let (header, msg) = reader
            .read_message::<MavMessage>(MavlinkVersion::V2)
            .unwrap();
        assert_eq!(header.system_id, 3);
        assert_eq!(header.sequence, 9);
        match msg {
            MavMessage::HEARTBEAT(d) => assert_eq!(d.custom_mode, 0x0006_0000),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn decoder_finds_frames_among_garbage_and_counts_the_rest() {
        let mut good = Vec::new();
        encode(&mut good, H, &hb());
        let mut bad_crc = good.clone();
        let last = bad_crc.len() - 1;
        bad_crc[last] ^= 0xFF;
        let mut datagram = vec![0x00, 0x42, STX_V2];
        datagram.extend_from_slice(&bad_crc);
        datagram.extend_from_slice(&good);
        datagram.extend_from_slice(&good[..5]);

        let mut rx = RxCounters::default();
        let mut seen = Vec::new();
        for_each_frame(&datagram, &mut rx, |f| seen.push((f.message_id, f.header)));
        assert_eq!(seen, vec![(0, H)]);
        assert_eq!(rx.frames, 1);
        assert!(rx.bad_crc >= 1);
        assert!(rx.truncated >= 1);
        assert!(rx.junk_bytes >= 2);
    }

    #[test]
    fn random_bytes_never_panic() {
        let mut rng = fastrand::Rng::with_seed(11);
        let mut rx = RxCounters::default();
        for _ in 0..2000 {
            let len = rng.usize(0..600);
            let mut buf: Vec<u8> = (0..len).map(|_| rng.u8(..)).collect();
            if len > 3 && rng.bool() {
                buf[0] = STX_V2;
            }
            for_each_frame(&buf, &mut rx, |f| {
                let _ = parse(&f);
                let _ = command_fields(&f);
            });
        }
        assert_eq!(rx.datagrams, 2000);
    }

    #[test]
    fn command_fields_read_unknown_commands() {
        let mut out = Vec::new();
        let mut payload = [0u8; 33];
        payload[0..4].copy_from_slice(&1.5f32.to_le_bytes());
        payload[28..30].copy_from_slice(&31999u16.to_le_bytes());
        payload[30] = 1;
        payload[31] = 1;
        encode_raw(
            &mut out,
            H,
            COMMAND_LONG_ID,
            mavlink::dialects::common::COMMAND_LONG_DATA::EXTRA_CRC,
            &payload,
        );
        let mut rx = RxCounters::default();
        let mut got = None;
        for_each_frame(&out, &mut rx, |f| got = command_fields(&f));
        let c = got.expect("frame decoded");
        assert_eq!(c.command, 31999);
        assert_eq!(c.params[0], 1.5);
        assert_eq!((c.target_system, c.target_component), (1, 1));
    }

    #[test]
    fn command_ack_for_a_known_command_parses_as_typed_message() {
        let mut out = Vec::new();
        encode_command_ack(&mut out, H, 400, 0, 255, 190);
        let mut rx = RxCounters::default();
        let mut msg = None;
        for_each_frame(&out, &mut rx, |f| msg = Some(parse(&f).unwrap()));
        match msg.unwrap() {
            MavMessage::COMMAND_ACK(a) => {
                assert_eq!(
                    a.command,
                    mavlink::dialects::common::MavCmd::MAV_CMD_COMPONENT_ARM_DISARM
                );
                assert_eq!(
                    a.result,
                    mavlink::dialects::common::MavResult::MAV_RESULT_ACCEPTED
                );
            }
            other => panic!("{other:?}"),
        }
    }
}
