//! `efcctl run`: asks the supervisor of a running instance for a closed-loop
//! run in fiber or pixel mode, shows its progress, records the bus, and
//! writes the run products (docs/ARCHITECTURE.md §10): the config used,
//! `iterations.csv` (SMF NI and camera dark-hole NI), `ni.png`, the DM
//! surface (FITS, PNG), the PSF before and after (FITS, PNG: the unprobed
//! frames of the first and last iteration) and the bus recording
//! `bus.efcrec`.
//!
//! The loop belongs to the run, and `efcctl run` is its observer
//! ([`efc_daemon::observer`]): it beats on the bus for the whole run, and
//! when it cannot follow the run any more — SIGTERM, SIGHUP, its stdout
//! closed (`| head`), a write error of a product (a full disk) — it stops
//! the loop (the DM keeps its last correction), takes in what the loop
//! sent until it is idle, and closes its files: `iterations.csv` (a row
//! written as each iteration is reported) and the recording (flushed at
//! record boundaries, cut back to one after a write error) stay valid, and
//! the other products are written where possible. A killed `efcctl run`
//! (SIGKILL) has its run stopped by the supervisor. Ctrl-C pauses the loop
//! and lets go of it (`efcctl resume`, `efcctl stop`). Errors name the file.
//!
//! The observer protocol (efc-supervisor has the same constants): `efcctl
//! run` opens its node as [`efc_daemon::observer::name`]`(start request seq)` and beats
//! every [`efc_daemon::observer::PERIOD`]; the supervisor ends the run when that process
//! is gone, pauses the loop while its heartbeat is overdue, and forgets it
//! after a heartbeat of state [`efc_daemon::observer::DETACHED`] (Ctrl-C).

use crate::InputError;
use crate::bus::BusOpts;
use crate::maps::{card, to_image, write_fits};
use crate::record_file::RecordFile;
use anyhow::{Context, bail};
use efc_bus::clock::now_ns;
use efc_bus::schema::{ControlCommand, ControlRequest, LoopStatus, MeasureRole};
use efc_bus::tap::Recorder;
use efc_bus::topics::{ControlIn, ControlOut, DmApplied, Frame, Measure, Status};
use efc_daemon::Mode;
use efc_io::fits::CardValue;
use efc_io::plot::{PALETTE, PlotOptions, Series, write_line_plot};
use efc_io::render::{Colormap, Scale, write_png};
use nalgebra::{DMatrix, DVector};
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicI32, Ordering};
use std::time::{Duration, Instant};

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
    #[arg(long, default_value = "fiber", value_parser = ["fiber", "pixel"])]
    pub mode: String,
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

/// One line of telemetry.
#[derive(Debug, Clone)]
pub struct Row {
    /// Iteration.
    pub iteration: u64,
    /// SMF NI measured.
    pub ni_smf: f64,
    /// Mean camera NI over the dark-hole pixels (NaN without a frame).
    pub ni_camera: f64,
    /// DM RMS [m].
    pub dm_rms_m: f64,
    /// DM P-V [m].
    pub dm_pv_m: f64,
    /// Seconds since the start.
    pub t_s: f64,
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

/// Why `efcctl run` stopped following its run before the end.
#[derive(Debug)]
enum Loss {
    /// A signal (its number): SIGTERM or SIGHUP.
    Signal(i32),
    /// stdout's reader went away (`| head`).
    Stdout(std::io::Error),
    /// Writing a product failed (the message names the file).
    Write(String),
}

impl Loss {
    fn describe(&self) -> String {
        match self {
            Loss::Signal(n) => signal_name(*n).to_string(),
            Loss::Stdout(e) => format!("stdout closed ({e})"),
            Loss::Write(e) => format!("write error: {e}"),
        }
    }

    fn code(&self) -> u8 {
        match self {
            Loss::Signal(n) => 128u8.saturating_add(u8::try_from(*n).unwrap_or(0)),
            Loss::Stdout(_) => 141,
            Loss::Write(_) => 1,
        }
    }
}

fn signal_name(n: i32) -> &'static str {
    match n {
        SIGHUP => "SIGHUP",
        SIGINT => "SIGINT",
        SIGTERM => "SIGTERM",
        _ => "a signal",
    }
}

const SIGHUP: i32 = 1;
const SIGINT: i32 = 2;
const SIGTERM: i32 = 15;
/// A write beyond the file-size limit (RLIMIT_FSIZE): taken, so the write
/// fails with EFBIG (a write error naming the file) instead of killing.
const SIGXFSZ: i32 = 25;

/// The first of SIGINT, SIGTERM, SIGHUP received (its number; 0: none),
/// watched by a thread of its own.
fn watch_signals() -> Arc<AtomicI32> {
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
struct Say {
    broken: Option<std::io::Error>,
}

impl Say {
    /// Writes `text` and a newline; false once stdout failed.
    fn line(&mut self, text: &str) -> bool {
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
    fn last(&mut self, text: &str) {
        if !self.line(text) {
            eprintln!("{text}");
        }
    }
}

/// `iterations.csv`, a row appended as each iteration is reported; a row
/// that cannot be written whole is cut off again.
struct Csv {
    file: std::fs::File,
    path: PathBuf,
    len: u64,
}

/// The first line of `iterations.csv`.
const CSV_HEADER: &str = "iteration,smf_ni,camera_ni,dm_rms_nm,dm_pv_nm,t_s\n";

impl Csv {
    fn create(path: PathBuf) -> anyhow::Result<Csv> {
        let mut file =
            std::fs::File::create(&path).with_context(|| format!("creating {}", path.display()))?;
        file.write_all(CSV_HEADER.as_bytes())
            .with_context(|| format!("writing {}", path.display()))?;
        Ok(Csv {
            file,
            path,
            len: CSV_HEADER.len() as u64,
        })
    }

    fn append(&mut self, r: &Row) -> Result<(), String> {
        let line = format!(
            "{},{:e},{:e},{},{},{}\n",
            r.iteration,
            r.ni_smf,
            r.ni_camera,
            r.dm_rms_m * 1e9,
            r.dm_pv_m * 1e9,
            r.t_s
        );
        match self.file.write_all(line.as_bytes()) {
            Ok(()) => {
                self.len += line.len() as u64;
                Ok(())
            }
            Err(e) => {
                let _ = self.file.set_len(self.len);
                Err(format!(
                    "{}: {e} (it ends with the row of the iteration before)",
                    self.path.display()
                ))
            }
        }
    }
}

/// How the following of the run ended.
enum End {
    /// The supervisor went idle: the run completed or ended early.
    Done,
    /// Ctrl-C: the loop is paused and let go of.
    Interrupted,
    /// The observer cannot go on: the loop is stopped.
    Lost(Loss),
    /// The supervisor died or restarted (the message says which).
    Supervisor(String),
}

/// What `efcctl run` takes in while it follows the run.
struct Follow {
    roles: Roles,
    first_frame: Option<FrameData>,
    last_frame: Option<FrameData>,
    last_dm: Option<Vec<f64>>,
    rows: Vec<Row>,
}

impl Follow {
    /// Takes in measurement requests, frames and DM states.
    fn take(
        &mut self,
        measure: &efc_bus::MsgSubscriber<Measure>,
        frames: &efc_bus::SliceSubscriber<Frame>,
        applied: &efc_bus::SliceSubscriber<DmApplied>,
    ) -> anyhow::Result<()> {
        while let Some(r) = measure.receive()? {
            self.roles
                .insert(r.req_seq, (r.iteration, MeasureRole::from_u32(r.role)));
        }
        while let Some(f) = frames.receive()? {
            let frame = (*f.header(), f.payload().to_vec());
            keep_frame(
                frame,
                &self.roles,
                &mut self.first_frame,
                &mut self.last_frame,
            );
        }
        while let Some(s) = applied.receive()? {
            self.last_dm = Some(s.payload().to_vec());
        }
        Ok(())
    }
}

/// The recording: polled and flushed (at a record boundary) together; a
/// failure ends it, named.
fn record(recorder: &mut Option<Recorder<RecordFile>>, path: &Path) -> Result<(), String> {
    let Some(r) = recorder.as_mut() else {
        return Ok(());
    };
    match r.poll().and_then(|_| r.flush()) {
        Ok(()) => Ok(()),
        Err(e) => {
            *recorder = None;
            Err(format!("{}: {e}", path.display()))
        }
    }
}

/// Runs the loop and writes the products; returns the telemetry.
pub fn run(a: &RunArgs) -> anyhow::Result<Vec<Row>> {
    let mode = match a.mode.as_str() {
        "fiber" => Mode::Fiber,
        "pixel" => Mode::Pixel,
        other => return Err(InputError(format!("unknown mode `{other}` (fiber or pixel)")).into()),
    };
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
    let dir = crate::rundir::prepare(a.out.as_deref(), a.force, Path::new("runs"), unix_s)?;
    let mut say = Say::default();
    say.line(&format!("run directory: {}", dir.display()));
    let signals = watch_signals();
    // Following and recording the run, on the CPUs the bench gives it.
    efc_daemon::cpus::place("efcctl", &cfg.cpus);
    // The configuration every daemon runs (checked), and a word if the
    // launcher that restarts them is gone during the run.
    crate::launch::record_config(&opts, &config_path, &dir)?;
    let _launcher_watch = crate::launch::LauncherWatch::start(&opts.resolve()?.0);
    // The observer's node and heartbeat are named after the start request.
    let seq = now_ns();
    let bus = opts.open(&efc_daemon::observer::name(seq))?;
    let mut hb = efc_bus::HeartbeatSender::new(&bus, efc_daemon::observer::PERIOD)?;
    hb.beat(0)?;
    let mut csv = Csv::create(dir.join("iterations.csv"))?;
    let rec_path = dir.join("bus.efcrec");
    let file = RecordFile::create(&rec_path)
        .with_context(|| format!("creating {}", rec_path.display()))?;
    let mut recorder = Some(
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
    // The PSF before: the last unprobed frame of iteration 0 (a saturated
    // one is retaken); after: the last unprobed frame. Frames are matched to
    // their requests; without the request, the first and the last frame.
    let mut f = Follow {
        roles: Roles::new(),
        first_frame: None,
        last_frame: None,
        last_dm: None,
        rows: Vec::new(),
    };
    let mut last_progress = Instant::now();
    let mut paused = false;
    // The supervisor holds the run: if it dies or restarts, the run is lost.
    let mut supervisor = efc_bus::Monitor::new(&bus)?;
    supervisor.watch("efc-supervisor", Duration::from_secs(1));
    let mut last_check = Instant::now();
    let end = loop {
        hb.beat_if_due(0)?;
        if last_check.elapsed() > Duration::from_millis(200) {
            last_check = Instant::now();
            if let Some(how) = supervisor_lost(&mut supervisor)? {
                let done = f.rows.last().map_or(0, |r| r.iteration);
                break End::Supervisor(lost_message(how, done, a.iterations, &dir));
            }
        }
        if let Err(e) = record(&mut recorder, &rec_path) {
            break End::Lost(Loss::Write(e));
        }
        f.take(&measure, &frames, &applied)?;
        let mut finished = false;
        let mut lost = None;
        while let Some(s) = status.receive()? {
            if s.ni_smf.is_finite() {
                // A negative NI is no result: written as NaN (printed with why).
                let row = row_of(&s, t0);
                if let Err(e) = csv.append(&row) {
                    lost = Some(Loss::Write(e));
                }
                f.rows.push(row);
                if !say.line(&row_text(&s, t0)) {
                    lost = lost.or(say.broken.take().map(Loss::Stdout));
                }
                last_progress = Instant::now();
            }
            // Paused by an operator: waiting is no stall.
            paused = efc_daemon::RunState::from_u32(s.state) == Some(efc_daemon::RunState::Paused);
            if efc_daemon::RunState::from_u32(s.state) == Some(efc_daemon::RunState::Idle) {
                // Without a row yet, an idle status may be an earlier
                // run's: the supervisor confirms.
                finished = !f.rows.is_empty()
                    || control(&bus, ControlCommand::Status)
                        .is_ok_and(|m| m.contains("state idle"));
            }
        }
        if finished {
            break End::Done;
        }
        if let Some(l) = lost {
            break End::Lost(l);
        }
        match signals.load(Ordering::SeqCst) {
            0 => {}
            SIGINT => break End::Interrupted,
            n => break End::Lost(Loss::Signal(n)),
        }
        if paused {
            last_progress = Instant::now();
        }
        if last_progress.elapsed() > Duration::from_secs_f64(a.stall_s) {
            bail!("no progress for {} s; see `efcctl status`", a.stall_s);
        }
        status.wait(Duration::from_millis(5))?;
    };
    let done_iterations = |f: &Follow| f.rows.last().map_or(0, |r| r.iteration);
    match end {
        End::Lost(loss) => {
            // Stop the loop, then take in what it sends until it is idle.
            let stop = control(&bus, ControlCommand::Stop);
            let t_stop = Instant::now();
            let mut idle = false;
            let mut late = Vec::new();
            while !idle && t_stop.elapsed() < Duration::from_secs(15) {
                hb.beat_if_due(0)?;
                if let Err(e) = record(&mut recorder, &rec_path) {
                    late.push(e);
                }
                f.take(&measure, &frames, &applied)?;
                while let Some(s) = status.receive()? {
                    if s.ni_smf.is_finite() {
                        let row = row_of(&s, t0);
                        if let Err(e) = csv.append(&row) {
                            late.push(e);
                        }
                        f.rows.push(row);
                    }
                    idle |=
                        efc_daemon::RunState::from_u32(s.state) == Some(efc_daemon::RunState::Idle);
                }
                status.wait(Duration::from_millis(5))?;
            }
            let mut problems = late;
            if let Err(e) = stop {
                problems.push(format!("stopping the loop: {e:#}"));
            } else if !idle {
                problems.push("the loop did not report idle within 15 s".into());
            }
            if let Some(r) = recorder.take()
                && let Err(e) = r.finish()
            {
                problems.push(format!("{}: {e}", rec_path.display()));
            }
            let done = done_iterations(&f);
            problems.extend(write_products(
                &dir,
                &cfg,
                &a.mode,
                &f.rows,
                f.first_frame,
                f.last_frame,
                f.last_dm,
            ));
            let mut message = format!(
                "{}: the loop was stopped after {} of {} iterations (the DM keeps its last \
                 correction); products so far in {}",
                loss.describe(),
                done,
                a.iterations,
                dir.display()
            );
            for p in problems {
                message.push_str(&format!("; {p}"));
            }
            Err(Exit {
                code: loss.code(),
                message,
            }
            .into())
        }
        End::Interrupted => {
            // Ctrl-C: pause, and let go of the paused run on purpose.
            let paused = control(&bus, ControlCommand::Pause);
            hb.beat(efc_daemon::observer::DETACHED)?;
            let mut problems = Vec::new();
            if let Some(r) = recorder.take()
                && let Err(e) = r.finish()
            {
                problems.push(format!("{}: {e}", rec_path.display()));
            }
            problems.extend(write_products(
                &dir,
                &cfg,
                &a.mode,
                &f.rows,
                f.first_frame,
                f.last_frame,
                f.last_dm,
            ));
            if !problems.is_empty() {
                bail!("{}", problems.join("; "));
            }
            let r = paused?;
            say.last(&format!(
                "interrupted: {r}; `efcctl resume` continues the run, `efcctl stop` ends it (products so far in {})",
                dir.display()
            ));
            Ok(f.rows)
        }
        End::Supervisor(why) => {
            let mut problems = Vec::new();
            if let Some(r) = recorder.take()
                && let Err(e) = r.finish()
            {
                problems.push(format!("{}: {e}", rec_path.display()));
            }
            problems.extend(write_products(
                &dir,
                &cfg,
                &a.mode,
                &f.rows,
                f.first_frame,
                f.last_frame,
                f.last_dm,
            ));
            let mut message = why;
            for p in problems {
                message.push_str(&format!("; {p}"));
            }
            bail!(message)
        }
        End::Done => {
            // The final PSF is exposed with the last measurement: let it arrive.
            let t_wait = Instant::now();
            // An iteration restarted after a fault has two rows (both kept in
            // iterations.csv): completion is the last iteration's row.
            let done = done_iterations(&f);
            let complete = f.rows.last().is_some_and(|r| r.iteration == a.iterations);
            while complete && f.last_frame.is_none() && t_wait.elapsed() < Duration::from_secs(5) {
                hb.beat_if_due(0)?;
                if let Err(e) = record(&mut recorder, &rec_path) {
                    bail!(e);
                }
                f.take(&measure, &frames, &applied)?;
                frames.wait(Duration::from_millis(20))?;
            }
            let counts = recorder
                .as_ref()
                .map_or(0, |r| r.counts().values().sum::<u64>());
            let mut problems = Vec::new();
            if let Some(r) = recorder.take()
                && let Err(e) = r.finish()
            {
                problems.push(format!("{}: {e}", rec_path.display()));
            }
            problems.extend(write_products(
                &dir,
                &cfg,
                &a.mode,
                &f.rows,
                f.first_frame,
                f.last_frame,
                f.last_dm,
            ));
            if !problems.is_empty() {
                bail!("{}", problems.join("; "));
            }
            if !complete {
                // Why the supervisor ended the run early.
                let why = control(&bus, ControlCommand::Status).unwrap_or_else(|e| e.to_string());
                // A supervisor terminated mid-run says "idle" as it exits, and the
                // one restarted in its place answers the status: the run was lost
                // with the first, and the message says so.
                if let Some(how) = supervisor_lost(&mut supervisor)? {
                    bail!(lost_message(how, done, a.iterations, &dir));
                }
                let msg = format!(
                    "the run ended after {} of {} iterations: {why} (products so far in {})",
                    done,
                    a.iterations,
                    dir.display()
                );
                if why.contains("stopped by the operator") {
                    say.last(&msg);
                } else {
                    bail!(msg);
                }
            }
            say.last(&format!(
                "{} iterations in {:.1} s; wrote {} ({} messages recorded)",
                done,
                t0.elapsed().as_secs_f64(),
                dir.display(),
                counts
            ));
            Ok(f.rows)
        }
    }
}

/// Iteration and role of each measurement request, by `req_seq`.
type Roles = std::collections::BTreeMap<u64, (u64, Option<MeasureRole>)>;
/// A frame's header and pixels [ADU].
type FrameData = (efc_bus::schema::FrameHeader, Vec<f32>);

/// Keeps `frame` as the PSF before (an unprobed frame of iteration 0) or
/// after (a later unprobed frame); by arrival when its request is unknown.
/// "restarted" or "died" if the supervisor watched by `mon` did since the
/// run started.
fn supervisor_lost(mon: &mut efc_bus::Monitor) -> anyhow::Result<Option<&'static str>> {
    Ok(mon
        .poll()?
        .into_iter()
        .find(|d| d.name == "efc-supervisor")
        .and_then(|d| {
            if d.restarts > 0 {
                Some("restarted")
            } else if d.liveness == efc_bus::Liveness::Dead {
                Some("died")
            } else {
                None
            }
        }))
}

/// Why a run (of `total` iterations, products in `dir`) whose supervisor
/// was lost (`how`) after `done` iterations ended.
fn lost_message(how: &str, done: u64, total: u64, dir: &Path) -> String {
    format!(
        "efc-supervisor {how} during the run after {done} of {total} iterations: the run is lost \
         (the DM writer put the DM in its safe state); products so far in {}",
        dir.display()
    )
}

fn keep_frame(
    frame: FrameData,
    roles: &Roles,
    first: &mut Option<FrameData>,
    last: &mut Option<FrameData>,
) {
    match roles.get(&frame.0.req_seq) {
        Some((0, Some(MeasureRole::Unprobed))) => *first = Some(frame),
        Some((_, Some(MeasureRole::Unprobed))) => *last = Some(frame),
        Some(_) => {}
        None if first.is_none() => *first = Some(frame),
        None => *last = Some(frame),
    }
}

/// The row of iteration status `s`, `t0` being the run's start.
fn row_of(s: &LoopStatus, t0: Instant) -> Row {
    let valid = |ni: f64| efc_wfsc::metrics::reportable_ni(ni).unwrap_or(f64::NAN);
    Row {
        iteration: s.iteration,
        ni_smf: valid(s.ni_smf),
        ni_camera: valid(s.ni_camera),
        dm_rms_m: s.dm_rms_m,
        dm_pv_m: s.dm_pv_m,
        t_s: t0.elapsed().as_secs_f64(),
    }
}

/// The progress line of iteration status `s` (a negative NI printed as
/// invalid, saying why).
fn row_text(s: &LoopStatus, t0: Instant) -> String {
    use efc_wfsc::metrics::{InvalidNi, reportable_ni};
    let camera = match reportable_ni(s.ni_camera) {
        Ok(ni) => format!("  camera NI {ni:.3e}"),
        Err(InvalidNi::NonFinite(_)) => String::new(),
        Err(e) => format!("  camera NI invalid, {e}"),
    };
    let smf = match reportable_ni(s.ni_smf) {
        Ok(ni) => format!("{ni:.3e}"),
        Err(e) => format!("invalid, {e}"),
    };
    format!(
        "it {:3}  SMF NI {smf}{camera}  DM rms {:6.2} nm  t {:7.2} s",
        s.iteration,
        s.dm_rms_m * 1e9,
        t0.elapsed().as_secs_f64()
    )
}

/// Writes the products other than `iterations.csv` (written row by row)
/// and the recording into `dir`, each where possible; returns what failed,
/// each naming its file.
fn write_products(
    dir: &Path,
    cfg: &efc_config::Config,
    mode: &str,
    rows: &[Row],
    before: Option<FrameData>,
    after: Option<FrameData>,
    dm: Option<Vec<f64>>,
) -> Vec<String> {
    let mut problems = Vec::new();
    let bench =
        match efc_optics::Bench::new(&cfg.optics, &efc_optics::Band::mono(cfg.optics.lambda0_nm)) {
            Ok(b) => Some(b),
            Err(e) => {
                problems.push(format!("the bench model for dm.fits and the PSFs: {e}"));
                None
            }
        };
    let mut attempt = |what: &str, r: anyhow::Result<()>| {
        if let Err(e) = r {
            let (path, e) = (dir.join(what).display().to_string(), format!("{e:#}"));
            // Named once: some writers name their file themselves.
            problems.push(if e.contains(&path) {
                e
            } else {
                format!("{path}: {e}")
            });
        }
    };
    if !rows.is_empty() {
        let mut series = vec![Series {
            label: "SMF NI (photodiode)".into(),
            x: rows.iter().map(|r| r.iteration as f64).collect(),
            y: rows.iter().map(|r| r.ni_smf.max(1e-30)).collect(),
            color: PALETTE[0],
            marker: true,
        }];
        let cam: Vec<&Row> = rows.iter().filter(|r| r.ni_camera.is_finite()).collect();
        if !cam.is_empty() {
            series.push(Series {
                label: "camera NI (dark-hole mean)".into(),
                x: cam.iter().map(|r| r.iteration as f64).collect(),
                y: cam.iter().map(|r| r.ni_camera.max(1e-30)).collect(),
                color: PALETTE[1],
                marker: true,
            });
        }
        let opts = PlotOptions {
            width: 800,
            height: 560,
            title: format!("{}: {mode} EFC over the bus", cfg.bench.name),
            x_label: "iteration".into(),
            y_label: "normalized intensity".into(),
            log_y: true,
        };
        attempt(
            "ni.png",
            write_line_plot(&dir.join("ni.png"), &series, &opts).map_err(Into::into),
        );
    }
    let Some(bench) = bench else {
        return problems;
    };
    if let Some(u) = dm {
        let surface = bench.dm().surface(&DVector::from_column_slice(&u));
        let nm = surface.map(|v| v * 1e9);
        attempt(
            "dm.fits",
            write_fits(
                &dir.join("dm.fits"),
                &nm,
                &[card("BUNIT", CardValue::Str("nm".into()), "DM surface")],
            ),
        );
        let max_abs = nm.amax().max(1e-3);
        attempt(
            "dm.png",
            write_png(
                &dir.join("dm.png"),
                &to_image(&nm),
                Scale::SymmetricLinear { max_abs },
                Colormap::Diverging,
                &[],
                4,
            )
            .map_err(Into::into),
        );
    }
    let cam = efc_hw::detectors::CameraModel::new(cfg.plant.camera.as_ref(), cfg.camera.exposure_s);
    for (name, frame) in [("psf_before", before), ("psf_after", after)] {
        let Some((h, px)) = frame else { continue };
        let n = h.width as usize;
        let e_peak = cam.electrons_at_peak(h.exposure_s);
        let off = cam.offset_adu();
        let img = DMatrix::from_fn(n, n, |i, j| (px[i * n + j] as f64 - off) / e_peak);
        attempt(
            &format!("{name}.fits"),
            crate::simulate::save_psf(dir, name, &bench, &img),
        );
    }
    problems
}

/// Arguments of `efcctl demo`.
#[derive(clap::Args, Debug, Clone)]
pub struct DemoArgs {
    /// Bench configuration.
    #[arg(long, default_value = "config/hcst-t.toml")]
    pub config: PathBuf,
    /// Control iterations.
    #[arg(long, default_value_t = 10, allow_negative_numbers = true, value_parser = crate::flags::count_in(0..=crate::flags::MAX_ITERATIONS))]
    pub iterations: u64,
    /// Run directory (default `runs/demo`, which each demo replaces: the
    /// earlier demo's products are removed first). Another directory must
    /// be new or empty unless `--force`, as for `efcctl run`.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Take a non-empty `--out`, replacing the earlier run's products.
    #[arg(long)]
    pub force: bool,
    /// Instance name (default: the config's).
    #[arg(long)]
    pub instance: Option<String>,
    /// iceoryx2 prefix (default: the config's).
    #[arg(long)]
    pub prefix: Option<String>,
    /// What is sensed and nulled: fiber (the photodiode) or pixel (the
    /// camera's dark hole around the fiber).
    #[arg(long, default_value = "fiber", value_parser = ["fiber", "pixel"])]
    pub mode: String,
}

/// `efcctl demo`: `up`, `run`, `down` (always down, even if the run fails).
pub fn demo(a: &DemoArgs) -> anyhow::Result<()> {
    // The run directory is checked before anything starts.
    let (out, force) = match &a.out {
        Some(o) => (o.clone(), a.force),
        None => (PathBuf::from("runs/demo"), true),
    };
    crate::rundir::prepare(Some(&out), force, Path::new("runs"), 0)?;
    let exe = std::env::current_exe().context("locating efcctl")?;
    let mut bus_args = vec!["--config".to_string(), a.config.display().to_string()];
    if let Some(i) = &a.instance {
        bus_args.extend(["--instance".into(), i.clone()]);
    }
    if let Some(p) = &a.prefix {
        bus_args.extend(["--prefix".into(), p.clone()]);
    }
    let status = std::process::Command::new(&exe)
        .arg("up")
        .args(&bus_args)
        .status()?;
    if !status.success() {
        let _ = std::process::Command::new(&exe)
            .arg("down")
            .args(&bus_args)
            .status();
        bail!("efcctl up failed ({status})");
    }
    let result = run(&RunArgs {
        opts: BusOpts {
            config: Some(a.config.clone()),
            instance: a.instance.clone(),
            prefix: a.prefix.clone(),
            root: None,
        },
        iterations: a.iterations,
        mode: a.mode.clone(),
        out: Some(out),
        force,
        stall_s: 120.0,
    });
    let down = std::process::Command::new(&exe)
        .arg("down")
        .args(&bus_args)
        .status()?;
    let rows = result?;
    if !down.success() {
        bail!("efcctl down failed ({down})");
    }
    if let (Some(f), Some(l)) = (rows.first(), rows.last()) {
        println!(
            "demo: SMF NI {:.2e} → {:.2e} ({:.0}× in {} iterations)",
            f.ni_smf,
            l.ni_smf,
            f.ni_smf / l.ni_smf,
            l.iteration
        );
        if f.ni_camera.is_finite() && l.ni_camera.is_finite() {
            println!(
                "demo: camera dark-hole NI {:.2e} → {:.2e} ({:.0}×)",
                f.ni_camera,
                l.ni_camera,
                f.ni_camera / l.ni_camera
            );
        }
    }
    Ok(())
}

/// Sends one control request to the supervisor and returns its answer.
pub fn control(bus: &efc_bus::Bus, command: ControlCommand) -> anyhow::Result<String> {
    let requests = bus.msg_publisher::<ControlIn>()?;
    let responses = bus.msg_subscriber::<ControlOut>()?;
    let seq = now_ns();
    requests.send(&ControlRequest {
        seq,
        iterations: 0,
        command: command as u32,
        mode: 0,
    })?;
    let t0 = Instant::now();
    loop {
        while let Some(r) = responses.receive()? {
            if r.request_seq == seq {
                let msg = r.message_str();
                let state = efc_daemon::RunState::from_u32(r.state)
                    .map_or("unknown".to_string(), |s| format!("{s:?}").to_lowercase());
                if r.code != 0 {
                    bail!(
                        "the supervisor refused {command:?}: {msg} (state {state}, iteration {})",
                        r.iteration
                    );
                }
                return Ok(format!("{msg}; state {state}, iteration {}", r.iteration));
            }
        }
        if t0.elapsed() > Duration::from_secs(5) {
            bail!("no answer from efc-supervisor (is the instance up? `efcctl status`)");
        }
        responses.wait(Duration::from_millis(50))?;
    }
}

/// Arguments of `efcctl pause`, `resume`, `stop`.
#[derive(clap::Args, Debug, Clone)]
pub struct ControlArgs {
    #[command(flatten)]
    pub opts: BusOpts,
}

/// `efcctl pause|resume|stop`.
pub fn control_cmd(a: &ControlArgs, command: ControlCommand) -> anyhow::Result<()> {
    let opts = BusOpts {
        config: Some(
            a.opts
                .config
                .clone()
                .unwrap_or_else(|| PathBuf::from("config/hcst-t.toml")),
        ),
        ..a.opts.clone()
    };
    let bus = opts.open(&format!("efcctl-control-{}", std::process::id()))?;
    println!("{}", control(&bus, command)?);
    Ok(())
}
