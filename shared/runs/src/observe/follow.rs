//! How the observer follows its run ([`Observer::follow`]): the telemetry
//! row by row, the recording flushed at record boundaries, the frames and
//! DM states for the products; and how it ends ([`End`]): done, Ctrl-C
//! (paused and let go of), lost (a signal, stdout closed, a write error:
//! the loop is stopped), the supervisor gone, or no progress ([`Stall`]).

use super::session::Observer;
use super::{Loss, SIGINT, lost_message};
use crate::RunsError;
use crate::bus_run::progress_line;
use crate::control::control;
use efc_bus::schema::ControlCommand;
use efc_sequencer::RunState;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

/// How the following of the run ended.
#[derive(Debug)]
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

/// The end that the signal numbered `n` makes (0: none received): Ctrl-C
/// lets go of the run, another signal loses it.
pub fn signal_end(n: i32) -> Option<End> {
    match n {
        0 => None,
        SIGINT => Some(End::Interrupted),
        n => Some(End::Lost(Loss::Signal(n))),
    }
}

/// The stall rule: the loop must report an iteration within `limit_s` [s]
/// of the last one (or of the start); time paused by an operator is no
/// stall.
#[derive(Debug, Clone)]
pub struct Stall {
    limit_s: f64,
    last: Instant,
    paused: bool,
}

impl Stall {
    /// The rule for a limit of `limit_s` [s], counted from `now`.
    pub fn new(limit_s: f64, now: Instant) -> Stall {
        Stall {
            limit_s,
            last: now,
            paused: false,
        }
    }

    /// An iteration was reported at `now`.
    pub fn progress(&mut self, now: Instant) {
        self.last = now;
    }

    /// The run's state as last reported: paused or not.
    pub fn paused(&mut self, paused: bool) {
        self.paused = paused;
    }

    /// Whether the loop has made no progress for longer than the limit at
    /// `now` (while it is paused, the clock restarts).
    pub fn stalled(&mut self, now: Instant) -> bool {
        if self.paused {
            self.last = now;
        }
        let limit = Duration::try_from_secs_f64(self.limit_s).unwrap_or(Duration::MAX);
        now.saturating_duration_since(self.last) > limit
    }

    /// The error of a stalled run.
    pub fn error(&self) -> RunsError {
        RunsError::Failed(format!(
            "no progress for {} s; see `efcctl status`",
            self.limit_s
        ))
    }
}

impl Observer<'_> {
    /// Follows the run until it ends, one way or another; a stall is an
    /// error.
    pub fn follow(&mut self) -> Result<End, RunsError> {
        let mut stall = Stall::new(self.stall_s, Instant::now());
        let mut last_check = Instant::now();
        loop {
            self.hb.beat_if_due(0)?;
            if last_check.elapsed() > Duration::from_millis(200) {
                last_check = Instant::now();
                if let Some(how) = self.supervisor_lost()? {
                    let m = lost_message(how, self.f.done(), self.iterations, &self.dir);
                    return Ok(End::Supervisor(m));
                }
            }
            if let Err(e) = self.record() {
                return Ok(End::Lost(Loss::Write(e)));
            }
            self.take()?;
            let (finished, lost) = self.statuses(&mut stall)?;
            if finished {
                return Ok(End::Done);
            }
            if let Some(l) = lost {
                return Ok(End::Lost(l));
            }
            if let Some(end) = signal_end(self.signals.load(Ordering::SeqCst)) {
                return Ok(end);
            }
            if stall.stalled(Instant::now()) {
                return Err(stall.error());
            }
            self.status.wait(Duration::from_millis(5))?;
        }
    }

    /// Takes in the statuses received: each iteration's row and progress
    /// line, the run's state; whether the run went idle, and what lost it.
    fn statuses(&mut self, stall: &mut Stall) -> Result<(bool, Option<Loss>), RunsError> {
        let mut finished = false;
        let mut lost = None;
        while let Some(s) = self.status.receive()? {
            if s.ni_smf.is_finite() {
                // A negative NI is no result: written as NaN (printed with why).
                if let Err(e) = self.row(&s) {
                    lost = Some(Loss::Write(e));
                }
                let t_s = self.t0.elapsed().as_secs_f64();
                let line = match (self.say.is_json(), self.f.rows.last()) {
                    (true, Some(row)) => row.json_line(&self.columns),
                    _ => progress_line(&s, t_s),
                };
                if !self.say.data(&line) {
                    lost = lost.or(self.say.broken.take().map(Loss::Stdout));
                }
                stall.progress(Instant::now());
            }
            // Paused by an operator: waiting is no stall.
            let state = RunState::from_u32(s.state);
            stall.paused(state == Some(RunState::Paused));
            if state == Some(RunState::Idle) {
                // Without a row yet, an idle status may be an earlier
                // run's: the supervisor confirms.
                finished = !self.f.rows.is_empty()
                    || control(&self.bus, ControlCommand::Status)
                        .is_ok_and(|m| m.contains("state idle"));
            }
        }
        Ok((finished, lost))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_run_stalls_without_progress_unless_paused() {
        let t0 = Instant::now();
        let s = |x: f64| t0 + Duration::from_secs_f64(x);
        let mut stall = Stall::new(1.0, t0);
        assert!(!stall.stalled(s(0.5)));
        assert!(stall.stalled(s(1.5)));
        stall.progress(s(1.2));
        assert!(!stall.stalled(s(2.0)));
        // Paused: the clock restarts each time it is looked at.
        stall.paused(true);
        assert!(!stall.stalled(s(5.0)));
        stall.paused(false);
        assert!(!stall.stalled(s(5.9)));
        assert!(stall.stalled(s(6.1)));
        assert_eq!(
            stall.error().to_string(),
            "no progress for 1 s; see `efcctl status`"
        );
        // A limit beyond any duration never stalls (and does not panic).
        assert!(!Stall::new(f64::INFINITY, t0).stalled(s(1e6)));
    }

    #[test]
    fn ctrl_c_lets_go_and_another_signal_loses_the_run() {
        assert!(signal_end(0).is_none());
        assert!(matches!(signal_end(SIGINT), Some(End::Interrupted)));
        assert!(matches!(
            signal_end(super::super::SIGTERM),
            Some(End::Lost(Loss::Signal(15)))
        ));
    }
}
