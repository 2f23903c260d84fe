//! One MAVLink link per vehicle over UDP: the socket, the GCS heartbeat, the receive loop that
//! validates every frame before it reaches the telemetry store, and COMMAND_LONG with its
//! COMMAND_ACK, retries and timeout.
//!
//! `udpin` links behave like rust-mavlink's (reply to the peer heard last) with one difference
//! that matters with an impersonator on the network: only a valid frame from the configured
//! system id moves the reply address.

use std::net::SocketAddr;
use std::sync::atomic::{AtomicU64, AtomicU8, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use mavlink::dialects::common::{
    MavAutopilot, MavCmd, MavMessage, MavModeFlag, MavResult, MavState, MavType, COMMAND_LONG_DATA,
    HEARTBEAT_DATA,
};
use mavlink::{MAVLinkV2MessageRaw, MavHeader};
use tokio::net::UdpSocket;
use tokio::sync::mpsc;

use super::config::{LinkAddress, VehicleConfig};
use super::events::{EventKind, Events};
use super::frame::{encode, parse_datagram};
use super::record::Recorder;
use super::telemetry::{HeartbeatInfo, Store};

/// How a command ended when it did not end in MAV_RESULT_ACCEPTED.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CommandError {
    #[error("{command} refused by the vehicle: {result}")]
    Refused { command: String, result: String },
    #[error("{command}: no COMMAND_ACK after {attempts} attempts ({timeout_s} s each)")]
    Timeout {
        command: String,
        attempts: u32,
        timeout_s: f64,
    },
    #[error("{command}: the link has no peer yet (nothing heard from the vehicle)")]
    NoPeer { command: String },
}

struct Pending {
    command: u32,
    tx: mpsc::UnboundedSender<MavResult>,
}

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
    socket: UdpSocket,
    peer: Mutex<Option<SocketAddr>>,
    seq: AtomicU8,
    gcs_system_id: u8,
    gcs_component_id: u8,
    recorder: Option<Arc<Recorder>>,
    pending: Mutex<Vec<Pending>>,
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
        let (socket, peer) = match v.address {
            LinkAddress::UdpIn(a) => (UdpSocket::bind(a).await, None),
            LinkAddress::UdpOut(a) => {
                let local: SocketAddr = if a.is_ipv4() { "0.0.0.0:0" } else { "[::]:0" }
                    .parse()
                    .expect("literal");
                (UdpSocket::bind(local).await, Some(a))
            }
        };
        let socket = socket.map_err(|e| {
            std::io::Error::new(e.kind(), format!("{} ({}): {e}", v.name, v.address))
        })?;
        Ok(Arc::new(Link {
            index,
            name: v.name.clone(),
            address: v.address,
            system_id: v.system_id,
            component_id: v.component_id,
            socket,
            peer: Mutex::new(peer),
            seq: AtomicU8::new(0),
            gcs_system_id,
            gcs_component_id,
            recorder,
            pending: Mutex::new(Vec::new()),
            counters: LinkCounters::default(),
        }))
    }

    pub fn local_addr(&self) -> std::io::Result<SocketAddr> {
        self.socket.local_addr()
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
        let header = MavHeader {
            system_id: self.gcs_system_id as u32,
            component_id: self.gcs_component_id,
            sequence: self.seq.fetch_add(1, Ordering::Relaxed),
        };
        let mut raw = MAVLinkV2MessageRaw::new();
        let bytes = encode(&mut raw, header, msg);
        if let Some(r) = &self.recorder {
            r.frame(bytes);
        }
        match self.socket.try_send_to(bytes, peer) {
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

    /// Sends COMMAND_LONG and waits for its COMMAND_ACK, resending up to `attempts` times (with
    /// `confirmation` counting up, as MAVLink asks).
    pub async fn command(
        &self,
        command: MavCmd,
        params: [f32; 7],
        attempts: u32,
        timeout: Duration,
    ) -> Result<(), CommandError> {
        let name = format!("{command:?}");
        if self.peer().is_none() {
            return Err(CommandError::NoPeer { command: name });
        }
        let attempts = attempts.max(1);
        for attempt in 0..attempts {
            let mut rx = self.expect_ack(command);
            let msg = MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
                param1: params[0],
                param2: params[1],
                param3: params[2],
                param4: params[3],
                param5: params[4],
                param6: params[5],
                param7: params[6],
                command,
                target_system: self.system_id,
                target_component: self.component_id,
                confirmation: attempt.min(255) as u8,
            });
            self.send(&msg);
            let mut result = tokio::time::timeout(timeout, rx.recv()).await;
            // IN_PROGRESS promises a final ack for the same command: wait for it, do not resend.
            while let Ok(Some(MavResult::MAV_RESULT_IN_PROGRESS)) = result {
                result = tokio::time::timeout(timeout, rx.recv()).await;
            }
            drop(rx);
            match result {
                Ok(Some(MavResult::MAV_RESULT_ACCEPTED)) => return Ok(()),
                Ok(Some(MavResult::MAV_RESULT_TEMPORARILY_REJECTED)) if attempt + 1 < attempts => {
                    tokio::time::sleep(timeout / 2).await;
                }
                Ok(Some(other)) => {
                    return Err(CommandError::Refused {
                        command: name,
                        result: format!("{other:?}"),
                    })
                }
                Ok(None) | Err(_) => {}
            }
        }
        Err(CommandError::Timeout {
            command: name,
            attempts,
            timeout_s: timeout.as_secs_f64(),
        })
    }

    /// Registers interest in the COMMAND_ACKs for `command` until the receiver is dropped.
    fn expect_ack(&self, command: MavCmd) -> mpsc::UnboundedReceiver<MavResult> {
        let (tx, rx) = mpsc::unbounded_channel();
        let mut pending = self.pending.lock().unwrap_or_else(|p| p.into_inner());
        pending.retain(|p| !p.tx.is_closed());
        pending.push(Pending {
            command: command as u32,
            tx,
        });
        rx
    }

    fn resolve_ack(&self, command: u32, result: MavResult) {
        let mut pending = self.pending.lock().unwrap_or_else(|p| p.into_inner());
        // Waiters whose attempt timed out are gone: the ack belongs to the one still listening.
        pending.retain(|p| !p.tx.is_closed());
        if let Some(p) = pending.iter().find(|p| p.command == command) {
            let _ = p.tx.send(result);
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

    /// Receives, validates and files every frame. Only position (x, y, z), attitude, heartbeat,
    /// landed state, acks and status texts are read; everything else is ignored.
    pub async fn receive_loop(self: Arc<Self>, store: Arc<Store>, events: Arc<Events>) {
        let mut buf = vec![0u8; 65_536];
        let mut connected = false;
        loop {
            let (n, from) = match self.socket.recv_from(&mut buf).await {
                Ok(x) => x,
                Err(e) => {
                    // ICMP "port unreachable" surfaces here on some systems: not fatal for UDP.
                    tracing::debug!("{}: receive error {e}", self.name);
                    tokio::time::sleep(Duration::from_millis(10)).await;
                    continue;
                }
            };
            let now = Instant::now();
            let j = self.index;
            parse_datagram(&buf[..n], |r| {
                let (frame, bytes) = match r {
                    Ok(x) => x,
                    Err(e) => {
                        tracing::trace!("{}: dropped bytes from {from}: {e}", self.name);
                        store.count_drop(j, |d| d.undecodable += 1);
                        return;
                    }
                };
                if frame.header.system_id != self.system_id as u32 {
                    store.count_drop(j, |d| d.wrong_system += 1);
                    return;
                }
                if let LinkAddress::UdpIn(_) = self.address {
                    *self.peer.lock().unwrap_or_else(|p| p.into_inner()) = Some(from);
                }
                if let Some(r) = &self.recorder {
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
                        if !connected {
                            connected = true;
                            events.emit(Some(&self.name), EventKind::Connected);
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
                        self.resolve_ack(d.command as u32, d.result)
                    }
                    MavMessage::STATUSTEXT(d) => {
                        let text = String::from_utf8_lossy(&d.text[..])
                            .trim_end_matches('\0')
                            .to_string();
                        events.emit(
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
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::service::config::VehicleConfig;
    use mavlink::dialects::common::{MavResult, COMMAND_ACK_DATA};
    use nalgebra::{Matrix3, Vector3};

    /// A fake vehicle (system 7) that answers the n-th COMMAND_LONG attempt per `script`.
    async fn fake_vehicle(
        script: Vec<Option<Vec<MavResult>>>,
    ) -> (std::net::SocketAddr, tokio::task::JoinHandle<u32>) {
        let sock = UdpSocket::bind("127.0.0.1:0").await.unwrap();
        let addr = sock.local_addr().unwrap();
        let h = tokio::spawn(async move {
            let mut buf = [0u8; 600];
            let mut seen = 0u32;
            for replies in script {
                // Skip heartbeats until a COMMAND_LONG arrives.
                let (from, cmd) = loop {
                    let (n, from) = sock.recv_from(&mut buf).await.unwrap();
                    let mut found = None;
                    parse_datagram(&buf[..n], |r| {
                        if let Ok((f, _)) = r {
                            if let MavMessage::COMMAND_LONG(c) = f.msg {
                                found = Some(c.command);
                            }
                        }
                    });
                    if let Some(c) = found {
                        break (from, c);
                    }
                };
                seen += 1;
                for result in replies.into_iter().flatten() {
                    let mut raw = MAVLinkV2MessageRaw::new();
                    let ack = MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
                        command: cmd,
                        result,
                    });
                    let header = MavHeader {
                        system_id: 7,
                        component_id: 1,
                        sequence: 0,
                    };
                    sock.send_to(encode(&mut raw, header, &ack), from)
                        .await
                        .unwrap();
                }
            }
            seen
        });
        (addr, h)
    }

    async fn link_to(addr: std::net::SocketAddr) -> Arc<Link> {
        let v = VehicleConfig {
            name: "fake".into(),
            address: LinkAddress::UdpOut(addr),
            system_id: 7,
            component_id: 1,
            mass_kg: 1.0,
            thrust_max_n: 20.0,
            inertia_kgm2: Matrix3::identity(),
            origin_ned_m: Vector3::zeros(),
        };
        let link = Link::open(0, &v, 255, 190, None).await.unwrap();
        let store = Arc::new(Store::new(1));
        let events = Arc::new(Events::new(Instant::now()));
        tokio::spawn(link.clone().receive_loop(store, events));
        link
    }

    #[tokio::test]
    async fn a_lost_ack_is_retried_and_the_retry_is_matched() {
        let (addr, fake) =
            fake_vehicle(vec![None, Some(vec![MavResult::MAV_RESULT_ACCEPTED])]).await;
        let link = link_to(addr).await;
        let r = link
            .command(
                MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
                [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
                4,
                Duration::from_millis(200),
            )
            .await;
        assert_eq!(r, Ok(()));
        assert_eq!(
            fake.await.unwrap(),
            2,
            "the command must have been sent twice"
        );
    }

    #[tokio::test]
    async fn in_progress_waits_for_the_final_ack_without_resending() {
        let (addr, fake) = fake_vehicle(vec![Some(vec![
            MavResult::MAV_RESULT_IN_PROGRESS,
            MavResult::MAV_RESULT_DENIED,
        ])])
        .await;
        let link = link_to(addr).await;
        let r = link
            .command(
                MavCmd::MAV_CMD_DO_SET_MODE,
                [1.0, 6.0, 0.0, 0.0, 0.0, 0.0, 0.0],
                4,
                Duration::from_millis(300),
            )
            .await;
        assert!(
            matches!(r, Err(CommandError::Refused { ref result, .. }) if result.contains("DENIED")),
            "{r:?}"
        );
        assert_eq!(fake.await.unwrap(), 1);
    }

    #[tokio::test]
    async fn no_ack_at_all_is_a_timeout_naming_the_attempts() {
        let (addr, _fake) = fake_vehicle(vec![None, None, None]).await;
        let link = link_to(addr).await;
        let r = link
            .command(
                MavCmd::MAV_CMD_NAV_LAND,
                [0.0; 7],
                3,
                Duration::from_millis(100),
            )
            .await;
        assert!(
            matches!(r, Err(CommandError::Timeout { attempts: 3, .. })),
            "{r:?}"
        );
    }
}
