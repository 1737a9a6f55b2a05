//! The sequencer's model over the supervisor's model kits: pairwise
//! probing's plan (the probes of the Jacobian at the iteration's command,
//! scaled to the unprobed intensity; in pixel mode, each pair's exposure
//! from its predicted brightest pixel), linearised ahead of the iteration;
//! or, with `[estimator] kind = "ekf"`, the DM steps of the plan the
//! estimator chose (the model's unit probe shapes × sign × amplitude).
//! Behind a detector of several channels (a spectrometer's wavelengths,
//! several fibers) the plan is the stacked Jacobian's, scaled to every
//! channel's unprobed intensity from the reading's spectrum, exactly as
//! the estimator scales it; with `[control.probes] per_band`, each band's
//! probes at its own amplitude, read in that band alone.

use crate::Mode;
use efc_bus::schema::{FrameHeader, PhotodiodeReading};
use efc_kit::ahead::Ahead;
use efc_kit::darkhole::probed_peak_ni;
use efc_kit::{DarkHoleFrame, Kits};
use efc_sequencer::ProbeId;
use efc_sequencer::model::{Chosen, Model, Plan, Step};
use efc_wfsc::engine::{Linearization, ProbePlan};
use efc_wfsc::metrics::dm_stats;
use nalgebra::DVector;

/// The kits, the run's mode, its look-ahead linearisation, and whether
/// the estimator chooses the plans.
pub struct KitModel {
    kits: Kits,
    mode: Mode,
    lin: Ahead<Linearization>,
    estimator_plans: bool,
    spectra: Spectra,
}

/// The spectra (`photodiode/spectrum`) the bus adapter took in, by
/// request, for the model's probe plans; shared by the two (the
/// sequencer owns the model).
#[derive(Clone, Default)]
pub struct Spectra(std::rc::Rc<std::cell::RefCell<std::collections::BTreeMap<u64, Spectrum>>>);

/// One spectrum: its header and payload.
type Spectrum = (efc_bus::schema::SpectrumHeader, Vec<f64>);

/// Spectra kept, at most (the oldest go first).
const SPECTRA_KEPT: usize = 64;

impl Spectra {
    /// Keeps spectrum `h`, `payload` for its request.
    pub fn put(&self, h: efc_bus::schema::SpectrumHeader, payload: Vec<f64>) {
        let mut m = self.0.borrow_mut();
        m.insert(h.req_seq, (h, payload));
        while m.len() > SPECTRA_KEPT {
            m.pop_first();
        }
    }

    /// The spectrum of request `req_seq`, taken out.
    fn take(&self, req_seq: u64) -> Option<Spectrum> {
        self.0.borrow_mut().remove(&req_seq)
    }
}

impl KitModel {
    /// Over `kits` (the fiber kit built; the pixel one on first use);
    /// `estimator_plans`: the estimator chooses each iteration's probes
    /// (the EKF); `spectra`: where the bus adapter leaves the readings'
    /// spectra.
    pub fn new(kits: Kits, estimator_plans: bool, spectra: Spectra) -> Self {
        KitModel {
            kits,
            mode: Mode::Fiber,
            lin: Ahead::new(),
            estimator_plans,
            spectra,
        }
    }
}

/// A per-band plan (`[control.probes] per_band`) at `l` from the unprobed
/// spectrum `i0` [model power units]: band by band, the last first, each
/// band's probes at its own amplitude and read in that band alone
/// ([`efc_wfsc::engine::LoopModel::per_band_plans`], as in process).
fn per_band_plan(engine: &efc_wfsc::engine::LoopModel, l: &Linearization, i0: &[f64]) -> Plan {
    Plan {
        steps: (engine.per_band_plans(l, i0).iter())
            .flat_map(|(c, _, plan)| steps_of(plan, Some(*c), &[]))
            .collect(),
        next_exposure_s: None,
    }
}

/// The DM steps of `plan`, pair by pair, + then −, read in `band` (None:
/// every channel); pair k's camera exposure `exposures[k]` [s] (0 when
/// not given).
fn steps_of(plan: &ProbePlan, band: Option<usize>, exposures: &[f64]) -> Vec<Step> {
    (0..plan.shapes.len())
        .flat_map(|k| [(k, 1i32), (k, -1)])
        .map(|(k, sign)| Step {
            probe: ProbeId { k, sign, band },
            heights: plan.probe(k, f64::from(sign)).as_slice().to_vec(),
            exposure_s: exposures.get(k).copied().unwrap_or(0.0),
        })
        .collect()
}

impl Model for KitModel {
    type Frame = DarkHoleFrame;

    fn ready(&mut self, mode: Mode) -> Result<bool, String> {
        self.kits.prepare(mode).map_err(|e| format!("{e:#}"))
    }

    fn n_actuators(&self) -> usize {
        self.kits.fiber().n_actuators()
    }

    fn smf_ni(&self, mean_adu: f64) -> f64 {
        self.kits.fiber().ni(mean_adu)
    }

    fn reduce(&self, h: &FrameHeader, px: &[f32]) -> Result<DarkHoleFrame, String> {
        let dark_hole = &self.kits.fiber().dark_hole;
        dark_hole.reduce(h, px).map_err(|e| e.to_string())
    }

    fn dm_stats(&self, heights: &[f64]) -> (f64, f64) {
        let bench = self.kits.fiber().engine.bench();
        let surface = bench.dm().surface(&DVector::from_column_slice(heights));
        let s = dm_stats(&surface, bench.pupil());
        (s.rms_m, s.pv_m)
    }

    fn exposure_s(&self) -> f64 {
        self.kits.fiber().dark_hole.exposure_s()
    }

    fn min_exposure_s(&self) -> f64 {
        self.kits.fiber().dark_hole.min_exposure_s()
    }

    fn begin_run(&mut self, mode: Mode) {
        self.mode = mode;
        self.lin = Ahead::new();
    }

    fn plan(
        &mut self,
        it: u64,
        command: &[f64],
        reading: &PhotodiodeReading,
        frame: Option<&DarkHoleFrame>,
    ) -> Result<Plan, String> {
        let kit = self.kits.require(self.mode).map_err(|e| e.to_string())?;
        let command = DVector::from_column_slice(command);
        let l = self
            .lin
            .for_iteration(
                it,
                |i, h| kit.relinearize(i, h),
                || kit.engine.linearize(&command),
            )
            .map_err(|e| e.to_string())?;
        let (plan, exposures, next_exposure_s) = match (frame, self.mode) {
            (Some(f), Mode::Pixel) => {
                let i0 = kit.frame_power(f).map_err(|e| e.to_string())?;
                let plan = kit.engine.probe_plan(&l.blocks[0], &i0);
                let peaks = probed_peak_ni(&i0, &plan, kit.engine.norm(0));
                let t = peaks
                    .iter()
                    .map(|&p| kit.dark_hole.exposure_for(p))
                    .collect();
                // The next unprobed frame: room for the correction to
                // double the brightest pixel (a retake covers worse).
                let next = kit.dark_hole.exposure_for(2.0 * f.max_ni());
                (plan, t, Some(next))
            }
            _ if kit.channels.is_single() => {
                let i0 = [kit.model_power(reading.mean)];
                (kit.engine.probe_plan(&l.blocks[0], &i0), Vec::new(), None)
            }
            _ => {
                // Every channel of the reading at once: the stacked
                // Jacobian, one amplitude from all their intensities.
                let (h, payload) = self.spectra.take(reading.req_seq).ok_or_else(|| {
                    format!("no spectrum of reading {} to plan from", reading.req_seq)
                })?;
                let i0 = kit
                    .spectrum_power(&h, &payload)
                    .map_err(|e| e.to_string())?;
                if kit.engine.control().probes.per_band {
                    return Ok(per_band_plan(&kit.engine, l, &i0));
                }
                let g = efc_wfsc::engine::LoopModel::stacked(l);
                (kit.engine.probe_plan(&g, &i0), Vec::new(), None)
            }
        };
        Ok(Plan {
            steps: steps_of(&plan, None, &exposures),
            next_exposure_s,
        })
    }

    fn estimator_plans(&self) -> bool {
        self.estimator_plans
    }

    /// The configuration's rules (`ControlParams::with_settings`, the
    /// fiber model's `[control]` with `s`): the error names the key.
    fn check_settings(&self, s: &efc_wfsc::settings::LoopSettings) -> Result<(), String> {
        let kit = self.kits.fiber();
        let n = kit.engine.bench().dm().n_actuators();
        (kit.engine.control().with_settings(s, n))
            .map(|_| ())
            .map_err(|e| e.to_string())
    }

    /// The probe bounds of the plans from now on, in both modes' models.
    fn apply_settings(&mut self, s: &efc_wfsc::settings::LoopSettings) {
        if let Err(e) = self.kits.apply_settings(s) {
            tracing::error!("settings not applied: {e}");
        }
    }

    fn plan_of(&mut self, _: u64, _: &[f64], chosen: &[Chosen]) -> Result<Plan, String> {
        let kit = self.kits.require(self.mode).map_err(|e| e.to_string())?;
        let shapes = kit.engine.shapes();
        let steps = chosen
            .iter()
            .map(|c| {
                let shape = shapes
                    .get(c.probe.k)
                    .ok_or_else(|| format!("probe pair {} of {}", c.probe.k, shapes.len()))?;
                // As in process: the unit shape × (amplitude × sign).
                let heights = shape * (c.amplitude_m * f64::from(c.probe.sign));
                Ok(Step {
                    probe: c.probe,
                    heights: heights.as_slice().to_vec(),
                    exposure_s: 0.0,
                })
            })
            .collect::<Result<_, String>>()?;
        Ok(Plan {
            steps,
            next_exposure_s: None,
        })
    }

    fn look_ahead(&mut self, next: u64, command: &[f64]) -> Result<(), String> {
        if self.estimator_plans {
            return Ok(()); // the estimator plans: no Jacobian needed here
        }
        let kit = self.kits.require(self.mode).map_err(|e| e.to_string())?;
        let command = DVector::from_column_slice(command);
        self.lin
            .prepare(
                next,
                |i, h| kit.relinearize(i, h),
                || kit.engine.linearize(&command),
            )
            .map_err(|e| e.to_string())
    }
}
