//! MAVLink 2 message signing the way PX4 does it once it has a key (docs/signing.md): a
//! 32-byte secret per vehicle, provisioned by SETUP_SIGNING or given in a key file and kept in a
//! state directory across restarts; every outgoing frame signed once a key exists; incoming
//! frames that are unsigned, wrongly signed or replayed dropped and counted, except the few
//! messages PX4 accepts unsigned. Without a key nothing changes: frames go out unsigned and
//! everything is accepted, as PX4 without a key on its SD card.
//!
//! The SHA-256 signature itself is rust-mavlink's (`MAVLinkV2MessageRaw::calculate_signature`,
//! feature `mav2-message-signing`); the timestamp bookkeeping and the verdicts are here, because
//! rust-mavlink's `SigningData` reads the wall clock and answers only yes or no.

use std::collections::HashMap;
use std::fmt;
use std::fs;
use std::io::{self, Write};
use std::os::unix::fs::{OpenOptionsExt, PermissionsExt};
use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use mavlink::MAVLinkV2MessageRaw;

use crate::frame::{self, RawFrame};

/// SETUP_SIGNING's message id.
pub const SETUP_SIGNING_ID: u32 = 256;
pub const KEY_LEN: usize = 32;
/// Link id, 6-byte timestamp and 6-byte signature after the CRC.
pub const SIGNATURE_LEN: usize = 13;
/// The MAVLink signing epoch, 2015-01-01T00:00:00Z, in Unix seconds.
pub const EPOCH_2015_UNIX_S: u64 = 1_420_070_400;
/// Signing timestamps count 10 µs ticks.
pub const TICKS_PER_S: u64 = 100_000;
/// A stream never seen before is refused if its timestamp is more than a minute behind ours
/// (the MAVLink C library's `mavlink_signature_check`).
pub const NEW_STREAM_WINDOW_TICKS: u64 = 60 * TICKS_PER_S;
/// The largest timestamp the 48-bit field holds (reached in 2104).
pub const MAX_TIMESTAMP: u64 = (1 << 48) - 1;
/// What PX4 v1.18 accepts unsigned on every link while signing is active: HEARTBEAT and
/// RADIO_STATUS (ADSB_VEHICLE and COLLISION only on a traffic-receiver link, which a simulated
/// vehicle does not have).
pub const UNSIGNED_ALLOWED: [u32; 2] = [0, 109];
/// PX4's key record: 32 key bytes, then the timestamp as a little-endian u64.
pub const PX4_RECORD_LEN: usize = KEY_LEN + 8;
const IFLAG_SIGNED: u8 = 0x01;
const V2_HEADER_LEN: usize = 10;

/// A signing secret. Its bytes are never printed.
#[derive(Clone, PartialEq, Eq)]
pub struct SecretKey([u8; KEY_LEN]);

impl SecretKey {
    pub fn new(bytes: [u8; KEY_LEN]) -> Self {
        Self(bytes)
    }

    pub fn bytes(&self) -> &[u8; KEY_LEN] {
        &self.0
    }

    /// All zero: what SETUP_SIGNING sends to turn signing off.
    pub fn is_blank(&self) -> bool {
        self.0.iter().all(|b| *b == 0)
    }
}

impl fmt::Debug for SecretKey {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("SecretKey(..)")
    }
}

/// A key and the timestamp it was stored with (0 when the file has none).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct KeyRecord {
    pub key: SecretKey,
    pub timestamp: u64,
}

/// Why a key file could not be used.
#[derive(Debug, thiserror::Error)]
pub enum KeyFileError {
    #[error("signing key file {path}: {source}")]
    Io { path: PathBuf, source: io::Error },
    #[error(
        "signing key file {path} has mode {mode:04o}: group and others must have no access \
         (chmod 600 {path})"
    )]
    Permissions { path: PathBuf, mode: u32 },
    #[error("signing key file {path} is not a regular file")]
    NotAFile { path: PathBuf },
    #[error("signing key file {path}: {reason}")]
    Format { path: PathBuf, reason: String },
    #[error(
        "signing key file {path} holds an all-zero key, which MAVLink reserves for \"signing off\""
    )]
    BlankKey { path: PathBuf },
}

/// Reads `bytes` as a key file: exactly 32 raw bytes, PX4's 40-byte record (key + little-endian
/// timestamp), or 64 hexadecimal digits with optional whitespace around them.
pub fn parse_key(bytes: &[u8]) -> Result<KeyRecord, String> {
    let mut key = [0u8; KEY_LEN];
    match bytes.len() {
        KEY_LEN => {
            key.copy_from_slice(bytes);
            Ok(KeyRecord {
                key: SecretKey(key),
                timestamp: 0,
            })
        }
        PX4_RECORD_LEN => {
            key.copy_from_slice(&bytes[..KEY_LEN]);
            let mut ts = [0u8; 8];
            ts.copy_from_slice(&bytes[KEY_LEN..]);
            Ok(KeyRecord {
                key: SecretKey(key),
                timestamp: u64::from_le_bytes(ts),
            })
        }
        n => {
            let text = std::str::from_utf8(bytes)
                .map_err(|_| format_reason(n))?
                .trim();
            if text.len() != 2 * KEY_LEN {
                return Err(format_reason(n));
            }
            for (slot, pair) in key.iter_mut().zip(text.as_bytes().chunks(2)) {
                let pair = std::str::from_utf8(pair).map_err(|_| format_reason(n))?;
                *slot = u8::from_str_radix(pair, 16).map_err(|_| format_reason(n))?;
            }
            Ok(KeyRecord {
                key: SecretKey(key),
                timestamp: 0,
            })
        }
    }
}

fn format_reason(n: usize) -> String {
    format!(
        "holds {n} bytes that are neither 64 hexadecimal digits, nor 32 raw key bytes, nor PX4's \
         40-byte record (key, then a little-endian u64 timestamp)"
    )
}

/// Refuses a key file that group or others may read or write: the secret is the whole defence.
pub fn check_private(path: &Path) -> Result<(), KeyFileError> {
    let meta = fs::metadata(path).map_err(|source| KeyFileError::Io {
        path: path.to_path_buf(),
        source,
    })?;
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
    Ok(())
}

/// Loads a key file (see [`parse_key`]) after checking its permissions.
pub fn load_key_file(path: &Path) -> Result<KeyRecord, KeyFileError> {
    check_private(path)?;
    let bytes = fs::read(path).map_err(|source| KeyFileError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    parse_key(&bytes).map_err(|reason| KeyFileError::Format {
        path: path.to_path_buf(),
        reason,
    })
}

/// Creates the state directory (mode 0700) if it is missing.
pub fn prepare_key_dir(dir: &Path) -> Result<(), KeyFileError> {
    let io_err = |source| KeyFileError::Io {
        path: dir.to_path_buf(),
        source,
    };
    if dir.is_dir() {
        return Ok(());
    }
    fs::create_dir_all(dir).map_err(io_err)?;
    fs::set_permissions(dir, fs::Permissions::from_mode(0o700)).map_err(io_err)
}

/// Writes PX4's 40-byte record atomically (a 0600 temporary file renamed over the old one).
pub fn write_record(path: &Path, record: &KeyRecord) -> Result<(), KeyFileError> {
    let io_err = |source| KeyFileError::Io {
        path: path.to_path_buf(),
        source,
    };
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    let tmp = PathBuf::from(tmp);
    let _ = fs::remove_file(&tmp);
    let mut f = fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .mode(0o600)
        .open(&tmp)
        .map_err(io_err)?;
    let mut bytes = [0u8; PX4_RECORD_LEN];
    bytes[..KEY_LEN].copy_from_slice(record.key.bytes());
    bytes[KEY_LEN..].copy_from_slice(&record.timestamp.to_le_bytes());
    f.write_all(&bytes)
        .and_then(|()| f.sync_all())
        .map_err(io_err)?;
    drop(f);
    fs::rename(&tmp, path).map_err(io_err)
}

/// A signing timestamp (10 µs ticks since 2015-01-01) for a time since the Unix epoch.
pub fn timestamp_from_unix(since_unix: Duration) -> u64 {
    let ticks = since_unix.as_micros() / 10;
    let epoch = u128::from(EPOCH_2015_UNIX_S * TICKS_PER_S);
    u64::try_from(ticks.saturating_sub(epoch)).unwrap_or(u64::MAX)
}

/// The signing timestamp of the wall clock now (0 if the clock is before 2015).
pub fn wall_timestamp() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(timestamp_from_unix)
        .unwrap_or(0)
}

/// Where a vehicle's signing clock comes from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SigningClock {
    /// The host's clock, as PX4 SITL reads its system time (the paced simulator).
    Wall,
    /// `epoch` plus the simulated time (the lockstep API, which reads no clock while it runs).
    SimTime { epoch: u64 },
}

impl SigningClock {
    /// The clock's timestamp at simulated time `t_s`.
    pub fn now(&self, t_s: f64) -> u64 {
        let t = match *self {
            SigningClock::Wall => wall_timestamp(),
            SigningClock::SimTime { epoch } => {
                epoch.saturating_add((t_s.max(0.0) * TICKS_PER_S as f64) as u64)
            }
        };
        t.min(MAX_TIMESTAMP)
    }
}

/// How a run signs. All `None`: no signing, as today and as PX4 without a key.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct SigningConfig {
    /// A directory keeping each vehicle's key and timestamp (PX4's SD card): read at start,
    /// written when SETUP_SIGNING provisions, changes or clears a key and at the end of a paced
    /// run. Without it SETUP_SIGNING is refused, as PX4 refuses a key it cannot store.
    pub key_dir: Option<PathBuf>,
    /// A key every vehicle starts with when `key_dir` holds no record of its own.
    pub key_file: Option<PathBuf>,
    /// Lockstep only: the signing timestamp at simulated time 0; `None` takes the wall clock
    /// once, when the lockstep simulator is built.
    pub lockstep_epoch: Option<u64>,
}

impl SigningConfig {
    /// The record of vehicle `index` in the state directory `dir`.
    pub fn state_file(dir: &Path, index: usize) -> PathBuf {
        dir.join(format!("vehicle-{index}-mavlink-signing-key.bin"))
    }

    pub fn is_configured(&self) -> bool {
        self.key_dir.is_some() || self.key_file.is_some()
    }
}

/// What signing did with one vehicle's traffic.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SigningCounters {
    /// Frames dropped for carrying no signature (MAVLink 1 frames included).
    pub unsigned: u64,
    /// Frames dropped because their signature does not match the key.
    pub bad_signature: u64,
    /// Correctly signed frames dropped for a timestamp not newer than their stream's last one,
    /// or, for a stream never seen, more than a minute behind the vehicle's.
    pub replayed: u64,
    /// Frames without a valid signature let through because PX4 accepts that message unsigned.
    pub accepted_unsigned: u64,
    /// SETUP_SIGNING messages that set, changed or cleared the key.
    pub setup_accepted: u64,
    /// SETUP_SIGNING messages refused (armed, nowhere to store the key, or the store failed).
    pub setup_refused: u64,
}

impl SigningCounters {
    pub fn dropped(&self) -> u64 {
        self.unsigned + self.bad_signature + self.replayed
    }

    pub fn add(&mut self, o: &SigningCounters) {
        self.unsigned += o.unsigned;
        self.bad_signature += o.bad_signature;
        self.replayed += o.replayed;
        self.accepted_unsigned += o.accepted_unsigned;
        self.setup_accepted += o.setup_accepted;
        self.setup_refused += o.setup_refused;
    }
}

/// What the signature of a received frame says.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    Ok,
    Unsigned,
    BadSignature,
    Replayed,
}

/// Whether a received frame goes on to be handled.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Admission {
    /// Correctly signed and fresh, or the vehicle has no key.
    Verified,
    /// Without a valid signature, but a message PX4 accepts unsigned.
    Allowed,
    /// Dropped and counted.
    Dropped,
}

/// What became of a SETUP_SIGNING.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SetupOutcome {
    KeySet,
    SigningOff,
    /// A blank key while signing is already off: nothing to do.
    AlreadyOff,
    RefusedArmed,
    RefusedNoStore,
    RefusedStoreFailed,
}

/// One vehicle's signing state, shared by its links as PX4's MAVLink instances share the key
/// file and the table of signing streams (so a frame signed for one link cannot be replayed on
/// the other).
#[derive(Debug, Default)]
pub struct VehicleSigning {
    key: Option<SecretKey>,
    /// The last timestamp this vehicle signed with or accepted.
    timestamp: u64,
    /// Last accepted timestamp per (link id, system, component) of the sender.
    streams: HashMap<(u8, u8, u8), u64>,
    store: Option<PathBuf>,
    pub counters: SigningCounters,
}

impl VehicleSigning {
    /// Vehicle `index`'s state at start: its record in the state directory if there is one (a
    /// blank record means signing was turned off), else the shared key file's key.
    pub fn start(
        cfg: &SigningConfig,
        index: usize,
        key_file: Option<&KeyRecord>,
    ) -> Result<Self, KeyFileError> {
        let store = cfg
            .key_dir
            .as_deref()
            .map(|d| SigningConfig::state_file(d, index));
        let stored = match &store {
            Some(path) if path.exists() => Some(load_key_file(path)?),
            _ => None,
        };
        let record = stored.or_else(|| key_file.cloned());
        let (key, timestamp) = match record {
            Some(r) if !(r.key.is_blank() && r.timestamp == 0) => {
                (Some(r.key), r.timestamp.min(MAX_TIMESTAMP))
            }
            _ => (None, 0),
        };
        Ok(Self {
            key,
            timestamp,
            streams: HashMap::new(),
            store,
            counters: SigningCounters::default(),
        })
    }

    /// Whether a key is active (frames are signed and must be signed).
    pub fn is_active(&self) -> bool {
        self.key.is_some()
    }

    /// Signs the MAVLink 2 frame `out[start..]` (just encoded, unsigned): sets the signed flag,
    /// recomputes the CRC and appends link id, timestamp and signature. The timestamp is the
    /// clock's `now` or one more than the last one used, whichever is later.
    pub fn sign(&mut self, out: &mut Vec<u8>, start: usize, extra_crc: u8, link_id: u8, now: u64) {
        let Some(key) = &self.key else {
            return;
        };
        self.timestamp = now.max(self.timestamp + 1).min(MAX_TIMESTAMP);
        sign_frame(out, start, extra_crc, key, link_id, self.timestamp);
    }

    /// The verdict on a received frame, recording its timestamp if it is good.
    pub fn verify(&mut self, f: &RawFrame<'_>, now: u64) -> Verdict {
        let Some(key) = &self.key else {
            return Verdict::Ok;
        };
        let Some((link_id, timestamp)) = signature_fields(f) else {
            return Verdict::Unsigned;
        };
        if !signature_matches(f.bytes, key) {
            return Verdict::BadSignature;
        }
        let stream = (link_id, f.header.system_id, f.header.component_id);
        let fresh = match self.streams.get(&stream) {
            Some(&last) => timestamp > last,
            None => timestamp + NEW_STREAM_WINDOW_TICKS >= self.timestamp.max(now),
        };
        if !fresh {
            return Verdict::Replayed;
        }
        self.streams.insert(stream, timestamp);
        self.timestamp = self.timestamp.max(timestamp);
        Verdict::Ok
    }

    /// Whether a received frame may be handled: good, or without a valid signature but one of
    /// the messages PX4 accepts unsigned. Counts what it drops.
    pub fn admit(&mut self, f: &RawFrame<'_>, now: u64) -> Admission {
        let verdict = self.verify(f, now);
        if verdict == Verdict::Ok {
            return Admission::Verified;
        }
        if UNSIGNED_ALLOWED.contains(&f.message_id) {
            self.counters.accepted_unsigned += 1;
            return Admission::Allowed;
        }
        match verdict {
            Verdict::Unsigned => self.counters.unsigned += 1,
            Verdict::BadSignature => self.counters.bad_signature += 1,
            Verdict::Replayed => self.counters.replayed += 1,
            Verdict::Ok => {}
        }
        Admission::Dropped
    }

    /// SETUP_SIGNING as PX4 v1.18 takes it (it reaches here only if it was admitted, so signed
    /// with the current key when one is active): refused while armed; a blank key and timestamp
    /// turn signing off; any other key replaces the current one, stored first, with the later
    /// of the given timestamp and the clock's. Without a store it is refused.
    pub fn setup(
        &mut self,
        secret_key: [u8; KEY_LEN],
        initial_timestamp: u64,
        armed: bool,
        now: u64,
    ) -> SetupOutcome {
        let outcome = self.apply_setup(secret_key, initial_timestamp, armed, now);
        match outcome {
            SetupOutcome::KeySet | SetupOutcome::SigningOff => self.counters.setup_accepted += 1,
            SetupOutcome::AlreadyOff => {}
            _ => self.counters.setup_refused += 1,
        }
        outcome
    }

    fn apply_setup(
        &mut self,
        secret_key: [u8; KEY_LEN],
        initial_timestamp: u64,
        armed: bool,
        now: u64,
    ) -> SetupOutcome {
        if armed {
            return SetupOutcome::RefusedArmed;
        }
        let Some(store) = self.store.clone() else {
            return SetupOutcome::RefusedNoStore;
        };
        let key = SecretKey(secret_key);
        let off = key.is_blank() && initial_timestamp == 0;
        if off && self.key.is_none() {
            return SetupOutcome::AlreadyOff;
        }
        let timestamp = if off {
            0
        } else {
            initial_timestamp.max(now).min(MAX_TIMESTAMP)
        };
        let record = KeyRecord {
            key: key.clone(),
            timestamp,
        };
        if write_record(&store, &record).is_err() {
            return SetupOutcome::RefusedStoreFailed;
        }
        self.streams.clear();
        if off {
            self.key = None;
            self.timestamp = 0;
            SetupOutcome::SigningOff
        } else {
            self.key = Some(key);
            self.timestamp = timestamp;
            SetupOutcome::KeySet
        }
    }

    /// Writes the current key and timestamp back to the state directory (a graceful stop, so
    /// that the next start does not reuse timestamps). Nothing to do without a key or a store.
    pub fn persist(&self) -> Result<(), KeyFileError> {
        match (&self.key, &self.store) {
            (Some(key), Some(store)) => write_record(
                store,
                &KeyRecord {
                    key: key.clone(),
                    timestamp: self.timestamp,
                },
            ),
            _ => Ok(()),
        }
    }
}

/// Link id and timestamp of a signed MAVLink 2 frame; `None` for unsigned and MAVLink 1 frames.
pub fn signature_fields(f: &RawFrame<'_>) -> Option<(u8, u64)> {
    if f.version != mavlink::MavlinkVersion::V2 || f.bytes.len() < V2_HEADER_LEN + SIGNATURE_LEN {
        return None;
    }
    if f.bytes[2] & IFLAG_SIGNED == 0 {
        return None;
    }
    let sig = &f.bytes[f.bytes.len() - SIGNATURE_LEN..];
    let mut ts = [0u8; 8];
    ts[..6].copy_from_slice(&sig[1..7]);
    Some((sig[0], u64::from_le_bytes(ts)))
}

fn raw_of(bytes: &[u8]) -> Option<MAVLinkV2MessageRaw> {
    let mut raw = MAVLinkV2MessageRaw::new();
    raw.as_mut_slice()
        .get_mut(..bytes.len())?
        .copy_from_slice(bytes);
    Some(raw)
}

/// Whether the signature of the signed MAVLink 2 frame `bytes` is the one `key` gives.
pub fn signature_matches(bytes: &[u8], key: &SecretKey) -> bool {
    let Some(raw) = raw_of(bytes) else {
        return false;
    };
    let mut expected = [0u8; 6];
    raw.calculate_signature(key.bytes(), &mut expected);
    bytes[bytes.len() - 6..] == expected
}

/// Turns the unsigned MAVLink 2 frame `out[start..]` into a signed one (see
/// [`VehicleSigning::sign`]); also what a test uses to forge or replay frames.
pub fn sign_frame(
    out: &mut Vec<u8>,
    start: usize,
    extra_crc: u8,
    key: &SecretKey,
    link_id: u8,
    timestamp: u64,
) {
    let payload_len = usize::from(out[start + 1]);
    let crc_at = start + V2_HEADER_LEN + payload_len;
    out.truncate(crc_at);
    out[start + 2] |= IFLAG_SIGNED;
    let crc = mavlink::calculate_crc(&out[start + 1..crc_at], extra_crc);
    out.extend_from_slice(&crc.to_le_bytes());
    out.push(link_id);
    out.extend_from_slice(&timestamp.to_le_bytes()[..6]);
    out.extend_from_slice(&[0u8; 6]);
    let Some(raw) = raw_of(&out[start..]) else {
        return;
    };
    let mut signature = [0u8; 6];
    raw.calculate_signature(key.bytes(), &mut signature);
    let n = out.len();
    out[n - 6..].copy_from_slice(&signature);
}

/// The same, for a whole frame already encoded by [`frame::encode`] (tests, tools).
pub fn signed_copy(
    unsigned_frame: &[u8],
    extra_crc: u8,
    key: &SecretKey,
    link_id: u8,
    timestamp: u64,
) -> Vec<u8> {
    let mut out = unsigned_frame.to_vec();
    sign_frame(&mut out, 0, extra_crc, key, link_id, timestamp);
    out
}

/// The frames of a datagram, for tests that look at signatures: (verdict under `key`, frame
/// bytes). Uses a fresh verifier, so only the signature and flags matter, not replays.
pub fn check_datagram(datagram: &[u8], key: &SecretKey) -> Vec<(Verdict, Vec<u8>)> {
    let mut rx = frame::RxCounters::default();
    let mut out = Vec::new();
    frame::for_each_frame(datagram, &mut rx, |f| {
        let verdict = match signature_fields(&f) {
            None => Verdict::Unsigned,
            Some(_) if signature_matches(f.bytes, key) => Verdict::Ok,
            Some(_) => Verdict::BadSignature,
        };
        out.push((verdict, f.bytes.to_vec()));
    });
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::{FrameHeader, RxCounters};
    use mavlink::dialects::common::HEARTBEAT_DATA;
    use mavlink::MessageData;

    const H: FrameHeader = FrameHeader {
        system_id: 255,
        component_id: 190,
        sequence: 3,
    };

    fn key(b: u8) -> SecretKey {
        SecretKey([b; KEY_LEN])
    }

    fn active(k: SecretKey) -> VehicleSigning {
        VehicleSigning {
            key: Some(k),
            ..VehicleSigning::default()
        }
    }

    fn heartbeat_frame() -> Vec<u8> {
        let mut out = Vec::new();
        frame::encode(&mut out, H, &HEARTBEAT_DATA::default());
        out
    }

    fn verdicts(v: &mut VehicleSigning, bytes: &[u8], now: u64) -> Vec<Verdict> {
        let mut rx = RxCounters::default();
        let mut got = Vec::new();
        frame::for_each_frame(bytes, &mut rx, |f| got.push(v.verify(&f, now)));
        assert_eq!(rx.errors(), 0, "the signed frame decodes: {rx:?}");
        got
    }

    #[test]
    fn rust_mavlink_accepts_what_this_module_signs_with_the_same_key_and_no_other() {
        let signed = signed_copy(
            &heartbeat_frame(),
            HEARTBEAT_DATA::EXTRA_CRC,
            &key(7),
            2,
            wall_timestamp(),
        );
        assert_eq!(signed.len(), heartbeat_frame().len() + SIGNATURE_LEN);
        let mut raw = MAVLinkV2MessageRaw::new();
        raw.as_mut_slice()[..signed.len()].copy_from_slice(&signed);
        assert!(raw.has_valid_crc::<mavlink::dialects::common::MavMessage>());
        for (k, accepted) in [(7u8, true), (8u8, false)] {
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
    fn verdicts_good_tampered_unsigned_replayed_and_stale() {
        let mut v = active(key(1));
        let now = 50 * NEW_STREAM_WINDOW_TICKS;
        let good = signed_copy(
            &heartbeat_frame(),
            HEARTBEAT_DATA::EXTRA_CRC,
            &key(1),
            0,
            now,
        );
        assert_eq!(verdicts(&mut v, &good, now), vec![Verdict::Ok]);
        assert_eq!(verdicts(&mut v, &good, now), vec![Verdict::Replayed]);
        let mut tampered = signed_copy(
            &heartbeat_frame(),
            HEARTBEAT_DATA::EXTRA_CRC,
            &key(1),
            0,
            now + 5,
        );
        let n = tampered.len();
        tampered[n - 1] ^= 1;
        assert_eq!(
            verdicts(&mut v, &tampered, now),
            vec![Verdict::BadSignature]
        );
        assert_eq!(
            verdicts(&mut v, &heartbeat_frame(), now),
            vec![Verdict::Unsigned]
        );
        let other_link_stale = signed_copy(
            &heartbeat_frame(),
            HEARTBEAT_DATA::EXTRA_CRC,
            &key(1),
            9,
            now - NEW_STREAM_WINDOW_TICKS - 1,
        );
        assert_eq!(
            verdicts(&mut v, &other_link_stale, now),
            vec![Verdict::Replayed]
        );
        let other_link_recent = signed_copy(
            &heartbeat_frame(),
            HEARTBEAT_DATA::EXTRA_CRC,
            &key(1),
            9,
            now - NEW_STREAM_WINDOW_TICKS + 1,
        );
        assert_eq!(verdicts(&mut v, &other_link_recent, now), vec![Verdict::Ok]);
    }

    #[test]
    fn outgoing_timestamps_never_repeat_even_if_the_clock_stands_still_or_goes_back() {
        let mut v = active(key(3));
        let mut seen = Vec::new();
        for now in [100, 100, 100, 90, 200] {
            let mut out = heartbeat_frame();
            v.sign(&mut out, 0, HEARTBEAT_DATA::EXTRA_CRC, 0, now);
            let mut rx = RxCounters::default();
            frame::for_each_frame(&out, &mut rx, |f| {
                seen.push(signature_fields(&f).unwrap().1);
                assert!(signature_matches(f.bytes, &key(3)));
            });
        }
        assert_eq!(seen, vec![100, 101, 102, 103, 200]);
    }

    #[test]
    fn key_files_hex_raw_and_px4_records_parse_and_anything_else_is_named() {
        let hex = "00".repeat(31) + "ff\n";
        let r = parse_key(hex.as_bytes()).unwrap();
        assert_eq!(r.key.bytes()[31], 0xff);
        assert_eq!(r.timestamp, 0);
        assert_eq!(parse_key(&[5u8; 32]).unwrap().key, key(5));
        let mut px4 = vec![6u8; 32];
        px4.extend_from_slice(&77u64.to_le_bytes());
        assert_eq!(parse_key(&px4).unwrap().timestamp, 77);
        let e = parse_key(b"zz").unwrap_err();
        assert!(e.contains("2 bytes") && e.contains("64 hexadecimal"), "{e}");
        assert!(parse_key(("g".repeat(64)).as_bytes()).is_err());
        assert!(
            format!("{:?}", key(9)).contains(".."),
            "the key is never printed"
        );
    }

    fn temp_dir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("vs-signing-{name}-{}", std::process::id()));
        let _ = fs::remove_dir_all(&d);
        fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn a_group_or_world_readable_key_file_is_refused_with_its_name_and_mode() {
        let d = temp_dir("perm");
        let p = d.join("k.hex");
        fs::write(&p, "11".repeat(32)).unwrap();
        fs::set_permissions(&p, fs::Permissions::from_mode(0o644)).unwrap();
        let e = load_key_file(&p).unwrap_err().to_string();
        assert!(
            e.contains(&p.display().to_string()) && e.contains("0644"),
            "{e}"
        );
        fs::set_permissions(&p, fs::Permissions::from_mode(0o600)).unwrap();
        assert_eq!(load_key_file(&p).unwrap().key, key(0x11));
        let _ = fs::remove_dir_all(&d);
    }

    #[test]
    fn setup_signing_stores_the_key_refuses_when_armed_and_a_blank_key_turns_signing_off() {
        let d = temp_dir("setup");
        let cfg = SigningConfig {
            key_dir: Some(d.clone()),
            ..SigningConfig::default()
        };
        let mut v = VehicleSigning::start(&cfg, 2, None).unwrap();
        assert!(!v.is_active());
        assert_eq!(v.setup([4; 32], 10, true, 500), SetupOutcome::RefusedArmed);
        assert!(!v.is_active());
        assert_eq!(v.setup([4; 32], 10, false, 500), SetupOutcome::KeySet);
        let path = SigningConfig::state_file(&d, 2);
        let stored = load_key_file(&path).unwrap();
        assert_eq!((stored.key, stored.timestamp), (key(4), 500));
        let again = VehicleSigning::start(&cfg, 2, None).unwrap();
        assert!(again.is_active() && again.timestamp == 500);
        assert_eq!(v.setup([0; 32], 0, false, 600), SetupOutcome::SigningOff);
        assert!(!v.is_active());
        let off = VehicleSigning::start(&cfg, 2, Some(&load_key_file(&path).unwrap())).unwrap();
        assert!(!off.is_active(), "a blank record wins over the key file");
        assert_eq!(v.counters.setup_accepted, 2);
        assert_eq!(v.counters.setup_refused, 1);
        let mut no_store = VehicleSigning::default();
        assert_eq!(
            no_store.setup([4; 32], 10, false, 500),
            SetupOutcome::RefusedNoStore
        );
        let _ = fs::remove_dir_all(&d);
    }
}
