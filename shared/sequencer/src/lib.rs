//! efc's run sequencer: the whole logic of an EFC run — the control
//! requests, the step plan of each iteration, the fiber send-ahead rule,
//! the pixel retake, the fault, retry and restart policy, the run state
//! machine — as a deterministic state machine that does no I/O and reads
//! no clock (a *sans-IO* core, as quinn-proto is for QUIC).
//!
//! Events and the current time go in ([`Sequencer::on`]); actions come out
//! (send a probe, request a measurement, publish a status, answer a
//! request), and the time of the next [`Event::Tick`] it wants
//! ([`Sequencer::poll_timeout`]). `efc-supervisor` is the bus adapter
//! around it; the unit tests drive whole runs against scripted devices in
//! milliseconds.
//!
//! Per iteration: an unprobed measurement (of the state with the last
//! control update), then for each step of the strategy's [`Plan`] set the
//! probe and send its request, armed on it (the devices start when the DM
//! has applied and settled it), and wait for its answers; clear the probe;
//! take the controller's update. In fiber mode the next probe (then the
//! clear) is sent ahead, held by the DM writer until the photodiode's
//! reading of the current state. A needed daemon not alive pauses the
//! loop; one lost and back restarts the iteration (at most
//! [`MAX_RETRIES`] times); a restarted stateful daemon, a tripped DM
//! writer or a lost observer ends the run.
//!
//! The logic is written as `async` code over a [`Port`](port) (an inbox,
//! an outbox, the time): each call to [`Sequencer::on`] polls it once with
//! the event queued, and it runs until it waits for the next event.
//!
//! ```
//! use efc_sequencer::{Event, RunState};
//! # use efc_sequencer::{model::{Model, Plan, DarkHoleStats}, Params, Sequencer};
//! # struct F; impl DarkHoleStats for F { fn saturated(&self) -> usize { 0 }
//! #   fn pixels(&self) -> usize { 1 } fn mean_ni(&self) -> f64 { 0.0 }
//! #   fn max_ni(&self) -> f64 { 0.0 } fn exposure_s(&self) -> f64 { 1.0 } }
//! # struct M; impl Model for M { type Frame = F;
//! #   fn ready(&mut self, _: efc_wfsc::sim::Mode) -> Result<bool, String> { Ok(true) }
//! #   fn n_actuators(&self) -> usize { 4 } fn smf_ni(&self, m: f64) -> f64 { m }
//! #   fn reduce(&self, _: &efc_bus::schema::FrameHeader, _: &[f32]) -> Result<F, String> { Ok(F) }
//! #   fn dm_stats(&self, _: &[f64]) -> (f64, f64) { (0.0, 0.0) }
//! #   fn exposure_s(&self) -> f64 { 1.0 } fn min_exposure_s(&self) -> f64 { 1e-3 }
//! #   fn begin_run(&mut self, _: efc_wfsc::sim::Mode) {}
//! #   fn plan(&mut self, _: u64, _: &[f64], _: &efc_bus::schema::PhotodiodeReading,
//! #     _: Option<&F>) -> Result<Plan, String> { Ok(Plan::default()) }
//! #   fn look_ahead(&mut self, _: u64, _: &[f64]) -> Result<(), String> { Ok(()) } }
//! # let needs = efc_sequencer::health::Needs { always: vec![], pixel: vec![], stateful: vec![] };
//! let mut seq = Sequencer::new(M, Params::new(needs, 100, 1e-3));
//! let actions = seq.on(Event::Tick, std::time::Duration::ZERO);
//! assert!(actions.is_empty());
//! assert_eq!(seq.state(), RunState::Idle);
//! assert!(!seq.finished());
//! ```

pub mod health;
pub mod io;
pub mod model;
pub mod observer;
mod port;
mod run_state;
pub mod settings;

mod core;
mod iteration;
mod run;

#[cfg(test)]
mod tests;

use std::future::Future;
use std::pin::Pin;
use std::rc::Rc;
use std::task::{Context, Poll, Waker};
use std::time::Duration;

use efc_wfsc::sim::Mode;

pub use crate::core::Abort;
pub use io::{Action, Ask, Event, ProbeId, StatusReport, Target};
pub use model::{Chosen, Model, Plan, Step};
pub use run::{MAX_RETRIES, RESTORE_GRACE};
pub use run_state::{RunEvent, RunState};

use crate::core::Core;
use crate::port::Port;

/// What a run needs to know of the system, fixed at start-up.
#[derive(Debug, Clone)]
pub struct Params {
    /// The daemons a run needs.
    pub needs: health::Needs,
    /// Photodiode samples per reading.
    pub samples: u32,
    /// Camera exposure of fiber mode's PSF frames [s].
    pub psf_exposure_s: f64,
    /// How long any one wait (a DM state, an answer, the controller's
    /// update) may take before the run fails.
    pub timeout: Duration,
    /// The loop's parameters at start (the configuration's; `set` changes
    /// them).
    pub settings: settings::Settings,
}

impl Params {
    /// Parameters with the default 60 s wait limit.
    pub fn new(needs: health::Needs, samples: u32, psf_exposure_s: f64) -> Self {
        Params {
            needs,
            samples,
            psf_exposure_s,
            timeout: Duration::from_secs(60),
            settings: settings::Settings::initial(efc_wfsc::settings::LoopSettings {
                gain: 1.0,
                log10reg: None,
                probe_min_nm: 0.1,
                probe_max_nm: 10.0,
            }),
        }
    }

    /// These parameters with the loop's settings at start `s` (the
    /// configuration's `[control]`).
    pub fn with_settings(mut self, s: efc_wfsc::settings::LoopSettings) -> Self {
        self.settings = settings::Settings::initial(s);
        self
    }
}

/// The sequencer: a model's runs, driven by events.
pub struct Sequencer {
    port: Rc<Port>,
    logic: Option<Pin<Box<dyn Future<Output = ()>>>>,
    state: Rc<std::cell::Cell<(RunState, u64, Mode)>>,
}

impl Sequencer {
    /// A sequencer with no run, over `model`.
    pub fn new<M: Model + 'static>(model: M, params: Params) -> Self {
        let port = Rc::new(Port::new());
        let state = Rc::new(std::cell::Cell::new((RunState::Idle, 0, Mode::Fiber)));
        let core = Core::new(Rc::clone(&port), model, params, Rc::clone(&state));
        Sequencer {
            port,
            logic: Some(Box::pin(core.serve())),
            state,
        }
    }

    /// Handles `ev`, which happened at `now` (since any fixed epoch, the
    /// same for every call); returns what to do, in order.
    ///
    /// When [`Sequencer::must_resume`] then holds, carry the actions out
    /// and call [`Sequencer::resume`]: the logic stopped so that they go
    /// out before the work that follows them.
    pub fn on(&mut self, ev: Event, now: Duration) -> Vec<Action> {
        self.port.push(ev);
        self.resume(now)
    }

    /// Goes on after a flush point (see [`Sequencer::on`]), at `now`.
    pub fn resume(&mut self, now: Duration) -> Vec<Action> {
        self.port.set_now(now.max(self.port.now()));
        let mut cx = Context::from_waker(Waker::noop());
        while let Some(logic) = self.logic.as_mut() {
            if logic.as_mut().poll(&mut cx) == Poll::Ready(()) {
                self.logic = None;
            } else if self.port.flushing() || !self.port.has_events() {
                break;
            }
        }
        self.port.take_actions()
    }

    /// Whether the logic stopped at a flush point: [`Sequencer::resume`]
    /// once the actions are carried out.
    pub fn must_resume(&self) -> bool {
        self.logic.is_some() && self.port.flushing()
    }

    /// When to send an [`Event::Tick`] if nothing else comes (None: not
    /// before the next event).
    pub fn poll_timeout(&self) -> Option<Duration> {
        self.port.wake().filter(|&t| t != Duration::MAX)
    }

    /// Whether the sequencer has finished (after [`Event::Shutdown`]).
    pub fn finished(&self) -> bool {
        self.logic.is_none()
    }

    /// The run state.
    pub fn state(&self) -> RunState {
        self.state.get().0
    }

    /// The run's iteration.
    pub fn iteration(&self) -> u64 {
        self.state.get().1
    }

    /// The mode of the run (or of the last one).
    pub fn mode(&self) -> Mode {
        self.state.get().2
    }
}

/// The loop's mode on the wire (`ControlRequest.mode`, `MeasureRequest.mode`,
/// `LoopStatus.mode`): 0 fiber, 1 pixel; `None` for another value.
pub fn mode_from_wire(v: u32) -> Option<Mode> {
    match v {
        0 => Some(Mode::Fiber),
        1 => Some(Mode::Pixel),
        _ => None,
    }
}

/// The wire value of a mode (0 fiber, 1 pixel).
pub fn mode_to_wire(mode: Mode) -> u32 {
    match mode {
        Mode::Fiber => 0,
        Mode::Pixel => 1,
    }
}

/// The mode's name as `efcctl run --mode` spells it.
pub fn mode_name(mode: Mode) -> &'static str {
    mode.name()
}
