//! The gateway's UDP socket under a flood: a receive buffer deep enough to ride out a
//! scheduling gap at 100 000 datagrams/s (`SO_RCVBUF`, reporting what the kernel granted),
//! batched non-blocking reads (`recvmmsg`) into buffers allocated once, and the kernel's own
//! count of datagrams it dropped at this socket because the buffer was full (`SO_RXQ_OVFL`).
//!
//! Reading never allocates: every buffer, address and control block exists from `new`.
//! Linux only, like the rest of the robot PC.

use std::io;
use std::mem::{size_of, zeroed};
use std::net::{Ipv4Addr, Ipv6Addr, SocketAddr, SocketAddrV4, SocketAddrV6, UdpSocket};
use std::os::fd::{AsRawFd, RawFd};

/// Datagrams one `recvmmsg` call may return.
pub const BATCH: usize = 64;
/// Bytes read of each datagram; a longer one arrives truncated to this (and is still longer
/// than any valid datagram, so it is dropped as too long).
pub const DATAGRAM_BUF: usize = 2048;
/// 8-byte words of control buffer per datagram: room for one `SO_RXQ_OVFL` message (a
/// `cmsghdr` and a `u32`, 24 bytes on 64-bit Linux) and another of the same size.
const CONTROL_WORDS: usize = 8;

/// The receive buffer the gateway asked for and what the kernel set.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RecvBuffer {
    /// The value passed to `setsockopt` (bytes).
    pub requested: usize,
    /// `getsockopt(SO_RCVBUF)` afterwards (bytes). Linux doubles the value it was given to
    /// leave room for its bookkeeping, so a full grant reads `2 × requested`.
    pub granted: usize,
    /// Granted through `SO_RCVBUFFORCE` (CAP_NET_ADMIN), past `net.core.rmem_max`.
    pub forced: bool,
}

impl RecvBuffer {
    /// The kernel granted less than asked: `net.core.rmem_max` is lower and the process may
    /// not exceed it.
    pub fn limited(&self) -> bool {
        self.granted < 2 * self.requested
    }
}

fn set_int(fd: RawFd, level: libc::c_int, name: libc::c_int, value: libc::c_int) -> io::Result<()> {
    // SAFETY: `value` lives across the call and its size is passed; `fd` is an open socket
    // owned by the caller.
    let rc = unsafe {
        libc::setsockopt(
            fd,
            level,
            name,
            (&value as *const libc::c_int).cast(),
            size_of::<libc::c_int>() as libc::socklen_t,
        )
    };
    if rc == 0 {
        Ok(())
    } else {
        Err(io::Error::last_os_error())
    }
}

fn get_int(fd: RawFd, level: libc::c_int, name: libc::c_int) -> io::Result<libc::c_int> {
    let mut value: libc::c_int = 0;
    let mut len = size_of::<libc::c_int>() as libc::socklen_t;
    // SAFETY: `value` and `len` outlive the call; `len` holds `value`'s size.
    let rc = unsafe {
        libc::getsockopt(
            fd,
            level,
            name,
            (&mut value as *mut libc::c_int).cast(),
            &mut len,
        )
    };
    if rc == 0 {
        Ok(value)
    } else {
        Err(io::Error::last_os_error())
    }
}

/// Asks for a receive buffer of `bytes`: `SO_RCVBUF` (capped by `net.core.rmem_max`), then,
/// if that fell short, `SO_RCVBUFFORCE`, which only a process with CAP_NET_ADMIN may use (its
/// refusal is not an error). Returns what the kernel set.
pub fn set_recv_buffer(socket: &UdpSocket, bytes: usize) -> io::Result<RecvBuffer> {
    let fd = socket.as_raw_fd();
    let value = libc::c_int::try_from(bytes)
        .map_err(|_| io::Error::new(io::ErrorKind::InvalidInput, "buffer size above 2 GiB"))?;
    set_int(fd, libc::SOL_SOCKET, libc::SO_RCVBUF, value)?;
    let granted = get_int(fd, libc::SOL_SOCKET, libc::SO_RCVBUF)?;
    let mut r = RecvBuffer {
        requested: bytes,
        granted: usize::try_from(granted).unwrap_or(0),
        forced: false,
    };
    if r.limited() && set_int(fd, libc::SOL_SOCKET, libc::SO_RCVBUFFORCE, value).is_ok() {
        let granted = get_int(fd, libc::SOL_SOCKET, libc::SO_RCVBUF)?;
        r.granted = usize::try_from(granted).unwrap_or(0);
        r.forced = true;
    }
    Ok(r)
}

/// Batched reads from a non-blocking UDP socket, with the kernel's drop counter.
pub struct BatchReceiver {
    fd: RawFd,
    bufs: Box<[[u8; DATAGRAM_BUF]]>,
    names: Box<[libc::sockaddr_storage]>,
    controls: Box<[[u64; CONTROL_WORDS]]>,
    iovecs: Box<[libc::iovec]>,
    msgs: Box<[libc::mmsghdr]>,
    /// Datagrams in the last batch.
    len: usize,
    /// The kernel's last reported drop count (it wraps at 2³²) and the running total.
    last_ovfl: u32,
    kernel_drops: u64,
}

impl std::fmt::Debug for BatchReceiver {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("BatchReceiver")
            .field("fd", &self.fd)
            .field("len", &self.len)
            .field("kernel_drops", &self.kernel_drops)
            .finish_non_exhaustive()
    }
}

impl BatchReceiver {
    /// Reads from `socket` (which must be non-blocking and stay open as long as this lives)
    /// and asks the kernel to report its drops on every datagram (`SO_RXQ_OVFL`).
    pub fn new(socket: &UdpSocket) -> io::Result<Self> {
        let fd = socket.as_raw_fd();
        set_int(fd, libc::SOL_SOCKET, libc::SO_RXQ_OVFL, 1)?;
        // SAFETY: all-zero is a valid value of these plain C structs (null pointers, zero
        // lengths); every pointer is set before each call.
        let (names, iovecs, msgs) = unsafe {
            (
                vec![zeroed::<libc::sockaddr_storage>(); BATCH].into_boxed_slice(),
                vec![zeroed::<libc::iovec>(); BATCH].into_boxed_slice(),
                vec![zeroed::<libc::mmsghdr>(); BATCH].into_boxed_slice(),
            )
        };
        Ok(Self {
            fd,
            bufs: vec![[0u8; DATAGRAM_BUF]; BATCH].into_boxed_slice(),
            names,
            controls: vec![[0u64; CONTROL_WORDS]; BATCH].into_boxed_slice(),
            iovecs,
            msgs,
            len: 0,
            last_ovfl: 0,
            kernel_drops: 0,
        })
    }

    /// Reads the datagrams waiting, up to [`BATCH`]; returns how many (0: none waiting).
    /// They stay readable through [`Self::datagram`] until the next call.
    pub fn recv(&mut self) -> io::Result<usize> {
        self.len = 0;
        for i in 0..BATCH {
            self.iovecs[i] = libc::iovec {
                iov_base: self.bufs[i].as_mut_ptr().cast(),
                iov_len: DATAGRAM_BUF,
            };
            let h = &mut self.msgs[i].msg_hdr;
            h.msg_name = (&mut self.names[i] as *mut libc::sockaddr_storage).cast();
            h.msg_namelen = size_of::<libc::sockaddr_storage>() as libc::socklen_t;
            h.msg_iov = &mut self.iovecs[i];
            h.msg_iovlen = 1;
            h.msg_control = self.controls[i].as_mut_ptr().cast();
            h.msg_controllen = size_of::<[u64; CONTROL_WORDS]>();
            h.msg_flags = 0;
            self.msgs[i].msg_len = 0;
        }
        // SAFETY: every header points into this struct's boxed buffers, which outlive the
        // call, with their true lengths; `BATCH` is the number of headers; a null timeout
        // with MSG_DONTWAIT returns at once.
        let n = unsafe {
            libc::recvmmsg(
                self.fd,
                self.msgs.as_mut_ptr(),
                BATCH as libc::c_uint,
                libc::MSG_DONTWAIT,
                std::ptr::null_mut(),
            )
        };
        if n < 0 {
            let e = io::Error::last_os_error();
            return match e.kind() {
                io::ErrorKind::WouldBlock | io::ErrorKind::Interrupted => Ok(0),
                _ => Err(e),
            };
        }
        self.len = usize::try_from(n).unwrap_or(0).min(BATCH);
        for i in 0..self.len {
            if let Some(count) = self.overflow_count(i) {
                self.kernel_drops += u64::from(count.wrapping_sub(self.last_ovfl));
                self.last_ovfl = count;
            }
        }
        Ok(self.len)
    }

    /// The `SO_RXQ_OVFL` value attached to datagram `i` of the last batch, if any (the kernel
    /// attaches it once it has dropped something).
    fn overflow_count(&self, i: usize) -> Option<u32> {
        let h = &self.msgs[i].msg_hdr;
        // SAFETY: `h` is a header the kernel filled: `msg_control`/`msg_controllen` describe
        // the part of `self.controls[i]` it wrote, and the CMSG macros stay inside it.
        unsafe {
            let mut c = libc::CMSG_FIRSTHDR(h);
            while !c.is_null() {
                if (*c).cmsg_level == libc::SOL_SOCKET
                    && (*c).cmsg_type == libc::SO_RXQ_OVFL
                    && (*c).cmsg_len as usize >= libc::CMSG_LEN(4) as usize
                {
                    return Some(libc::CMSG_DATA(c).cast::<u32>().read_unaligned());
                }
                c = libc::CMSG_NXTHDR(h, c);
            }
        }
        None
    }

    /// Datagram `i` of the last batch and its sender (`None` for an address family other
    /// than IPv4 and IPv6, which a UDP socket never reports).
    pub fn datagram(&self, i: usize) -> (&[u8], Option<SocketAddr>) {
        assert!(i < self.len, "datagram {i} of a batch of {}", self.len);
        let n = (self.msgs[i].msg_len as usize).min(DATAGRAM_BUF);
        (&self.bufs[i][..n], sockaddr(&self.names[i]))
    }

    /// Datagrams the kernel dropped at this socket since [`Self::new`], as of the latest
    /// datagram read (its count travels with the datagrams).
    pub fn kernel_drops(&self) -> u64 {
        self.kernel_drops
    }
}

fn sockaddr(s: &libc::sockaddr_storage) -> Option<SocketAddr> {
    match libc::c_int::from(s.ss_family) {
        libc::AF_INET => {
            // SAFETY: the family says this storage holds a sockaddr_in, which it can hold.
            let a = unsafe { &*(s as *const libc::sockaddr_storage).cast::<libc::sockaddr_in>() };
            Some(SocketAddr::V4(SocketAddrV4::new(
                Ipv4Addr::from(u32::from_be(a.sin_addr.s_addr)),
                u16::from_be(a.sin_port),
            )))
        }
        libc::AF_INET6 => {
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

#[cfg(test)]
mod tests {
    use super::*;

    fn pair() -> (UdpSocket, UdpSocket) {
        let rx = UdpSocket::bind("127.0.0.1:0").unwrap();
        rx.set_nonblocking(true).unwrap();
        (rx, UdpSocket::bind("127.0.0.1:0").unwrap())
    }

    #[test]
    fn batch_receiver_reads_every_waiting_datagram_with_its_sender() {
        let (rx, tx) = pair();
        let mut r = BatchReceiver::new(&rx).unwrap();
        assert_eq!(r.recv().unwrap(), 0, "nothing waiting");
        for k in 0..100u8 {
            tx.send_to(&[k; 40], rx.local_addr().unwrap()).unwrap();
        }
        tx.send_to(&[7u8; 3000], rx.local_addr().unwrap()).unwrap();
        let mut seen = Vec::new();
        loop {
            let n = r.recv().unwrap();
            if n == 0 {
                break;
            }
            for i in 0..n {
                let (bytes, from) = r.datagram(i);
                assert_eq!(from, Some(tx.local_addr().unwrap()));
                seen.push((bytes[0], bytes.len()));
            }
        }
        assert_eq!(seen.len(), 101);
        assert!(
            seen[..100]
                .iter()
                .enumerate()
                .all(|(k, s)| *s == (k as u8, 40))
        );
        assert_eq!(seen[100], (7, DATAGRAM_BUF), "truncated to the buffer");
        assert_eq!(r.kernel_drops(), 0);
    }

    #[test]
    fn batch_receiver_counts_what_the_kernel_dropped() {
        let (rx, tx) = pair();
        // The smallest buffer the kernel allows: a few datagrams fill it.
        let b = set_recv_buffer(&rx, 1).unwrap();
        assert!(b.granted >= 1);
        let mut r = BatchReceiver::new(&rx).unwrap();
        let to = rx.local_addr().unwrap();
        for _ in 0..2000 {
            tx.send_to(&[1u8; 100], to).unwrap();
        }
        let mut read = 0;
        while let n @ 1.. = r.recv().unwrap() {
            read += n;
        }
        assert!(read < 2000, "the buffer held all {read}");
        // The drops before the last queued datagram are reported with it; one more datagram
        // carries the rest.
        tx.send_to(&[2u8; 100], to).unwrap();
        read += r.recv().unwrap();
        assert_eq!(read as u64 + r.kernel_drops(), 2001);
    }

    #[test]
    fn recv_buffer_reports_the_grant() {
        let (rx, _) = pair();
        let b = set_recv_buffer(&rx, 256 * 1024).unwrap();
        assert_eq!(b.requested, 256 * 1024);
        assert!(b.granted > 0);
        // Either the full doubled grant, or limited by net.core.rmem_max without privilege.
        let max: usize = std::fs::read_to_string("/proc/sys/net/core/rmem_max")
            .ok()
            .and_then(|t| t.trim().parse().ok())
            .unwrap_or(0);
        assert!(
            b.granted == 2 * b.requested || (!b.forced && b.granted == 2 * max),
            "{b:?}, rmem_max {max}"
        );
    }

    #[test]
    fn recv_allocates_nothing() {
        use crate::test_support::alloc_count::allocations;
        let (rx, tx) = pair();
        let mut r = BatchReceiver::new(&rx).unwrap();
        let to = rx.local_addr().unwrap();
        for _ in 0..10 {
            tx.send_to(&[3u8; 80], to).unwrap();
        }
        let before = allocations();
        let mut n = 0;
        let mut bytes = 0;
        for _ in 0..3 {
            let k = r.recv().unwrap();
            for i in 0..k {
                bytes += r.datagram(i).0.len();
            }
            n += k;
        }
        assert_eq!(allocations() - before, 0, "recv allocated");
        assert_eq!((n, bytes), (10, 800));
    }
}
