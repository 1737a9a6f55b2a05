//! efc-recorder: writes an instance's bus traffic to disk for as long as it
//! runs, so every run on the bench has its recording (ARCHITECTURE §5).
//!
//! Files are `<dir>/<instance>-<unix seconds>-<k>.efcrec` in efc's
//! recording format (efc-bus `recording`: CRC per record, readable up to
//! the last complete record if the recorder is killed). A file is closed
//! and the next one opened when it passes `--max-mb`. SIGTERM drains the
//! subscribers, flushes and syncs the file.

use anyhow::Context;
use clap::Parser;
use efc_bus::clock::unix_ns;
use efc_bus::tap::{Recorder, topic_filter};
use efc_daemon::{ConfigInvalid, DaemonArgs, exit, init_logging, runtime, shutdown_signal};
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

const NAME: &str = "efc-recorder";

/// The command line of efc-recorder.
#[derive(Parser, Debug)]
struct Args {
    #[command(flatten)]
    daemon: DaemonArgs,
    /// Directory of the recordings (created if missing).
    #[arg(long, default_value = "records")]
    dir: PathBuf,
    /// Topics to record, comma-separated (default: every topic).
    #[arg(long, value_delimiter = ',')]
    topics: Vec<String>,
    /// How often the subscribers are drained [ms] (their buffers hold
    /// ≥ 8 messages; the fastest topic, photodiode/samples, 256 blocks).
    #[arg(long, default_value_t = 5)]
    poll_ms: u64,
    /// Start a new file after this many MiB.
    #[arg(long, default_value_t = 1024)]
    max_mb: u64,
}

fn main() -> std::process::ExitCode {
    init_logging();
    exit(NAME, run(&Args::parse()))
}

/// A `Write` that counts the bytes through it (for the rotation).
struct Counting<W: Write> {
    inner: W,
    bytes: u64,
}

impl<W: Write> Write for Counting<W> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let n = self.inner.write(buf)?;
        self.bytes += n as u64;
        Ok(n)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.inner.flush()
    }
}

type FileRecorder = Recorder<Counting<BufWriter<File>>>;

fn open(
    bus: &efc_bus::Bus,
    dir: &Path,
    k: u32,
    select: &dyn Fn(&str) -> bool,
) -> anyhow::Result<(FileRecorder, PathBuf)> {
    let path = dir.join(format!(
        "{}-{}-{k}.efcrec",
        bus.params().instance,
        unix_ns() / 1_000_000_000
    ));
    let file = File::create(&path).with_context(|| format!("creating {}", path.display()))?;
    let out = Counting {
        inner: BufWriter::new(file),
        bytes: 0,
    };
    let rec = Recorder::with_topics(bus, out, select)?;
    tracing::info!("recording to {}", path.display());
    Ok((rec, path))
}

/// Drains, flushes and syncs a recorder's file; logs what it holds.
fn close(rec: FileRecorder, path: &Path) -> anyhow::Result<()> {
    let total: u64 = rec.counts().values().sum();
    let out = rec.finish()?;
    let file = out
        .inner
        .into_inner()
        .map_err(|e| anyhow::anyhow!("flushing {}: {}", path.display(), e.error()))?;
    file.sync_all()?;
    tracing::info!(
        "closed {} ({total} messages, {} bytes)",
        path.display(),
        out.bytes
    );
    Ok(())
}

fn run(args: &Args) -> anyhow::Result<()> {
    let setup = args.daemon.setup()?;
    // Checked before the bus opens.
    let select =
        topic_filter(&args.topics).map_err(|why| ConfigInvalid(format!("--topics: {why}")))?;
    std::fs::create_dir_all(&args.dir)
        .with_context(|| format!("creating the record directory {}", args.dir.display()))?;
    let (bus, mut hb) = setup.open(NAME, efc_bus::health::periods::RECORDER)?;
    let (mut rec, mut path) = open(&bus, &args.dir, 0, &select)?;
    let mut k = 0;
    let max_bytes = args.max_mb.max(1) * 1024 * 1024;
    let rt = runtime()?;
    rt.block_on(async {
        let stop = shutdown_signal();
        tokio::pin!(stop);
        let mut tick = tokio::time::interval(Duration::from_millis(args.poll_ms.max(1)));
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        let mut beat = tokio::time::interval(hb.period());
        let mut last_flush = Instant::now();
        loop {
            tokio::select! {
                _ = tick.tick() => {
                    rec.poll()?;
                    if last_flush.elapsed() > Duration::from_millis(200) {
                        rec.flush()?;
                        last_flush = Instant::now();
                    }
                }
                _ = beat.tick() => hb.beat(0)?,
                _ = &mut stop => break,
            }
            if rec.bytes_written() >= max_bytes {
                k += 1;
                let (next, next_path) = open(&bus, &args.dir, k, &select)?;
                let old = std::mem::replace(&mut rec, next);
                close(old, &path)?;
                path = next_path;
            }
        }
        anyhow::Ok(())
    })?;
    close(rec, &path)
}
