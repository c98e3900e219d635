//! The link's parameters as they appear in the configuration files (`[gateway.link]`,
//! `[gateway.clock]`, `[operator.link]`, `[operator.clock]`): session lifetimes and rekeying,
//! the rate limits and the cookie threshold, and the clock filter. Plain data with serde; the
//! rules they must satisfy are checked by `rt-config` (`yonder config check`), which reports
//! every violation with its field path.

use serde::{Deserialize, Serialize};

/// Session lifetimes (WireGuard's timers, §6.1 of its paper, scaled to this link's rates).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields, default)]
pub struct SessionParams {
    /// The operator starts a new handshake once its session is this old (s); the old session
    /// carries traffic until the new one is confirmed. [WireGuard: Rekey-After-Time, 120 s.]
    pub rekey_after_s: f64,
    /// Neither side accepts or sends datagrams of a session older than this (s): bounds what a
    /// stolen session key exposes. Must exceed `rekey-after-s` by a few handshake retries.
    /// [WireGuard: Reject-After-Time, 180 s.]
    pub reject_after_s: f64,
    /// The operator starts a new handshake after sending this many datagrams in one session.
    /// [WireGuard: Rekey-After-Messages, 2⁶⁰.]
    pub rekey_after_messages: u64,
    /// The operator resends a handshake that got no answer after this long (ms).
    /// [Our choice: half the default link timeout, so that a lost handshake datagram costs at
    /// most this much.]
    pub handshake_retry_ms: u64,
}

/// Datagrams one session may carry at most: 2⁶⁴ − 2¹³ − 1 (WireGuard's Reject-After-Messages),
/// far below the 2⁶⁴ nonces of its key.
pub const REJECT_AFTER_MESSAGES: u64 = u64::MAX - (1 << 13);

impl Default for SessionParams {
    fn default() -> Self {
        Self {
            rekey_after_s: 120.0,
            reject_after_s: 180.0,
            rekey_after_messages: 1 << 60,
            handshake_retry_ms: 500,
        }
    }
}

/// Largest per-address table a configuration may ask for: the lookup is a linear scan.
pub const MAX_PEERS_LIMIT: usize = 1024;

/// Rate limits. Nothing here is ever charged by a datagram that has not authenticated, except
/// the handshake budget and the per-address handshake buckets (a handshake is what costs the
/// gateway public-key operations).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields, default)]
pub struct RateLimitParams {
    /// Sustained authenticated datagrams per second one session may send; more are dropped
    /// after authentication. [A-link-3: our choice, 40× the link's busiest legitimate stream.]
    pub rate_per_s: f64,
    /// Bucket depth of a session's own bucket.
    pub burst: f64,
    /// Handshakes per second the gateway processes (public-key work) for senders that have not
    /// proven their address. Past it the gateway is "under load" and answers a handshake with
    /// a cookie reply instead: the sender must prove it receives at its address before its
    /// handshake costs anything. [Our choice: a hundred times what one operator needs.]
    pub handshake_rate_per_s: f64,
    /// Bucket depth of the handshake budget.
    pub handshake_burst: f64,
    /// Handshakes per second one address that proved itself with a cookie may have processed.
    pub cookie_handshake_rate_per_s: f64,
    /// Cookie replies per second at most (each is smaller than the handshake it answers, so
    /// they amplify nothing; the bound keeps the cost of sending them bounded). An operator's
    /// handshake competes with a flood of handshakes above this rate for the replies.
    pub cookie_reply_rate_per_s: f64,
    /// Addresses tracked at once for the per-address handshake buckets; when full, the least
    /// recently seen is forgotten.
    pub max_peers: usize,
}

impl Default for RateLimitParams {
    fn default() -> Self {
        Self {
            rate_per_s: 100.0,
            burst: 100.0,
            handshake_rate_per_s: 50.0,
            handshake_burst: 20.0,
            cookie_handshake_rate_per_s: 5.0,
            cookie_reply_rate_per_s: 10_000.0,
            max_peers: 64,
        }
    }
}

/// Largest clock-filter window a configuration may ask for.
pub const MAX_WINDOW: usize = 64;

/// Largest `step-confirm`.
pub const MAX_STEP_CONFIRM: usize = 16;

/// Clock-sync parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields, default)]
pub struct ClockSyncParams {
    /// Samples in the clock filter: the estimate follows the minimum-rtt sample among the last
    /// `window` (NTP uses 8). [A-link-4]
    pub window: usize,
    /// Smoothing gain in (0, 1]: each sample moves the offset estimate this fraction of the way
    /// to the filter's best sample. 1 = no smoothing. [A-link-4]
    pub gain: f64,
    /// A sample whose [offset ± rtt/2] misses the estimate by more than this is inconsistent
    /// with it (ms). [A-link-4]
    pub step_threshold_ms: f64,
    /// Consecutive, mutually consistent, inconsistent-with-the-estimate samples that make a
    /// clock step; fewer are spikes and are ignored. [A-link-4]
    pub step_confirm: usize,
    /// Exchanges with a larger rtt are discarded (their offset bound is useless) (ms).
    pub max_rtt_ms: f64,
}

impl Default for ClockSyncParams {
    fn default() -> Self {
        Self {
            window: 8,
            gain: 0.25,
            step_threshold_ms: 20.0,
            step_confirm: 3,
            max_rtt_ms: 10_000.0,
        }
    }
}

/// One end's link parameters (a `[gateway.link]` or `[operator.link]` table).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields, default)]
pub struct LinkParams {
    pub session: SessionParams,
    pub rate_limit: RateLimitParams,
}

/// Seconds (validated finite and non-negative) as ns, saturating.
pub(crate) fn s_to_ns(s: f64) -> i64 {
    if s.is_finite() && s > 0.0 {
        (s * 1e9).min(i64::MAX as f64) as i64
    } else {
        0
    }
}

impl SessionParams {
    pub fn rekey_after_ns(&self) -> i64 {
        s_to_ns(self.rekey_after_s)
    }
    pub fn reject_after_ns(&self) -> i64 {
        s_to_ns(self.reject_after_s)
    }
    pub fn handshake_retry_ns(&self) -> i64 {
        i64::try_from(self.handshake_retry_ms)
            .unwrap_or(i64::MAX / 1_000_000)
            .saturating_mul(1_000_000)
    }
}
