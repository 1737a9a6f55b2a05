//! How `efcctl run` follows its run ([`Observer`]): the telemetry row by
//! row, the recording flushed at record boundaries, the frames and DM
//! states for the products; and how it ends — done, Ctrl-C (paused and let
//! go of), lost (a signal, stdout closed, a write error: the loop is
//! stopped) or the supervisor gone — with the products written where
//! possible (one writer, [`efc_runs::bus_run::write_products`]).

use crate::run::{Exit, control};
use anyhow::bail;
use efc_bus::schema::ControlCommand;
use efc_bus::tap::Recorder;
use efc_bus::topics::{DmApplied, Frame, Measure, Status};
use efc_bus::{HeartbeatSender, Monitor, MsgSubscriber, SliceSubscriber};
use efc_daemon::RunState;
use efc_runs::bus_run::{Csv, Follow, Row, progress_line, write_products};
use efc_runs::record_file::RecordFile;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicI32, Ordering};
use std::time::{Duration, Instant};

const SIGHUP: i32 = 1;
const SIGINT: i32 = 2;
const SIGTERM: i32 = 15;
/// A write beyond the file-size limit (RLIMIT_FSIZE): taken, so the write
/// fails with EFBIG (a write error naming the file) instead of killing.
const SIGXFSZ: i32 = 25;

/// Why `efcctl run` stopped following its run before the end.
#[derive(Debug)]
pub enum Loss {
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
            Loss::Signal(SIGHUP) => "SIGHUP".into(),
            Loss::Signal(SIGINT) => "SIGINT".into(),
            Loss::Signal(SIGTERM) => "SIGTERM".into(),
            Loss::Signal(_) => "a signal".into(),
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

/// The first of SIGINT, SIGTERM, SIGHUP received (its number; 0: none),
/// watched by a thread of its own.
pub fn watch_signals() -> Arc<AtomicI32> {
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
pub struct Say {
    broken: Option<std::io::Error>,
}

impl Say {
    /// Writes `text` and a newline; false once stdout failed.
    pub fn line(&mut self, text: &str) -> bool {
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

/// How the following of the run ended.
pub enum End {
    /// The supervisor went idle: the run completed or ended early.
    Done,
    /// Ctrl-C: the loop is paused and let go of.
    Interrupted,
    /// The observer cannot go on: the loop is stopped.
    Lost(Loss),
    /// The supervisor died or restarted (the message says which).
    Supervisor(String),
}

/// "restarted" or "died" if the supervisor watched by `mon` did since the
/// run started.
fn supervisor_lost(mon: &mut Monitor) -> anyhow::Result<Option<&'static str>> {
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

/// `efcctl run` while it follows its run: its bus endpoints, its files and
/// what it took in.
pub struct Observer<'a> {
    /// The observer's node.
    pub bus: &'a efc_bus::Bus,
    /// Its heartbeat (the supervisor watches it).
    pub hb: HeartbeatSender,
    /// `iterations.csv`.
    pub csv: Csv,
    /// The recording, until it fails or is finished.
    pub recorder: Option<Recorder<RecordFile>>,
    /// The recording's file (`bus.efcrec`).
    pub rec_path: PathBuf,
    /// `loop/status`.
    pub status: MsgSubscriber<Status>,
    /// `camera/frame`.
    pub frames: SliceSubscriber<Frame>,
    /// `measure/request`.
    pub measure: MsgSubscriber<Measure>,
    /// `dm/applied`.
    pub applied: SliceSubscriber<DmApplied>,
    /// Watches the supervisor (its death or restart loses the run).
    pub supervisor: Monitor,
    /// stdout.
    pub say: Say,
    /// The first signal received ([`watch_signals`]).
    pub signals: Arc<AtomicI32>,
    /// The run directory.
    pub dir: PathBuf,
    /// The configuration the daemons run.
    pub cfg: &'a efc_config::Config,
    /// `fiber` or `pixel`.
    pub mode: &'a str,
    /// The iterations asked for.
    pub iterations: u64,
    /// How long the loop may make no progress [s].
    pub stall_s: f64,
    /// When the supervisor took the run.
    pub t0: Instant,
    /// What was taken in.
    pub f: Follow,
}

impl Observer<'_> {
    /// The recording: polled and flushed (at a record boundary) together; a
    /// failure ends it, named.
    fn record(&mut self) -> Result<(), String> {
        let Some(r) = self.recorder.as_mut() else {
            return Ok(());
        };
        match r.poll().and_then(|_| r.flush()) {
            Ok(()) => Ok(()),
            Err(e) => {
                self.recorder = None;
                Err(format!("{}: {e}", self.rec_path.display()))
            }
        }
    }

    /// Takes in the bus's requests, frames and DM states.
    fn take(&mut self) -> anyhow::Result<()> {
        Ok(self.f.take(&self.measure, &self.frames, &self.applied)?)
    }

    /// Takes in a status row: into `iterations.csv` (the error said), and
    /// into the telemetry.
    fn row(&mut self, s: &efc_bus::schema::LoopStatus) -> Result<(), String> {
        let row = Row::of(s, self.t0.elapsed().as_secs_f64());
        let r = self.csv.append(&row);
        self.f.rows.push(row);
        r
    }

    /// Follows the run until it ends, one way or another.
    pub fn follow(&mut self) -> anyhow::Result<End> {
        let mut last_progress = Instant::now();
        let mut paused = false;
        let mut last_check = Instant::now();
        loop {
            self.hb.beat_if_due(0)?;
            if last_check.elapsed() > Duration::from_millis(200) {
                last_check = Instant::now();
                if let Some(how) = supervisor_lost(&mut self.supervisor)? {
                    let m = lost_message(how, self.f.done(), self.iterations, &self.dir);
                    return Ok(End::Supervisor(m));
                }
            }
            if let Err(e) = self.record() {
                return Ok(End::Lost(Loss::Write(e)));
            }
            self.take()?;
            let mut finished = false;
            let mut lost = None;
            while let Some(s) = self.status.receive()? {
                if s.ni_smf.is_finite() {
                    // A negative NI is no result: written as NaN (printed with why).
                    if let Err(e) = self.row(&s) {
                        lost = Some(Loss::Write(e));
                    }
                    if !self
                        .say
                        .line(&progress_line(&s, self.t0.elapsed().as_secs_f64()))
                    {
                        lost = lost.or(self.say.broken.take().map(Loss::Stdout));
                    }
                    last_progress = Instant::now();
                }
                // Paused by an operator: waiting is no stall.
                paused = RunState::from_u32(s.state) == Some(RunState::Paused);
                if RunState::from_u32(s.state) == Some(RunState::Idle) {
                    // Without a row yet, an idle status may be an earlier
                    // run's: the supervisor confirms.
                    finished = !self.f.rows.is_empty()
                        || control(self.bus, ControlCommand::Status)
                            .is_ok_and(|m| m.contains("state idle"));
                }
            }
            if finished {
                return Ok(End::Done);
            }
            if let Some(l) = lost {
                return Ok(End::Lost(l));
            }
            match self.signals.load(Ordering::SeqCst) {
                0 => {}
                SIGINT => return Ok(End::Interrupted),
                n => return Ok(End::Lost(Loss::Signal(n))),
            }
            if paused {
                last_progress = Instant::now();
            }
            if last_progress.elapsed() > Duration::from_secs_f64(self.stall_s) {
                bail!("no progress for {} s; see `efcctl status`", self.stall_s);
            }
            self.status.wait(Duration::from_millis(5))?;
        }
    }

    /// Closes the recording and writes the other products; what failed.
    fn close(&mut self) -> Vec<String> {
        let mut problems = Vec::new();
        if let Some(r) = self.recorder.take()
            && let Err(e) = r.finish()
        {
            problems.push(format!("{}: {e}", self.rec_path.display()));
        }
        let f = std::mem::take(&mut self.f);
        let done = f.rows.clone();
        problems.extend(write_products(&self.dir, self.cfg, self.mode, f));
        self.f.rows = done;
        problems
    }

    /// Ends the run as `end` says; the telemetry, or the error to exit with.
    pub fn finish(mut self, end: End) -> anyhow::Result<Vec<Row>> {
        match end {
            End::Lost(loss) => self.lost(loss),
            End::Interrupted => {
                // Ctrl-C: pause, and let go of the paused run on purpose.
                let paused = control(self.bus, ControlCommand::Pause);
                self.hb.beat(efc_daemon::observer::DETACHED)?;
                let problems = self.close();
                if !problems.is_empty() {
                    bail!("{}", problems.join("; "));
                }
                let r = paused?;
                self.say.last(&format!(
                    "interrupted: {r}; `efcctl resume` continues the run, `efcctl stop` ends it (products so far in {})",
                    self.dir.display()
                ));
                Ok(self.f.rows)
            }
            End::Supervisor(why) => {
                let mut message = why;
                for p in self.close() {
                    message.push_str(&format!("; {p}"));
                }
                bail!(message)
            }
            End::Done => self.done(),
        }
    }

    /// Stops the loop, takes in what it sends until it is idle, and exits
    /// with `loss`'s code.
    fn lost(mut self, loss: Loss) -> anyhow::Result<Vec<Row>> {
        let stop = control(self.bus, ControlCommand::Stop);
        let t_stop = Instant::now();
        let mut idle = false;
        let mut problems = Vec::new();
        while !idle && t_stop.elapsed() < Duration::from_secs(15) {
            self.hb.beat_if_due(0)?;
            if let Err(e) = self.record() {
                problems.push(e);
            }
            self.take()?;
            while let Some(s) = self.status.receive()? {
                if s.ni_smf.is_finite()
                    && let Err(e) = self.row(&s)
                {
                    problems.push(e);
                }
                idle |= RunState::from_u32(s.state) == Some(RunState::Idle);
            }
            self.status.wait(Duration::from_millis(5))?;
        }
        if let Err(e) = stop {
            problems.push(format!("stopping the loop: {e:#}"));
        } else if !idle {
            problems.push("the loop did not report idle within 15 s".into());
        }
        let done = self.f.done();
        problems.extend(self.close());
        let mut message = format!(
            "{}: the loop was stopped after {} of {} iterations (the DM keeps its last \
             correction); products so far in {}",
            loss.describe(),
            done,
            self.iterations,
            self.dir.display()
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

    /// The run went idle: complete, stopped by the operator, or ended early.
    fn done(mut self) -> anyhow::Result<Vec<Row>> {
        // The final PSF is exposed with the last measurement: let it arrive.
        let t_wait = Instant::now();
        // An iteration restarted after a fault has two rows (both kept in
        // iterations.csv): completion is the last iteration's row.
        let done = self.f.done();
        let complete = self
            .f
            .rows
            .last()
            .is_some_and(|r| r.iteration == self.iterations);
        while complete && self.f.last_frame.is_none() && t_wait.elapsed() < Duration::from_secs(5) {
            self.hb.beat_if_due(0)?;
            if let Err(e) = self.record() {
                bail!(e);
            }
            self.take()?;
            self.frames.wait(Duration::from_millis(20))?;
        }
        let counts = self
            .recorder
            .as_ref()
            .map_or(0, |r| r.counts().values().sum::<u64>());
        let problems = self.close();
        if !problems.is_empty() {
            bail!("{}", problems.join("; "));
        }
        if !complete {
            // Why the supervisor ended the run early.
            let why = control(self.bus, ControlCommand::Status).unwrap_or_else(|e| e.to_string());
            // A supervisor terminated mid-run says "idle" as it exits, and the
            // one restarted in its place answers the status: the run was lost
            // with the first, and the message says so.
            if let Some(how) = supervisor_lost(&mut self.supervisor)? {
                bail!(lost_message(how, done, self.iterations, &self.dir));
            }
            let msg = format!(
                "the run ended after {} of {} iterations: {why} (products so far in {})",
                done,
                self.iterations,
                self.dir.display()
            );
            if why.contains("stopped by the operator") {
                self.say.last(&msg);
            } else {
                bail!(msg);
            }
        }
        self.say.last(&format!(
            "{} iterations in {:.1} s; wrote {} ({} messages recorded)",
            done,
            self.t0.elapsed().as_secs_f64(),
            self.dir.display(),
            counts
        ));
        Ok(self.f.rows)
    }
}
