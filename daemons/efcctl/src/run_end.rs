//! The ends of `efcctl run`'s following ([`End`]): the recording closed,
//! the products written where possible (one writer,
//! [`efc_runs::bus_run::write_products`]), the message and exit code.

use crate::follow::{End, Observer, supervisor_lost};
use crate::run::{Exit, control};
use crate::signals::Loss;
use anyhow::bail;
use efc_bus::schema::ControlCommand;
use efc_daemon::RunState;
use efc_runs::bus_run::{Row, write_products};
use efc_runs::observe::{
    complete, done_message, ended_early_message, interrupted_message, lost_message,
    stopped_by_operator, stopped_message,
};
use std::time::{Duration, Instant};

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
                self.say.last(&interrupted_message(&r, &self.dir));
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
        let message = stopped_message(&loss, done, self.iterations, &self.dir, &problems);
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
        let done = self.f.done();
        let complete = complete(&self.f.rows, self.iterations);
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
            let msg = ended_early_message(done, self.iterations, &why, &self.dir);
            if stopped_by_operator(&why) {
                self.say.last(&msg);
            } else {
                bail!(msg);
            }
        }
        let elapsed_s = self.t0.elapsed().as_secs_f64();
        self.say
            .last(&done_message(done, elapsed_s, &self.dir, counts));
        Ok(self.f.rows)
    }
}
