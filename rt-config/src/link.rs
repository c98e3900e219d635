//! Parameters of the internet link (`[gateway.link]`, `[gateway.clock]` and the operator's
//! `[link]` tables): the session policy, the rate limits and the clock filter. They live here,
//! with the rest of the configuration, so that `yonder config check` validates them; the
//! link itself (`services::link`) uses them.

use serde::{Deserialize, Serialize};
use teleop::validate::{Violations, join};

/// Session policy parameters of a receiver.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields, default)]
pub struct SessionParams {
    /// Refuse to adopt a session that started more than this long ago by the receiver's wall
    /// clock (s); 0 disables. Bounds how long captured datagrams stay useful against a receiver
    /// that restarted without a persisted floor. A peer whose session is older must restart
    /// (pick a new session) to be heard again after the receiver restarts.
    /// [A-link-1: our choice, one day.]
    pub max_session_age_s: f64,
    /// Refuse a session that claims to start more than this far in the receiver's future (s);
    /// 0 disables. Without it a peer with a clock set years ahead would raise the floor above
    /// every genuine session to come. [A-link-2: our choice, one hour of clock disagreement.]
    pub max_session_lead_s: f64,
}

impl Default for SessionParams {
    fn default() -> Self {
        Self {
            max_session_age_s: 86_400.0,
            max_session_lead_s: 3_600.0,
        }
    }
}

impl SessionParams {
    pub fn validate(&self, prefix: &str, v: &mut Violations) {
        v.range(
            prefix,
            "max-session-age-s",
            self.max_session_age_s,
            0.0,
            3.2e7,
        );
        v.range(
            prefix,
            "max-session-lead-s",
            self.max_session_lead_s,
            0.0,
            3.2e7,
        );
    }
}

/// Largest peer table a configuration may ask for: the lookup is a linear scan.
pub const MAX_PEERS_LIMIT: usize = 1024;

/// Rate-limit parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields, default)]
pub struct RateLimitParams {
    /// Sustained datagrams per second from one address. [A-link-3: our choice, 40× the
    /// link's busiest legitimate stream.]
    pub rate_per_s: f64,
    /// Datagrams one address may send at once (bucket depth); a new address starts full.
    pub burst: f64,
    /// Sustained datagrams per second from all addresses together.
    pub global_rate_per_s: f64,
    /// Bucket depth of the global limit.
    pub global_burst: f64,
    /// Addresses tracked at once; when full, the least recently seen is forgotten.
    pub max_peers: usize,
}

impl Default for RateLimitParams {
    fn default() -> Self {
        Self {
            rate_per_s: 100.0,
            burst: 100.0,
            global_rate_per_s: 1000.0,
            global_burst: 500.0,
            max_peers: 64,
        }
    }
}

impl RateLimitParams {
    pub fn validate(&self, prefix: &str, v: &mut Violations) {
        v.range_open_low(prefix, "rate-per-s", self.rate_per_s, 0.0, 1e9);
        v.range(prefix, "burst", self.burst, 1.0, 1e9);
        v.range_open_low(
            prefix,
            "global-rate-per-s",
            self.global_rate_per_s,
            0.0,
            1e9,
        );
        v.range(prefix, "global-burst", self.global_burst, 1.0, 1e9);
        v.range_int(
            prefix,
            "max-peers",
            i64::try_from(self.max_peers).unwrap_or(i64::MAX),
            1,
            MAX_PEERS_LIMIT as i64,
        );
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

impl ClockSyncParams {
    pub fn validate(&self, prefix: &str, v: &mut Violations) {
        v.range_int(
            prefix,
            "window",
            i64::try_from(self.window).unwrap_or(i64::MAX),
            1,
            MAX_WINDOW as i64,
        );
        v.range_open_low(prefix, "gain", self.gain, 0.0, 1.0);
        v.range(
            prefix,
            "step-threshold-ms",
            self.step_threshold_ms,
            0.0,
            3.6e6,
        );
        v.range_int(
            prefix,
            "step-confirm",
            i64::try_from(self.step_confirm).unwrap_or(i64::MAX),
            1,
            MAX_STEP_CONFIRM as i64,
        );
        v.range_open_low(prefix, "max-rtt-ms", self.max_rtt_ms, 0.0, 6e5);
    }
}

/// Receiver parameters (a `[gateway.link]` or `[operator.link]` table).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields, default)]
pub struct ReceiverParams {
    pub session: SessionParams,
    pub rate_limit: RateLimitParams,
}

impl ReceiverParams {
    pub fn validate(&self, prefix: &str, v: &mut Violations) {
        self.session.validate(&join(prefix, "session"), v);
        self.rate_limit.validate(&join(prefix, "rate-limit"), v);
    }
}
