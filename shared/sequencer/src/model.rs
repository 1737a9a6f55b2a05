//! What the sequencer asks of the loop's model: the estimation strategy's
//! step plan for an iteration, the SMF NI of a reading, the dark hole's
//! exposures. The supervisor implements it over its model kits; the tests
//! with a scripted one.

use efc_bus::schema::{FrameHeader, PhotodiodeReading};
use efc_wfsc::sim::Mode;

use crate::io::ProbeId;

/// One step of a plan the estimator chose: which probe, at what amplitude [m].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Chosen {
    /// Pair and sign.
    pub probe: ProbeId,
    /// Amplitude a [m]: the probe is the unit shape of pair k × sign × a.
    pub amplitude_m: f64,
}

/// A camera frame reduced to the dark hole, as the sequencer reads it.
pub trait DarkHoleStats {
    /// Dark-hole pixels at the full well.
    fn saturated(&self) -> usize;
    /// Dark-hole pixels.
    fn pixels(&self) -> usize;
    /// Mean normalized intensity over the dark hole.
    fn mean_ni(&self) -> f64;
    /// Largest normalized intensity in the dark hole.
    fn max_ni(&self) -> f64;
    /// The frame's exposure [s].
    fn exposure_s(&self) -> f64;
}

/// One measurement step of a plan: a probe on the DM, measured.
#[derive(Debug, Clone, PartialEq)]
pub struct Step {
    /// Which probe.
    pub probe: ProbeId,
    /// Its DM command [m], one height per actuator.
    pub heights: Vec<f64>,
    /// Camera exposure of its dark-hole frame in pixel mode [s] (unused in
    /// fiber mode).
    pub exposure_s: f64,
}

/// An iteration's measurements after the unprobed one, as the estimation
/// strategy asks for them: pairwise probing gives `+p₀, −p₀, +p₁, …`; a
/// recursive estimator may ask for one probe, or none.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Plan {
    /// The steps, in order.
    pub steps: Vec<Step>,
    /// Exposure of the next unprobed dark-hole frame [s] (pixel mode;
    /// None: unchanged).
    pub next_exposure_s: Option<f64>,
}

/// The loop's model, as the sequencer needs it.
pub trait Model {
    /// A camera frame reduced to the dark hole.
    type Frame: DarkHoleStats;

    /// Whether the model of `mode` is built; starts building it if not
    /// (asked again, every 20 ms, until it is). Err: the build failed.
    fn ready(&mut self, mode: Mode) -> Result<bool, String>;

    /// DM actuators.
    fn n_actuators(&self) -> usize;

    /// SMF normalized intensity of a photodiode reading's mean [ADU].
    fn smf_ni(&self, mean_adu: f64) -> f64;

    /// Camera frame `px` [ADU] with header `h`, reduced to the dark hole,
    /// or why it cannot be.
    fn reduce(&self, h: &FrameHeader, px: &[f32]) -> Result<Self::Frame, String>;

    /// RMS and peak-to-valley [m] of the DM surface of actuator heights
    /// `heights` [m], over the pupil.
    fn dm_stats(&self, heights: &[f64]) -> (f64, f64);

    /// The configured dark-hole exposure [s].
    fn exposure_s(&self) -> f64;

    /// The shortest dark-hole exposure [s]: a frame saturated at it fails
    /// the run.
    fn min_exposure_s(&self) -> f64;

    /// Why this model cannot run the loop in `mode` (None: it can): a
    /// start request in that mode is refused with the reason, before
    /// anything moves.
    fn refuses(&self, mode: Mode) -> Option<String> {
        let _ = mode;
        None
    }

    /// A run in `mode` begins: forget linearisations of earlier runs.
    fn begin_run(&mut self, mode: Mode);

    /// The plan of iteration `it`, whose DM command is `command` [m], from
    /// its unprobed reading and (pixel mode) dark-hole frame.
    fn plan(
        &mut self,
        it: u64,
        command: &[f64],
        reading: &PhotodiodeReading,
        frame: Option<&Self::Frame>,
    ) -> Result<Plan, String>;

    /// Whether the estimator chooses each iteration's probe plan
    /// (`estimate/plan`, [`crate::Event::Plan`]; the EKF) instead of
    /// [`Model::plan`]. Fiber mode only.
    fn estimator_plans(&self) -> bool {
        false
    }

    /// The DM steps of the plan the estimator chose for iteration `it`
    /// (whose command is `command` [m]): each probe's heights [m] from its
    /// pair's unit shape, sign and amplitude; Err: a step the model has no
    /// probe for.
    fn plan_of(&mut self, it: u64, command: &[f64], steps: &[Chosen]) -> Result<Plan, String> {
        let _ = (it, command, steps);
        Err("this model does not run the estimator's plans".into())
    }

    /// Iteration `next` will start from `command` [m] (the controller's
    /// update, now being applied): prepare what it needs (its
    /// linearisation) while the DM applies it.
    fn look_ahead(&mut self, next: u64, command: &[f64]) -> Result<(), String>;

    /// The loop's parameters `s` of a `set` checked by the configuration's
    /// rules (the error names the key and the reason; default: accepted).
    fn check_settings(&self, s: &efc_wfsc::settings::LoopSettings) -> Result<(), String> {
        let _ = s;
        Ok(())
    }

    /// Applies checked settings `s` from now on (the probe bounds of the
    /// plans to come; default: nothing).
    fn apply_settings(&mut self, s: &efc_wfsc::settings::LoopSettings) {
        let _ = s;
    }
}
