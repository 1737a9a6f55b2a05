//! The sequencer's state and its primitives: sending probes and requests,
//! publishing status, the checkpoint (control requests, health, pause),
//! and the waits for the DM state and for a measurement's answers.

use std::cell::Cell;
use std::collections::{BTreeMap, VecDeque};
use std::rc::Rc;
use std::time::Duration;

use efc_bus::DaemonHealth;
use efc_bus::schema::{
    APPLIED_RAMPING, APPLIED_SAFE, APPLIED_SETTLED, APPLIED_TRIPPED, ChannelRole, ControlCommand,
    ControlRequest, DEVICE_CAMERA, DmAppliedHeader, DmChannelHeader, EstimatePlanHeader, NO_SEQ,
    PhotodiodeReading, READING_INCOMPLETE, READING_TIMEOUT,
};
use efc_hw::dm_guard::check_command;
use efc_wfsc::sim::Mode;

use crate::health::{self, Observed};
use crate::io::{Action, Ask, Event, ProbeId, StatusReport, Target};
use crate::model::Model;
use crate::port::Port;
use crate::{Params, RunEvent, RunState};

/// Why a run ends on a trip (fits a control response: ≤ 111 bytes).
pub(crate) const TRIPPED: &str = "the DM writer tripped the loop open (DM in its safe state); \
                                  clear the cause, then `efcctl dm reset`";
/// How often a wait looks at the time when nothing comes.
pub(crate) const POLL: Duration = Duration::from_millis(20);
/// How long fiber mode waits for a PSF frame after the reading.
const PSF_GRACE: Duration = Duration::from_secs(2);
/// How long the DM may be in its safe state before the iteration restarts.
const SAFE_TOO_LONG: Duration = Duration::from_millis(500);
/// Answers kept for waits to come: at most this many of a kind.
const MAX_EARLY: usize = 16;
/// Control commands kept until a step takes them.
const MAX_CONTROLS: usize = 64;

/// Why a run ended early.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum Abort {
    /// `control` stop.
    #[error("stopped by the operator")]
    Stopped,
    /// The daemon is shutting down.
    #[error("shutting down")]
    Shutdown,
    /// The run failed, for this reason.
    #[error("{0}")]
    Failed(String),
    /// A daemon the loop needs was lost and is back: the step in flight
    /// may have lost a message, so the iteration starts again.
    #[error("{0}")]
    Retry(String),
}

/// The answers to one measurement request.
pub(crate) struct Shot<F> {
    pub(crate) reading: PhotodiodeReading,
    /// The frame reduced to the dark hole, when the camera was asked.
    pub(crate) frame: Option<F>,
}

/// Keeps the answer `v` of request `req` for its wait, and drops the
/// oldest kept when there are more than [`MAX_EARLY`].
fn keep_early<V>(kept: &mut BTreeMap<u64, V>, req: u64, v: V) {
    kept.insert(req, v);
    while kept.len() > MAX_EARLY {
        kept.pop_first();
    }
}

/// A state of `dm/applied`: its applied_seq, heights [m], and once
/// computed the RMS and PV of its DM surface [m].
type AppliedState = (u64, Vec<f64>, Option<(f64, f64)>);

/// Keeps applied state `h` with heights `u` [m] among the newest 32.
fn keep_applied(states: &mut VecDeque<AppliedState>, h: &DmAppliedHeader, u: Vec<f64>) {
    if states.back().is_some_and(|e| e.0 == h.applied_seq) {
        return;
    }
    if states.len() >= 32 {
        states.pop_front();
    }
    states.push_back((h.applied_seq, u, None));
}

/// The sequencer's state.
pub(crate) struct Core<M: Model> {
    pub(crate) port: Rc<Port>,
    pub(crate) model: M,
    pub(crate) params: Params,
    pub(crate) mode: Mode,
    pub(crate) state: RunState,
    pub(crate) iteration: u64,
    req_seq: u64,
    /// DM states measured in the current run: requests answered (their
    /// reading, and their frame where one was asked for).
    measured: u64,
    /// When the run's last report was made (or the run began).
    last_report: Duration,
    probe_seq: u64,
    pub(crate) last_applied: Option<DmAppliedHeader>,
    pub(crate) last_control: Option<(DmChannelHeader, Vec<f64>)>,
    /// Control commands received and not yet looked at, oldest first.
    pub(crate) controls: VecDeque<(DmChannelHeader, Vec<f64>)>,
    /// The estimator's plans received and not yet looked at, oldest first.
    pub(crate) plans: VecDeque<(EstimatePlanHeader, Vec<f64>)>,
    /// Control requests received and not yet handled.
    pub(crate) requests: VecDeque<ControlRequest>,
    /// The newest health report not yet read.
    pub(crate) health: Option<Vec<DaemonHealth>>,
    /// The run's observer (node name) and when the run started.
    pub(crate) observer: Option<(String, Duration)>,
    pub(crate) stop_requested: bool,
    pub(crate) shutdown: bool,
    /// How the last run ended, for `control` status requests while idle.
    pub(crate) last_outcome: Option<String>,
    /// Restart counts of the needed daemons (the health monitor's).
    pub(crate) restarts: BTreeMap<String, u32>,
    /// Why the loop was disturbed since the last checkpoint (a fault or a
    /// restart): the iteration starts again when the daemons are back.
    disturbed: Option<String>,
    /// Control commands ignored since start (the DM writer's validity rule).
    rejected_controls: u64,
    /// Readings that came before their request's wait began, by request.
    pub(crate) early_readings: BTreeMap<u64, PhotodiodeReading>,
    /// Dark-hole frames (or why they could not be reduced) likewise.
    pub(crate) early_frames: BTreeMap<u64, Result<M::Frame, String>>,
    /// The newest states of `dm/applied` seen: applied_seq, heights [m],
    /// and once computed the RMS and PV of their DM surface [m].
    applied_states: VecDeque<AppliedState>,
    /// (state, iteration, mode) as the driver reads them between events.
    shared: Rc<Cell<(RunState, u64, Mode)>>,
    /// The loop's parameters in force (or from their iteration on), and
    /// the `seq` of those last given to the model.
    pub(crate) settings: crate::settings::Settings,
    pub(crate) applied_settings: Option<u64>,
}

impl<M: Model> Core<M> {
    pub(crate) fn new(
        port: Rc<Port>,
        model: M,
        params: Params,
        shared: Rc<Cell<(RunState, u64, Mode)>>,
    ) -> Self {
        let settings = params.settings;
        Core {
            port,
            model,
            params,
            mode: Mode::Fiber,
            state: RunState::Idle,
            iteration: 0,
            req_seq: 0,
            measured: 0,
            last_report: Duration::ZERO,
            probe_seq: 0,
            last_applied: None,
            last_control: None,
            controls: VecDeque::new(),
            plans: VecDeque::new(),
            requests: VecDeque::new(),
            health: None,
            observer: None,
            stop_requested: false,
            shutdown: false,
            last_outcome: None,
            restarts: BTreeMap::new(),
            disturbed: None,
            rejected_controls: 0,
            early_readings: BTreeMap::new(),
            early_frames: BTreeMap::new(),
            applied_states: VecDeque::new(),
            shared,
            settings,
            applied_settings: None,
        }
    }

    /// Lets the driver read the state, the iteration and the mode.
    pub(crate) fn share(&self) {
        self.shared.set((self.state, self.iteration, self.mode));
    }

    pub(crate) fn now(&self) -> Duration {
        self.port.now()
    }

    /// Takes an event in: kept for the step that needs it.
    pub(crate) fn absorb(&mut self, ev: Event) {
        match ev {
            Event::Tick => {}
            Event::Request(r) => self.requests.push_back(r),
            Event::Applied(h, u) => {
                self.last_applied = Some(h);
                keep_applied(&mut self.applied_states, &h, u);
            }
            Event::Reading(r) => keep_early(&mut self.early_readings, r.req_seq, r),
            Event::Frame(h, px) => {
                let frame = self.model.reduce(&h, &px);
                keep_early(&mut self.early_frames, h.req_seq, frame);
            }
            Event::Control(h, u) => {
                self.controls.push_back((h, u));
                if self.controls.len() > MAX_CONTROLS {
                    self.controls.pop_front();
                }
            }
            Event::Plan(h, p) => {
                self.plans.push_back((h, p));
                if self.plans.len() > MAX_EARLY {
                    self.plans.pop_front();
                }
            }
            Event::Health(r) => self.health = Some(r),
            Event::Shutdown => self.shutdown = true,
        }
    }

    /// Takes the next event in (a tick is due at `until` at the latest);
    /// returns it if it was a DM state.
    pub(crate) async fn step(&mut self, until: Duration) -> Option<DmAppliedHeader> {
        // Always later than now: a condition `now > t` holds at the tick.
        let until = until
            .min(self.now() + POLL)
            .max(self.now() + Duration::from_nanos(1));
        self.share();
        let port = Rc::clone(&self.port);
        let ev = port.next(until).await;
        let applied = match &ev {
            Event::Applied(h, _) => Some(*h),
            _ => None,
        };
        self.absorb(ev);
        applied
    }

    /// Waits until `t` (taking events in).
    pub(crate) async fn sleep(&mut self, t: Duration) {
        while self.now() < t {
            self.step(t).await;
        }
    }

    pub(crate) fn respond(&self, req: &ControlRequest, code: u32, text: &str) {
        self.port.act(Action::Respond {
            request_seq: req.seq,
            iteration: self.iteration,
            state: self.state as u32,
            code,
            text: text.to_string(),
        });
    }

    pub(crate) fn transition(&mut self, ev: RunEvent) -> Result<(), &'static str> {
        let s = self.state.next(ev)?;
        tracing::info!("run state {:?} -> {:?} ({ev:?})", self.state, s);
        self.state = s;
        Ok(())
    }

    /// Publishes a loop/status with the DM RMS and PV of applied state
    /// `dm_state` (None: the newest seen).
    pub(crate) fn publish_status_of(&mut self, ni_smf: f64, ni_camera: f64, dm_state: Option<u64>) {
        let (dm_rms_m, dm_pv_m) = self.applied_stats(dm_state);
        let now = self.now();
        self.port.act(Action::Status(StatusReport {
            iteration: self.iteration,
            state: self.state as u32,
            mode: self.mode,
            ni_smf,
            ni_camera,
            dm_rms_m,
            dm_pv_m,
            dm_states: self.measured,
            t_iteration_s: (now - self.last_report).as_secs_f64(),
            measured_state: dm_state,
            params_seq: self.settings.seq,
            gain: self.settings.loop_settings.gain,
            log10reg: self.settings.loop_settings.log10reg.unwrap_or(f64::NAN),
        }));
        self.last_report = now;
    }

    /// RMS and PV [m] of the DM surface of applied state `seq` (default:
    /// the newest seen) as `dm/applied` held it; NaN when that state was
    /// not seen.
    fn applied_stats(&mut self, seq: Option<u64>) -> (f64, f64) {
        let Some(seq) = seq.or(self.last_applied.map(|h| h.applied_seq)) else {
            return (f64::NAN, f64::NAN);
        };
        let model = &self.model;
        match self.applied_states.iter_mut().find(|e| e.0 == seq) {
            Some((_, u, stats)) => *stats.get_or_insert_with(|| model.dm_stats(u)),
            None => {
                tracing::warn!(seq, "DM state not seen: its RMS is not reported");
                (f64::NAN, f64::NAN)
            }
        }
    }

    /// Publishes a loop/status with the DM of the newest applied state.
    pub(crate) fn publish_status(&mut self, ni_smf: f64, ni_camera: f64) {
        self.publish_status_of(ni_smf, ni_camera, None);
    }

    /// Handles pending control requests and health while a run is in
    /// progress; returns an abort if the run must end. Blocks (taking
    /// events in) while paused or faulted.
    pub(crate) async fn checkpoint(&mut self) -> Result<(), Abort> {
        loop {
            while let Some(req) = self.requests.pop_front() {
                self.run_request(&req);
            }
            if let Some(report) = self.health.take() {
                self.read_health(&report)?;
            }
            if self.shutdown {
                return Err(Abort::Shutdown);
            }
            if self.stop_requested {
                return Err(Abort::Stopped);
            }
            if matches!(self.state, RunState::Running | RunState::Calibrating)
                && let Some(why) = self.disturbed.take()
            {
                return Err(Abort::Retry(why));
            }
            match self.state {
                RunState::Paused | RunState::Faulted => {
                    let t = self.now() + POLL;
                    self.step(t).await;
                }
                _ => return Ok(()),
            }
        }
    }

    /// A control request during a run.
    fn run_request(&mut self, req: &ControlRequest) {
        if ControlCommand::from_u32(req.command) == Some(ControlCommand::Set) {
            self.set_request(req);
            return;
        }
        let ev = match ControlCommand::from_u32(req.command) {
            Some(ControlCommand::Stop) => Some(RunEvent::Stop),
            Some(ControlCommand::Pause) => Some(RunEvent::Pause),
            Some(ControlCommand::Resume) => Some(RunEvent::Resume),
            Some(ControlCommand::Start) => Some(RunEvent::Start),
            _ => None,
        };
        match ev.map(|e| self.transition(e)) {
            None => self.respond(req, 0, "status"),
            Some(Ok(())) => {
                self.respond(req, 0, "ok");
                // Whoever follows the loop sees the new state now, not at
                // the next iteration (none comes while paused).
                self.publish_status(f64::NAN, f64::NAN);
            }
            Some(Err(why)) => self.respond(req, 1, why),
        }
        if self.state == RunState::Stopping {
            self.stop_requested = true;
        }
    }

    /// A health report during a run: pauses the loop while a needed daemon
    /// (or the observer) is not alive, resumes it when all are, marks the
    /// loop disturbed after a restart, ends the run when a stateful daemon
    /// restarted or the observer is gone.
    fn read_health(&mut self, report: &[DaemonHealth]) -> Result<(), Abort> {
        let pixel = self.mode == Mode::Pixel;
        let health::Verdict {
            mut sick,
            restarted,
        } = health::verdict(report, &self.params.needs, pixel, &mut self.restarts);
        let running = !matches!(self.state, RunState::Idle | RunState::Stopping);
        if let Some((name, since)) = &self.observer {
            match health::observed(report, name, self.now().saturating_sub(*since)) {
                Observed::Present => {}
                Observed::Detached => self.observer = None,
                Observed::Overdue(s) => sick.push(s),
                Observed::Lost(why) => return Err(Abort::Failed(why)),
            }
        }
        let stateful = |n: &&String| self.params.needs.stateful.contains(n);
        if running && let Some(n) = restarted.iter().find(stateful) {
            // Lost and back between two polls: the loop faulted all the
            // same, and whoever follows it hears so before the run ends.
            let _ = self.transition(RunEvent::Fault);
            self.publish_status(f64::NAN, f64::NAN);
            return Err(Abort::Failed(format!(
                "{n} restarted during the run: the run's model state is lost; \
                 the run ends (the DM keeps its last correction)"
            )));
        }
        if !sick.is_empty() && self.state != RunState::Faulted && self.state != RunState::Stopping {
            tracing::warn!("pausing the loop: {sick:?} not alive");
            let _ = self.transition(RunEvent::Fault);
            self.disturbed = Some(format!("{} not alive", sick.join(", ")));
            self.publish_status(f64::NAN, f64::NAN);
        } else if sick.is_empty() && self.state == RunState::Faulted {
            let _ = self.transition(RunEvent::Recovered);
            // An automatic pause resumes by itself once healthy.
            let _ = self.transition(RunEvent::Resume);
        } else if running && !restarted.is_empty() && self.disturbed.is_none() {
            tracing::warn!("{restarted:?} restarted");
            self.disturbed = Some(format!("{} restarted", restarted.join(", ")));
            // The fault and its recovery, for whoever follows the loop.
            let _ = self.transition(RunEvent::Fault);
            self.publish_status(f64::NAN, f64::NAN);
            let _ = self.transition(RunEvent::Recovered);
            let _ = self.transition(RunEvent::Resume);
        }
        Ok(())
    }

    /// A run ends when the DM writer has tripped the loop open (the DM is
    /// in its safe state until an operator resets the trip).
    pub(crate) fn tripped(&self) -> Result<(), Abort> {
        match self.last_applied {
            Some(h) if h.flags & APPLIED_TRIPPED != 0 => Err(Abort::Failed(TRIPPED.into())),
            _ => Ok(()),
        }
    }

    /// The DM writer holds commands in its safe state until the daemons it
    /// watches are back, and then waits for a new one: once the DM has been
    /// safe (the newest `dm/applied` seen) for 500 ms since `since`, the
    /// iteration restarts and sends its command again.
    fn safe_too_long(&self, since: &mut Option<Duration>) -> Result<(), Abort> {
        self.tripped()?;
        if self
            .last_applied
            .is_some_and(|h| h.flags & APPLIED_SAFE != 0)
        {
            let t = *since.get_or_insert(self.now());
            if self.now().saturating_sub(t) > SAFE_TOO_LONG {
                return Err(Abort::Retry(
                    "the DM is in its safe state: the loop's command is sent again".into(),
                ));
            }
        }
        Ok(())
    }

    /// Waits for the `dm/applied` that `accept` takes (settled, not a step
    /// of a ramp); `Ok(None)` if `grace` (a time) passes first.
    pub(crate) async fn wait_applied(
        &mut self,
        accept: impl Fn(&DmAppliedHeader) -> bool,
        grace: Option<Duration>,
    ) -> Result<Option<DmAppliedHeader>, Abort> {
        let end = self.now() + self.params.timeout;
        let mut safe_since = None;
        let mut ev = None;
        loop {
            let settled = |h: &DmAppliedHeader| {
                h.flags & APPLIED_SETTLED != 0 && h.flags & APPLIED_RAMPING == 0 && accept(h)
            };
            if let Some(h) = ev.take() {
                self.tripped()?;
                if settled(&h) {
                    if h.flags & APPLIED_SAFE != 0 {
                        // A watched daemon was lost: once it is back
                        // (checkpoint), the iteration starts again.
                        return Err(Abort::Retry("the DM writer went to its safe state".into()));
                    }
                    return Ok(Some(h));
                }
            }
            // The latest state may already be it (a command applied while
            // another step took the events in).
            if let Some(h) = self.last_applied
                && settled(&h)
                && h.flags & APPLIED_SAFE == 0
            {
                return Ok(Some(h));
            }
            self.safe_too_long(&mut safe_since)?;
            self.checkpoint().await?;
            if grace.is_some_and(|g| self.now() > g) {
                return Ok(None);
            }
            if self.now() > end {
                return Err(Abort::Failed("no dm/applied in time".into()));
            }
            ev = self.step(grace.unwrap_or(end).min(end)).await;
        }
    }

    /// Whether control command `h`, `u` [m] passes the DM writer's validity
    /// rule ([`check_command`]); one it refuses never reaches the DM, so it
    /// is ignored here too (logged and counted).
    pub(crate) fn valid_control(&mut self, h: &DmChannelHeader, u: &[f64]) -> bool {
        match check_command(ChannelRole::Control, u, self.model.n_actuators()) {
            Ok(()) => true,
            Err(e) => {
                self.rejected_controls += 1;
                tracing::error!(
                    seq = h.seq,
                    rejected = self.rejected_controls,
                    "control command ignored, as the DM writer refuses it: {e}"
                );
                false
            }
        }
    }

    /// The request a probe is to be held for, `after_req`, or [`NO_SEQ`]
    /// (apply at once) when its reading is already in: the DM writer
    /// remembers a reading for a probe that comes after it only briefly
    /// (efc-hw's `hold::READING_MEMORY_NS`), and a wait held up (a pause)
    /// can take longer.
    pub(crate) fn unless_read(&self, after_req: u64) -> u64 {
        if self.early_readings.contains_key(&after_req) {
            NO_SEQ
        } else {
            after_req
        }
    }

    /// Sends `heights` [m] as probe `probe` (None: the probe cleared);
    /// `after_req` names the measurement request whose photodiode reading
    /// the DM writer waits for before applying it (its hold), or is
    /// [`NO_SEQ`] for at once. Returns the command's sequence number.
    pub(crate) fn set_probe(
        &mut self,
        heights: Vec<f64>,
        probe: Option<ProbeId>,
        after_req: u64,
    ) -> u64 {
        self.send_probe(heights, probe, after_req, false)
    }

    /// Sends the probe's clear, held by the DM writer until the reading of
    /// `after_req` (or at once: [`NO_SEQ`]) *and* the controller's update
    /// of this iteration, and written with that update as one DM state.
    /// Returns the command's sequence number.
    pub(crate) fn clear_with_control(&mut self, after_req: u64) -> u64 {
        self.send_probe(self.zeros(), None, after_req, true)
    }

    fn send_probe(
        &mut self,
        heights: Vec<f64>,
        probe: Option<ProbeId>,
        after_req: u64,
        with_control: bool,
    ) -> u64 {
        let seq = self.probe_seq;
        self.port.act(Action::Probe {
            seq,
            iteration: self.iteration,
            after_req,
            with_control,
            probe,
            heights,
        });
        self.probe_seq += 1;
        seq
    }

    /// Sends probe `heights` at once and waits until the DM applied it.
    pub(crate) async fn apply_probe(
        &mut self,
        heights: Vec<f64>,
        probe: Option<ProbeId>,
    ) -> Result<DmAppliedHeader, Abort> {
        let seq = self.set_probe(heights, probe, NO_SEQ);
        let h = self.wait_applied(|h| h.channel_seq[2] == seq, None).await?;
        Ok(h.expect("no grace"))
    }

    /// The run's DM states ([`StatusReport::dm_states`]) are counted, and
    /// its reports timed ([`StatusReport::t_iteration_s`]), from here on.
    pub(crate) fn begin_run_reports(&mut self) {
        self.measured = 0;
        self.last_report = self.now();
    }

    /// Sends the request of measurement `ask`; returns its sequence number.
    pub(crate) fn request(&mut self, ask: &Ask) -> u64 {
        self.req_seq += 1;
        let mut ask = *ask;
        if ask.devices & DEVICE_CAMERA == 0 {
            ask.exposure_s = 0.0;
        }
        self.port.act(Action::Measure {
            req_seq: self.req_seq,
            iteration: self.iteration,
            ask,
        });
        self.req_seq
    }

    /// Requests measurement `ask` and waits for its answers.
    pub(crate) async fn measure(&mut self, ask: Ask) -> Result<Shot<M::Frame>, Abort> {
        let req = self.request(&ask);
        self.answer(req, &ask).await
    }

    /// Waits for the answer to request `req_seq` of measurement `ask`: the
    /// reading and, if the camera was asked, the frame. In pixel mode the
    /// frame is the measurement; in fiber mode it is a PSF for the run's
    /// products and the camera NI, given up (with a warning) if it has not
    /// come [`PSF_GRACE`] after the reading.
    pub(crate) async fn answer(
        &mut self,
        req_seq: u64,
        ask: &Ask,
    ) -> Result<Shot<M::Frame>, Abort> {
        let camera = ask.devices & DEVICE_CAMERA != 0;
        let end = self.now() + self.params.timeout;
        let (mut reading, mut frame) = (None, None);
        let mut grace_end: Option<Duration> = None;
        let mut safe_since = None;
        // Answers of earlier requests are of no wait any more.
        self.early_readings.retain(|&k, _| k >= req_seq);
        self.early_frames.retain(|&k, _| k >= req_seq);
        loop {
            if matches!(ask.target, Target::After(_)) {
                // The DM writer holds commands while it is in its safe
                // state: the armed request would wait for ever. Once the
                // lost daemon is back (checkpoint), the iteration restarts.
                self.safe_too_long(&mut safe_since)?;
            }
            if reading.is_none()
                && let Some(r) = self.early_readings.remove(&req_seq)
            {
                reading = Some(self.usable(req_seq, r)?);
            }
            if camera
                && frame.is_none()
                && let Some(f) = self.early_frames.remove(&req_seq)
            {
                frame =
                    Some(f.map_err(|e| Abort::Failed(format!("frame of request {req_seq}: {e}")))?);
            }
            if let Some(r) = reading {
                if !camera || frame.is_some() {
                    self.measured += 1;
                    return Ok(Shot { reading: r, frame });
                }
                if ask.mode == Mode::Fiber {
                    let now = self.now();
                    let g = *grace_end.get_or_insert_with(|| {
                        now + PSF_GRACE + Duration::from_secs_f64(ask.exposure_s)
                    });
                    if now > g {
                        tracing::warn!(req_seq, "no PSF frame: the camera NI is not reported");
                        self.measured += 1;
                        return Ok(Shot {
                            reading: r,
                            frame: None,
                        });
                    }
                }
            }
            self.checkpoint().await?;
            if self.now() > end {
                let what = if reading.is_none() {
                    "reading"
                } else {
                    "frame"
                };
                return Err(Abort::Failed(format!("no {what} for request {req_seq}")));
            }
            let until = grace_end.map_or(end, |g| g.min(end));
            self.step(until).await;
        }
    }

    /// Reading `r` of request `req_seq`, if it can be used.
    fn usable(&self, req_seq: u64, r: PhotodiodeReading) -> Result<PhotodiodeReading, Abort> {
        if r.flags & (READING_INCOMPLETE | READING_TIMEOUT) != 0 {
            // The DM state changed under the reading (a safe state, a
            // restarted writer) or it timed out: the iteration starts
            // again (bounded by the retries). A channel of several that
            // saturated (READING_CHANNEL_SATURATED) is left out by the
            // estimator: the reading is used.
            return Err(Abort::Retry(format!(
                "reading {req_seq} flagged {:#x}",
                r.flags
            )));
        }
        // Saturated samples (the estimator refuses them too).
        efc_hw::integrator::check_reading(&r).map_err(|e| {
            Abort::Failed(format!(
                "{e} (it {}): too much light for its range",
                self.iteration
            ))
        })?;
        Ok(r)
    }
}
