//! efc-recorder: writes an instance's bus traffic to disk for as long as it
//! runs, so every run on the bench has its recording (docs/ARCHITECTURE.md §6).
//!
//! Files are `<dir>/<instance>-<unix seconds>-<k>.efcrec` in efc's
//! recording format (efc-bus `recording`: CRC per record, readable up to
//! the last complete record if the recorder is killed). A file is closed
//! and the next one opened when it passes `--max-mb`. SIGTERM drains the
//! subscribers, flushes and syncs the file.

use crate::{ConfigInvalid, DaemonArgs};
use anyhow::Context;
use clap::Parser;
use efc_bus::HeartbeatSender;
use efc_bus::clock::unix_ns;
use efc_bus::recording::RecordingError;
use efc_bus::tap::{Recorder, Rotation, TapError, topic_filter};
use efc_runtime::{Daemon, Node, Startup, serve};
use std::fs::File;
use std::io::BufWriter;
use std::path::PathBuf;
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

/// The daemon's entry point: its binary's `main` (the process's exit code).
pub fn main() -> std::process::ExitCode {
    serve(NAME, Recording::build)
}

impl AsRef<DaemonArgs> for Args {
    fn as_ref(&self) -> &DaemonArgs {
        &self.daemon
    }
}

/// The recorder's files: `<dir>/<instance>-<unix seconds>-<k>.efcrec`.
struct Files {
    dir: PathBuf,
    instance: String,
    /// The number of the file open now.
    k: u32,
}

impl Files {
    fn create(&self) -> Result<BufWriter<File>, TapError> {
        let path = self.path();
        let file = File::create(&path).map_err(|e| {
            TapError::Recording(RecordingError::Io {
                offset: 0,
                source: std::io::Error::new(e.kind(), format!("creating {}: {e}", path.display())),
            })
        })?;
        tracing::info!("recording to {}", path.display());
        Ok(BufWriter::new(file))
    }

    fn path(&self) -> PathBuf {
        self.dir.join(format!(
            "{}-{}-{}.efcrec",
            self.instance,
            unix_ns() / 1_000_000_000,
            self.k
        ))
    }
}

/// Syncs a finished file to disk.
fn sync(full: BufWriter<File>) -> Result<(), TapError> {
    let io = |source| TapError::Recording(RecordingError::Io { offset: 0, source });
    let file = full.into_inner().map_err(|e| io(e.into_error()))?;
    file.sync_all().map_err(io)
}

impl Rotation<BufWriter<File>> for Files {
    fn next(&mut self) -> Result<BufWriter<File>, TapError> {
        self.k += 1;
        self.create()
    }
    fn close(&mut self, full: BufWriter<File>) -> Result<(), TapError> {
        sync(full)?;
        tracing::info!("closed file {} of the recording", self.k - 1);
        Ok(())
    }
}

/// The recorder of the instance's traffic and its polling timer.
struct Recording {
    rec: Recorder<BufWriter<File>>,
    /// Drains the subscribers every `--poll-ms`.
    tick: tokio::time::Interval,
    last_flush: Instant,
}

impl Recording {
    fn build(s: &Startup<'_, Args>) -> anyhow::Result<(Recording, Node)> {
        let args = s.args;
        // Checked before the bus opens.
        let select =
            topic_filter(&args.topics).map_err(|why| ConfigInvalid(format!("--topics: {why}")))?;
        std::fs::create_dir_all(&args.dir)
            .with_context(|| format!("creating the record directory {}", args.dir.display()))?;
        let node = s.node(efc_bus::health::periods::RECORDER)?;
        let files = Files {
            dir: args.dir.clone(),
            instance: node.bus.params().instance.clone(),
            k: 0,
        };
        let first = files.create()?;
        let max_bytes = args.max_mb.max(1) * 1024 * 1024;
        let rec =
            Recorder::with_topics(&node.bus, first, &select)?.rotate_at(max_bytes, Box::new(files));
        let mut tick = tokio::time::interval(Duration::from_millis(args.poll_ms.max(1)));
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        let r = Recording {
            rec,
            tick,
            last_flush: Instant::now(),
        };
        Ok((r, node))
    }
}

impl Daemon for Recording {
    type Wake = ();

    async fn ready(&mut self) -> anyhow::Result<()> {
        self.tick.tick().await;
        Ok(())
    }

    async fn on_ready(&mut self, (): (), _: &mut HeartbeatSender) -> anyhow::Result<()> {
        self.rec.poll()?;
        if self.last_flush.elapsed() > Duration::from_millis(200) {
            self.rec.flush()?;
            self.last_flush = Instant::now();
        }
        Ok(())
    }

    async fn on_shutdown(self, outcome: anyhow::Result<()>) -> anyhow::Result<()> {
        outcome?;
        let total: u64 = self.rec.counts().values().sum();
        let bytes = self.rec.bytes_written();
        sync(self.rec.finish()?)?;
        tracing::info!("recording closed: {total} messages, {bytes} message bytes");
        Ok(())
    }
}
