//! What ends the observer's following from outside: the signals it
//! watches ([`watch_signals`]) and its stdout closing ([`Say`]); why it
//! stopped is a [`Loss`](super::Loss).

use super::{SIGHUP, SIGINT, SIGTERM};
use std::io::Write;
use std::sync::Arc;
use std::sync::atomic::{AtomicI32, Ordering};

/// A write beyond the file-size limit (RLIMIT_FSIZE): taken, so the write
/// fails with EFBIG (a write error naming the file) instead of killing.
const SIGXFSZ: i32 = 25;

/// The first of SIGINT, SIGTERM, SIGHUP received (its number; 0: none),
/// watched by a thread of its own.
pub fn watch_signals() -> Arc<AtomicI32> {
    let got = Arc::new(AtomicI32::new(0));
    let flag = got.clone();
    std::thread::spawn(move || {
        let Ok(rt) = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
        else {
            return;
        };
        rt.block_on(watch(&flag));
    });
    got
}

/// Sets `flag` to the first signal received (SIGXFSZ is taken and
/// ignored); returns only if the signals cannot be watched.
async fn watch(flag: &AtomicI32) {
    use tokio::signal::unix::{SignalKind, signal};
    let (Ok(mut int), Ok(mut term), Ok(mut hup), Ok(mut xfsz)) = (
        signal(SignalKind::interrupt()),
        signal(SignalKind::terminate()),
        signal(SignalKind::hangup()),
        signal(SignalKind::from_raw(SIGXFSZ)),
    ) else {
        tracing::error!("cannot watch the signals: SIGTERM and SIGHUP end efcctl run at once");
        return;
    };
    loop {
        let n = tokio::select! {
            _ = int.recv() => SIGINT,
            _ = term.recv() => SIGTERM,
            _ = hup.recv() => SIGHUP,
            _ = xfsz.recv() => continue,
        };
        first(flag, n);
    }
}

/// Notes signal `n` in `flag` unless one was noted before.
fn first(flag: &AtomicI32, n: i32) {
    let _ = flag.compare_exchange(0, n, Ordering::SeqCst, Ordering::SeqCst);
}

/// Lines to stdout (or another writer), remembering that its reader went
/// away. In JSON mode ([`Say::json`]) the writer carries only the data
/// (one JSON object per iteration, [`Say::data`]) and the narrative lines
/// go to stderr, so that a script reads stdout as JSON lines.
pub struct Say {
    out: Box<dyn Write>,
    json: bool,
    /// The error of the write that failed, until taken.
    pub broken: Option<std::io::Error>,
}

impl Default for Say {
    /// Lines to stdout.
    fn default() -> Say {
        Say::to(Box::new(std::io::stdout()))
    }
}

impl Say {
    /// Lines to `out`.
    pub fn to(out: Box<dyn Write>) -> Say {
        Say {
            out,
            json: false,
            broken: None,
        }
    }

    /// JSON lines to `out`, the narrative to stderr.
    pub fn json(out: Box<dyn Write>) -> Say {
        Say {
            out,
            json: true,
            broken: None,
        }
    }

    /// Whether the writer takes JSON lines (the narrative goes to stderr).
    pub fn is_json(&self) -> bool {
        self.json
    }

    /// Writes narrative `text` and a newline, flushed (to stderr in JSON
    /// mode); false once a write to the writer failed.
    pub fn line(&mut self, text: &str) -> bool {
        if self.json {
            eprintln!("{text}");
            return self.broken.is_none();
        }
        self.data(text)
    }

    /// Writes data `text` (a progress line, or a JSON object in JSON mode)
    /// and a newline to the writer, flushed; false once a write failed.
    pub fn data(&mut self, text: &str) -> bool {
        if self.broken.is_some() {
            return false;
        }
        if let Err(e) = writeln!(self.out, "{text}").and_then(|()| self.out.flush()) {
            self.broken = Some(e);
            return false;
        }
        true
    }

    /// Writes `text`, or to stderr once the writer failed.
    pub fn last(&mut self, text: &str) {
        if !self.line(text) {
            eprintln!("{text}");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A writer whose reader is gone after `left` bytes.
    struct Pipe {
        left: usize,
    }

    impl Write for Pipe {
        fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
            if self.left < buf.len() {
                return Err(std::io::ErrorKind::BrokenPipe.into());
            }
            self.left -= buf.len();
            Ok(buf.len())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }

    #[test]
    fn say_remembers_that_its_reader_went_away() {
        let mut say = Say::to(Box::new(Pipe { left: 6 }));
        assert!(say.line("it 1"));
        assert!(say.broken.is_none());
        assert!(!say.line("it 2"));
        // Once broken, no line is tried again, and the failure is kept.
        assert!(!say.line(""));
        let e = say.broken.take().expect("the failure is kept");
        assert_eq!(e.kind(), std::io::ErrorKind::BrokenPipe);
    }

    #[test]
    fn the_first_signal_is_kept() {
        let flag = AtomicI32::new(0);
        first(&flag, SIGTERM);
        first(&flag, SIGINT);
        assert_eq!(flag.load(Ordering::SeqCst), SIGTERM);
    }
}
