//! The launcher's supervision of its children: each daemon started in its
//! own process group (a terminal's Ctrl-C reaches only the launcher),
//! restarted when it exits (at most [`MAX_RESTARTS`] times within
//! [`RESTART_WINDOW`]; never after exit code 2, a bad configuration, as
//! systemd's `RestartPreventExitStatus=2`), and stopped in reverse start
//! order (SIGTERM, then SIGKILL after [`STOP_GRACE`]). Every change is
//! written to `daemons.state` ([`crate::state`]).

use crate::LaunchError;
use crate::procs::{STOP_GRACE, send_signal};
use crate::state::{EXITED_2, Record, STATE_FILE, log_path, write_state};
use rustix::process::Signal;
use std::collections::VecDeque;
use std::ffi::OsString;
use std::fs::OpenOptions;
use std::io::Write;
use std::os::unix::process::CommandExt;
use std::path::PathBuf;
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

/// Restarts of one daemon allowed within [`RESTART_WINDOW`]; the launcher
/// gives up on a daemon that exits once more.
pub const MAX_RESTARTS: usize = 3;

/// The window over which restarts are counted.
pub const RESTART_WINDOW: Duration = Duration::from_secs(60);

/// One supervised daemon.
#[derive(Debug)]
struct Supervised {
    name: &'static str,
    exe: PathBuf,
    child: Option<Child>,
    /// Times of the restarts within the window.
    recent: VecDeque<Instant>,
    restarts: u32,
    gave_up: bool,
    /// Exited with code 2: not restarted.
    bad_input: bool,
}

/// The launcher's children. Dropping it stops them (also on an error).
#[derive(Debug)]
pub struct Launcher {
    dir: PathBuf,
    args: Vec<OsString>,
    daemons: Vec<Supervised>,
}

impl Launcher {
    /// A launcher of daemons `names` (executables `exes`, in start order),
    /// each run with `args`, its state and logs in `dir`. Nothing starts yet.
    pub fn new(
        dir: PathBuf,
        args: Vec<OsString>,
        names: &[&'static str],
        exes: Vec<PathBuf>,
    ) -> Launcher {
        let daemons = names
            .iter()
            .zip(exes)
            .map(|(&name, exe)| Supervised {
                name,
                exe,
                child: None,
                recent: VecDeque::new(),
                restarts: 0,
                gave_up: false,
                bad_input: false,
            })
            .collect();
        Launcher { dir, args, daemons }
    }

    /// Starts, supervises and at SIGTERM or SIGINT stops the daemons (SIGHUP
    /// is ignored); returns the signal's name.
    pub fn run(&mut self) -> Result<&'static str, LaunchError> {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .map_err(LaunchError::io("starting the launcher's runtime"))?;
        let why = rt.block_on(async {
            use tokio::signal::unix::{SignalKind, signal};
            let sig = |k| signal(k).map_err(LaunchError::io("watching the signals"));
            // Handlers first: a signal during the start-up stops cleanly.
            let mut term = sig(SignalKind::terminate())?;
            let mut int = sig(SignalKind::interrupt())?;
            let mut hup = sig(SignalKind::hangup())?;
            for i in 0..self.daemons.len() {
                self.spawn(i);
            }
            let mut tick = tokio::time::interval(Duration::from_millis(100));
            tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
            loop {
                tokio::select! {
                    _ = term.recv() => break Ok::<_, LaunchError>("SIGTERM"),
                    _ = int.recv() => break Ok("SIGINT"),
                    _ = hup.recv() => tracing::info!("SIGHUP ignored"),
                    _ = tick.tick() => self.check(),
                }
            }
        })?;
        // tokio keeps its handlers installed: another SIGTERM/SIGINT while
        // stopping does not interrupt the ordered stop.
        tracing::info!("{why}: stopping the daemons");
        self.stop_all();
        Ok(why)
    }

    /// Starts daemon `i`; a daemon that cannot be started is given up.
    fn spawn(&mut self, i: usize) {
        let Launcher { dir, args, daemons } = self;
        let d = &mut daemons[i];
        let log_path = log_path(dir, d.name);
        let result = (|| -> std::io::Result<Child> {
            let mut log = OpenOptions::new()
                .create(true)
                .append(true)
                .open(&log_path)?;
            writeln!(
                log,
                "=== efcctl launcher (pid {}): starting {} (restart {}) ===",
                std::process::id(),
                d.name,
                d.restarts
            )?;
            let err = log.try_clone()?;
            Command::new(&d.exe)
                .args(args.iter())
                // Not systemd's to hear: a launcher run from a unit must not
                // have its children notify (or feed) the unit.
                .env_remove(efc_bus::notify::NOTIFY_SOCKET)
                .env_remove(efc_bus::notify::WATCHDOG_USEC)
                .env_remove(efc_bus::notify::WATCHDOG_PID)
                .stdin(Stdio::null())
                .stdout(log)
                .stderr(err)
                .process_group(0)
                .spawn()
        })();
        match result {
            Ok(c) => {
                tracing::info!(daemon = d.name, pid = c.id(), "started");
                d.child = Some(c);
            }
            Err(e) => {
                tracing::error!(
                    daemon = d.name,
                    "cannot start {}: {e}; giving up on it",
                    d.exe.display()
                );
                d.gave_up = true;
            }
        }
        self.save();
    }

    /// Restarts the daemons that exited, within the limits.
    fn check(&mut self) {
        for i in 0..self.daemons.len() {
            let d = &mut self.daemons[i];
            let Some(child) = d.child.as_mut() else {
                continue;
            };
            let pid = child.id();
            let status = match child.try_wait() {
                Ok(Some(s)) => s,
                Ok(None) => continue,
                Err(e) => {
                    tracing::warn!(daemon = d.name, pid, "cannot wait for it: {e}");
                    continue;
                }
            };
            d.child = None;
            let now = Instant::now();
            d.recent.retain(|t| now.duration_since(*t) < RESTART_WINDOW);
            let log = log_path(&self.dir, d.name);
            if status.code() == Some(2) {
                // A bad configuration or input: a restart would fail the
                // same way (systemd's RestartPreventExitStatus=2).
                tracing::error!(
                    daemon = d.name,
                    pid,
                    "exited with code 2 (bad configuration or input); not restarting it (see {})",
                    log.display()
                );
                d.gave_up = true;
                d.bad_input = true;
                self.save();
            } else if d.recent.len() >= MAX_RESTARTS {
                tracing::error!(
                    daemon = d.name,
                    pid,
                    "exited unexpectedly ({status}) after {MAX_RESTARTS} restarts within {} s; \
                     giving up on it (see {})",
                    RESTART_WINDOW.as_secs(),
                    log.display()
                );
                d.gave_up = true;
                self.save();
            } else {
                d.recent.push_back(now);
                d.restarts += 1;
                tracing::warn!(
                    daemon = d.name,
                    pid,
                    "exited unexpectedly ({status}); restarting it ({} of at most {MAX_RESTARTS} \
                     within {} s; see {})",
                    d.recent.len(),
                    RESTART_WINDOW.as_secs(),
                    log.display()
                );
                self.spawn(i);
            }
        }
    }

    /// Stops the running daemons in reverse start order: SIGTERM, then
    /// SIGKILL after [`STOP_GRACE`].
    pub fn stop_all(&mut self) {
        for i in (0..self.daemons.len()).rev() {
            let d = &mut self.daemons[i];
            let Some(mut child) = d.child.take() else {
                continue;
            };
            let (name, pid) = (d.name, child.id());
            match stop_child(name, &mut child) {
                Some(s) if s.success() => tracing::info!(daemon = name, pid, "stopped"),
                Some(s) => tracing::warn!(daemon = name, pid, "stopped ({s})"),
                None => tracing::warn!(daemon = name, pid, "stopped (status unknown)"),
            }
            self.save();
        }
    }

    /// The records of `daemons.state`.
    fn records(&self) -> Vec<Record> {
        self.daemons
            .iter()
            .map(|d| Record {
                name: d.name.to_string(),
                pid: d.child.as_ref().map(Child::id),
                restarts: d.restarts,
                state: if d.child.is_some() {
                    "running"
                } else if d.bad_input {
                    EXITED_2
                } else if d.gave_up {
                    "gave-up"
                } else {
                    "stopped"
                }
                .into(),
            })
            .collect()
    }

    /// Writes `daemons.state`.
    fn save(&self) {
        if let Err(e) = write_state(&self.dir, &self.records()) {
            tracing::warn!("cannot write {}: {e}", self.dir.join(STATE_FILE).display());
        }
    }
}

impl Drop for Launcher {
    fn drop(&mut self) {
        self.stop_all();
    }
}

/// SIGTERM, up to [`STOP_GRACE`] for the child to exit, then SIGKILL.
fn stop_child(name: &str, child: &mut Child) -> Option<ExitStatus> {
    let pid = child.id();
    if let Ok(Some(s)) = child.try_wait() {
        return Some(s);
    }
    tracing::info!(daemon = name, pid, "stopping (SIGTERM)");
    if let Err(e) = send_signal(pid, Signal::TERM) {
        tracing::warn!(daemon = name, pid, "cannot send SIGTERM: {e}");
    }
    let end = Instant::now() + STOP_GRACE;
    loop {
        match child.try_wait() {
            Ok(Some(s)) => return Some(s),
            Ok(None) if Instant::now() < end => std::thread::sleep(Duration::from_millis(20)),
            Ok(None) => {
                tracing::warn!(
                    daemon = name,
                    pid,
                    "still running {} s after SIGTERM; killing it",
                    STOP_GRACE.as_secs()
                );
                let _ = child.kill();
                return child.wait().ok();
            }
            Err(e) => {
                tracing::warn!(daemon = name, pid, "cannot wait for it: {e}");
                let _ = child.kill();
                return child.wait().ok();
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::state::read_state;

    /// A child that exits 2 is not restarted and is recorded `exited-2`; one
    /// that runs is stopped by `stop_all` and recorded `stopped`.
    #[test]
    fn exit_code_2_is_not_restarted_and_stop_all_stops_the_rest() {
        let dir = std::env::temp_dir().join(format!("efc-supervise-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let sh = PathBuf::from("/bin/sh");
        let mut l = Launcher::new(
            dir.clone(),
            vec!["-c".into(), "exit 2".into()],
            &["efc-plant"],
            vec![sh.clone()],
        );
        l.spawn(0);
        let end = Instant::now() + Duration::from_secs(5);
        while l.daemons[0].child.is_some() && Instant::now() < end {
            l.check();
            std::thread::sleep(Duration::from_millis(20));
        }
        assert_eq!(read_state(&dir)[0].state, EXITED_2);
        assert_eq!(l.daemons[0].restarts, 0);
        let mut s = Launcher::new(
            dir.clone(),
            vec!["-c".into(), "sleep 30".into()],
            &["efc-dm"],
            vec![sh],
        );
        s.spawn(0);
        assert_eq!(read_state(&dir)[0].state, "running");
        s.stop_all();
        assert_eq!(read_state(&dir)[0].state, "stopped");
        assert!(
            std::fs::read_to_string(log_path(&dir, "efc-dm"))
                .unwrap()
                .contains("starting efc-dm")
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}
