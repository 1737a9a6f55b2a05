//! Liveness of the daemons of an instance.
//!
//! Every daemon publishes a [`Heartbeat`] on the `health` topic each period
//! ([`HeartbeatSender`]); a [`Monitor`] (the supervisor, the DM writer,
//! `efcctl status`) reports each watched daemon as alive, silent (no
//! heartbeat within its deadline: hung, stopped, overloaded) or dead (its
//! process is gone: iceoryx2 lists its node as dead, or its pid no longer
//! exists). The monitor also removes a dead node's stale resources, so a
//! restarted daemon gets its publisher slots back.

use crate::clock::now_ns;
use crate::endpoint::{Bus, BusError, MsgPublisher, MsgSubscriber};
use crate::schema::{Heartbeat, encode_name};
use crate::topics::Health;
use iceoryx2::node::{DeadNodeView, NodeView};
use iceoryx2::prelude::*;
use std::collections::BTreeMap;
use std::time::{Duration, Instant};

/// The heartbeat periods of efc's daemons, and the deadlines fixed in code.
///
/// A daemon promises a heartbeat every period; a watcher's deadline must
/// span several periods ([`MIN_PERIODS_PER_DEADLINE`]) or the daemon is
/// declared lost between two healthy beats. The periods fixed here are the
/// ones the daemons pass to their [`HeartbeatSender`]; efc-dm's is
/// configured (`[dm] heartbeat_ms`). `efc-config` checks every configured
/// deadline and period against these.
pub mod periods {
    use std::time::Duration;

    /// efc-plant's heartbeat period (it beats between optics updates).
    pub const PLANT: Duration = Duration::from_millis(100);
    /// efc-photodiode's heartbeat period.
    pub const PHOTODIODE: Duration = Duration::from_millis(50);
    /// efc-camera's heartbeat period between exposures (an exposure blocks
    /// its loop: a watcher adds the exposures to its deadline).
    pub const CAMERA: Duration = Duration::from_millis(100);
    /// efc-estimator's heartbeat period.
    pub const ESTIMATOR: Duration = Duration::from_millis(50);
    /// efc-controller's heartbeat period.
    pub const CONTROLLER: Duration = Duration::from_millis(50);
    /// efc-supervisor's heartbeat period.
    pub const SUPERVISOR: Duration = Duration::from_millis(50);
    /// efc-recorder's heartbeat period.
    pub const RECORDER: Duration = Duration::from_millis(100);

    /// The deadline efc-supervisor applies to the daemons the loop needs
    /// (efc-dm among them), `efcctl up` to every daemon it starts and
    /// `efcctl run` to the supervisor.
    pub const SUPERVISOR_DEADLINE: Duration = Duration::from_millis(1000);

    /// The fewest heartbeat periods a deadline may span (dimensionless): a
    /// shorter deadline declares a healthy daemon lost at the first late beat.
    pub const MIN_PERIODS_PER_DEADLINE: u32 = 3;

    /// The daemon that owns the DM, whose period is `[dm] heartbeat_ms`.
    pub const DM_WRITER: &str = "efc-dm";

    /// Every daemon with a period fixed in code, by node name.
    pub const FIXED: [(&str, Duration); 7] = [
        ("efc-plant", PLANT),
        ("efc-photodiode", PHOTODIODE),
        ("efc-camera", CAMERA),
        ("efc-estimator", ESTIMATOR),
        ("efc-controller", CONTROLLER),
        ("efc-supervisor", SUPERVISOR),
        ("efc-recorder", RECORDER),
    ];

    /// The fixed heartbeat period of daemon `name`; `None` for efc-dm (see
    /// [`DM_WRITER`]) and for a name that is no efc daemon.
    pub fn fixed(name: &str) -> Option<Duration> {
        FIXED.iter().find(|(n, _)| *n == name).map(|&(_, p)| p)
    }
}

/// Publishes this daemon's heartbeat, and tells systemd about it when the
/// daemon runs as a `Type=notify` service ([`crate::notify`]).
///
/// The first heartbeat that reaches the bus sends `READY=1`: a daemon beats
/// from its main loop, after it opened all its bus services, so systemd's
/// "started" means "services open". The following heartbeats feed the
/// watchdog (`WatchdogSec=`), so a hung loop is a watchdog failure. Dropping
/// the sender sends `STOPPING=1`. Without `NOTIFY_SOCKET` only the bus hears.
pub struct HeartbeatSender {
    publisher: MsgPublisher<Health>,
    seq: u64,
    last: Option<Instant>,
    name: [u8; crate::schema::NAME_LEN],
    period: Duration,
    config_sha256: [u8; 32],
    systemd: crate::notify::ServiceNotifier,
}

impl HeartbeatSender {
    /// A heartbeat for the bus's node, promised every `period`.
    pub fn new(bus: &Bus, period: Duration) -> Result<Self, BusError> {
        Ok(HeartbeatSender {
            publisher: bus.msg_publisher::<Health>()?,
            seq: 0,
            last: None,
            name: encode_name(bus.name()),
            period,
            config_sha256: [0; 32],
            systemd: crate::notify::ServiceNotifier::from_env(),
        })
    }

    /// States `digest` (the SHA-256 of the configuration file this daemon
    /// runs with) in every heartbeat from now on ([`Heartbeat::config_sha256`]).
    pub fn with_config_sha256(mut self, digest: [u8; 32]) -> Self {
        self.config_sha256 = digest;
        self
    }

    /// The promised period.
    pub fn period(&self) -> Duration {
        self.period
    }

    /// Publishes one heartbeat with the daemon's `state` (0 running, 1
    /// degraded, 2 faulted); then, under systemd, `READY=1` the first time
    /// and `WATCHDOG=1` (a failure to notify systemd is logged, not returned).
    pub fn beat(&mut self, state: u32) -> Result<(), BusError> {
        let hb = Heartbeat {
            seq: self.seq,
            t_write_ns: now_ns(),
            period_ns: self.period.as_nanos() as u64,
            name: self.name,
            state,
            pid: std::process::id(),
            config_sha256: self.config_sha256,
        };
        self.publisher.send(&hb)?;
        self.seq += 1;
        self.last = Some(Instant::now());
        self.systemd.beat(state, self.period);
        Ok(())
    }

    /// Beats only if half a period passed since the last heartbeat (or
    /// none was sent); returns whether it beat. For a loop that beats
    /// around every unit of work: the promise is kept without a send (and
    /// its notifications) on the hot path each time.
    pub fn beat_if_due(&mut self, state: u32) -> Result<bool, BusError> {
        if self.last.is_some_and(|t| t.elapsed() < self.period / 2) {
            return Ok(false);
        }
        self.beat(state)?;
        Ok(true)
    }
}

impl Drop for HeartbeatSender {
    fn drop(&mut self) {
        self.systemd.stopping();
    }
}

/// How old heartbeat `hb` is at `now_ns` (`CLOCK_MONOTONIC` [ns]); a
/// stamp from the future (it cannot be, on one clock) counts as fresh.
fn beat_age(now_ns: u64, hb: &Heartbeat) -> Duration {
    Duration::from_nanos(now_ns.saturating_sub(hb.t_write_ns))
}

/// What the monitor knows of a daemon.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Liveness {
    /// No heartbeat seen yet.
    Unknown,
    /// Heartbeats arrive within the deadline.
    Alive,
    /// The last heartbeat is older than the deadline.
    Silent,
    /// The process is gone.
    Dead,
}

impl Liveness {
    /// The word `efcctl status` prints (the bad states in capitals).
    pub fn label(self) -> &'static str {
        match self {
            Liveness::Alive => "alive",
            Liveness::Silent => "SILENT",
            Liveness::Dead => "DEAD",
            Liveness::Unknown => "unknown",
        }
    }

    /// What the state means, for a log line or an error message.
    pub fn meaning(self) -> &'static str {
        match self {
            Liveness::Alive => "alive",
            Liveness::Silent => "heartbeat overdue",
            Liveness::Dead => "process gone",
            Liveness::Unknown => "no heartbeat heard yet",
        }
    }
}

/// The health of one daemon.
#[derive(Debug, Clone, PartialEq)]
pub struct DaemonHealth {
    /// Daemon (node) name.
    pub name: String,
    /// Alive, silent, dead or unknown.
    pub liveness: Liveness,
    /// Age of the last heartbeat: now minus its `t_write_ns` (one
    /// `CLOCK_MONOTONIC` for every process), so a beat that waited in the
    /// monitor's queue is as old as it is, not as old as its receipt.
    pub age: Option<Duration>,
    /// The deadline applied.
    pub deadline: Duration,
    /// The last heartbeat.
    pub last: Option<Heartbeat>,
    /// Times the daemon restarted (its heartbeat sequence went back).
    pub restarts: u32,
}

#[derive(Debug)]
struct Entry {
    deadline: Duration,
    last: Option<Heartbeat>,
    dead_at: Option<Instant>,
    restarts: u32,
}

/// Watches the heartbeats and nodes of an instance.
pub struct Monitor {
    sub: MsgSubscriber<Health>,
    config: Config,
    entries: BTreeMap<String, Entry>,
    /// When the iceoryx2 nodes were last listed.
    last_list: Option<Instant>,
}

/// How often [`Monitor::poll`] lists the iceoryx2 nodes while every
/// heartbeat is on time and every daemon's pid exists. A listing reads and
/// parses every node's details (≈ 5 M instructions with the loop's nine
/// nodes, measured with callgrind: 1–2 ms in which the monitoring daemon —
/// the DM writer, the supervisor — does nothing else). A dead daemon is
/// seen at once by its pid (`/proc/<pid>`, a stat per daemon on every
/// poll), and that triggers a listing to clean up its resources; this
/// period only bounds how long the stale resources of a node nobody
/// watched can stay.
const LIST_EVERY: Duration = Duration::from_secs(10);

impl Monitor {
    /// A monitor on the bus's instance. Daemons that send heartbeats
    /// without being watched are added with a deadline of three periods.
    pub fn new(bus: &Bus) -> Result<Self, BusError> {
        Ok(Monitor {
            sub: bus.msg_subscriber::<Health>()?,
            config: bus.node().config().clone(),
            entries: BTreeMap::new(),
            last_list: None,
        })
    }

    /// Watches daemon `name`: silent when no heartbeat came for `deadline`.
    pub fn watch(&mut self, name: &str, deadline: Duration) {
        self.entries
            .entry(name.to_string())
            .and_modify(|e| e.deadline = deadline)
            .or_insert(Entry {
                deadline,
                last: None,
                dead_at: None,
                restarts: 0,
            });
    }

    /// Blocks until a heartbeat arrives or `timeout` passes.
    pub fn wait(&self, timeout: Duration) -> Result<bool, BusError> {
        self.sub.wait(timeout)
    }

    /// Waits (tokio) for the next heartbeat.
    pub async fn ready(&mut self) -> Result<(), BusError> {
        self.sub.ready().await
    }

    /// Takes in the pending heartbeats, checks for dead nodes (cleaning up
    /// their resources), and returns the health of every known daemon.
    pub fn poll(&mut self) -> Result<Vec<DaemonHealth>, BusError> {
        let now = Instant::now();
        while let Some(hb) = self.sub.receive()? {
            let name = hb.name_str();
            let e = self.entries.entry(name).or_insert(Entry {
                deadline: Duration::from_nanos(hb.period_ns.saturating_mul(3)),
                last: None,
                dead_at: None,
                restarts: 0,
            });
            if let Some(prev) = &e.last
                && (hb.seq < prev.seq || hb.pid != prev.pid)
            {
                e.restarts += 1;
            }
            e.last = Some(hb);
            e.dead_at = None;
        }
        self.check_dead(now);
        Ok(self.report())
    }

    fn check_dead(&mut self, now: Instant) {
        let now_ns = now_ns();
        let overdue = self.entries.values().any(|e| {
            e.dead_at.is_none() && e.last.is_some_and(|hb| beat_age(now_ns, &hb) > e.deadline)
        });
        let due = self
            .last_list
            .is_none_or(|t| now.duration_since(t) >= LIST_EVERY);
        // A heartbeat's pid that no longer exists is dead (this also covers
        // nodes already cleaned up by another process).
        let mut newly_dead = false;
        for e in self.entries.values_mut() {
            if e.dead_at.is_none()
                && let Some(hb) = &e.last
                && !std::path::Path::new(&format!("/proc/{}", hb.pid)).exists()
            {
                e.dead_at = Some(now);
                newly_dead = true;
            }
        }
        if overdue || due || newly_dead {
            self.last_list = Some(now);
            self.list_dead(now);
        }
    }

    /// Lists the instance's nodes: marks the dead ones and removes their
    /// stale resources.
    fn list_dead(&mut self, now: Instant) {
        let mut dead: Vec<(String, DeadNodeView<ipc::Service>)> = Vec::new();
        let _ = Node::<ipc::Service>::list(&self.config, |state| {
            if let NodeState::Dead(view) = state
                && let Some(d) = view.details()
            {
                dead.push((d.name().as_str().to_string(), view));
            }
            CallbackProgression::Continue
        });
        for (name, view) in dead {
            if let Some(e) = self.entries.get_mut(&name)
                && e.dead_at.is_none()
            {
                e.dead_at = Some(now);
            }
            if let Err(err) = view.try_remove_stale_resources() {
                tracing::debug!(node = %name, ?err, "stale resources of a dead node not removed yet");
            } else {
                tracing::info!(node = %name, "removed the stale resources of a dead node");
            }
        }
    }

    fn report(&self) -> Vec<DaemonHealth> {
        let now_ns = now_ns();
        self.entries
            .iter()
            .map(|(name, e)| {
                let age = e.last.as_ref().map(|hb| beat_age(now_ns, hb));
                let liveness = if e.dead_at.is_some() {
                    Liveness::Dead
                } else {
                    match age {
                        None => Liveness::Unknown,
                        Some(a) if a > e.deadline => Liveness::Silent,
                        Some(_) => Liveness::Alive,
                    }
                };
                DaemonHealth {
                    name: name.clone(),
                    liveness,
                    age,
                    deadline: e.deadline,
                    last: e.last,
                    restarts: e.restarts,
                }
            })
            .collect()
    }
}
