//! Watching the launcher of an instance while a run goes on: a word, once,
//! when it is gone (a daemon that exits is then not restarted).

use crate::procs::is_launcher;
use crate::state::{launcher_gone, orphans, running_launcher};
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

/// How often [`LauncherWatch`] looks at the launcher's process.
pub const LAUNCHER_WATCH_PERIOD: Duration = Duration::from_millis(250);

/// A thread that tells once when the launcher of an instance is gone; the
/// watch ends when dropped.
#[derive(Debug)]
pub struct LauncherWatch {
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl LauncherWatch {
    /// Starts watching the launcher of `instance` (state in `dir`), calling
    /// `gone` with the message ([`launcher_gone`]) when it is. With no
    /// launcher and no daemon of one (systemd, or daemons started by hand)
    /// there is nothing to watch; with daemons but no launcher, `gone` is
    /// called at once.
    pub fn start(
        instance: &str,
        dir: PathBuf,
        gone: impl Fn(String) + Send + 'static,
    ) -> LauncherWatch {
        let stop = Arc::new(AtomicBool::new(false));
        let thread = match running_launcher(&dir) {
            Some(pid) => {
                let (stop, instance) = (stop.clone(), instance.to_string());
                std::thread::Builder::new()
                    .name("launcher-watch".into())
                    .spawn(move || {
                        while !stop.load(Ordering::Relaxed) {
                            if !is_launcher(pid) {
                                let msg = launcher_gone(&instance, &dir);
                                tracing::warn!("{msg}");
                                gone(msg);
                                return;
                            }
                            std::thread::sleep(LAUNCHER_WATCH_PERIOD);
                        }
                    })
                    .ok()
            }
            None => {
                if !orphans(&dir).is_empty() {
                    gone(launcher_gone(instance, &dir));
                }
                None
            }
        };
        LauncherWatch { stop, thread }
    }
}

impl Drop for LauncherWatch {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}
