//! `efcctl run`: asks the supervisor of a running instance for a closed-loop
//! run in fiber or pixel mode, shows its progress, records the bus, and
//! writes the run products (docs/ARCHITECTURE.md §10, [`efc_runs`]).
//!
//! `efcctl run` is the run's observer ([`efc_runs::observe`]): it beats on
//! the bus for the whole run, and when it cannot follow the run any more
//! (SIGTERM, SIGHUP, its stdout closed, a write error) it stops the loop and
//! exits with a code of its own ([`Exit`]). A killed `efcctl run` (SIGKILL)
//! has its run stopped by the supervisor. Ctrl-C pauses the loop and lets go
//! of it (`efcctl resume`, `efcctl stop`).

use crate::InputError;
use crate::bus::BusOpts;
use crate::dmtools::with_default_config;
use efc_daemon::Mode;
use efc_runs::RunsError;
use efc_runs::bus_run::Row;
use efc_runs::observe::{Observer, Plan, Say, watch_signals};
use std::path::{Path, PathBuf};

/// Arguments of `efcctl run`.
#[derive(clap::Args, Debug, Clone)]
pub struct RunArgs {
    #[command(flatten)]
    pub opts: BusOpts,
    /// Control iterations.
    #[arg(long, default_value_t = 10, allow_negative_numbers = true, value_parser = crate::flags::count_in(0..=crate::flags::MAX_ITERATIONS))]
    pub iterations: u64,
    /// What is sensed and nulled: the fibxel (fiber: the photodiode) or the
    /// camera's dark-hole pixels around the fiber (pixel: conventional EFC).
    #[arg(long, value_enum, default_value_t = Mode::Fiber)]
    pub mode: Mode,
    /// Run directory: created, or an empty one; a non-empty one is refused
    /// unless `--force`. Default: a new `runs/YYYYMMDD-HHMMSS[-n]` (UTC)
    /// in the working directory.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Take a non-empty `--out`: the products of the earlier run in it are
    /// removed first (its other files are kept).
    #[arg(long)]
    pub force: bool,
    /// Give up if the loop makes no progress for this long [s].
    #[arg(long, default_value_t = 120.0,
          allow_negative_numbers = true, value_parser = crate::flags::f64_in(0.1..=crate::flags::MAX_WAIT_S, "s"))]
    pub stall_s: f64,
    /// Print one JSON object per iteration on stdout (the columns of
    /// `iterations.csv`; `null` for no value) and everything else on
    /// stderr.
    #[arg(long)]
    pub json: bool,
}

/// An end of `efcctl run` with an exit code of its own: 128 + the signal's
/// number after SIGTERM/SIGHUP, 141 after its stdout closed, 1 after a
/// write error.
#[derive(Debug, thiserror::Error)]
#[error("{message}")]
pub struct Exit {
    /// The process's exit code.
    pub code: u8,
    /// What happened, and where the products are.
    pub message: String,
}

/// Runs the loop and writes the products; returns the telemetry.
pub fn run(a: &RunArgs) -> anyhow::Result<Vec<Row>> {
    let opts = with_default_config(&a.opts);
    let config_path = opts.config.clone().unwrap_or_default();
    let cfg = efc_config::Config::load(&config_path).map_err(|e| InputError(e.to_string()))?;
    // Before anything is created: the bus options, and the directory.
    let (params, sizing) = opts.resolve()?;
    let unix_s = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let dir = efc_runs::rundir::prepare(a.out.as_deref(), a.force, Path::new("runs"), unix_s)?;
    let mut say = if a.json {
        Say::json(Box::new(std::io::stdout()))
    } else {
        Say::default()
    };
    say.line(&format!("run directory: {}", dir.display()));
    let signals = watch_signals();
    // Following and recording the run, on the CPUs the bench gives it.
    efc_daemon::cpus::place("efcctl", &cfg.cpus);
    // The configuration every daemon runs (checked), and a word if the
    // launcher that restarts them is gone during the run.
    let kept = efc_runs::run_config::record_config(&params, sizing, &config_path, &dir)?;
    say.line(&format!(
        "configuration {} (sha256 {}): the one {} daemons heard run with",
        config_path.display(),
        kept.digest,
        kept.heard
    ));
    let state_dir = crate::launch::state_dir(&params);
    let _launcher_watch =
        efc_launch::watch::LauncherWatch::start(&params.instance, state_dir, |msg| {
            eprintln!("efcctl: warning: {msg}; the run goes on")
        });
    let (mode, iterations, stall_s) = (a.mode, a.iterations, a.stall_s);
    let plan = Plan {
        cfg: &cfg,
        mode,
        iterations,
        stall_s,
    };
    let mut o = Observer::start(&params, sizing, dir, plan, say, signals)?;
    let (bench, instance) = (&cfg.bench.name, &params.instance);
    o.say.line(&format!(
        "{bench}: {mode} EFC over the bus, {iterations} iterations (instance {instance})"
    ));
    let end = o.follow()?;
    o.finish(end).map_err(|e| match e {
        RunsError::Stopped { code, message } => Exit { code, message }.into(),
        e => e.into(),
    })
}
