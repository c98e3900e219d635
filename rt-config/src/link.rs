//! The rules of the internet link's parameters (`[gateway.link]`, `[gateway.clock]` and the
//! operator's `[link]` and `[clock]` tables), so that `yonder config check` reports every
//! violation with its field path. The parameter types themselves belong to the `link` crate
//! (re-exported here), which uses them.

pub use link::params::{
    ClockSyncParams, LinkParams, MAX_PEERS_LIMIT, MAX_STEP_CONFIRM, MAX_WINDOW, RateLimitParams,
    SessionParams,
};
use teleop::validate::{Violations, join};

/// Checks a parameter table, pushing one violation per bad field.
pub trait Validate {
    fn validate(&self, prefix: &str, v: &mut Violations);
}

fn int(x: u64) -> i64 {
    i64::try_from(x).unwrap_or(i64::MAX)
}

impl Validate for SessionParams {
    fn validate(&self, prefix: &str, v: &mut Violations) {
        v.range(prefix, "rekey-after-s", self.rekey_after_s, 1.0, 86_400.0);
        v.range(prefix, "reject-after-s", self.reject_after_s, 1.0, 86_400.0);
        if self.reject_after_s.is_finite()
            && self.rekey_after_s.is_finite()
            && self.reject_after_s
                < self.rekey_after_s + 3.0 * self.handshake_retry_ms as f64 * 1e-3
        {
            v.push(
                join(prefix, "reject-after-s"),
                format!("{}", self.reject_after_s),
                format!(
                    "must exceed rekey-after-s ({}) by at least three handshake retries \
                     ({} ms each), or a rekey that loses a datagram ends the session",
                    self.rekey_after_s, self.handshake_retry_ms
                ),
            );
        }
        v.range_int(
            prefix,
            "rekey-after-messages",
            int(self.rekey_after_messages),
            1,
            i64::MAX,
        );
        v.range_int(
            prefix,
            "handshake-retry-ms",
            int(self.handshake_retry_ms),
            10,
            60_000,
        );
    }
}

impl Validate for RateLimitParams {
    fn validate(&self, prefix: &str, v: &mut Violations) {
        v.range_open_low(prefix, "rate-per-s", self.rate_per_s, 0.0, 1e9);
        v.range(prefix, "burst", self.burst, 1.0, 1e9);
        v.range_open_low(
            prefix,
            "handshake-rate-per-s",
            self.handshake_rate_per_s,
            0.0,
            1e6,
        );
        v.range(prefix, "handshake-burst", self.handshake_burst, 1.0, 1e6);
        v.range_open_low(
            prefix,
            "cookie-handshake-rate-per-s",
            self.cookie_handshake_rate_per_s,
            0.0,
            1e6,
        );
        v.range_open_low(
            prefix,
            "cookie-reply-rate-per-s",
            self.cookie_reply_rate_per_s,
            0.0,
            1e7,
        );
        v.range_int(
            prefix,
            "max-peers",
            i64::try_from(self.max_peers).unwrap_or(i64::MAX),
            1,
            MAX_PEERS_LIMIT as i64,
        );
    }
}

impl Validate for ClockSyncParams {
    fn validate(&self, prefix: &str, v: &mut Violations) {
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

impl Validate for LinkParams {
    fn validate(&self, prefix: &str, v: &mut Violations) {
        self.session.validate(&join(prefix, "session"), v);
        self.rate_limit.validate(&join(prefix, "rate-limit"), v);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fields(v: &Violations) -> Vec<&str> {
        v.list.iter().map(|x| x.field.as_str()).collect()
    }

    #[test]
    fn defaults_are_valid() {
        let mut v = Violations::new();
        LinkParams::default().validate("gateway.link", &mut v);
        ClockSyncParams::default().validate("gateway.clock", &mut v);
        assert!(v.is_empty(), "{v}");
    }

    #[test]
    fn rate_limit_params_validate_names_fields() {
        let mut v = Violations::new();
        RateLimitParams {
            rate_per_s: 0.0,
            max_peers: 0,
            ..RateLimitParams::default()
        }
        .validate("gateway.link.rate-limit", &mut v);
        assert_eq!(
            fields(&v),
            [
                "gateway.link.rate-limit.rate-per-s",
                "gateway.link.rate-limit.max-peers"
            ]
        );
    }

    #[test]
    fn session_params_need_room_for_retries_before_keys_are_rejected() {
        let mut v = Violations::new();
        SessionParams {
            rekey_after_s: 120.0,
            reject_after_s: 121.0,
            ..SessionParams::default()
        }
        .validate("operator.link.session", &mut v);
        assert_eq!(fields(&v), ["operator.link.session.reject-after-s"]);
        assert!(v.to_string().contains("three handshake retries"), "{v}");
    }

    #[test]
    fn clock_sync_params_validate_names_fields() {
        let mut v = Violations::new();
        ClockSyncParams {
            window: 0,
            gain: 0.0,
            step_confirm: 17,
            ..ClockSyncParams::default()
        }
        .validate("operator.clock-sync", &mut v);
        assert_eq!(
            fields(&v),
            [
                "operator.clock-sync.window",
                "operator.clock-sync.gain",
                "operator.clock-sync.step-confirm"
            ]
        );
    }
}
