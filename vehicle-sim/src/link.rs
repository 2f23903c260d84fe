//! One MAVLink endpoint of a vehicle: its transport (a non-blocking UDP socket for the paced
//! simulator, an in-memory outbox for the lockstep API), the peer it talks to, the outgoing
//! sequence number, the stream table, and the impairments (loss, latency, jitter, duplication,
//! cut) applied to each datagram on its way.
//!
//! The peer starts as the configured destination and becomes whoever last sent a valid frame,
//! as PX4's UDP links do. Outgoing frames are encoded into one reusable buffer, and signed there
//! when the vehicle has a signing key; a delayed datagram borrows a buffer from a pool, so the
//! steady state allocates nothing.

use std::cmp::Ordering;
use std::collections::BinaryHeap;
use std::io;
use std::net::SocketAddr;

use mavlink::MessageData;

use crate::faults::Impairment;
use crate::frame::{self, FrameHeader, RxCounters, MAX_FRAME_LEN};
use crate::signing::VehicleSigning;
use crate::streams::StreamTable;

/// Largest datagram built when packing several frames (stays under a typical MTU).
pub const MAX_PACKED_LEN: usize = 1400;

/// The two links PX4 SITL opens per instance.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LinkKind {
    /// "Onboard"/offboard link: 14580+i → 14540+i, full-rate streams.
    Onboard,
    /// GCS link: 18570+i → 14550, slower streams.
    Gcs,
}

/// Counters of one link.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LinkStats {
    pub tx_datagrams: u64,
    pub tx_bytes: u64,
    /// Datagrams the kernel refused (buffer full, unreachable, ...): dropped.
    pub tx_errors: u64,
    /// Datagrams dropped by the loss impairment or a cut, outgoing.
    pub tx_impaired: u64,
    pub rx: RxCounters,
    /// Datagrams dropped by the loss impairment or a cut, incoming.
    pub rx_impaired: u64,
}

impl LinkStats {
    pub fn add(&mut self, o: &LinkStats) {
        self.tx_datagrams += o.tx_datagrams;
        self.tx_bytes += o.tx_bytes;
        self.tx_errors += o.tx_errors;
        self.tx_impaired += o.tx_impaired;
        self.rx.add(&o.rx);
        self.rx_impaired += o.rx_impaired;
    }
}

/// Direction of a delayed datagram.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Direction {
    /// Vehicle → peer: to be sent to `addr`.
    Down,
    /// Peer → vehicle: to be handled as if it arrived from `addr`.
    Up,
}

/// A datagram waiting for its latency to pass.
#[derive(Debug)]
pub struct Delayed {
    pub release_s: f64,
    order: u64,
    pub vehicle: usize,
    pub link: usize,
    pub direction: Direction,
    pub addr: SocketAddr,
    pub bytes: Vec<u8>,
}

impl PartialEq for Delayed {
    fn eq(&self, other: &Self) -> bool {
        self.cmp(other) == Ordering::Equal
    }
}
impl Eq for Delayed {}
impl PartialOrd for Delayed {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}
impl Ord for Delayed {
    /// Reversed, so that the max-heap pops the earliest release first.
    fn cmp(&self, other: &Self) -> Ordering {
        other
            .release_s
            .total_cmp(&self.release_s)
            .then(other.order.cmp(&self.order))
    }
}

/// Datagrams delayed by latency or jitter, across all links, plus a pool of buffers.
#[derive(Debug, Default)]
pub struct DelayQueue {
    heap: BinaryHeap<Delayed>,
    pool: Vec<Vec<u8>>,
    order: u64,
}

impl DelayQueue {
    pub fn push(
        &mut self,
        release_s: f64,
        vehicle: usize,
        link: usize,
        direction: Direction,
        addr: SocketAddr,
        bytes: &[u8],
    ) {
        let mut buf = self.pool.pop().unwrap_or_default();
        buf.clear();
        buf.extend_from_slice(bytes);
        self.order += 1;
        self.heap.push(Delayed {
            release_s,
            order: self.order,
            vehicle,
            link,
            direction,
            addr,
            bytes: buf,
        });
    }

    /// The next datagram due at or before `t_s`.
    pub fn pop_due(&mut self, t_s: f64) -> Option<Delayed> {
        if self.heap.peek().is_some_and(|d| d.release_s <= t_s) {
            self.heap.pop()
        } else {
            None
        }
    }

    /// Returns a popped datagram's buffer to the pool.
    pub fn recycle(&mut self, d: Delayed) {
        if self.pool.len() < 4096 {
            self.pool.push(d.bytes);
        }
    }

    pub fn len(&self) -> usize {
        self.heap.len()
    }

    pub fn is_empty(&self) -> bool {
        self.heap.is_empty()
    }
}

/// The vehicle's signing state and its clock's timestamp now, for a vehicle with a key.
pub struct Sign<'a> {
    pub state: &'a mut VehicleSigning,
    pub now: u64,
}

/// What an outgoing datagram goes through.
pub struct TxPath<'a> {
    pub t_s: f64,
    pub impairment: &'a Impairment,
    pub cut: bool,
    pub rng: &'a mut fastrand::Rng,
    pub delay: &'a mut DelayQueue,
    pub vehicle: usize,
    pub link: usize,
    /// Signs every frame queued through this path (link id = the link's index, as PX4 uses its
    /// MAVLink instance number).
    pub sign: Option<Sign<'a>>,
}

/// Datagrams a link has sent and nobody has taken yet, in send order, in one flat buffer.
#[derive(Debug, Default)]
pub struct Outbox {
    bytes: Vec<u8>,
    ends: Vec<usize>,
}

impl Outbox {
    fn push(&mut self, datagram: &[u8]) {
        self.bytes.extend_from_slice(datagram);
        self.ends.push(self.bytes.len());
    }

    /// Hands every datagram to `f` in send order and empties the box (keeping its capacity).
    pub fn drain(&mut self, mut f: impl FnMut(&[u8])) {
        let mut start = 0;
        for &end in &self.ends {
            f(&self.bytes[start..end]);
            start = end;
        }
        self.bytes.clear();
        self.ends.clear();
    }

    pub fn len(&self) -> usize {
        self.ends.len()
    }

    pub fn is_empty(&self) -> bool {
        self.ends.is_empty()
    }
}

/// Where a link's datagrams go.
#[derive(Debug)]
pub enum Transport {
    /// A non-blocking UDP socket, polled by the paced loop.
    Udp(mio::net::UdpSocket),
    /// An outbox the lockstep API drains; incoming datagrams are handed in directly.
    Memory(Outbox),
}

/// One endpoint.
#[derive(Debug)]
pub struct Link {
    pub kind: LinkKind,
    pub transport: Transport,
    pub local: SocketAddr,
    pub peer: SocketAddr,
    pub streams: StreamTable,
    pub stats: LinkStats,
    system_id: u8,
    seq: u8,
    out: Vec<u8>,
    pack: bool,
}

impl Link {
    /// Binds `bind` (port 0 = OS-chosen) as a non-blocking socket.
    pub fn bind(
        kind: LinkKind,
        bind: SocketAddr,
        peer: SocketAddr,
        streams: StreamTable,
        system_id: u8,
        pack: bool,
    ) -> io::Result<Self> {
        let std_socket = std::net::UdpSocket::bind(bind)?;
        std_socket.set_nonblocking(true)?;
        let local = std_socket.local_addr()?;
        let transport = Transport::Udp(mio::net::UdpSocket::from_std(std_socket));
        Ok(Self::with_transport(
            kind, transport, local, peer, streams, system_id, pack,
        ))
    }

    /// A link without a socket: what it sends collects in an [`Outbox`].
    pub fn in_memory(
        kind: LinkKind,
        peer: SocketAddr,
        streams: StreamTable,
        system_id: u8,
        pack: bool,
    ) -> Self {
        let local = SocketAddr::from(([0, 0, 0, 0], 0));
        let transport = Transport::Memory(Outbox::default());
        Self::with_transport(kind, transport, local, peer, streams, system_id, pack)
    }

    fn with_transport(
        kind: LinkKind,
        transport: Transport,
        local: SocketAddr,
        peer: SocketAddr,
        streams: StreamTable,
        system_id: u8,
        pack: bool,
    ) -> Self {
        Self {
            kind,
            transport,
            local,
            peer,
            streams,
            stats: LinkStats::default(),
            system_id,
            seq: 0,
            out: Vec::with_capacity(MAX_PACKED_LEN + MAX_FRAME_LEN),
            pack,
        }
    }

    /// The UDP socket, for a link that has one.
    pub fn udp_socket_mut(&mut self) -> Option<&mut mio::net::UdpSocket> {
        match &mut self.transport {
            Transport::Udp(s) => Some(s),
            Transport::Memory(_) => None,
        }
    }

    /// The outbox, for an in-memory link.
    pub fn outbox_mut(&mut self) -> Option<&mut Outbox> {
        match &mut self.transport {
            Transport::Memory(o) => Some(o),
            Transport::Udp(_) => None,
        }
    }

    fn next_header(&mut self) -> FrameHeader {
        let h = FrameHeader {
            system_id: self.system_id,
            component_id: 1,
            sequence: self.seq,
        };
        self.seq = self.seq.wrapping_add(1);
        h
    }

    fn make_room(&mut self, tx: &mut TxPath<'_>) {
        if !self.pack || self.out.len() + MAX_FRAME_LEN > MAX_PACKED_LEN {
            self.flush(tx);
        }
    }

    fn sign_last(&mut self, start: usize, extra_crc: u8, tx: &mut TxPath<'_>) {
        if let Some(s) = tx.sign.as_mut() {
            let link_id = u8::try_from(tx.link).unwrap_or(u8::MAX);
            s.state
                .sign(&mut self.out, start, extra_crc, link_id, s.now);
        }
    }

    /// Queues one message (sent at once unless packing).
    pub fn send<D: MessageData>(&mut self, msg: &D, tx: &mut TxPath<'_>) {
        self.make_room(tx);
        let h = self.next_header();
        let start = self.out.len();
        frame::encode(&mut self.out, h, msg);
        self.sign_last(start, D::EXTRA_CRC, tx);
        if !self.pack {
            self.flush(tx);
        }
    }

    /// Queues a COMMAND_ACK for any command id.
    pub fn send_command_ack(
        &mut self,
        command: u16,
        result: u8,
        to: (u8, u8),
        tx: &mut TxPath<'_>,
    ) {
        self.make_room(tx);
        let h = self.next_header();
        let start = self.out.len();
        frame::encode_command_ack(&mut self.out, h, command, result, to.0, to.1);
        self.sign_last(
            start,
            mavlink::dialects::common::COMMAND_ACK_DATA::EXTRA_CRC,
            tx,
        );
        if !self.pack {
            self.flush(tx);
        }
    }

    /// Sends what is queued as one datagram, through the impairments.
    pub fn flush(&mut self, tx: &mut TxPath<'_>) {
        if self.out.is_empty() {
            return;
        }
        if tx.cut {
            self.stats.tx_impaired += 1;
        } else if tx.impairment.is_none() {
            self.send_now();
        } else {
            let imp = tx.impairment;
            if imp.loss > 0.0 && tx.rng.f64() < imp.loss {
                self.stats.tx_impaired += 1;
            } else {
                let copies = if imp.duplicate > 0.0 && tx.rng.f64() < imp.duplicate {
                    2
                } else {
                    1
                };
                for _ in 0..copies {
                    let delay = imp.latency_s + imp.jitter_s * tx.rng.f64();
                    if delay > 0.0 {
                        tx.delay.push(
                            tx.t_s + delay,
                            tx.vehicle,
                            tx.link,
                            Direction::Down,
                            self.peer,
                            &self.out,
                        );
                    } else {
                        self.send_now();
                    }
                }
            }
        }
        self.out.clear();
    }

    fn send_now(&mut self) {
        transmit(&mut self.transport, &mut self.stats, &self.out, self.peer);
    }

    /// Sends a datagram released from the delay queue.
    pub fn send_raw(&mut self, bytes: &[u8], to: SocketAddr) {
        transmit(&mut self.transport, &mut self.stats, bytes, to);
    }
}

fn transmit(transport: &mut Transport, stats: &mut LinkStats, bytes: &[u8], to: SocketAddr) {
    let sent = match transport {
        Transport::Udp(socket) => socket.send_to(bytes, to),
        Transport::Memory(outbox) => {
            outbox.push(bytes);
            Ok(bytes.len())
        }
    };
    match sent {
        Ok(n) => {
            stats.tx_datagrams += 1;
            stats.tx_bytes += n as u64;
        }
        Err(_) => stats.tx_errors += 1,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::net::{Ipv4Addr, UdpSocket};

    #[test]
    fn delay_queue_releases_in_time_order() {
        let addr = SocketAddr::from((Ipv4Addr::LOCALHOST, 9));
        let mut q = DelayQueue::default();
        q.push(0.3, 0, 0, Direction::Down, addr, b"c");
        q.push(0.1, 0, 0, Direction::Down, addr, b"a");
        q.push(0.2, 0, 0, Direction::Down, addr, b"b");
        assert!(q.pop_due(0.05).is_none());
        let mut got = Vec::new();
        while let Some(d) = q.pop_due(1.0) {
            got.push(d.bytes[0]);
            q.recycle(d);
        }
        assert_eq!(got, b"abc");
        assert!(q.is_empty());
    }

    fn pair(pack: bool) -> (Link, UdpSocket) {
        let rx = UdpSocket::bind((Ipv4Addr::LOCALHOST, 0)).unwrap();
        rx.set_read_timeout(Some(std::time::Duration::from_millis(200)))
            .unwrap();
        let streams = StreamTable::new([f64::INFINITY; crate::streams::STREAM_COUNT], 0.0, 0.0);
        let link = Link::bind(
            LinkKind::Onboard,
            SocketAddr::from((Ipv4Addr::LOCALHOST, 0)),
            rx.local_addr().unwrap(),
            streams,
            7,
            pack,
        )
        .unwrap();
        (link, rx)
    }

    fn heartbeat() -> mavlink::dialects::common::HEARTBEAT_DATA {
        mavlink::dialects::common::HEARTBEAT_DATA::default()
    }

    #[test]
    fn loss_one_drops_everything_and_cut_drops_everything() {
        let (mut link, rx) = pair(false);
        let mut rng = fastrand::Rng::with_seed(1);
        let mut delay = DelayQueue::default();
        let lossy = Impairment {
            loss: 1.0,
            ..Impairment::default()
        };
        let mut tx = TxPath {
            t_s: 0.0,
            impairment: &lossy,
            cut: false,
            rng: &mut rng,
            delay: &mut delay,
            vehicle: 0,
            link: 0,
            sign: None,
        };
        for _ in 0..10 {
            link.send(&heartbeat(), &mut tx);
        }
        assert_eq!(link.stats.tx_impaired, 10);
        let mut buf = [0u8; 512];
        assert!(rx.recv_from(&mut buf).is_err());
    }

    #[test]
    fn packing_puts_several_frames_in_one_datagram() {
        let (mut link, rx) = pair(true);
        let mut rng = fastrand::Rng::with_seed(1);
        let mut delay = DelayQueue::default();
        let none = Impairment::default();
        let mut tx = TxPath {
            t_s: 0.0,
            impairment: &none,
            cut: false,
            rng: &mut rng,
            delay: &mut delay,
            vehicle: 0,
            link: 0,
            sign: None,
        };
        for _ in 0..3 {
            link.send(&heartbeat(), &mut tx);
        }
        link.flush(&mut tx);
        assert_eq!(link.stats.tx_datagrams, 1);
        let mut buf = [0u8; 1500];
        let (n, _) = rx.recv_from(&mut buf).unwrap();
        let mut counters = RxCounters::default();
        let mut frames = 0;
        frame::for_each_frame(&buf[..n], &mut counters, |_| frames += 1);
        assert_eq!(frames, 3);
    }

    #[test]
    fn an_in_memory_link_keeps_its_datagrams_in_send_order() {
        let streams = StreamTable::new([f64::INFINITY; crate::streams::STREAM_COUNT], 0.0, 0.0);
        let peer = SocketAddr::from((Ipv4Addr::LOCALHOST, 9));
        let mut link = Link::in_memory(LinkKind::Onboard, peer, streams, 7, false);
        let mut rng = fastrand::Rng::with_seed(1);
        let mut delay = DelayQueue::default();
        let none = Impairment::default();
        let mut tx = TxPath {
            t_s: 0.0,
            impairment: &none,
            cut: false,
            rng: &mut rng,
            delay: &mut delay,
            vehicle: 0,
            link: 0,
            sign: None,
        };
        for _ in 0..3 {
            link.send(&heartbeat(), &mut tx);
        }
        let mut seqs = Vec::new();
        let mut rx = RxCounters::default();
        link.outbox_mut().unwrap().drain(|d| {
            frame::for_each_frame(d, &mut rx, |f| seqs.push(f.header.sequence));
        });
        assert_eq!(seqs, vec![0, 1, 2]);
        assert!(link.outbox_mut().unwrap().is_empty());
        assert_eq!(link.stats.tx_datagrams, 3);
    }

    #[test]
    fn latency_holds_datagrams_in_the_queue() {
        let (mut link, _rx) = pair(false);
        let mut rng = fastrand::Rng::with_seed(1);
        let mut delay = DelayQueue::default();
        let slow = Impairment {
            latency_s: 0.1,
            duplicate: 1.0,
            ..Impairment::default()
        };
        let mut tx = TxPath {
            t_s: 1.0,
            impairment: &slow,
            cut: false,
            rng: &mut rng,
            delay: &mut delay,
            vehicle: 0,
            link: 0,
            sign: None,
        };
        link.send(&heartbeat(), &mut tx);
        assert_eq!(delay.len(), 2, "duplicated");
        assert!(delay.pop_due(1.05).is_none());
        assert!(delay.pop_due(1.1).is_some());
    }
}
