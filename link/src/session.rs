//! One session: the two transport keys of a completed handshake, both sides' indices, the
//! sending counter and the receiving replay window, and the session's age.
//!
//! [`Session::seal`] numbers datagrams 0, 1, 2, … (each counter is sealed at most once: the
//! nonce rule) and refuses to go on once the session is older than `reject-after-s` or its
//! counters are used up; [`Session::open`] runs the key's checks in order and moves the replay
//! window only for an authentic datagram. Neither allocates nor reads a clock.

use crate::handshake::TransportKeys;
use crate::params::REJECT_AFTER_MESSAGES;
use crate::replay::ReplayWindow;
use crate::stats::DropReason;
use crate::wire::{self, Decoded, Direction, EncodeError, Message, TransportHeader};
use chacha20poly1305::ChaCha20Poly1305;

/// One direction pair of keys and their state.
#[derive(Clone)]
pub struct Session {
    send: ChaCha20Poly1305,
    recv: ChaCha20Poly1305,
    /// Which way this side sends.
    direction: Direction,
    /// This side's index (the receiver index of what it receives).
    pub local_index: u32,
    /// The peer's index (the receiver index of what this side sends).
    pub remote_index: u32,
    /// When the handshake completed (this side's clock).
    pub born_ns: i64,
    next_counter: u64,
    window: ReplayWindow,
    reject_after_ns: i64,
}

impl std::fmt::Debug for Session {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Session")
            .field("direction", &self.direction)
            .field("local_index", &self.local_index)
            .field("remote_index", &self.remote_index)
            .field("born_ns", &self.born_ns)
            .field("next_counter", &self.next_counter)
            .finish_non_exhaustive()
    }
}

impl Session {
    /// A session from a handshake's keys, for the side that sends `direction`.
    pub fn new(
        keys: &TransportKeys,
        direction: Direction,
        local_index: u32,
        remote_index: u32,
        born_ns: i64,
        reject_after_ns: i64,
    ) -> Session {
        let (send, recv) = match direction {
            Direction::LocalToRemote => (&keys.local_to_remote, &keys.remote_to_local),
            Direction::RemoteToLocal => (&keys.remote_to_local, &keys.local_to_remote),
        };
        Session {
            send: wire::cipher(send),
            recv: wire::cipher(recv),
            direction,
            local_index,
            remote_index,
            born_ns,
            next_counter: 0,
            window: ReplayWindow::new(),
            reject_after_ns,
        }
    }

    /// Datagrams sealed so far.
    pub fn sent(&self) -> u64 {
        self.next_counter
    }

    /// Time since the handshake.
    pub fn age_ns(&self, now_ns: i64) -> i64 {
        now_ns.saturating_sub(self.born_ns)
    }

    /// Older than `reject-after-s`: neither side may use it any more.
    pub fn expired(&self, now_ns: i64) -> bool {
        self.age_ns(now_ns) >= self.reject_after_ns
    }

    /// Seals `msg` with the next counter and `stamp_ns` (this side's clock) into `out`;
    /// returns the datagram length. The counter is consumed only on success.
    pub fn seal(
        &mut self,
        msg: &Message,
        now_ns: i64,
        stamp_ns: i64,
        out: &mut [u8],
    ) -> Result<usize, EncodeError> {
        if self.expired(now_ns) || self.next_counter >= REJECT_AFTER_MESSAGES {
            return Err(EncodeError::SessionExpired);
        }
        let n = wire::seal(
            msg,
            &self.send,
            self.direction,
            self.remote_index,
            self.next_counter,
            stamp_ns,
            out,
        )?;
        self.next_counter += 1;
        Ok(n)
    }

    /// Opens a datagram whose header ([`wire::peek_transport`]) names this session, received
    /// at `now_ns`: age, tag, field domains, then the replay window.
    pub fn open(
        &mut self,
        bytes: &[u8],
        header: TransportHeader,
        now_ns: i64,
    ) -> Result<Decoded, DropReason> {
        debug_assert_eq!(header.receiver, self.local_index);
        if self.expired(now_ns) || header.counter >= REJECT_AFTER_MESSAGES {
            return Err(DropReason::Expired);
        }
        self.window.check(header.counter)?;
        let d = wire::open_peeked(bytes, header, &self.recv)?;
        self.window.accept(header.counter)?;
        Ok(d)
    }
}
