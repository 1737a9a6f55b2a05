//! A run: between runs the control requests; a run's start (the control
//! command the loop starts from, a settled DM without probe), its
//! iterations, and the retry policy after a fault.

use std::time::Duration;

use efc_bus::schema::{
    ChannelRole, ControlCommand, ControlRequest, DEVICE_CAMERA, DEVICE_PHOTODIODE, DmAppliedHeader,
    MeasureRole, NO_SEQ,
};
use efc_wfsc::sim::Mode;

use crate::core::{Abort, Core, POLL, TRIPPED};
use crate::io::{Action, Ask, Event, Target};
use crate::model::Model;
use crate::{RunEvent, RunState, mode_from_wire, observer};

/// Times one run restarts an iteration after a fault before it gives up.
pub const MAX_RETRIES: u32 = 10;
/// How long a retried iteration waits for the DM to hold the loop's
/// channels again (a restarted DM writer restoring the control command).
pub const RESTORE_GRACE: Duration = Duration::from_secs(3);

impl<M: Model> Core<M> {
    /// The sequencer's life: control requests until shut down, a run for
    /// each accepted start.
    pub(crate) async fn serve(mut self) {
        loop {
            self.share();
            let port = std::rc::Rc::clone(&self.port);
            // Nothing to time between runs.
            let ev = port.next(Duration::MAX).await;
            match ev {
                Event::Shutdown => return,
                Event::Request(req) => {
                    if self.idle_request(&req).await.is_err() {
                        return;
                    }
                }
                Event::Reading(_) | Event::Frame(..) => {}
                ev => self.absorb(ev),
            }
        }
    }

    /// A control request between runs; a start runs the loop. Err: the
    /// run ended by a shutdown.
    async fn idle_request(&mut self, req: &ControlRequest) -> Result<(), ()> {
        if ControlCommand::from_u32(req.command) == Some(ControlCommand::Set) {
            self.set_request(req);
            return Ok(());
        }
        if ControlCommand::from_u32(req.command) != Some(ControlCommand::Start) {
            let status = req.command == ControlCommand::Status as u32;
            let why = match (&self.last_outcome, status) {
                (Some(o), true) => format!("idle; {o}"),
                (None, true) => "idle".into(),
                _ => "no run in progress".into(),
            };
            self.respond(req, u32::from(!status), &why);
            return Ok(());
        }
        let Some(mode) = mode_from_wire(req.mode) else {
            let why = format!("unknown mode {} (0 fiber, 1 pixel)", req.mode);
            self.respond(req, 1, &why);
            return Ok(());
        };
        if let Some(why) = self.model.refuses(mode) {
            self.respond(req, 1, &why);
            return Ok(());
        }
        // No run while the loop is tripped open.
        if self.tripped().is_err() {
            self.respond(req, 1, TRIPPED);
            return Ok(());
        }
        if let Err(why) = self.transition(RunEvent::Start) {
            self.respond(req, 1, why);
            return Ok(());
        }
        self.mode = mode;
        // Its observer: the efcctl run that sent the request.
        let watcher = observer::name(req.seq);
        self.port.act(Action::Watch(watcher.clone()));
        self.observer = Some((watcher, self.now()));
        tracing::info!(?mode, iterations = req.iterations, "run started");
        self.respond(req, 0, "started");
        self.stop_requested = false;
        self.port.act(Action::Running(true));
        let result = self.run_loop(req.iterations).await;
        self.port.act(Action::Running(false));
        match &result {
            Ok(()) => tracing::info!("run done"),
            Err(e) => tracing::warn!("run ended: {e}"),
        }
        self.last_outcome = Some(match &result {
            Ok(()) => "last run completed".into(),
            Err(e) => format!("last run ended: {e}"),
        });
        self.observer = None;
        self.state = RunState::Stopping;
        let _ = self.transition(RunEvent::Done);
        // Leave no probe on the DM.
        self.set_probe(self.zeros(), None, NO_SEQ);
        self.publish_status(f64::NAN, f64::NAN);
        match result {
            Err(Abort::Shutdown) => Err(()),
            _ => Ok(()),
        }
    }

    /// The DM command of no probe.
    pub(crate) fn zeros(&self) -> Vec<f64> {
        vec![0.0; self.model.n_actuators()]
    }

    /// Waits for the model of the run's mode (the pixel model is built on
    /// first use; the loop stays responsive meanwhile).
    async fn prepare(&mut self) -> Result<(), Abort> {
        let mode = self.mode;
        while !self.model.ready(mode).map_err(|e| {
            Abort::Failed(format!(
                "building the {}-mode model: {e}",
                crate::mode_name(mode)
            ))
        })? {
            // Nothing is in flight yet: a daemon lost and back meanwhile
            // leaves nothing to start again (the checkpoint still blocks
            // while the loop is faulted or paused).
            match self.checkpoint().await {
                Ok(()) | Err(Abort::Retry(_)) => {}
                Err(e) => return Err(e),
            }
            let t = self.now() + POLL;
            self.sleep(t).await;
        }
        Ok(())
    }

    /// The control command the run starts from: the channel's newest valid
    /// message, unless the DM holds no control command.
    fn starting_command(&mut self) -> Vec<f64> {
        let mut newest = None;
        while let Some((h, u)) = self.controls.pop_front() {
            if self.valid_control(&h, &u) {
                newest = Some((h, u));
            }
        }
        if newest.is_some() {
            self.last_control = newest;
        }
        // A DM that holds no control command (a trip dropped it, or a
        // controller started from zero) is where the loop starts, whatever
        // came on the channel meanwhile (a tripped DM writer refused it).
        if self
            .last_applied
            .is_some_and(|a| a.channel_seq[ChannelRole::Control as usize] == NO_SEQ)
            && self
                .last_control
                .as_ref()
                .is_some_and(|(h, _)| h.seq != NO_SEQ)
        {
            tracing::warn!("the DM holds no control command: the run starts from zero correction");
            self.last_control = None;
        }
        match &self.last_control {
            Some((_, u)) => u.clone(),
            None => self.zeros(),
        }
    }

    /// One run of `iterations` iterations in `self.mode`.
    async fn run_loop(&mut self, iterations: u64) -> Result<(), Abort> {
        // Restarts before this run are not this run's: count from the
        // newest report.
        if let Some(report) = self.health.take() {
            for d in &report {
                self.restarts.insert(d.name.clone(), d.restarts);
            }
        }
        self.begin_run_reports();
        // Parameters set for a later iteration of the last run are in
        // force from this run's start: announced so.
        if self.settings.from_iteration > 0 {
            self.settings.from_iteration = 0;
            self.settings.seq += 1;
            self.port.act(Action::Params(self.settings.wire()));
        }
        self.applied_settings = None;
        self.prepare().await?;
        let mut command = self.starting_command();
        self.model.begin_run(self.mode);
        // Dark-hole exposure of the next unprobed frame (pixel mode).
        let mut exposure_s = self.model.exposure_s();
        // Start from a settled state without probe; each later iteration's
        // unprobed measurement is armed on its control update.
        let start = self.settle_without_probe().await?;
        // The flat and user channels the run starts with: a DM writer that
        // restarts during the run must still hold them.
        let baseline = start.channel_seq;
        let mut unprobed = Target::State(start.applied_seq);
        let _ = self.transition(RunEvent::Calibrated);
        let (mut it, mut retries) = (0, 0);
        loop {
            self.iteration = it;
            let t_it = self.now();
            let step = self
                .iteration(it, iterations, unprobed, &mut command, &mut exposure_s)
                .await;
            match step {
                Ok(None) => break,
                Ok(Some(next)) => {
                    tracing::debug!(it, t = (self.now() - t_it).as_secs_f64(), "iteration done");
                    unprobed = next;
                    it += 1;
                }
                Err(Abort::Retry(why)) => {
                    retries += 1;
                    if retries > MAX_RETRIES {
                        return Err(Abort::Failed(format!(
                            "{why}: gave up after restarting iterations {MAX_RETRIES} times"
                        )));
                    }
                    tracing::warn!(it, "{why}: iteration {it} starts again");
                    if self.answered_before_fault(it, &mut command) {
                        tracing::warn!(
                            it,
                            "iteration {it} was corrected before the fault: going on"
                        );
                        it += 1;
                    }
                    // A new DM state (it also takes the DM out of a safe
                    // state into the loop's command), which must hold the
                    // loop's command: a restarted DM writer that lost it
                    // ends the run.
                    let h = self.settle_without_probe().await?;
                    let (h, late) = self.restored(h, &baseline, it, &mut command).await?;
                    if late {
                        tracing::warn!(
                            it,
                            "iteration {it} was corrected late (a resumed estimator's answer): going on"
                        );
                        it += 1;
                    }
                    unprobed = Target::State(h.applied_seq);
                }
                Err(e) => return Err(e),
            }
        }
        Ok(())
    }

    /// After a fault in iteration `it`: drops the answers of the abandoned
    /// attempt, and whether the controller's answer to `it` came meanwhile
    /// (then it is on the DM: the loop's command, and the iteration is done,
    /// not corrected twice).
    fn answered_before_fault(&mut self, it: u64, command: &mut Vec<f64>) -> bool {
        self.early_readings.clear();
        self.early_frames.clear();
        self.take_answers(it, command)
    }

    /// Takes the controller's valid answers to iteration `it` that came in
    /// (the newest becomes the loop's command, `command` [m]); whether
    /// there was one.
    fn take_answers(&mut self, it: u64, command: &mut Vec<f64>) -> bool {
        let mut answered = false;
        while let Some((h, u)) = self.controls.pop_front() {
            if h.iteration == it && h.seq != NO_SEQ && self.valid_control(&h, &u) {
                command.clone_from(&u);
                self.last_control = Some((h, u));
                answered = true;
            }
        }
        answered
    }

    /// After a retry of iteration `it`: `h` (the DM state with the probe
    /// cleared), or a later state, must hold the loop's control command and
    /// the run's flat and user channels (`baseline`, the channel sequence
    /// numbers the run started with). A restarted DM writer takes the
    /// control command from the channel's history within a few of the
    /// controller's heartbeats; the flat and user channels of short-lived
    /// publishers (`efcctl flat`, `poke`) died with the old writer. If the DM
    /// does not hold them within [`RESTORE_GRACE`] the run ends, saying so,
    /// instead of measuring and correcting a DM state the loop did not
    /// command.
    ///
    /// An estimator or controller that was only held up (SIGSTOP, a long
    /// stall) can answer the abandoned attempt of `it` meanwhile: the DM
    /// applies that answer, and the supervisor may see the DM's state before
    /// the answer itself. Such an answer, once it comes in, is the loop's
    /// command (`command`, [m]) and iteration `it` is done (the returned
    /// flag), as for an answer that came before the fault.
    async fn restored(
        &mut self,
        h: DmAppliedHeader,
        baseline: &[u64; 4],
        it: u64,
        command: &mut Vec<f64>,
    ) -> Result<(DmAppliedHeader, bool), Abort> {
        let holds = |h: &DmAppliedHeader, want: u64| {
            let c = &h.channel_seq;
            c[ChannelRole::Control as usize] == want
                && c[ChannelRole::Flat as usize] == baseline[ChannelRole::Flat as usize]
                && c[ChannelRole::User as usize] == baseline[ChannelRole::User as usize]
        };
        let probe = h.channel_seq[ChannelRole::Probe as usize];
        let grace = self.now() + RESTORE_GRACE;
        let (mut late, mut warned) = (false, false);
        loop {
            late |= self.take_answers(it, command);
            let want = self.last_control.as_ref().map_or(NO_SEQ, |(c, _)| c.seq);
            if holds(&h, want) {
                return Ok((h, late));
            }
            if !warned {
                warned = true;
                tracing::warn!(
                    have = ?h.channel_seq,
                    control = want,
                    "the DM does not hold the loop's channels (a restarted DM writer, \
                     or a late answer?): waiting for them"
                );
            }
            // A later settled state with the same probe (the newest
            // first), a poll period at a time: an answer that comes
            // meanwhile changes what the DM must hold.
            let until = grace.min(self.now() + POLL);
            let accept = |a: &DmAppliedHeader| {
                a.channel_seq[ChannelRole::Probe as usize] == probe && holds(a, want)
            };
            if let Some(a) = self.wait_applied(accept, Some(until)).await? {
                return Ok((a, late));
            }
            if self.now() > grace {
                let have = self.last_applied.map_or(h.channel_seq, |a| a.channel_seq);
                return Err(Abort::Failed(lost_channels(&have, want, baseline)));
            }
        }
    }

    /// Clears the probe and waits until that state is applied, starting
    /// again if the loop is disturbed meanwhile (at most `MAX_RETRIES` times).
    async fn settle_without_probe(&mut self) -> Result<DmAppliedHeader, Abort> {
        let mut tries = 0;
        loop {
            match self.apply_probe(self.zeros(), None).await {
                Err(Abort::Retry(why)) if tries < MAX_RETRIES => {
                    tries += 1;
                    tracing::warn!("{why}: clearing the probe again");
                    let t = self.now() + Duration::from_millis(100);
                    self.sleep(t).await;
                }
                r => return r,
            }
        }
    }

    /// A pixel-mode measurement (photodiode and camera) of `target` at
    /// `exposure_s` [s], retaken at a tenth of the exposure while
    /// dark-hole pixels saturate; fails when they saturate at the shortest
    /// exposure.
    pub(crate) async fn measure_dark_hole(
        &mut self,
        ask: Ask,
    ) -> Result<(efc_bus::schema::PhotodiodeReading, M::Frame), Abort> {
        use crate::model::DarkHoleStats;
        let mut ask = Ask {
            devices: DEVICE_PHOTODIODE | DEVICE_CAMERA,
            mode: Mode::Pixel,
            ..ask
        };
        loop {
            let shot = self.measure(ask).await?;
            let Some(frame) = shot.frame else {
                unreachable!("the camera was asked")
            };
            if frame.saturated() == 0 {
                return Ok((shot.reading, frame));
            }
            // A retake is of the same DM state.
            ask.target = Target::State(shot.reading.dm_applied_seq);
            let t = ask.exposure_s;
            let min = self.model.min_exposure_s();
            let next = t / 10.0;
            if next < min * (1.0 - 1e-9) {
                // The message fits a control response (111 bytes).
                return Err(Abort::Failed(format!(
                    "dark hole saturated: {}/{} px at the shortest exposure {t:.1e} s (it {})",
                    frame.saturated(),
                    frame.pixels(),
                    self.iteration
                )));
            }
            tracing::warn!(
                it = self.iteration,
                role = ?ask.role,
                probe = ?ask.probe,
                saturated = frame.saturated(),
                "dark-hole pixels saturated at {t:.3e} s: retaking at {next:.3e} s"
            );
            ask.exposure_s = next;
        }
    }

    /// The unprobed measurement's ask of iteration `it` of `iterations`.
    pub(crate) fn unprobed_ask(
        &self,
        target: Target,
        it: u64,
        iterations: u64,
        exposure_s: f64,
    ) -> Ask {
        let fiber = self.mode == Mode::Fiber;
        // Fiber mode: PSF frames before and after, at exposures short
        // enough that the speckle field (1e-4 of the peak) stays far below
        // the full well.
        let cam = if !fiber || it == 0 || it == iterations {
            DEVICE_CAMERA
        } else {
            0
        };
        Ask {
            target,
            role: MeasureRole::Unprobed,
            probe: None,
            devices: DEVICE_PHOTODIODE | cam,
            mode: self.mode,
            exposure_s: if fiber {
                self.params.psf_exposure_s
            } else {
                exposure_s
            },
        }
    }
}

/// Why a run ends when the DM lost channels the loop set (fits a control
/// response: ≤ 111 bytes): `have` the DM's channel sequence numbers, `want`
/// the loop's control command, `baseline` the run's start.
pub(crate) fn lost_channels(have: &[u64; 4], want: u64, baseline: &[u64; 4]) -> String {
    let lost: Vec<&str> = ChannelRole::ALL
        .iter()
        .filter(|&&r| {
            let i = r as usize;
            let expected = if r == ChannelRole::Control {
                want
            } else {
                baseline[i]
            };
            r != ChannelRole::Probe && have[i] != expected
        })
        .map(|r| r.name())
        .collect();
    format!(
        "efc-dm lost the {} channel (restarted?): the run ends, its DM state is not the loop's",
        lost.join("+")
    )
}
