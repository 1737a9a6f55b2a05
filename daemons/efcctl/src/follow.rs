//! How `efcctl run` follows its run ([`Observer`]): the telemetry row by
//! row, the recording flushed at record boundaries, the frames and DM
//! states for the products; and how it ends — done, Ctrl-C (paused and let
//! go of), lost (a signal, stdout closed, a write error: the loop is
//! stopped) or the supervisor gone ([`End`]; the ends are
//! [`crate::run_end`]'s).

use crate::run::control;
use crate::signals::{Loss, SIGINT, Say};
use anyhow::bail;
use efc_bus::schema::ControlCommand;
use efc_bus::tap::Recorder;
use efc_bus::topics::{DmApplied, Frame, Measure, Status};
use efc_bus::{HeartbeatSender, Monitor, MsgSubscriber, SliceSubscriber};
use efc_daemon::RunState;
use efc_runs::bus_run::{Csv, Follow, Row, progress_line};
use efc_runs::observe::{self, lost_message};
use efc_runs::record_file::RecordFile;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicI32, Ordering};
use std::time::{Duration, Instant};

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
pub fn supervisor_lost(mon: &mut Monitor) -> anyhow::Result<Option<&'static str>> {
    Ok(observe::supervisor_lost(&mon.poll()?))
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
    pub fn record(&mut self) -> Result<(), String> {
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
    pub fn take(&mut self) -> anyhow::Result<()> {
        Ok(self.f.take(&self.measure, &self.frames, &self.applied)?)
    }

    /// Takes in a status row: into `iterations.csv` (the error said), and
    /// into the telemetry.
    pub fn row(&mut self, s: &efc_bus::schema::LoopStatus) -> Result<(), String> {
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
}
