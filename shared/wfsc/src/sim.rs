//! The in-process closed loop: a *truth* bench (the plant: its own
//! aberrations, detector noise and model errors) is measured, and the *model*
//! bench drives estimation and control, exactly as the daemons will over the
//! bus.
//!
//! One iteration: evaluate the truth (figures of merit); relinearise the
//! model at the current DM if due; estimate the sensed elements (perfect, or
//! pairwise probing measured on the truth, one spectral channel per control
//! wavelength, as a spectrograph behind the fiber or a filtered camera gives);
//! compute the EFC update; clip to the stroke limits; apply.
//!
//! The truth has the lab's two limits that `[plant]` sets, exactly as
//! efc-plant computes them (the same pupil-plane modes,
//! [`efc_optics::polarized_modes`]): vortex leakage ε (a coherent √ε E in
//! the Lyot plane) and the fraction η of the light in the other circular
//! polarization, which sees the vortex of charge −l; the detectors read
//! I = (1−η)|x₊|² + η|x₋|². (The camera figures of the records — pixel
//! aperture and disc NI — are of the first polarization without leakage;
//! the SMF NI and every reading the loop takes have both.)

pub mod maintain;
pub mod spectrometer;

use crate::drift::Drift;
use crate::efc::EfcError;
use crate::ekf::{
    EkfError, EkfEstimator, EkfParams, ReadingFlags, UpdateSummary, fiber_probe_amplitude,
    loop_priors_each, nominal_variance, probe_amplitude,
};
use crate::ekf_pol::{
    PolEkf, fiber_pol_probe_amplitude, pol_loop_priors_each, pol_probe_amplitude,
};
use crate::engine::{Linearization, LoopModel, ProbePlan, weighted_stack};
use crate::estimator::{
    Estimator, EstimatorError, Measurement, PairwiseEstimator, PerfectEstimator, Sign, Step,
};
use crate::jacobian::{Elements, pixels_in_disc};
use crate::metrics::{DmStats, dm_stats, estimate_error};
use crate::noise::PhotodiodeNoise;
/// The `[plant]` table, here since the in-process loop takes it.
pub use crate::plant::PlantParams;
use crate::probes::ProbeParams;
use efc_optics::chain::lyot_mode;
use efc_optics::report::{Figures, report_at_floor};
use efc_optics::rng::SeededRng;
use efc_optics::{
    Band, Bench, BenchError, BenchParams, C64, FiberFloor, FloorError, LinearOperator, ParamError,
    Vortex, opposite_vortex, polarized_modes,
};
use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};
pub use spectrometer::spectrometer_plan;

/// What is sensed and nulled.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum Mode {
    /// Fibxels (EFC through the single-mode fiber).
    Fiber,
    /// Camera pixels in a dark hole around the fiber (conventional EFC).
    Pixel,
}

/// How the field is estimated.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum EstimatorKind {
    /// The truth's field is read directly (simulation only).
    Perfect,
    /// Pairwise DM probing measured on the truth.
    #[default]
    Pairwise,
    /// The extended Kalman filter ([`crate::ekf`]): predicted with each
    /// control step, updated with every measured DM state (the unprobed one
    /// and one probe pair per iteration, the pairs taken in turn).
    Ekf,
}

impl Mode {
    /// The name in the configuration and on the command line: `fiber`, `pixel`.
    pub fn name(self) -> &'static str {
        match self {
            Mode::Fiber => "fiber",
            Mode::Pixel => "pixel",
        }
    }
}

impl std::fmt::Display for Mode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::fmt::Display for EstimatorKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            EstimatorKind::Perfect => "perfect",
            EstimatorKind::Pairwise => "pairwise",
            EstimatorKind::Ekf => "ekf",
        })
    }
}

/// How the light behind the fiber is read in fiber mode (from `[photodiode]
/// backend`: [`Readout::Spectrometer`] for a spectrometer backend); pixel
/// mode reads the camera and ignores it.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Readout {
    /// One control channel per reading, each reading its own DM state, each
    /// channel probed with its own amplitude, with all of the photodiode's
    /// photons (`[plant.photodiode]`): a sequenced source or filter in
    /// front of the bench.
    #[default]
    PerChannel,
    /// A spectrometer behind the fiber: every DM state read once, one power
    /// per control channel (and fibxel), one probe amplitude for all
    /// channels ([`spectrometer_plan`]); channel c's detector receives its
    /// band weight w_c of the photons ([`PhotodiodeNoise::channel`]).
    Spectrometer,
    /// A detector of several wavelengths (a filter stepped through the
    /// band, or a spectrometer) with `[control.probes] per_band`: the
    /// unprobed DM state read once in every band, then each band probed
    /// alone at its own amplitude, each probed state read in that band
    /// only ([`Simulation::per_band_estimate`]); channel c's detector
    /// receives its band weight w_c of the photons, as behind the
    /// spectrometer. Pairwise only.
    PerBand,
}

impl Readout {
    /// The name in the logs: `per-channel`, `spectrometer`, `per-band`.
    pub fn name(self) -> &'static str {
        match self {
            Readout::PerChannel => "per-channel",
            Readout::Spectrometer => "spectrometer",
            Readout::PerBand => "per-band",
        }
    }
}

impl std::fmt::Display for Readout {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The daemons' estimator (the `[estimator]` table).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EstimatorParams {
    /// `"pairwise"` (default: pairwise probing afresh each iteration, the
    /// supervisor's probe plan) or `"ekf"` (the extended Kalman filter kept
    /// across iterations, its probe plan chosen by the estimator).
    #[serde(default)]
    pub kind: EstimatorKind,
}

impl EstimatorParams {
    /// Check the values: the daemons estimate with `pairwise` or `ekf`
    /// (`perfect` reads the truth's field, which only the in-process loop has).
    pub fn validate(&self) -> Result<(), ParamError> {
        if self.kind == EstimatorKind::Perfect {
            return Err(ParamError::new(
                "kind",
                "`perfect` reads the truth's field, which the daemons do not have \
                 (`efcctl simulate --estimator perfect` does); expected `pairwise` or `ekf`",
            ));
        }
        Ok(())
    }
}

/// Control-loop settings (the `[control]` table).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ControlParams {
    /// log10 of the Tikhonov regularisation per iteration (the last repeats).
    pub log10reg: Vec<f64>,
    /// If set, each iteration picks the best of these log10reg values on the
    /// model (nonlinear model NI after the step) instead of the schedule.
    #[serde(default)]
    pub log10reg_search: Option<Vec<f64>>,
    /// Loop gain applied to the EFC step.
    pub gain: f64,
    /// Relinearise the Jacobian every this many iterations (1 = every one).
    pub relinearize_every: usize,
    /// Per-actuator stroke limit of the total command [nm].
    pub stroke_limit_nm: f64,
    /// Radius of the pixel-mode dark hole around the fiber [λ0/D].
    pub dark_hole_radius_lam0_d: f64,
    /// Control every actuator, illuminated or not.
    #[serde(default)]
    pub control_all_actuators: bool,
    /// Dead or frozen actuators (never commanded; held at zero).
    #[serde(default)]
    pub frozen_actuators: Vec<usize>,
    /// A Jacobian written by `efcctl calibrate`, used by the controller for
    /// the first iteration (relative to the config file's directory);
    /// refused if it was made for another bench.
    #[serde(default)]
    pub jacobian_file: Option<String>,
    /// Pairwise probing settings.
    pub probes: ProbeParams,
    /// The model's fraction η of the light in the other circular
    /// polarization [fraction, 0 ≤ η ≤ 0.5], which sees the vortex's
    /// opposite charge −l (½ for unpolarized light, small behind circular
    /// polarizers). 0 (the default): the model has one polarization. With
    /// η > 0 the model has a second Jacobian G₋ (fiber mode only), the
    /// estimate carries both fields (the EKF or the perfect estimator;
    /// pairwise probing is single-polarization and refuses it), EFC nulls
    /// the total I = (1−η)|x₊|² + η|x₋|², and `probes.pairs` must be 4 or
    /// 6 (half the probes a little above the fiber, half below, so that the
    /// two fields respond differently).
    #[serde(default)]
    pub opposite_polarization: f64,
    /// The EKF hold's readings in maintenance (`[control.hold]`: `efcctl
    /// simulate --maintain`, and the daemons' EKF from its
    /// `from_iteration`; [`maintain::HoldParams`]).
    #[serde(default)]
    pub hold: maintain::HoldParams,
}

impl ControlParams {
    /// Check the values.
    pub fn validate(&self, n_actuators: usize) -> Result<(), ParamError> {
        if self.log10reg.is_empty() {
            return Err(ParamError::new("log10reg", "must list at least one value"));
        }
        for (i, v) in self.log10reg.iter().enumerate() {
            if !(v.is_finite() && (-15.0..=5.0).contains(v)) {
                return Err(ParamError::new(
                    format!("log10reg[{i}]"),
                    format!("must be in [-15, 5], got {v}"),
                ));
            }
        }
        if let Some(s) = &self.log10reg_search
            && (s.is_empty()
                || s.iter()
                    .any(|v| !(v.is_finite() && (-15.0..=5.0).contains(v))))
        {
            return Err(ParamError::new(
                "log10reg_search",
                "must be a non-empty list of values in [-15, 5]",
            ));
        }
        if !(self.gain.is_finite() && self.gain > 0.0 && self.gain <= 1.5) {
            return Err(ParamError::new(
                "gain",
                format!("must be in (0, 1.5], got {}", self.gain),
            ));
        }
        if self.relinearize_every == 0 {
            return Err(ParamError::new("relinearize_every", "must be ≥ 1"));
        }
        if !(self.stroke_limit_nm.is_finite() && self.stroke_limit_nm > 0.0) {
            return Err(ParamError::new(
                "stroke_limit_nm",
                "must be a positive number",
            ));
        }
        if !(self.dark_hole_radius_lam0_d.is_finite() && self.dark_hole_radius_lam0_d > 0.0) {
            return Err(ParamError::new(
                "dark_hole_radius_lam0_d",
                "must be a positive number",
            ));
        }
        if let Some(k) = self.frozen_actuators.iter().find(|&&k| k >= n_actuators) {
            return Err(ParamError::new(
                "frozen_actuators",
                format!("actuator {k} does not exist ({n_actuators} actuators)"),
            ));
        }
        let eta = self.opposite_polarization;
        if !(eta.is_finite() && (0.0..=0.5).contains(&eta)) {
            return Err(ParamError::new(
                "opposite_polarization",
                format!("must be in [0, 0.5] (a fraction of the light), got {eta}"),
            ));
        }
        let p = &self.probes;
        if eta > 0.0 {
            if p.pairs != 4 && p.pairs != 6 {
                return Err(ParamError::new(
                    "probes.pairs",
                    format!(
                        "must be 4 or 6 with opposite_polarization > 0 (two fields need probes \
                         of two spatial frequencies, half each), got {}",
                        p.pairs
                    ),
                ));
            }
        } else if !(2..=3).contains(&p.pairs) {
            return Err(ParamError::new(
                "probes.pairs",
                format!("must be 2 or 3, got {}", p.pairs),
            ));
        }
        if !(p.intensity_ratio.is_finite() && p.intensity_ratio > 0.0) {
            return Err(ParamError::new(
                "probes.intensity_ratio",
                "must be a positive number",
            ));
        }
        if !(p.min_amplitude_nm.is_finite()
            && p.min_amplitude_nm > 0.0
            && p.max_amplitude_nm >= p.min_amplitude_nm)
        {
            return Err(ParamError::new(
                "probes.min_amplitude_nm",
                "need 0 < min_amplitude_nm ≤ max_amplitude_nm",
            ));
        }
        if !(p.max_amplitude_nm.is_finite() && p.max_amplitude_nm <= 100.0) {
            return Err(ParamError::new(
                "probes.max_amplitude_nm",
                "must be ≤ 100 nm",
            ));
        }
        if !(p.pixel_region_lam0_d.is_finite() && p.pixel_region_lam0_d > 0.0) {
            return Err(ParamError::new(
                "probes.pixel_region_lam0_d",
                "must be a positive number",
            ));
        }
        self.hold
            .validate(p.max_amplitude_nm, p.pairs)
            .map_err(|e| e.prefixed("hold"))?;
        Ok(())
    }
}

/// Errors of a simulation.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// A bench could not be built.
    #[error(transparent)]
    Bench(#[from] BenchError),
    /// A parameter is invalid.
    #[error("invalid parameter {0}")]
    Param(#[from] ParamError),
    /// The solver failed.
    #[error(transparent)]
    Efc(#[from] EfcError),
    /// The estimator failed.
    #[error(transparent)]
    Estimator(#[from] EstimatorError),
    /// The EKF refused an input.
    #[error(transparent)]
    Ekf(#[from] EkfError),
    /// Pupil-plane modes (the limits', a drifted fiber's) do not fit their
    /// bench (a bug, not an input).
    #[error(transparent)]
    Floor(#[from] FloorError),
}

/// Everything a run needs besides the benches.
#[derive(Clone, Debug)]
pub struct SimSettings {
    /// Fiber or pixel control.
    pub mode: Mode,
    /// Estimator.
    pub estimator: EstimatorKind,
    /// Number of control iterations.
    pub iterations: usize,
    /// Control settings.
    pub control: ControlParams,
    /// Plant settings.
    pub plant: PlantParams,
    /// Seed of the noise and of the actuator gain errors.
    pub seed: u64,
    /// How the fiber's light is read (fiber mode; see [`Readout`]).
    pub readout: Readout,
}

/// The record of one iteration (state measured before its correction).
#[derive(Clone, Debug, Serialize)]
pub struct IterationRecord {
    /// Iteration number (0 = initial state).
    pub iteration: usize,
    /// Truth figures per evaluation wavelength.
    pub per_wavelength: Vec<(f64, Figures)>,
    /// Truth figures averaged over the evaluation band.
    pub band: Figures,
    /// DM surface statistics within the pupil.
    pub dm: DmStats,
    /// Relative error of the estimate used at this iteration (NaN when
    /// none); with two polarizations in the model, of the stacked
    /// [√(1−η) x₊, √η x₋] (η the model's).
    pub estimate_error: f64,
    /// log10reg used for this iteration's step.
    pub log10reg: f64,
    /// β used for this iteration's step.
    pub beta: f64,
    /// Actuators clipped by the stroke limit in this step.
    pub clipped: usize,
    /// Probe amplitude used [m] (0 for the perfect estimator).
    pub probe_amplitude_m: f64,
    /// Worst condition number of H over the elements (1 for perfect; for
    /// the EKF, of the posterior field covariance).
    pub worst_condition: f64,
    /// The DM command [m, one height per actuator] whose light the figures
    /// are of: the state before this iteration's correction (the last
    /// record's, after the final one). Not serialized (the products write
    /// it as FITS).
    #[serde(skip)]
    pub command_m: Vec<f64>,
    /// The field estimate this iteration's correction used [model
    /// √power], every element of every control channel (with two
    /// polarizations in the model, every x₊ then every x₋); empty
    /// without a correction (the last record, the hold's open drift). Not
    /// serialized.
    #[serde(skip)]
    pub estimate: Vec<C64>,
    /// The truth's field at the same elements, in the same order. Not
    /// serialized.
    #[serde(skip)]
    pub true_field: Vec<C64>,
}

/// The truth's lab limits (`[plant]`): see the module doc.
struct TruthLimits {
    /// Fraction η of the light in the other circular polarization.
    eta: f64,
    /// Vortex leakage ε (intensity fraction).
    leakage: f64,
    /// The vortex of charge −l (η > 0).
    opposite: Option<Vortex>,
}

impl TruthLimits {
    /// Whether the truth differs from a single-polarization, leak-free one.
    fn any(&self) -> bool {
        self.eta > 0.0 || self.leakage > 0.0
    }
}

/// The detected powers (1−η)|x₊|² + η|x₋|² of fibxel or pixel values `x`
/// [√power]: with η > 0, `x` holds every x₊ then every x₋; with η = 0 the
/// |x|² of each.
fn detected_powers(x: &[C64], eta: f64) -> Vec<f64> {
    if eta > 0.0 {
        let n = x.len() / 2;
        (0..n)
            .map(|i| (1.0 - eta) * x[i].norm_sqr() + eta * x[n + i].norm_sqr())
            .collect()
    } else {
        x.iter().map(|v| v.norm_sqr()).collect()
    }
}

/// A closed-loop simulation (see the module doc).
pub struct Simulation {
    engine: LoopModel,
    truth_eval: Bench,
    truth_ctrl: Bench,
    settings: SimSettings,
    gains: DVector<f64>,
    rng: SeededRng,
    /// The model's sensed elements on the truth at the control wavelengths.
    truth_elements: Vec<Elements>,
    /// In fiber mode, the truth's fibxels at the control wavelengths without
    /// a propagation.
    truth_floor: Option<FiberFloor>,
    /// The truth's fibxels at the evaluation wavelengths (for the records).
    eval_floor: FiberFloor,
    /// The truth's leakage and other polarization.
    limits: TruthLimits,
    /// With leakage or η > 0, the truth's fibxels at the evaluation
    /// wavelengths with both (every fiber's x₊, then its x₋).
    eval_limits_floor: Option<FiberFloor>,
    /// The two-polarization EKF per control channel (the model's η > 0).
    ekf_pol: Vec<PolEkf>,
    /// Current DM command [m] (all actuators).
    pub command: DVector<f64>,
    /// The EKF's settings ([`EstimatorKind::Ekf`]).
    ekf_params: EkfParams,
    /// One EKF per control channel, made at the first estimate.
    ekf: Vec<EkfEstimator>,
    /// EKF elements reset on divergence, and readings refused (flagged).
    ekf_resets: usize,
    ekf_refused: usize,
    /// Per channel, whether the next EKF estimate takes every probe pair
    /// (a fresh or reset filter).
    ekf_fresh: Vec<bool>,
    /// DM states measured so far, and at each record of the run.
    states: usize,
    states_at: Vec<usize>,
    /// The truth's drift (`[plant.drift]`), stepped after each maintenance
    /// correction ([`maintain`]; the dig is on the static bench).
    drift: Option<Drift>,
}

/// Per control channel, its fibxels' fields [model √power].
type PerChannel = Vec<Vec<C64>>;

/// Where an in-process EKF's readings come from.
#[derive(Clone, Copy, Debug)]
pub(crate) enum EkfSource {
    /// Control channel c, read alone (a photodiode per wavelength, or the
    /// camera's pixels).
    Channel(usize),
    /// Every control channel at once: a spectrometer's spectrum.
    Spectrum,
}

/// Whether estimator `kind` can estimate the model of `control`: pairwise
/// probing estimates one polarization, so it is refused with `[control]
/// opposite_polarization` > 0 (the in-process loop's and the daemons' rule).
pub fn check_estimator(control: &ControlParams, kind: EstimatorKind) -> Result<(), ParamError> {
    if control.opposite_polarization > 0.0 && kind == EstimatorKind::Pairwise {
        return Err(ParamError::new(
            "control.opposite_polarization",
            "pairwise probing estimates one polarization (its pairs solve the two real \
             unknowns of one field); estimate both with the EKF (`--estimator ekf`, \
             `[estimator] kind = \"ekf\"`) or set it to 0",
        ));
    }
    Ok(())
}

impl Simulation {
    /// Build the model bench for `control_band`, the truth for `eval_band` and
    /// for the control wavelengths.
    pub fn new(
        model_params: &BenchParams,
        eval_band: &Band,
        control_band: &Band,
        settings: SimSettings,
    ) -> Result<Self, SimError> {
        settings.plant.validate().map_err(|e| e.prefixed("plant"))?;
        check_estimator(&settings.control, settings.estimator)?;
        if settings.readout == Readout::PerBand && settings.estimator == EstimatorKind::Ekf {
            return Err(ParamError::new(
                "control.probes.per_band",
                "is pairwise probing's (the EKF chooses its own probes, one amplitude for \
                 every band); set it false, or estimate pairwise",
            )
            .into());
        }
        let engine = LoopModel::new(model_params, control_band, &settings.control, settings.mode)?;
        let model = engine.bench();
        let truth_eval = settings.plant.truth_bench(model_params, eval_band)?;
        let truth_ctrl = if eval_band == control_band {
            truth_eval.clone()
        } else {
            settings.plant.truth_bench(model_params, control_band)?
        };
        let n_act = model.dm().n_actuators();
        let mut rng = SeededRng::new(settings.seed);
        let gains = settings.plant.actuator_gains(n_act, &mut rng);
        // The pixel dark hole is a region of the camera around the model's
        // fibers; the truth's camera samples the same pixels.
        let dark_hole: Vec<(usize, usize)> = model_params
            .fibers
            .iter()
            .flat_map(|f| {
                pixels_in_disc(
                    model,
                    f.position_lam0_d,
                    settings.control.dark_hole_radius_lam0_d,
                )
            })
            .collect();
        // The truth is only read out, never linearised.
        let truth_elements = (0..truth_ctrl.channels().len())
            .map(|c| match settings.mode {
                Mode::Fiber => Elements::fibxels(&truth_ctrl, c),
                Mode::Pixel => Elements::pixel_readout(&truth_ctrl, c, &dark_hole),
            })
            .collect();
        let eta = settings.plant.opposite_polarization;
        let limits = TruthLimits {
            eta,
            leakage: settings.plant.vortex_leakage,
            opposite: (eta > 0.0).then(|| opposite_vortex(&truth_eval)),
        };
        // The pupil-plane modes with the limits, as efc-plant builds them.
        let limited_floor = |bench: &Bench| {
            FiberFloor::from_modes(
                bench,
                &polarized_modes(bench, limits.opposite.as_ref(), limits.leakage),
            )
        };
        let truth_floor = match settings.mode {
            Mode::Fiber if limits.any() => Some(limited_floor(&truth_ctrl)?),
            Mode::Fiber => Some(FiberFloor::new(&truth_ctrl)),
            Mode::Pixel => None,
        };
        let eval_floor = FiberFloor::new(&truth_eval);
        let drift = match settings.plant.drift.as_ref().filter(|d| d.is_active()) {
            Some(d) => Some(Drift::new(d, &truth_eval).map_err(|e| e.prefixed("plant.drift"))?),
            None => None,
        };
        let eval_limits_floor = if limits.any() {
            Some(limited_floor(&truth_eval)?)
        } else {
            None
        };
        Ok(Simulation {
            command: DVector::zeros(n_act),
            engine,
            truth_eval,
            truth_ctrl,
            settings,
            gains,
            rng,
            truth_elements,
            truth_floor,
            eval_floor,
            limits,
            eval_limits_floor,
            ekf_pol: Vec::new(),
            ekf_params: EkfParams::default(),
            ekf: Vec::new(),
            ekf_resets: 0,
            ekf_refused: 0,
            ekf_fresh: Vec::new(),
            states: 0,
            states_at: Vec::new(),
            drift,
        })
    }

    /// Set the EKF's settings (before [`Self::run`]; default
    /// [`EkfParams::default`]).
    pub fn set_ekf_params(&mut self, params: EkfParams) -> Result<(), SimError> {
        params.validate().map_err(|e| e.prefixed("ekf"))?;
        self.ekf_params = params;
        Ok(())
    }

    /// EKF elements reset on divergence so far, and readings it refused
    /// (flagged saturated).
    pub fn ekf_events(&self) -> (usize, usize) {
        (self.ekf_resets, self.ekf_refused)
    }

    /// DM states measured (each call of [`Self::measure`], a reading of
    /// one control channel, and of [`Self::measure_spectrum`], of every
    /// channel at once) before each record of the last [`Self::run`]:
    /// `[i]` for iteration i.
    pub fn dm_states(&self) -> &[usize] {
        &self.states_at
    }

    /// The model bench (control wavelengths).
    pub fn model(&self) -> &Bench {
        self.engine.bench()
    }

    /// The truth bench at the evaluation wavelengths.
    pub fn truth(&self) -> &Bench {
        &self.truth_eval
    }

    /// Controlled actuator indices.
    pub fn controlled(&self) -> &[usize] {
        self.engine.controlled()
    }

    /// The surface the truth's DM takes for command `u` [m] (with its gain errors).
    pub fn dm_surface(&self, u: &DVector<f64>) -> DMatrix<f64> {
        self.truth_eval.dm().surface(&u.component_mul(&self.gains))
    }

    /// The truth's pupil-plane surface for command `u` [m]: the DM's
    /// ([`Self::dm_surface`]) plus the drift's OPD as a surface
    /// ([`Drift::surface_m`]).
    pub fn true_surface(&self, u: &DVector<f64>) -> DMatrix<f64> {
        let s = self.dm_surface(u);
        match &self.drift {
            Some(d) => s + d.surface_m(),
            None => s,
        }
    }

    /// Noiseless truth element values x₊ at control channel `c` for
    /// command `u` (fibxels from the pupil-plane modes, pixels by a
    /// propagation; with the truth's leakage).
    pub fn truth_values(&self, c: usize, u: &DVector<f64>) -> Vec<C64> {
        self.truth_fields(c, u).0
    }

    /// The truth's element values of both polarizations at control channel
    /// `c` for command `u` [√power]: x₊ and, when `[plant]
    /// opposite_polarization` > 0, x₋ (through the vortex of charge −l),
    /// each with the leakage.
    pub fn truth_fields(&self, c: usize, u: &DVector<f64>) -> (Vec<C64>, Option<Vec<C64>>) {
        let surface = self.true_surface(u);
        if let Some(mut x) = self
            .truth_floor
            .as_ref()
            .and_then(|f| f.channel_values(c, &surface, [0.0, 0.0]))
        {
            if self.limits.eta > 0.0 {
                let minus = x.split_off(x.len() / 2);
                return (x, Some(minus));
            }
            return (x, None);
        }
        let e = self.truth_ctrl.pupil_field(c, &surface);
        let (a, b) = (
            (1.0 - self.limits.leakage).sqrt(),
            self.limits.leakage.sqrt(),
        );
        let through = |v: &Vortex| {
            let mut lyot = v.forward(&e);
            if self.limits.leakage > 0.0 {
                lyot.data.zip_apply(&e.data, |l, p| *l = *l * a + p * b);
            }
            self.truth_elements[c].values(&lyot)
        };
        let plus = through(self.truth_ctrl.vortex());
        (plus, self.limits.opposite.as_ref().map(through))
    }

    /// The truth's detected element powers (1−η)|x₊|² + η|x₋|² at control
    /// channel `c` for command `u` [truth power units, noiseless].
    pub fn truth_powers(&self, c: usize, u: &DVector<f64>) -> Vec<f64> {
        match self.truth_fields(c, u) {
            (plus, None) => plus.iter().map(|y| y.norm_sqr()).collect(),
            (mut plus, Some(minus)) => {
                plus.extend(minus);
                detected_powers(&plus, self.limits.eta)
            }
        }
    }

    /// Normalisation of an element's intensity on `bench` at channel `c`
    /// (P0 for fibxels, the non-coronagraphic peak for pixels).
    fn norm(&self, bench: &Bench, c: usize) -> f64 {
        let ch = &bench.channels()[c];
        match self.settings.mode {
            Mode::Fiber => ch.p0,
            Mode::Pixel => ch.peak,
        }
    }

    /// A (noisy) measurement of the element intensities at control channel
    /// `c` for command `u`, in model power units: one DM state, read by
    /// channel `c`'s detector ([`Self::photodiode`] in fiber mode).
    pub fn measure(&mut self, c: usize, u: &DVector<f64>) -> Vec<f64> {
        self.states += 1;
        self.read(c, u)
    }

    /// The photodiode that reads control channel `c` in fiber mode (None
    /// for a noiseless plant): `[plant.photodiode]` itself channel by
    /// channel ([`Readout::PerChannel`]); behind a spectrometer, its
    /// channel with the truth's band weight w_c of the photons
    /// ([`PhotodiodeNoise::channel`]).
    pub fn photodiode(&self, c: usize) -> Option<PhotodiodeNoise> {
        let pd = self.settings.plant.photodiode.as_ref()?;
        Some(match self.settings.readout {
            Readout::PerChannel => pd.clone(),
            Readout::Spectrometer | Readout::PerBand => {
                let w = self
                    .truth_ctrl
                    .channels()
                    .get(c)
                    .map_or(1.0, |ch| ch.weight);
                pd.channel(w)
            }
        })
    }

    /// Channel `c`'s reading of command `u` [model power units], not
    /// counted as a DM state.
    fn read(&mut self, c: usize, u: &DVector<f64>) -> Vec<f64> {
        let truth_norm = self.norm(&self.truth_ctrl, c);
        let model_norm = self.engine.norm(c);
        let powers = self.truth_powers(c, u);
        let mut saturated = false;
        let pd = self.photodiode(c);
        powers
            .iter()
            .map(|p| {
                let ni = p / truth_norm;
                let noisy = match (self.settings.mode, &pd, &self.settings.plant.camera) {
                    (Mode::Fiber, Some(pd), _) => pd.read(&mut self.rng, ni),
                    (Mode::Pixel, _, Some(cam)) => cam.read(&mut self.rng, ni, &mut saturated),
                    _ => ni,
                };
                noisy * model_norm
            })
            .collect()
    }

    /// The record of iteration `it` as it starts (the DM states measured so
    /// far noted for [`Self::dm_states`]): the truth's figures and the DM's
    /// statistics now; the step's fields are filled in as the iteration runs.
    fn start_record(&mut self, it: usize) -> IterationRecord {
        self.states_at.push(self.states);
        let (per_wavelength, band) = self.figures();
        let dm = dm_stats(&self.dm_surface(&self.command), self.truth_eval.pupil());
        IterationRecord {
            iteration: it,
            per_wavelength,
            band,
            dm,
            estimate_error: f64::NAN,
            log10reg: f64::NAN,
            beta: f64::NAN,
            clipped: 0,
            probe_amplitude_m: 0.0,
            worst_condition: f64::NAN,
            command_m: self.command.as_slice().to_vec(),
            estimate: Vec::new(),
            true_field: Vec::new(),
        }
    }

    fn figures(&self) -> (Vec<(f64, Figures)>, Figures) {
        // The SMF NI as the simulated bench computes it (efc-plant), so
        // that the loop in one process and over the bus agree to the bit.
        let surface = self.true_surface(&self.command);
        let mut r = report_at_floor(&self.truth_eval, &self.eval_floor, &surface);
        if let Some(f) = &self.eval_limits_floor {
            // Both polarizations and the leakage, as efc-plant's fiber powers.
            for (c, (ch, rep)) in self
                .truth_eval
                .channels()
                .iter()
                .zip(&mut r.channels)
                .enumerate()
            {
                if let Some(x) = f.channel_values(c, &surface, [0.0, 0.0]) {
                    rep.figures.smf_ni = detected_powers(&x, self.limits.eta)
                        .iter()
                        .map(|p| p / ch.p0)
                        .collect();
                }
            }
            let n = r.band.smf_ni.len();
            r.band.smf_ni = (0..n)
                .map(|i| {
                    r.channels
                        .iter()
                        .map(|c| c.weight * c.figures.smf_ni[i])
                        .sum()
                })
                .collect();
        }
        let per = r
            .channels
            .into_iter()
            .map(|c| (c.wavelength_nm, c.figures))
            .collect();
        (per, r.band)
    }

    /// Pairwise estimate at channel `c`; returns (field, amplitude [m], worst condition).
    fn pairwise(&mut self, c: usize, g: &DMatrix<C64>) -> Result<(Vec<C64>, f64, f64), SimError> {
        let u0 = self.command.clone();
        let i0 = self.measure(c, &u0);
        let plan = self.engine.probe_plan(g, &i0);
        let (field, worst) = self.probe_pairs(&plan, i0, |s, u| s.measure(c, u))?;
        Ok((field, plan.amplitude_m, worst))
    }

    /// The pairwise estimate of `plan` about the current command from the
    /// unprobed readings `i0` [model power units], each probed DM state
    /// read by `read` (its command [m] → readings), pair by pair, + then
    /// −; returns (field [model √power], worst condition number of H, at
    /// least 1).
    fn probe_pairs(
        &mut self,
        plan: &ProbePlan,
        i0: Vec<f64>,
        mut read: impl FnMut(&mut Self, &DVector<f64>) -> Vec<f64>,
    ) -> Result<(Vec<C64>, f64), SimError> {
        let u0 = self.command.clone();
        let mut est = PairwiseEstimator::new(i0.len(), plan.shapes.len());
        est.begin(plan.responses.clone());
        est.update(&Measurement::Intensity {
            step: Step::Unprobed,
            values: i0,
        })?;
        for k in 0..plan.shapes.len() {
            for (sign, f) in [(Sign::Plus, 1.0), (Sign::Minus, -1.0)] {
                let values = read(self, &(&u0 + plan.probe(k, f)));
                est.update(&Measurement::Intensity {
                    step: Step::Probe { k, sign },
                    values,
                })?;
            }
        }
        let e = est.estimate()?;
        let worst = e.quality.iter().map(|q| q.condition).fold(1.0, f64::max);
        Ok((e.field, worst))
    }

    /// The variance [model power²] of each reading `values` [model power
    /// units] at channel `c`, and whether one is saturated: the detector's
    /// noise model ([`PhotodiodeNoise::variance`] in fiber mode,
    /// [`CameraNoise::variance`] in pixel mode); without one (a noiseless
    /// plant), a nominal 1e-6 relative error and 1e-15 of the
    /// normalisation.
    ///
    /// [`PhotodiodeNoise::variance`]: crate::noise::PhotodiodeNoise::variance
    /// [`CameraNoise::variance`]: crate::noise::CameraNoise::variance
    fn reading_variance(&self, c: usize, values: &[f64]) -> (Vec<f64>, bool) {
        let norm = self.engine.norm(c);
        let plant = &self.settings.plant;
        let pd = self.photodiode(c);
        // (variance [NI²], saturated) of a reading of `ni` [NI].
        let detector = |ni: f64| match (self.settings.mode, &pd, &plant.camera) {
            (Mode::Fiber, Some(pd), _) => Some((pd.variance(ni), pd.saturated(ni))),
            (Mode::Pixel, _, Some(cam)) => Some((cam.variance(ni), cam.saturated(ni))),
            _ => None,
        };
        let mut any_saturated = false;
        let var = values
            .iter()
            .map(|v| match detector(v / norm) {
                Some((var, sat)) => {
                    any_saturated |= sat;
                    var * norm * norm
                }
                None => nominal_variance(*v, norm),
            })
            .collect();
        (var, any_saturated)
    }

    /// One DM state's readings for an EKF from `src` [model power units].
    fn ekf_read(&mut self, src: EkfSource, u: &DVector<f64>) -> Vec<f64> {
        match src {
            EkfSource::Channel(c) => self.measure(c, u),
            EkfSource::Spectrum => self.measure_spectrum(u),
        }
    }

    /// The variances [model power²] of readings `values` from `src`, their
    /// flags and the elements left out: one channel's reading is refused
    /// whole when saturated; a spectrum leaves out the channels that
    /// saturated and is refused only when every one did (as over the bus).
    fn ekf_variance(&self, src: EkfSource, values: &[f64]) -> (Vec<f64>, ReadingFlags, Vec<bool>) {
        match src {
            EkfSource::Channel(c) => {
                let (var, saturated) = self.reading_variance(c, values);
                let flags = ReadingFlags {
                    saturated,
                    incomplete: false,
                };
                (var, flags, Vec::new())
            }
            EkfSource::Spectrum => {
                let n = self.engine.bench().channels().len().max(1);
                let per = (values.len() / n).max(1);
                let var = (values.chunks(per).enumerate())
                    .flat_map(|(c, v)| self.reading_variance(c, v).0)
                    .collect();
                let skip = self.spectrum_saturation(values);
                let flags = ReadingFlags {
                    saturated: !skip.is_empty() && skip.iter().all(|&s| s),
                    incomplete: false,
                };
                (var, flags, skip)
            }
        }
    }

    /// Feed one reading `values` from `src`, probed with `probe`, to EKF
    /// `f`; a saturated reading is refused by the filter and counted.
    fn ekf_feed(
        &mut self,
        f: usize,
        src: EkfSource,
        probe: Option<&[C64]>,
        values: &[f64],
    ) -> Result<(), SimError> {
        let (var, flags, skip) = self.ekf_variance(src, values);
        let res = self.ekf[f].update_reading_except(probe, values, &var, flags, &skip);
        self.ekf_outcome(f, res)
    }

    /// Feed the readings `plus`, `minus` of probe ±r from `src` to EKF `f`
    /// as one pair difference.
    fn ekf_feed_pair(
        &mut self,
        f: usize,
        src: EkfSource,
        r: &[C64],
        plus: &[f64],
        minus: &[f64],
    ) -> Result<(), SimError> {
        let (vp, fp, sp) = self.ekf_variance(src, plus);
        let (vm, fm, sm) = self.ekf_variance(src, minus);
        let flags = ReadingFlags {
            saturated: fp.saturated || fm.saturated,
            incomplete: false,
        };
        let skip: Vec<bool> = sp.iter().zip(&sm).map(|(a, b)| *a || *b).collect();
        let res =
            self.ekf[f].update_pair_difference_except(r, (plus, &vp), (minus, &vm), flags, &skip);
        self.ekf_outcome(f, res)
    }

    fn ekf_outcome(
        &mut self,
        c: usize,
        res: Result<UpdateSummary, EkfError>,
    ) -> Result<(), SimError> {
        match res {
            Ok(sum) => {
                self.ekf_resets += sum.reset.len();
                if !sum.reset.is_empty() {
                    self.ekf_fresh[c] = true;
                }
            }
            Err(EkfError::Flagged(_)) => self.ekf_refused += 1,
            Err(e) => return Err(e.into()),
        }
        Ok(())
    }

    /// EKF estimate at channel `c` (Jacobian block `g`) in iteration `it`
    /// ([`Self::ekf_loop_estimate`] of channel `c`'s readings, its own
    /// filter).
    fn ekf_estimate(
        &mut self,
        c: usize,
        g: &DMatrix<C64>,
        it: usize,
    ) -> Result<(Vec<C64>, f64, f64), SimError> {
        let norms = vec![self.engine.norm(c); g.nrows()];
        self.ekf_loop_estimate(c, EkfSource::Channel(c), g, &norms, it)
    }

    /// The EKF estimate of every channel behind a spectrometer at
    /// linearisation `lin` in iteration `it`: one filter over the stacked
    /// Jacobian's rows ([`LoopModel::stacked`]; every channel's elements,
    /// each with its channel's normalisation), every DM state read as one
    /// spectrum, one probe amplitude for all ([`fiber_probe_amplitude`]).
    /// Returns (per control channel its field, amplitude [m], worst
    /// condition), as [`Self::spectrometer_estimate`].
    pub(super) fn spectrometer_ekf_estimate(
        &mut self,
        lin: &Linearization,
        it: usize,
    ) -> Result<(Vec<Vec<C64>>, f64, f64), SimError> {
        let g = LoopModel::stacked(lin);
        let norms: Vec<f64> = (lin.blocks.iter().enumerate())
            .flat_map(|(c, b)| std::iter::repeat_n(self.engine.norm(c), b.nrows()))
            .collect();
        let (field, a, worst) = self.ekf_loop_estimate(0, EkfSource::Spectrum, &g, &norms, it)?;
        let mut field = field.into_iter();
        let per_channel = (lin.blocks.iter())
            .map(|b| field.by_ref().take(b.nrows()).collect())
            .collect();
        Ok((per_channel, a, worst))
    }

    /// EKF estimate with filter `f` of the readings from `src` (Jacobian
    /// `g`, elements' normalisations `norms` [model power]) in iteration
    /// `it`: the unprobed reading, then the pair `it mod pairs` at the
    /// amplitude of [`probe_amplitude`] (fiber mode:
    /// [`fiber_probe_amplitude`]; ratio `probes.intensity_ratio`, clamped
    /// to the probe bounds); each element's prior (what a reset returns
    /// to) is refreshed from its unprobed reading. Returns (field,
    /// amplitude [m], worst condition of the field covariance).
    fn ekf_loop_estimate(
        &mut self,
        f: usize,
        src: EkfSource,
        g: &DMatrix<C64>,
        norms: &[f64],
        it: usize,
    ) -> Result<(Vec<C64>, f64, f64), SimError> {
        let u0 = self.command.clone();
        let i0 = self.ekf_read(src, &u0);
        let priors = loop_priors_each(&self.ekf_params, &i0, norms);
        if self.ekf.len() <= f {
            self.ekf
                .push(EkfEstimator::new(self.ekf_params.clone(), priors)?);
            self.ekf_fresh.push(true);
        } else {
            self.ekf[f].refresh_priors(priors)?;
        }
        self.ekf_feed(f, src, None, &i0)?;
        let unit = self.engine.unit_responses(g);
        // A fresh (or reset) filter knows no direction of the field: it
        // takes every pair once, each as its linear pair difference (the
        // pairwise measurement, exact where the linearisation of a broad
        // prior is not); then one pair an iteration, in turn, every reading
        // an update.
        let fresh = self.ekf_fresh[f];
        let pairs: Vec<usize> = if fresh {
            (0..unit.len()).collect()
        } else {
            vec![it % unit.len()]
        };
        self.ekf_fresh[f] = false;
        let (noise_sd, _, _) = self.ekf_variance(src, &i0);
        let noise_sd: Vec<f64> = noise_sd.iter().map(|v| v.sqrt()).collect();
        let rule = if self.settings.mode == Mode::Fiber {
            fiber_probe_amplitude
        } else {
            probe_amplitude
        };
        let mut amplitude = 0.0f64;
        for k in pairs {
            let p = &self.settings.control.probes;
            let a = rule(
                self.ekf[f].covariances(),
                &unit[k],
                &noise_sd,
                p.intensity_ratio,
            );
            let a = p.clamp_amplitude_m(a);
            amplitude = amplitude.max(a);
            let shape = self.engine.shapes()[k].clone();
            let r: Vec<C64> = unit[k].iter().map(|v| v * a).collect();
            if fresh {
                let plus = self.ekf_read(src, &(&u0 + &shape * a));
                let minus = self.ekf_read(src, &(&u0 - &shape * a));
                self.ekf_feed_pair(f, src, &r, &plus, &minus)?;
            } else {
                for sign in [1.0, -1.0] {
                    let rs: Vec<C64> = r.iter().map(|v| v * sign).collect();
                    let values = self.ekf_read(src, &(&u0 + &shape * (a * sign)));
                    self.ekf_feed(f, src, Some(&rs), &values)?;
                }
            }
        }
        let (field, worst) = self.ekf_current(f);
        Ok((field, amplitude, worst))
    }

    /// Channel `c`'s EKF field estimate now [√power] and the worst
    /// condition number of its elements' field covariances (at least 1).
    fn ekf_current(&self, c: usize) -> (Vec<C64>, f64) {
        let e = self.ekf[c].current();
        let worst = e.quality.iter().map(|q| q.condition).fold(1.0, f64::max);
        (e.field, worst)
    }

    /// The two-polarization EKF estimate at channel `c` (Jacobian blocks
    /// `g` = G₊ and `gm` = G₋), as [`Self::ekf_estimate`]
    /// with [`PolEkf`]: the unprobed reading, then every probe pair, each
    /// as one pair difference (whose probe intensity |r|² and its modelled
    /// error cancel), in every iteration.
    /// Returns (x̂₊, x̂₋, amplitude [m], worst condition of the 4 × 4 field
    /// covariance).
    fn ekf_pol_estimate(
        &mut self,
        c: usize,
        g: &DMatrix<C64>,
        gm: &DMatrix<C64>,
    ) -> Result<(Vec<C64>, Vec<C64>, f64, f64), SimError> {
        let norms = vec![self.engine.norm(c); g.nrows()];
        self.ekf_pol_loop_estimate(c, EkfSource::Channel(c), (g, gm), &norms)
    }

    /// The two-polarization EKF estimate of every channel behind a
    /// spectrometer at linearisation `lin`: one filter over the stacked
    /// G₊ and G₋ (every channel's elements, each with its channel's
    /// normalisation), every DM state read as one spectrum. Returns (per
    /// control channel x̂₊, per control channel x̂₋, amplitude [m], worst
    /// condition).
    pub(super) fn spectrometer_pol_estimate(
        &mut self,
        lin: &Linearization,
    ) -> Result<(PerChannel, PerChannel, f64, f64), SimError> {
        let g = LoopModel::stacked(lin);
        let gm = weighted_stack(&lin.minus, &[], 0.0, g.ncols());
        let norms: Vec<f64> = (lin.blocks.iter().enumerate())
            .flat_map(|(c, b)| std::iter::repeat_n(self.engine.norm(c), b.nrows()))
            .collect();
        let (xp, xm, a, worst) =
            self.ekf_pol_loop_estimate(0, EkfSource::Spectrum, (&g, &gm), &norms)?;
        let split = |x: Vec<C64>| -> Vec<Vec<C64>> {
            let mut x = x.into_iter();
            (lin.blocks.iter())
                .map(|b| x.by_ref().take(b.nrows()).collect())
                .collect()
        };
        Ok((split(xp), split(xm), a, worst))
    }

    /// The two-polarization EKF estimate with filter `f` of the readings
    /// from `src` (Jacobians `g` = (G₊, G₋), elements' normalisations
    /// `norms` [model power]), as [`Self::ekf_pol_estimate`] describes. A
    /// reading with a saturated element is refused whole (the 5-state
    /// filter leaves no element out).
    fn ekf_pol_loop_estimate(
        &mut self,
        f: usize,
        src: EkfSource,
        (g, gm): (&DMatrix<C64>, &DMatrix<C64>),
        norms: &[f64],
    ) -> Result<(Vec<C64>, Vec<C64>, f64, f64), SimError> {
        let eta = self.engine.eta();
        let u0 = self.command.clone();
        let i0 = self.ekf_read(src, &u0);
        let priors = pol_loop_priors_each(&self.ekf_params, &i0, norms);
        if self.ekf_pol.len() <= f {
            self.ekf_pol
                .push(PolEkf::new(self.ekf_params.clone(), eta, priors)?);
            self.ekf_fresh.push(true);
        } else {
            self.ekf_pol[f].refresh_priors(priors)?;
        }
        // (variances, flags): any element saturated refuses the reading.
        let variance = |s: &Self, values: &[f64]| {
            let (var, flags, skip) = s.ekf_variance(src, values);
            let saturated = flags.saturated || skip.iter().any(|&x| x);
            (var, saturated)
        };
        let flags = |saturated| ReadingFlags {
            saturated,
            incomplete: false,
        };
        let (var0, sat0) = variance(self, &i0);
        let res = self.ekf_pol[f].update_reading(None, &i0, &var0, flags(sat0));
        self.ekf_outcome(f, res)?;
        let unit = self.engine.unit_responses(g);
        let unit_m = self.engine.unit_responses(gm);
        // Every pair, every iteration: the other field's signal in a pair
        // difference is η|x₋||r| against the reading's shot noise √|r|²,
        // a signal-to-noise ratio of ≈ √(electrons at P0) η|x₋| per pair
        // (≈ 2 behind the shipped polarizers), so x₋ needs many pairs.
        let pairs: Vec<usize> = (0..unit.len()).collect();
        let noise_sd: Vec<f64> = var0.iter().map(|v| v.sqrt()).collect();
        let rule = if self.settings.mode == Mode::Fiber {
            fiber_pol_probe_amplitude
        } else {
            pol_probe_amplitude
        };
        let mut amplitude = 0.0f64;
        for k in pairs {
            let p = &self.settings.control.probes;
            let a = rule(
                self.ekf_pol[f].covariances(),
                (&unit[k], &unit_m[k]),
                &noise_sd,
                p.intensity_ratio,
                eta,
            );
            let a = p.clamp_amplitude_m(a);
            amplitude = amplitude.max(a);
            let shape = self.engine.shapes()[k].clone();
            let rp: Vec<C64> = unit[k].iter().map(|v| v * a).collect();
            let rm: Vec<C64> = unit_m[k].iter().map(|v| v * a).collect();
            let plus = self.ekf_read(src, &(&u0 + &shape * a));
            let minus = self.ekf_read(src, &(&u0 - &shape * a));
            let (vp, sp) = variance(self, &plus);
            let (vm, sm) = variance(self, &minus);
            let res = self.ekf_pol[f].update_pair_difference(
                (&rp, &rm),
                (&plus, &vp),
                (&minus, &vm),
                flags(sp || sm),
            );
            self.ekf_outcome(f, res)?;
        }
        let (xp, xm) = self.ekf_pol[f].fields();
        Ok((xp, xm, amplitude, self.ekf_pol[f].worst_condition()))
    }

    /// Run the loop; `on_iteration` sees each record as it is made. The last
    /// record is the state after the final correction.
    pub fn run(
        &mut self,
        mut on_iteration: impl FnMut(&IterationRecord),
    ) -> Result<Vec<IterationRecord>, SimError> {
        let mut records = Vec::new();
        let mut lin: Option<Linearization> = None;
        self.states = 0;
        self.states_at.clear();
        for it in 0..=self.settings.iterations {
            let mut rec = self.start_record(it);
            if it == self.settings.iterations {
                on_iteration(&rec);
                records.push(rec);
                break;
            }
            if lin.is_none() || it % self.settings.control.relinearize_every == 0 {
                lin = Some(self.engine.linearize(&self.command)?);
            }
            let Some(mut l) = lin.take() else {
                unreachable!("linearised just above")
            };
            // Behind a spectrometer, pairwise probing estimates every
            // channel at once; else, channel by channel.
            let mut worst = 1.0f64;
            let mut spectrum = if self.per_band_pairwise() {
                let (x, a, w) = self.per_band_estimate(&l)?;
                rec.probe_amplitude_m = a;
                worst = w;
                Some(x)
            } else if self.spectrometer_pairwise() {
                let (x, a, w) = self.spectrometer_estimate(&l)?;
                rec.probe_amplitude_m = a;
                worst = w;
                Some(x)
            } else if self.spectrometer_ekf() && self.engine.polarizations() == 1 {
                let (x, a, w) = self.spectrometer_ekf_estimate(&l, it)?;
                rec.probe_amplitude_m = a;
                worst = w;
                Some(x)
            } else {
                None
            };
            let take = std::mem::take::<Vec<C64>>;
            // Behind a spectrometer with both polarizations: one filter of
            // every channel's x₊ and x₋.
            let mut spectrum_pol = if self.spectrometer_ekf() && self.engine.polarizations() == 2 {
                let (xp, xm, a, w) = self.spectrometer_pol_estimate(&l)?;
                rec.probe_amplitude_m = a;
                worst = w;
                Some((xp, xm))
            } else {
                None
            };
            let mut xhat = Vec::new();
            let mut truth = Vec::new();
            // With two polarizations in the model: the x₋ of every channel,
            // stacked after every channel's x₊.
            let (mut xhat_m, mut truth_m) = (Vec::new(), Vec::new());
            let two = self.engine.polarizations() == 2;
            for (c, g) in l.blocks.iter().enumerate() {
                let u = self.command.clone();
                let (t, tm) = self.truth_fields(c, &u);
                if two {
                    // A truth without the other polarization's light still
                    // has its field; it is not read (no light): 0.
                    let tm = tm.unwrap_or_else(|| vec![C64::new(0.0, 0.0); t.len()]);
                    let (xp, xm) = match self.settings.estimator {
                        EstimatorKind::Ekf if spectrum_pol.is_some() => spectrum_pol
                            .as_mut()
                            .and_then(|(p, m)| Some((take(p.get_mut(c)?), take(m.get_mut(c)?))))
                            .unwrap_or_default(),
                        EstimatorKind::Ekf => {
                            let (xp, xm, a, w) = self.ekf_pol_estimate(c, g, &l.minus[c])?;
                            rec.probe_amplitude_m = rec.probe_amplitude_m.max(a);
                            worst = worst.max(w);
                            (xp, xm)
                        }
                        // Pairwise is refused with two polarizations (new()).
                        _ => (t.clone(), tm.clone()),
                    };
                    xhat.extend(xp);
                    xhat_m.extend(xm);
                    truth.extend(t);
                    truth_m.extend(tm);
                    continue;
                }
                let x = match self.settings.estimator {
                    EstimatorKind::Perfect => {
                        let mut est = PerfectEstimator::default();
                        est.begin(Vec::new());
                        est.update(&Measurement::TrueField(t.clone()))?;
                        est.estimate()?.field
                    }
                    EstimatorKind::Pairwise | EstimatorKind::Ekf if spectrum.is_some() => spectrum
                        .as_mut()
                        .and_then(|x| x.get_mut(c))
                        .map(std::mem::take)
                        .unwrap_or_default(),
                    EstimatorKind::Pairwise => {
                        let (x, a, w) = self.pairwise(c, g)?;
                        rec.probe_amplitude_m = rec.probe_amplitude_m.max(a);
                        worst = worst.max(w);
                        x
                    }
                    EstimatorKind::Ekf => {
                        let (x, a, w) = self.ekf_estimate(c, g, it)?;
                        rec.probe_amplitude_m = rec.probe_amplitude_m.max(a);
                        worst = worst.max(w);
                        x
                    }
                };
                xhat.extend(x);
                truth.extend(t);
            }
            rec.worst_condition = worst;
            if two {
                let eta = self.engine.eta();
                let (a, b) = ((1.0 - eta).sqrt(), eta.sqrt());
                let weigh = |p: &[C64], m: &[C64]| -> Vec<C64> {
                    p.iter()
                        .map(|v| v * a)
                        .chain(m.iter().map(|v| v * b))
                        .collect()
                };
                rec.estimate_error =
                    estimate_error(&weigh(&xhat, &xhat_m), &weigh(&truth, &truth_m));
                xhat.extend(xhat_m);
                truth.extend(truth_m);
            } else {
                rec.estimate_error = estimate_error(&xhat, &truth);
            }
            rec.estimate.clone_from(&xhat);
            rec.true_field = truth;
            // Regularisation (schedule or model search), gain, stroke clip.
            let up = self.engine.control_step(&mut l, &self.command, &xhat, it)?;
            rec.log10reg = up.log10reg;
            rec.beta = up.beta;
            rec.clipped = up.clipped;
            if self.settings.estimator == EstimatorKind::Ekf {
                // The filter follows the applied change (after the clip).
                let du: Vec<f64> = self
                    .engine
                    .controlled()
                    .iter()
                    .map(|&k| up.command[k] - self.command[k])
                    .collect();
                if self.spectrometer_ekf() {
                    // One filter over every channel's elements.
                    let g = LoopModel::stacked(&l);
                    if let Some(f) = self.ekf.first_mut() {
                        f.predict(&g, &du)?;
                    }
                    if let Some(f) = self.ekf_pol.first_mut() {
                        let gm = weighted_stack(&l.minus, &[], 0.0, g.ncols());
                        f.predict(&g, &gm, &du)?;
                    }
                } else {
                    for (f, g) in self.ekf.iter_mut().zip(&l.blocks) {
                        f.predict(g, &du)?;
                    }
                    for ((f, g), gm) in self.ekf_pol.iter_mut().zip(&l.blocks).zip(&l.minus) {
                        f.predict(g, gm, &du)?;
                    }
                }
            }
            self.command = up.command;
            lin = Some(l);
            on_iteration(&rec);
            records.push(rec);
        }
        Ok(records)
    }

    /// SMF NI of the truth's fibers displaced by `offset` [λ0/D] from their
    /// true position, for the current DM, at each evaluation wavelength.
    pub fn displaced_smf_ni(&self, offset: [f64; 2]) -> Vec<f64> {
        let surface = self.true_surface(&self.command);
        let bench = &self.truth_eval;
        (0..bench.channels().len())
            .filter_map(|c| {
                let ch = &bench.channels()[c];
                let vout = bench.vortex().forward(&bench.pupil_field(c, &surface));
                let mode = bench.displaced_mode(c, 0, offset)?;
                let b = lyot_mode(&bench.fiber_readout(c, &mode));
                Some(b.inner(&vout).norm_sqr() / ch.p0)
            })
            .collect()
    }
}
