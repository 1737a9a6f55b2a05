//! What ends `efcctl run`'s following from outside: the signals it watches
//! ([`watch_signals`]), its stdout closing ([`Say`]), and why it stopped
//! ([`Loss`], with its exit code: efc-runs's).

use std::io::Write as _;
use std::sync::Arc;
use std::sync::atomic::{AtomicI32, Ordering};

pub use efc_runs::observe::{Loss, SIGHUP, SIGINT, SIGTERM};

/// A write beyond the file-size limit (RLIMIT_FSIZE): taken, so the write
/// fails with EFBIG (a write error naming the file) instead of killing.
const SIGXFSZ: i32 = 25;

/// The first of SIGINT, SIGTERM, SIGHUP received (its number; 0: none),
/// watched by a thread of its own.
pub fn watch_signals() -> Arc<AtomicI32> {
    let got = Arc::new(AtomicI32::new(0));
    let flag = got.clone();
    std::thread::spawn(move || {
        use tokio::signal::unix::{SignalKind, signal};
        let Ok(rt) = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
        else {
            return;
        };
        rt.block_on(async {
            let (Ok(mut int), Ok(mut term), Ok(mut hup), Ok(mut xfsz)) = (
                signal(SignalKind::interrupt()),
                signal(SignalKind::terminate()),
                signal(SignalKind::hangup()),
                signal(SignalKind::from_raw(SIGXFSZ)),
            ) else {
                tracing::error!(
                    "cannot watch the signals: SIGTERM and SIGHUP end efcctl run at once"
                );
                return;
            };
            loop {
                let n = tokio::select! {
                    _ = int.recv() => SIGINT,
                    _ = term.recv() => SIGTERM,
                    _ = hup.recv() => SIGHUP,
                    _ = xfsz.recv() => continue,
                };
                let _ = flag.compare_exchange(0, n, Ordering::SeqCst, Ordering::SeqCst);
            }
        });
    });
    got
}

/// stdout, line by line, remembering that its reader went away.
#[derive(Default)]
pub struct Say {
    /// The error of the write that failed, until taken.
    pub broken: Option<std::io::Error>,
}

impl Say {
    /// Writes `text` and a newline; false once stdout failed.
    pub fn line(&mut self, text: &str) -> bool {
        if self.broken.is_some() {
            return false;
        }
        let mut out = std::io::stdout().lock();
        if let Err(e) = writeln!(out, "{text}").and_then(|()| out.flush()) {
            self.broken = Some(e);
            return false;
        }
        true
    }

    /// Writes `text` to stdout, or to stderr once stdout failed.
    pub fn last(&mut self, text: &str) {
        if !self.line(text) {
            eprintln!("{text}");
        }
    }
}
