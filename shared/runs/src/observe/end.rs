//! The ends of the observer's following ([`End`]): the recording closed,
//! the products written where possible (one writer,
//! [`crate::bus_run::write_products`]), the message and the exit code
//! ([`RunsError::Stopped`] when the observer stopped the loop).

use super::follow::End;
use super::session::Observer;
use super::{
    Loss, complete, done_message, ended_early_message, interrupted_message, lost_message,
    stopped_by_operator, stopped_message,
};
use crate::bus_run::{Row, write_products};
use crate::control::control;
use crate::{RunsError, chain};
use efc_bus::schema::ControlCommand;
use efc_sequencer::{RunState, observer};
use std::time::{Duration, Instant};

/// How long a stopped loop may take to report idle.
pub const STOP_TIMEOUT: Duration = Duration::from_secs(15);

/// How long the final PSF of a complete run may take to arrive.
pub const LAST_FRAME_TIMEOUT: Duration = Duration::from_secs(5);

impl Observer<'_> {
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
    pub fn finish(mut self, end: End) -> Result<Vec<Row>, RunsError> {
        match end {
            End::Lost(loss) => self.lost(loss),
            End::Interrupted => {
                // Ctrl-C: pause, and let go of the paused run on purpose.
                let paused = control(&self.bus, ControlCommand::Pause);
                self.hb.beat(observer::DETACHED)?;
                let problems = self.close();
                if !problems.is_empty() {
                    return Err(RunsError::Failed(problems.join("; ")));
                }
                let r = paused?;
                self.say.last(&interrupted_message(&r, &self.dir));
                Ok(self.f.rows)
            }
            End::Supervisor(why) => {
                let mut message = why;
                for p in self.close() {
                    message.push_str(&format!("; {p}"));
                }
                Err(RunsError::Failed(message))
            }
            End::Done => self.done(),
        }
    }

    /// Stops the loop, takes in what it sends until it is idle, and exits
    /// with `loss`'s code.
    fn lost(mut self, loss: Loss) -> Result<Vec<Row>, RunsError> {
        let stop = control(&self.bus, ControlCommand::Stop);
        let (idle, mut problems) = self.drain()?;
        if let Err(e) = stop {
            problems.push(format!("stopping the loop: {}", chain(&e)));
        } else if !idle {
            problems.push("the loop did not report idle within 15 s".into());
        }
        let done = self.f.done();
        problems.extend(self.close());
        let message = stopped_message(&loss, done, self.iterations, &self.dir, &problems);
        Err(RunsError::Stopped {
            code: loss.code(),
            message,
        })
    }

    /// Takes in what the stopped loop sends until it reports idle, for
    /// [`STOP_TIMEOUT`] at most; whether it did, and what failed.
    fn drain(&mut self) -> Result<(bool, Vec<String>), RunsError> {
        let t_stop = Instant::now();
        let mut idle = false;
        let mut problems = Vec::new();
        while !idle && t_stop.elapsed() < STOP_TIMEOUT {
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
        Ok((idle, problems))
    }

    /// The run went idle: complete, stopped by the operator, or ended early.
    fn done(mut self) -> Result<Vec<Row>, RunsError> {
        let done = self.f.done();
        let complete = complete(&self.f.rows, self.iterations);
        if complete {
            self.await_last_frame()?;
        }
        let counts = self
            .recorder
            .as_ref()
            .map_or(0, |r| r.counts().values().sum::<u64>());
        let problems = self.close();
        if !problems.is_empty() {
            return Err(RunsError::Failed(problems.join("; ")));
        }
        if !complete {
            // Why the supervisor ended the run early.
            let why = control(&self.bus, ControlCommand::Status).unwrap_or_else(|e| e.to_string());
            // A supervisor terminated mid-run says "idle" as it exits, and the
            // one restarted in its place answers the status: the run was lost
            // with the first, and the message says so.
            if let Some(how) = self.supervisor_lost()? {
                let m = lost_message(how, done, self.iterations, &self.dir);
                return Err(RunsError::Failed(m));
            }
            let msg = ended_early_message(done, self.iterations, &why, &self.dir);
            if !stopped_by_operator(&why) {
                return Err(RunsError::Failed(msg));
            }
            self.say.last(&msg);
        }
        let elapsed_s = self.t0.elapsed().as_secs_f64();
        self.say
            .last(&done_message(done, elapsed_s, &self.dir, counts));
        Ok(self.f.rows)
    }

    /// The final PSF is exposed with the last measurement: lets it arrive,
    /// for [`LAST_FRAME_TIMEOUT`] at most.
    fn await_last_frame(&mut self) -> Result<(), RunsError> {
        let t_wait = Instant::now();
        while self.f.last_frame.is_none() && t_wait.elapsed() < LAST_FRAME_TIMEOUT {
            self.hb.beat_if_due(0)?;
            self.record().map_err(RunsError::Failed)?;
            self.take()?;
            self.frames.wait(Duration::from_millis(20))?;
        }
        Ok(())
    }
}
