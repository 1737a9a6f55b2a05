//! `efcctl record` and `efcctl replay`: an instance's traffic into a file,
//! and a file back onto a live instance ([`efc_bus::tap`]).

use crate::InputError;
use crate::bus::BusOpts;
use anyhow::Context;
use efc_bus::recording;
use efc_bus::tap::{self, Recorder, Timing};
use std::path::PathBuf;
use std::time::{Duration, Instant};

/// Arguments of `efcctl record`.
#[derive(clap::Args, Debug)]
pub struct RecordArgs {
    #[command(flatten)]
    opts: BusOpts,
    /// Output file.
    #[arg(long)]
    out: PathBuf,
    /// Stop after this many seconds (default: at SIGINT/SIGTERM).
    #[arg(long, allow_negative_numbers = true, value_parser = crate::flags::f64_in(0.0..=crate::flags::MAX_RECORD_S, "s"))]
    duration_s: Option<f64>,
    /// Polling period of the subscribers [ms].
    #[arg(long, default_value_t = 2, allow_negative_numbers = true, value_parser = crate::flags::ms_in(1..=60_000))]
    poll_ms: u64,
    /// Topics to record, comma-separated (default: every topic).
    #[arg(long, value_delimiter = ',')]
    topics: Vec<String>,
}

/// Run `efcctl record`: every topic of the instance into a file.
pub fn record(a: &RecordArgs) -> anyhow::Result<()> {
    let select =
        tap::topic_filter(&a.topics).map_err(|why| InputError(format!("--topics: {why}")))?;
    let bus = a
        .opts
        .open(&format!("efcctl-record-{}", std::process::id()))?;
    let file =
        std::fs::File::create(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let mut rec = Recorder::with_topics(&bus, std::io::BufWriter::new(file), select)?;
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    let end = a
        .duration_s
        .map(|s| Instant::now() + Duration::from_secs_f64(s.max(0.0)));
    rt.block_on(async {
        let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())?;
        let mut tick = tokio::time::interval(Duration::from_millis(a.poll_ms.max(1)));
        let mut last_flush = Instant::now();
        loop {
            tokio::select! {
                _ = tick.tick() => {
                    rec.poll()?;
                    if last_flush.elapsed() > Duration::from_millis(500) {
                        rec.flush()?;
                        last_flush = Instant::now();
                    }
                    if end.is_some_and(|e| Instant::now() >= e) { break; }
                }
                _ = term.recv() => break,
                _ = tokio::signal::ctrl_c() => break,
            }
        }
        anyhow::Ok(())
    })?;
    let counts = rec.counts().clone();
    rec.finish()?;
    let total: u64 = counts.values().sum();
    eprintln!("recorded {total} messages to {}", a.out.display());
    Ok(())
}

/// Arguments of `efcctl replay`.
#[derive(clap::Args, Debug)]
pub struct ReplayArgs {
    #[command(flatten)]
    opts: BusOpts,
    /// The recording.
    file: PathBuf,
    /// Publish as fast as possible instead of with the recorded spacing.
    #[arg(long)]
    fast: bool,
    /// Keep the publishers open this long after the last message, so
    /// consumers can take what is still in their buffers [ms].
    #[arg(long, default_value_t = 500,
          allow_negative_numbers = true, value_parser = crate::flags::ms_in(0..=crate::flags::MAX_WAIT_MS))]
    linger_ms: u64,
}

/// Run `efcctl replay`: a recording into a live instance.
pub fn replay(a: &ReplayArgs) -> anyhow::Result<()> {
    let reader = recording::open_file(&a.file)
        .map_err(|e| InputError(format!("{}: {e}", a.file.display())))?;
    // Another schema is refused before the bus is opened.
    tap::check_compatible(reader.header())
        .map_err(|e| InputError(format!("{}: {e}", a.file.display())))?;
    let bus = a
        .opts
        .open(&format!("efcctl-replay-{}", std::process::id()))?;
    let timing = if a.fast {
        Timing::AsFastAsPossible
    } else {
        Timing::Original
    };
    let mut replayer = tap::Replayer::new(&bus);
    let stats = replayer.play(reader, timing, |_| {}).map_err(|e| match e {
        tap::TapError::Incompatible { .. } => {
            anyhow::Error::new(InputError(format!("{}: {e}", a.file.display())))
        }
        other => other.into(),
    })?;
    std::thread::sleep(Duration::from_millis(a.linger_ms));
    drop(replayer);
    let total: u64 = stats.published.values().sum();
    eprintln!("replayed {total} messages from {}", a.file.display());
    if let Some(e) = stats.file_error {
        return Err(InputError(format!(
            "{}: {e} (the {total} messages before it were replayed)",
            a.file.display()
        ))
        .into());
    }
    Ok(())
}
