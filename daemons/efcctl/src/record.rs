//! `efcctl record` and `efcctl replay`: an instance's traffic into a file,
//! and a file back onto a live instance ([`efc_runs::tap_file`]).

use crate::bus::BusOpts;
use crate::flags::{MAX_RECORD_S, MAX_WAIT_MS, f64_in, ms_in};
use efc_runs::tap_file;
use std::path::PathBuf;
use std::time::Duration;

/// Arguments of `efcctl record`.
#[derive(clap::Args, Debug)]
pub struct RecordArgs {
    #[command(flatten)]
    opts: BusOpts,
    /// Output file.
    #[arg(long)]
    out: PathBuf,
    /// Stop after this many seconds (default: at SIGINT/SIGTERM).
    #[arg(long, allow_negative_numbers = true, value_parser = f64_in(0.0..=MAX_RECORD_S, "s"))]
    duration_s: Option<f64>,
    /// Polling period of the subscribers [ms].
    #[arg(long, default_value_t = 2, allow_negative_numbers = true, value_parser = ms_in(1..=60_000))]
    poll_ms: u64,
    /// Topics to record, comma-separated (default: every topic).
    #[arg(long, value_delimiter = ',')]
    topics: Vec<String>,
}

/// Run `efcctl record`: every topic of the instance into a file.
pub fn record(a: &RecordArgs) -> anyhow::Result<()> {
    let total = tap_file::record(&a.opts, &a.out, &a.topics, a.duration_s, a.poll_ms)?;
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
          allow_negative_numbers = true, value_parser = ms_in(0..=MAX_WAIT_MS))]
    linger_ms: u64,
}

/// Run `efcctl replay`: a recording into a live instance.
pub fn replay(a: &ReplayArgs) -> anyhow::Result<()> {
    let linger = Duration::from_millis(a.linger_ms);
    let done = tap_file::replay(&a.opts, &a.file, a.fast, linger)?;
    eprintln!("replayed {} messages from {}", done.total, a.file.display());
    Ok(done.check(&a.file)?)
}
