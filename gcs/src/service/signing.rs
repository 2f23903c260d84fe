//! MAVLink 2 message signing for the service's side of a link (docs/signing.md): the 32-byte
//! secret read from a key file only its owner may read, a [`Signer`] per link (its link id, and
//! timestamps in 10 µs ticks since 2015-01-01 that never repeat and never go back, across every
//! signer of the process), and a [`Verifier`] that gives each received frame a [`Verdict`].
//!
//! The SHA-256 signature is rust-mavlink's (`MAVLinkV2MessageRaw::calculate_signature`, feature
//! `mav2-message-signing`). Its `SigningData` is not used: its verdict is a bare bool (an
//! unsigned, a forged and a replayed frame all look alike, and the issue counts them apart) and
//! its timestamp is per connection, not per process. Kept apart from `vehicle_sim::signing` on
//! purpose: the simulator is the test double of PX4, and one implementation on both sides of the
//! tests would hide a mistake it makes on both.

use std::collections::HashMap;
use std::fmt;
use std::fs;
use std::io;
use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, OnceLock};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use mavlink::dialects::common::MavMessage;
use mavlink::{MAVLinkV2MessageRaw, MavHeader};
use serde::Serialize;

pub const KEY_LEN: usize = 32;
/// Link id, 6-byte timestamp and 6-byte signature after the CRC.
pub const SIGNATURE_LEN: usize = 13;
/// The MAVLink signing epoch, 2015-01-01T00:00:00Z, in Unix seconds.
pub const EPOCH_2015_UNIX_S: u64 = 1_420_070_400;
/// Signing timestamps count 10 µs ticks.
pub const TICKS_PER_S: u64 = 100_000;
/// The largest timestamp the 48-bit field holds (reached in 2104).
pub const MAX_TIMESTAMP: u64 = (1 << 48) - 1;
/// A stream never seen before is refused if its timestamp is more than a minute behind ours
/// (the MAVLink C library's `mavlink_signature_check`).
pub const NEW_STREAM_WINDOW_TICKS: u64 = 60 * TICKS_PER_S;
/// PX4's key record (`mavlink-signing-key.bin`): 32 key bytes, then a little-endian u64
/// timestamp.
pub const PX4_RECORD_LEN: usize = KEY_LEN + 8;
const STX_V2: u8 = 0xFD;
const IFLAG_SIGNED: u8 = 0x01;
const V2_HEADER_LEN: usize = 10;
const CRC_LEN: usize = 2;

/// A link's signing secret. Never printed, never all zero (MAVLink's "signing off").
#[derive(Clone, PartialEq, Eq)]
pub struct SigningKey([u8; KEY_LEN]);

impl fmt::Debug for SigningKey {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("SigningKey(..)")
    }
}

/// Why a key file was not used.
#[derive(Debug, thiserror::Error)]
pub enum KeyFileError {
    #[error("signing key file {path}: {source}")]
    Io { path: PathBuf, source: io::Error },
    #[error("signing key file {path} is not a regular file")]
    NotAFile { path: PathBuf },
    #[error(
        "signing key file {path} has mode {mode:04o}: group and others must have no access \
         (chmod 600 {path})"
    )]
    Permissions { path: PathBuf, mode: u32 },
    #[error("signing key file {path}: {reason}")]
    Format { path: PathBuf, reason: String },
    #[error(
        "signing key file {path} holds an all-zero key, which MAVLink reserves for \"signing off\""
    )]
    BlankKey { path: PathBuf },
}

impl SigningKey {
    /// `None` for the all-zero key, which SETUP_SIGNING uses to turn signing off.
    pub fn from_bytes(bytes: [u8; KEY_LEN]) -> Option<Self> {
        (bytes != [0; KEY_LEN]).then_some(Self(bytes))
    }

    /// The secret, e.g. for the SETUP_SIGNING that provisions a vehicle with it.
    pub fn as_bytes(&self) -> &[u8; KEY_LEN] {
        &self.0
    }

    /// A key file's contents: 64 hexadecimal digits (whitespace around them ignored, the form
    /// `openssl rand -hex 32` writes), exactly 32 raw bytes, or PX4's 40-byte record (key, then
    /// a timestamp this side ignores). Anything else, or an all-zero key, is refused.
    pub fn parse(bytes: &[u8]) -> Result<Self, String> {
        let mut key = [0u8; KEY_LEN];
        let n = bytes.len();
        let reason = || {
            format!(
                "holds {n} bytes that are neither 64 hexadecimal digits, nor 32 raw key bytes, \
                 nor PX4's 40-byte record (key, then a little-endian u64 timestamp)"
            )
        };
        if n == KEY_LEN || n == PX4_RECORD_LEN {
            key.copy_from_slice(&bytes[..KEY_LEN]);
        } else {
            let text = std::str::from_utf8(bytes).map_err(|_| reason())?.trim();
            if text.len() != 2 * KEY_LEN || !text.bytes().all(|b| b.is_ascii_hexdigit()) {
                return Err(reason());
            }
            for (slot, pair) in key.iter_mut().zip(text.as_bytes().chunks(2)) {
                let pair = std::str::from_utf8(pair).map_err(|_| reason())?;
                *slot = u8::from_str_radix(pair, 16).map_err(|_| reason())?;
            }
        }
        Self::from_bytes(key).ok_or_else(|| "holds the all-zero key".to_string())
    }

    /// Reads a key file (see [`SigningKey::parse`]), refusing one that group or others may
    /// read or write: whoever reads the key can fly the vehicle.
    pub fn load(path: &Path) -> Result<Self, KeyFileError> {
        let io_err = |source| KeyFileError::Io {
            path: path.to_path_buf(),
            source,
        };
        let meta = fs::metadata(path).map_err(io_err)?;
        if !meta.is_file() {
            return Err(KeyFileError::NotAFile {
                path: path.to_path_buf(),
            });
        }
        let mode = meta.permissions().mode() & 0o7777;
        if mode & 0o077 != 0 {
            return Err(KeyFileError::Permissions {
                path: path.to_path_buf(),
                mode,
            });
        }
        let bytes = fs::read(path).map_err(io_err)?;
        Self::parse(&bytes).map_err(|reason| {
            if reason.contains("all-zero") {
                KeyFileError::BlankKey {
                    path: path.to_path_buf(),
                }
            } else {
                KeyFileError::Format {
                    path: path.to_path_buf(),
                    reason,
                }
            }
        })
    }
}

/// A signing timestamp for a time since the Unix epoch (0 before 2015, capped at 48 bits).
pub fn timestamp_from_unix(since_unix: Duration) -> u64 {
    let ticks = since_unix.as_micros() / 10;
    let epoch = u128::from(EPOCH_2015_UNIX_S * TICKS_PER_S);
    u64::try_from(ticks.saturating_sub(epoch))
        .unwrap_or(u64::MAX)
        .min(MAX_TIMESTAMP)
}

/// The signing timestamp of the wall clock now.
pub fn timestamp_now() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(timestamp_from_unix)
        .unwrap_or(0)
}

/// Hands out signing timestamps: each one later than every one before it from the same source,
/// and never behind the clock. Clones share the sequence.
#[derive(Debug, Clone, Default)]
pub struct TimestampSource {
    last: Arc<AtomicU64>,
}

impl TimestampSource {
    /// A sequence of its own (tests; a second, unrelated key).
    pub fn new() -> Self {
        Self::default()
    }

    /// The process's sequence, which [`Signer::new`] and [`Verifier::new`] use: two signers
    /// started within one 10 µs tick still never issue the same timestamp.
    pub fn process() -> Self {
        static PROCESS: OnceLock<TimestampSource> = OnceLock::new();
        PROCESS.get_or_init(TimestampSource::new).clone()
    }

    /// The next timestamp: the clock now, or one more than the last one, whichever is later.
    pub fn next(&self) -> u64 {
        self.next_at(timestamp_now())
    }

    /// [`TimestampSource::next`] with the clock reading `now`.
    pub fn next_at(&self, now: u64) -> u64 {
        let mut issued = 0;
        let _ = self
            .last
            .fetch_update(Ordering::AcqRel, Ordering::Acquire, |last| {
                issued = now.max(last + 1).min(MAX_TIMESTAMP);
                Some(issued)
            });
        issued
    }

    /// Raises the sequence to a timestamp accepted from a peer (the spec: what this side signs
    /// next must be at least that).
    pub fn observe(&self, seen: u64) {
        self.last
            .fetch_max(seen.min(MAX_TIMESTAMP), Ordering::AcqRel);
    }

    /// The last timestamp issued or observed.
    pub fn last(&self) -> u64 {
        self.last.load(Ordering::Acquire)
    }
}

/// Signs what the service sends on one link.
#[derive(Debug, Clone)]
pub struct Signer {
    key: SigningKey,
    link_id: u8,
    source: TimestampSource,
}

impl Signer {
    /// A signer with link id `link_id` (one per vehicle link) on the process's timestamps.
    pub fn new(key: SigningKey, link_id: u8) -> Self {
        Self::with_source(key, link_id, TimestampSource::process())
    }

    pub fn with_source(key: SigningKey, link_id: u8, source: TimestampSource) -> Self {
        Self {
            key,
            link_id,
            source,
        }
    }

    pub fn link_id(&self) -> u8 {
        self.link_id
    }

    /// The signed counterpart of `frame::encode`: `msg` as a signed MAVLink 2 frame in `buf`,
    /// returning its bytes (13 more than unsigned).
    pub fn encode<'a>(
        &self,
        buf: &'a mut MAVLinkV2MessageRaw,
        header: MavHeader,
        msg: &MavMessage,
    ) -> &'a [u8] {
        self.encode_at(buf, header, msg, self.source.next())
    }

    /// [`Signer::encode`] with the timestamp `timestamp` (tests, replays of a recording).
    pub fn encode_at<'a>(
        &self,
        buf: &'a mut MAVLinkV2MessageRaw,
        header: MavHeader,
        msg: &MavMessage,
        timestamp: u64,
    ) -> &'a [u8] {
        buf.serialize_message_for_signing(header, msg);
        *buf.signature_link_id_mut() = self.link_id;
        buf.signature_timestamp_bytes_mut()
            .copy_from_slice(&timestamp.to_le_bytes()[..6]);
        let mut signature = [0u8; 6];
        buf.calculate_signature(self.key.as_bytes(), &mut signature);
        buf.signature_value_mut().copy_from_slice(&signature);
        buf.raw_bytes()
    }

    /// The last timestamp issued or observed on this signer's sequence.
    pub fn last_timestamp(&self) -> u64 {
        self.source.last()
    }
}

/// What the signature of a received frame says.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Verdict {
    /// Signed with the key, and newer than anything before it on its stream.
    Ok,
    /// No signature: an unsigned MAVLink 2 frame or any MAVLink 1 frame.
    Unsigned,
    /// A signature the key does not give (another key, or a changed byte), or a signed frame
    /// too short to hold one.
    BadSignature,
    /// Correctly signed, but its timestamp is not newer than the last one of its stream (link
    /// id, system, component), or it opens a stream more than a minute behind this side.
    Replayed,
}

/// Checks what arrives on one link (or several sharing a key: one table of streams, as PX4
/// keeps one for all its links).
#[derive(Debug)]
pub struct Verifier {
    key: SigningKey,
    streams: HashMap<(u8, u32, u8), u64>,
    highest: u64,
    source: TimestampSource,
}

impl Verifier {
    /// A verifier that raises the process's timestamps to what it accepts.
    pub fn new(key: SigningKey) -> Self {
        Self::with_source(key, TimestampSource::process())
    }

    pub fn with_source(key: SigningKey, source: TimestampSource) -> Self {
        Self {
            key,
            streams: HashMap::new(),
            highest: 0,
            source,
        }
    }

    /// The verdict on one frame, exactly as `frame::parse_datagram` handed it over (start byte
    /// to the end of the signature).
    pub fn verify(&mut self, frame: &[u8]) -> Verdict {
        self.verify_at(frame, timestamp_now())
    }

    /// [`Verifier::verify`] with the clock reading `now`.
    pub fn verify_at(&mut self, frame: &[u8], now: u64) -> Verdict {
        if frame.first() != Some(&STX_V2) || frame.len() < 3 || frame[2] & IFLAG_SIGNED == 0 {
            return Verdict::Unsigned;
        }
        let mut raw = MAVLinkV2MessageRaw::new();
        let Some(slot) = raw.as_mut_slice().get_mut(..frame.len()) else {
            return Verdict::BadSignature;
        };
        slot.copy_from_slice(frame);
        let expected_len = V2_HEADER_LEN
            + usize::from(frame.get(1).copied().unwrap_or(0))
            + CRC_LEN
            + SIGNATURE_LEN;
        if frame.len() != expected_len || raw.raw_bytes().len() != frame.len() {
            return Verdict::BadSignature;
        }
        let mut expected = [0u8; 6];
        raw.calculate_signature(self.key.as_bytes(), &mut expected);
        if raw.signature_value() != expected {
            return Verdict::BadSignature;
        }
        let timestamp = raw.signature_timestamp();
        let stream = (raw.signature_link_id(), raw.system_id(), raw.component_id());
        let reference = now.max(self.highest).max(self.source.last());
        let fresh = match self.streams.get(&stream) {
            Some(&last) => timestamp > last,
            None => timestamp + NEW_STREAM_WINDOW_TICKS >= reference,
        };
        if !fresh {
            return Verdict::Replayed;
        }
        self.streams.insert(stream, timestamp);
        self.highest = self.highest.max(timestamp);
        self.source.observe(timestamp);
        Verdict::Ok
    }
}

/// Frames a link dropped for their signature, per vehicle (`dropped.unsigned`,
/// `dropped.bad_signature`, `dropped.replayed`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct SignatureDrops {
    pub unsigned: u64,
    pub bad_signature: u64,
    pub replayed: u64,
}

impl SignatureDrops {
    /// Counts `verdict`; true if the frame is to be dropped.
    pub fn count(&mut self, verdict: Verdict) -> bool {
        match verdict {
            Verdict::Ok => return false,
            Verdict::Unsigned => self.unsigned += 1,
            Verdict::BadSignature => self.bad_signature += 1,
            Verdict::Replayed => self.replayed += 1,
        }
        true
    }

    pub fn total(&self) -> u64 {
        self.unsigned + self.bad_signature + self.replayed
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::service::frame::{encode, parse_datagram, Frame};
    use mavlink::dialects::common::{
        MavCmd, MavMessage, ATTITUDE_QUATERNION_DATA, COMMAND_LONG_DATA,
    };
    use mavlink::{MAVLinkV1MessageRaw, MavlinkVersion};

    fn key(b: u8) -> SigningKey {
        SigningKey::from_bytes([b; KEY_LEN]).unwrap()
    }

    fn header() -> MavHeader {
        MavHeader {
            system_id: 255,
            component_id: 190,
            sequence: 4,
        }
    }

    fn arm() -> MavMessage {
        MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            command: MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            param1: 1.0,
            target_system: 1,
            target_component: 1,
            ..COMMAND_LONG_DATA::default()
        })
    }

    /// A frame signed with `k` on link 3 at `ts`.
    fn signed(k: &SigningKey, ts: u64) -> Vec<u8> {
        let s = Signer::with_source(k.clone(), 3, TimestampSource::new());
        let mut raw = MAVLinkV2MessageRaw::new();
        s.encode_at(&mut raw, header(), &arm(), ts).to_vec()
    }

    fn frames(d: &[u8]) -> Vec<(Frame, Vec<u8>)> {
        let mut got = Vec::new();
        parse_datagram(d, |r| {
            let (f, bytes) = r.expect("decodes");
            got.push((f, bytes.to_vec()));
        });
        got
    }

    const NOW: u64 = 35_000_000_000_000;

    #[test]
    fn sign_then_verify_round_trips_and_the_frame_splitter_carries_the_signature() {
        let k = key(9);
        let bytes = signed(&k, NOW);
        let mut raw = MAVLinkV2MessageRaw::new();
        let unsigned = encode(&mut raw, header(), &arm()).to_vec();
        assert_eq!(bytes.len(), unsigned.len() + SIGNATURE_LEN);
        let got = frames(&bytes);
        assert_eq!(got.len(), 1);
        assert_eq!(got[0].1, bytes, "the splitter hands over the signature too");
        assert_eq!(got[0].0.msg, arm());
        assert_eq!(
            got[0].0,
            frames(&unsigned)[0].0,
            "same frame, signed or not"
        );
        let mut v = Verifier::with_source(k, TimestampSource::new());
        assert_eq!(v.verify_at(&got[0].1, NOW), Verdict::Ok);
    }

    #[test]
    fn rust_mavlink_accepts_what_the_signer_signs_and_only_with_its_key() {
        let s = Signer::with_source(key(4), 0, TimestampSource::new());
        let mut raw = MAVLinkV2MessageRaw::new();
        s.encode(&mut raw, header(), &arm());
        for (k, accepted) in [(4u8, true), (5u8, false)] {
            let data = mavlink::SigningData::from_config(mavlink::SigningConfig::new(
                [k; KEY_LEN],
                0,
                false,
                false,
            ));
            assert_eq!(data.verify_signature(&raw), accepted, "key {k}");
        }
    }

    #[test]
    fn a_changed_byte_anywhere_or_another_key_is_a_bad_signature() {
        let k = key(1);
        let good = signed(&k, NOW);
        for at in [5, 12, good.len() - 8, good.len() - 1] {
            let mut bad = good.clone();
            bad[at] ^= 0x10;
            let mut v = Verifier::with_source(k.clone(), TimestampSource::new());
            assert_eq!(v.verify_at(&bad, NOW), Verdict::BadSignature, "byte {at}");
        }
        let mut v = Verifier::with_source(key(2), TimestampSource::new());
        assert_eq!(v.verify_at(&good, NOW), Verdict::BadSignature);
        assert_eq!(
            v.verify_at(&good[..good.len() - 1], NOW),
            Verdict::BadSignature
        );
    }

    #[test]
    fn a_frame_seen_before_or_an_old_new_stream_is_replayed() {
        let k = key(1);
        let mut v = Verifier::with_source(k.clone(), TimestampSource::new());
        let first = signed(&k, NOW);
        assert_eq!(v.verify_at(&first, NOW), Verdict::Ok);
        assert_eq!(v.verify_at(&first, NOW), Verdict::Replayed);
        assert_eq!(v.verify_at(&signed(&k, NOW - 1), NOW), Verdict::Replayed);
        assert_eq!(v.verify_at(&signed(&k, NOW + 1), NOW), Verdict::Ok);
        let mut fresh = Verifier::with_source(k.clone(), TimestampSource::new());
        let stale = signed(&k, NOW - NEW_STREAM_WINDOW_TICKS - 1);
        assert_eq!(fresh.verify_at(&stale, NOW), Verdict::Replayed);
        let recent = signed(&k, NOW - NEW_STREAM_WINDOW_TICKS + 1);
        assert_eq!(fresh.verify_at(&recent, NOW), Verdict::Ok);
    }

    #[test]
    fn unsigned_mavlink_2_and_mavlink_1_frames_are_unsigned() {
        let mut v = Verifier::with_source(key(1), TimestampSource::new());
        let mut raw = MAVLinkV2MessageRaw::new();
        assert_eq!(
            v.verify_at(encode(&mut raw, header(), &arm()), NOW),
            Verdict::Unsigned
        );
        let att = MavMessage::ATTITUDE_QUATERNION(ATTITUDE_QUATERNION_DATA::default());
        let mut v1 = MAVLinkV1MessageRaw::new();
        v1.serialize_message(header(), &att);
        let bytes = &v1.as_slice()[..6 + usize::from(v1.payload_length()) + 2];
        assert_eq!(frames(bytes)[0].0.version, MavlinkVersion::V1);
        assert_eq!(v.verify_at(bytes, NOW), Verdict::Unsigned);
        assert_eq!(v.verify_at(&[], NOW), Verdict::Unsigned);
    }

    #[test]
    fn two_signers_started_within_one_tick_never_issue_the_same_timestamp() {
        let src = TimestampSource::new();
        let a = Signer::with_source(key(1), 0, src.clone());
        let b = Signer::with_source(key(1), 1, src.clone());
        let mut seen = Vec::new();
        for _ in 0..50 {
            for s in [&a, &b] {
                seen.push(s.source.next_at(NOW));
            }
        }
        assert_eq!(seen[0], NOW);
        assert!(seen.windows(2).all(|w| w[1] == w[0] + 1), "{seen:?}");
        assert_eq!(
            src.next_at(NOW - 500),
            NOW + 100,
            "a clock going back changes nothing"
        );

        // The process's own sequence, on the real clock: back-to-back signers, frame by frame.
        let c = Signer::new(key(1), 7);
        let d = Signer::new(key(1), 8);
        let before = timestamp_now();
        let mut verifier = Verifier::with_source(key(1), TimestampSource::new());
        let mut last = 0;
        for i in 0..2000 {
            let s = if i % 2 == 0 { &c } else { &d };
            let mut raw = MAVLinkV2MessageRaw::new();
            s.encode(&mut raw, header(), &arm());
            let ts = raw.signature_timestamp();
            assert!(ts > last && ts >= before, "{ts} after {last}");
            last = ts;
            assert_eq!(verifier.verify_at(raw.raw_bytes(), ts), Verdict::Ok);
        }
    }

    #[test]
    fn what_a_verifier_accepts_raises_the_timestamps_signed_next() {
        let src = TimestampSource::new();
        let mut v = Verifier::with_source(key(1), src.clone());
        let ahead = NOW + 10 * TICKS_PER_S;
        assert_eq!(v.verify_at(&signed(&key(1), ahead), NOW), Verdict::Ok);
        assert_eq!(src.next_at(NOW), ahead + 1);
    }

    #[test]
    fn drops_are_counted_by_verdict() {
        let mut d = SignatureDrops::default();
        assert!(!d.count(Verdict::Ok));
        for v in [
            Verdict::Unsigned,
            Verdict::Unsigned,
            Verdict::BadSignature,
            Verdict::Replayed,
        ] {
            assert!(d.count(v));
        }
        assert_eq!(
            (d.unsigned, d.bad_signature, d.replayed, d.total()),
            (2, 1, 1, 4)
        );
    }

    fn temp_file(name: &str, contents: &[u8], mode: u32) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("gcs-signing-{}", std::process::id()));
        fs::create_dir_all(&dir).unwrap();
        let p = dir.join(name);
        fs::write(&p, contents).unwrap();
        fs::set_permissions(&p, fs::Permissions::from_mode(mode)).unwrap();
        p
    }

    #[test]
    fn key_files_load_as_hex_raw_or_px4_record_and_bad_ones_are_refused_by_name() {
        let hex = temp_file("hex.key", ("ab".repeat(32) + "\n").as_bytes(), 0o600);
        assert_eq!(SigningKey::load(&hex).unwrap(), key(0xab));
        let raw = temp_file("raw.key", &[0xcd; 32], 0o400);
        assert_eq!(SigningKey::load(&raw).unwrap(), key(0xcd));
        let mut record = vec![0xef; 32];
        record.extend_from_slice(&12345u64.to_le_bytes());
        let px4 = temp_file("px4.bin", &record, 0o600);
        assert_eq!(SigningKey::load(&px4).unwrap(), key(0xef));

        let open = temp_file("open.key", ("ab".repeat(32)).as_bytes(), 0o644);
        let e = SigningKey::load(&open).unwrap_err().to_string();
        assert!(
            e.contains(&open.display().to_string()) && e.contains("0644"),
            "{e}"
        );
        let group = temp_file("group.key", ("ab".repeat(32)).as_bytes(), 0o640);
        assert!(matches!(
            SigningKey::load(&group),
            Err(KeyFileError::Permissions { mode: 0o640, .. })
        ));
        let short = temp_file("short.key", b"abcd", 0o600);
        let e = SigningKey::load(&short).unwrap_err().to_string();
        assert!(e.contains("short.key") && e.contains("4 bytes"), "{e}");
        let zero = temp_file("zero.key", &[0; 32], 0o600);
        assert!(matches!(
            SigningKey::load(&zero),
            Err(KeyFileError::BlankKey { .. })
        ));
        let missing = hex.with_file_name("missing.key");
        let e = SigningKey::load(&missing).unwrap_err().to_string();
        assert!(e.contains("missing.key"), "{e}");
        assert_eq!(format!("{:?}", key(0xab)), "SigningKey(..)");
        let _ = fs::remove_dir_all(hex.parent().unwrap());
    }
}
