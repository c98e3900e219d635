//! Topic names and the port limits (QoS) of every topic. Every process of one stack must use
//! the same values: iceoryx2 fixes a service's limits when the first process creates it, and a
//! later opener that asks for more is refused.
//!
//! How the values were chosen:
//! - `buffer`: samples a subscriber can hold between two reads. Latest-value topics need only a
//!   few (the reader keeps the newest); command topics hold a whole burst, because every command
//!   counts. iceoryx2 overwrites the oldest sample when a buffer is full; the subscriber then
//!   sees a sequence gap and counts it as lost.
//! - `history`: samples a newly connected (e.g. restarted) subscriber receives from before it
//!   connected. 1 for state a reader needs at once (pose, ranges, feedback, health, link);
//!   0 for commands, which must never be executed twice or late after a restart. iceoryx2
//!   delivers history when the publisher next sends or updates its connections.
//! - `max_publishers`: 1 everywhere: each topic has exactly one writer by design, so a second
//!   writer (a misconfigured stack) fails at start-up instead of interleaving commands. A
//!   crashed writer's port is reclaimed by the dead-node clean-up of its restart.
//! - `max_subscribers`: the consumers in the architecture plus a recorder and `yonder stats`.

use crate::messages::*;
use core::marker::PhantomData;

/// Port limits of one topic, applied when the service is created and required (as minimums)
/// when it is opened.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Qos {
    /// Subscriber buffer size, samples.
    pub buffer: usize,
    /// Samples delivered to a late-joining subscriber.
    pub history: usize,
    /// Maximum simultaneous publishers.
    pub max_publishers: usize,
    /// Maximum simultaneous subscribers.
    pub max_subscribers: usize,
}

/// A topic: its name without the bus prefix, its message type and its QoS.
#[derive(Debug)]
pub struct TopicSpec<T> {
    /// Name without the bus prefix, e.g. `vision/pose`.
    pub name: &'static str,
    /// Port limits.
    pub qos: Qos,
    _message: PhantomData<fn() -> T>,
}

impl<T> TopicSpec<T> {
    /// A topic carrying `T`.
    pub const fn new(name: &'static str, qos: Qos) -> Self {
        Self {
            name,
            qos,
            _message: PhantomData,
        }
    }
}

impl<T> Clone for TopicSpec<T> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<T> Copy for TopicSpec<T> {}

/// Robot posture from the overhead camera, 30 Hz.
pub const VISION_POSE: &str = "vision/pose";
/// The five IR ranges, 20 Hz.
pub const ROBOT_RANGES: &str = "robot/ranges";
/// Wheel command from the control loop, 20 Hz.
pub const ROBOT_WHEEL_CMD: &str = "robot/wheel_cmd";
/// Operator commands u_r(i) as they arrive at the gateway.
pub const OPERATOR_COMMAND: &str = "operator/command";
/// Command filter output u_c(k), every T (or T_p).
pub const FILTER_COMMAND: &str = "filter/command";
/// Feedback j, P_r(j), d_r(j), per command start.
pub const REMOTE_FEEDBACK: &str = "remote/feedback";
/// Internet link state, on change and at 1 Hz.
pub const LINK_STATE: &str = "link/state";
/// The simulated plant's true posture (tests and reports only; a real robot has none).
pub const SIM_TRUTH: &str = "sim/truth";
/// Prefix of the per-service health topics.
pub const HEALTH_PREFIX: &str = "health/";

/// The health topic of `service`, e.g. `health/control`. Allocates: call at start-up.
pub fn health_topic(service: &str) -> String {
    format!("{HEALTH_PREFIX}{service}")
}

/// QoS of `vision/pose`: latest value, a restarted reader gets the last pose.
pub const VISION_POSE_QOS: Qos = Qos {
    buffer: 4,
    history: 1,
    max_publishers: 1,
    max_subscribers: 8,
};
/// QoS of `robot/ranges`: latest value with history, as `vision/pose`.
pub const ROBOT_RANGES_QOS: Qos = Qos {
    buffer: 4,
    history: 1,
    max_publishers: 1,
    max_subscribers: 8,
};
/// QoS of `robot/wheel_cmd`: latest value, no history (a restarted plant must not drive on
/// an old command; it waits ≤ one period for a fresh one).
pub const ROBOT_WHEEL_CMD_QOS: Qos = Qos {
    buffer: 4,
    history: 0,
    max_publishers: 1,
    max_subscribers: 4,
};
/// QoS of `operator/command`: every command counts, a burst after a link stall fits, no
/// replay after a restart.
pub const OPERATOR_COMMAND_QOS: Qos = Qos {
    buffer: 64,
    history: 0,
    max_publishers: 1,
    max_subscribers: 4,
};
/// QoS of `filter/command`: as `operator/command`.
pub const FILTER_COMMAND_QOS: Qos = Qos {
    buffer: 64,
    history: 0,
    max_publishers: 1,
    max_subscribers: 4,
};
/// QoS of `remote/feedback`: every j counts for the operator's estimator; a restarted
/// gateway gets the last one to resend.
pub const REMOTE_FEEDBACK_QOS: Qos = Qos {
    buffer: 32,
    history: 1,
    max_publishers: 1,
    max_subscribers: 4,
};
/// QoS of every `health/<service>`: latest value, a late `yonder stats` sees it at once.
pub const HEALTH_QOS: Qos = Qos {
    buffer: 4,
    history: 1,
    max_publishers: 1,
    max_subscribers: 8,
};
/// QoS of `link/state`: latest value, a restarted service knows at once whether the link is up.
pub const LINK_STATE_QOS: Qos = Qos {
    buffer: 4,
    history: 1,
    max_publishers: 1,
    max_subscribers: 8,
};

/// `vision/pose` with its type and QoS.
pub const VISION_POSE_TOPIC: TopicSpec<VisionPoseV1> = TopicSpec::new(VISION_POSE, VISION_POSE_QOS);
/// `robot/ranges` with its type and QoS.
pub const ROBOT_RANGES_TOPIC: TopicSpec<RobotRangesV1> =
    TopicSpec::new(ROBOT_RANGES, ROBOT_RANGES_QOS);
/// `robot/wheel_cmd` with its type and QoS.
pub const ROBOT_WHEEL_CMD_TOPIC: TopicSpec<WheelCmdV2> =
    TopicSpec::new(ROBOT_WHEEL_CMD, ROBOT_WHEEL_CMD_QOS);
/// `operator/command` with its type and QoS.
pub const OPERATOR_COMMAND_TOPIC: TopicSpec<OperatorCommandV2> =
    TopicSpec::new(OPERATOR_COMMAND, OPERATOR_COMMAND_QOS);
/// `filter/command` with its type and QoS.
pub const FILTER_COMMAND_TOPIC: TopicSpec<FilterCommandV2> =
    TopicSpec::new(FILTER_COMMAND, FILTER_COMMAND_QOS);
/// `remote/feedback` with its type and QoS.
pub const REMOTE_FEEDBACK_TOPIC: TopicSpec<RemoteFeedbackV2> =
    TopicSpec::new(REMOTE_FEEDBACK, REMOTE_FEEDBACK_QOS);
/// `sim/truth` with its type and QoS: the simulated plant's true posture, at the vision rate.
pub const SIM_TRUTH_TOPIC: TopicSpec<VisionPoseV1> = TopicSpec::new(SIM_TRUTH, VISION_POSE_QOS);
/// `link/state` with its type and QoS.
pub const LINK_STATE_TOPIC: TopicSpec<LinkStateV2> = TopicSpec::new(LINK_STATE, LINK_STATE_QOS);

/// Every fixed topic with its QoS (the health topics are per service: [`health_topic`]).
pub const FIXED_TOPICS: [(&str, Qos); 7] = [
    (VISION_POSE, VISION_POSE_QOS),
    (ROBOT_RANGES, ROBOT_RANGES_QOS),
    (ROBOT_WHEEL_CMD, ROBOT_WHEEL_CMD_QOS),
    (OPERATOR_COMMAND, OPERATOR_COMMAND_QOS),
    (FILTER_COMMAND, FILTER_COMMAND_QOS),
    (REMOTE_FEEDBACK, REMOTE_FEEDBACK_QOS),
    (LINK_STATE, LINK_STATE_QOS),
];

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn qos_history_fits_buffer_and_limits_are_positive() {
        for (name, q) in FIXED_TOPICS.iter().chain([("health/x", HEALTH_QOS)].iter()) {
            assert!(q.history <= q.buffer, "{name}: history > buffer");
            assert!(
                q.buffer >= 1 && q.max_publishers >= 1 && q.max_subscribers >= 1,
                "{name}"
            );
        }
    }

    #[test]
    fn commands_have_no_history_and_state_has_history() {
        assert_eq!(OPERATOR_COMMAND_QOS.history, 0);
        assert_eq!(FILTER_COMMAND_QOS.history, 0);
        assert_eq!(ROBOT_WHEEL_CMD_QOS.history, 0);
        assert_eq!(VISION_POSE_QOS.history, 1);
        assert_eq!(LINK_STATE_QOS.history, 1);
        assert_eq!(OPERATOR_COMMAND_QOS.buffer, 64);
    }

    #[test]
    fn topic_names_are_distinct_and_health_is_prefixed() {
        for (i, (a, _)) in FIXED_TOPICS.iter().enumerate() {
            assert!(!a.starts_with(HEALTH_PREFIX));
            for (b, _) in &FIXED_TOPICS[i + 1..] {
                assert_ne!(a, b);
            }
        }
        assert_eq!(health_topic("control"), "health/control");
        assert_eq!(VISION_POSE_TOPIC.name, VISION_POSE);
    }
}
