//! iceoryx2 wiring: one [`Bus`] (an iceoryx2 node) per service process, typed publishers
//! ([`Pub`]) that stamp the common header, and subscribers ([`Sub`]) that drain boundedly,
//! keep the latest sample and record latency, data age and sequence gaps.
//!
//! Every iceoryx2 service name is `{prefix}/{topic}`, and every file iceoryx2 creates (in the
//! root path and in `/dev/shm`) starts with `{prefix}_`, so stacks with different prefixes
//! (tests, two robots on one PC) never see each other and their leftovers are recognisable.
//!
//! Start-up calls ([`Bus::open`], [`Bus::publisher`], [`Bus::subscriber`]) allocate and may
//! fail with a message naming the topic; per-tick calls ([`Pub::publish`], [`Sub::latest`],
//! [`Sub::drain`]) never block, and only `publish` allocates: one 48-byte block inside
//! iceoryx2 0.10's loan, freed again at send.
//!
//! This module must never spawn threads or sleep: the service owns its loop.

use crate::clock::monotonic_ns;
use crate::health::{PortStats, WindowedHistogram, rate_mhz};
use iceoryx2::identifiers::UniquePublisherId;
use iceoryx2::node::{NodeCreationFailure, NodeListFailure, NodeView};
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::{ConnectionFailure, UpdateConnections};
use iceoryx2::port::{LoanError, SendError};
use iceoryx2::prelude::*;
use iceoryx2::service::builder::publish_subscribe::{
    PublishSubscribeOpenError, PublishSubscribeOpenOrCreateError,
};
use iceoryx2::service::port_factory::publish_subscribe::PortFactory;
use ipc_types::{
    HasHeader, Header, Qos, ROLE_PUBLISHER, ROLE_SUBSCRIBER, TopicSpec, TopicStatV1, stamp_i64,
    stamp_u64,
};
use std::path::{Path as StdPath, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

/// Longest bus prefix: it is part of every file name iceoryx2 creates.
pub const MAX_PREFIX_LEN: usize = 32;

/// How long [`Bus::open`] waits for another process that is already cleaning up the same
/// dead node.
const DEAD_NODE_CLEANUP_TIMEOUT: Duration = Duration::from_millis(500);

/// Where a stack's iceoryx2 resources live and how its names are prefixed. Every process of
/// one stack must use the same value.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BusConfig {
    /// iceoryx2 root path for node and service files (absolute). Shared memory itself is
    /// always in `/dev/shm`.
    pub root_path: PathBuf,
    /// Prefix of every service name (`{prefix}/{topic}`) and file (`{prefix}_…`): 1 to 32
    /// ASCII letters, digits, `_` or `-`.
    pub prefix: String,
}

impl Default for BusConfig {
    fn default() -> Self {
        Self {
            root_path: PathBuf::from("/tmp/yonder/iceoryx2"),
            prefix: "yonder".to_owned(),
        }
    }
}

impl BusConfig {
    /// A configuration no other process uses: root path
    /// `/tmp/yonder-{tag}-{pid}-{n}-{ns}` and prefix `{tag}{pid}x{n}`. For tests and
    /// benchmarks; remove the root path afterwards.
    pub fn isolated(tag: &str) -> Self {
        static COUNTER: AtomicU64 = AtomicU64::new(0);
        let n = COUNTER.fetch_add(1, Ordering::Relaxed);
        let pid = std::process::id();
        Self {
            root_path: PathBuf::from(format!("/tmp/yonder-{tag}-{pid}-{n}-{}", monotonic_ns())),
            prefix: format!("{tag}{pid}x{n}"),
        }
    }

    /// Checks the prefix and the root path.
    pub fn validate(&self) -> Result<(), BusError> {
        let bad = |field: &'static str, value: String, rule: &'static str| {
            Err(BusError::InvalidConfig { field, value, rule })
        };
        let p = &self.prefix;
        if p.is_empty()
            || p.len() > MAX_PREFIX_LEN
            || !p
                .bytes()
                .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-')
        {
            return bad(
                "prefix",
                p.clone(),
                "must be 1 to 32 ASCII letters, digits, '_' or '-'",
            );
        }
        if !self.root_path.is_absolute() || self.root_path.to_str().is_none() {
            return bad(
                "root-path",
                self.root_path.display().to_string(),
                "must be an absolute UTF-8 path",
            );
        }
        Ok(())
    }

    /// The iceoryx2 service name of `topic`.
    pub fn service_name(&self, topic: &str) -> String {
        format!("{}/{topic}", self.prefix)
    }

    /// The prefix iceoryx2 puts in front of every file it creates.
    pub fn file_prefix(&self) -> String {
        format!("{}_", self.prefix)
    }

    /// The iceoryx2 configuration for this bus: own root path and file prefix, and dead-node
    /// clean-up done explicitly by [`Bus::open`] (so it can count).
    pub fn iceoryx_config(&self) -> Result<Config, BusError> {
        self.validate()?;
        let mut c = Config::default();
        let root = self.root_path.to_str().unwrap_or_default();
        let path = Path::new(root.as_bytes()).map_err(|_| BusError::InvalidConfig {
            field: "root-path",
            value: root.to_owned(),
            rule: "iceoryx2 rejects it as a path",
        })?;
        c.global.set_root_path(&path);
        c.global.prefix =
            FileName::new(self.file_prefix().as_bytes()).map_err(|_| BusError::InvalidConfig {
                field: "prefix",
                value: self.prefix.clone(),
                rule: "iceoryx2 rejects it as a file name",
            })?;
        c.global.node.cleanup_dead_nodes_on_creation = false;
        Ok(c)
    }
}

/// What [`BusConfig::remove_domain_with`] does with the root path once the domain's files and
/// iceoryx2's own directories are gone.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RootPath {
    /// Remove it if it is then empty: it was made for this domain (an isolated test bus, or a
    /// root path the launcher created).
    RemoveIfEmpty,
    /// Leave it: it existed before the stack used it.
    Keep,
}

impl BusConfig {
    /// [`BusConfig::remove_domain_with`] removing the root path too when it is left empty.
    pub fn remove_domain(&self) -> Result<DomainRemoval, BusError> {
        self.remove_domain_with(RootPath::RemoveIfEmpty)
    }

    /// Removes what a bus domain keeps after every process has left it, and refuses while a
    /// process is still on it. iceoryx2 removes a node's files when the node is dropped, but
    /// keeps one 16-byte shared-memory segment per domain (`/dev/shm/{prefix}_…global_mgmt`,
    /// its node-id counter) by design, and leaves its empty directories (`nodes/…`,
    /// `services/` under the root path). Stale resources of crashed (dead) nodes are removed
    /// too. Only iceoryx2's own directories are removed, and only when empty: whatever else is
    /// under the root path (a user's empty directory, another stack's files, histogram logs)
    /// stays. For launchers and tests, after the whole stack has stopped; never while a
    /// service may still start.
    pub fn remove_domain_with(&self, root: RootPath) -> Result<DomainRemoval, BusError> {
        let iceoryx = self.iceoryx_config()?;
        let mut out = DomainRemoval::default();
        if self.root_path.exists() {
            let mut alive = 0usize;
            let mut dead = Vec::new();
            Node::<ipc::Service>::list(&iceoryx, |state| {
                match state {
                    NodeState::Alive(_) => alive += 1,
                    NodeState::Dead(view) => dead.push(view),
                    NodeState::Inaccessible(_) | NodeState::Undefined(_) => {}
                }
                CallbackProgression::Continue
            })
            .map_err(|source| BusError::NodeList {
                service: String::new(),
                root: self.root_path.display().to_string(),
                source,
            })?;
            if alive > 0 {
                return Err(BusError::DomainInUse {
                    prefix: self.prefix.clone(),
                    root: self.root_path.display().to_string(),
                    alive,
                });
            }
            for view in dead {
                if view.try_remove_stale_resources().is_ok() {
                    out.dead_nodes_cleaned += 1;
                }
            }
        }
        // SAFETY: iceoryx2 requires that no process uses the domain; no node is alive on it
        // (checked above), and the caller promises that none is starting.
        out.segment_removed =
            unsafe { iceoryx2::testing::remove_global_mgmt_segment::<ipc::Service>(&iceoryx) }
                .unwrap_or(false);
        for own in [
            &iceoryx.global.node.directory,
            &iceoryx.global.service.directory,
        ] {
            let dir = self.root_path.join(own.to_string());
            out.dirs_removed += remove_empty_dirs(&dir);
        }
        if root == RootPath::RemoveIfEmpty && std::fs::remove_dir(&self.root_path).is_ok() {
            out.dirs_removed += 1;
        }
        Ok(out)
    }

    /// Live nodes on this bus, found without creating anything (no node, no directory, no
    /// shared memory): `(node name, pid)` of each. An absent root path has none.
    pub fn live_nodes(&self) -> Result<Vec<(String, u32)>, BusError> {
        let iceoryx = self.iceoryx_config()?;
        let mut nodes = Vec::new();
        if !self
            .root_path
            .join(iceoryx.global.node.directory.to_string())
            .is_dir()
        {
            return Ok(nodes);
        }
        Node::<ipc::Service>::list(&iceoryx, |state| {
            if let NodeState::Alive(view) = &state {
                let (name, pid) = view.details().as_ref().map_or((String::new(), 0), |d| {
                    (
                        d.name().as_str().to_owned(),
                        u32::try_from(d.process_id().value()).unwrap_or(0),
                    )
                });
                nodes.push((name, pid));
            }
            CallbackProgression::Continue
        })
        .map_err(|source| BusError::NodeList {
            service: String::new(),
            root: self.root_path.display().to_string(),
            source,
        })?;
        Ok(nodes)
    }
}

/// What [`BusConfig::remove_domain`] removed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct DomainRemoval {
    /// Dead nodes whose stale resources were removed.
    pub dead_nodes_cleaned: u64,
    /// The domain's node-id segment existed and was removed.
    pub segment_removed: bool,
    /// Empty directories removed (iceoryx2's own, and the root path when asked).
    pub dirs_removed: usize,
}

/// Removes `dir` and its subdirectories bottom-up where they are empty; never removes a
/// file. Returns how many directories were removed.
fn remove_empty_dirs(dir: &StdPath) -> usize {
    let mut removed = 0;
    if let Ok(entries) = std::fs::read_dir(dir) {
        for e in entries.flatten() {
            if e.file_type().map(|t| t.is_dir()).unwrap_or(false) {
                removed += remove_empty_dirs(&e.path());
            }
        }
    }
    if std::fs::remove_dir(dir).is_ok() {
        removed += 1;
    }
    removed
}

/// Failures of [`Bus::open`] and of [`BusConfig`] checks.
#[derive(Debug, thiserror::Error)]
pub enum BusError {
    /// A [`BusConfig`] field is invalid.
    #[error("bus {field} = {value:?}: {rule}")]
    InvalidConfig {
        /// Field name (kebab-case).
        field: &'static str,
        /// The value.
        value: String,
        /// What it must satisfy.
        rule: &'static str,
    },
    /// The service name is not a valid iceoryx2 node name.
    #[error("service name {service:?}: not a valid iceoryx2 node name (1 to 128 characters)")]
    InvalidServiceName {
        /// The name.
        service: String,
    },
    /// iceoryx2 could not create the node.
    #[error("service {service}: creating the iceoryx2 node under {root} failed: {source}")]
    NodeCreate {
        /// Service name.
        service: String,
        /// Root path.
        root: String,
        /// iceoryx2's error.
        source: NodeCreationFailure,
    },
    /// Listing the existing nodes failed.
    #[error("service {service}: listing iceoryx2 nodes under {root} failed: {source}")]
    NodeList {
        /// Service name.
        service: String,
        /// Root path.
        root: String,
        /// iceoryx2's error.
        source: NodeListFailure,
    },
    /// Another live process already runs this service on this bus.
    #[error(
        "service {service} is already running (pid {pid}) on bus {prefix} at {root}: stop it \
         first, or use another bus prefix"
    )]
    AlreadyRunning {
        /// Service name.
        service: String,
        /// Process id of the running instance (0 if unknown).
        pid: u32,
        /// Bus prefix.
        prefix: String,
        /// Root path.
        root: String,
    },
    /// [`BusConfig::remove_domain`] found live nodes on the bus.
    #[error("bus {prefix} at {root} is still in use by {alive} live node(s): stop them first")]
    DomainInUse {
        /// Bus prefix.
        prefix: String,
        /// Root path.
        root: String,
        /// Live nodes found.
        alive: usize,
    },
}

/// Failures of [`Bus::publisher`] and [`Bus::subscriber`].
#[derive(Debug, thiserror::Error)]
pub enum PortError {
    /// `{prefix}/{topic}` is not a valid iceoryx2 service name.
    #[error("topic {topic}: {service_name:?} is not a valid iceoryx2 service name")]
    InvalidTopic {
        /// Topic.
        topic: String,
        /// Full service name.
        service_name: String,
    },
    /// The topic exists with another payload type (usually another message version).
    #[error(
        "topic {topic}: carries {existing} ({existing_size} bytes) but this process was built \
         for {requested} ({requested_size} bytes): run the same message version in every \
         process of the stack"
    )]
    IncompatibleType {
        /// Topic.
        topic: String,
        /// Type name the service was created with ("unknown" if it could not be read).
        existing: String,
        /// Its size, bytes (0 if unknown).
        existing_size: usize,
        /// Type name this process asked for.
        requested: &'static str,
        /// Its size, bytes.
        requested_size: usize,
    },
    /// The topic exists with smaller limits or another overflow behaviour than requested.
    #[error(
        "topic {topic}: the existing service does not offer the requested QoS {qos:?}: \
         {source}: run the same build in every process of the stack"
    )]
    IncompatibleQos {
        /// Topic.
        topic: String,
        /// Requested QoS.
        qos: Qos,
        /// iceoryx2's reason.
        source: PublishSubscribeOpenError,
    },
    /// Opening or creating the service failed for another reason.
    #[error("topic {topic}: opening or creating the iceoryx2 service failed: {source}")]
    Service {
        /// Topic.
        topic: String,
        /// iceoryx2's error.
        source: PublishSubscribeOpenOrCreateError,
    },
    /// Creating the publisher failed (e.g. the topic already has its maximum of publishers).
    #[error("topic {topic}: creating a publisher failed: {source} (max publishers {max})")]
    CreatePublisher {
        /// Topic.
        topic: String,
        /// Configured maximum.
        max: usize,
        /// iceoryx2's error.
        source: iceoryx2::port::publisher::PublisherCreateError,
    },
    /// Creating the subscriber failed (e.g. the topic already has its maximum of subscribers).
    #[error("topic {topic}: creating a subscriber failed: {source} (max subscribers {max})")]
    CreateSubscriber {
        /// Topic.
        topic: String,
        /// Configured maximum.
        max: usize,
        /// iceoryx2's error.
        source: iceoryx2::port::subscriber::SubscriberCreateError,
    },
}

/// Failures of [`Pub::publish`]; `Copy`, because it happens inside the loop.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum PublishError {
    /// No shared-memory sample could be loaned.
    #[error("loaning a sample failed: {0}")]
    Loan(LoanError),
    /// The sample could not be delivered.
    #[error("sending failed: {0}")]
    Send(SendError),
    /// Updating the connections to new subscribers failed.
    #[error("updating connections failed: {0:?}")]
    Connections(ConnectionFailure),
}

/// Dead-node clean-up done by [`Bus::open`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct OpenReport {
    /// Dead nodes whose stale resources were removed.
    pub dead_nodes_cleaned: u64,
    /// Dead nodes that could not be cleaned up (permissions, or another cleaner too slow).
    pub dead_nodes_failed: u64,
}

/// One service's connection to the bus: an iceoryx2 node named after the service.
/// Dropping it (after its ports) removes every resource it created.
#[derive(Debug)]
pub struct Bus {
    node: Node<ipc::Service>,
    config: BusConfig,
    iceoryx: Config,
    service: String,
    report: OpenReport,
}

impl Bus {
    /// Opens the bus for `service`: creates its node, cleans up nodes of dead processes
    /// (logged when there were any), and refuses to run when a live process already runs
    /// `service` on this bus.
    ///
    /// Two instances started at the same instant may both refuse (each sees the other);
    /// they can never both run.
    pub fn open(service: &str, cfg: &BusConfig) -> Result<Self, BusError> {
        let iceoryx = cfg.iceoryx_config()?;
        let root = cfg.root_path.display().to_string();
        let name = NodeName::new(service).map_err(|_| BusError::InvalidServiceName {
            service: service.to_owned(),
        })?;
        let node = NodeBuilder::new()
            .config(&iceoryx)
            .name(&name)
            .create::<ipc::Service>()
            .map_err(|source| BusError::NodeCreate {
                service: service.to_owned(),
                root: root.clone(),
                source,
            })?;

        let cleanup = node.blocking_cleanup_dead_nodes(DEAD_NODE_CLEANUP_TIMEOUT);
        let report = OpenReport {
            dead_nodes_cleaned: cleanup.cleanups,
            dead_nodes_failed: cleanup.failed_cleanups,
        };
        if report != OpenReport::default() {
            tracing::info!(
                "bus {}: cleaned up {} dead node(s), {} could not be cleaned",
                cfg.prefix,
                report.dead_nodes_cleaned,
                report.dead_nodes_failed
            );
        }

        // Checked after creating our own node, so that of two simultaneous starts at least
        // one sees the other.
        let own_id = *node.id();
        let mut other_pid = None;
        Node::<ipc::Service>::list(&iceoryx, |state| {
            if let NodeState::Alive(view) = &state
                && *view.id() != own_id
                && let Some(details) = view.details()
                && details.name().as_str() == service
            {
                other_pid = Some(details.process_id().value());
                return CallbackProgression::Stop;
            }
            CallbackProgression::Continue
        })
        .map_err(|source| BusError::NodeList {
            service: service.to_owned(),
            root: root.clone(),
            source,
        })?;
        if let Some(pid) = other_pid {
            return Err(BusError::AlreadyRunning {
                service: service.to_owned(),
                pid: u32::try_from(pid).unwrap_or(0),
                prefix: cfg.prefix.clone(),
                root,
            });
        }

        Ok(Self {
            node,
            config: cfg.clone(),
            iceoryx,
            service: service.to_owned(),
            report,
        })
    }

    /// The service (node) name.
    pub fn service(&self) -> &str {
        &self.service
    }

    /// The bus configuration.
    pub fn config(&self) -> &BusConfig {
        &self.config
    }

    /// The iceoryx2 configuration derived from [`Bus::config`].
    pub fn iceoryx_config(&self) -> &Config {
        &self.iceoryx
    }

    /// What [`Bus::open`] cleaned up.
    pub fn open_report(&self) -> OpenReport {
        self.report
    }

    /// The iceoryx2 node, for events, WaitSets or discovery beyond this module.
    pub fn node(&self) -> &Node<ipc::Service> {
        &self.node
    }

    /// A publisher of `T` on `topic` with `qos`.
    pub fn publisher<T: HasHeader>(&self, topic: &str, qos: Qos) -> Result<Pub<T>, PortError> {
        let factory = self.open_service::<T>(topic, qos)?;
        let port = factory
            .publisher_builder()
            .max_loaned_samples(2)
            .create()
            .map_err(|source| PortError::CreatePublisher {
                topic: topic.to_owned(),
                max: qos.max_publishers,
                source,
            })?;
        Ok(Pub {
            topic: topic.to_owned(),
            port,
            _factory: factory,
            seq: 0,
            sent: 0,
            errors: 0,
            window_start_ns: monotonic_ns(),
            window_start_sent: 0,
        })
    }

    /// A subscriber of `T` on `topic` with `qos`. Its histograms are allocated here.
    pub fn subscriber<T: HasHeader>(&self, topic: &str, qos: Qos) -> Result<Sub<T>, PortError> {
        let factory = self.open_service::<T>(topic, qos)?;
        let port = factory
            .subscriber_builder()
            .buffer_size(qos.buffer)
            .create()
            .map_err(|source| PortError::CreateSubscriber {
                topic: topic.to_owned(),
                max: qos.max_subscribers,
                source,
            })?;
        Ok(Sub {
            topic: topic.to_owned(),
            port,
            _factory: factory,
            max_drain: qos.buffer.max(1),
            received: 0,
            lost: 0,
            gaps: 0,
            publisher_changes: 0,
            errors: 0,
            last: None,
            latency: WindowedHistogram::new(),
            age: WindowedHistogram::new(),
            window_start_ns: monotonic_ns(),
            window_start_received: 0,
        })
    }

    /// [`Bus::publisher`] for a [`TopicSpec`], which ties the type to the topic.
    pub fn publisher_on<T: HasHeader>(&self, spec: TopicSpec<T>) -> Result<Pub<T>, PortError> {
        self.publisher(spec.name, spec.qos)
    }

    /// [`Bus::subscriber`] for a [`TopicSpec`], which ties the type to the topic.
    pub fn subscriber_on<T: HasHeader>(&self, spec: TopicSpec<T>) -> Result<Sub<T>, PortError> {
        self.subscriber(spec.name, spec.qos)
    }

    fn open_service<T: HasHeader>(
        &self,
        topic: &str,
        qos: Qos,
    ) -> Result<PortFactory<ipc::Service, T, ()>, PortError> {
        let full = self.config.service_name(topic);
        let name = ServiceName::new(&full).map_err(|_| PortError::InvalidTopic {
            topic: topic.to_owned(),
            service_name: full.clone(),
        })?;
        self.node
            .service_builder(&name)
            .publish_subscribe::<T>()
            .enable_safe_overflow(true)
            .subscriber_max_buffer_size(qos.buffer)
            .history_size(qos.history)
            .max_publishers(qos.max_publishers)
            .max_subscribers(qos.max_subscribers)
            .open_or_create()
            .map_err(|source| self.explain_open_error::<T>(topic, &name, qos, source))
    }

    fn explain_open_error<T: HasHeader>(
        &self,
        topic: &str,
        name: &ServiceName,
        qos: Qos,
        source: PublishSubscribeOpenOrCreateError,
    ) -> PortError {
        use PublishSubscribeOpenError as E;
        let topic = topic.to_owned();
        match source {
            PublishSubscribeOpenOrCreateError::PublishSubscribeOpenError(E::IncompatibleTypes) => {
                let (existing, existing_size) = self
                    .existing_payload(name)
                    .unwrap_or_else(|| ("unknown".to_owned(), 0));
                PortError::IncompatibleType {
                    topic,
                    existing,
                    existing_size,
                    requested: T::TYPE_NAME,
                    requested_size: core::mem::size_of::<T>(),
                }
            }
            PublishSubscribeOpenOrCreateError::PublishSubscribeOpenError(
                e @ (E::DoesNotSupportRequestedMinBufferSize
                | E::DoesNotSupportRequestedMinHistorySize
                | E::DoesNotSupportRequestedAmountOfPublishers
                | E::DoesNotSupportRequestedAmountOfSubscribers
                | E::IncompatibleOverflowBehavior),
            ) => PortError::IncompatibleQos {
                topic,
                qos,
                source: e,
            },
            source => PortError::Service { topic, source },
        }
    }

    /// The payload type name and size the existing service was created with.
    fn existing_payload(&self, name: &ServiceName) -> Option<(String, usize)> {
        let details = <ipc::Service as iceoryx2::service::Service>::details(
            name,
            &self.iceoryx,
            MessagingPattern::PublishSubscribe,
        )
        .ok()??;
        let payload = &details
            .static_details
            .publish_subscribe()
            .message_type_details()
            .payload;
        Some((payload.type_name().to_string(), payload.size()))
    }
}

/// A typed publisher that stamps the common header. Not `Send`: it stays on the thread that
/// created it (iceoryx2 `ipc::Service` ports).
#[derive(Debug)]
pub struct Pub<T: HasHeader> {
    topic: String,
    port: Publisher<ipc::Service, T, ()>,
    _factory: PortFactory<ipc::Service, T, ()>,
    seq: u64,
    sent: u64,
    errors: u64,
    window_start_ns: i64,
    window_start_sent: u64,
}

impl<T: HasHeader> Pub<T> {
    /// Publishes `msg` (its header is overwritten) with data origin `origin_ns`: sets
    /// `seq`, `publish_ns` = now and `origin_ns`, writes it into a loaned shared-memory sample
    /// and sends it. Returns the sequence number used. Our code does not allocate; iceoryx2
    /// 0.10's loan boxes one 48-byte `Rc` per sample, freed at send (`tests/no_alloc.rs`).
    ///
    /// A failed send still consumes its sequence number, so subscribers count it as lost.
    pub fn publish(&mut self, mut msg: T, origin_ns: i64) -> Result<u64, PublishError> {
        let sample = self.port.loan_uninit().map_err(|e| {
            self.errors += 1;
            PublishError::Loan(e)
        })?;
        let seq = self.seq;
        self.seq += 1;
        *msg.header_mut() = Header {
            seq,
            publish_ns: stamp_u64(monotonic_ns()),
            origin_ns: stamp_u64(origin_ns),
        };
        match sample.write_payload(msg).send() {
            Ok(_) => {
                self.sent += 1;
                Ok(seq)
            }
            Err(e) => {
                self.errors += 1;
                Err(PublishError::Send(e))
            }
        }
    }

    /// Connects subscribers that appeared since the last send and delivers their history.
    /// Publishing does this implicitly; call it every loop iteration on topics that publish
    /// rarely, so a restarted subscriber gets the last value at once.
    pub fn update_connections(&self) -> Result<(), PublishError> {
        self.port
            .update_connections()
            .map_err(PublishError::Connections)
    }

    /// Topic name (without prefix).
    pub fn topic(&self) -> &str {
        &self.topic
    }

    /// Subscribers of the topic now, in every process (for tools that wait for an observer).
    pub fn subscriber_count(&self) -> usize {
        iceoryx2::service::port_factory::PortFactory::dynamic_config(&self._factory)
            .number_of_subscribers()
    }

    /// Samples sent since creation.
    pub fn sent(&self) -> u64 {
        self.sent
    }

    /// Failed publishes since creation.
    pub fn errors(&self) -> u64 {
        self.errors
    }
}

impl<T: HasHeader> PortStats for Pub<T> {
    fn topic(&self) -> &str {
        &self.topic
    }

    fn snapshot(&mut self, now_ns: i64) -> TopicStatV1 {
        let mut s = TopicStatV1 {
            count: self.sent,
            rate_mhz: rate_mhz(
                self.sent - self.window_start_sent,
                now_ns - self.window_start_ns,
            ),
            errors: self.errors,
            role: ROLE_PUBLISHER,
            ..TopicStatV1::default()
        };
        s.set_topic(&self.topic);
        self.window_start_ns = now_ns;
        self.window_start_sent = self.sent;
        s
    }

    fn for_each_histogram(&mut self, _f: &mut dyn FnMut(&str, &hdrhistogram::Histogram<u64>)) {}
}

/// A typed subscriber that keeps statistics of everything it receives. Not `Send`.
#[derive(Debug)]
pub struct Sub<T: HasHeader> {
    topic: String,
    port: Subscriber<ipc::Service, T, ()>,
    _factory: PortFactory<ipc::Service, T, ()>,
    max_drain: usize,
    received: u64,
    lost: u64,
    gaps: u64,
    publisher_changes: u64,
    errors: u64,
    last: Option<(UniquePublisherId, u64)>,
    latency: WindowedHistogram,
    age: WindowedHistogram,
    window_start_ns: i64,
    window_start_received: u64,
}

impl<T: HasHeader> Sub<T> {
    /// Receives what has arrived (at most one buffer's worth, so a fast publisher cannot
    /// hold the loop) and returns the newest sample, or `None` if nothing new arrived.
    /// `now_ns` is the receive time used for latency and age. Does not allocate.
    pub fn latest(&mut self, now_ns: i64) -> Option<T> {
        let mut newest = None;
        self.drain(now_ns, |m| newest = Some(*m));
        newest
    }

    /// Calls `f` for every sample that has arrived, oldest first (at most one buffer's
    /// worth); returns how many. For topics where every sample counts (commands).
    pub fn drain(&mut self, now_ns: i64, mut f: impl FnMut(&T)) -> usize {
        let mut n = 0;
        while n < self.max_drain {
            match self.port.receive() {
                Ok(Some(sample)) => {
                    n += 1;
                    let msg = sample.payload();
                    self.account(sample.origin(), msg.header(), now_ns);
                    f(msg);
                }
                Ok(None) => break,
                Err(_) => {
                    self.errors += 1;
                    break;
                }
            }
        }
        n
    }

    fn account(&mut self, origin: UniquePublisherId, h: &Header, now_ns: i64) {
        self.received += 1;
        self.latency
            .record(now_ns.saturating_sub(stamp_i64(h.publish_ns)));
        self.age
            .record(now_ns.saturating_sub(stamp_i64(h.origin_ns)));
        match self.last {
            Some((id, last_seq)) if id == origin => {
                if h.seq > last_seq + 1 {
                    self.lost += h.seq - last_seq - 1;
                    self.gaps += 1;
                } else if h.seq <= last_seq {
                    // Same port id, older sequence: cannot happen with one iceoryx2 publisher;
                    // count it so it is seen.
                    self.errors += 1;
                }
            }
            Some(_) => self.publisher_changes += 1,
            None => {}
        }
        self.last = Some((origin, h.seq));
    }

    /// Topic name (without prefix).
    pub fn topic(&self) -> &str {
        &self.topic
    }

    /// Samples received since creation.
    pub fn received(&self) -> u64 {
        self.received
    }

    /// Samples lost (sum of sequence gaps) since creation.
    pub fn lost(&self) -> u64 {
        self.lost
    }

    /// Sequence gaps (events) since creation.
    pub fn gaps(&self) -> u64 {
        self.gaps
    }

    /// Times the publisher changed (restart) since creation.
    pub fn publisher_changes(&self) -> u64 {
        self.publisher_changes
    }

    /// Receive errors since creation.
    pub fn errors(&self) -> u64 {
        self.errors
    }

    /// Publish → receive latency, ns: the current interval and the total before it.
    pub fn latency(&self) -> &WindowedHistogram {
        &self.latency
    }

    /// Data age at receive, ns.
    pub fn age(&self) -> &WindowedHistogram {
        &self.age
    }
}

impl<T: HasHeader> PortStats for Sub<T> {
    fn topic(&self) -> &str {
        &self.topic
    }

    fn snapshot(&mut self, now_ns: i64) -> TopicStatV1 {
        let lat = self.latency.window();
        let age = self.age.window();
        let mut s = TopicStatV1 {
            count: self.received,
            rate_mhz: rate_mhz(
                self.received - self.window_start_received,
                now_ns - self.window_start_ns,
            ),
            latency_p50_ns: lat.value_at_quantile(0.5),
            latency_p99_ns: lat.value_at_quantile(0.99),
            latency_p999_ns: lat.value_at_quantile(0.999),
            latency_max_ns: lat.max(),
            age_p50_ns: age.value_at_quantile(0.5),
            age_p99_ns: age.value_at_quantile(0.99),
            age_max_ns: age.max(),
            lost: self.lost,
            gaps: self.gaps,
            publisher_changes: self.publisher_changes,
            errors: self.errors,
            role: ROLE_SUBSCRIBER,
            ..TopicStatV1::default()
        };
        s.set_topic(&self.topic);
        self.latency.end_window();
        self.age.end_window();
        self.window_start_ns = now_ns;
        self.window_start_received = self.received;
        s
    }

    fn for_each_histogram(&mut self, f: &mut dyn FnMut(&str, &hdrhistogram::Histogram<u64>)) {
        self.latency.end_window();
        self.age.end_window();
        f("latency", self.latency.total());
        f("age", self.age.total());
    }
}

/// Whether `root` holds any regular file (iceoryx2 leaves only empty directories after a
/// clean shutdown). For tests and `yonder` diagnostics.
pub fn files_under(root: &StdPath) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(dir) = stack.pop() {
        let Ok(entries) = std::fs::read_dir(&dir) else {
            continue;
        };
        for e in entries.flatten() {
            let p = e.path();
            match e.file_type() {
                Ok(t) if t.is_dir() => stack.push(p),
                Ok(_) => out.push(p),
                Err(_) => {}
            }
        }
    }
    out
}

/// Entries in `/dev/shm` whose name starts with `file_prefix` (see [`BusConfig::file_prefix`]).
pub fn shm_entries(file_prefix: &str) -> Vec<PathBuf> {
    std::fs::read_dir("/dev/shm")
        .map(|d| {
            d.flatten()
                .filter(|e| e.file_name().to_string_lossy().starts_with(file_prefix))
                .map(|e| e.path())
                .collect()
        })
        .unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;
    use ipc_types::*;

    /// Same layout as VisionPoseV1 but a newer version name: what a half-upgraded stack runs.
    #[repr(C)]
    #[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
    #[type_name("yonder::v2::VisionPose")]
    struct VisionPoseV2 {
        header: Header,
        x_cm: f64,
        y_cm: f64,
        theta_rad: f64,
        frame: u64,
        capture_ns: u64,
        quality: u8,
        _pad: [u8; 7],
    }

    impl HasHeader for VisionPoseV2 {
        const TYPE_NAME: &'static str = "yonder::v2::VisionPose";
        fn header(&self) -> &Header {
            &self.header
        }
        fn header_mut(&mut self) -> &mut Header {
            &mut self.header
        }
    }

    struct TestBus {
        cfg: BusConfig,
    }

    impl TestBus {
        fn new() -> Self {
            Self {
                cfg: BusConfig::isolated("bt"),
            }
        }
    }

    impl Drop for TestBus {
        fn drop(&mut self) {
            let _ = self.cfg.remove_domain();
        }
    }

    fn pose(frame: u64) -> VisionPoseV1 {
        VisionPoseV1 {
            x_cm: frame as f64,
            frame,
            quality: 90,
            ..VisionPoseV1::default()
        }
    }

    #[test]
    fn config_rejects_bad_prefix_and_relative_root() {
        let mut c = BusConfig::isolated("cfg");
        c.prefix = "has/slash".into();
        let e = c.validate().unwrap_err().to_string();
        assert!(e.starts_with("bus prefix = \"has/slash\": must be"), "{e}");
        c.prefix = "x".repeat(33);
        assert!(c.validate().is_err());
        c.prefix = "ok_-1".into();
        c.root_path = "relative/path".into();
        let e = c.validate().unwrap_err().to_string();
        assert!(e.starts_with("bus root-path = \"relative/path\""), "{e}");
    }

    #[test]
    fn publish_then_latest_returns_newest_with_stamped_header() {
        let t = TestBus::new();
        let bus = Bus::open("pubsub", &t.cfg).unwrap();
        let mut p = bus.publisher_on(VISION_POSE_TOPIC).unwrap();
        let mut s = bus.subscriber_on(VISION_POSE_TOPIC).unwrap();
        assert_eq!(s.latest(monotonic_ns()), None);
        let origin = monotonic_ns() - 1_000_000;
        for k in 0..3 {
            assert_eq!(p.publish(pose(k), origin).unwrap(), k);
        }
        let got = s.latest(monotonic_ns()).unwrap();
        assert_eq!(got.frame, 2);
        assert_eq!(got.header.seq, 2);
        assert_eq!(got.header.origin_ns, stamp_u64(origin));
        assert!(got.header.publish_ns > got.header.origin_ns);
        assert_eq!(s.received(), 3);
        assert_eq!((s.lost(), s.gaps()), (0, 0));
        assert_eq!(s.latency().window().len(), 3);
        // Age includes the 1 ms between origin and publish.
        assert!(s.age().window().min() >= 1_000_000);
        assert_eq!(s.latest(monotonic_ns()), None);
    }

    #[test]
    fn overflowing_buffer_counts_lost_samples() {
        let t = TestBus::new();
        let bus = Bus::open("overflow", &t.cfg).unwrap();
        let mut p = bus.publisher_on(VISION_POSE_TOPIC).unwrap();
        let mut s = bus.subscriber_on(VISION_POSE_TOPIC).unwrap();
        // Buffer 4: of 10 samples the oldest 6 are overwritten before the read.
        s.latest(monotonic_ns());
        p.publish(pose(0), monotonic_ns()).unwrap();
        assert_eq!(s.latest(monotonic_ns()).unwrap().frame, 0);
        for k in 1..=10 {
            p.publish(pose(k), monotonic_ns()).unwrap();
        }
        let mut frames = Vec::new();
        s.drain(monotonic_ns(), |m| frames.push(m.frame));
        assert_eq!(frames, vec![7, 8, 9, 10]);
        assert_eq!((s.lost(), s.gaps()), (6, 1));
        let stat = s.snapshot(monotonic_ns());
        assert_eq!((stat.count, stat.lost, stat.gaps), (5, 6, 1));
        assert_eq!(stat.topic(), VISION_POSE);
        assert_eq!(stat.role, ROLE_SUBSCRIBER);
    }

    #[test]
    fn drain_is_bounded_by_the_buffer() {
        let t = TestBus::new();
        let bus = Bus::open("bounded", &t.cfg).unwrap();
        let mut p = bus.publisher_on(OPERATOR_COMMAND_TOPIC).unwrap();
        let mut s = bus.subscriber_on(OPERATOR_COMMAND_TOPIC).unwrap();
        for i in 0..64 {
            let c = OperatorCommandV2 {
                index: i,
                kind: CommandKind::Command as u8,
                ..Default::default()
            };
            p.publish(c, monotonic_ns()).unwrap();
        }
        let mut idx = Vec::new();
        assert_eq!(s.drain(monotonic_ns(), |c| idx.push(c.index)), 64);
        assert_eq!(idx, (0..64).collect::<Vec<_>>());
        assert_eq!(s.lost(), 0);
    }

    #[test]
    fn late_subscriber_gets_history_only_where_configured() {
        let t = TestBus::new();
        let bus = Bus::open("history", &t.cfg).unwrap();
        let mut pose_pub = bus.publisher_on(VISION_POSE_TOPIC).unwrap();
        let mut cmd_pub = bus.publisher_on(ROBOT_WHEEL_CMD_TOPIC).unwrap();
        pose_pub.publish(pose(41), monotonic_ns()).unwrap();
        pose_pub.publish(pose(42), monotonic_ns()).unwrap();
        cmd_pub
            .publish(WheelCmdV2::default(), monotonic_ns())
            .unwrap();
        let mut pose_sub = bus.subscriber_on(VISION_POSE_TOPIC).unwrap();
        let mut cmd_sub = bus.subscriber_on(ROBOT_WHEEL_CMD_TOPIC).unwrap();
        // History is delivered when the publisher updates its connections.
        pose_pub.update_connections().unwrap();
        cmd_pub.update_connections().unwrap();
        assert_eq!(pose_sub.latest(monotonic_ns()).unwrap().frame, 42);
        assert_eq!(pose_sub.received(), 1);
        assert_eq!(cmd_sub.latest(monotonic_ns()), None);
    }

    #[test]
    fn other_message_version_on_topic_is_refused_naming_both() {
        let t = TestBus::new();
        let bus = Bus::open("versions", &t.cfg).unwrap();
        let _p = bus.publisher_on(VISION_POSE_TOPIC).unwrap();
        let err = bus
            .subscriber::<VisionPoseV2>(VISION_POSE, VISION_POSE_QOS)
            .unwrap_err();
        match &err {
            PortError::IncompatibleType {
                topic,
                existing,
                requested,
                existing_size,
                requested_size,
            } => {
                assert_eq!(topic, VISION_POSE);
                assert_eq!(existing, "yonder::v1::VisionPose");
                assert_eq!(*requested, "yonder::v2::VisionPose");
                assert_eq!((*existing_size, *requested_size), (72, 72));
            }
            other => panic!("unexpected {other:?}"),
        }
        let text = err.to_string();
        assert!(text.contains("yonder::v1::VisionPose") && text.contains("yonder::v2::VisionPose"));
        assert!(text.starts_with("topic vision/pose: "), "{text}");
    }

    #[test]
    fn smaller_existing_qos_is_refused_naming_the_topic() {
        let t = TestBus::new();
        let bus = Bus::open("qos", &t.cfg).unwrap();
        let _p = bus.publisher::<VisionPoseV1>("q", VISION_POSE_QOS).unwrap();
        let bigger = Qos {
            buffer: 16,
            ..VISION_POSE_QOS
        };
        let err = bus.subscriber::<VisionPoseV1>("q", bigger).unwrap_err();
        assert!(
            matches!(
                &err,
                PortError::IncompatibleQos {
                    source: PublishSubscribeOpenError::DoesNotSupportRequestedMinBufferSize,
                    ..
                }
            ),
            "{err:?}"
        );
    }

    #[test]
    fn second_publisher_on_single_writer_topic_is_refused() {
        let t = TestBus::new();
        let a = Bus::open("writer-a", &t.cfg).unwrap();
        let b = Bus::open("writer-b", &t.cfg).unwrap();
        let _p = a.publisher_on(ROBOT_WHEEL_CMD_TOPIC).unwrap();
        let err = b.publisher_on(ROBOT_WHEEL_CMD_TOPIC).unwrap_err();
        assert!(
            matches!(err, PortError::CreatePublisher { max: 1, .. }),
            "{err:?}"
        );
    }

    #[test]
    fn same_service_twice_is_refused_with_its_pid() {
        let t = TestBus::new();
        let first = Bus::open("control", &t.cfg).unwrap();
        let err = Bus::open("control", &t.cfg).unwrap_err();
        match &err {
            BusError::AlreadyRunning { service, pid, .. } => {
                assert_eq!(service, "control");
                assert_eq!(*pid, std::process::id());
            }
            other => panic!("unexpected {other:?}"),
        }
        assert!(
            err.to_string()
                .starts_with("service control is already running (pid ")
        );
        // Another name on the same bus, and the same name on another bus, are fine.
        let _other = Bus::open("gateway", &t.cfg).unwrap();
        let t2 = TestBus::new();
        let _elsewhere = Bus::open("control", &t2.cfg).unwrap();
        drop(first);
        let _again = Bus::open("control", &t.cfg).unwrap();
    }

    #[test]
    fn dropping_everything_leaves_no_files() {
        let t = TestBus::new();
        {
            let bus = Bus::open("tidy", &t.cfg).unwrap();
            let mut p = bus.publisher_on(VISION_POSE_TOPIC).unwrap();
            let mut s = bus.subscriber_on(VISION_POSE_TOPIC).unwrap();
            p.publish(pose(1), monotonic_ns()).unwrap();
            assert!(s.latest(monotonic_ns()).is_some());
            assert!(!files_under(&t.cfg.root_path).is_empty());
            assert!(!shm_entries(&t.cfg.file_prefix()).is_empty());
        }
        assert_eq!(files_under(&t.cfg.root_path), Vec::<PathBuf>::new());
        // iceoryx2 keeps exactly one segment per domain by design: its node-id counter.
        let kept = shm_entries(&t.cfg.file_prefix());
        assert_eq!(kept.len(), 1, "{kept:?}");
        assert!(
            kept[0].to_string_lossy().ends_with(".global_mgmt"),
            "{kept:?}"
        );
        let removal = t.cfg.remove_domain().unwrap();
        assert!(removal.segment_removed);
        assert!(removal.dirs_removed >= 1);
        assert_eq!(shm_entries(&t.cfg.file_prefix()), Vec::<PathBuf>::new());
        assert!(!t.cfg.root_path.exists());
    }

    /// Issue 14, finding 1: removing a domain used to delete every empty directory under the
    /// root path. Only iceoryx2's own directories go; a user's empty directories stay, and a
    /// root path that existed before stays with `RootPath::Keep`.
    #[test]
    fn remove_domain_removes_only_what_iceoryx2_created() {
        let t = TestBus::new();
        let root = &t.cfg.root_path;
        std::fs::create_dir_all(root.join("keep-empty")).unwrap();
        std::fs::create_dir_all(root.join("p/build/cache")).unwrap();
        {
            let bus = Bus::open("tidy", &t.cfg).unwrap();
            let _p = bus.publisher_on(VISION_POSE_TOPIC).unwrap();
            assert!(root.join("nodes").is_dir() && root.join("services").is_dir());
        }
        t.cfg.remove_domain_with(RootPath::Keep).unwrap();
        assert!(root.join("keep-empty").is_dir());
        assert!(root.join("p/build/cache").is_dir());
        assert!(!root.join("nodes").exists() && !root.join("services").exists());
        // Not empty: kept even when asked to remove an empty root.
        t.cfg.remove_domain().unwrap();
        assert!(root.join("keep-empty").is_dir());
        std::fs::remove_dir_all(root.join("keep-empty")).unwrap();
        std::fs::remove_dir_all(root.join("p")).unwrap();
        // Empty and kept on request.
        t.cfg.remove_domain_with(RootPath::Keep).unwrap();
        assert!(root.is_dir());
        t.cfg.remove_domain().unwrap();
        assert!(!root.exists());
    }

    /// `live_nodes` looks without touching: on a bus nobody opened it finds nothing and creates
    /// neither the root path nor a shared-memory segment.
    #[test]
    fn live_nodes_creates_nothing() {
        let t = TestBus::new();
        assert_eq!(t.cfg.live_nodes().unwrap(), Vec::new());
        assert!(!t.cfg.root_path.exists());
        assert_eq!(shm_entries(&t.cfg.file_prefix()), Vec::<PathBuf>::new());
        let bus = Bus::open("seen", &t.cfg).unwrap();
        assert_eq!(
            t.cfg.live_nodes().unwrap(),
            vec![("seen".to_owned(), std::process::id())]
        );
        drop(bus);
        assert_eq!(t.cfg.live_nodes().unwrap(), Vec::new());
        t.cfg.remove_domain().unwrap();
    }

    #[test]
    fn open_creates_a_nested_root_path() {
        let mut t = TestBus::new();
        let top = t.cfg.root_path.clone();
        t.cfg.root_path = top.join("a/b");
        {
            let bus = Bus::open("nested", &t.cfg).unwrap();
            let _p = bus.publisher_on(LINK_STATE_TOPIC).unwrap();
            assert!(t.cfg.root_path.is_dir());
        }
        t.cfg.remove_domain().unwrap();
        assert!(!t.cfg.root_path.exists());
        std::fs::remove_dir_all(&top).unwrap();
    }

    #[test]
    fn remove_domain_refuses_while_a_node_lives() {
        let t = TestBus::new();
        let bus = Bus::open("alive", &t.cfg).unwrap();
        let err = t.cfg.remove_domain().unwrap_err();
        assert!(
            matches!(err, BusError::DomainInUse { alive: 1, .. }),
            "{err:?}"
        );
        drop(bus);
        t.cfg.remove_domain().unwrap();
    }
}
