//! Reads a `.tlog`: records of a 64-bit big-endian microsecond timestamp followed by one
//! MAVLink 1 or 2 frame, what `--record` writes and what QGroundControl and pymavlink's
//! `mavutil` read and write (so PX4 flight logs in that format read too).
//!
//! Bad bytes never stop the reading: a record whose frame does not check is skipped by
//! resynchronising on the next byte that starts a good record, and every skipped byte, unknown
//! frame and truncated tail is counted in [`ReadCounts`].

use serde::Serialize;

use crate::service::frame::{declared_frame_len, parse_frame_at, Frame, FrameError};

/// Bytes of a record's timestamp.
const STAMP_LEN: usize = 8;
/// A timestamp this far after the previous record's is taken for garbage while resynchronising
/// (a day: longer than any flight's silence), µs.
const MAX_GAP_US: u64 = 86_400_000_000;

/// One record: when it was logged and its frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Record {
    /// Microseconds since the Unix epoch, as logged.
    pub t_us: u64,
    pub frame: Frame,
}

/// What the reader kept and skipped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, utoipa::ToSchema)]
pub struct ReadCounts {
    /// Records read.
    pub records: u64,
    /// Intact records (good framing) of messages the common dialect cannot decode.
    pub unknown_frames: u64,
    /// Bytes skipped while resynchronising: garbage, bad CRCs, time going backwards.
    pub garbage_bytes: u64,
    /// Bytes at the end that stop mid-record (a recording cut off).
    pub truncated_bytes: u64,
}

fn stamp_at(bytes: &[u8], i: usize) -> Option<u64> {
    let b = bytes.get(i..i + STAMP_LEN)?;
    Some(u64::from_be_bytes(b.try_into().ok()?))
}

fn plausible(t_us: u64, last_us: Option<u64>) -> bool {
    last_us.is_none_or(|l| t_us >= l && t_us - l <= MAX_GAP_US)
}

/// A good record at `i`: its time, frame and length.
fn record_at(bytes: &[u8], i: usize, last_us: Option<u64>) -> Option<(u64, Frame, usize)> {
    let t = stamp_at(bytes, i)?;
    if !plausible(t, last_us) {
        return None;
    }
    let (frame, n) = parse_frame_at(&bytes[i + STAMP_LEN..]).ok()?;
    Some((t, frame, STAMP_LEN + n))
}

/// Whether a record could start at `i`: the end of the file, or a plausible timestamp and a
/// frame's start byte.
fn boundary_at(bytes: &[u8], i: usize, last_us: u64) -> bool {
    i == bytes.len()
        || (stamp_at(bytes, i).is_some_and(|t| plausible(t, Some(last_us)))
            && declared_frame_len(&bytes[i + STAMP_LEN..]).is_some())
}

/// Every record of `bytes`, in order, with what was skipped.
pub fn read(bytes: &[u8]) -> (Vec<Record>, ReadCounts) {
    let mut out = Vec::new();
    let mut counts = ReadCounts::default();
    let mut last_us: Option<u64> = None;
    let mut i = 0;
    while i < bytes.len() {
        if let Some((t_us, frame, n)) = record_at(bytes, i, last_us) {
            out.push(Record { t_us, frame });
            counts.records += 1;
            last_us = Some(t_us);
            i += n;
            continue;
        }
        // An intact frame of a message this dialect does not know (or cannot represent) still
        // has a trustworthy length when a record follows it.
        if let Some(t) = stamp_at(bytes, i).filter(|&t| plausible(t, last_us)) {
            let at = i + STAMP_LEN;
            if let Err(
                FrameError::UnknownMessage(_)
                | FrameError::BadPayload(_)
                | FrameError::ShortV1Payload { .. },
            ) = parse_frame_at(&bytes[at..])
            {
                let n = declared_frame_len(&bytes[at..]).unwrap_or(0);
                if at + n <= bytes.len() && boundary_at(bytes, at + n, t) {
                    counts.unknown_frames += 1;
                    last_us = Some(t);
                    i = at + n;
                    continue;
                }
            }
        }
        match (i + 1..bytes.len()).find(|&j| record_at(bytes, j, last_us).is_some()) {
            Some(j) => {
                counts.garbage_bytes += (j - i) as u64;
                i = j;
            }
            None => {
                // Nothing good follows: a record cut off by the end of the file, or garbage.
                let cut = stamp_at(bytes, i).is_none()
                    || declared_frame_len(&bytes[i + STAMP_LEN..])
                        .is_none_or(|n| i + STAMP_LEN + n > bytes.len());
                let rest = (bytes.len() - i) as u64;
                if cut {
                    counts.truncated_bytes += rest;
                } else {
                    counts.garbage_bytes += rest;
                }
                break;
            }
        }
    }
    (out, counts)
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::common::{MavMessage, LOCAL_POSITION_NED_DATA};
    use mavlink::{MAVLinkV1MessageRaw, MAVLinkV2MessageRaw, MavHeader};

    fn position(x: f32) -> MavMessage {
        MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
            time_boot_ms: 10,
            x,
            y: -x,
            z: 2.0 * x,
            // The velocity fields stay zero: nothing in gcs names them (no_velocity.rs).
            ..Default::default()
        })
    }

    fn header(sys: u8) -> MavHeader {
        MavHeader {
            system_id: sys.into(),
            component_id: 1,
            sequence: 0,
        }
    }

    fn v2(sys: u8, x: f32) -> Vec<u8> {
        let mut raw = MAVLinkV2MessageRaw::new();
        raw.serialize_message(header(sys), &position(x));
        raw.raw_bytes().to_vec()
    }

    fn v1(sys: u8, x: f32) -> Vec<u8> {
        let mut raw = MAVLinkV1MessageRaw::new();
        raw.serialize_message(header(sys), &position(x));
        raw.raw_bytes().to_vec()
    }

    fn record(t_us: u64, frame: &[u8]) -> Vec<u8> {
        let mut r = t_us.to_be_bytes().to_vec();
        r.extend_from_slice(frame);
        r
    }

    fn xs(records: &[Record]) -> Vec<(u64, u32, f32)> {
        records
            .iter()
            .map(|r| match &r.frame.msg {
                MavMessage::LOCAL_POSITION_NED(d) => (r.t_us, r.frame.header.system_id, d.x),
                m => panic!("unexpected {m:?}"),
            })
            .collect()
    }

    #[test]
    fn mavlink_1_and_2_records_read_in_order() {
        let mut bytes = record(1_000, &v2(1, 1.5));
        bytes.extend(record(2_000, &v1(2, 2.5)));
        bytes.extend(record(2_000, &v2(3, 3.5)));
        let (records, counts) = read(&bytes);
        assert_eq!(
            xs(&records),
            vec![(1_000, 1, 1.5), (2_000, 2, 2.5), (2_000, 3, 3.5)]
        );
        assert_eq!(records[1].frame.version, mavlink::MavlinkVersion::V1);
        assert_eq!(
            counts,
            ReadCounts {
                records: 3,
                ..Default::default()
            }
        );
    }

    #[test]
    fn garbage_between_records_is_skipped_and_counted() {
        let garbage = [0x00, 0xFD, 0x13, 0x77, 0xFE, 0x01, 0x02];
        let mut bytes = record(1_000, &v2(1, 1.0));
        bytes.extend_from_slice(&garbage);
        bytes.extend(record(3_000, &v2(1, 2.0)));
        // A record whose CRC does not check: skipped whole, counted as garbage.
        let mut bad = record(4_000, &v2(1, 3.0));
        let last = bad.len() - 1;
        bad[last] ^= 0xFF;
        let bad_len = bad.len() as u64;
        bytes.extend(bad);
        // Time going backwards is not a record.
        let back = record(10, &v2(1, 9.0));
        let back_len = back.len() as u64;
        bytes.extend(back);
        bytes.extend(record(5_000, &v1(1, 4.0)));
        let (records, counts) = read(&bytes);
        assert_eq!(
            xs(&records),
            vec![(1_000, 1, 1.0), (3_000, 1, 2.0), (5_000, 1, 4.0)]
        );
        assert_eq!(
            counts.garbage_bytes,
            garbage.len() as u64 + bad_len + back_len
        );
        assert_eq!(counts.records, 3);
        assert_eq!(counts.truncated_bytes, 0);
        // Garbage before the first record too.
        let mut lead = vec![0xAB; 5];
        lead.extend(record(7, &v2(2, 1.0)));
        let (records, counts) = read(&lead);
        assert_eq!(xs(&records), vec![(7, 2, 1.0)]);
        assert_eq!(counts.garbage_bytes, 5);
    }

    #[test]
    fn a_truncated_recording_keeps_every_whole_record() {
        let mut bytes = record(1_000, &v2(1, 1.0));
        bytes.extend(record(2_000, &v2(1, 2.0)));
        let whole = bytes.len();
        let third = record(3_000, &v2(1, 3.0));
        for cut in [3, STAMP_LEN, STAMP_LEN + 5, third.len() - 1] {
            let mut b = bytes.clone();
            b.extend_from_slice(&third[..cut]);
            let (records, counts) = read(&b);
            assert_eq!(xs(&records).len(), 2, "cut at {cut}");
            assert_eq!(counts.truncated_bytes, cut as u64, "cut at {cut}");
            assert_eq!(counts.garbage_bytes, 0, "cut at {cut}");
        }
        let (records, counts) = read(&bytes[..whole]);
        assert_eq!(records.len(), 2);
        assert_eq!(counts.truncated_bytes, 0);
        assert_eq!(read(&[]).0.len(), 0);
    }

    #[test]
    fn an_unknown_message_is_skipped_whole() {
        let mut unknown = v2(1, 1.0);
        // Message id 0x00_FF_FF: no such message in the common dialect.
        unknown[7] = 0xFF;
        unknown[8] = 0xFF;
        let mut bytes = record(1_000, &unknown);
        bytes.extend(record(2_000, &v2(1, 2.0)));
        let (records, counts) = read(&bytes);
        assert_eq!(xs(&records), vec![(2_000, 1, 2.0)]);
        assert_eq!(counts.unknown_frames, 1);
        assert_eq!(counts.garbage_bytes, 0);
    }
}
