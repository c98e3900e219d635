//! Token-bucket rate limits on received datagrams: one bucket per sender address in a bounded
//! table (least recently seen evicted), and one bucket for all senders together.
//!
//! It runs before any cryptography, so a flood costs the receiver a table lookup per datagram,
//! not a Poly1305 verification. A sender that spoofs the operator's address can use up the
//! operator's bucket; the per-peer limit is far above the link's real rates (commands every
//! 0.4 s, pings and feedback a few per second) to make that need a flood, which the global
//! bucket then bounds. Pure: the caller passes `now_ns`; nothing allocates after `new`.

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

/// Per-address and global token buckets.
#[derive(Debug, Clone)]
pub struct RateLimiter {
    params: RateLimitParams,
    /// At most `max_peers` entries (capacity reserved in `new`).
    peers: Vec<Peer>,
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
            global: None,
            counters: RateLimitCounters::default(),
        }
    }

    pub fn counters(&self) -> RateLimitCounters {
        self.counters
    }

    /// Addresses currently tracked.
    pub fn peers(&self) -> usize {
        self.peers.len()
    }

    /// Whether a datagram from `peer` at `now_ns` may be processed; takes one token from the
    /// peer's bucket and one from the global bucket if both have one. O(max_peers).
    pub fn allow(&mut self, peer: SocketAddr, now_ns: i64) -> bool {
        let p = self.params;
        let global = self
            .global
            .get_or_insert_with(|| Bucket::full(p.global_burst, now_ns));
        global.refill(now_ns, p.global_rate_per_s, p.global_burst);

        let i = match self.peers.iter().position(|e| e.addr == peer) {
            Some(i) => i,
            None => {
                let fresh = Peer {
                    addr: peer,
                    bucket: Bucket::full(p.burst, now_ns),
                    last_seen_ns: now_ns,
                };
                if self.peers.len() < p.max_peers {
                    self.peers.push(fresh);
                    self.peers.len() - 1
                } else {
                    let lru = self
                        .peers
                        .iter()
                        .enumerate()
                        .min_by_key(|(_, e)| e.last_seen_ns)
                        .map_or(0, |(i, _)| i);
                    self.peers[lru] = fresh;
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
        if global.tokens < 1.0 {
            self.counters.limited_global += 1;
            return false;
        }
        entry.bucket.tokens -= 1.0;
        global.tokens -= 1.0;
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
