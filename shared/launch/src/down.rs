//! `efcctl down` without systemd: stopping an instance's launcher (and with
//! it its daemons), and clearing what a launcher that died left behind.

use crate::LaunchError;
use crate::procs;
use crate::state::{self, LAUNCHER_LOG, PID_FILE, STATE_FILE};
use efc_bus::BusParams;
use std::fs;
use std::path::Path;
use std::time::{Duration, Instant};

/// How long `efcctl down` waits for the daemons to stop.
pub const DOWN_TIMEOUT: Duration = Duration::from_secs(30);

/// Stops the launcher `pid` (state in `dir`): SIGTERM, then a wait of up to
/// [`DOWN_TIMEOUT`] for it to exit; an error if it does not, or if it left
/// daemons running.
pub fn stop_launcher(pid: u32, dir: &Path) -> Result<(), LaunchError> {
    procs::terminate(pid).map_err(LaunchError::io(format!("signalling the launcher {pid}")))?;
    let end = Instant::now() + DOWN_TIMEOUT;
    while procs::pid_alive(pid) {
        if Instant::now() >= end {
            return Err(LaunchError::Failed(format!(
                "the launcher (pid {pid}) is still running {} s after SIGTERM; see {}",
                DOWN_TIMEOUT.as_secs(),
                dir.join(LAUNCHER_LOG).display()
            )));
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let left = state::orphans(dir);
    if !left.is_empty() {
        return Err(LaunchError::Failed(format!(
            "the launcher exited but left daemons running: {left:?}; run `efcctl down` again"
        )));
    }
    Ok(())
}

/// Removes what is left of instance `params` (state in `dir`) when no
/// launcher runs: its iceoryx2 files (only its own, and only those of no
/// live process), the launcher's state and pid files. The number of
/// iceoryx2 files removed.
pub fn clean_up(params: &BusParams, dir: &Path) -> usize {
    let n = params.remove_files();
    let _ = fs::remove_file(dir.join(STATE_FILE));
    if dir.join(PID_FILE).exists() {
        let _ = fs::remove_file(dir.join(PID_FILE));
    }
    n
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::process::Command;

    #[test]
    fn a_launcher_is_stopped_and_its_leftovers_cleared() {
        let dir = crate::test_dir("down");
        let mut child = Command::new("sleep").arg("30").spawn().unwrap();
        stop_launcher(child.id(), &dir).unwrap();
        assert!(!child.wait().unwrap().success());
        fs::write(dir.join(STATE_FILE), "efc-dm - 0 stopped\n").unwrap();
        fs::write(dir.join(PID_FILE), "4000000000\n").unwrap();
        let params = BusParams {
            instance: "down-test".into(),
            prefix: format!("down{}_", std::process::id()),
            root: Some(dir.join("iceoryx2")),
        };
        assert_eq!(clean_up(&params, &dir), 0);
        assert!(!dir.join(STATE_FILE).exists() && !dir.join(PID_FILE).exists());
        fs::remove_dir_all(&dir).unwrap();
    }
}
