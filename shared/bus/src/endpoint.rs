//! The bus of one instance and its typed endpoints.
//!
//! [`Bus::open`] creates the process's iceoryx2 node with an explicit
//! configuration (never a file looked up from the working directory); its
//! typed publishers and subscribers open `efc/<instance>/<topic>` with the
//! topic's sizing, the schema version as a required service attribute, and
//! the companion event service used to wake consumers.

use crate::schema::SCHEMA_VERSION;
use crate::topics::{MsgTopic, Sizing, SliceTopic, type_name};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use iceoryx2::service::attribute::{AttributeKey, AttributeValue};
use std::os::fd::{AsRawFd, RawFd};
use std::path::PathBuf;
use std::time::Duration;
use tokio::io::Interest;
use tokio::io::unix::AsyncFd;

/// Service attribute that carries [`SCHEMA_VERSION`].
pub const SCHEMA_ATTRIBUTE: &str = "efc.schema";

/// Errors of the bus.
#[derive(Debug, thiserror::Error)]
pub enum BusError {
    /// A name (instance, node, prefix) is not usable.
    #[error("invalid bus {what} {value:?}: {reason}")]
    InvalidName {
        /// Which name.
        what: &'static str,
        /// The value given.
        value: String,
        /// Why it is refused.
        reason: String,
    },
    /// The iceoryx2 node could not be created.
    #[error("cannot create the bus node {name:?}: {detail}")]
    Node {
        /// Node name.
        name: String,
        /// iceoryx2's error.
        detail: String,
    },
    /// The service exists with another schema version or message type.
    #[error(
        "schema mismatch on {service}: this build speaks efc bus schema v{ours} with message type {type_name}, \
         but the service was created by a build with another schema or type ({detail}); \
         stop the other build's daemons (or use another instance) and retry"
    )]
    SchemaMismatch {
        /// Service name.
        service: String,
        /// Our schema version.
        ours: u32,
        /// Our message type name.
        type_name: &'static str,
        /// iceoryx2's error.
        detail: String,
    },
    /// The service could not be opened or created.
    #[error("cannot open {service}: {detail}")]
    Service {
        /// Service name.
        service: String,
        /// iceoryx2's error.
        detail: String,
    },
    /// A port (publisher, subscriber, notifier, listener) could not be created.
    #[error("cannot create a {port} on {service}: {detail}")]
    Port {
        /// Port kind.
        port: &'static str,
        /// Service name.
        service: String,
        /// iceoryx2's error.
        detail: String,
    },
    /// Sending failed.
    #[error("cannot send on {service}: {detail}")]
    Send {
        /// Service name.
        service: String,
        /// iceoryx2's error.
        detail: String,
    },
    /// Receiving or waiting failed.
    #[error("cannot receive on {service}: {detail}")]
    Receive {
        /// Service name.
        service: String,
        /// iceoryx2's error.
        detail: String,
    },
    /// A slice longer than the topic's maximum for this bench.
    #[error("message of {len} elements on {service} exceeds the bench's maximum of {max}")]
    TooLong {
        /// Service name.
        service: String,
        /// Length given.
        len: usize,
        /// Maximum.
        max: usize,
    },
    /// Bytes (from a recording) that do not form a message of the topic.
    #[error("bytes do not form a {service} message: {reason}")]
    Malformed {
        /// Service name.
        service: String,
        /// Why.
        reason: String,
    },
}

/// Where an instance's bus lives: the `[bus]` section of the config.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BusParams {
    /// Instance name: every service is `efc/<instance>/<topic>`.
    #[serde(default = "default_instance")]
    pub instance: String,
    /// iceoryx2 file prefix in the root directory (isolates tests fully).
    #[serde(default = "default_prefix")]
    pub prefix: String,
    /// iceoryx2 root directory (default `/tmp/iceoryx2/`).
    #[serde(default)]
    pub root: Option<PathBuf>,
}

fn default_instance() -> String {
    "hcst".into()
}
fn default_prefix() -> String {
    "efc_".into()
}

impl Default for BusParams {
    fn default() -> Self {
        BusParams {
            instance: default_instance(),
            prefix: default_prefix(),
            root: None,
        }
    }
}

impl BusParams {
    /// These parameters with the `instance`, `prefix` and `root` given
    /// (a command line's `--instance`, `--prefix`, `--root`) in place of
    /// their own; not validated.
    pub fn overridden(
        mut self,
        instance: Option<&str>,
        prefix: Option<&str>,
        root: Option<&std::path::Path>,
    ) -> BusParams {
        if let Some(i) = instance {
            self.instance = i.to_string();
        }
        if let Some(p) = prefix {
            self.prefix = p.to_string();
        }
        if let Some(r) = root {
            self.root = Some(r.to_path_buf());
        }
        self
    }

    /// Checks the names; the error names the key.
    pub fn validate(&self) -> Result<(), BusError> {
        let bad = |what, value: &str, reason: &str| BusError::InvalidName {
            what,
            value: value.into(),
            reason: reason.into(),
        };
        let ok_chars = |s: &str| {
            s.chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-' || c == '.')
        };
        if self.instance.is_empty() || self.instance.len() > 64 || !ok_chars(&self.instance) {
            return Err(bad(
                "instance",
                &self.instance,
                "1 to 64 characters of [A-Za-z0-9_.-]",
            ));
        }
        if self.prefix.is_empty() || self.prefix.len() > 48 || !ok_chars(&self.prefix) {
            return Err(bad(
                "prefix",
                &self.prefix,
                "1 to 48 characters of [A-Za-z0-9_.-]",
            ));
        }
        if self.prefix.ends_with(|c: char| c.is_ascii_digit()) {
            // iceoryx2 appends decimal ids: `p_1` + `23.data` would be
            // `p_` + `123.data`, and the two buses could not be told apart.
            return Err(bad(
                "prefix",
                &self.prefix,
                "must not end with a digit (iceoryx2 appends numeric ids to it; end it with `_`)",
            ));
        }
        if let Some(r) = &self.root
            && !r.is_absolute()
        {
            return Err(bad(
                "root",
                &r.display().to_string(),
                "must be an absolute path",
            ));
        }
        Ok(())
    }

    /// The explicit iceoryx2 configuration of this instance.
    pub fn iceoryx_config(&self) -> Result<Config, BusError> {
        self.validate()?;
        let mut cfg = Config::default();
        cfg.global.prefix =
            FileName::new(self.prefix.as_bytes()).map_err(|e| BusError::InvalidName {
                what: "prefix",
                value: self.prefix.clone(),
                reason: format!("{e:?}"),
            })?;
        if let Some(root) = &self.root {
            let mut s = root.display().to_string();
            if !s.ends_with('/') {
                s.push('/');
            }
            let p = Path::new(s.as_bytes()).map_err(|e| BusError::InvalidName {
                what: "root",
                value: s.clone(),
                reason: format!("{e:?}"),
            })?;
            cfg.global.set_root_path(&p);
        }
        Ok(cfg)
    }

    /// The iceoryx2 root directory (default `/tmp/iceoryx2`).
    pub fn root_dir(&self) -> PathBuf {
        self.root
            .clone()
            .unwrap_or_else(|| PathBuf::from("/tmp/iceoryx2"))
    }

    /// Every file iceoryx2 made for this prefix: shared memory in
    /// `/dev/shm`, and service, node, tag and event-socket files anywhere
    /// under the root directory.
    ///
    /// A file is the prefix's when its name is exactly what iceoryx2 makes
    /// of it: the prefix, then one of iceoryx2's own names (a decimal id, a
    /// 40-digit hash, `node`, joined as iceoryx2 joins them), then the
    /// suffix that kind of name takes (`FileNames`). So prefix `relA_`
    /// does not take the files of prefix `relA_c` (`relA_c` + a 40-digit
    /// hash is not `relA_` + a 40-digit hash + `_`, and a decimal id does
    /// not start with `c`); [`BusParams::validate`] refuses a prefix that
    /// ends with a digit, the one case no pattern could tell apart (`p_1` +
    /// `23.event` = `p_` + `123.event`).
    pub fn files(&self) -> Vec<PathBuf> {
        if self.validate().is_err() {
            return Vec::new();
        }
        let names = FileNames::of(&self.prefix);
        fn walk(dir: &std::path::Path, names: &FileNames, deep: bool, out: &mut Vec<PathBuf>) {
            let Ok(rd) = std::fs::read_dir(dir) else {
                return;
            };
            for e in rd.flatten() {
                let Ok(ft) = e.file_type() else { continue };
                if ft.is_dir() {
                    if deep {
                        walk(&e.path(), names, deep, out);
                    }
                } else if names.matches(&e.file_name().to_string_lossy()) {
                    out.push(e.path());
                }
            }
        }
        let mut out = Vec::new();
        walk(std::path::Path::new("/dev/shm"), &names, false, &mut out);
        walk(&self.root_dir(), &names, true, &mut out);
        out
    }

    /// Removes what this instance left on the bus, and nothing any live
    /// process uses, whichever instance it belongs to:
    /// 1. the stale resources of the prefix's dead nodes, by iceoryx2's own
    ///    cleanup (exactly the ports, connections and services each dead
    ///    node recorded, as [`crate::Monitor`] does);
    /// 2. then, only when no node of the prefix is alive any more (another
    ///    instance on the same prefix keeps it in use), every remaining file
    ///    of [`BusParams::files`] (iceoryx2 leaves a `*global_mgmt` file per
    ///    prefix even after a clean exit), and the directories below the
    ///    root that this empties (only those that held such files).
    ///
    /// Returns how many files are gone.
    pub fn remove_files(&self) -> usize {
        let Ok(cfg) = self.iceoryx_config() else {
            return 0;
        };
        let before = self.files().len();
        let mut live = 0usize;
        let mut dead = Vec::new();
        // Only this prefix's nodes: another prefix's dead nodes are its own.
        use iceoryx2::node::NodeView;
        let ours = |details: &Option<iceoryx2::node::NodeDetails>| {
            details
                .as_ref()
                .is_none_or(|d| d.config().global.prefix == cfg.global.prefix)
        };
        let _ = Node::<ipc::Service>::list(&cfg, |state| {
            match state {
                NodeState::Dead(view) if ours(view.details()) => dead.push(view),
                NodeState::Dead(_) => {}
                // Inaccessible (another user's) and undefined (being
                // created) nodes count as live.
                _ => live += 1,
            }
            CallbackProgression::Continue
        });
        for view in dead {
            if let Err(e) = view.try_remove_stale_resources() {
                tracing::debug!(?e, "stale resources of a dead node not removed");
            }
        }
        if live == 0 {
            let root = self.root_dir();
            let keep = [root.clone(), root.join("services"), root.join("nodes")];
            for f in self.files() {
                if std::fs::remove_file(&f).is_err() {
                    continue;
                }
                if let Some(d) = f.parent()
                    && d.starts_with(&root)
                    && !keep.iter().any(|k| k == d)
                    && std::fs::read_dir(d).is_ok_and(|mut r| r.next().is_none())
                {
                    let _ = std::fs::remove_dir(d);
                }
            }
        } else {
            tracing::info!(
                prefix = %self.prefix,
                live,
                "the prefix has live nodes: only the dead nodes' resources were removed"
            );
        }
        before.saturating_sub(self.files().len())
    }

    /// The service name of `topic` in this instance.
    pub fn service_name(&self, topic: &str) -> String {
        format!("efc/{}/{}", self.instance, topic)
    }
}

/// The file names iceoryx2 (0.10) makes for one prefix ([`BusParams::files`]),
/// as they are in `/dev/shm` and under the root after `efcctl up`, `H` 40
/// lowercase hexadecimal digits (a SHA-1), `N` a decimal id:
/// - shared memory: `<prefix>H_N.dynamic`, `H_N.event_mgmt`, `H_N.data`,
///   `H_N_N.connection`, `H_node.<version>.global_mgmt` (and the
///   blackboard's `H_N.blackboard_mgmt`, `H_N.blackboard_data`);
/// - under the root: `services/<prefix>H.service`, `<prefix>N.event`,
///   `nodes/<prefix>N.node_monitor` (`_owner_lock`, `_context`), and in
///   `nodes/N/`: `<prefix>node.details`, `<prefix>H.service_tag`,
///   `<prefix>N.port_tag`.
///
/// The unit test `removal_takes_only_what_no_live_node_uses` checks on a
/// live bus that every file whose name starts with the prefix is matched.
struct FileNames {
    prefix: String,
}

impl FileNames {
    fn of(prefix: &str) -> FileNames {
        FileNames {
            prefix: prefix.to_string(),
        }
    }

    /// Whether `name` is one of the prefix's files.
    fn matches(&self, name: &str) -> bool {
        let Some(rest) = name.strip_prefix(&self.prefix) else {
            return false;
        };
        let id = |s: &str| !s.is_empty() && s.bytes().all(|b| b.is_ascii_digit());
        let hash = |s: &str| {
            s.len() == 40
                && s.bytes()
                    .all(|b| b.is_ascii_digit() || (b'a'..=b'f').contains(&b))
        };
        // `<core>.<suffix>` with the suffixes each kind of core takes.
        let named = |s: &str, ids: &[&str], hashes: &[&str]| {
            s.split_once('.').is_some_and(|(core, suffix)| {
                (id(core) && ids.contains(&suffix)) || (hash(core) && hashes.contains(&suffix))
            })
        };
        if let Some((h, tail)) = rest.split_once('_')
            && hash(h)
        {
            // Shared memory: the 40-digit namespace, then the segment.
            if let Some(version) = tail
                .strip_prefix("node.")
                .and_then(|v| v.strip_suffix(".global_mgmt"))
            {
                let parts: Vec<&str> = version.split('_').collect();
                return parts.len() == 3 && parts.iter().all(|p| id(p));
            }
            if let Some(pair) = tail.strip_suffix(".connection") {
                return pair.split_once('_').is_some_and(|(a, b)| id(a) && id(b));
            }
            return named(
                tail,
                &[
                    "dynamic",
                    "event_mgmt",
                    "data",
                    "blackboard_mgmt",
                    "blackboard_data",
                ],
                &[],
            );
        }
        rest == "node.details"
            || named(
                rest,
                &[
                    "event",
                    "node_monitor",
                    "node_monitor_owner_lock",
                    "node_monitor_context",
                    "port_tag",
                ],
                &["service", "service_tag", "type_definition"],
            )
    }
}

/// A topic's service name with its publish-subscribe and event port factories.
type Factories<P, H> = (
    String,
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, P, H>,
    EventFactory,
);

/// One process's connection to an instance's bus (its iceoryx2 node).
pub struct Bus {
    params: BusParams,
    sizing: Sizing,
    node: Node<ipc::Service>,
    name: String,
}

impl std::fmt::Debug for Bus {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Bus")
            .field("params", &self.params)
            .field("sizing", &self.sizing)
            .field("name", &self.name)
            .finish()
    }
}

impl Bus {
    /// Opens the bus as node `name` (the daemon's name). Creating the node
    /// also cleans up the resources of dead nodes of the instance. iceoryx2's
    /// own signal handling is disabled: daemons handle SIGTERM themselves.
    pub fn open(params: &BusParams, name: &str, sizing: Sizing) -> Result<Bus, BusError> {
        let cfg = params.iceoryx_config()?;
        let node_name = NodeName::new(name).map_err(|e| BusError::InvalidName {
            what: "node name",
            value: name.into(),
            reason: format!("{e:?}"),
        })?;
        let node = NodeBuilder::new()
            .name(&node_name)
            .config(&cfg)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ipc::Service>()
            .map_err(|e| BusError::Node {
                name: name.into(),
                detail: format!("{e:?}"),
            })?;
        Ok(Bus {
            params: params.clone(),
            sizing,
            node,
            name: name.into(),
        })
    }

    /// The instance's parameters.
    pub fn params(&self) -> &BusParams {
        &self.params
    }

    /// The slice sizing of this bench.
    pub fn sizing(&self) -> &Sizing {
        &self.sizing
    }

    /// This node's name.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// The iceoryx2 node (for health monitoring within the crate).
    pub(crate) fn node(&self) -> &Node<ipc::Service> {
        &self.node
    }

    fn service(&self, topic: &str) -> Result<(String, ServiceName), BusError> {
        let s = self.params.service_name(topic);
        let n = ServiceName::new(&s).map_err(|e| BusError::InvalidName {
            what: "service name",
            value: s.clone(),
            reason: format!("{e:?}"),
        })?;
        Ok((s, n))
    }

    fn verifier(service: &str) -> Result<AttributeVerifier, BusError> {
        let err = |e: String| BusError::Service {
            service: service.into(),
            detail: e,
        };
        let key =
            AttributeKey::new(SCHEMA_ATTRIBUTE.as_bytes()).map_err(|e| err(format!("{e:?}")))?;
        let value = AttributeValue::new(SCHEMA_VERSION.to_string().as_bytes())
            .map_err(|e| err(format!("{e:?}")))?;
        AttributeVerifier::new()
            .require(&key, &value)
            .map_err(|e| err(format!("{e:?}")))
    }

    fn classify(service: &str, type_name: &'static str, detail: String) -> BusError {
        if detail.contains("IncompatibleTypes") || detail.contains("IncompatibleAttributes") {
            BusError::SchemaMismatch {
                service: service.into(),
                ours: SCHEMA_VERSION,
                type_name,
                detail,
            }
        } else {
            BusError::Service {
                service: service.into(),
                detail,
            }
        }
    }

    fn event_service(
        &self,
        name: &ServiceName,
        service: &str,
        qos: crate::topics::Qos,
    ) -> Result<EventFactory, BusError> {
        self.node
            .service_builder(name)
            .event()
            .max_notifiers(qos.publishers)
            .max_listeners(qos.subscribers)
            .open_or_create_with_attributes(&Self::verifier(service)?)
            .map_err(|e| Self::classify(service, "event", format!("{e:?}")))
    }

    fn slice_factory<T: SliceTopic>(&self) -> Result<Factories<[T::Elem], T::Header>, BusError> {
        let (s, n) = self.service(T::NAME)?;
        let q = T::QOS;
        let ps = self
            .node
            .service_builder(&n)
            .publish_subscribe::<[T::Elem]>()
            .user_header::<T::Header>()
            .max_publishers(q.publishers)
            .max_subscribers(q.subscribers)
            .subscriber_max_buffer_size(q.buffer)
            .history_size(q.history)
            .enable_safe_overflow(true)
            .open_or_create_with_attributes(&Self::verifier(&s)?)
            .map_err(|e| Self::classify(&s, type_name::<T::Header>(), format!("{e:?}")))?;
        let ev = self.event_service(&n, &s, q)?;
        Ok((s, ps, ev))
    }

    fn msg_factory<T: MsgTopic>(&self) -> Result<Factories<T::Msg, ()>, BusError> {
        let (s, n) = self.service(T::NAME)?;
        let q = T::QOS;
        let ps = self
            .node
            .service_builder(&n)
            .publish_subscribe::<T::Msg>()
            .max_publishers(q.publishers)
            .max_subscribers(q.subscribers)
            .subscriber_max_buffer_size(q.buffer)
            .history_size(q.history)
            .enable_safe_overflow(true)
            .open_or_create_with_attributes(&Self::verifier(&s)?)
            .map_err(|e| Self::classify(&s, type_name::<T::Msg>(), format!("{e:?}")))?;
        let ev = self.event_service(&n, &s, q)?;
        Ok((s, ps, ev))
    }

    /// A publisher of a header + slice topic, sized for this bench.
    pub fn publisher<T: SliceTopic>(&self) -> Result<SlicePublisher<T>, BusError> {
        let (service, ps, ev) = self.slice_factory::<T>()?;
        let max_len = T::max_len(&self.sizing);
        let inner = ps
            .publisher_builder()
            .initial_max_slice_len(max_len)
            .allocation_strategy(AllocationStrategy::Static)
            .create()
            .map_err(|e| port_error("publisher", &service, e))?;
        Ok(SlicePublisher {
            inner,
            notifier: notifier(&ev, &service)?,
            max_len,
            service,
        })
    }

    /// A subscriber of a header + slice topic.
    pub fn subscriber<T: SliceTopic>(&self) -> Result<SliceSubscriber<T>, BusError> {
        let (service, ps, ev) = self.slice_factory::<T>()?;
        let inner = ps
            .subscriber_builder()
            .create()
            .map_err(|e| port_error("subscriber", &service, e))?;
        Ok(SliceSubscriber {
            wake: wake(&ev, &service)?,
            inner,
            service,
        })
    }

    /// A publisher of a fixed-message topic.
    pub fn msg_publisher<T: MsgTopic>(&self) -> Result<MsgPublisher<T>, BusError> {
        let (service, ps, ev) = self.msg_factory::<T>()?;
        let inner = ps
            .publisher_builder()
            .create()
            .map_err(|e| port_error("publisher", &service, e))?;
        Ok(MsgPublisher {
            inner,
            notifier: notifier(&ev, &service)?,
            service,
        })
    }

    /// A subscriber of a fixed-message topic.
    pub fn msg_subscriber<T: MsgTopic>(&self) -> Result<MsgSubscriber<T>, BusError> {
        let (service, ps, ev) = self.msg_factory::<T>()?;
        let inner = ps
            .subscriber_builder()
            .create()
            .map_err(|e| port_error("subscriber", &service, e))?;
        Ok(MsgSubscriber {
            wake: wake(&ev, &service)?,
            inner,
            service,
        })
    }
}

fn port_error(port: &'static str, service: &str, e: impl std::fmt::Debug) -> BusError {
    BusError::Port {
        port,
        service: service.to_string(),
        detail: format!("{e:?}"),
    }
}

type EventFactory = iceoryx2::service::port_factory::event::PortFactory<ipc::Service>;

/// The notifier a publisher wakes its topic's subscribers with.
fn notifier(ev: &EventFactory, service: &str) -> Result<Notifier<ipc::Service>, BusError> {
    ev.notifier_builder()
        .create()
        .map_err(|e| port_error("notifier", service, e))
}

/// The listener a subscriber is woken through.
fn wake(ev: &EventFactory, service: &str) -> Result<Wake, BusError> {
    let listener = ev
        .listener_builder()
        .create()
        .map_err(|e| port_error("listener", service, e))?;
    Ok(Wake::new(listener, service.to_string()))
}

/// Publisher of a header + slice topic.
pub struct SlicePublisher<T: SliceTopic> {
    inner: Publisher<ipc::Service, [T::Elem], T::Header>,
    notifier: Notifier<ipc::Service>,
    max_len: usize,
    service: String,
}

impl<T: SliceTopic> SlicePublisher<T> {
    /// Service name.
    pub fn service(&self) -> &str {
        &self.service
    }

    /// Longest slice accepted.
    pub fn max_len(&self) -> usize {
        self.max_len
    }

    /// Connects subscribers that appeared since the last send and hands
    /// them the topic's history (iceoryx2 does this only on a send): a
    /// daemon publishing a state (DM applied, the plant's light) calls it
    /// periodically so late joiners get the current state.
    pub fn update_connections(&self) -> Result<(), BusError> {
        use iceoryx2::port::update_connections::UpdateConnections;
        self.inner
            .update_connections()
            .map_err(|e| self.send_err(format!("{e:?}")))
    }

    /// Sends `header` + `data` (one copy into shared memory) and wakes the
    /// subscribers. Returns how many subscribers received it.
    pub fn send(&self, header: &T::Header, data: &[T::Elem]) -> Result<usize, BusError> {
        self.check_len(data.len())?;
        let sample = self
            .inner
            .loan_slice_uninit(data.len())
            .map_err(|e| self.send_err(format!("{e:?}")))?;
        let mut sample = sample.write_from_slice(data);
        *sample.user_header_mut() = *header;
        self.deliver(sample)
    }

    /// Loans a slice of `len` elements in shared memory (zero-initialised),
    /// lets `fill` write the header (initially `header`) and the slice in
    /// place, sends and wakes the subscribers. A producer stamps
    /// `t_write_ns` at the end of `fill`, so the stamp excludes the fill.
    pub fn send_with(
        &self,
        header: &T::Header,
        len: usize,
        fill: impl FnOnce(&mut T::Header, &mut [T::Elem]),
    ) -> Result<usize, BusError> {
        self.check_len(len)?;
        let sample = self
            .inner
            .loan_slice_uninit(len)
            .map_err(|e| self.send_err(format!("{e:?}")))?;
        let mut sample = sample.write_from_fn(|_| bytemuck::Zeroable::zeroed());
        let mut h = *header;
        fill(&mut h, sample.payload_mut());
        *sample.user_header_mut() = h;
        self.deliver(sample)
    }

    /// Sends the concatenation of `parts` in one pass into shared memory
    /// (no zero-fill, no staging copy); `stamp` finishes the header
    /// (initially `header`) after the payload is written, so a producer's
    /// `t_write_ns` excludes the copy.
    pub fn send_parts(
        &self,
        header: &T::Header,
        parts: &[&[T::Elem]],
        stamp: impl FnOnce(&mut T::Header),
    ) -> Result<usize, BusError> {
        let len = parts.iter().map(|p| p.len()).sum();
        self.check_len(len)?;
        let mut sample = self
            .inner
            .loan_slice_uninit(len)
            .map_err(|e| self.send_err(format!("{e:?}")))?;
        // One straight copy per part (vectorised), not a chained iterator
        // behind a closure: the plant's light is 128² camera pixels on
        // every DM state.
        let mut rest = sample.payload_mut();
        for part in parts {
            let (head, tail) = rest.split_at_mut(part.len());
            for (d, v) in head.iter_mut().zip(part.iter()) {
                d.write(*v);
            }
            rest = tail;
        }
        // SAFETY: the payload has `len` = Σ part lengths elements, and the
        // loop above wrote every one of them (the parts cover it in order).
        let mut sample = unsafe { sample.assume_init() };
        let mut h = *header;
        stamp(&mut h);
        *sample.user_header_mut() = h;
        self.deliver(sample)
    }

    fn check_len(&self, len: usize) -> Result<(), BusError> {
        if len > self.max_len {
            return Err(BusError::TooLong {
                service: self.service.clone(),
                len,
                max: self.max_len,
            });
        }
        Ok(())
    }

    fn send_err(&self, detail: String) -> BusError {
        BusError::Send {
            service: self.service.clone(),
            detail,
        }
    }

    fn deliver(
        &self,
        sample: iceoryx2::sample_mut::SampleMut<ipc::Service, [T::Elem], T::Header>,
    ) -> Result<usize, BusError> {
        let n = sample.send().map_err(|e| self.send_err(format!("{e:?}")))?;
        self.notifier
            .notify()
            .map_err(|e| self.send_err(format!("{e:?}")))?;
        Ok(n)
    }
}

/// Publisher of a fixed-message topic.
pub struct MsgPublisher<T: MsgTopic> {
    inner: Publisher<ipc::Service, T::Msg, ()>,
    notifier: Notifier<ipc::Service>,
    service: String,
}

impl<T: MsgTopic> MsgPublisher<T> {
    /// Service name.
    pub fn service(&self) -> &str {
        &self.service
    }

    /// Connects new subscribers and hands them the history (see
    /// [`SlicePublisher::update_connections`]).
    pub fn update_connections(&self) -> Result<(), BusError> {
        use iceoryx2::port::update_connections::UpdateConnections;
        self.inner.update_connections().map_err(|e| BusError::Send {
            service: self.service.clone(),
            detail: format!("{e:?}"),
        })
    }

    /// Sends `msg` and wakes the subscribers; returns how many received it.
    pub fn send(&self, msg: &T::Msg) -> Result<usize, BusError> {
        let err = |e: String| BusError::Send {
            service: self.service.clone(),
            detail: e,
        };
        let n = self
            .inner
            .send_copy(*msg)
            .map_err(|e| err(format!("{e:?}")))?;
        self.notifier.notify().map_err(|e| err(format!("{e:?}")))?;
        Ok(n)
    }
}

/// A received header + slice message (borrowed from shared memory).
pub struct SliceSample<T: SliceTopic> {
    inner: Sample<ipc::Service, [T::Elem], T::Header>,
}

impl<T: SliceTopic> SliceSample<T> {
    /// The header.
    pub fn header(&self) -> &T::Header {
        self.inner.user_header()
    }
    /// The slice.
    pub fn payload(&self) -> &[T::Elem] {
        self.inner.payload()
    }
}

/// Subscriber of a header + slice topic.
pub struct SliceSubscriber<T: SliceTopic> {
    wake: Wake,
    inner: Subscriber<ipc::Service, [T::Elem], T::Header>,
    service: String,
}

impl<T: SliceTopic> SliceSubscriber<T> {
    /// Service name.
    pub fn service(&self) -> &str {
        &self.service
    }

    /// The next message, if any (never blocks).
    pub fn receive(&self) -> Result<Option<SliceSample<T>>, BusError> {
        self.inner
            .receive()
            .map(|o| o.map(|inner| SliceSample { inner }))
            .map_err(|e| BusError::Receive {
                service: self.service.clone(),
                detail: format!("{e:?}"),
            })
    }

    /// Blocks until a publisher notified or `timeout` passed; true if woken.
    pub fn wait(&self, timeout: Duration) -> Result<bool, BusError> {
        self.wake.wait(timeout)
    }

    /// Waits (async, tokio) until a publisher notified.
    pub async fn ready(&mut self) -> Result<(), BusError> {
        self.wake.ready().await
    }
}

/// Subscriber of a fixed-message topic.
pub struct MsgSubscriber<T: MsgTopic> {
    wake: Wake,
    inner: Subscriber<ipc::Service, T::Msg, ()>,
    service: String,
}

impl<T: MsgTopic> MsgSubscriber<T> {
    /// Service name.
    pub fn service(&self) -> &str {
        &self.service
    }

    /// The next message, if any (never blocks).
    pub fn receive(&self) -> Result<Option<T::Msg>, BusError> {
        self.inner
            .receive()
            .map(|o| o.map(|s| *s.payload()))
            .map_err(|e| BusError::Receive {
                service: self.service.clone(),
                detail: format!("{e:?}"),
            })
    }

    /// Blocks until a publisher notified or `timeout` passed; true if woken.
    pub fn wait(&self, timeout: Duration) -> Result<bool, BusError> {
        self.wake.wait(timeout)
    }

    /// Waits (async, tokio) until a publisher notified.
    pub async fn ready(&mut self) -> Result<(), BusError> {
        self.wake.ready().await
    }
}

/// The listener's file descriptor, for tokio's reactor.
struct ListenerFd(RawFd);

impl AsRawFd for ListenerFd {
    fn as_raw_fd(&self) -> RawFd {
        self.0
    }
}

/// Wake-up of a subscriber: the topic's event listener, waited on
/// blockingly or through tokio. The reactor registration is declared first
/// so it is dropped (deregistered) before the listener closes its socket.
pub(crate) struct Wake {
    afd: Option<AsyncFd<ListenerFd>>,
    listener: Listener<ipc::Service>,
    service: String,
}

impl Wake {
    pub(crate) fn new(listener: Listener<ipc::Service>, service: String) -> Self {
        Wake {
            afd: None,
            listener,
            service,
        }
    }

    fn err(&self, e: String) -> BusError {
        BusError::Receive {
            service: self.service.clone(),
            detail: e,
        }
    }

    /// Blocking wait with timeout; drains all pending notifications.
    pub(crate) fn wait(&self, timeout: Duration) -> Result<bool, BusError> {
        match self.listener.timed_wait(|_| {}, timeout) {
            Ok(n) => Ok(n > 0),
            // A signal interrupted the wait (EINTR: e.g. SIGSTOP and
            // SIGCONT of this process): an early wake-up, not a failure —
            // callers re-check their condition and wait again.
            Err(iceoryx2::port::listener::ListenerWaitError::InterruptSignal) => Ok(false),
            Err(e) => Err(self.err(format!("{e:?}"))),
        }
    }

    /// Async wait through tokio's reactor (needs a tokio runtime).
    pub(crate) async fn ready(&mut self) -> Result<(), BusError> {
        if self.afd.is_none() {
            // SAFETY: iceoryx2 exposes the listener's socket only through this
            // unsafe accessor. The descriptor stays open, and refers to the
            // same socket, as long as `self.listener` lives, which outlives
            // `self.afd` (declared before it, so dropped first): this is also
            // what `register_with_interest` requires.
            let afd = unsafe {
                let fd = self.listener.file_descriptor().native_handle();
                AsyncFd::register_with_interest(ListenerFd(fd), Interest::READABLE)
            }
            .map_err(|e| self.err(format!("registering with tokio: {e}")))?;
            self.afd = Some(afd);
        }
        loop {
            let Some(afd) = self.afd.as_ref() else {
                return Err(self.err("no reactor registration".into()));
            };
            let mut guard = afd.readable().await.map_err(|e| BusError::Receive {
                service: self.service.clone(),
                detail: format!("{e}"),
            })?;
            let n = self
                .listener
                .try_wait(|_| {})
                .map_err(|e| BusError::Receive {
                    service: self.service.clone(),
                    detail: format!("{e:?}"),
                })?;
            guard.clear_ready();
            if n > 0 {
                return Ok(());
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params(instance: &str, prefix: &str) -> BusParams {
        BusParams {
            instance: instance.into(),
            prefix: prefix.into(),
            root: None,
        }
    }

    #[test]
    fn overrides_replace_only_what_is_given() {
        let p = params("a", "p_").overridden(Some("b"), None, Some(std::path::Path::new("/r")));
        assert_eq!((p.instance.as_str(), p.prefix.as_str()), ("b", "p_"));
        assert_eq!(p.root.as_deref(), Some(std::path::Path::new("/r")));
        assert_eq!(
            params("a", "p_").overridden(None, None, None),
            params("a", "p_")
        );
    }

    #[test]
    fn file_names_are_matched_exactly() {
        let a = FileNames::of("relA_");
        let h = "b9fc73e5c1f646968758453273c6c65cb372831b";
        let n = "554597707643726232572143864678";
        let ours = [
            format!("relA_{h}.service"),
            format!("relA_{h}.service_tag"),
            format!("relA_{h}_{n}.dynamic"),
            format!("relA_{h}_{n}.event_mgmt"),
            format!("relA_{h}_{n}.data"),
            format!("relA_{h}_{n}_{n}.connection"),
            format!("relA_{h}_node.0_10_0.global_mgmt"),
            format!("relA_{n}.event"),
            format!("relA_{n}.node_monitor"),
            format!("relA_{n}.node_monitor_owner_lock"),
            format!("relA_{n}.node_monitor_context"),
            format!("relA_{n}.port_tag"),
            "relA_node.details".to_string(),
        ];
        for f in &ours {
            assert!(a.matches(f), "{f}");
        }
        // The same files of prefixes that extend relA_ are not relA_'s.
        for ext in ["c", "c_", "ab", "1a", "_", ".", "-", "node", "node.", "x-"] {
            for f in &ours {
                let theirs = f.replacen("relA_", &format!("relA_{ext}"), 1);
                assert!(!a.matches(&theirs), "{theirs}");
            }
        }
        for other in [
            format!("relA_{n}.unknown"),
            format!("relA_{h}.event"),
            format!("relA_{n}.service"),
            format!("relA_{h}_{n}.event"),
            format!("relA_{}.service", &h[..39]),
            format!("relA_{}.service", h.to_uppercase()),
            "relA_.event".into(),
            format!("relB_{n}.event"),
            format!("iox2_{n}.event"),
        ] {
            assert!(!a.matches(&other), "{other}");
        }
        // The one ambiguity of a pattern is refused by validate.
        let e = params("i", "p_1").validate().unwrap_err().to_string();
        assert!(
            e.contains("prefix") && e.contains("must not end with a digit"),
            "{e}"
        );
        assert!(params("i", "p_1_").validate().is_ok());
    }

    #[test]
    fn removal_takes_only_what_no_live_node_uses() {
        let pid = std::process::id();
        let short = params(&format!("u{pid}a"), &format!("efcrm{pid}_"));
        let long = params(&format!("u{pid}b"), &format!("efcrm{pid}_c_"));
        let same = params(&format!("u{pid}c"), &format!("efcrm{pid}_"));
        let open = |p: &BusParams, node: &str| {
            let bus = Bus::open(p, node, Sizing::default()).unwrap();
            let publisher = bus.msg_publisher::<crate::topics::Health>().unwrap();
            let subscriber = bus.msg_subscriber::<crate::topics::Health>().unwrap();
            (bus, publisher, subscriber)
        };
        let a = open(&short, "unit-a");
        let b = open(&long, "unit-b");
        let files_b = long.files();
        let files_a = short.files();
        assert!(!files_a.is_empty() && !files_b.is_empty());
        assert!(
            files_a.iter().all(|f| !files_b.contains(f)),
            "{files_a:?} {files_b:?}"
        );
        // Every file whose name starts with the short prefix is one of the
        // two: the exact match misses none of iceoryx2's files.
        fn plain(dir: &std::path::Path, prefix: &str, out: &mut Vec<PathBuf>) {
            for e in std::fs::read_dir(dir).into_iter().flatten().flatten() {
                if e.file_type().is_ok_and(|t| t.is_dir()) {
                    plain(&e.path(), prefix, out);
                } else if e.file_name().to_string_lossy().starts_with(prefix) {
                    out.push(e.path());
                }
            }
        }
        let mut all = Vec::new();
        plain(std::path::Path::new("/dev/shm"), &short.prefix, &mut all);
        plain(&short.root_dir(), &short.prefix, &mut all);
        all.sort();
        let mut both: Vec<PathBuf> = files_a.iter().chain(&files_b).cloned().collect();
        both.sort();
        assert_eq!(all, both);
        let c = open(&same, "unit-c");
        drop(a);
        // The short prefix still has a live node (c): nothing of it, and
        // nothing of the long prefix, goes.
        short.remove_files();
        assert!(
            files_b.iter().all(|f| f.exists()),
            "the long prefix lost files"
        );
        let files_c = same.files();
        assert!(!files_c.is_empty());
        drop(c);
        short.remove_files();
        assert!(short.files().is_empty(), "{:?}", short.files());
        assert!(
            files_b.iter().all(|f| f.exists()),
            "the long prefix lost files"
        );
        drop(b);
        long.remove_files();
        assert!(long.files().is_empty(), "{:?}", long.files());
    }
}
