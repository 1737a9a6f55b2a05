//! A minimal client of systemd's service notification protocol
//! (`sd_notify(3)`), in std only.
//!
//! A service of `Type=notify` finds the address of systemd's notification
//! socket in `NOTIFY_SOCKET`: a filesystem path (`/run/systemd/notify`) or,
//! starting with `@`, a name in Linux's abstract socket namespace. Each
//! notification is one datagram of newline-separated `KEY=VALUE`
//! assignments: `READY=1` (start-up finished), `WATCHDOG=1` (keep-alive),
//! `STOPPING=1`, `STATUS=…` (free text for `systemctl status`). Without
//! `NOTIFY_SOCKET` (not started by systemd) every call is a no-op.
//!
//! `WATCHDOG_USEC` holds the watchdog interval when the unit has
//! `WatchdogSec=`; `WATCHDOG_PID`, when set, names the process it is meant
//! for (a child that inherited the variable must not feed it).
//!
//! The daemons do not call this module directly: [`crate::HeartbeatSender`]
//! sends `READY=1` with its first heartbeat and feeds the watchdog with the
//! following ones.

use std::ffi::{OsStr, OsString};
use std::os::linux::net::SocketAddrExt;
use std::os::unix::ffi::OsStrExt;
use std::os::unix::net::{SocketAddr, UnixDatagram};
use std::time::Duration;

/// The variable that holds the notification socket's address.
pub const NOTIFY_SOCKET: &str = "NOTIFY_SOCKET";

/// The variable that holds the watchdog interval [µs].
pub const WATCHDOG_USEC: &str = "WATCHDOG_USEC";

/// The variable that names the process the watchdog is meant for.
pub const WATCHDOG_PID: &str = "WATCHDOG_PID";

/// Errors of the notification client.
#[derive(Debug, thiserror::Error)]
pub enum NotifyError {
    /// `NOTIFY_SOCKET` holds an address this client does not speak.
    #[error("NOTIFY_SOCKET={value:?} is not a socket path or an abstract name (@…): {reason}")]
    BadAddress {
        /// The variable's value.
        value: String,
        /// Why it is refused.
        reason: String,
    },
    /// The socket could not be created or the datagram not sent.
    #[error("cannot notify systemd on {socket}: {source}")]
    Send {
        /// The socket's address as given.
        socket: String,
        /// The system's error.
        source: std::io::Error,
    },
    /// A notification that would carry a newline inside a value.
    #[error("notification {0:?} is not KEY=VALUE lines")]
    Malformed(String),
}

/// A connection to systemd's notification socket.
#[derive(Debug)]
pub struct Notifier {
    socket: UnixDatagram,
    addr: SocketAddr,
    shown: String,
}

impl Notifier {
    /// The notifier of this process: `None` when `NOTIFY_SOCKET` is unset
    /// or empty (not run by systemd, or a unit without notifications).
    pub fn from_env() -> Result<Option<Notifier>, NotifyError> {
        match std::env::var_os(NOTIFY_SOCKET) {
            Some(v) if !v.is_empty() => Notifier::connect(&v).map(Some),
            _ => Ok(None),
        }
    }

    /// A notifier sending to `address`: a socket path, or `@name` for an
    /// abstract socket.
    pub fn connect(address: &OsStr) -> Result<Notifier, NotifyError> {
        let shown = address.to_string_lossy().into_owned();
        let bad = |reason: String| NotifyError::BadAddress {
            value: shown.clone(),
            reason,
        };
        let bytes = address.as_bytes();
        let addr = match bytes.first() {
            Some(b'@') => {
                SocketAddr::from_abstract_name(&bytes[1..]).map_err(|e| bad(e.to_string()))?
            }
            Some(b'/') => SocketAddr::from_pathname(address).map_err(|e| bad(e.to_string()))?,
            _ => return Err(bad("neither an absolute path nor @name".into())),
        };
        let socket = UnixDatagram::unbound().map_err(|source| NotifyError::Send {
            socket: shown.clone(),
            source,
        })?;
        Ok(Notifier {
            socket,
            addr,
            shown,
        })
    }

    /// Sends one notification: newline-separated `KEY=VALUE` assignments.
    pub fn send(&self, state: &str) -> Result<(), NotifyError> {
        if state.is_empty() || !state.lines().all(|l| l.contains('=')) {
            return Err(NotifyError::Malformed(state.into()));
        }
        self.socket
            .send_to_addr(state.as_bytes(), &self.addr)
            .map(|_| ())
            .map_err(|source| NotifyError::Send {
                socket: self.shown.clone(),
                source,
            })
    }

    /// The address as given in `NOTIFY_SOCKET`.
    pub fn address(&self) -> &str {
        &self.shown
    }
}

/// Sends `state` to systemd when this process has a notification socket;
/// returns whether it was sent (false: no `NOTIFY_SOCKET`).
pub fn notify(state: &str) -> Result<bool, NotifyError> {
    notify_to(std::env::var_os(NOTIFY_SOCKET).as_deref(), state)
}

/// [`notify`] with the socket's address given (`None` or empty: no-op).
pub fn notify_to(socket: Option<&OsStr>, state: &str) -> Result<bool, NotifyError> {
    match socket {
        Some(s) if !s.is_empty() => Notifier::connect(s)?.send(state).map(|()| true),
        _ => Ok(false),
    }
}

/// `READY=1`: the service finished starting.
pub fn ready() -> Result<bool, NotifyError> {
    notify("READY=1")
}

/// `WATCHDOG=1`: the service is alive.
pub fn watchdog() -> Result<bool, NotifyError> {
    notify("WATCHDOG=1")
}

/// `STOPPING=1`: the service is shutting down.
pub fn stopping() -> Result<bool, NotifyError> {
    notify("STOPPING=1")
}

/// `STATUS=text` (newlines become spaces: one assignment).
pub fn status(text: &str) -> Result<bool, NotifyError> {
    notify(&status_line(text))
}

/// The `STATUS=` assignment of `text`, on one line.
pub fn status_line(text: &str) -> String {
    format!("STATUS={}", text.replace(['\n', '\r'], " "))
}

/// The watchdog interval systemd expects of this process (`WATCHDOG_USEC`,
/// when `WATCHDOG_PID` is unset or this process's pid); `None` without a
/// watchdog.
pub fn watchdog_interval() -> Option<Duration> {
    let get = |k: &str| std::env::var_os(k).map(OsString::into_string);
    let usec = get(WATCHDOG_USEC).and_then(Result::ok);
    let pid = get(WATCHDOG_PID).and_then(Result::ok);
    watchdog_interval_from(usec.as_deref(), pid.as_deref(), std::process::id())
}

/// [`watchdog_interval`] from the variables' values and this process's pid:
/// `None` when `usec` is missing, not a positive number, or the watchdog
/// belongs to another process (or `WATCHDOG_PID` is not a pid).
pub fn watchdog_interval_from(
    usec: Option<&str>,
    watchdog_pid: Option<&str>,
    my_pid: u32,
) -> Option<Duration> {
    if let Some(p) = watchdog_pid {
        match p.trim().parse::<u32>() {
            Ok(p) if p == my_pid => {}
            _ => return None,
        }
    }
    match usec?.trim().parse::<u64>() {
        Ok(us) if us > 0 => Some(Duration::from_micros(us)),
        _ => None,
    }
}

/// What a daemon's heartbeats tell systemd: `READY=1` (with a `STATUS=`)
/// on the first, `WATCHDOG=1` on the following ones, a new `STATUS=` when
/// the daemon's state changes, `STOPPING=1` at the end. A no-op without a
/// notification socket.
///
/// The watchdog is fed at most every tenth of its interval (`WatchdogSec=3`:
/// every 300 ms), not on every 50 ms heartbeat: a hung loop stops feeding it
/// all the same, and systemd is not sent twenty datagrams a second per daemon.
#[derive(Debug)]
pub struct ServiceNotifier {
    notifier: Option<Notifier>,
    watchdog: Option<Duration>,
    ready: bool,
    last_feed: Option<std::time::Instant>,
    state: Option<u32>,
    warned: bool,
}

impl ServiceNotifier {
    /// The notifier of this process (from `NOTIFY_SOCKET`, `WATCHDOG_USEC`
    /// and `WATCHDOG_PID`); an unusable `NOTIFY_SOCKET` is logged and
    /// ignored (systemd then sees no `READY=1` and fails the start).
    pub fn from_env() -> ServiceNotifier {
        let notifier = Notifier::from_env().unwrap_or_else(|e| {
            tracing::error!("{e}: systemd will not hear of this daemon");
            None
        });
        ServiceNotifier::new(notifier, watchdog_interval())
    }

    /// A notifier on `notifier` (`None`: no-op) with the watchdog interval
    /// `watchdog` (`None`: no watchdog to feed).
    pub fn new(notifier: Option<Notifier>, watchdog: Option<Duration>) -> ServiceNotifier {
        ServiceNotifier {
            notifier,
            watchdog,
            ready: false,
            last_feed: None,
            state: None,
            warned: false,
        }
    }

    /// Whether `READY=1` was sent.
    pub fn is_ready(&self) -> bool {
        self.ready
    }

    /// The notification for a heartbeat with daemon state `state` (0
    /// running, 1 degraded, 2 faulted) sent at `now`, if one is due.
    fn due(&self, state: u32, period: Duration, now: std::time::Instant) -> Option<String> {
        let mut lines = Vec::new();
        if !self.ready {
            lines.push("READY=1".to_string());
        }
        let feed = self.watchdog.is_some_and(|w| {
            self.last_feed
                .is_none_or(|t| now.saturating_duration_since(t) >= w / 10)
        });
        if feed {
            lines.push("WATCHDOG=1".into());
        }
        if self.state != Some(state) {
            let what = match state {
                0 => "running",
                1 => "degraded",
                2 => "faulted",
                _ => "state unknown",
            };
            lines.push(status_line(&format!(
                "{what}; bus services open, heartbeat every {} ms",
                period.as_millis()
            )));
        }
        (!lines.is_empty()).then(|| lines.join("\n"))
    }

    /// Tells systemd of one heartbeat (sent on the bus) with daemon state
    /// `state`, promised every `period`. A failure is logged once and
    /// retried with the next heartbeat.
    pub fn beat(&mut self, state: u32, period: Duration) {
        let Some(n) = &self.notifier else { return };
        let now = std::time::Instant::now();
        let Some(msg) = self.due(state, period, now) else {
            return;
        };
        match n.send(&msg) {
            Ok(()) => {
                self.ready = true;
                if msg.contains("WATCHDOG=1") {
                    self.last_feed = Some(now);
                }
                self.state = Some(state);
            }
            Err(e) if !self.warned => {
                self.warned = true;
                tracing::warn!("{e} (retried with each heartbeat; logged once)");
            }
            Err(_) => {}
        }
    }

    /// `STOPPING=1`, when `READY=1` was sent.
    pub fn stopping(&mut self) {
        if let (true, Some(n)) = (self.ready, &self.notifier)
            && let Err(e) = n.send("STOPPING=1")
        {
            tracing::debug!("{e}");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::PathBuf;

    /// A temporary directory removed on drop.
    struct TempDir(PathBuf);

    impl TempDir {
        fn new(tag: &str) -> TempDir {
            let d = std::env::temp_dir().join(format!(
                "efc-notify-{tag}-{}-{:?}",
                std::process::id(),
                std::thread::current().id()
            ));
            let _ = std::fs::remove_dir_all(&d);
            std::fs::create_dir_all(&d).unwrap();
            TempDir(d)
        }
    }

    impl Drop for TempDir {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }

    fn receive(sock: &UnixDatagram) -> String {
        sock.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        let mut buf = [0u8; 4096];
        let n = sock.recv(&mut buf).expect("a notification within 5 s");
        String::from_utf8(buf[..n].to_vec()).unwrap()
    }

    #[test]
    fn notifications_reach_a_socket_in_the_filesystem() {
        let dir = TempDir::new("path");
        let path = dir.0.join("notify");
        let server = UnixDatagram::bind(&path).unwrap();
        let sent = notify_to(Some(path.as_os_str()), "READY=1\nSTATUS=services open").unwrap();
        assert!(sent);
        assert_eq!(receive(&server), "READY=1\nSTATUS=services open");
        let n = Notifier::connect(path.as_os_str()).unwrap();
        n.send("WATCHDOG=1").unwrap();
        n.send("STOPPING=1").unwrap();
        assert_eq!(receive(&server), "WATCHDOG=1");
        assert_eq!(receive(&server), "STOPPING=1");
        assert_eq!(n.address(), path.to_str().unwrap());
    }

    #[test]
    fn notifications_reach_an_abstract_socket() {
        let name = format!("efc-notify-test-{}", std::process::id());
        let addr = SocketAddr::from_abstract_name(name.as_bytes()).unwrap();
        let server = UnixDatagram::bind_addr(&addr).unwrap();
        let at = OsString::from(format!("@{name}"));
        assert!(notify_to(Some(&at), "WATCHDOG=1").unwrap());
        assert_eq!(receive(&server), "WATCHDOG=1");
    }

    #[test]
    fn without_a_socket_nothing_is_sent() {
        assert!(!notify_to(None, "READY=1").unwrap());
        assert!(!notify_to(Some(OsStr::new("")), "READY=1").unwrap());
    }

    #[test]
    fn a_missing_socket_and_a_bad_address_are_errors() {
        let dir = TempDir::new("missing");
        let path = dir.0.join("nobody-listens");
        let e = notify_to(Some(path.as_os_str()), "READY=1").unwrap_err();
        assert!(matches!(e, NotifyError::Send { .. }), "{e}");
        assert!(e.to_string().contains("nobody-listens"), "{e}");
        let e = Notifier::connect(OsStr::new("relative/socket")).unwrap_err();
        assert!(matches!(e, NotifyError::BadAddress { .. }), "{e}");
        let e = Notifier::connect(OsStr::new("vsock:2:1234")).unwrap_err();
        assert!(matches!(e, NotifyError::BadAddress { .. }), "{e}");
    }

    #[test]
    fn malformed_notifications_are_refused_before_sending() {
        let dir = TempDir::new("malformed");
        let path = dir.0.join("notify");
        let _server = UnixDatagram::bind(&path).unwrap();
        let n = Notifier::connect(path.as_os_str()).unwrap();
        assert!(matches!(n.send(""), Err(NotifyError::Malformed(_))));
        assert!(matches!(
            n.send("STATUS=a\nno assignment"),
            Err(NotifyError::Malformed(_))
        ));
        assert_eq!(status_line("two\nlines"), "STATUS=two lines");
    }

    #[test]
    fn the_watchdog_interval_respects_its_pid() {
        let s = Some;
        assert_eq!(
            watchdog_interval_from(s("3000000"), None, 42),
            Some(Duration::from_secs(3))
        );
        assert_eq!(
            watchdog_interval_from(s("3000000"), s("42"), 42),
            Some(Duration::from_secs(3))
        );
        assert_eq!(watchdog_interval_from(s("3000000"), s("41"), 42), None);
        assert_eq!(watchdog_interval_from(s("3000000"), s("x"), 42), None);
        assert_eq!(watchdog_interval_from(None, s("42"), 42), None);
        assert_eq!(watchdog_interval_from(s("0"), None, 42), None);
        assert_eq!(watchdog_interval_from(s("soon"), None, 42), None);
    }
    #[test]
    fn heartbeats_send_ready_once_then_feed_the_watchdog_and_report_state_changes() {
        let dir = TempDir::new("service");
        let path = dir.0.join("notify");
        let server = UnixDatagram::bind(&path).unwrap();
        server.set_nonblocking(true).unwrap();
        let pending = |server: &UnixDatagram| {
            let mut v = Vec::new();
            let mut buf = [0u8; 4096];
            while let Ok(n) = server.recv(&mut buf) {
                v.push(String::from_utf8(buf[..n].to_vec()).unwrap());
            }
            v
        };
        let period = Duration::from_millis(50);
        let watchdog = Duration::from_millis(500);
        let n = Notifier::connect(path.as_os_str()).unwrap();
        let mut s = ServiceNotifier::new(Some(n), Some(watchdog));
        assert!(!s.is_ready());
        s.beat(0, period);
        assert!(s.is_ready());
        assert_eq!(
            pending(&server),
            ["READY=1\nWATCHDOG=1\nSTATUS=running; bus services open, heartbeat every 50 ms"]
        );
        // Within a tenth of the interval: nothing new to say.
        s.beat(0, period);
        assert_eq!(pending(&server), Vec::<String>::new());
        std::thread::sleep(watchdog / 10);
        s.beat(0, period);
        assert_eq!(pending(&server), ["WATCHDOG=1"]);
        s.beat(1, period);
        assert_eq!(
            pending(&server),
            ["STATUS=degraded; bus services open, heartbeat every 50 ms"]
        );
        s.stopping();
        assert_eq!(pending(&server), ["STOPPING=1"]);
    }

    #[test]
    fn a_heartbeat_sends_ready_only_once_it_reached_systemd() {
        let dir = TempDir::new("late");
        let path = dir.0.join("notify");
        let n = Notifier::connect(path.as_os_str()).unwrap();
        let mut s = ServiceNotifier::new(Some(n), None);
        s.beat(0, Duration::from_millis(50));
        assert!(!s.is_ready(), "nobody listened: not ready yet");
        let server = UnixDatagram::bind(&path).unwrap();
        s.beat(0, Duration::from_millis(50));
        assert!(s.is_ready());
        assert_eq!(
            receive(&server),
            "READY=1\nSTATUS=running; bus services open, heartbeat every 50 ms"
        );
        // Without a watchdog and without news, later beats send nothing.
        s.beat(0, Duration::from_millis(50));
        server.set_nonblocking(true).unwrap();
        assert!(server.recv(&mut [0u8; 64]).is_err());
        // And without a socket, nothing at all.
        let mut off = ServiceNotifier::new(None, Some(Duration::from_secs(1)));
        off.beat(0, Duration::from_millis(50));
        off.stopping();
        assert!(!off.is_ready());
    }
}
