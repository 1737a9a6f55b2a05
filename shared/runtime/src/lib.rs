//! efc's daemon runtime: the one skeleton every efc daemon runs in.
//!
//! A daemon is a set of hooks (the [`Daemon`] trait, after MagAO-X's
//! application base); [`serve`] owns the rest, in this order: logging
//! (`RUST_LOG`, default info), the command line ([`DaemonArgs`], or a
//! daemon's own that flattens it), the configuration ([`DaemonArgs::setup`]:
//! a bad one exits with code 2), a current-thread tokio runtime (the bus's
//! ports are not `Send`), the daemon's `build` (which opens its bus node
//! with [`Startup::node`]: CPU placement from `[cpus]`, then the node and
//! its heartbeat), and the loop: [`Daemon::start`], then the daemon's
//! inputs ([`Daemon::ready`] → [`Daemon::on_ready`]) raced against the
//! heartbeat tick and SIGTERM/SIGINT, then [`Daemon::on_shutdown`].
//!
//! The heartbeat is sent from the loop itself: its first beat tells systemd
//! `READY=1`, the later ones feed the watchdog (`WATCHDOG=1`), and dropping
//! it at the end says `STOPPING=1` (efc-bus's `notify`). A loop hung in a
//! handler stops beating: the supervisor sees the daemon silent, and
//! systemd's watchdog restarts it.
//!
//! ```no_run
//! use efc_runtime::{Daemon, DaemonArgs, serve};
//! use efc_bus::HeartbeatSender;
//! use std::time::Duration;
//!
//! /// A daemon with no inputs: it only beats.
//! struct Idle;
//!
//! impl Daemon for Idle {
//!     type Wake = ();
//!     async fn ready(&mut self) -> anyhow::Result<()> {
//!         std::future::pending().await
//!     }
//!     async fn on_ready(&mut self, (): (), _: &mut HeartbeatSender) -> anyhow::Result<()> {
//!         Ok(())
//!     }
//! }
//!
//! fn main() -> std::process::ExitCode {
//!     serve::<DaemonArgs, _, _>("efc-idle", |s| {
//!         Ok((Idle, s.node(Duration::from_millis(50))?))
//!     })
//! }
//! ```

mod busy;
pub mod cpu_latency;
pub mod cpus;
pub mod flags;
mod serve;
mod setup;
pub mod ticks;
pub mod timer;

pub use busy::{BUSY_LIMIT, beating, beating_for};
pub use serve::{Daemon, Startup, drive, serve};
pub use setup::{ConfigDigest, ConfigInvalid, DaemonArgs, Node, Setup};

/// Whether this process logs to the journal ([`init_logging`]).
static JOURNAL: std::sync::OnceLock<bool> = std::sync::OnceLock::new();

/// Whether this process logs to the journal (set by [`init_logging`]).
pub fn logs_to_journal() -> bool {
    JOURNAL.get().copied().unwrap_or(false)
}

/// Starts logging (`RUST_LOG`, default info; iceoryx2's own messages too,
/// [`efc_bus::logging`]) for daemon `name`: under systemd (its stderr a
/// journal stream, `JOURNAL_STREAM` set) to the journal in its native
/// protocol, each line with its priority (error 3, warn 4, info 5, debug
/// 6, trace 7), `SYSLOG_IDENTIFIER` = `name`, the event's fields by name
/// (`IT`, `ITERATION`, …) and the daemon's span fields (`DAEMON`,
/// `INSTANCE`, [`daemon_span`]), with no second timestamp; otherwise
/// (or when the journal's socket cannot be opened, said on stderr) to
/// stderr as text.
pub fn init_logging(name: &str) {
    use tracing_subscriber::layer::SubscriberExt as _;
    use tracing_subscriber::util::SubscriberInitExt as _;
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let max = filter.max_level_hint();
    let journal = std::env::var_os("JOURNAL_STREAM").map(|_| tracing_journald::layer());
    let on_journal = match journal {
        Some(Ok(layer)) => {
            let layer = layer
                .with_syslog_identifier(name.to_string())
                .with_field_prefix(None);
            tracing_subscriber::registry()
                .with(filter)
                .with(layer)
                .init();
            true
        }
        other => {
            tracing_subscriber::fmt()
                .with_env_filter(filter)
                .with_writer(std::io::stderr)
                .init();
            if let Some(Err(e)) = other {
                tracing::warn!(
                    "JOURNAL_STREAM is set but the journal's socket cannot be opened ({e}): logging to stderr"
                );
            }
            false
        }
    };
    let _ = JOURNAL.set(on_journal);
    efc_bus::logging::follow_tracing_level(max);
}

/// The span a daemon runs in (entered for its whole run on its main
/// thread): its `daemon` name and bus `instance`, fields of every
/// journal entry it logs.
pub fn daemon_span(name: &str, instance: &str) -> tracing::Span {
    tracing::info_span!("efc", daemon = name, instance = instance)
}

/// Resolves on SIGTERM or SIGINT.
pub async fn shutdown_signal() {
    let term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate());
    match term {
        Ok(mut t) => {
            tokio::select! {
                _ = t.recv() => {}
                _ = tokio::signal::ctrl_c() => {}
            }
        }
        Err(e) => {
            tracing::error!("cannot watch SIGTERM: {e}; stopping on SIGINT only");
            let _ = tokio::signal::ctrl_c().await;
        }
    }
}

/// A current-thread tokio runtime (the bus's ports are not `Send`).
pub fn runtime() -> std::io::Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
}

/// Maps a daemon's result to its exit code (2 for a bad configuration, 1
/// otherwise), logging the error.
pub fn exit(name: &str, result: anyhow::Result<()>) -> std::process::ExitCode {
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("{name}: {e:#}");
            // On the journal the error is there already, at its priority.
            if !logs_to_journal() {
                eprintln!("{name}: error: {e:#}");
            }
            if e.downcast_ref::<ConfigInvalid>().is_some() {
                std::process::ExitCode::from(2)
            } else {
                std::process::ExitCode::FAILURE
            }
        }
    }
}
