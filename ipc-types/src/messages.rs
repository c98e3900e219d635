//! The version-1 message of every topic. Field order is chosen so that no implicit padding
//! is needed (8-byte fields first, then 4-, then 1-byte fields, then explicit `_pad`), and
//! `layout_tests` pins every offset: changing one is a new version, never an edit.

use crate::Header;
use crate::fixed_str::{read_fixed_str, write_fixed_str};
use iceoryx2_bb_derive_macros::ZeroCopySend;
use iceoryx2_bb_elementary_traits::zero_copy_send::ZeroCopySend;

/// Number of IR range sensors; index `i` holds sensor `m = i − 2` (m = −2..=2).
pub const RANGE_SENSORS: usize = 5;

message! {
    /// `vision/pose`: the robot posture measured by the overhead camera.
    #[repr(C)]
    #[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
    #[type_name("yonder::v1::VisionPose")]
    pub struct VisionPoseV1 {
        /// Common header; `origin_ns` = `capture_ns`.
        pub header: Header,
        /// Position x, cm.
        pub x_cm: f64,
        /// Position y, cm.
        pub y_cm: f64,
        /// Heading, rad, wrapped to (−π, π].
        pub theta_rad: f64,
        /// Camera frame number (monotonic per camera run).
        pub frame: u64,
        /// `CLOCK_MONOTONIC` ns when the frame was captured.
        pub capture_ns: u64,
        /// Detection quality 0..=100 (0 = no detection; the pose fields are then stale).
        pub quality: u8,
        /// Always zero.
        pub _pad: [u8; 7],
    }
}
has_header!(VisionPoseV1, "yonder::v1::VisionPose");

message! {
    /// `robot/ranges`: the five IR range readings.
    #[repr(C)]
    #[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
    #[type_name("yonder::v1::RobotRanges")]
    pub struct RobotRangesV1 {
        /// Common header; `origin_ns` = when the sensor frame was read.
        pub header: Header,
        /// Ranges, cm, sensor m = −2..=2 in order (index = m + 2).
        pub ranges_cm: [f64; RANGE_SENSORS],
        /// Bit `i` ([`RobotRangesV1::invalid_bit`]) = sensor i's reading is invalid or
        /// saturated; [`RobotRangesV1::STALE`] = no fresh frame, values repeated.
        pub status: u32,
        /// Always zero.
        pub _pad: u32,
    }
}
has_header!(RobotRangesV1, "yonder::v1::RobotRanges");

impl RobotRangesV1 {
    /// `status` bit: the sensor link delivered no fresh frame; the values are the last ones.
    pub const STALE: u32 = 1 << 8;

    /// `status` bit marking sensor index `i` (0..5) invalid.
    pub const fn invalid_bit(i: usize) -> u32 {
        assert!(i < RANGE_SENSORS);
        1 << i
    }
}

message! {
    /// `robot/wheel_cmd`: the control loop's output to the plant.
    #[repr(C)]
    #[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
    #[type_name("yonder::v2::WheelCmd")]
    pub struct WheelCmdV2 {
        /// Common header; `origin_ns` = the control tick's start.
        pub header: Header,
        /// Linear velocity, cm/s.
        pub v_cm_s: f64,
        /// Angular velocity, rad/s.
        pub omega_rad_s: f64,
        /// Left wheel speed, cm/s.
        pub left_cm_s: f64,
        /// Right wheel speed, cm/s.
        pub right_cm_s: f64,
        /// `origin_ns` (capture stamp) of the pose this command was computed from; 0 if none.
        pub pose_origin_ns: u64,
        /// Control tick number.
        pub tick: u64,
        /// The measured posture the tick used, x (cm): P_r for the feedback of started commands.
        /// When commands started at this tick on a path, the posture where the first of them
        /// started, interpolated between this tick and the previous one.
        pub pose_x_cm: f64,
        /// The measured posture's y (cm).
        pub pose_y_cm: f64,
        /// The measured posture's heading (rad).
        pub pose_theta_rad: f64,
        /// Forward speed cap of the obstacle guard, cm/s (`f64::INFINITY` when inactive).
        pub forward_cap_cm_s: f64,
        /// The link epoch the controller executes (64 bits: never wraps).
        pub epoch: u64,
        /// [`WheelCmdV2::STOP`] | [`WheelCmdV2::SAFETY_STOP`] | [`WheelCmdV2::SPEED_LIMITED`]
        /// | [`WheelCmdV2::NO_POSE`] | [`WheelCmdV2::RESYNC`] | [`WheelCmdV2::ACTIVE`]
        /// | [`WheelCmdV2::STOP_LATCHED`].
        pub flags: u32,
        /// The command being executed (valid with [`WheelCmdV2::ACTIVE`]).
        pub active_index: u32,
        /// First command that started at this tick (valid when `started_count > 0`).
        pub started_first: u32,
        /// Number of consecutive commands that started at this tick, from `started_first`.
        pub started_count: u32,
        /// Why a new epoch started (with [`WheelCmdV2::RESYNC`]): a [`ResyncReason`] code;
        /// [`WheelCmdV2::resync`] decodes both.
        pub resync_reason: u32,
        /// The newest operator stop (its id) executed in this operator run; 0: none.
        pub stop_ack: u32,
    }
}
has_header!(WheelCmdV2, "yonder::v2::WheelCmd");

impl WheelCmdV2 {
    /// The robot is commanded to stand still (path done, operator stop, no path).
    pub const STOP: u32 = 1 << 0;
    /// Stopped by the environment supervisor (obstacle).
    pub const SAFETY_STOP: u32 = 1 << 1;
    /// Speeds were clipped to the configured limits.
    pub const SPEED_LIMITED: u32 = 1 << 2;
    /// No usable pose (missing or too old): the command is a stop.
    pub const NO_POSE: u32 = 1 << 3;
    /// This tick started a new epoch at the measured posture: send a re-synchronising
    /// feedback.
    pub const RESYNC: u32 = 1 << 4;
    /// `active_index` is valid.
    pub const ACTIVE: u32 = 1 << 5;
    /// An operator stop holds the robot until a command issued after it arrives.
    pub const STOP_LATCHED: u32 = 1 << 6;

    /// Why this tick started a new epoch: `None` without [`WheelCmdV2::RESYNC`] or with a
    /// reason this version does not know.
    pub const fn resync(&self) -> Option<ResyncReason> {
        if self.flags & Self::RESYNC == 0 {
            return None;
        }
        ResyncReason::from_code(self.resync_reason)
    }
}

/// Why the controller started a new epoch ([`WheelCmdV2::resync_reason`],
/// [`RemoteFeedbackV2::resync_reason`]). Zero is deliberately not a reason.
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ResyncReason {
    /// An operator stop (it bypasses the command queue).
    OperatorStop = 1,
    /// The obstacle guard held the robot while path remained, for `blocked-after-s`.
    Blocked = 2,
    /// A command index was skipped: the path would continue from the wrong place.
    MissingCommand = 3,
    /// A command was older than `max-command-age-s` when it became available.
    StaleCommand = 4,
    /// The controller (re)started.
    Startup = 5,
    /// A new operator session.
    NewSession = 6,
    /// Nothing was heard from the operator for `[control] on-link-silence`'s `stop-after-ms`.
    LinkSilence = 7,
}

impl ResyncReason {
    pub const ALL: [ResyncReason; 7] = [
        ResyncReason::OperatorStop,
        ResyncReason::Blocked,
        ResyncReason::MissingCommand,
        ResyncReason::StaleCommand,
        ResyncReason::Startup,
        ResyncReason::NewSession,
        ResyncReason::LinkSilence,
    ];

    /// The reason for a wire value, or `None` for an unknown value.
    pub const fn from_code(code: u32) -> Option<Self> {
        match code {
            1 => Some(Self::OperatorStop),
            2 => Some(Self::Blocked),
            3 => Some(Self::MissingCommand),
            4 => Some(Self::StaleCommand),
            5 => Some(Self::Startup),
            6 => Some(Self::NewSession),
            7 => Some(Self::LinkSilence),
            _ => None,
        }
    }

    /// The wire value.
    pub const fn code(self) -> u32 {
        self as u32
    }
}

/// What an [`OperatorCommandV2`] asks for. Zero is deliberately not a kind, so that a zeroed
/// sample is rejected.
#[repr(u8)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CommandKind {
    /// A motion command u_r(i) for the command filter.
    Command = 1,
    /// Stop now: bypasses the command queue.
    Stop = 2,
    /// A new operator session (the gateway publishes it before the session's first message):
    /// the controller starts a new epoch, so that the new operator's virtual robot starts from
    /// the real robot's state now.
    Resync = 3,
}

impl CommandKind {
    /// The kind for a wire value, or `None` for an unknown value.
    pub const fn from_u8(v: u8) -> Option<Self> {
        match v {
            1 => Some(Self::Command),
            2 => Some(Self::Stop),
            3 => Some(Self::Resync),
            _ => None,
        }
    }
}

message! {
    /// `operator/command`: a command u_r(i) as it arrived from the operator.
    #[repr(C)]
    #[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
    #[type_name("yonder::v2::OperatorCommand")]
    pub struct OperatorCommandV2 {
        /// Common header; `origin_ns` = `arrival_ns`.
        pub header: Header,
        /// Send stamp on the operator PC's clock, ns.
        pub operator_send_ns: u64,
        /// Arrival stamp at the gateway, robot `CLOCK_MONOTONIC` ns.
        pub arrival_ns: u64,
        /// Estimated issue time on the robot clock (send − clock offset), ns; can be negative.
        pub issue_ns: i64,
        /// Linear velocity, cm/s.
        pub v_cm_s: f64,
        /// Angular velocity, rad/s.
        pub omega_rad_s: f64,
        /// Epoch: incremented by every resync (64 bits: never wraps).
        pub epoch: u64,
        /// Operator run (changes when the operator restarts, not when it rekeys).
        pub session: u32,
        /// Command index i within the epoch.
        pub index: u32,
        /// [`OperatorCommandV2::CLOCK_UNSYNCED`].
        pub flags: u32,
        /// A stop: its id (1, 2, … per operator run; a resend repeats it).
        pub stop_id: u32,
        /// A command: the newest stop the operator issued before it (0: none), which the
        /// command releases.
        pub after_stop: u32,
        /// [`CommandKind`] as `u8`.
        pub kind: u8,
        /// Always zero.
        pub _pad: [u8; 3],
    }
}
has_header!(OperatorCommandV2, "yonder::v2::OperatorCommand");

impl OperatorCommandV2 {
    /// `issue_ns` was estimated without a valid clock-offset estimate.
    pub const CLOCK_UNSYNCED: u32 = 1 << 0;

    /// The decoded kind, or `None` for an unknown wire value.
    pub const fn kind(&self) -> Option<CommandKind> {
        CommandKind::from_u8(self.kind)
    }
}

message! {
    /// `filter/command`: the command filter's output u_c(k).
    #[repr(C)]
    #[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
    #[type_name("yonder::v2::FilterCommand")]
    pub struct FilterCommandV2 {
        /// Common header; `origin_ns` = `emit_ns`.
        pub header: Header,
        /// When the filter emitted the command (o_k), robot ns.
        pub emit_ns: u64,
        /// Issue time of the command on the robot's clock (operator stamp − clock offset).
        pub issue_ns: i64,
        /// Linear velocity, cm/s.
        pub v_cm_s: f64,
        /// Angular velocity, rad/s.
        pub omega_rad_s: f64,
        /// Epoch of the command.
        pub epoch: u64,
        /// Command index.
        pub index: u32,
        /// Commands waiting in the filter's queue after this one.
        pub backlog: u32,
        /// As [`OperatorCommandV2::stop_id`].
        pub stop_id: u32,
        /// As [`OperatorCommandV2::after_stop`].
        pub after_stop: u32,
        /// 1 when emitted at the catch-up period T_p instead of T, else 0.
        pub catch_up: u8,
        /// [`CommandKind`] as u8: a command, or a stop forwarded at once.
        pub kind: u8,
        /// Always zero.
        pub _pad: [u8; 6],
    }
}
has_header!(FilterCommandV2, "yonder::v2::FilterCommand");

message! {
    /// `remote/feedback`: j, P_r(j) and d_r(j), published when command j starts.
    #[repr(C)]
    #[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
    #[type_name("yonder::v2::RemoteFeedback")]
    pub struct RemoteFeedbackV2 {
        /// Common header; `origin_ns` = `pose_ns`.
        pub header: Header,
        /// Capture stamp of the pose, robot ns.
        pub pose_ns: u64,
        /// Position x, cm.
        pub x_cm: f64,
        /// Position y, cm.
        pub y_cm: f64,
        /// Heading, rad.
        pub theta_rad: f64,
        /// Ranges d_r(j), cm, sensor m = −2..=2 in order.
        pub ranges_cm: [f64; RANGE_SENSORS],
        /// Epoch of command j.
        pub epoch: u64,
        /// Command index j.
        pub index: u32,
        /// [`RemoteFeedbackV2::BLOCKED`] | [`RemoteFeedbackV2::SAFETY_STOP`] |
        /// [`RemoteFeedbackV2::PATH_DONE`] | [`RemoteFeedbackV2::RESYNC`].
        pub flags: u32,
        /// With [`RemoteFeedbackV2::RESYNC`]: why the robot started a new epoch, a
        /// [`ResyncReason`] code ([`RemoteFeedbackV2::resync`]); 0 otherwise.
        pub resync_reason: u32,
        /// As [`WheelCmdV2::stop_ack`].
        pub stop_ack: u32,
    }
}
has_header!(RemoteFeedbackV2, "yonder::v2::RemoteFeedback");

impl RemoteFeedbackV2 {
    /// The path ahead is blocked by an obstacle.
    pub const BLOCKED: u32 = 1 << 0;
    /// The robot is stopped by the environment supervisor.
    pub const SAFETY_STOP: u32 = 1 << 1;
    /// The robot reached the end of the received path.
    pub const PATH_DONE: u32 = 1 << 2;
    /// The robot started a new epoch at this posture: the operator re-synchronises its
    /// virtual robot here and issues commands in `epoch`.
    pub const RESYNC: u32 = 1 << 3;
    /// An operator stop holds the robot ([`WheelCmdV2::STOP_LATCHED`]).
    pub const STOP_LATCHED: u32 = 1 << 4;

    /// Why the robot started a new epoch: `None` without [`RemoteFeedbackV2::RESYNC`] or with
    /// a reason this version does not know.
    pub const fn resync(&self) -> Option<ResyncReason> {
        if self.flags & Self::RESYNC == 0 {
            return None;
        }
        ResyncReason::from_code(self.resync_reason)
    }
}

/// Life-cycle state of a service in [`HealthV1::state`]. Zero is not a state.
#[repr(u8)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ServiceState {
    /// Initialising; not yet in its loop.
    Starting = 1,
    /// In its loop and healthy.
    Running = 2,
    /// In its loop, but an input is missing or stale, or errors are counted.
    Degraded = 3,
    /// Leaving its loop.
    Stopping = 4,
}

impl ServiceState {
    /// The state for a wire value, or `None` for an unknown value.
    pub const fn from_u8(v: u8) -> Option<Self> {
        match v {
            1 => Some(Self::Starting),
            2 => Some(Self::Running),
            3 => Some(Self::Degraded),
            4 => Some(Self::Stopping),
            _ => None,
        }
    }
}

message! {
    /// Timing statistics of one periodic loop over the last health interval.
    #[repr(C)]
    #[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
    #[type_name("yonder::v1::LoopStat")]
    pub struct LoopStatV1 {
        /// Loop name, NUL-padded UTF-8 ([`LoopStatV1::set_name`]).
        pub name: [u8; 24],
        /// Ticks since start.
        pub ticks: u64,
        /// Overruns (deadlines missed) since start.
        pub overruns: u64,
        /// Wake-up lateness p50 over the interval, ns.
        pub lateness_p50_ns: u64,
        /// Wake-up lateness p99, ns.
        pub lateness_p99_ns: u64,
        /// Wake-up lateness p99.9, ns.
        pub lateness_p999_ns: u64,
        /// Wake-up lateness maximum, ns.
        pub lateness_max_ns: u64,
        /// Compute time per tick p50, ns.
        pub compute_p50_ns: u64,
        /// Compute time p99, ns.
        pub compute_p99_ns: u64,
        /// Compute time maximum, ns.
        pub compute_max_ns: u64,
    }
}

impl LoopStatV1 {
    /// Sets the name; returns `false` if it had to be cut to 24 bytes.
    pub fn set_name(&mut self, name: &str) -> bool {
        write_fixed_str(&mut self.name, name)
    }

    /// The name.
    pub fn name(&self) -> &str {
        read_fixed_str(&self.name)
    }
}

/// [`TopicStatV1::role`]: empty slot.
pub const ROLE_NONE: u8 = 0;
/// [`TopicStatV1::role`]: the service subscribes to the topic.
pub const ROLE_SUBSCRIBER: u8 = 1;
/// [`TopicStatV1::role`]: the service publishes the topic.
pub const ROLE_PUBLISHER: u8 = 2;

message! {
    /// Statistics of one topic port of a service over the last health interval. For a
    /// publisher only `count`, `rate_mhz` and `errors` are meaningful.
    #[repr(C)]
    #[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
    #[type_name("yonder::v1::TopicStat")]
    pub struct TopicStatV1 {
        /// Topic name without the bus prefix, NUL-padded UTF-8.
        pub topic: [u8; 32],
        /// Samples received (subscriber) or sent (publisher) since start.
        pub count: u64,
        /// Rate over the last interval, millihertz.
        pub rate_mhz: u64,
        /// Publish → receive latency p50 over the interval, ns.
        pub latency_p50_ns: u64,
        /// Latency p99, ns.
        pub latency_p99_ns: u64,
        /// Latency p99.9, ns.
        pub latency_p999_ns: u64,
        /// Latency maximum, ns.
        pub latency_max_ns: u64,
        /// Data age (receive − origin) p50, ns.
        pub age_p50_ns: u64,
        /// Data age p99, ns.
        pub age_p99_ns: u64,
        /// Data age maximum, ns.
        pub age_max_ns: u64,
        /// Samples lost (sum of sequence-number gaps) since start.
        pub lost: u64,
        /// Sequence gaps (events) since start.
        pub gaps: u64,
        /// Times the sender changed (publisher restart) since start.
        pub publisher_changes: u64,
        /// Port errors (failed receive or publish) since start.
        pub errors: u64,
        /// [`ROLE_NONE`], [`ROLE_SUBSCRIBER`] or [`ROLE_PUBLISHER`].
        pub role: u8,
        /// Always zero.
        pub _pad: [u8; 7],
    }
}

impl TopicStatV1 {
    /// Sets the topic name; returns `false` if it had to be cut to 32 bytes.
    pub fn set_topic(&mut self, topic: &str) -> bool {
        write_fixed_str(&mut self.topic, topic)
    }

    /// The topic name.
    pub fn topic(&self) -> &str {
        read_fixed_str(&self.topic)
    }
}

/// Loop slots in [`HealthV1`].
pub const HEALTH_MAX_LOOPS: usize = 2;
/// Topic slots in [`HealthV1`].
pub const HEALTH_MAX_TOPICS: usize = 8;

message! {
    /// `health/<service>`: liveness and statistics of one service, published at 1 Hz.
    #[repr(C)]
    #[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
    #[type_name("yonder::v1::Health")]
    pub struct HealthV1 {
        /// Common header; `origin_ns` = `publish_ns`.
        pub header: Header,
        /// Service name, NUL-padded UTF-8 ([`HealthV1::set_service`]).
        pub service: [u8; 32],
        /// Time since the service started, ns.
        pub uptime_ns: u64,
        /// Resident set size, KiB.
        pub rss_kb: u64,
        /// Errors counted by the service since start.
        pub errors: u64,
        /// Warnings counted by the service since start.
        pub warnings: u64,
        /// Service-specific counters (meaning documented by each service).
        pub counters: [u64; 4],
        /// Process id.
        pub pid: u32,
        /// Restarts of this service as counted by its launcher.
        pub restarts: u32,
        /// [`ServiceState`] as `u8`.
        pub state: u8,
        /// Valid entries in `loops`.
        pub loop_count: u8,
        /// Valid entries in `topics`.
        pub topic_count: u8,
        /// Always zero.
        pub _pad: [u8; 5],
        /// Periodic loops of the service.
        pub loops: [LoopStatV1; HEALTH_MAX_LOOPS],
        /// Topic ports of the service.
        pub topics: [TopicStatV1; HEALTH_MAX_TOPICS],
    }
}
has_header!(HealthV1, "yonder::v1::Health");

impl HealthV1 {
    /// Sets the service name; returns `false` if it had to be cut to 32 bytes.
    pub fn set_service(&mut self, name: &str) -> bool {
        write_fixed_str(&mut self.service, name)
    }

    /// The service name.
    pub fn service(&self) -> &str {
        read_fixed_str(&self.service)
    }

    /// The decoded state, or `None` for an unknown wire value.
    pub const fn state(&self) -> Option<ServiceState> {
        ServiceState::from_u8(self.state)
    }

    /// The valid loop entries.
    pub fn loops(&self) -> &[LoopStatV1] {
        &self.loops[..usize::from(self.loop_count).min(HEALTH_MAX_LOOPS)]
    }

    /// The valid topic entries.
    pub fn topics(&self) -> &[TopicStatV1] {
        &self.topics[..usize::from(self.topic_count).min(HEALTH_MAX_TOPICS)]
    }
}

/// Slots of [`LinkStateV2::dropped`]: one per drop reason of the link, by its code
/// (`link::DropReason`, whose names `yonder stats` shows).
pub const LINK_DROP_REASONS: usize = 22;
/// Operators [`LinkStateV2::peers`] can show.
pub const LINK_MAX_PEERS: usize = 4;

message! {
    /// One operator connected to the gateway, in [`LinkStateV2::peers`].
    #[repr(C)]
    #[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
    #[type_name("yonder::v2::LinkPeer")]
    pub struct LinkPeerV2 {
        /// Its name on the robot's allow list, NUL-padded UTF-8.
        pub name: [u8; 32],
        /// Its address: IPv6, or IPv4-mapped (`::ffff:a.b.c.d`).
        pub addr_ip: [u8; 16],
        /// Robot `CLOCK_MONOTONIC` ns since which its run has been connected.
        pub connected_since_ns: u64,
        /// Robot `CLOCK_MONOTONIC` ns of its last authentic datagram.
        pub last_rx_ns: u64,
        /// Authentic datagrams accepted from it.
        pub accepted: u64,
        /// The best clock-sync round trip with it, ns (0: none yet).
        pub rtt_ns: u64,
        /// The first 8 bytes of its public key's fingerprint.
        pub fingerprint: [u8; 8],
        /// Its address's port.
        pub addr_port: u16,
        /// 1 when it drives the robot, else 0.
        pub driving: u8,
        /// Always zero.
        pub _pad: [u8; 5],
    }
}

impl LinkPeerV2 {
    /// Sets the name; returns `false` if it had to be cut to 32 bytes.
    pub fn set_name(&mut self, name: &str) -> bool {
        write_fixed_str(&mut self.name, name)
    }

    /// The name.
    pub fn name(&self) -> &str {
        read_fixed_str(&self.name)
    }
}

message! {
    /// `link/state`: the gateway's view of the internet link. "local" is the operator PC,
    /// "remote" is the robot PC. The figures are those of the operator who drives (or the
    /// last who did); `peers` lists everyone connected.
    #[repr(C)]
    #[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
    #[type_name("yonder::v2::LinkState")]
    pub struct LinkStateV2 {
        /// Common header; `origin_ns` = when the estimate was last updated.
        pub header: Header,
        /// Round-trip time p50 over the recent window, ns.
        pub rtt_p50_ns: u64,
        /// Last round-trip time, ns.
        pub rtt_last_ns: u64,
        /// Operator clock − robot clock, ns.
        pub clock_offset_ns: i64,
        /// One-way delay estimate operator → robot, ns (can be negative if the offset is off).
        pub one_way_local_to_remote_ns: i64,
        /// One-way delay estimate robot → operator, ns.
        pub one_way_remote_to_local_ns: i64,
        /// Robot `CLOCK_MONOTONIC` ns of the last authentic datagram of the driver; 0 if none.
        pub last_rx_ns: u64,
        /// Datagrams that arrived out of order since start.
        pub reordered: u64,
        /// Dropped datagrams per reason (`link::DropReason` code) since start, every sender.
        pub dropped: [u64; LINK_DROP_REASONS],
        /// Datagrams the kernel dropped at the socket (its receive buffer was full).
        pub queue_full: u64,
        /// Handshakes completed since start (rekeys included).
        pub handshakes: u64,
        /// Cookie replies sent since start (the gateway was under load).
        pub cookie_replies: u64,
        /// The operators connected, `peer_count` of them.
        pub peers: [LinkPeerV2; LINK_MAX_PEERS],
        /// Loss over the recent window, parts per million.
        pub loss_ppm: u32,
        /// 1 when the driver's link is up, else 0.
        pub up: u8,
        /// Valid entries of `peers`.
        pub peer_count: u8,
        /// Always zero.
        pub _pad: [u8; 2],
    }
}
has_header!(LinkStateV2, "yonder::v2::LinkState");

#[cfg(test)]
mod layout_tests {
    use super::*;
    use crate::HasHeader;
    use core::mem::{align_of, offset_of, size_of};

    /// Pins size, alignment and every field offset, and checks that the fields tile the
    /// struct without gaps (so no implicit padding can hide between them).
    macro_rules! assert_layout {
        ($t:ty, size = $size:expr, align = $align:expr, { $($f:ident : $off:expr),* $(,)? }) => {{
            assert_eq!(size_of::<$t>(), $size, "size of {}", stringify!($t));
            assert_eq!(align_of::<$t>(), $align, "align of {}", stringify!($t));
            let v = <$t>::default();
            let mut end = 0usize;
            $(
                assert_eq!(offset_of!($t, $f), $off, "offset of {}.{}", stringify!($t), stringify!($f));
                assert_eq!(offset_of!($t, $f), end, "gap before {}.{}", stringify!($t), stringify!($f));
                end = offset_of!($t, $f) + core::mem::size_of_val(&v.$f);
            )*
            assert_eq!(end, $size, "gap at the end of {}", stringify!($t));
        }};
    }

    #[test]
    fn vision_pose_layout_is_pinned() {
        assert_layout!(VisionPoseV1, size = 72, align = 8, {
            header: 0, x_cm: 24, y_cm: 32, theta_rad: 40, frame: 48, capture_ns: 56,
            quality: 64, _pad: 65,
        });
    }

    #[test]
    fn robot_ranges_layout_is_pinned() {
        assert_layout!(RobotRangesV1, size = 72, align = 8, {
            header: 0, ranges_cm: 24, status: 64, _pad: 68,
        });
    }

    #[test]
    fn wheel_cmd_layout_is_pinned() {
        assert_layout!(WheelCmdV2, size = 136, align = 8, {
            header: 0, v_cm_s: 24, omega_rad_s: 32, left_cm_s: 40, right_cm_s: 48,
            pose_origin_ns: 56, tick: 64, pose_x_cm: 72, pose_y_cm: 80, pose_theta_rad: 88,
            forward_cap_cm_s: 96, epoch: 104, flags: 112, active_index: 116, started_first: 120,
            started_count: 124, resync_reason: 128, stop_ack: 132,
        });
    }

    #[test]
    fn operator_command_layout_is_pinned() {
        assert_layout!(OperatorCommandV2, size = 96, align = 8, {
            header: 0, operator_send_ns: 24, arrival_ns: 32, issue_ns: 40, v_cm_s: 48,
            omega_rad_s: 56, epoch: 64, session: 72, index: 76, flags: 80, stop_id: 84,
            after_stop: 88, kind: 92, _pad: 93,
        });
    }

    #[test]
    fn filter_command_layout_is_pinned() {
        assert_layout!(FilterCommandV2, size = 88, align = 8, {
            header: 0, emit_ns: 24, issue_ns: 32, v_cm_s: 40, omega_rad_s: 48, epoch: 56,
            index: 64, backlog: 68, stop_id: 72, after_stop: 76, catch_up: 80, kind: 81,
            _pad: 82,
        });
    }

    #[test]
    fn remote_feedback_layout_is_pinned() {
        assert_layout!(RemoteFeedbackV2, size = 120, align = 8, {
            header: 0, pose_ns: 24, x_cm: 32, y_cm: 40, theta_rad: 48, ranges_cm: 56,
            epoch: 96, index: 104, flags: 108, resync_reason: 112, stop_ack: 116,
        });
    }

    #[test]
    fn loop_stat_layout_is_pinned() {
        assert_layout!(LoopStatV1, size = 96, align = 8, {
            name: 0, ticks: 24, overruns: 32, lateness_p50_ns: 40, lateness_p99_ns: 48,
            lateness_p999_ns: 56, lateness_max_ns: 64, compute_p50_ns: 72, compute_p99_ns: 80,
            compute_max_ns: 88,
        });
    }

    #[test]
    fn topic_stat_layout_is_pinned() {
        assert_layout!(TopicStatV1, size = 144, align = 8, {
            topic: 0, count: 32, rate_mhz: 40, latency_p50_ns: 48, latency_p99_ns: 56,
            latency_p999_ns: 64, latency_max_ns: 72, age_p50_ns: 80, age_p99_ns: 88,
            age_max_ns: 96, lost: 104, gaps: 112, publisher_changes: 120, errors: 128,
            role: 136, _pad: 137,
        });
    }

    #[test]
    fn health_layout_is_pinned() {
        assert_layout!(HealthV1, size = 1480, align = 8, {
            header: 0, service: 24, uptime_ns: 56, rss_kb: 64, errors: 72, warnings: 80,
            counters: 88, pid: 120, restarts: 124, state: 128, loop_count: 129,
            topic_count: 130, _pad: 131, loops: 136, topics: 328,
        });
    }

    #[test]
    fn link_state_layout_is_pinned() {
        assert_layout!(LinkStateV2, size = 672, align = 8, {
            header: 0, rtt_p50_ns: 24, rtt_last_ns: 32, clock_offset_ns: 40,
            one_way_local_to_remote_ns: 48, one_way_remote_to_local_ns: 56, last_rx_ns: 64,
            reordered: 72, dropped: 80, queue_full: 256, handshakes: 264, cookie_replies: 272,
            peers: 280, loss_ppm: 664, up: 668, peer_count: 669, _pad: 670,
        });
    }

    #[test]
    fn link_peer_layout_is_pinned() {
        assert_layout!(LinkPeerV2, size = 96, align = 8, {
            name: 0, addr_ip: 32, connected_since_ns: 48, last_rx_ns: 56, accepted: 64,
            rtt_ns: 72, fingerprint: 80, addr_port: 88, driving: 90, _pad: 91,
        });
    }

    fn iceoryx_name<T: ZeroCopySend>() -> &'static str {
        // SAFETY: type_name only returns the string from the #[type_name] attribute; the
        // layout promise it carries is what the layout tests above pin.
        unsafe { <T as ZeroCopySend>::type_name() }
    }

    fn check_versioned<T: HasHeader>(rust_name_suffix: &str) -> &'static str {
        let name = iceoryx_name::<T>();
        assert_eq!(name, T::TYPE_NAME, "TYPE_NAME and #[type_name] differ");
        // The Rust name's version is the iceoryx2 name's: `FooV2` is `yonder::v2::Foo`.
        let rust = core::any::type_name::<T>();
        assert!(rust.ends_with(rust_name_suffix), "{rust}");
        let (base, version) = rust_name_suffix
            .rsplit_once('V')
            .unwrap_or_else(|| panic!("{rust} carries no version"));
        assert!(version.parse::<u32>().is_ok(), "{rust} carries no version");
        assert_eq!(name, format!("yonder::v{version}::{base}"), "{rust}");
        name
    }

    #[test]
    fn type_names_carry_the_version_and_are_distinct() {
        let names = [
            check_versioned::<VisionPoseV1>("VisionPoseV1"),
            check_versioned::<RobotRangesV1>("RobotRangesV1"),
            check_versioned::<WheelCmdV2>("WheelCmdV2"),
            check_versioned::<OperatorCommandV2>("OperatorCommandV2"),
            check_versioned::<FilterCommandV2>("FilterCommandV2"),
            check_versioned::<RemoteFeedbackV2>("RemoteFeedbackV2"),
            check_versioned::<HealthV1>("HealthV1"),
            check_versioned::<LinkStateV2>("LinkStateV2"),
        ];
        for (i, a) in names.iter().enumerate() {
            for b in &names[i + 1..] {
                assert_ne!(a, b);
            }
        }
        assert_eq!(iceoryx_name::<LoopStatV1>(), "yonder::v1::LoopStat");
        assert_eq!(iceoryx_name::<TopicStatV1>(), "yonder::v1::TopicStat");
        assert_eq!(iceoryx_name::<crate::Header>(), "yonder::v1::Header");
    }

    #[test]
    fn enums_round_trip_and_reject_zero() {
        for k in [CommandKind::Command, CommandKind::Stop, CommandKind::Resync] {
            assert_eq!(CommandKind::from_u8(k as u8), Some(k));
        }
        assert_eq!(CommandKind::from_u8(0), None);
        assert_eq!(OperatorCommandV2::default().kind(), None);
        for s in [
            ServiceState::Starting,
            ServiceState::Running,
            ServiceState::Degraded,
            ServiceState::Stopping,
        ] {
            assert_eq!(ServiceState::from_u8(s as u8), Some(s));
        }
        assert_eq!(ServiceState::from_u8(0), None);
        for (code, r) in (1..).zip(ResyncReason::ALL) {
            assert_eq!(r.code(), code, "{r:?}: the wire value is pinned");
            assert_eq!(ResyncReason::from_code(code), Some(r));
        }
        assert_eq!(ResyncReason::from_code(0), None);
        assert_eq!(ResyncReason::from_code(8), None);
    }

    #[test]
    fn resync_reason_is_read_only_with_the_resync_flag() {
        let w = WheelCmdV2 {
            resync_reason: ResyncReason::Blocked.code(),
            ..WheelCmdV2::default()
        };
        assert_eq!(w.resync(), None, "no flag, no resync");
        let w = WheelCmdV2 {
            flags: WheelCmdV2::RESYNC,
            ..w
        };
        assert_eq!(w.resync(), Some(ResyncReason::Blocked));
        let f = RemoteFeedbackV2 {
            flags: RemoteFeedbackV2::RESYNC,
            resync_reason: 99,
            ..RemoteFeedbackV2::default()
        };
        assert_eq!(f.resync(), None, "an unknown reason");
        let f = RemoteFeedbackV2 {
            resync_reason: ResyncReason::NewSession.code(),
            ..f
        };
        assert_eq!(f.resync(), Some(ResyncReason::NewSession));
    }

    #[test]
    fn health_names_and_counts_are_bounded() {
        let mut h = HealthV1::default();
        assert!(h.set_service("control"));
        assert_eq!(h.service(), "control");
        h.loop_count = 200;
        h.topic_count = 200;
        assert_eq!(h.loops().len(), HEALTH_MAX_LOOPS);
        assert_eq!(h.topics().len(), HEALTH_MAX_TOPICS);
        let mut t = TopicStatV1::default();
        assert!(!t.set_topic("a-topic-name-that-is-much-longer-than-32"));
        assert_eq!(t.topic().len(), 32);
        let mut l = LoopStatV1::default();
        assert!(l.set_name("control"));
        assert_eq!(l.name(), "control");
    }

    #[test]
    fn range_bits_are_distinct_from_stale() {
        let all = (0..RANGE_SENSORS).fold(0, |acc, i| acc | RobotRangesV1::invalid_bit(i));
        assert_eq!(all, 0b1_1111);
        assert_eq!(all & RobotRangesV1::STALE, 0);
    }
}
