//! One MAVLink link per vehicle over UDP: the socket, the GCS heartbeat, and the receive loop that
//! validates every frame before it reaches the telemetry store (acks included: the control tick
//! sends every command and matches its COMMAND_ACK, `service/commands.rs`).
//!
//! `udpin` links behave like rust-mavlink's (reply to the peer heard last) with one difference
//! that matters with an impersonator on the network: only a valid frame from the configured
//! system id moves the reply address.
//!
//! The socket is registered with the runtime for reading only: registered for writing too (as
//! `tokio::net::UdpSocket` does), every datagram sent would wake the reactor with a
//! writability event nobody waits for, a thousand per tick at N = 1000. A woken link reads all
//! its queued datagrams in one call ([`super::mmsg`]).

use std::cell::RefCell;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicU64, AtomicU8, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use mavlink::dialects::common::{
    MavAutopilot, MavMessage, MavModeFlag, MavState, MavType, HEARTBEAT_DATA,
};
use mavlink::{MAVLinkV2MessageRaw, MavHeader};
use tokio::io::unix::AsyncFd;
use tokio::io::Interest;

use super::config::{LinkAddress, VehicleConfig};
use super::events::{EventKind, Events};
use super::frame::{encode, parse_datagram, FrameError};
use super::mmsg::RecvBatch;
use super::record::Recorder;
use super::signing::{SignatureDrops, Signer, SigningKey, Verdict, Verifier};
use super::telemetry::{HeartbeatInfo, Store};

/// How long a vehicle's address stays its link's only accepted source after its last valid
/// frame (MAVSDK's disconnect threshold): a vehicle that restarts on another port is heard again
/// after that.
pub const PEER_LOCK: Duration = Duration::from_secs(3);

/// Per-link traffic counters.
#[derive(Debug, Default)]
pub struct LinkCounters {
    pub frames_sent: AtomicU64,
    pub send_failures: AtomicU64,
}

/// A vehicle's link.
pub struct Link {
    pub index: usize,
    pub name: String,
    pub address: LinkAddress,
    pub system_id: u8,
    pub component_id: u8,
    /// Registered with the runtime for readability only.
    socket: AsyncFd<std::net::UdpSocket>,
    /// The same socket (a duplicated descriptor) for sending: a plain non-blocking `send_to`
    /// just sends (UDP is writable unless its buffer is full, which is then counted as a
    /// failure), from whichever thread sends, without the runtime.
    sender: std::net::UdpSocket,
    peer: Mutex<Option<SocketAddr>>,
    seq: AtomicU8,
    gcs_system_id: u8,
    gcs_component_id: u8,
    recorder: Option<Arc<Recorder>>,
    /// Signs every frame sent when the vehicle has a key (docs/signing.md).
    signer: Option<Signer>,
    key: Option<SigningKey>,
    pub counters: LinkCounters,
}

impl std::fmt::Debug for Link {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Link")
            .field("name", &self.name)
            .field("address", &self.address)
            .finish()
    }
}

impl Link {
    /// Opens the socket of a vehicle's link.
    pub async fn open(
        index: usize,
        v: &VehicleConfig,
        gcs_system_id: u8,
        gcs_component_id: u8,
        recorder: Option<Arc<Recorder>>,
    ) -> std::io::Result<Arc<Link>> {
        let (bind_to, peer) = match v.address {
            LinkAddress::UdpIn(a) => (a, None),
            LinkAddress::UdpOut(a) => {
                // Talking to a peer on loopback needs no other interface.
                let ip: std::net::IpAddr = match (a.is_ipv4(), a.ip().is_loopback()) {
                    (true, true) => std::net::Ipv4Addr::LOCALHOST.into(),
                    (true, false) => std::net::Ipv4Addr::UNSPECIFIED.into(),
                    (false, true) => std::net::Ipv6Addr::LOCALHOST.into(),
                    (false, false) => std::net::Ipv6Addr::UNSPECIFIED.into(),
                };
                (SocketAddr::new(ip, 0), Some(a))
            }
        };
        let named = |e: std::io::Error| {
            std::io::Error::new(e.kind(), format!("{} ({}): {e}", v.name, v.address))
        };
        let std_socket = std::net::UdpSocket::bind(bind_to).map_err(named)?;
        std_socket.set_nonblocking(true).map_err(named)?;
        let sender = std_socket.try_clone().map_err(named)?;
        // SAFETY: a std UdpSocket owns its descriptor, which stays open and the same until
        // the AsyncFd (its owner from here) is dropped.
        let socket = unsafe { AsyncFd::register_with_interest(std_socket, Interest::READABLE) }
            .map_err(|e| named(e.into()))?;
        Ok(Arc::new(Link {
            index,
            name: v.name.clone(),
            address: v.address,
            system_id: v.system_id,
            component_id: v.component_id,
            socket,
            sender,
            peer: Mutex::new(peer),
            seq: AtomicU8::new(0),
            gcs_system_id,
            gcs_component_id,
            recorder,
            signer: link_signer(index, v),
            key: v.signing_key.clone(),
            counters: LinkCounters::default(),
        }))
    }

    pub fn local_addr(&self) -> std::io::Result<SocketAddr> {
        self.socket.get_ref().local_addr()
    }

    pub fn peer(&self) -> Option<SocketAddr> {
        *self.peer.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Sends a message as the GCS without waiting: `false` when there is no peer yet or the
    /// socket refused it (counted).
    pub fn send(&self, msg: &MavMessage) -> bool {
        let Some(peer) = self.peer() else {
            return false;
        };
        let mut raw = MAVLinkV2MessageRaw::new();
        let bytes = self.encode(&mut raw, msg);
        self.send_encoded(bytes, peer)
    }

    /// `msg` as the next frame of this link (sequence number, signature when the vehicle has a
    /// key), recorded if the service records.
    pub fn encode<'a>(&self, raw: &'a mut MAVLinkV2MessageRaw, msg: &MavMessage) -> &'a [u8] {
        let header = MavHeader {
            system_id: self.gcs_system_id as u32,
            component_id: self.gcs_component_id,
            sequence: self.seq.fetch_add(1, Ordering::Relaxed),
        };
        let bytes = match &self.signer {
            Some(s) => s.encode(raw, header, msg),
            None => encode(raw, header, msg),
        };
        if let Some(r) = &self.recorder {
            r.frame(bytes);
        }
        bytes
    }

    /// Puts an encoded frame on the wire to `peer` without waiting; `false` (counted) when the
    /// socket refused it.
    pub fn send_encoded(&self, bytes: &[u8], peer: SocketAddr) -> bool {
        match self.sender.send_to(bytes, peer) {
            Ok(_) => {
                self.counters.frames_sent.fetch_add(1, Ordering::Relaxed);
                true
            }
            Err(_) => {
                self.counters.send_failures.fetch_add(1, Ordering::Relaxed);
                false
            }
        }
    }

    /// The GCS heartbeat (MAV_TYPE_GCS) at 1 Hz, as PX4 expects from a ground station.
    pub async fn heartbeat_loop(self: Arc<Self>) {
        let hb = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 0,
            mavtype: MavType::MAV_TYPE_GCS,
            autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
            base_mode: MavModeFlag::empty(),
            system_status: MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        });
        let mut every = tokio::time::interval(Duration::from_secs(1));
        loop {
            every.tick().await;
            self.send(&hb);
        }
    }

    /// Receives, validates and files every datagram (see [`Ingest`]).
    pub async fn receive_loop(self: Arc<Self>, store: Arc<Store>, events: Arc<Events>) {
        let mut ingest = Ingest::new(self.index, &self.name, self.system_id, self.component_id)
            .with_key(self.key.clone());
        // When the peer last sent a valid frame: while it is heard, datagrams from any other
        // address are someone else's (a second process with the same system id on the same
        // port, seen on a shared machine) and are dropped before they are read.
        let mut peer_heard: Option<Instant> = None;
        loop {
            let mut ready = match self.socket.readable().await {
                Ok(r) => r,
                Err(e) => {
                    tracing::debug!("{}: receive error {e}", self.name);
                    tokio::time::sleep(Duration::from_millis(10)).await;
                    continue;
                }
            };
            // The batch is the worker thread's, not the link's (64 KiB a slot): used only
            // between two awaits, so a task moved to another worker finds that worker's.
            let got = BATCH.with_borrow_mut(|batch| match batch.recv(ready.get_inner()) {
                Ok(n) => {
                    let now = Instant::now();
                    for i in 0..n {
                        let (bytes, from) = batch.get(i);
                        self.file(
                            bytes,
                            from,
                            now,
                            &mut peer_heard,
                            &mut ingest,
                            &store,
                            &events,
                        );
                    }
                    Ok(n < batch.slots())
                }
                Err(e) => Err(e),
            });
            match got {
                // A short batch read the queue empty: readiness is cleared (a datagram that
                // came since has raised a new readiness event, which clearing keeps).
                Ok(true) => ready.clear_ready(),
                Ok(false) => {}
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => ready.clear_ready(),
                Err(e) => {
                    // ICMP "port unreachable" surfaces here on some systems: not fatal for UDP.
                    tracing::debug!("{}: receive error {e}", self.name);
                    drop(ready);
                    tokio::time::sleep(Duration::from_millis(10)).await;
                }
            }
        }
    }

    /// One datagram received at `now` from `from`: dropped if it comes from another source
    /// while the peer is heard, else validated and filed; a valid one moves an `udpin` link's
    /// reply address.
    #[allow(clippy::too_many_arguments)]
    fn file(
        &self,
        bytes: &[u8],
        from: Option<SocketAddr>,
        now: Instant,
        peer_heard: &mut Option<Instant>,
        ingest: &mut Ingest,
        store: &Store,
        events: &Events,
    ) {
        let current = self.peer();
        let other = current.is_some_and(|p| Some(p) != from);
        let locked = match self.address {
            LinkAddress::UdpOut(_) => other,
            LinkAddress::UdpIn(_) => {
                other && peer_heard.is_some_and(|t| now.duration_since(t) < PEER_LOCK)
            }
        };
        if locked {
            store.count_drop(self.index, |d| d.other_source += 1);
            return;
        }
        let valid = ingest.datagram(bytes, now, store, events, self.recorder.as_deref());
        if valid {
            *peer_heard = Some(now);
            if let (LinkAddress::UdpIn(_), Some(from)) = (self.address, from) {
                *self.peer.lock().unwrap_or_else(|p| p.into_inner()) = Some(from);
            }
        }
    }
}

/// Datagrams a receive reads at most: PX4 streams a few messages per vehicle per tick, which
/// a woken link usually finds queued together.
const BATCH_SLOTS: usize = 8;

thread_local! {
    static BATCH: RefCell<RecvBatch> = RefCell::new(RecvBatch::new(BATCH_SLOTS));
}

/// What signs vehicle `index`'s link, if it has a key. The link id is the vehicle's index: one
/// stream per link, as the spec asks.
pub fn link_signer(index: usize, v: &VehicleConfig) -> Option<Signer> {
    v.signing_key
        .clone()
        .map(|k| Signer::new(k, (index % 256) as u8))
}

/// The receive path of one vehicle without its socket: every frame of a datagram is checked
/// (decodes, comes from the configured system id) and filed in the store, or dropped and
/// counted. Only position (x, y, z), attitude, heartbeat, landed state, acks and status texts
/// are read; everything else is ignored. The in-process lockstep tests drive it directly.
pub struct Ingest {
    index: usize,
    name: String,
    system_id: u8,
    component_id: u8,
    connected: bool,
    /// Checks every frame's signature when the vehicle has a key: an unsigned, wrongly signed
    /// or replayed frame is dropped before anything reads it.
    verifier: Option<Verifier>,
}

impl Ingest {
    pub fn new(index: usize, name: &str, system_id: u8, component_id: u8) -> Self {
        Self {
            index,
            name: name.to_string(),
            system_id,
            component_id,
            connected: false,
            verifier: None,
        }
    }

    /// With `key`, only frames signed with it get in (docs/signing.md).
    pub fn with_key(mut self, key: Option<SigningKey>) -> Self {
        self.verifier = key.map(Verifier::new);
        self
    }

    /// Files one datagram received at `now` (COMMAND_ACKs go to the store's mailbox for the
    /// control tick). Returns whether
    /// it held a valid frame from the configured system (only such a frame may move an
    /// `udpin` link's reply address).
    pub fn datagram(
        &mut self,
        bytes: &[u8],
        now: Instant,
        store: &Store,
        events: &Events,
        recorder: Option<&Recorder>,
    ) -> bool {
        let j = self.index;
        let mut valid = false;
        parse_datagram(bytes, |r| {
            let (frame, bytes) = match r {
                Ok(x) => x,
                Err(e) => {
                    tracing::trace!("{}: dropped bytes: {e}", self.name);
                    store.count_drop(j, |d| match e {
                        FrameError::UnknownMessage(_) => d.unknown_message += 1,
                        FrameError::BadPayload(_) => d.unknown_value += 1,
                        _ => d.undecodable += 1,
                    });
                    return;
                }
            };
            if let Some(v) = &mut self.verifier {
                let verdict = v.verify(bytes);
                if verdict != Verdict::Ok {
                    let mut drops = SignatureDrops::default();
                    drops.count(verdict);
                    tracing::trace!("{}: dropped a frame: {verdict:?}", self.name);
                    store.count_drop(j, |d| {
                        d.unsigned += drops.unsigned;
                        d.bad_signature += drops.bad_signature;
                        d.replayed += drops.replayed;
                    });
                    return;
                }
            }
            if frame.header.system_id != self.system_id as u32 {
                store.count_drop(j, |d| d.wrong_system += 1);
                return;
            }
            valid = true;
            if let Some(r) = recorder {
                r.frame(bytes);
            }
            store.count_frame(j);
            let from_autopilot = frame.header.component_id == self.component_id;
            match &frame.msg {
                MavMessage::HEARTBEAT(h) if from_autopilot => {
                    store.put_heartbeat(
                        j,
                        HeartbeatInfo {
                            base_mode: h.base_mode.bits(),
                            custom_mode: h.custom_mode,
                            system_status: h.system_status as u8,
                        },
                        now,
                    );
                    if !self.connected {
                        self.connected = true;
                        events.emit_seen(now, Some(&self.name), EventKind::Connected);
                    }
                }
                MavMessage::LOCAL_POSITION_NED(d) if from_autopilot => {
                    store.put_position(j, d.time_boot_ms, [d.x, d.y, d.z], now);
                }
                MavMessage::ATTITUDE_QUATERNION(d) if from_autopilot => {
                    store.put_attitude(
                        j,
                        d.time_boot_ms,
                        [d.q1, d.q2, d.q3, d.q4],
                        [d.rollspeed, d.pitchspeed, d.yawspeed],
                        now,
                    );
                }
                MavMessage::EXTENDED_SYS_STATE(d) if from_autopilot => {
                    store.put_landed_state(j, d.landed_state as u8);
                }
                MavMessage::COMMAND_ACK(d) if from_autopilot => {
                    store.put_ack(j, d.command as u32, d.result)
                }
                MavMessage::STATUSTEXT(d) => {
                    let text = String::from_utf8_lossy(&d.text[..])
                        .trim_end_matches('\0')
                        .to_string();
                    events.emit_seen(
                        now,
                        Some(&self.name),
                        EventKind::StatusText {
                            severity: d.severity as u8,
                            text,
                        },
                    );
                }
                _ => {}
            }
        });
        valid
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::service::config::VehicleConfig;
    use mavlink::dialects::common::{MavAutopilot, MavModeFlag, MavState, MavType};
    use mavlink::dialects::common::{MavResult, COMMAND_ACK_DATA};
    use nalgebra::{Matrix3, Vector3};

    #[tokio::test]
    async fn a_second_source_with_the_same_system_id_is_dropped_while_the_vehicle_is_heard() {
        let v = VehicleConfig {
            name: "uav1".into(),
            address: LinkAddress::UdpIn("127.0.0.1:0".parse().unwrap()),
            system_id: 7,
            component_id: 1,
            mass_kg: 1.0,
            thrust_max_n: 20.0,
            inertia_kgm2: Matrix3::identity(),
            origin_ned_m: Vector3::zeros(),
            signing_key: None,
        };
        let link = Link::open(0, &v, 255, 190, None).await.unwrap();
        let to = link.local_addr().unwrap();
        let store = Arc::new(Store::new(1));
        let events = Arc::new(Events::new(Instant::now()));
        tokio::spawn(link.clone().receive_loop(store.clone(), events));
        let vehicle = tokio::net::UdpSocket::bind("127.0.0.1:0").await.unwrap();
        let stranger = tokio::net::UdpSocket::bind("127.0.0.1:0").await.unwrap();
        let heartbeat = |seq| {
            let mut raw = MAVLinkV2MessageRaw::new();
            let hb = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                custom_mode: 0,
                mavtype: MavType::MAV_TYPE_QUADROTOR,
                autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
                base_mode: MavModeFlag::empty(),
                system_status: MavState::MAV_STATE_ACTIVE,
                mavlink_version: 3,
            });
            let h = MavHeader {
                system_id: 7,
                component_id: 1,
                sequence: seq,
            };
            encode(&mut raw, h, &hb).to_vec()
        };
        vehicle.send_to(&heartbeat(0), to).await.unwrap();
        tokio::time::sleep(Duration::from_millis(50)).await;
        assert_eq!(link.peer(), Some(vehicle.local_addr().unwrap()));
        for i in 0..5 {
            stranger.send_to(&heartbeat(i), to).await.unwrap();
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
        assert_eq!(link.peer(), Some(vehicle.local_addr().unwrap()), "hijacked");
        let t = store.get(0);
        assert_eq!(t.drops.other_source, 5);
        assert_eq!(t.frames_received, 1, "the stranger's frames were read");
        // Once the vehicle has been silent for PEER_LOCK, a new source is heard (a restart).
        tokio::time::sleep(PEER_LOCK).await;
        stranger.send_to(&heartbeat(9), to).await.unwrap();
        tokio::time::sleep(Duration::from_millis(50)).await;
        assert_eq!(link.peer(), Some(stranger.local_addr().unwrap()));

        // PX4 v1.15's CURRENT_MODE in Takeoff, then a heartbeat, in one datagram: one frame
        // counted as holding an unknown value, nothing as undecodable, the heartbeat read.
        let mut d = crate::service::frame::px4_current_mode_in_takeoff(MavHeader {
            system_id: 7,
            component_id: 1,
            sequence: 10,
        });
        d.extend_from_slice(&heartbeat(11));
        let before = store.get(0);
        stranger.send_to(&d, to).await.unwrap();
        tokio::time::sleep(Duration::from_millis(50)).await;
        let after = store.get(0);
        assert_eq!(after.drops.unknown_value, before.drops.unknown_value + 1);
        assert_eq!(after.drops.undecodable, before.drops.undecodable);
        assert_eq!(after.frames_received, before.frames_received + 1);
    }

    #[test]
    fn a_command_ack_is_filed_for_the_tick_and_only_from_the_autopilot() {
        let store = Store::new(1);
        let events = Events::new(Instant::now());
        let mut ingest = Ingest::new(0, "uav1", 7, 1);
        let ack = |component_id, result| {
            let mut raw = MAVLinkV2MessageRaw::new();
            let msg = MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
                command: mavlink::dialects::common::MavCmd::MAV_CMD_DO_SET_MODE,
                result,
            });
            let h = MavHeader {
                system_id: 7,
                component_id,
                sequence: 0,
            };
            encode(&mut raw, h, &msg).to_vec()
        };
        let now = Instant::now();
        ingest.datagram(
            &ack(1, MavResult::MAV_RESULT_ACCEPTED),
            now,
            &store,
            &events,
            None,
        );
        ingest.datagram(
            &ack(99, MavResult::MAV_RESULT_DENIED),
            now,
            &store,
            &events,
            None,
        );
        let mut got = Vec::new();
        store.take_acks_into(&mut got);
        assert_eq!(
            got,
            [(0, 176, MavResult::MAV_RESULT_ACCEPTED)],
            "the camera's ack is not the autopilot's"
        );
        store.take_acks_into(&mut got);
        assert!(got.is_empty(), "taken once");
    }
}
