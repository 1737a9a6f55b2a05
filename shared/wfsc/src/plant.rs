//! The true bench of a simulation (the `[plant]` table): what differs from
//! the model — its own aberrations, DM gain errors, a shifted Lyot stop and
//! fiber, detector noise, and two limits of the lab (vortex leakage, the
//! other circular polarization). One parameter type and its rules, used by
//! the in-process loop ([`crate::sim::Simulation`]), by efc-hw's plant
//! (the truth efc-plant computes) and by the simulated detectors, so the
//! same `[plant]` and seed give the same truth everywhere. Its drift
//! (`[plant.drift]`, [`crate::drift`]) is a seeded random walk stepped by
//! the loop's maintenance phase.

use crate::drift::DriftParams;
use crate::noise::{CameraNoise, PhotodiodeNoise};
use efc_optics::params::AberrationParams;
use efc_optics::rng::SeededRng;
use efc_optics::{Aberrations, Band, Bench, BenchError, BenchParams, ParamError};
use nalgebra::DVector;
use serde::{Deserialize, Serialize};

/// The true bench (the `[plant]` table): what differs from the model.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlantParams {
    /// The truth's own aberrations (default: the model's), replacing them.
    #[serde(default)]
    pub aberrations: Option<AberrationParams>,
    /// Aberrations of the truth only, added to the truth's (the model's, or
    /// `aberrations` when given): e.g. a measured map's error, or the
    /// seeded maps the model does not know (`[plant.extra_aberrations]`,
    /// the same keys as `[optics.aberrations]`).
    #[serde(default)]
    pub extra_aberrations: Option<AberrationParams>,
    /// RMS of per-actuator gain errors (fraction; 0.05 = 5 %).
    #[serde(default)]
    pub actuator_gain_rms: f64,
    /// Lyot-stop shift of the truth relative to the model (x, y) [D].
    #[serde(default)]
    pub lyot_shift: [f64; 2],
    /// Fiber offset of the truth relative to the model (x, y) [λ0/D].
    #[serde(default)]
    pub fiber_offset_lam0_d: [f64; 2],
    /// Photodiode noise (none: noiseless).
    #[serde(default)]
    pub photodiode: Option<PhotodiodeNoise>,
    /// Camera noise (none: noiseless).
    #[serde(default)]
    pub camera: Option<CameraNoise>,
    /// Vortex leakage: intensity fraction of the beam that passes the mask
    /// unmodulated (retardance error) [fraction]; efc-plant and the
    /// in-process truth ([`crate::sim::Simulation`]) model it alike.
    #[serde(default)]
    pub vortex_leakage: f64,
    /// Fraction of the light in the other circular polarization, which sees
    /// the opposite vortex charge: 0 = one polarization only (filtered), 0.5 =
    /// unpolarized [fraction]; efc-plant and the in-process truth model it
    /// alike (the model's own is `[control] opposite_polarization`).
    #[serde(default)]
    pub opposite_polarization: f64,
    /// A drifting bench (`[plant.drift]`: a seeded random walk of Zernike
    /// modes and of the fiber's position, one step per maintenance
    /// iteration; none or zero steps: static). The in-process loop only.
    #[serde(default)]
    pub drift: Option<DriftParams>,
}

impl PlantParams {
    /// Check the values.
    pub fn validate(&self) -> Result<(), ParamError> {
        if !(self.actuator_gain_rms.is_finite() && (0.0..0.5).contains(&self.actuator_gain_rms)) {
            return Err(ParamError::new("actuator_gain_rms", "must be in [0, 0.5)"));
        }
        if !(self.opposite_polarization.is_finite()
            && (0.0..=0.5).contains(&self.opposite_polarization))
        {
            return Err(ParamError::new(
                "opposite_polarization",
                "must be a fraction in [0, 0.5] (0.5 = unpolarized)",
            ));
        }
        if !(self.vortex_leakage.is_finite() && (0.0..1.0).contains(&self.vortex_leakage)) {
            return Err(ParamError::new(
                "vortex_leakage",
                "must be an intensity fraction in [0, 1)",
            ));
        }
        for (i, v) in self.lyot_shift.iter().enumerate() {
            if !(v.is_finite() && v.abs() <= 0.1) {
                return Err(ParamError::new(
                    format!("lyot_shift[{i}]"),
                    "must be within ±0.1 D",
                ));
            }
        }
        for (i, v) in self.fiber_offset_lam0_d.iter().enumerate() {
            if !(v.is_finite() && v.abs() <= 1.0) {
                return Err(ParamError::new(
                    format!("fiber_offset_lam0_d[{i}]"),
                    "must be within ±1 λ0/D",
                ));
            }
        }
        if let Some(d) = &self.drift {
            d.validate().map_err(|e| e.prefixed("drift"))?;
        }
        // Each value under its own key (`photodiode.adc_bits`, ...).
        let field = |section: &str, key: &str, ok: bool, why: &str| {
            if ok {
                Ok(())
            } else {
                Err(ParamError::new(format!("{section}.{key}"), why))
            }
        };
        let positive = |v: f64| v.is_finite() && v > 0.0;
        let non_negative = |v: f64| v.is_finite() && v >= 0.0;
        if let Some(pd) = &self.photodiode {
            let s = "photodiode";
            field(
                s,
                "electrons_at_p0",
                positive(pd.electrons_at_p0),
                "must be > 0",
            )?;
            field(
                s,
                "read_noise_e",
                non_negative(pd.read_noise_e),
                "must be ≥ 0",
            )?;
            field(s, "dark_e", non_negative(pd.dark_e), "must be ≥ 0")?;
            field(
                s,
                "adc_bits",
                (1..=32).contains(&pd.adc_bits),
                "must be in 1..=32",
            )?;
            field(s, "full_scale_e", positive(pd.full_scale_e), "must be > 0")?;
        }
        if let Some(c) = &self.camera {
            let s = "camera";
            field(
                s,
                "electrons_at_peak",
                positive(c.electrons_at_peak),
                "must be > 0",
            )?;
            field(
                s,
                "read_noise_e",
                non_negative(c.read_noise_e),
                "must be ≥ 0",
            )?;
            field(s, "dark_e", non_negative(c.dark_e), "must be ≥ 0")?;
            field(s, "full_well_e", positive(c.full_well_e), "must be > 0")?;
            field(s, "bias_e", non_negative(c.bias_e), "must be ≥ 0")?;
        }
        Ok(())
    }

    /// The truth's bench parameters derived from the model's: its own
    /// aberrations, the Lyot stop shifted by `lyot_shift` [D], the fibers by
    /// `fiber_offset_lam0_d` [λ0/D].
    pub fn truth_params(&self, model: &BenchParams) -> BenchParams {
        let mut p = model.clone();
        if let Some(a) = &self.aberrations {
            p.aberrations = a.clone();
        }
        p.coronagraph.lyot.offset[0] += self.lyot_shift[0];
        p.coronagraph.lyot.offset[1] += self.lyot_shift[1];
        for f in &mut p.fibers {
            f.position_lam0_d[0] += self.fiber_offset_lam0_d[0];
            f.position_lam0_d[1] += self.fiber_offset_lam0_d[1];
        }
        p
    }

    /// The truth bench over `band`: [`Self::truth_params`] of `model` with
    /// the truth's aberrations plus `extra_aberrations` (an error names its
    /// key relative to `[plant]` for the extra maps, to `[optics]` else).
    pub fn truth_bench(&self, model: &BenchParams, band: &Band) -> Result<Bench, BenchError> {
        let p = self.truth_params(model);
        p.validate()?;
        let mut ab = Aberrations::generate(&p)?;
        if let Some(extra) = &self.extra_aberrations {
            let n = p.pupil_samples;
            let key = |e: ParamError| BenchError::Param(e.prefixed("extra_aberrations"));
            extra.validate(n).map_err(key)?;
            ab = ab.plus(&Aberrations::of(extra, n, p.lambda0_nm).map_err(key)?);
        }
        Bench::with_aberrations(&p, band, &ab)
    }

    /// The truth's DM gain per actuator (1 = the model's), `n_actuators`
    /// draws of 1 + `actuator_gain_rms`·N(0, 1) from `rng`: efc-plant and
    /// the in-process loop draw them with this, so the same seed gives the
    /// same truth.
    pub fn actuator_gains(&self, n_actuators: usize, rng: &mut SeededRng) -> DVector<f64> {
        DVector::from_fn(n_actuators, |_, _| {
            1.0 + self.actuator_gain_rms * rng.normal()
        })
    }
}
