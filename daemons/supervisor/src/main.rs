//! efc-supervisor: sequences the EFC loop, in fiber or pixel mode (the
//! mode travels with the start request). Per iteration: an unprobed
//! measurement (of the state with the last control update), then for each
//! probe k and sign ±: set the probe channel and send the probe's request,
//! armed on it (the devices start when the DM has applied and settled it),
//! wait for its answers; clear the probe; take the controller's update;
//! publish `loop/status` once the first probe is on its way. In fiber mode
//! the next probe (then the clear) is sent ahead, held by the DM writer
//! until the photodiode's reading of the current state, with its own
//! request armed on it: from one integration to the next the DM writer
//! follows the photodiode alone. It answers `control/request` (start,
//! stop, pause, resume, status) and pauses the loop while a daemon it needs
//! is unhealthy. The run's observer, the `efcctl run` that asked for it
//! (its node `efcctl-run-<start request seq>`, [`efc_daemon::observer::name`]), is watched too: gone without a word, the run
//! ends; overdue, the loop waits for it. Every loop/status states the DM
//! RMS and P-V of a state `dm/applied` held: an iteration's, that of the
//! state its unprobed reading was taken of.
//!
//! Fiber mode measures with the photodiode (plus PSF frames at 1 % of the
//! configured exposure before and after). Pixel mode measures the
//! photodiode *and* a camera frame every time: the dark-hole intensities of
//! the unprobed frame schedule the probes (as the in-process simulation
//! does), the photodiode keeps reporting the SMF NI. Dark-hole frames use
//! the configured exposure unless the brightest dark-hole pixel (measured,
//! or predicted from the probe plan) would fill more than half the full
//! well; a frame whose dark-hole pixels saturate anyway is retaken at a
//! tenth of the exposure, and the run fails if they still saturate at the
//! shortest exposure.

use clap::Parser;
use efc_bus::clock::now_ns;
use efc_bus::schema::*;
use efc_bus::topics::{
    ControlIn, ControlOut, DmApplied, DmControl, DmProbe, Frame, Measure, PdReading, Status,
};
use efc_bus::{Liveness, Monitor, MsgPublisher, MsgSubscriber, SlicePublisher, SliceSubscriber};
use efc_daemon::darkhole::probed_peak_ni;
use efc_daemon::{
    DaemonArgs, DarkHoleFrame, Kits, Mode, RunEvent, RunState, exit, init_logging, mode_from_wire,
    mode_name, mode_to_wire, runtime, shutdown_signal,
};
use efc_hw::dm_guard::check_command;
use efc_wfsc::metrics::dm_stats;
use nalgebra::DVector;
use std::collections::{BTreeMap, VecDeque};
use std::time::{Duration, Instant};

const NAME: &str = "efc-supervisor";
/// Daemons the loop needs.
const NEEDED: [&str; 5] = [
    "efc-dm",
    "efc-plant",
    "efc-photodiode",
    "efc-estimator",
    "efc-controller",
];
/// Needed in pixel mode as well.
const CAMERA: &str = "efc-camera";
/// Why a run ends on a trip (fits a control response: ≤ 111 bytes).
const TRIPPED: &str = "the DM writer tripped the loop open (DM in its safe state); \
                       clear the cause, then `efcctl dm reset`";
/// How long a retried iteration waits for the DM to hold the loop's
/// channels again (a restarted DM writer restoring the control command).
const RESTORE_GRACE: Duration = Duration::from_secs(3);
/// How long fiber mode waits for a PSF frame after the reading.
const PSF_GRACE: Duration = Duration::from_secs(2);

fn main() -> std::process::ExitCode {
    init_logging();
    exit(NAME, run(&DaemonArgs::parse()))
}

/// Why a run ended early.
#[derive(Debug, thiserror::Error)]
enum Abort {
    #[error("stopped by the operator")]
    Stopped,
    #[error("shutting down")]
    Shutdown,
    #[error("{0}")]
    Failed(String),
    /// A daemon the loop needs was lost and is back: the step in flight
    /// may have lost a message, so the iteration starts again.
    #[error("{0}")]
    Retry(String),
}

/// Times one run restarts an iteration after a fault before it gives up.
const MAX_RETRIES: u32 = 10;
/// Daemons that hold state of the run (the estimator: the command it
/// linearises at; the controller: the command it corrects): their restart
/// ends the run instead of restarting the iteration.
const STATEFUL: [&str; 2] = ["efc-estimator", "efc-controller"];

impl From<efc_bus::BusError> for Abort {
    fn from(e: efc_bus::BusError) -> Self {
        Abort::Failed(e.to_string())
    }
}

/// The answers to one measurement request.
struct Shot {
    reading: PhotodiodeReading,
    /// The frame reduced to the dark hole, when the camera was asked.
    frame: Option<DarkHoleFrame>,
}

/// The DM state a measurement is of.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Target {
    /// An applied state seen on `dm/applied`.
    State(u64),
    /// Armed: the first settled state that includes these commands, per
    /// channel (`NO_SEQ`: any); the devices wait for it themselves.
    After([u64; 4]),
}

impl Target {
    /// The first settled state that includes each of these commands
    /// (channel, seq).
    fn after(commands: &[(ChannelRole, u64)]) -> Self {
        let mut after = [NO_SEQ; 4];
        for &(role, seq) in commands {
            after[role as usize] = seq;
        }
        Target::After(after)
    }

    /// `(dm_applied_seq, after_channel_seq)` of a request.
    fn wire(self) -> (u64, [u64; 4]) {
        match self {
            Target::State(s) => (s, [NO_SEQ; 4]),
            Target::After(a) => (NO_SEQ, a),
        }
    }
}

/// A measurement to ask the devices for: of `target`, by `devices`
/// (`DEVICE_*` bits), for the loop in `mode`, in `role` with probe `k` of
/// `sign` (−1 and 0 for none), camera exposures of `exposure_s` [s].
#[derive(Debug, Clone, Copy)]
struct Ask {
    target: Target,
    role: MeasureRole,
    k: i32,
    sign: i32,
    devices: u32,
    mode: Mode,
    exposure_s: f64,
}

struct Sup {
    kits: Kits,
    mode: Mode,
    hb: efc_bus::HeartbeatSender,
    monitor: Monitor,
    probe: SlicePublisher<DmProbe>,
    measure: MsgPublisher<Measure>,
    status: MsgPublisher<Status>,
    resp: MsgPublisher<ControlOut>,
    ctrl_in: MsgSubscriber<ControlIn>,
    applied: SliceSubscriber<DmApplied>,
    readings: MsgSubscriber<PdReading>,
    frames: SliceSubscriber<Frame>,
    control: SliceSubscriber<DmControl>,
    state: RunState,
    iteration: u64,
    req_seq: u64,
    probe_seq: u64,
    status_seq: u64,
    last_applied: Option<DmAppliedHeader>,
    last_control: Option<(DmChannelHeader, Vec<f64>)>,
    /// The newest states of `dm/applied` seen: applied_seq, heights [m],
    /// and once computed the RMS and PV of their DM surface [m].
    applied_states: VecDeque<AppliedState>,
    /// The run's observer (node name) and when the run started.
    observer: Option<(String, Instant)>,
    samples: u32,
    psf_exposure_s: f64,
    timeout: Duration,
    last_health: Instant,
    stop_requested: bool,
    /// How the last run ended, for `control` status requests while idle.
    last_outcome: Option<String>,
    /// Restart counts of the needed daemons (the health monitor's).
    restarts: BTreeMap<String, u32>,
    /// Why the loop was disturbed since the last checkpoint (a fault or a
    /// restart): the iteration starts again when the daemons are back.
    disturbed: Option<String>,
    /// `supervisor.cpu_wakeup_latency_us`: the PM QoS bound held during a run [µs].
    wakeup_latency: Option<u32>,
    /// Control commands ignored since start (the DM writer's validity rule).
    rejected_controls: u64,
    /// Readings that came before their request's wait began, by request.
    early_readings: BTreeMap<u64, PhotodiodeReading>,
    /// Camera frames (header, pixels) likewise.
    early_frames: BTreeMap<u64, (FrameHeader, Vec<f32>)>,
}

/// Answers kept for waits to come: at most this many of a kind.
const MAX_EARLY: usize = 16;

/// Keeps the answer `v` of request `req` for its wait, and drops the
/// oldest kept when there are more than [`MAX_EARLY`].
fn keep_early<V>(kept: &mut BTreeMap<u64, V>, req: u64, v: V) {
    kept.insert(req, v);
    while kept.len() > MAX_EARLY {
        kept.pop_first();
    }
}

impl Sup {
    fn respond(&self, req: &ControlRequest, code: u32, text: &str) -> Result<(), Abort> {
        self.resp.send(&ControlResponse {
            request_seq: req.seq,
            iteration: self.iteration,
            state: self.state as u32,
            code,
            message: ControlResponse::encode_message(text),
        })?;
        Ok(())
    }

    fn transition(&mut self, ev: RunEvent) -> Result<(), &'static str> {
        let s = self.state.next(ev)?;
        tracing::info!("run state {:?} -> {:?} ({ev:?})", self.state, s);
        self.state = s;
        Ok(())
    }

    /// Handles pending control requests while a run is in progress, and
    /// health; returns an abort if the run must end. Blocks while paused.
    async fn checkpoint(&mut self) -> Result<(), Abort> {
        loop {
            while let Some(req) = self.ctrl_in.receive()? {
                let ev = match ControlCommand::from_u32(req.command) {
                    Some(ControlCommand::Stop) => Some(RunEvent::Stop),
                    Some(ControlCommand::Pause) => Some(RunEvent::Pause),
                    Some(ControlCommand::Resume) => Some(RunEvent::Resume),
                    Some(ControlCommand::Start) => Some(RunEvent::Start),
                    _ => None,
                };
                match ev.map(|e| self.transition(e)) {
                    None => self.respond(&req, 0, "status")?,
                    Some(Ok(())) => {
                        self.respond(&req, 0, "ok")?;
                        // Whoever follows the loop sees the new state now,
                        // not at the next iteration (none comes while paused).
                        self.publish_status(f64::NAN, f64::NAN)?;
                    }
                    Some(Err(why)) => self.respond(&req, 1, why)?,
                }
                if self.state == RunState::Stopping {
                    self.stop_requested = true;
                }
            }
            if self.last_health.elapsed() > Duration::from_millis(50) {
                self.last_health = Instant::now();
                self.hb.beat(0)?;
                // A late `efcctl status` gets the latest loop status (history 1).
                self.status.update_connections()?;
                let report = self.monitor.poll()?;
                let camera = (self.mode == Mode::Pixel).then_some(CAMERA);
                let mut sick: Vec<String> = NEEDED
                    .iter()
                    .copied()
                    .chain(camera)
                    .filter_map(|n| {
                        let l = report
                            .iter()
                            .find(|d| d.name == n)
                            .map_or(Liveness::Unknown, |d| d.liveness);
                        (l != Liveness::Alive).then(|| format!("{n} ({})", l.meaning()))
                    })
                    .collect();
                // A daemon restarted (by the launcher or systemd) between
                // two polls is alive again, but it lost what it was doing.
                let mut restarted = Vec::new();
                let needed = |n: &str| NEEDED.contains(&n) || camera == Some(n);
                for d in report.iter().filter(|d| needed(&d.name)) {
                    let before = self.restarts.insert(d.name.clone(), d.restarts);
                    if before.is_some_and(|b| d.restarts > b) {
                        restarted.push(d.name.clone());
                    }
                }
                let running = !matches!(self.state, RunState::Idle | RunState::Stopping);
                if let Some(why) = self.observer_check(&report, &mut sick) {
                    return Err(Abort::Failed(why));
                }
                if running
                    && let Some(n) = restarted.iter().find(|n| STATEFUL.contains(&n.as_str()))
                {
                    // Lost and back between two polls: the loop faulted all
                    // the same, and whoever follows it hears so before the
                    // run ends.
                    let _ = self.transition(RunEvent::Fault);
                    self.publish_status(f64::NAN, f64::NAN)?;
                    return Err(Abort::Failed(format!(
                        "{n} restarted during the run: the run's model state is lost; \
                         the run ends (the DM keeps its last correction)"
                    )));
                }
                if !sick.is_empty()
                    && self.state != RunState::Faulted
                    && self.state != RunState::Stopping
                {
                    tracing::warn!("pausing the loop: {sick:?} not alive");
                    let _ = self.transition(RunEvent::Fault);
                    self.disturbed = Some(format!("{} not alive", sick.join(", ")));
                    self.publish_status(f64::NAN, f64::NAN)?;
                } else if sick.is_empty() && self.state == RunState::Faulted {
                    let _ = self.transition(RunEvent::Recovered);
                    // An automatic pause resumes by itself once healthy.
                    let _ = self.transition(RunEvent::Resume);
                } else if running && !restarted.is_empty() && self.disturbed.is_none() {
                    tracing::warn!("{restarted:?} restarted");
                    self.disturbed = Some(format!("{} restarted", restarted.join(", ")));
                    // The fault and its recovery, for whoever follows the loop.
                    let _ = self.transition(RunEvent::Fault);
                    self.publish_status(f64::NAN, f64::NAN)?;
                    let _ = self.transition(RunEvent::Recovered);
                    let _ = self.transition(RunEvent::Resume);
                }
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
                    self.ctrl_in.wait(Duration::from_millis(20))?;
                }
                _ => return Ok(()),
            }
        }
    }

    /// The DM writer holds commands in its safe state until the daemons it
    /// watches are back, and then waits for a new one: once the DM has been
    /// safe (the newest `dm/applied` seen) for 500 ms since `since`, the
    /// iteration restarts and sends its command again.
    fn safe_too_long(&self, since: &mut Option<Instant>) -> Result<(), Abort> {
        self.tripped()?;
        if self
            .last_applied
            .is_some_and(|h| h.flags & APPLIED_SAFE != 0)
        {
            let t = *since.get_or_insert_with(Instant::now);
            if t.elapsed() > Duration::from_millis(500) {
                return Err(Abort::Retry(
                    "the DM is in its safe state: the loop's command is sent again".into(),
                ));
            }
        }
        Ok(())
    }

    /// A run ends when the DM writer has tripped the loop open (the DM is
    /// in its safe state until an operator resets the trip).
    fn tripped(&self) -> Result<(), Abort> {
        match self.last_applied {
            Some(h) if h.flags & APPLIED_TRIPPED != 0 => Err(Abort::Failed(TRIPPED.into())),
            _ => Ok(()),
        }
    }

    /// Waits for the `dm/applied` that `accept` takes (settled, not a step
    /// of a ramp).
    async fn wait_applied(
        &mut self,
        accept: impl Fn(&DmAppliedHeader) -> bool,
    ) -> Result<DmAppliedHeader, Abort> {
        let end = Instant::now() + self.timeout;
        let mut safe_since: Option<Instant> = None;
        loop {
            // The latest state may already be it: a command applied while
            // something else drained the subscriber (an earlier wait, or a
            // status published while the loop was paused). Channel sequence
            // numbers are those of the newest command of each channel.
            if let Some(h) = &self.last_applied
                && h.flags & APPLIED_SETTLED != 0
                && h.flags & (APPLIED_SAFE | APPLIED_RAMPING) == 0
                && accept(h)
            {
                return Ok(*h);
            }
            while let Some(s) = self.applied.receive()? {
                let h = *s.header();
                self.last_applied = Some(h);
                self.tripped()?;
                keep_applied(&mut self.applied_states, &h, s.payload());
                if h.flags & APPLIED_SETTLED != 0 && h.flags & APPLIED_RAMPING == 0 && accept(&h) {
                    if h.flags & APPLIED_SAFE != 0 {
                        // A watched daemon was lost: once it is back
                        // (checkpoint), the iteration starts again.
                        return Err(Abort::Retry("the DM writer went to its safe state".into()));
                    }
                    return Ok(h);
                }
            }
            self.safe_too_long(&mut safe_since)?;
            self.checkpoint().await?;
            if Instant::now() > end {
                return Err(Abort::Failed("no dm/applied in time".into()));
            }
            let _ = tokio::time::timeout(Duration::from_millis(20), self.applied.ready()).await;
        }
    }

    /// The request a probe is to be held for, `after_req`, or [`NO_SEQ`]
    /// (apply at once) when its reading is already in: the DM writer
    /// remembers a reading for a probe that comes after it only briefly
    /// (efc-hw's `hold::READING_MEMORY_NS`), and a wait held up (a pause)
    /// can take longer.
    fn unless_read(&mut self, after_req: u64) -> Result<u64, Abort> {
        self.take_readings(after_req)?;
        Ok(if self.early_readings.contains_key(&after_req) {
            NO_SEQ
        } else {
            after_req
        })
    }

    /// Takes the pending readings in, keeping those of request `from` and
    /// later ones (each for its own wait) and dropping older ones.
    fn take_readings(&mut self, from: u64) -> Result<(), Abort> {
        while let Some(r) = self.readings.receive()? {
            if r.req_seq >= from {
                keep_early(&mut self.early_readings, r.req_seq, r);
            }
        }
        Ok(())
    }

    /// Sends probe `k` of `sign` (k = −1: no probe); `after_req` names the
    /// measurement request whose photodiode reading the DM writer waits for
    /// before applying it (its hold), or is [`NO_SEQ`] for at once.
    fn set_probe(
        &mut self,
        heights: &DVector<f64>,
        k: i32,
        sign: i32,
        after_req: u64,
    ) -> Result<u64, Abort> {
        let seq = self.probe_seq;
        self.probe.send(
            &DmChannelHeader {
                seq,
                iteration: self.iteration,
                cause_seq: after_req,
                t_acq_ns: now_ns(),
                t_write_ns: now_ns(),
                role: ChannelRole::Probe as u32,
                probe_index: k,
                probe_sign: sign,
                n: heights.len() as u32,
            },
            heights.as_slice(),
        )?;
        self.probe_seq += 1;
        Ok(seq)
    }

    async fn apply_probe(
        &mut self,
        heights: &DVector<f64>,
        k: i32,
        sign: i32,
    ) -> Result<DmAppliedHeader, Abort> {
        let seq = self.set_probe(heights, k, sign, NO_SEQ)?;
        self.wait_applied(|h| h.channel_seq[2] == seq).await
    }

    /// Requests measurement `ask` and waits for the reading and, if the
    /// camera was asked, the frame: in pixel mode the frame is the
    /// measurement; in fiber mode it is a PSF for the run's products and the
    /// camera NI, given up (with a warning) if it has not come
    /// [`PSF_GRACE`] after the reading.
    async fn measure(&mut self, ask: Ask) -> Result<Shot, Abort> {
        let req_seq = self.request(&ask)?;
        self.answer(req_seq, &ask).await
    }

    /// Sends the request of measurement `ask` (see [`Self::measure`]);
    /// returns its sequence number.
    fn request(&mut self, ask: &Ask) -> Result<u64, Abort> {
        let Ask {
            target,
            role,
            k,
            sign,
            devices,
            mode,
            exposure_s,
        } = *ask;
        self.req_seq += 1;
        let req_seq = self.req_seq;
        let camera = devices & DEVICE_CAMERA != 0;
        let (dm_applied_seq, after_channel_seq) = target.wire();
        self.measure.send(&MeasureRequest {
            req_seq,
            dm_applied_seq,
            after_channel_seq,
            iteration: self.iteration,
            t_write_ns: now_ns(),
            exposure_s: if camera { exposure_s } else { 0.0 },
            role: role as u32,
            probe_index: k,
            probe_sign: sign,
            samples: self.samples,
            devices,
            mode: mode_to_wire(mode),
        })?;
        Ok(req_seq)
    }

    /// Waits for the answer to request `req_seq` of measurement `ask` (see
    /// [`Self::measure`]).
    async fn answer(&mut self, req_seq: u64, ask: &Ask) -> Result<Shot, Abort> {
        let Ask {
            target,
            devices,
            mode,
            exposure_s,
            ..
        } = *ask;
        let camera = devices & DEVICE_CAMERA != 0;
        let end = Instant::now() + self.timeout;
        let mut reading = None;
        let mut frame = None;
        let mut grace_end: Option<Instant> = None;
        let mut safe_since: Option<Instant> = None;
        // Answers of earlier requests are of no wait any more.
        self.early_readings.retain(|&k, _| k >= req_seq);
        self.early_frames.retain(|&k, _| k >= req_seq);
        loop {
            if matches!(target, Target::After(_)) {
                // The DM writer holds commands while it is in its safe
                // state: the armed request would wait for ever. Once the
                // lost daemon is back (checkpoint), the iteration restarts.
                while let Some(a) = self.applied.receive()? {
                    self.last_applied = Some(*a.header());
                    keep_applied(&mut self.applied_states, a.header(), a.payload());
                }
                self.safe_too_long(&mut safe_since)?;
            }
            // Answers of later requests (in flight, pipelined) are kept for
            // their own wait: one that came while this wait was held up (a
            // pause, a busy CPU) is not lost.
            self.take_readings(req_seq)?;
            if reading.is_none()
                && let Some(r) = self.early_readings.remove(&req_seq)
            {
                if r.flags != 0 {
                    // The DM state changed under the reading (a safe
                    // state, a restarted writer) or it timed out: the
                    // iteration starts again (bounded by MAX_RETRIES).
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
                reading = Some(r);
            }
            if camera {
                while let Some(f) = self.frames.receive()? {
                    if f.header().req_seq >= req_seq {
                        let raw = (*f.header(), f.payload().to_vec());
                        keep_early(&mut self.early_frames, f.header().req_seq, raw);
                    }
                }
                if frame.is_none()
                    && let Some((h, px)) = self.early_frames.remove(&req_seq)
                {
                    let reduced =
                        self.kits.fiber().dark_hole.reduce(&h, &px).map_err(|e| {
                            Abort::Failed(format!("frame of request {req_seq}: {e}"))
                        })?;
                    frame = Some(reduced);
                }
            }
            if let Some(r) = reading {
                if !camera || frame.is_some() {
                    return Ok(Shot { reading: r, frame });
                }
                if mode == Mode::Fiber {
                    let g = *grace_end.get_or_insert_with(|| {
                        Instant::now() + PSF_GRACE + Duration::from_secs_f64(exposure_s)
                    });
                    if Instant::now() > g {
                        tracing::warn!(req_seq, "no PSF frame: the camera NI is not reported");
                        return Ok(Shot {
                            reading: r,
                            frame: None,
                        });
                    }
                }
            }
            self.checkpoint().await?;
            if Instant::now() > end {
                let what = if reading.is_none() {
                    "reading"
                } else {
                    "frame"
                };
                return Err(Abort::Failed(format!("no {what} for request {req_seq}")));
            }
            if reading.is_none() {
                let _ =
                    tokio::time::timeout(Duration::from_millis(20), self.readings.ready()).await;
            } else {
                let _ = tokio::time::timeout(Duration::from_millis(20), self.frames.ready()).await;
            }
        }
    }

    /// A pixel-mode measurement (photodiode and camera) at `exposure_s`
    /// [s], retaken at a tenth of the exposure while dark-hole pixels
    /// saturate; fails when they saturate at the shortest exposure.
    async fn measure_dark_hole(
        &mut self,
        target: Target,
        role: MeasureRole,
        k: i32,
        sign: i32,
        exposure_s: f64,
    ) -> Result<(PhotodiodeReading, DarkHoleFrame), Abort> {
        let mut t = exposure_s;
        let mut target = target;
        loop {
            let shot = self
                .measure(Ask {
                    target,
                    role,
                    k,
                    sign,
                    devices: DEVICE_PHOTODIODE | DEVICE_CAMERA,
                    mode: Mode::Pixel,
                    exposure_s: t,
                })
                .await?;
            let Some(frame) = shot.frame else {
                unreachable!("the camera was asked")
            };
            if frame.saturated == 0 {
                return Ok((shot.reading, frame));
            }
            // A retake is of the same DM state.
            target = Target::State(shot.reading.dm_applied_seq);
            let n = frame.ni.len();
            let min = self.kits.fiber().dark_hole.min_exposure_s();
            let next = t / 10.0;
            if next < min * (1.0 - 1e-9) {
                // The message fits a control response (111 bytes).
                return Err(Abort::Failed(format!(
                    "dark hole saturated: {}/{n} px at the shortest exposure {t:.1e} s (it {})",
                    frame.saturated, self.iteration
                )));
            }
            tracing::warn!(
                it = self.iteration,
                ?role,
                k,
                sign,
                saturated = frame.saturated,
                "dark-hole pixels saturated at {t:.3e} s: retaking at {next:.3e} s"
            );
            t = next;
        }
    }

    /// Whether control command `h`, `u` [m] passes the DM writer's validity
    /// rule ([`check_command`]); one it refuses never reaches the DM, so it
    /// is ignored here too (logged and counted).
    fn valid_control(&mut self, h: &DmChannelHeader, u: &[f64]) -> bool {
        let n = self.kits.fiber().n_actuators();
        match check_command(ChannelRole::Control, u, n) {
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

    /// Takes control command `h`, `u` [m] as the loop's correction.
    fn set_control(&mut self, h: DmChannelHeader, u: &[f64]) {
        self.last_control = Some((h, u.to_vec()));
    }

    /// The run's observer: `None` while it is there (or let go of the run
    /// on purpose: then it is forgotten), added to `sick` while its
    /// heartbeat is overdue, or why the run ends: its process is gone, or
    /// it never beat within [`efc_daemon::observer::DEADLINE`] of the start.
    fn observer_check(
        &mut self,
        report: &[efc_bus::DaemonHealth],
        sick: &mut Vec<String>,
    ) -> Option<String> {
        let (name, since) = self.observer.as_ref()?;
        let d = report.iter().find(|d| &d.name == name);
        let pid = d
            .and_then(|d| d.last)
            .map_or("unknown".to_string(), |h| h.pid.to_string());
        match d.map(|d| (d.liveness, d.last.map(|h| h.state))) {
            Some((_, Some(efc_daemon::observer::DETACHED))) => {
                tracing::info!("{name} (pid {pid}) let go of the run: the operator holds it");
                self.observer = None;
                None
            }
            Some((Liveness::Dead, _)) => {
                tracing::warn!("the run's efcctl run (pid {pid}) is gone: the run ends");
                Some(format!(
                    "its efcctl run (pid {pid}) is gone: the loop stops (the DM keeps its last correction)"
                ))
            }
            Some((Liveness::Silent, _)) => {
                sick.push(format!("efcctl run (pid {pid}, heartbeat overdue)"));
                None
            }
            Some((Liveness::Alive, _)) => None,
            _ if since.elapsed() > efc_daemon::observer::DEADLINE => Some(format!(
                "no heartbeat from its efcctl run ({name}) within {} s: the loop stops",
                efc_daemon::observer::DEADLINE.as_secs()
            )),
            _ => None,
        }
    }

    /// RMS and PV [m] of the DM surface of applied state `seq` (default:
    /// the newest seen) as `dm/applied` held it; NaN when that state was
    /// not seen.
    fn applied_stats(&mut self, seq: Option<u64>) -> Result<(f64, f64), Abort> {
        let Some(seq) = seq.or(self.last_applied.map(|h| h.applied_seq)) else {
            return Ok((f64::NAN, f64::NAN));
        };
        if !self.applied_states.iter().any(|e| e.0 == seq) {
            // Published before the reading of it, maybe not yet taken in.
            while let Some(a) = self.applied.receive()? {
                self.last_applied = Some(*a.header());
                keep_applied(&mut self.applied_states, a.header(), a.payload());
            }
        }
        let bench = self.kits.fiber().engine.bench();
        Ok(match self.applied_states.iter_mut().find(|e| e.0 == seq) {
            Some((_, u, stats)) => *stats.get_or_insert_with(|| {
                let s = dm_stats(
                    &bench.dm().surface(&DVector::from_column_slice(u)),
                    bench.pupil(),
                );
                (s.rms_m, s.pv_m)
            }),
            None => {
                tracing::warn!(seq, "DM state not seen: its RMS is not reported");
                (f64::NAN, f64::NAN)
            }
        })
    }

    /// Publishes and logs an iteration's result — SMF NI, camera NI, the
    /// PSF exposure [s], the applied state measured — once (`report` is
    /// taken).
    fn report(&mut self, report: &mut Option<(f64, f64, f64, u64)>) -> Result<(), Abort> {
        if let Some((ni, ni_camera, exposure, state)) = report.take() {
            self.publish_status_of(ni, ni_camera, Some(state))?;
            tracing::info!(
                it = self.iteration,
                smf_ni = ni,
                camera_ni = ni_camera,
                camera_exposure_s = exposure,
                "iteration"
            );
        }
        Ok(())
    }

    /// Publishes a loop/status with the DM of the newest applied state.
    fn publish_status(&mut self, ni: f64, ni_camera: f64) -> Result<(), Abort> {
        self.publish_status_of(ni, ni_camera, None)
    }

    /// Publishes a loop/status with the DM RMS and PV of applied state
    /// `state` (default: the newest seen).
    fn publish_status_of(
        &mut self,
        ni: f64,
        ni_camera: f64,
        state: Option<u64>,
    ) -> Result<(), Abort> {
        let (rms, pv) = self.applied_stats(state)?;
        self.status.send(&LoopStatus {
            seq: self.status_seq,
            iteration: self.iteration,
            t_write_ns: now_ns(),
            ni_smf: ni,
            ni_camera,
            dm_rms_m: rms,
            dm_pv_m: pv,
            t_iteration_s: 0.0,
            t_estimate_s: 0.0,
            t_control_s: 0.0,
            state: self.state as u32,
            mode: mode_to_wire(self.mode),
            faults: 0,
            reserved: 0,
        })?;
        self.status_seq += 1;
        Ok(())
    }

    /// One run of `iterations` iterations in `self.mode`.
    async fn run_loop(&mut self, iterations: u64) -> Result<(), Abort> {
        let mode = self.mode;
        // Restarts before this run are not this run's: count from now.
        for d in self.monitor.poll()? {
            self.restarts.insert(d.name.clone(), d.restarts);
        }
        // Held for the run, withdrawn when it ends (dropped with this frame).
        let _latency = efc_daemon::cpu_latency::hold(self.wakeup_latency);
        // The pixel model is built on first use (the loop stays responsive).
        while !self.kits.prepare(mode).map_err(|e| {
            Abort::Failed(format!(
                "building the {}-mode model: {e:#}",
                mode_name(mode)
            ))
        })? {
            // Nothing is in flight yet: a daemon lost and back meanwhile
            // leaves nothing to start again (the checkpoint still blocks
            // while the loop is faulted or paused).
            match self.checkpoint().await {
                Ok(()) | Err(Abort::Retry(_)) => {}
                Err(e) => return Err(e),
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        let n = self.kits.fiber().n_actuators();
        let zeros = DVector::zeros(n);
        // The control channel as it is now: its newest message (a restarted
        // controller zeroed it since the last run, say).
        let mut newest = None;
        while let Some(c) = self.control.receive()? {
            if self.valid_control(c.header(), c.payload()) {
                newest = Some((*c.header(), c.payload().to_vec()));
            }
        }
        if let Some((h, u)) = newest {
            self.set_control(h, &u);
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
        let mut command = match &self.last_control {
            Some((_, u)) => DVector::from_column_slice(u),
            None => zeros.clone(),
        };
        // The Jacobian at the command each iteration starts from, computed
        // while that command is applied (not after the unprobed reading).
        let mut lin = efc_daemon::ahead::Ahead::new();
        // Dark-hole exposure of the next unprobed frame (pixel mode).
        let mut exposure_s = self.kits.fiber().dark_hole.exposure_s();
        // Start from a settled state without probe; each later iteration's
        // unprobed measurement is armed on its control update.
        let start = self.settle_without_probe(&zeros).await?;
        // The flat and user channels the run starts with: a DM writer that
        // restarts during the run must still hold them.
        let baseline = start.channel_seq;
        let mut unprobed = Target::State(start.applied_seq);
        let _ = self.transition(RunEvent::Calibrated);
        let (mut it, mut retries) = (0, 0);
        loop {
            let t_it = Instant::now();
            self.iteration = it;
            // One iteration; `Ok(true)` after the last measurement.
            let step: Result<bool, Abort> = async {
                self.checkpoint().await?;
                let (r0, f0) = match mode {
                    Mode::Fiber => {
                        let cam = if it == 0 || it == iterations {
                            DEVICE_CAMERA
                        } else {
                            0
                        };
                        // PSF exposures short enough that the speckle field
                        // (1e-4 of the peak) stays far below the full well.
                        let psf = self.psf_exposure_s;
                        let s = self
                            .measure(Ask {
                                target: unprobed,
                                role: MeasureRole::Unprobed,
                                k: -1,
                                sign: 0,
                                devices: DEVICE_PHOTODIODE | cam,
                                mode,
                                exposure_s: psf,
                            })
                            .await?;
                        (s.reading, s.frame)
                    }
                    Mode::Pixel => {
                        let (r, f) = self
                            .measure_dark_hole(unprobed, MeasureRole::Unprobed, -1, 0, exposure_s)
                            .await?;
                        (r, Some(f))
                    }
                };
                let ni = self.kits.fiber().ni(r0.mean);
                let ni_camera = match &f0 {
                    Some(f) if f.saturated == 0 => f.mean_ni(),
                    Some(f) => {
                        tracing::warn!(
                            it,
                            saturated = f.saturated,
                            "PSF frame saturated in the dark hole"
                        );
                        f64::NAN
                    }
                    None => f64::NAN,
                };
                let exposure = f0.as_ref().map_or(f64::NAN, |f| f.exposure_s);
                // The iteration's result, published once the next DM state
                // is on its way: its followers (efcctl run, the recorder)
                // wake on it and would take the CPUs from the next probe.
                let mut report = Some((ni, ni_camera, exposure, r0.dm_applied_seq));
                if it == iterations {
                    self.report(&mut report)?;
                    return Ok(true);
                }
                // The probe plan (and, in pixel mode, the probes' exposures).
                let (plan, probe_exposures) = {
                    let kit = self
                        .kits
                        .get(mode)
                        .ok_or_else(|| Abort::Failed(format!("no {mode:?}-mode model")))?;
                    let l = lin
                        .for_iteration(
                            it,
                            |i, h| kit.relinearize(i, h),
                            || kit.engine.linearize(&command),
                        )
                        .map_err(|e| Abort::Failed(e.to_string()))?;
                    match (&f0, mode) {
                        (Some(f), Mode::Pixel) => {
                            let i0 = kit
                                .frame_power(f)
                                .map_err(|e| Abort::Failed(e.to_string()))?;
                            let plan = kit.engine.probe_plan(&l.blocks[0], &i0);
                            let peaks = probed_peak_ni(&i0, &plan, kit.engine.norm(0));
                            let t: Vec<f64> = peaks
                                .iter()
                                .map(|&p| kit.dark_hole.exposure_for(p))
                                .collect();
                            // The next unprobed frame: room for the correction
                            // to double the brightest pixel (a retake covers worse).
                            exposure_s = kit.dark_hole.exposure_for(2.0 * f.max_ni());
                            (plan, t)
                        }
                        _ => (
                            kit.engine
                                .probe_plan(&l.blocks[0], &[kit.model_power(r0.mean)]),
                            Vec::new(),
                        ),
                    }
                };
                let steps: Vec<(usize, i32)> = (0..plan.shapes.len())
                    .flat_map(|k| [(k, 1i32), (k, -1)])
                    .collect();
                // The probe cleared while the estimator and the controller
                // work; the next unprobed measurement is of the state with
                // both the clear and the control update.
                let clear_seq = match mode {
                    Mode::Fiber => {
                        // Each next DM state (the next probe, then the
                        // clear) is sent ahead, held by the DM writer until
                        // the photodiode's reading of the current one, and
                        // its measurement armed on it: the supervisor is off
                        // the path from one integration to the next.
                        let mut after = NO_SEQ;
                        let mut in_flight: Option<(u64, Ask)> = None;
                        for &(k, sign) in &steps {
                            let p = plan.probe(k, sign as f64);
                            let hold = self.unless_read(after)?;
                            let seq = self.set_probe(&p, k as i32, sign, hold)?;
                            let ask = Ask {
                                target: Target::after(&[(ChannelRole::Probe, seq)]),
                                role: MeasureRole::Probe,
                                k: k as i32,
                                sign,
                                devices: DEVICE_PHOTODIODE,
                                mode,
                                exposure_s: 0.0,
                            };
                            let req = self.request(&ask)?;
                            self.report(&mut report)?;
                            if let Some((r, a)) = in_flight.replace((req, ask)) {
                                self.answer(r, &a).await?;
                            }
                            after = req;
                        }
                        self.report(&mut report)?;
                        let hold = self.unless_read(after)?;
                        let clear_seq = self.set_probe(&zeros, -1, 0, hold)?;
                        if let Some((r, a)) = in_flight {
                            self.answer(r, &a).await?;
                        }
                        clear_seq
                    }
                    Mode::Pixel => {
                        self.report(&mut report)?;
                        for &(k, sign) in &steps {
                            let p = plan.probe(k, sign as f64);
                            // The probe, and its measurement armed on it: the
                            // devices start when the DM has settled.
                            let seq = self.set_probe(&p, k as i32, sign, NO_SEQ)?;
                            let probe = Target::after(&[(ChannelRole::Probe, seq)]);
                            // The exposure for this pair.
                            let t_k = probe_exposures.get(k).copied().unwrap_or(0.0);
                            self.measure_dark_hole(probe, MeasureRole::Probe, k as i32, sign, t_k)
                                .await?;
                        }
                        self.set_probe(&zeros, -1, 0, NO_SEQ)?
                    }
                };
                // The controller answers the estimate with the control channel.
                let end = Instant::now() + self.timeout;
                let ctrl_seq = loop {
                    let mut got = None;
                    while let Some(c) = self.control.receive()? {
                        // A controller's start-up zero (seq NO_SEQ) answers no estimate.
                        if c.header().iteration == it
                            && c.header().seq != NO_SEQ
                            && self.valid_control(c.header(), c.payload())
                        {
                            got = Some(*c.header());
                            self.set_control(*c.header(), c.payload());
                            command = DVector::from_column_slice(c.payload());
                        }
                    }
                    if let Some(h) = got {
                        break h.seq;
                    }
                    self.checkpoint().await?;
                    if Instant::now() > end {
                        return Err(Abort::Failed(format!(
                            "no control update for iteration {it}"
                        )));
                    }
                    let _ =
                        tokio::time::timeout(Duration::from_millis(20), self.control.ready()).await;
                };
                // The next iteration's Jacobian, at the command now being
                // applied: computed while the DM and the plant work.
                if it + 1 < iterations
                    && let Some(kit) = self.kits.get(mode)
                {
                    lin.prepare(
                        it + 1,
                        |i, h| kit.relinearize(i, h),
                        || kit.engine.linearize(&command),
                    )
                    .map_err(|e| Abort::Failed(e.to_string()))?;
                }
                unprobed = Target::after(&[
                    (ChannelRole::Control, ctrl_seq),
                    (ChannelRole::Probe, clear_seq),
                ]);
                Ok(false)
            }
            .await;
            match step {
                Ok(true) => break,
                Ok(false) => {
                    tracing::debug!(it, t = t_it.elapsed().as_secs_f64(), "iteration done");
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
                    // Fresh answers only: what is still queued belongs to
                    // the abandoned attempt.
                    while self.readings.receive()?.is_some() {}
                    while self.frames.receive()?.is_some() {}
                    // The controller's answer to this iteration, if it came
                    // in meanwhile, is on the DM: the loop's command, and
                    // the iteration is done (not corrected twice).
                    let mut answered = false;
                    while let Some(c) = self.control.receive()? {
                        let h = *c.header();
                        if h.iteration == it
                            && h.seq != NO_SEQ
                            && self.valid_control(&h, c.payload())
                        {
                            self.set_control(h, c.payload());
                            command = DVector::from_column_slice(c.payload());
                            answered = true;
                        }
                    }
                    if answered {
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
                    let h = self.settle_without_probe(&zeros).await?;
                    unprobed = Target::State(self.restored(h, &baseline).await?.applied_seq);
                }
                Err(e) => return Err(e),
            }
        }
        Ok(())
    }

    /// After a retry: `h` (the DM state with the probe cleared), or a later
    /// state, must hold the loop's control command and the run's flat and
    /// user channels (`baseline`, the channel sequence numbers the run
    /// started with). A restarted DM writer takes the control command from
    /// the channel's history within a few of the controller's heartbeats;
    /// the flat and user channels of short-lived publishers (`efcctl flat`,
    /// `poke`) died with the old writer. If the DM does not hold them within
    /// [`RESTORE_GRACE`] the run ends, saying so, instead of measuring and
    /// correcting a DM state the loop did not command.
    async fn restored(
        &mut self,
        h: DmAppliedHeader,
        baseline: &[u64; 4],
    ) -> Result<DmAppliedHeader, Abort> {
        let want = self.last_control.as_ref().map_or(NO_SEQ, |(c, _)| c.seq);
        let holds = |h: &DmAppliedHeader| {
            let c = &h.channel_seq;
            c[ChannelRole::Control as usize] == want
                && c[ChannelRole::Flat as usize] == baseline[ChannelRole::Flat as usize]
                && c[ChannelRole::User as usize] == baseline[ChannelRole::User as usize]
        };
        if holds(&h) {
            return Ok(h);
        }
        let probe = h.channel_seq[ChannelRole::Probe as usize];
        tracing::warn!(
            have = ?h.channel_seq,
            control = want,
            "the DM does not hold the loop's channels (a restarted DM writer?): waiting for them"
        );
        let wait = self
            .wait_applied(move |a| a.channel_seq[ChannelRole::Probe as usize] == probe && holds(a));
        match tokio::time::timeout(RESTORE_GRACE, wait).await {
            Ok(r) => r,
            Err(_) => {
                let have = self.last_applied.map_or(h.channel_seq, |a| a.channel_seq);
                Err(Abort::Failed(lost_channels(&have, want, baseline)))
            }
        }
    }

    /// Clears the probe and waits until that state is applied, starting
    /// again if the loop is disturbed meanwhile (at most `MAX_RETRIES` times).
    async fn settle_without_probe(
        &mut self,
        zeros: &DVector<f64>,
    ) -> Result<DmAppliedHeader, Abort> {
        let mut tries = 0;
        loop {
            match self.apply_probe(zeros, -1, 0).await {
                Err(Abort::Retry(why)) if tries < MAX_RETRIES => {
                    tries += 1;
                    tracing::warn!("{why}: clearing the probe again");
                    tokio::time::sleep(Duration::from_millis(100)).await;
                }
                r => return r,
            }
        }
    }
}

/// Why a run ends when the DM lost channels the loop set (fits a control
/// response: ≤ 111 bytes): `have` the DM's channel sequence numbers, `want`
/// the loop's control command, `baseline` the run's start.
fn lost_channels(have: &[u64; 4], want: u64, baseline: &[u64; 4]) -> String {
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

/// A state of `dm/applied`: its applied_seq, heights [m], and once
/// computed the RMS and PV of its DM surface [m].
type AppliedState = (u64, Vec<f64>, Option<(f64, f64)>);

/// Keeps applied state `h` with heights `u` [m] among the newest 32.
fn keep_applied(states: &mut VecDeque<AppliedState>, h: &DmAppliedHeader, u: &[f64]) {
    if states.back().is_some_and(|e| e.0 == h.applied_seq) {
        return;
    }
    if states.len() >= 32 {
        states.pop_front();
    }
    states.push_back((h.applied_seq, u.to_vec(), None));
}

fn run(args: &DaemonArgs) -> anyhow::Result<()> {
    let setup = args.setup()?;
    let kits = Kits::new(&setup.config)?;
    let (bus, hb) = setup.open(NAME, efc_bus::health::periods::SUPERVISOR)?;
    let mut monitor = Monitor::new(&bus)?;
    for n in NEEDED {
        monitor.watch(n, efc_bus::health::periods::SUPERVISOR_DEADLINE);
    }
    // The camera beats between exposures (each possibly retried).
    let cam = &setup.config.camera;
    monitor.watch(
        CAMERA,
        efc_bus::health::periods::SUPERVISOR_DEADLINE
            + Duration::from_secs_f64(cam.exposure_s * f64::from(cam.retries + 1)),
    );
    let mut sup = Sup {
        kits,
        mode: Mode::Fiber,
        hb,
        monitor,
        probe: bus.publisher::<DmProbe>()?,
        measure: bus.msg_publisher::<Measure>()?,
        status: bus.msg_publisher::<Status>()?,
        resp: bus.msg_publisher::<ControlOut>()?,
        ctrl_in: bus.msg_subscriber::<ControlIn>()?,
        applied: bus.subscriber::<DmApplied>()?,
        readings: bus.msg_subscriber::<PdReading>()?,
        frames: bus.subscriber::<Frame>()?,
        control: bus.subscriber::<DmControl>()?,
        state: RunState::Idle,
        iteration: 0,
        req_seq: 0,
        probe_seq: 0,
        status_seq: 0,
        last_applied: None,
        last_control: None,
        applied_states: VecDeque::new(),
        observer: None,
        samples: setup.config.photodiode.samples_per_reading as u32,
        psf_exposure_s: setup.config.camera.exposure_s * 1e-2,
        timeout: Duration::from_secs(60),
        last_health: Instant::now(),
        stop_requested: false,
        last_outcome: None,
        restarts: BTreeMap::new(),
        disturbed: None,
        wakeup_latency: setup.config.supervisor.cpu_wakeup_latency_us,
        rejected_controls: 0,
        early_readings: BTreeMap::new(),
        early_frames: BTreeMap::new(),
    };
    let rt = runtime()?;
    rt.block_on(async {
        let stop = shutdown_signal();
        tokio::pin!(stop);
        let mut beat = tokio::time::interval(efc_bus::health::periods::SUPERVISOR);
        loop {
            tokio::select! {
                r = sup.ctrl_in.ready() => r?,
                _ = beat.tick() => {
                    sup.hb.beat(0)?;
                    sup.status.update_connections()?;
                    continue;
                }
                _ = &mut stop => break,
            }
            while let Some(req) = sup.ctrl_in.receive()? {
                match ControlCommand::from_u32(req.command) {
                    Some(ControlCommand::Start) => {
                        let Some(mode) = mode_from_wire(req.mode) else {
                            let why = format!("unknown mode {} (0 fiber, 1 pixel)", req.mode);
                            sup.respond(&req, 1, &why)?;
                            continue;
                        };
                        // The newest DM state: no run while the loop is tripped open.
                        while let Some(a) = sup.applied.receive()? {
                            sup.last_applied = Some(*a.header());
                        }
                        if sup.tripped().is_err() {
                            sup.respond(&req, 1, TRIPPED)?;
                            continue;
                        }
                        if let Err(why) = sup.transition(RunEvent::Start) {
                            sup.respond(&req, 1, why)?;
                            continue;
                        }
                        sup.mode = mode;
                        // Its observer: the efcctl run that sent the request.
                        let watcher = efc_daemon::observer::name(req.seq);
                        sup.monitor.watch(&watcher, efc_daemon::observer::DEADLINE);
                        sup.observer = Some((watcher, Instant::now()));
                        tracing::info!(?mode, iterations = req.iterations, "run started");
                        sup.respond(&req, 0, "started")?;
                        sup.stop_requested = false;
                        let result = tokio::select! {
                            r = sup.run_loop(req.iterations) => r,
                            _ = &mut stop => Err(Abort::Shutdown),
                        };
                        match &result {
                            Ok(()) => tracing::info!("run done"),
                            Err(e) => tracing::warn!("run ended: {e}"),
                        }
                        sup.last_outcome = Some(match &result {
                            Ok(()) => "last run completed".into(),
                            Err(e) => format!("last run ended: {e}"),
                        });
                        sup.observer = None;
                        if sup.state != RunState::Stopping {
                            sup.state = RunState::Stopping;
                        }
                        let _ = sup.transition(RunEvent::Done);
                        // Leave no probe on the DM.
                        let zeros = DVector::zeros(sup.kits.fiber().n_actuators());
                        let _ = sup.set_probe(&zeros, -1, 0, NO_SEQ);
                        sup.publish_status(f64::NAN, f64::NAN)?;
                        if matches!(result, Err(Abort::Shutdown)) {
                            return anyhow::Ok(());
                        }
                    }
                    _ => {
                        let why = match (&sup.last_outcome, req.command) {
                            (Some(o), c) if c == ControlCommand::Status as u32 => {
                                format!("idle; {o}")
                            }
                            (None, c) if c == ControlCommand::Status as u32 => "idle".into(),
                            _ => "no run in progress".into(),
                        };
                        let code = u32::from(req.command != ControlCommand::Status as u32);
                        sup.respond(&req, code, &why)?;
                    }
                }
            }
        }
        anyhow::Ok(())
    })
}
