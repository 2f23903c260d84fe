//! `frame_intake`: one datagram through `gcs::service::link::Ingest`, the receive path of a
//! vehicle's link (frame splitter, system-id check, telemetry store), as `Link::receive_loop`
//! files it.
//!
//! Invariants:
//! - no panic;
//! - every decoded frame re-encodes (rust-mavlink's encoder, the one the service sends with) to
//!   its own header and payload: the re-encoded payload equals the received one up to MAVLink
//!   2's trailing-zero truncation, and a received byte past it is one the decoder never reads
//!   (an extension field of a newer dialect): changing it changes nothing decoded;
//! - the store holds only validated values (finite position, unit quaternion, finite rates);
//! - every frame and every skipped run of bytes is counted exactly once, in the counter its
//!   kind belongs to.

use std::time::Instant;

use gcs::service::events::Events;
use gcs::service::frame::{parse_datagram, Frame, FrameError};
use gcs::service::link::Ingest;
use gcs::service::telemetry::{Store, QUATERNION_NORM_TOLERANCE};
use mavlink::dialects::common::MavMessage;
use mavlink::{MAVLinkV1MessageRaw, MAVLinkV2MessageRaw, MavlinkVersion, Message};

/// The vehicle's configured ids (the shipped configs' first vehicle).
const SYSTEM_ID: u8 = 1;
const COMPONENT_ID: u8 = 1;

pub fn frame_intake(data: &[u8]) {
    // What the splitter alone says, to hold the store's counters to.
    let (mut mine, mut others, mut unknown, mut bad_value, mut undecodable) = (0, 0, 0, 0, 0);
    parse_datagram(data, |r| match r {
        Ok((frame, bytes)) => {
            check_round_trip(&frame, bytes);
            if frame.header.system_id == SYSTEM_ID as u32 {
                mine += 1;
            } else {
                others += 1;
            }
        }
        Err(FrameError::UnknownMessage(_)) => unknown += 1,
        Err(FrameError::BadPayload(_)) => bad_value += 1,
        Err(_) => undecodable += 1,
    });

    let store = Store::new(1);
    let events = Events::new(Instant::now());
    let mut ingest = Ingest::new(0, "uav1", SYSTEM_ID, COMPONENT_ID);
    let now = Instant::now();
    let valid = ingest.datagram(data, now, &store, &events, None);
    let t = store.get(0);
    assert_eq!(
        valid,
        mine > 0,
        "valid must mean a frame from the configured system"
    );
    assert_eq!(t.frames_received, mine);
    assert_eq!(t.drops.wrong_system, others);
    assert_eq!(t.drops.unknown_message, unknown);
    assert_eq!(t.drops.unknown_value, bad_value);
    assert_eq!(t.drops.undecodable, undecodable);
    check_store(&store);

    // The same datagram again (a duplicate on the network): samples already held are refused
    // as out of order, and the store still holds only validated values.
    ingest.datagram(data, now, &store, &events, None);
    check_store(&store);
    let again = store.get(0);
    assert_eq!(again.frames_received, 2 * mine);
}

fn check_store(store: &Store) {
    let t = store.get(0);
    if let Some(p) = t.position_local_m {
        assert!(p.value.iter().all(|x| x.is_finite()), "{:?}", p.value);
    }
    if let Some(a) = t.attitude {
        let n = a.value.q.norm();
        assert!((n - 1.0).abs() <= QUATERNION_NORM_TOLERANCE, "|q| = {n}");
        assert!(a.value.omega_radps.iter().all(|x| x.is_finite()));
    }
}

/// The frame's bytes against the encoder's: ids, sequence and payload.
fn check_round_trip(frame: &Frame, bytes: &[u8]) {
    let msgid = frame.msg.message_id();
    let (header_len, received_payload, reencoded) = match frame.version {
        MavlinkVersion::V2 => {
            let mut raw = MAVLinkV2MessageRaw::new();
            raw.serialize_message(frame.header, &frame.msg);
            let out = raw.raw_bytes().to_vec();
            assert_eq!(
                bytes[4..10],
                out[4..10],
                "sequence, ids or message id changed"
            );
            (10, &bytes[10..10 + bytes[1] as usize], out)
        }
        MavlinkVersion::V1 => {
            let mut raw = MAVLinkV1MessageRaw::new();
            raw.serialize_message(frame.header, &frame.msg);
            let out = raw.raw_bytes().to_vec();
            assert_eq!(
                bytes[2..6],
                out[2..6],
                "sequence, ids or message id changed"
            );
            (6, &bytes[6..6 + bytes[1] as usize], out)
        }
    };
    let payload = &reencoded[header_len..reencoded.len() - 2];
    let n = payload.len().min(received_payload.len());
    assert_eq!(
        payload[..n],
        received_payload[..n],
        "message {msgid} re-encodes to other bytes"
    );
    if payload.len() > received_payload.len() {
        // Only MAVLink 2's zero padding of a truncated payload may be added back, and the
        // encoder truncates it again.
        panic!("message {msgid}: the re-encoded payload is longer than the received one");
    }
    // The received payload goes on: zeros (a sender that did not truncate), or bytes the
    // decoder does not read. A byte it reads would have to be in the re-encoded payload.
    for i in n..received_payload.len() {
        if received_payload[i] == 0 {
            continue;
        }
        for probe in [0x00, 0xFF] {
            let mut p = received_payload.to_vec();
            p[i] = probe;
            let decoded = MavMessage::parse(frame.version, msgid, &p).ok();
            assert_eq!(
                decoded.map(|m| encode_payload(&m, frame.version)),
                Some(payload.to_vec()),
                "message {msgid}: payload byte {i} is read by the decoder but lost on re-encoding"
            );
        }
    }
    // The re-encoded frame decodes to the same message (compared as bytes: a NaN is not equal
    // to itself).
    let again = MavMessage::parse(frame.version, msgid, payload).expect("re-encoded frame");
    assert_eq!(encode_payload(&again, frame.version), payload);
}

fn encode_payload(msg: &MavMessage, version: MavlinkVersion) -> Vec<u8> {
    let mut buf = [0u8; 255];
    let n = msg.ser(version, &mut buf);
    buf[..n].to_vec()
}
