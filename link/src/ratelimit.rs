//! Token buckets: one [`TokenBucket`], and [`AddressBuckets`], a bounded table of one bucket
//! per sender address (least recently seen forgotten when full).
//!
//! Which datagram may charge which bucket is the point of the design (`docs/wire-protocol.md`,
//! "Floods"): a datagram that has not authenticated never charges an authenticated session's
//! bucket, so a flood with a forged source address cannot use up the operator's budget. The
//! gateway charges the handshake budget (a [`TokenBucket`]) only for handshakes whose first MAC
//! is right, and an address's bucket only for handshakes that prove, with a cookie, that their
//! sender receives at that address.
//!
//! Pure: the caller passes `now_ns`; nothing allocates after `new`.

pub use crate::params::MAX_PEERS_LIMIT;
use std::net::SocketAddr;

/// A token bucket: `rate_per_s` tokens a second up to `depth`; starts full.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TokenBucket {
    rate_per_s: f64,
    depth: f64,
    tokens: f64,
    last_ns: Option<i64>,
}

impl TokenBucket {
    pub fn new(rate_per_s: f64, depth: f64) -> Self {
        Self {
            rate_per_s,
            depth,
            tokens: depth,
            last_ns: None,
        }
    }

    /// Refills for the time since the last call (never for time going backwards).
    fn refill(&mut self, now_ns: i64) {
        let last = *self.last_ns.get_or_insert(now_ns);
        let dt_ns = now_ns.saturating_sub(last).max(0);
        self.tokens = (self.tokens + dt_ns as f64 * 1e-9 * self.rate_per_s).min(self.depth);
        self.last_ns = Some(last.max(now_ns));
    }

    /// Whether a token is there at `now_ns`, without taking it.
    pub fn has_token(&mut self, now_ns: i64) -> bool {
        self.refill(now_ns);
        self.tokens >= 1.0
    }

    /// Takes a token at `now_ns` if there is one.
    pub fn take(&mut self, now_ns: i64) -> bool {
        if self.has_token(now_ns) {
            self.tokens -= 1.0;
            true
        } else {
            false
        }
    }
}

#[derive(Debug, Clone, Copy)]
struct Entry {
    addr: SocketAddr,
    bucket: TokenBucket,
    last_seen_ns: i64,
}

/// An address as one integer, so that a lookup scans plain integers: an IPv4 address as
/// `::ffff:a.b.c.d` with the port in the top 16 bits (which such an address leaves zero), so
/// every IPv4 sender has its own key; an IPv6 address with the port folded into its top bits,
/// which two IPv6 senders may share, so a match is confirmed against the full address.
fn key(addr: SocketAddr) -> u128 {
    let ip = match addr.ip() {
        std::net::IpAddr::V4(a) => a.to_ipv6_mapped(),
        std::net::IpAddr::V6(a) => a,
    };
    u128::from(ip) ^ (u128::from(addr.port()) << 112)
}

/// One bucket per address in a table of at most `max_peers` (clamped to 1..=
/// [`MAX_PEERS_LIMIT`]); a new address starts with a full bucket and evicts the least recently
/// seen when the table is full.
#[derive(Debug, Clone)]
pub struct AddressBuckets {
    rate_per_s: f64,
    depth: f64,
    max: usize,
    entries: Vec<Entry>,
    /// `key(entries[i].addr)`, scanned on every lookup.
    keys: Vec<u128>,
    /// Addresses forgotten to make room for a new one.
    pub evictions: u64,
}

impl AddressBuckets {
    pub fn new(rate_per_s: f64, depth: f64, max_peers: usize) -> Self {
        let max = max_peers.clamp(1, MAX_PEERS_LIMIT);
        Self {
            rate_per_s,
            depth,
            max,
            entries: Vec::with_capacity(max),
            keys: Vec::with_capacity(max),
            evictions: 0,
        }
    }

    /// Addresses currently in the table.
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    fn find(&self, addr: SocketAddr) -> Option<usize> {
        let k = key(addr);
        // A plain loop: this runs for every datagram of a flood, in debug builds too.
        let mut i = 0;
        while i < self.keys.len() {
            if self.keys[i] == k && self.entries[i].addr == addr {
                return Some(i);
            }
            i += 1;
        }
        None
    }

    /// Takes a token of `addr`'s bucket at `now_ns` if there is one. O(max_peers).
    pub fn take(&mut self, addr: SocketAddr, now_ns: i64) -> bool {
        let i = match self.find(addr) {
            Some(i) => i,
            None => {
                let fresh = Entry {
                    addr,
                    bucket: TokenBucket::new(self.rate_per_s, self.depth),
                    last_seen_ns: now_ns,
                };
                if self.entries.len() < self.max {
                    self.entries.push(fresh);
                    self.keys.push(key(addr));
                    self.entries.len() - 1
                } else {
                    let lru = self
                        .entries
                        .iter()
                        .enumerate()
                        .min_by_key(|(_, e)| e.last_seen_ns)
                        .map_or(0, |(i, _)| i);
                    self.entries[lru] = fresh;
                    self.keys[lru] = key(addr);
                    self.evictions += 1;
                    lru
                }
            }
        };
        let e = &mut self.entries[i];
        e.last_seen_ns = e.last_seen_ns.max(now_ns);
        e.bucket.take(now_ns)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::net::{IpAddr, Ipv4Addr};

    const MS: i64 = 1_000_000;

    fn addr(last: u8, port: u16) -> SocketAddr {
        SocketAddr::new(IpAddr::V4(Ipv4Addr::new(127, 0, 0, last)), port)
    }

    #[test]
    fn bucket_allows_burst_then_refills_at_rate() {
        let mut b = TokenBucket::new(10.0, 5.0);
        let allowed = (0..20).filter(|_| b.take(0)).count();
        assert_eq!(allowed, 5, "the burst");
        // 10/s: one token per 100 ms.
        assert!(!b.take(99 * MS));
        assert!(b.take(100 * MS));
        assert!(!b.take(150 * MS));
        // Over 10 s at 1 kHz offered, about 10/s pass.
        let passed = (0..10_000).filter(|k| b.take(1000 * MS + k * MS)).count();
        assert!((100..=106).contains(&passed), "{passed}");
    }

    #[test]
    fn bucket_time_going_backwards_adds_no_tokens() {
        let mut b = TokenBucket::new(10.0, 1.0);
        assert!(b.take(1000 * MS));
        assert!(!b.take(0));
        assert!(!b.take(1050 * MS));
        assert!(b.take(1100 * MS));
    }

    #[test]
    fn has_token_does_not_take_it() {
        let mut b = TokenBucket::new(1.0, 1.0);
        assert!(b.has_token(0) && b.has_token(0));
        assert!(b.take(0));
        assert!(!b.has_token(0));
    }

    #[test]
    fn addresses_have_separate_buckets() {
        let mut t = AddressBuckets::new(1.0, 2.0, 4);
        let (a, b) = (addr(1, 1), addr(1, 2));
        assert!(t.take(a, 0) && t.take(a, 0) && !t.take(a, 0));
        assert!(t.take(b, 0), "b is not limited by a's flood");
    }

    #[test]
    fn table_full_evicts_least_recently_seen() {
        let mut t = AddressBuckets::new(1.0, 1.0, 2);
        let (a, b, c) = (addr(1, 1), addr(2, 1), addr(3, 1));
        assert!(t.take(a, 0));
        assert!(t.take(b, MS));
        assert!(!t.take(a, 2 * MS), "a seen again: now b is the LRU");
        assert!(t.take(c, 3 * MS), "c evicts b");
        assert_eq!(t.evictions, 1);
        assert_eq!(t.len(), 2);
        assert!(!t.take(a, 4 * MS), "a kept its (empty) bucket");
        assert!(
            t.take(b, 5 * MS),
            "b returns with a fresh bucket, evicting c"
        );
        assert_eq!(t.evictions, 2);
    }

    #[test]
    fn ipv6_addresses_sharing_a_key_are_told_apart() {
        let a: SocketAddr = "[::1]:1".parse().unwrap();
        // Same folded key: the port moves into the address's top bits.
        let b: SocketAddr = SocketAddr::new(
            IpAddr::V6(std::net::Ipv6Addr::from(
                u128::from(std::net::Ipv6Addr::LOCALHOST) ^ (1u128 << 112) ^ (2u128 << 112),
            )),
            2,
        );
        assert_eq!(key(a), key(b));
        let mut t = AddressBuckets::new(1.0, 1.0, 4);
        assert!(t.take(a, 0));
        assert!(t.take(b, 0), "b has a bucket of its own");
        assert_eq!(t.len(), 2);
    }
}
