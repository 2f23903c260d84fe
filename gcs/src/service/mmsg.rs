//! Batched datagram receive: every datagram queued on a non-blocking UDP socket in one system
//! call (`recvmmsg` on Linux, a plain loop of `recv_from` elsewhere), into buffers reused from
//! call to call, so that a link woken with several datagrams waiting reads them all at once
//! and a short batch proves the queue empty without one more call that would only say so.
//!
//! `sendmmsg` has no use here: it sends on one socket, and every vehicle has a socket (and a
//! port) of its own, as PX4 SITL's offboard ports do; one setpoint per socket per tick leaves
//! nothing to batch on a socket (docs/performance.md, "The service").

use std::io;
use std::net::{SocketAddr, UdpSocket};

/// Room for a whole datagram in every slot: a datagram may hold several MAVLink frames, and one
/// truncated would lose its tail (the single-datagram path read into 64 KiB too).
pub const SLOT_BYTES: usize = 65_536;

/// The most datagrams one receive reads.
pub const MAX_SLOTS: usize = 16;

/// Up to `slots` received datagrams and their sources.
pub struct RecvBatch {
    bufs: Vec<u8>,
    lens: Vec<usize>,
    from: Vec<Option<SocketAddr>>,
    count: usize,
}

impl RecvBatch {
    /// A batch of `slots` datagrams (1..=[`MAX_SLOTS`]) of up to [`SLOT_BYTES`] each.
    pub fn new(slots: usize) -> Self {
        let slots = slots.clamp(1, MAX_SLOTS);
        Self {
            bufs: vec![0u8; slots * SLOT_BYTES],
            lens: vec![0; slots],
            from: vec![None; slots],
            count: 0,
        }
    }

    pub fn slots(&self) -> usize {
        self.lens.len()
    }

    /// The datagrams of the last [`RecvBatch::recv`].
    pub fn len(&self) -> usize {
        self.count
    }

    pub fn is_empty(&self) -> bool {
        self.count == 0
    }

    /// Datagram `i` of the last receive and where it came from (`None`: an address family the
    /// service does not use, which no link accepts).
    pub fn get(&self, i: usize) -> (&[u8], Option<SocketAddr>) {
        let at = i * SLOT_BYTES;
        (&self.bufs[at..at + self.lens[i]], self.from[i])
    }

    /// Reads what is queued on `socket` (non-blocking) without waiting: the number of datagrams
    /// read, at least 1, or `WouldBlock` when none was waiting. Fewer than [`RecvBatch::slots`]
    /// means the queue was empty at the time of the call.
    pub fn recv(&mut self, socket: &UdpSocket) -> io::Result<usize> {
        self.count = 0;
        let n = recv_many(socket, &mut self.bufs, &mut self.lens, &mut self.from)?;
        self.count = n;
        Ok(n)
    }
}

#[cfg(target_os = "linux")]
fn recv_many(
    socket: &UdpSocket,
    bufs: &mut [u8],
    lens: &mut [usize],
    from: &mut [Option<SocketAddr>],
) -> io::Result<usize> {
    use std::os::fd::AsRawFd;
    let slots = lens.len().min(MAX_SLOTS);
    // On the stack, so that a receive allocates nothing.
    // SAFETY: all-zero is a valid value of these plain C structs.
    let mut addrs: [libc::sockaddr_storage; MAX_SLOTS] = unsafe { std::mem::zeroed() };
    let mut iovs: [libc::iovec; MAX_SLOTS] = unsafe { std::mem::zeroed() };
    let mut msgs: [libc::mmsghdr; MAX_SLOTS] = unsafe { std::mem::zeroed() };
    for (i, b) in bufs.chunks_exact_mut(SLOT_BYTES).take(slots).enumerate() {
        iovs[i] = libc::iovec {
            iov_base: b.as_mut_ptr().cast(),
            iov_len: b.len(),
        };
        let h = &mut msgs[i].msg_hdr;
        h.msg_name = (&mut addrs[i] as *mut libc::sockaddr_storage).cast();
        h.msg_namelen = std::mem::size_of::<libc::sockaddr_storage>() as _;
        h.msg_iov = &mut iovs[i];
        h.msg_iovlen = 1;
    }
    // SAFETY: every header points into `addrs` and `iovs`, which outlive the call, each iovec
    // into its own SLOT_BYTES of `bufs`; `slots` headers are passed; no timeout.
    let r = unsafe {
        libc::recvmmsg(
            socket.as_raw_fd(),
            msgs.as_mut_ptr(),
            slots as _,
            libc::MSG_DONTWAIT,
            std::ptr::null_mut(),
        )
    };
    if r < 0 {
        return Err(io::Error::last_os_error());
    }
    let n = r as usize;
    for i in 0..n {
        lens[i] = (msgs[i].msg_len as usize).min(SLOT_BYTES);
        from[i] = socket_addr(&addrs[i], msgs[i].msg_hdr.msg_namelen);
    }
    Ok(n)
}

/// The address the kernel wrote, for IPv4 and IPv6.
#[cfg(target_os = "linux")]
fn socket_addr(s: &libc::sockaddr_storage, len: libc::socklen_t) -> Option<SocketAddr> {
    use std::net::{Ipv4Addr, Ipv6Addr, SocketAddrV4, SocketAddrV6};
    match s.ss_family as libc::c_int {
        libc::AF_INET if len as usize >= std::mem::size_of::<libc::sockaddr_in>() => {
            // SAFETY: the family says the storage holds a sockaddr_in, and it is long enough.
            let a = unsafe { &*(s as *const libc::sockaddr_storage).cast::<libc::sockaddr_in>() };
            Some(SocketAddr::V4(SocketAddrV4::new(
                Ipv4Addr::from(u32::from_be(a.sin_addr.s_addr)),
                u16::from_be(a.sin_port),
            )))
        }
        libc::AF_INET6 if len as usize >= std::mem::size_of::<libc::sockaddr_in6>() => {
            // SAFETY: as above, for sockaddr_in6.
            let a = unsafe { &*(s as *const libc::sockaddr_storage).cast::<libc::sockaddr_in6>() };
            Some(SocketAddr::V6(SocketAddrV6::new(
                Ipv6Addr::from(a.sin6_addr.s6_addr),
                u16::from_be(a.sin6_port),
                a.sin6_flowinfo,
                a.sin6_scope_id,
            )))
        }
        _ => None,
    }
}

/// The portable path: one `recv_from` per datagram until the queue is empty or the batch full.
#[cfg(not(target_os = "linux"))]
fn recv_many(
    socket: &UdpSocket,
    bufs: &mut [u8],
    lens: &mut [usize],
    from: &mut [Option<SocketAddr>],
) -> io::Result<usize> {
    let mut n = 0;
    for (i, b) in bufs
        .chunks_exact_mut(SLOT_BYTES)
        .take(lens.len())
        .enumerate()
    {
        match socket.recv_from(b) {
            Ok((len, a)) => {
                lens[i] = len;
                from[i] = Some(a);
                n += 1;
            }
            Err(e) if e.kind() == io::ErrorKind::WouldBlock && n > 0 => break,
            Err(e) => return Err(e),
        }
    }
    Ok(n)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_queued_datagram_is_read_in_order_with_its_source_then_would_block() {
        let rx = UdpSocket::bind("127.0.0.1:0").unwrap();
        rx.set_nonblocking(true).unwrap();
        let tx = UdpSocket::bind("127.0.0.1:0").unwrap();
        let to = rx.local_addr().unwrap();
        let mut batch = RecvBatch::new(4);
        let e = batch.recv(&rx).unwrap_err();
        assert_eq!(e.kind(), io::ErrorKind::WouldBlock);
        let big = vec![7u8; 9000];
        for d in [&b"one"[..], b"", &big, b"four", b"five"] {
            tx.send_to(d, to).unwrap();
        }
        // Loopback delivers synchronously: all five are queued.
        assert_eq!(batch.recv(&rx).unwrap(), 4, "a full batch");
        assert_eq!(batch.get(0), (&b"one"[..], Some(tx.local_addr().unwrap())));
        assert_eq!(batch.get(1).0, b"");
        assert_eq!(
            batch.get(2).0,
            &big[..],
            "a datagram larger than an MTU is whole"
        );
        assert_eq!(batch.get(3).0, b"four");
        assert_eq!(
            batch.recv(&rx).unwrap(),
            1,
            "the rest, short: the queue is empty"
        );
        assert_eq!(batch.get(0).0, b"five");
        assert_eq!(batch.len(), 1);
        assert_eq!(
            batch.recv(&rx).unwrap_err().kind(),
            io::ErrorKind::WouldBlock
        );
        assert!(batch.is_empty());
    }
}
