//! MAVLink frames on a UDP datagram: splitting a datagram into frames, checking each one, and
//! encoding outgoing messages. Kept apart from the sockets so that every way a frame can be bad
//! (garbage, truncation, bad CRC, unknown id, bad payload) is seen, counted and tested here.

use mavlink::dialects::common::MavMessage;
use mavlink::{MAVLinkV1MessageRaw, MAVLinkV2MessageRaw, MavHeader, MavlinkVersion, Message};

const STX_V1: u8 = 0xFE;
const STX_V2: u8 = 0xFD;
const V2_HEADER_LEN: usize = 10;
const V1_HEADER_LEN: usize = 6;
const CRC_LEN: usize = 2;
const SIGNATURE_LEN: usize = 13;
const IFLAG_SIGNED: u8 = 0x01;

/// A decoded frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    pub header: MavHeader,
    pub msg: MavMessage,
    pub version: MavlinkVersion,
}

/// Why bytes of a datagram did not become a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum FrameError {
    #[error("{0} bytes outside any frame")]
    Garbage(usize),
    #[error("frame truncated: needs {needed} bytes, {available} left")]
    Truncated { needed: usize, available: usize },
    #[error("bad CRC on message id {0}")]
    BadCrc(u32),
    #[error("unknown message id {0}")]
    UnknownMessage(u32),
    /// The frame is intact (its CRC, which covers the message's definition, is good) but a
    /// field holds a value the common dialect cannot represent: PX4 v1.15 numbers
    /// CURRENT_MODE's standard modes as an older MAVLink did (its TAKEOFF is 9, unknown here).
    #[error("payload of message id {0} holds a value the common dialect does not know")]
    BadPayload(u32),
    #[error("unsupported MAVLink 2 incompatibility flags {0:#04x}")]
    UnsupportedFlags(u8),
    /// An intact MAVLink 1 frame whose payload is shorter than its message: MAVLink 1 never
    /// truncates, so the missing fields would be read as zeros (a LOCAL_POSITION_NED of 4
    /// bytes would be a position at the origin). The MAVLink C library refuses it too
    /// (`MAVLINK_CHECK_MESSAGE_LENGTH`). Found by fuzzing (fuzz/README.md).
    #[error("MAVLink 1 message id {id} with {len} payload bytes, shorter than its {needed}")]
    ShortV1Payload { id: u32, len: usize, needed: usize },
}

/// Splits `datagram` into frames, calling `on` with each decoded frame and its exact bytes, or
/// with the reason bytes were skipped. Never panics, whatever the input.
pub fn parse_datagram(datagram: &[u8], mut on: impl FnMut(Result<(Frame, &[u8]), FrameError>)) {
    let mut i = 0;
    while i < datagram.len() {
        let start = match datagram[i..]
            .iter()
            .position(|&b| b == STX_V2 || b == STX_V1)
        {
            Some(off) => i + off,
            None => {
                on(Err(FrameError::Garbage(datagram.len() - i)));
                return;
            }
        };
        if start > i {
            on(Err(FrameError::Garbage(start - i)));
        }
        let rest = &datagram[start..];
        let v2 = rest[0] == STX_V2;
        let header_len = if v2 { V2_HEADER_LEN } else { V1_HEADER_LEN };
        if rest.len() < 3 {
            on(Err(FrameError::Truncated {
                needed: header_len,
                available: rest.len(),
            }));
            return;
        }
        let payload_len = rest[1] as usize;
        let signed = v2 && rest[2] & IFLAG_SIGNED != 0;
        if v2 && rest[2] & !IFLAG_SIGNED != 0 {
            on(Err(FrameError::UnsupportedFlags(rest[2])));
            i = start + 1;
            continue;
        }
        let frame_len = header_len + payload_len + CRC_LEN + if signed { SIGNATURE_LEN } else { 0 };
        if rest.len() < frame_len {
            // A truncated frame may hide a real one after a stray magic byte: resynchronise
            // one byte later rather than dropping the rest of the datagram.
            on(Err(FrameError::Truncated {
                needed: frame_len,
                available: rest.len(),
            }));
            i = start + 1;
            continue;
        }
        let bytes = &rest[..frame_len];
        match if v2 {
            decode_v2(bytes)
        } else {
            decode_v1(bytes)
        } {
            Ok(frame) => {
                on(Ok((frame, bytes)));
                i = start + frame_len;
            }
            // An intact frame whose payload does not decode still has a trustworthy length:
            // skip it whole rather than scan its payload for frames.
            Err(e @ (FrameError::BadPayload(_) | FrameError::ShortV1Payload { .. })) => {
                on(Err(e));
                i = start + frame_len;
            }
            Err(e) => {
                on(Err(e));
                i = start + 1;
            }
        }
    }
}

/// Decodes the one frame that `bytes` starts with (a `.tlog` record's frame, which no datagram
/// delimits): the frame and its length, or why there is none there.
pub fn parse_frame_at(bytes: &[u8]) -> Result<(Frame, usize), FrameError> {
    let Some(&stx) = bytes.first() else {
        return Err(FrameError::Truncated {
            needed: 1,
            available: 0,
        });
    };
    if stx != STX_V2 && stx != STX_V1 {
        return Err(FrameError::Garbage(1));
    }
    let v2 = stx == STX_V2;
    let header_len = if v2 { V2_HEADER_LEN } else { V1_HEADER_LEN };
    if bytes.len() < 3 {
        return Err(FrameError::Truncated {
            needed: header_len,
            available: bytes.len(),
        });
    }
    if v2 && bytes[2] & !IFLAG_SIGNED != 0 {
        return Err(FrameError::UnsupportedFlags(bytes[2]));
    }
    let signed = v2 && bytes[2] & IFLAG_SIGNED != 0;
    let frame_len =
        header_len + bytes[1] as usize + CRC_LEN + if signed { SIGNATURE_LEN } else { 0 };
    if bytes.len() < frame_len {
        return Err(FrameError::Truncated {
            needed: frame_len,
            available: bytes.len(),
        });
    }
    let bytes = &bytes[..frame_len];
    let frame = if v2 {
        decode_v2(bytes)
    } else {
        decode_v1(bytes)
    }?;
    Ok((frame, frame_len))
}

/// The length a frame starting `bytes` declares (its header read, nothing checked), if the
/// header is there.
pub fn declared_frame_len(bytes: &[u8]) -> Option<usize> {
    let v2 = match *bytes.first()? {
        STX_V2 => true,
        STX_V1 => false,
        _ => return None,
    };
    let len = *bytes.get(1)? as usize;
    let signed = v2 && bytes.get(2)? & IFLAG_SIGNED != 0;
    let header_len = if v2 { V2_HEADER_LEN } else { V1_HEADER_LEN };
    Some(header_len + len + CRC_LEN + if signed { SIGNATURE_LEN } else { 0 })
}

fn decode_v2(bytes: &[u8]) -> Result<Frame, FrameError> {
    let mut raw = MAVLinkV2MessageRaw::new();
    raw.as_mut_slice()[..bytes.len()].copy_from_slice(bytes);
    let msgid = raw.message_id();
    if !raw.has_valid_crc::<MavMessage>() {
        return Err(crc_failure(msgid));
    }
    let msg = parse_payload(MavlinkVersion::V2, msgid, raw.payload())?;
    Ok(Frame {
        header: MavHeader {
            system_id: raw.system_id(),
            component_id: raw.component_id(),
            sequence: raw.sequence(),
        },
        msg,
        version: MavlinkVersion::V2,
    })
}

fn decode_v1(bytes: &[u8]) -> Result<Frame, FrameError> {
    let mut raw = MAVLinkV1MessageRaw::new();
    raw.as_mut_slice()[..bytes.len()].copy_from_slice(bytes);
    let msgid = raw.message_id() as u32;
    if !raw.has_valid_crc::<MavMessage>() {
        return Err(crc_failure(msgid));
    }
    let needed = v1_payload_len(msgid);
    if raw.payload().len() < needed {
        return Err(FrameError::ShortV1Payload {
            id: msgid,
            len: raw.payload().len(),
            needed,
        });
    }
    let msg = parse_payload(MavlinkVersion::V1, msgid, raw.payload())?;
    Ok(Frame {
        header: MavHeader {
            system_id: raw.system_id() as u32,
            component_id: raw.component_id(),
            sequence: raw.sequence(),
        },
        msg,
        version: MavlinkVersion::V1,
    })
}

/// The MAVLink 1 payload length of a known message id (its fields without the MAVLink 2
/// extensions): what rust-mavlink's encoder writes for it, which never truncates in MAVLink 1.
fn v1_payload_len(msgid: u32) -> usize {
    MavMessage::default_message_from_id(msgid).map_or(0, |m| {
        let mut buf = [0u8; 255];
        m.ser(MavlinkVersion::V1, &mut buf)
    })
}

/// A frame whose CRC does not check: for an id this dialect does not know, the CRC cannot check
/// (its CRC_EXTRA is unknown), so that is what it is reported as.
fn crc_failure(msgid: u32) -> FrameError {
    if MavMessage::default_message_from_id(msgid).is_none() {
        FrameError::UnknownMessage(msgid)
    } else {
        FrameError::BadCrc(msgid)
    }
}

fn parse_payload(
    version: MavlinkVersion,
    msgid: u32,
    payload: &[u8],
) -> Result<MavMessage, FrameError> {
    MavMessage::parse(version, msgid, payload).map_err(|e| match e {
        mavlink::error::ParserError::UnknownMessage { .. } => FrameError::UnknownMessage(msgid),
        _ => FrameError::BadPayload(msgid),
    })
}

/// Encodes a MAVLink 2 frame into `buf`, returning its bytes.
pub fn encode<'a>(
    buf: &'a mut MAVLinkV2MessageRaw,
    header: MavHeader,
    msg: &MavMessage,
) -> &'a [u8] {
    buf.serialize_message(header, msg);
    buf.raw_bytes()
}

/// CURRENT_MODE as PX4 v1.15 sends it in its Takeoff mode: a valid frame (good CRC) whose
/// standard mode, 9, the common dialect does not know (its TAKEOFF is 8).
#[cfg(test)]
pub(crate) fn px4_current_mode_in_takeoff(header: MavHeader) -> Vec<u8> {
    use mavlink::dialects::common::{MavStandardMode, CURRENT_MODE_DATA};
    let mut b = MAVLinkV2MessageRaw::new();
    let takeoff = MavStandardMode::MAV_STANDARD_MODE_TAKEOFF;
    let current_mode = MavMessage::CURRENT_MODE(CURRENT_MODE_DATA {
        custom_mode: 0x0204_0000,
        intended_custom_mode: 0x0204_0000,
        standard_mode: takeoff,
    });
    let mut frame = encode(&mut b, header, &current_mode).to_vec();
    // standard_mode is the payload's last byte, after the two u32.
    let at = V2_HEADER_LEN + 8;
    assert_eq!(frame[at], takeoff as u8);
    frame[at] = 9;
    let payload_end = V2_HEADER_LEN + frame[1] as usize;
    let crc = mavlink::calculate_crc(&frame[1..payload_end], MavMessage::extra_crc(436));
    frame[payload_end..].copy_from_slice(&crc.to_le_bytes());
    frame
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::common::{
        MavAutopilot, MavModeFlag, MavState, MavType, ATTITUDE_QUATERNION_DATA, HEARTBEAT_DATA,
    };

    fn heartbeat() -> MavMessage {
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 6 << 16,
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
            base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            system_status: MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        })
    }

    fn header(sys: u32) -> MavHeader {
        MavHeader {
            system_id: sys,
            component_id: 1,
            sequence: 7,
        }
    }

    fn collect(d: &[u8]) -> (Vec<Frame>, Vec<FrameError>) {
        let (mut ok, mut bad) = (Vec::new(), Vec::new());
        parse_datagram(d, |r| match r {
            Ok((f, bytes)) => {
                assert_eq!(bytes[0], STX_V2);
                ok.push(f)
            }
            Err(e) => bad.push(e),
        });
        (ok, bad)
    }

    #[test]
    fn round_trip_and_two_frames_in_one_datagram() {
        let mut b = MAVLinkV2MessageRaw::new();
        let mut d = encode(&mut b, header(3), &heartbeat()).to_vec();
        let att = MavMessage::ATTITUDE_QUATERNION(ATTITUDE_QUATERNION_DATA {
            time_boot_ms: 5,
            q1: 1.0,
            rollspeed: 0.25,
            ..Default::default()
        });
        d.extend_from_slice(encode(&mut b, header(3), &att));
        let (ok, bad) = collect(&d);
        assert!(bad.is_empty(), "{bad:?}");
        assert_eq!(ok.len(), 2);
        assert_eq!(ok[0].msg, heartbeat());
        assert_eq!(ok[1].msg, att);
        assert_eq!(ok[0].header.system_id, 3);
        assert_eq!(ok[0].header.sequence, 7);
    }

    #[test]
    fn garbage_truncation_and_bad_crc_are_reported_and_good_frames_survive() {
        let mut b = MAVLinkV2MessageRaw::new();
        let good = encode(&mut b, header(1), &heartbeat()).to_vec();
        let mut bad_crc = good.clone();
        let n = bad_crc.len();
        bad_crc[n - 1] ^= 0x55;
        let mut d = vec![0x00, 0x11, 0x22];
        d.extend_from_slice(&bad_crc);
        d.extend_from_slice(&good);
        d.extend_from_slice(&good[..good.len() - 4]);
        let (ok, bad) = collect(&d);
        assert_eq!(ok.len(), 1, "the intact frame must survive: {bad:?}");
        assert!(bad.contains(&FrameError::Garbage(3)));
        assert!(bad.contains(&FrameError::BadCrc(0)));
        assert!(bad
            .iter()
            .any(|e| matches!(e, FrameError::Truncated { .. })));
    }

    /// CURRENT_MODE as PX4 v1.15 sends it in its Takeoff mode: standard mode 9, which the
    /// common dialect does not know. The frame is reported once, as a payload this dialect
    /// cannot hold, and the frame after it survives; no byte of it is taken for garbage.
    #[test]
    fn an_intact_frame_with_an_unknown_enum_value_is_skipped_whole() {
        let mut b = MAVLinkV2MessageRaw::new();
        let mut d = px4_current_mode_in_takeoff(header(1));
        d.extend_from_slice(encode(&mut b, header(1), &heartbeat()));
        let (ok, bad) = collect(&d);
        assert_eq!(bad, vec![FrameError::BadPayload(436)]);
        assert_eq!(ok.len(), 1);
        assert_eq!(ok[0].msg, heartbeat());
    }

    #[test]
    fn an_unknown_message_id_is_reported_as_unknown_not_as_a_bad_crc() {
        let mut b = MAVLinkV2MessageRaw::new();
        let mut frame = encode(&mut b, header(1), &heartbeat()).to_vec();
        // Message id 0x00BEEF (bytes 7..10, little endian) exists in no dialect.
        frame[7] = 0xEF;
        frame[8] = 0xBE;
        frame[9] = 0x00;
        let (ok, bad) = collect(&frame);
        assert!(ok.is_empty());
        // The parser resynchronises after the frame it could not check: the rest is garbage.
        assert_eq!(bad[0], FrameError::UnknownMessage(0xBEEF));
        assert!(
            !bad.iter().any(|e| matches!(e, FrameError::BadCrc(_))),
            "{bad:?}"
        );
        // A known id with a broken CRC is still a bad CRC.
        let mut broken = encode(&mut b, header(1), &heartbeat()).to_vec();
        let n = broken.len();
        broken[n - 2] ^= 0xFF;
        assert_eq!(collect(&broken).1[0], FrameError::BadCrc(0));
    }

    /// MAVLink 1 has no truncation: a payload shorter than the message is refused (with a CRC
    /// made good over it, as a deliberate sender would), not read with zeros for what is
    /// missing; the full frame after it survives.
    #[test]
    fn a_short_mavlink_1_payload_is_refused() {
        use mavlink::dialects::common::LOCAL_POSITION_NED_DATA;
        let pos = MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
            time_boot_ms: 10,
            x: 5.0,
            ..Default::default()
        });
        let mut raw = MAVLinkV1MessageRaw::new();
        raw.serialize_message(header(1), &pos);
        let full = raw.raw_bytes().to_vec();
        assert_eq!(full[1], 28);
        // The same frame cut to its time_boot_ms, length and CRC fixed.
        let mut short = full[..V1_HEADER_LEN + 4].to_vec();
        short[1] = 4;
        let crc = mavlink::calculate_crc(&short[1..], MavMessage::extra_crc(32));
        short.extend_from_slice(&crc.to_le_bytes());
        let mut d = short.clone();
        d.extend_from_slice(&full);
        let (mut ok, mut bad) = (Vec::new(), Vec::new());
        parse_datagram(&d, |r| match r {
            Ok((f, _)) => ok.push(f),
            Err(e) => bad.push(e),
        });
        assert_eq!(
            bad,
            vec![FrameError::ShortV1Payload {
                id: 32,
                len: 4,
                needed: 28
            }]
        );
        assert_eq!(ok.len(), 1);
        assert_eq!(ok[0].msg, pos);
        assert_eq!(ok[0].version, MavlinkVersion::V1);
    }

    #[test]
    fn random_bytes_never_panic() {
        let mut x: u64 = 0x9E3779B97F4A7C15;
        for len in 0..600 {
            let d: Vec<u8> = (0..len)
                .map(|_| {
                    x ^= x << 13;
                    x ^= x >> 7;
                    x ^= x << 17;
                    if x.is_multiple_of(17) {
                        STX_V2
                    } else {
                        x as u8
                    }
                })
                .collect();
            parse_datagram(&d, |_| {});
        }
    }
}
