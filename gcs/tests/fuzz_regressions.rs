//! Inputs the fuzz targets (fuzz/, scripts/fuzz) found to break an invariant, fed to the same
//! entry points in the normal test suite so that the bugs stay fixed. Each input is the file
//! libFuzzer saved, unchanged, in tests/fuzz_regressions/ (api_request inputs start with the
//! target's two bytes, endpoint and law time, before the body: fuzz/src/api.rs).

use axum::body::Body;
use axum::extract::{FromRequest, Request};
use gcs::api::error::ApiJson;
use gcs::service::frame::{parse_datagram, FrameError};
use gcs::service::handle::{FormationRequest, GainsPatch};
use mavlink::{MAVLinkV1MessageRaw, MAVLinkV2MessageRaw, MavlinkVersion};

fn input(name: &str) -> Vec<u8> {
    let path = format!(
        "{}/tests/fuzz_regressions/{name}",
        env!("CARGO_MANIFEST_DIR")
    );
    std::fs::read(&path).unwrap_or_else(|e| panic!("{path}: {e}"))
}

/// A MAVLink 1 STATUSTEXT with a CRC made good over a payload shorter than the message: it was
/// decoded with the missing bytes as zeros, so it re-encoded to more bytes than it had. A short
/// MAVLink 1 payload is now refused (MAVLink 1 never truncates).
#[test]
fn a_short_mavlink_1_payload_is_refused_not_zero_padded() {
    let data = input("frame_intake_short_v1_payload.bin");
    let mut short = 0;
    parse_datagram(&data, |r| match r {
        Ok((frame, bytes)) => {
            let (received, reencoded) = match frame.version {
                MavlinkVersion::V1 => {
                    let mut raw = MAVLinkV1MessageRaw::new();
                    raw.serialize_message(frame.header, &frame.msg);
                    (bytes.len(), raw.raw_bytes().len())
                }
                MavlinkVersion::V2 => {
                    let mut raw = MAVLinkV2MessageRaw::new();
                    raw.serialize_message(frame.header, &frame.msg);
                    (bytes.len(), raw.raw_bytes().len())
                }
            };
            assert!(
                reencoded <= received,
                "{:?} decoded from {received} bytes re-encodes to {reencoded}",
                frame.msg
            );
        }
        Err(FrameError::ShortV1Payload { .. }) => short += 1,
        Err(_) => {}
    });
    assert_eq!(short, 1, "the short MAVLink 1 frame is reported as such");
}

/// `{"preset": ""}`: serde's "unknown variant ``" made the API's 400 name the empty string as
/// its field. The field is the key whose value is wrong.
#[tokio::test]
async fn an_unknown_preset_names_the_preset_field_even_when_empty() {
    let data = input("api_request_empty_variant.bin");
    let body = data[2..].to_vec();
    let req = Request::builder()
        .method("PUT")
        .uri("/api/formation")
        .header("content-type", "application/json")
        .body(Body::from(body))
        .unwrap();
    let Err(e) = ApiJson::<FormationRequest>::from_request(req, &()).await else {
        panic!("an empty preset was accepted");
    };
    assert_eq!(e.status, 400);
    assert_eq!(e.field, "preset", "{e:?}");
}

/// `{"lambda": 5.0, " ": …}` to PUT /api/gains: an unknown key of one space was the field, a
/// blank one. A field is never blank: the body is named, the reason quotes the key.
#[tokio::test]
async fn a_blank_unknown_key_names_the_body_not_a_blank_field() {
    let data = input("api_request_blank_key.bin");
    let req = Request::builder()
        .method("PUT")
        .uri("/api/gains")
        .header("content-type", "application/json")
        .body(Body::from(data[2..].to_vec()))
        .unwrap();
    let Err(e) = ApiJson::<GainsPatch>::from_request(req, &()).await else {
        panic!("an unknown key was accepted");
    };
    assert_eq!(
        (e.status.as_u16(), e.field.as_str()),
        (400, "body"),
        "{e:?}"
    );
    assert!(e.reason.contains("unknown field"), "{e:?}");
}
