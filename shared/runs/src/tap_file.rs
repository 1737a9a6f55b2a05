//! `efcctl record` and `efcctl replay`: every topic of an instance into a
//! recording ([`record`]), and a recording back onto a live instance
//! ([`replay`]), through [`efc_bus::tap`].

use crate::RunsError;
use crate::bus_opts::BusOpts;
use efc_bus::recording;
use efc_bus::tap::{self, Recorder, TapError, Timing};
use std::path::Path;
use std::time::{Duration, Instant};

/// Records the bus of `opts` (as node `efcctl-record-<pid>`) into `out`:
/// the `topics` named (empty: every topic), polled every `poll_ms` (0 is
/// taken as 1) [ms], flushed every 0.5 s, until `duration_s` has passed
/// (`None`: never) [s] or SIGTERM/SIGINT arrives; returns the messages
/// recorded. An unknown topic is an input error, found before the bus is
/// opened.
pub fn record(
    opts: &BusOpts,
    out: &Path,
    topics: &[String],
    duration_s: Option<f64>,
    poll_ms: u64,
) -> Result<u64, RunsError> {
    let select =
        tap::topic_filter(topics).map_err(|why| RunsError::Input(format!("--topics: {why}")))?;
    let bus = opts.open(&format!("efcctl-record-{}", std::process::id()))?;
    let file =
        std::fs::File::create(out).map_err(RunsError::io(format!("creating {}", out.display())))?;
    let mut rec = Recorder::with_topics(&bus, std::io::BufWriter::new(file), select)?;
    let end = duration_s.and_then(|s| {
        let d = Duration::try_from_secs_f64(s.max(0.0)).ok()?;
        Instant::now().checked_add(d)
    });
    let mut last_flush = Instant::now();
    let mut step = || -> Result<bool, TapError> {
        rec.poll()?;
        if last_flush.elapsed() > Duration::from_millis(500) {
            rec.flush()?;
            last_flush = Instant::now();
        }
        Ok(end.is_some_and(|e| Instant::now() >= e))
    };
    // A failed step ends the loop; its error is returned after it.
    let mut failed = None;
    let period = Duration::from_millis(poll_ms);
    efc_runtime::ticks::until_signal(period, || {
        Ok::<_, std::io::Error>(step().map_err(|e| failed = Some(e)).unwrap_or(true))
    })
    .map_err(RunsError::io("watching SIGTERM and SIGINT"))?;
    if let Some(e) = failed {
        return Err(e.into());
    }
    let total = rec.counts().values().sum();
    rec.finish()?;
    Ok(total)
}

/// What a replay did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Replayed {
    /// Messages published, over every topic.
    pub total: u64,
    /// The first error in the file, if it is truncated or corrupt: every
    /// message before it was published.
    pub file_error: Option<String>,
}

impl Replayed {
    /// An input error naming `file` if the file was truncated or corrupt.
    pub fn check(&self, file: &Path) -> Result<(), RunsError> {
        match &self.file_error {
            None => Ok(()),
            Some(e) => Err(RunsError::Input(format!(
                "{}: {e} (the {} messages before it were replayed)",
                file.display(),
                self.total
            ))),
        }
    }
}

/// Replays `file` onto the bus of `opts` (as node `efcctl-replay-<pid>`),
/// with the recorded spacing or, if `fast`, as fast as possible, keeping the publishers open `linger` after the last message so consumers
/// can take what is still in their buffers. A file that cannot be read or
/// was made with another schema is an input error, found before the bus is
/// opened.
pub fn replay(
    opts: &BusOpts,
    file: &Path,
    fast: bool,
    linger: Duration,
) -> Result<Replayed, RunsError> {
    let timing = if fast {
        Timing::AsFastAsPossible
    } else {
        Timing::Original
    };
    let input = |e: &dyn std::fmt::Display| RunsError::Input(format!("{}: {e}", file.display()));
    let reader = recording::open_file(file).map_err(|e| input(&e))?;
    tap::check_compatible(reader.header()).map_err(|e| input(&e))?;
    let bus = opts.open(&format!("efcctl-replay-{}", std::process::id()))?;
    let mut replayer = tap::Replayer::new(&bus);
    let stats = replayer.play(reader, timing, |_| {}).map_err(|e| match e {
        TapError::Incompatible { .. } => input(&e),
        other => other.into(),
    })?;
    std::thread::sleep(linger);
    drop(replayer);
    Ok(Replayed {
        total: stats.published.values().sum(),
        file_error: stats.file_error,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_damaged_file_is_an_input_error_naming_it() {
        let whole = Replayed {
            total: 7,
            file_error: None,
        };
        assert!(whole.check(Path::new("a.efcrec")).is_ok());
        let cut = Replayed {
            total: 7,
            file_error: Some("truncated record".into()),
        };
        let e = cut.check(Path::new("a.efcrec")).unwrap_err();
        assert!(e.is_input());
        assert_eq!(
            e.to_string(),
            "a.efcrec: truncated record (the 7 messages before it were replayed)"
        );
    }

    #[test]
    fn unknown_topics_and_unreadable_files_are_input_errors() {
        let topics = ["camera/nope".to_string()];
        let out = Path::new("/nonexistent/x.efcrec");
        let e = record(&BusOpts::default(), out, &topics, Some(0.0), 1).unwrap_err();
        assert!(
            e.is_input() && e.to_string().starts_with("--topics: "),
            "{e}"
        );
        let e = replay(&BusOpts::default(), out, true, Duration::ZERO).unwrap_err();
        assert!(e.is_input() && e.to_string().starts_with("/nonexistent/x.efcrec: "));
    }
}
