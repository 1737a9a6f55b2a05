//! `efcctl run`: asks the supervisor of a running instance for a closed-loop
//! run in fiber or pixel mode, shows its progress, records the bus, and
//! writes the run products (docs/ARCHITECTURE.md §10, [`efc_runs`]).
//!
//! The loop belongs to the run, and `efcctl run` is its observer
//! ([`efc_daemon::observer`]): it beats on the bus for the whole run, and
//! when it cannot follow the run any more — SIGTERM, SIGHUP, its stdout
//! closed (`| head`), a write error of a product (a full disk) — it stops
//! the loop (the DM keeps its last correction), takes in what the loop
//! sent until it is idle, and closes its files ([`crate::follow`]). A killed
//! `efcctl run` (SIGKILL) has its run stopped by the supervisor. Ctrl-C
//! pauses the loop and lets go of it (`efcctl resume`, `efcctl stop`).
//!
//! The observer protocol (efc-supervisor has the same constants): `efcctl
//! run` opens its node as [`efc_daemon::observer::name`]`(start request seq)` and beats
//! every [`efc_daemon::observer::PERIOD`]; the supervisor ends the run when that process
//! is gone, pauses the loop while its heartbeat is overdue, and forgets it
//! after a heartbeat of state [`efc_daemon::observer::DETACHED`] (Ctrl-C).

use crate::InputError;
use crate::bus::BusOpts;
use crate::follow::Observer;
use crate::signals::{Say, watch_signals};
use anyhow::{Context, bail};
use efc_bus::clock::now_ns;
use efc_bus::schema::{ControlCommand, ControlRequest};
use efc_bus::tap::Recorder;
use efc_bus::topics::{ControlIn, ControlOut, DmApplied, Frame, Measure, Status};
use efc_daemon::Mode;
use efc_runs::bus_run::{Csv, Follow, Row};
use efc_runs::record_file::RecordFile;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

pub use crate::control::control;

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
    let mode = a.mode;
    let config_path = a
        .opts
        .config
        .clone()
        .unwrap_or_else(|| PathBuf::from("config/hcst-t.toml"));
    let opts = BusOpts {
        config: Some(config_path.clone()),
        ..a.opts.clone()
    };
    let cfg = efc_config::Config::load(&config_path).map_err(|e| InputError(e.to_string()))?;
    // Before anything is created: the bus options, and the directory.
    opts.resolve()?;
    let unix_s = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let dir = efc_runs::rundir::prepare(a.out.as_deref(), a.force, Path::new("runs"), unix_s)?;
    let mut say = Say::default();
    say.line(&format!("run directory: {}", dir.display()));
    let signals = watch_signals();
    // Following and recording the run, on the CPUs the bench gives it.
    efc_daemon::cpus::place("efcctl", &cfg.cpus);
    // The configuration every daemon runs (checked), and a word if the
    // launcher that restarts them is gone during the run.
    crate::run_config::record_config(&opts, &config_path, &dir)?;
    let params = opts.resolve()?.0;
    let _launcher_watch = efc_launch::watch::LauncherWatch::start(
        &params.instance,
        crate::launch::state_dir(&params),
        |msg| eprintln!("efcctl: warning: {msg}; the run goes on"),
    );
    // The observer's node and heartbeat are named after the start request.
    let seq = now_ns();
    let bus = opts.open(&efc_daemon::observer::name(seq))?;
    let mut hb = efc_bus::HeartbeatSender::new(&bus, efc_daemon::observer::PERIOD)?;
    hb.beat(0)?;
    let csv = Csv::create(dir.join("iterations.csv"))?;
    let rec_path = dir.join("bus.efcrec");
    let file = RecordFile::create(&rec_path)
        .with_context(|| format!("creating {}", rec_path.display()))?;
    let recorder = Some(
        Recorder::new(&bus, file).map_err(|e| anyhow::anyhow!("{}: {e}", rec_path.display()))?,
    );
    let status = bus.msg_subscriber::<Status>()?;
    let frames = bus.subscriber::<Frame>()?;
    let measure = bus.msg_subscriber::<Measure>()?;
    let applied = bus.subscriber::<DmApplied>()?;
    let requests = bus.msg_publisher::<ControlIn>()?;
    let responses = bus.msg_subscriber::<ControlOut>()?;
    while status.receive()?.is_some() {}
    requests.send(&ControlRequest {
        seq,
        iterations: a.iterations,
        command: ControlCommand::Start as u32,
        mode: efc_daemon::mode_to_wire(mode),
    })?;
    let t0 = Instant::now();
    let mut answered = false;
    while !answered {
        hb.beat_if_due(0)?;
        if let Some(r) = responses.receive()? {
            if r.request_seq == seq {
                let msg = r.message_str();
                if r.code != 0 {
                    bail!("the supervisor refused the run: {msg}");
                }
                answered = true;
            }
            continue;
        }
        if t0.elapsed() > Duration::from_secs(10) {
            bail!("no answer from efc-supervisor (is the instance up? `efcctl status`)");
        }
        responses.wait(Duration::from_millis(50))?;
    }
    say.line(&format!(
        "{}: {} EFC over the bus, {} iterations (instance {})",
        cfg.bench.name,
        a.mode,
        a.iterations,
        bus.params().instance
    ));
    // The supervisor holds the run: if it dies or restarts, the run is lost.
    let mut supervisor = efc_bus::Monitor::new(&bus)?;
    supervisor.watch("efc-supervisor", Duration::from_secs(1));
    let mut o = Observer {
        bus: &bus,
        hb,
        csv,
        recorder,
        rec_path,
        status,
        frames,
        measure,
        applied,
        supervisor,
        say,
        signals,
        dir,
        cfg: &cfg,
        mode: a.mode.name(),
        iterations: a.iterations,
        stall_s: a.stall_s,
        t0,
        // The PSF before: the last unprobed frame of iteration 0 (a
        // saturated one is retaken); after: the last unprobed frame. Frames
        // are matched to their requests; without the request, the first and
        // the last frame.
        f: Follow::default(),
    };
    let end = o.follow()?;
    o.finish(end)
}
