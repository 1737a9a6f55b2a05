//! The launcher's state in an instance's state directory: `launcher.pid`
//! ([`PidFile`]), `daemons.state` (one [`Record`] per daemon: pid, restarts,
//! state), one `<daemon>.log` per daemon and `launcher.log`. `status` and
//! `down` read it, also after the launcher died ([`orphans`]).

use crate::LaunchError;
use crate::procs::{is_daemon, is_launcher};
use efc_bus::roster::Daemon;
use std::fs;
use std::path::{Path, PathBuf};

/// The launcher's pid file.
pub const PID_FILE: &str = "launcher.pid";
/// The daemons' states.
pub const STATE_FILE: &str = "daemons.state";
/// The launcher's own log.
pub const LAUNCHER_LOG: &str = "launcher.log";
/// The state of a daemon in `daemons.state` that exited with code 2.
pub const EXITED_2: &str = "exited-2";

/// One daemon's line of `daemons.state`.
#[derive(Debug, Clone, PartialEq)]
pub struct Record {
    /// The daemon (`efc-dm`).
    pub name: String,
    /// Its process, while it runs.
    pub pid: Option<u32>,
    /// Times the launcher restarted it.
    pub restarts: u32,
    /// `running`, `stopped`, `gave-up` or [`EXITED_2`].
    pub state: String,
}

/// The log file of daemon `name` in state directory `dir`.
pub fn log_path(dir: &Path, name: &str) -> PathBuf {
    dir.join(format!("{name}.log"))
}

/// The records of `daemons.state` in `dir` (none without the file).
pub fn read_state(dir: &Path) -> Vec<Record> {
    let Ok(text) = fs::read_to_string(dir.join(STATE_FILE)) else {
        return Vec::new();
    };
    text.lines()
        .filter_map(|l| {
            let mut f = l.split_whitespace();
            Some(Record {
                name: f.next()?.to_string(),
                pid: f.next()?.parse().ok(),
                restarts: f.next()?.parse().ok()?,
                state: f.next()?.to_string(),
            })
        })
        .collect()
}

/// Writes `records` as `daemons.state` in `dir` (through a renamed
/// temporary file: a reader sees the old or the new file, whole).
pub fn write_state(dir: &Path, records: &[Record]) -> std::io::Result<()> {
    let tmp = dir.join(format!("{STATE_FILE}.tmp"));
    let mut text = String::new();
    for r in records {
        let pid = r.pid.map_or("-".to_string(), |p| p.to_string());
        text.push_str(&format!("{} {pid} {} {}\n", r.name, r.restarts, r.state));
    }
    fs::write(&tmp, text)?;
    fs::rename(&tmp, dir.join(STATE_FILE))
}

/// The pid of the instance's running launcher, from its pid file in `dir`.
pub fn running_launcher(dir: &Path) -> Option<u32> {
    let pid: u32 = fs::read_to_string(dir.join(PID_FILE))
        .ok()?
        .trim()
        .parse()
        .ok()?;
    is_launcher(pid).then_some(pid)
}

/// Daemons of a previous launcher still running (pids from `daemons.state`),
/// in stop order. Only meaningful when no launcher is running.
pub fn orphans(dir: &Path) -> Vec<(String, u32)> {
    let mut v: Vec<(String, u32)> = read_state(dir)
        .into_iter()
        .filter_map(|r| {
            r.pid
                .filter(|&p| is_daemon(p, &r.name))
                .map(|p| (r.name, p))
        })
        .collect();
    v.sort_by_key(|(n, _)| std::cmp::Reverse(Daemon::from_name(n).map(Daemon::start_rank)));
    v
}

/// What `status` and `run` say when the launcher of `instance` (state in
/// `dir`) is gone while its daemons run.
pub fn launcher_gone(instance: &str, dir: &Path) -> String {
    let pid = fs::read_to_string(dir.join(PID_FILE))
        .ok()
        .and_then(|s| s.trim().parse::<u32>().ok())
        .map_or(String::new(), |p| format!(" (pid {p})"));
    format!(
        "launcher: GONE{pid}, instance {instance}: it was killed or crashed, so a daemon that \
         exits is no longer restarted; `efcctl down` stops the daemons in order, `efcctl up` \
         then starts a supervised instance"
    )
}

/// The refusal to start while daemons `left` of a previous launcher of
/// `instance` run.
pub fn orphan_error(instance: &str, left: &[(String, u32)]) -> LaunchError {
    let list: Vec<String> = left.iter().map(|(n, p)| format!("{n} (pid {p})")).collect();
    LaunchError::Input(format!(
        "daemons of a previous launcher of instance {instance} are still running: {}; \
         `efcctl down` stops them",
        list.join(", ")
    ))
}

/// The last `n` lines of a file, for error messages (empty if unreadable).
pub fn tail(path: &Path, n: usize) -> String {
    let text = fs::read_to_string(path).unwrap_or_default();
    let lines: Vec<&str> = text.lines().collect();
    lines[lines.len().saturating_sub(n)..].join("\n")
}

/// The launcher's pid file, removed when dropped.
#[derive(Debug)]
pub struct PidFile(PathBuf);

impl PidFile {
    /// Creates `launcher.pid` in `dir` atomically (complete or absent),
    /// replacing a stale one; [`LaunchError::Input`] if a launcher runs.
    pub fn acquire(dir: &Path) -> Result<PidFile, LaunchError> {
        let path = dir.join(PID_FILE);
        let me = std::process::id();
        let tmp = dir.join(format!("{PID_FILE}.{me}"));
        fs::write(&tmp, format!("{me}\n"))
            .map_err(LaunchError::io(format!("writing {}", tmp.display())))?;
        let result = (|| {
            for _ in 0..3 {
                match fs::hard_link(&tmp, &path) {
                    Ok(()) => return Ok(PidFile(path.clone())),
                    Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
                        if let Some(pid) = running_launcher(dir) {
                            return Err(LaunchError::Input(format!(
                                "a launcher of this instance is already running (pid {pid}, pid file {})",
                                path.display()
                            )));
                        }
                        tracing::info!("removing the stale pid file {}", path.display());
                        let _ = fs::remove_file(&path);
                    }
                    Err(e) => {
                        return Err(LaunchError::io(format!("creating {}", path.display()))(e));
                    }
                }
            }
            Err(LaunchError::Failed(format!(
                "cannot create {}",
                path.display()
            )))
        })();
        let _ = fs::remove_file(&tmp);
        result
    }
}

impl Drop for PidFile {
    fn drop(&mut self) {
        let ours =
            fs::read_to_string(&self.0).is_ok_and(|s| s.trim() == std::process::id().to_string());
        if ours {
            let _ = fs::remove_file(&self.0);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_dir as temp;

    #[test]
    fn the_state_file_round_trips() {
        let dir = temp("state");
        let r = vec![
            Record {
                name: "efc-plant".into(),
                pid: Some(12),
                restarts: 1,
                state: "running".into(),
            },
            Record {
                name: "efc-dm".into(),
                pid: None,
                restarts: 3,
                state: "gave-up".into(),
            },
        ];
        write_state(&dir, &r).unwrap();
        assert_eq!(read_state(&dir), r);
        // Pid 12 is no efc-plant: no orphans.
        assert!(orphans(&dir).is_empty());
        fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn the_pid_file_is_ours_until_dropped_and_a_stale_one_is_replaced() {
        let dir = temp("pid");
        fs::write(dir.join(PID_FILE), "4000000000\n").unwrap();
        let p = PidFile::acquire(&dir).unwrap();
        let text = fs::read_to_string(dir.join(PID_FILE)).unwrap();
        assert_eq!(text.trim(), std::process::id().to_string());
        // This test is no launcher: it is not "running".
        assert_eq!(running_launcher(&dir), None);
        drop(p);
        assert!(!dir.join(PID_FILE).exists());
        fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn messages_name_the_instance_and_the_daemons() {
        let dir = temp("msg");
        let e = orphan_error("i1", &[("efc-dm".into(), 7)]);
        assert!(e.is_input());
        assert!(e.to_string().contains("instance i1") && e.to_string().contains("efc-dm (pid 7)"));
        assert!(launcher_gone("i1", &dir).starts_with("launcher: GONE, instance i1"));
        fs::write(dir.join("x.log"), "a\nb\nc\n").unwrap();
        assert_eq!(tail(&dir.join("x.log"), 2), "b\nc");
        fs::remove_dir_all(&dir).unwrap();
    }
}
