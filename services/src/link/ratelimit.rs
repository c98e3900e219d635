//! Token-bucket rate limits on received datagrams: one bucket per sender address in a bounded
//! table (least recently seen evicted), one bucket for all those senders together, and apart
//! from both the established peer: the address the current session's authentic traffic comes
//! from.
//!
//! It runs before any cryptography, so a flood costs the receiver a table lookup per datagram,
//! not a Poly1305 verification. The global bucket bounds that work for unknown senders however
//! many addresses a flood uses (or spoofs); the established peer, once its traffic has
//! authenticated ([`RateLimiter::trust`]), keeps a bucket of its own outside the table and is
//! not subject to the global bucket, so a flood that empties the global bucket cannot starve
//! the operator. A sender that spoofs the established peer's exact address can still use up
//! that peer's bucket; the per-peer limit is far above the link's real rates (commands every
//! 0.4 s, pings and feedback a few per second), so that takes a flood from an on-path
//! attacker who knows the address. Pure: the caller passes `now_ns`; nothing allocates after
//! `new`.

pub use rt_config::link::{MAX_PEERS_LIMIT, RateLimitParams};
use std::net::SocketAddr;

/// Counters since `new`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RateLimitCounters {
    pub allowed: u64,
    /// Refused because the sender's own bucket was empty.
    pub limited_peer: u64,
    /// Refused because the global bucket was empty.
    pub limited_global: u64,
    /// Allowed from the established peer (included in `allowed`).
    pub allowed_trusted: u64,
    /// Refused because the established peer's own bucket was empty.
    pub limited_trusted: u64,
    /// Peers forgotten to make room for a new one.
    pub evictions: u64,
}

#[derive(Debug, Clone, Copy)]
struct Bucket {
    tokens: f64,
    last_ns: i64,
}

impl Bucket {
    fn full(depth: f64, now_ns: i64) -> Self {
        Self {
            tokens: depth,
            last_ns: now_ns,
        }
    }

    /// Refills for the time since the last call (never for time going backwards).
    fn refill(&mut self, now_ns: i64, rate_per_s: f64, depth: f64) {
        let dt_ns = now_ns.saturating_sub(self.last_ns).max(0);
        self.tokens = (self.tokens + dt_ns as f64 * 1e-9 * rate_per_s).min(depth);
        self.last_ns = self.last_ns.max(now_ns);
    }
}

#[derive(Debug, Clone, Copy)]
struct Peer {
    addr: SocketAddr,
    bucket: Bucket,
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

/// Per-address and global token buckets, and the established peer's own.
#[derive(Debug, Clone)]
pub struct RateLimiter {
    params: RateLimitParams,
    /// At most `max_peers` entries (capacity reserved in `new`); never the trusted peer.
    peers: Vec<Peer>,
    /// `key(peers[i].addr)`, scanned on every datagram.
    keys: Vec<u128>,
    /// The established peer: its own bucket (`rate-per-s`, `burst`), no global bucket.
    trusted: Option<Peer>,
    global: Option<Bucket>,
    counters: RateLimitCounters,
}

impl RateLimiter {
    /// A limiter with room for `params.max_peers` addresses (clamped to 1..=MAX_PEERS_LIMIT;
    /// validate the params to report a bad value).
    pub fn new(params: RateLimitParams) -> Self {
        let cap = params.max_peers.clamp(1, MAX_PEERS_LIMIT);
        Self {
            params: RateLimitParams {
                max_peers: cap,
                ..params
            },
            peers: Vec::with_capacity(cap),
            keys: Vec::with_capacity(cap),
            trusted: None,
            global: None,
            counters: RateLimitCounters::default(),
        }
    }

    pub fn counters(&self) -> RateLimitCounters {
        self.counters
    }

    /// Addresses currently tracked in the table (the established peer is not among them).
    pub fn peers(&self) -> usize {
        self.peers.len()
    }

    /// The established peer's address, if any.
    pub fn trusted(&self) -> Option<SocketAddr> {
        self.trusted.map(|t| t.addr)
    }

    /// The table slot of `peer`.
    fn find(&self, peer: SocketAddr) -> Option<usize> {
        let k = key(peer);
        let keys = &self.keys[..];
        // A plain loop: this runs for every datagram of a flood, in debug builds too.
        let mut i = 0;
        while i < keys.len() {
            if keys[i] == k && self.peers[i].addr == peer {
                return Some(i);
            }
            i += 1;
        }
        None
    }

    /// `peer` is the established peer from now on: a datagram from it just authenticated as
    /// the current session's. It keeps the tokens it had in the table (or starts full), leaves
    /// the table, and from now on is limited by its own bucket only. The previous established
    /// peer, if another, becomes an unknown sender again (it starts afresh if it returns, as
    /// after an eviction). O(max_peers) when the peer changes, O(1) otherwise.
    pub fn trust(&mut self, peer: SocketAddr, now_ns: i64) {
        if self.trusted.is_some_and(|t| t.addr == peer) {
            return;
        }
        let entry = match self.find(peer) {
            Some(i) => {
                self.keys.swap_remove(i);
                self.peers.swap_remove(i)
            }
            None => Peer {
                addr: peer,
                bucket: Bucket::full(self.params.burst, now_ns),
                last_seen_ns: now_ns,
            },
        };
        self.trusted = Some(entry);
    }

    /// Whether a datagram from `peer` at `now_ns` may be processed. The established peer
    /// spends a token of its own bucket; any other sender one of its bucket and one of the
    /// global bucket, if both have one. An address not in the table would start with a full
    /// bucket, so only the global bucket can refuse it: when that is empty it is refused
    /// without entering the table, so a flood of new addresses neither evicts known senders
    /// nor costs more than the lookup. O(max_peers) integer compares; an eviction (at most as
    /// often as the global rate) another O(max_peers).
    pub fn allow(&mut self, peer: SocketAddr, now_ns: i64) -> bool {
        let p = self.params;
        if let Some(t) = self.trusted.as_mut().filter(|t| t.addr == peer) {
            t.last_seen_ns = t.last_seen_ns.max(now_ns);
            t.bucket.refill(now_ns, p.rate_per_s, p.burst);
            if t.bucket.tokens < 1.0 {
                self.counters.limited_trusted += 1;
                return false;
            }
            t.bucket.tokens -= 1.0;
            self.counters.allowed += 1;
            self.counters.allowed_trusted += 1;
            return true;
        }
        let global = self
            .global
            .get_or_insert_with(|| Bucket::full(p.global_burst, now_ns));
        global.refill(now_ns, p.global_rate_per_s, p.global_burst);
        let global_empty = global.tokens < 1.0;

        let found = self.find(peer);
        let i = match found {
            Some(i) => i,
            None if global_empty => {
                self.counters.limited_global += 1;
                return false;
            }
            None => {
                let fresh = Peer {
                    addr: peer,
                    bucket: Bucket::full(p.burst, now_ns),
                    last_seen_ns: now_ns,
                };
                if self.peers.len() < p.max_peers {
                    self.peers.push(fresh);
                    self.keys.push(key(peer));
                    self.peers.len() - 1
                } else {
                    let lru = self
                        .peers
                        .iter()
                        .enumerate()
                        .min_by_key(|(_, e)| e.last_seen_ns)
                        .map_or(0, |(i, _)| i);
                    self.peers[lru] = fresh;
                    self.keys[lru] = key(peer);
                    self.counters.evictions += 1;
                    lru
                }
            }
        };
        let entry = &mut self.peers[i];
        entry.last_seen_ns = entry.last_seen_ns.max(now_ns);
        entry.bucket.refill(now_ns, p.rate_per_s, p.burst);
        if entry.bucket.tokens < 1.0 {
            self.counters.limited_peer += 1;
            return false;
        }
        if global_empty {
            self.counters.limited_global += 1;
            return false;
        }
        entry.bucket.tokens -= 1.0;
        if let Some(g) = self.global.as_mut() {
            g.tokens -= 1.0;
        }
        self.counters.allowed += 1;
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::net::{IpAddr, Ipv4Addr};
    use teleop::validate::Violations;

    const MS: i64 = 1_000_000;

    fn addr(last: u8, port: u16) -> SocketAddr {
        SocketAddr::new(IpAddr::V4(Ipv4Addr::new(127, 0, 0, last)), port)
    }

    fn params(rate: f64, burst: f64, peers: usize) -> RateLimitParams {
        RateLimitParams {
            rate_per_s: rate,
            burst,
            global_rate_per_s: 1e6,
            global_burst: 1e6,
            max_peers: peers,
        }
    }

    #[test]
    fn bucket_allows_burst_then_refills_at_rate() {
        let mut l = RateLimiter::new(params(10.0, 5.0, 4));
        let a = addr(1, 1);
        let allowed = (0..20).filter(|_| l.allow(a, 0)).count();
        assert_eq!(allowed, 5, "the burst");
        assert_eq!(l.counters().limited_peer, 15);
        // 10/s: one token per 100 ms.
        assert!(!l.allow(a, 99 * MS));
        assert!(l.allow(a, 100 * MS));
        assert!(!l.allow(a, 150 * MS));
        // Over 10 s at 1 kHz offered, about 10/s pass.
        let passed = (0..10_000)
            .filter(|k| l.allow(a, 1000 * MS + k * MS))
            .count();
        assert!((100..=106).contains(&passed), "{passed}");
    }

    #[test]
    fn bucket_time_going_backwards_adds_no_tokens() {
        let mut l = RateLimiter::new(params(10.0, 1.0, 4));
        let a = addr(1, 1);
        assert!(l.allow(a, 1000 * MS));
        assert!(!l.allow(a, 0));
        assert!(!l.allow(a, 1050 * MS));
        assert!(l.allow(a, 1100 * MS));
    }

    #[test]
    fn peers_have_separate_buckets() {
        let mut l = RateLimiter::new(params(1.0, 2.0, 4));
        let (a, b) = (addr(1, 1), addr(1, 2));
        assert!(l.allow(a, 0) && l.allow(a, 0) && !l.allow(a, 0));
        assert!(l.allow(b, 0), "b is not limited by a's flood");
    }

    #[test]
    fn table_full_evicts_least_recently_seen() {
        let mut l = RateLimiter::new(params(1.0, 1.0, 2));
        let (a, b, c) = (addr(1, 1), addr(2, 1), addr(3, 1));
        assert!(l.allow(a, 0));
        assert!(l.allow(b, MS));
        assert!(!l.allow(a, 2 * MS), "a seen again: now b is the LRU");
        assert!(l.allow(c, 3 * MS), "c evicts b");
        assert_eq!(l.counters().evictions, 1);
        assert_eq!(l.peers(), 2);
        assert!(!l.allow(a, 4 * MS), "a kept its (empty) bucket");
        assert!(
            l.allow(b, 5 * MS),
            "b returns with a fresh bucket, evicting c"
        );
        assert_eq!(l.counters().evictions, 2);
    }

    #[test]
    fn global_bucket_bounds_many_spoofed_addresses() {
        let mut l = RateLimiter::new(RateLimitParams {
            rate_per_s: 100.0,
            burst: 100.0,
            global_rate_per_s: 50.0,
            global_burst: 10.0,
            max_peers: 8,
        });
        let passed = (0..1000u16).filter(|k| l.allow(addr(9, *k), 0)).count();
        assert_eq!(passed, 10);
        assert_eq!(l.counters().limited_global, 990);
        assert_eq!(l.peers(), 8, "the table stays bounded");
    }

    /// A flood from many addresses empties the global bucket; the established peer's
    /// datagrams still pass, while an unknown address's are refused.
    #[test]
    fn flood_emptying_the_global_bucket_does_not_starve_the_trusted_peer() {
        let mut l = RateLimiter::new(RateLimitParams {
            rate_per_s: 100.0,
            burst: 100.0,
            global_rate_per_s: 1000.0,
            global_burst: 500.0,
            max_peers: 64,
        });
        let (op, newcomer) = (addr(1, 7700), addr(1, 7701));
        assert!(l.allow(op, 0));
        l.trust(op, 0);
        assert_eq!(l.trusted(), Some(op));
        // 100 000/s from 10 000 addresses for 2 s; the operator at 10/s, the newcomer too.
        let (mut op_ok, mut new_ok, mut junk_ok) = (0, 0, 0);
        for k in 0..200_000i64 {
            let t = k * 10_000; // 10 µs apart
            junk_ok += usize::from(l.allow(addr(9, (k % 10_000) as u16), t));
            if k % 10_000 == 5_000 {
                op_ok += usize::from(l.allow(op, t));
                new_ok += usize::from(l.allow(newcomer, t));
            }
        }
        assert_eq!(op_ok, 20, "every datagram of the established peer passed");
        assert!(
            new_ok <= 2,
            "an unknown sender competes with the flood: {new_ok}"
        );
        // The global bucket bounds the junk: 1000/s over 2 s plus the burst.
        assert!((2400..=2501).contains(&junk_ok), "{junk_ok}");
        assert_eq!(l.counters().allowed_trusted, 20);
        assert_eq!(l.peers(), 64, "the table stays bounded");
    }

    #[test]
    fn trusted_peer_keeps_its_own_bucket_and_leaves_the_table() {
        let mut l = RateLimiter::new(params(10.0, 5.0, 2));
        let op = addr(1, 1);
        assert!(l.allow(op, 0) && l.allow(op, 0) && l.allow(op, 0));
        assert_eq!(l.peers(), 1);
        // Trusting keeps the two tokens it had left: no refill for being trusted.
        l.trust(op, 0);
        assert_eq!(l.peers(), 0, "the established peer is not in the table");
        assert!(l.allow(op, 0) && l.allow(op, 0));
        assert!(!l.allow(op, 0));
        assert_eq!(l.counters().limited_trusted, 1);
        // Churn through the table cannot evict it into a fresh bucket either.
        for k in 0..100 {
            let _ = l.allow(addr(2, k), MS);
        }
        assert!(!l.allow(op, MS), "still empty after the churn");
        assert!(l.allow(op, 100 * MS), "refills at its rate");
        // Trusting it again changes nothing.
        l.trust(op, 100 * MS);
        assert!(!l.allow(op, 100 * MS));
    }

    #[test]
    fn trust_moves_to_a_new_address_and_the_old_one_becomes_unknown() {
        let mut l = RateLimiter::new(RateLimitParams {
            rate_per_s: 10.0,
            burst: 5.0,
            global_rate_per_s: 1.0,
            global_burst: 1.0,
            max_peers: 4,
        });
        let (old, new) = (addr(1, 1), addr(1, 2));
        l.trust(old, 0);
        assert!(
            l.allow(old, 0) && l.allow(old, 0),
            "outside the global bucket"
        );
        assert!(l.allow(new, 0), "the new address takes the global token");
        l.trust(new, 0);
        assert_eq!(l.trusted(), Some(new));
        assert!(l.allow(new, 0), "its own bucket now");
        assert!(
            !l.allow(old, 0),
            "the old address is an unknown sender: the global bucket is empty"
        );
        assert_eq!(l.counters().limited_global, 1);
    }

    #[test]
    fn rate_limit_params_validate_names_fields() {
        let mut v = Violations::new();
        RateLimitParams {
            rate_per_s: 0.0,
            max_peers: 0,
            ..RateLimitParams::default()
        }
        .validate("gateway.rate-limit", &mut v);
        let fields: Vec<_> = v.list.iter().map(|x| x.field.as_str()).collect();
        assert_eq!(
            fields,
            [
                "gateway.rate-limit.rate-per-s",
                "gateway.rate-limit.max-peers"
            ]
        );
    }
}
