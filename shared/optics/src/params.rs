//! Parameter structs of the bench model, as they appear under `[optics]` in
//! the configuration file, and their validation (every failure names the key,
//! relative to `[optics]`, and the reason).

use crate::aberrations::PsdMapParams;
use crate::dm::DmParams;
use crate::fiber::FiberParams;
use crate::measured::{AmplitudeMapFile, PhaseMapFile};
use crate::stops::LyotParams;
use crate::vortex::VortexParams;
use serde::{Deserialize, Serialize};

/// A parameter that failed validation: its key path and why.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[error("{key}: {reason}")]
pub struct ParamError {
    /// Dotted key, e.g. `dm.coupling`.
    pub key: String,
    /// What is wrong with the value.
    pub reason: String,
}

impl ParamError {
    /// A new error for `key`.
    pub fn new(key: impl Into<String>, reason: impl Into<String>) -> Self {
        ParamError {
            key: key.into(),
            reason: reason.into(),
        }
    }

    /// The same error with `prefix.` put before its key.
    pub fn prefixed(self, prefix: &str) -> Self {
        ParamError {
            key: format!("{prefix}.{}", self.key),
            ..self
        }
    }
}

/// The coronagraph: vortex mask and Lyot stop.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CoronagraphParams {
    /// Focal-plane vortex mask.
    pub vortex: VortexParams,
    /// Lyot stop.
    pub lyot: LyotParams,
}

/// The science camera behind the coronagraph.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraParams {
    /// Pixels per λ0/D (HCST-T: 3.2).
    pub pixels_per_lam0_d: f64,
    /// Pixels along each side; the optical axis is at pixel (n/2, n/2).
    pub n_pixels: usize,
}

/// One optic's surface error map (power-law PSD).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SurfaceMapParams {
    /// Surface RMS over the pupil [nm]; a reflection doubles it in wavefront.
    pub rms_nm: f64,
    /// PSD power-law index.
    pub index: f64,
    /// Random seed.
    pub seed: u64,
    /// PSD knee [cycles/D]: PSD ∝ 1/(1 + (f/knee)^index); none = pure power law.
    #[serde(default)]
    pub knee_cycles_per_d: Option<f64>,
}

/// A fractional amplitude error map (power-law PSD).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AmplitudeMapParams {
    /// RMS of the fractional amplitude over the pupil (0.01 = 1 %).
    pub rms_fraction: f64,
    /// PSD power-law index.
    pub index: f64,
    /// Random seed.
    pub seed: u64,
    /// PSD knee [cycles/D]: PSD ∝ 1/(1 + (f/knee)^index); none = pure power law.
    #[serde(default)]
    pub knee_cycles_per_d: Option<f64>,
}

impl SurfaceMapParams {
    /// As a generic map request with RMS in metres of surface.
    pub fn psd(&self) -> PsdMapParams {
        PsdMapParams {
            rms: self.rms_nm * 1e-9,
            index: self.index,
            seed: self.seed,
            knee_cycles_per_d: self.knee_cycles_per_d,
        }
    }
}

impl AmplitudeMapParams {
    /// As a generic map request with RMS as a fraction.
    pub fn psd(&self) -> PsdMapParams {
        PsdMapParams {
            rms: self.rms_fraction,
            index: self.index,
            seed: self.seed,
            knee_cycles_per_d: self.knee_cycles_per_d,
        }
    }
}

/// Static aberrations of the bench, referred to the pupil.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AberrationParams {
    /// Reflective optics' surface errors, summed (phase 4π s/λ).
    #[serde(default)]
    pub surfaces: Vec<SurfaceMapParams>,
    /// Amplitude error, E = A (1 + a) e^{iφ}.
    #[serde(default)]
    pub amplitude: Option<AmplitudeMapParams>,
    /// A measured phase map (FITS), added to the surfaces' phase.
    #[serde(default)]
    pub phase_map: Option<PhaseMapFile>,
    /// A measured fractional amplitude map a (FITS), added to `amplitude`'s.
    #[serde(default)]
    pub amplitude_map: Option<AmplitudeMapFile>,
}

impl AberrationParams {
    /// Check every value (keys relative to the aberrations' table) for a
    /// pupil grid of `pupil_samples` samples across.
    pub fn validate(&self, pupil_samples: usize) -> Result<(), ParamError> {
        for (i, s) in self.surfaces.iter().enumerate() {
            let key = format!("surfaces[{i}]");
            finite_in(
                &format!("{key}.rms_nm"),
                s.rms_nm,
                0.0,
                1e4,
                "in [0, 10000] nm",
            )?;
            finite_in(&format!("{key}.index"), s.index, 0.0, 6.0, "in [0, 6]")?;
            if let Some(k) = s.knee_cycles_per_d {
                finite_in(
                    &format!("{key}.knee_cycles_per_d"),
                    k,
                    0.01,
                    1e3,
                    "in [0.01, 1000] cycles/D",
                )?;
            }
        }
        if let Some(a) = &self.amplitude {
            finite_in(
                "amplitude.rms_fraction",
                a.rms_fraction,
                0.0,
                0.5,
                "in [0, 0.5]",
            )?;
            finite_in("amplitude.index", a.index, 0.0, 6.0, "in [0, 6]")?;
            if let Some(k) = a.knee_cycles_per_d {
                finite_in(
                    "amplitude.knee_cycles_per_d",
                    k,
                    0.01,
                    1e3,
                    "in [0.01, 1000] cycles/D",
                )?;
            }
        }
        if let Some(m) = &self.phase_map {
            m.validate("phase_map", pupil_samples)?;
        }
        if let Some(m) = &self.amplitude_map {
            m.validate("amplitude_map", pupil_samples)?;
        }
        Ok(())
    }
}

/// Regions used by the normalized intensities.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MetricParams {
    /// Radius of the pixel aperture and of the mean-NI disc at the fiber
    /// [λ0/D]; the paper's aperture has the SMF's size (1.4 λ0/D across).
    pub aperture_radius_lam0_d: f64,
}

/// A spectral band: wavelengths and weights (normalised to sum to 1 when used).
/// Either `wavelengths_nm` (+ optional `weights`) or `center_nm` +
/// `fractional_bandwidth` + `samples` (uniform weights, evenly spaced across
/// the band, including its edges for samples > 1).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BandParams {
    /// Explicit wavelengths [nm].
    pub wavelengths_nm: Option<Vec<f64>>,
    /// Weights of the explicit wavelengths (default uniform).
    pub weights: Option<Vec<f64>>,
    /// Band centre [nm].
    pub center_nm: Option<f64>,
    /// Δλ/λ of the band.
    pub fractional_bandwidth: Option<f64>,
    /// Number of wavelengths sampled across the band.
    pub samples: Option<usize>,
}

/// A resolved band: wavelengths [m] and weights summing to 1.
#[derive(Clone, Debug, PartialEq)]
pub struct Band {
    /// Wavelengths [m].
    pub wavelengths_m: Vec<f64>,
    /// Weights, Σ = 1.
    pub weights: Vec<f64>,
}

impl Band {
    /// A single wavelength [nm].
    pub fn mono(nm: f64) -> Self {
        Band {
            wavelengths_m: vec![nm * 1e-9],
            weights: vec![1.0],
        }
    }
}

impl BandParams {
    /// Check and resolve into wavelengths and weights.
    pub fn resolve(&self) -> Result<Band, ParamError> {
        let positive = |key: &str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(v)
            } else {
                Err(ParamError::new(
                    key,
                    format!("must be a finite positive number, got {v}"),
                ))
            }
        };
        match (&self.wavelengths_nm, self.center_nm) {
            (Some(_), Some(_)) => Err(ParamError::new(
                "center_nm",
                "give either wavelengths_nm or center_nm/fractional_bandwidth/samples, not both",
            )),
            (Some(wl), None) => {
                if wl.is_empty() {
                    return Err(ParamError::new("wavelengths_nm", "must not be empty"));
                }
                for (i, &v) in wl.iter().enumerate() {
                    positive(&format!("wavelengths_nm[{i}]"), v)?;
                }
                let weights = match &self.weights {
                    None => vec![1.0; wl.len()],
                    Some(w) if w.len() != wl.len() => {
                        return Err(ParamError::new(
                            "weights",
                            format!("has {} entries for {} wavelengths", w.len(), wl.len()),
                        ));
                    }
                    Some(w) => {
                        for (i, &v) in w.iter().enumerate() {
                            positive(&format!("weights[{i}]"), v)?;
                        }
                        w.clone()
                    }
                };
                let sum: f64 = weights.iter().sum();
                Ok(Band {
                    wavelengths_m: wl.iter().map(|v| v * 1e-9).collect(),
                    weights: weights.iter().map(|w| w / sum).collect(),
                })
            }
            (None, Some(c)) => {
                positive("center_nm", c)?;
                if self.weights.is_some() {
                    return Err(ParamError::new(
                        "weights",
                        "only allowed with wavelengths_nm",
                    ));
                }
                let f = self.fractional_bandwidth.ok_or_else(|| {
                    ParamError::new("fractional_bandwidth", "missing (needed with center_nm)")
                })?;
                if !(f.is_finite() && (0.0..1.0).contains(&f)) {
                    return Err(ParamError::new(
                        "fractional_bandwidth",
                        format!("must be in [0, 1), got {f}"),
                    ));
                }
                let n = self
                    .samples
                    .ok_or_else(|| ParamError::new("samples", "missing (needed with center_nm)"))?;
                if n == 0 || n > 64 {
                    return Err(ParamError::new(
                        "samples",
                        format!("must be 1..=64, got {n}"),
                    ));
                }
                let wl: Vec<f64> = (0..n)
                    .map(|i| {
                        let t = if n == 1 {
                            0.0
                        } else {
                            i as f64 / (n - 1) as f64 - 0.5
                        };
                        c * (1.0 + f * t) * 1e-9
                    })
                    .collect();
                Ok(Band {
                    wavelengths_m: wl,
                    weights: vec![1.0 / n as f64; n],
                })
            }
            (None, None) => Err(ParamError::new(
                "wavelengths_nm",
                "missing: give wavelengths_nm or center_nm",
            )),
        }
    }
}

/// Everything that defines the bench model (the `[optics]` table).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BenchParams {
    /// Reference wavelength λ0 [nm]: focal-plane coordinates are in λ0/D and
    /// phase maps are in radians at λ0.
    pub lambda0_nm: f64,
    /// Pupil samples across D (the pupil, DM and Lyot plane grid).
    pub pupil_samples: usize,
    /// Deformable mirror in the pupil.
    pub dm: DmParams,
    /// Vortex and Lyot stop.
    pub coronagraph: CoronagraphParams,
    /// Single-mode fibers in the focal plane (at least one).
    pub fibers: Vec<FiberParams>,
    /// Camera in the same focal plane.
    pub camera: CameraParams,
    /// Static aberrations.
    #[serde(default)]
    pub aberrations: AberrationParams,
    /// Normalized-intensity regions.
    pub metrics: MetricParams,
}

impl BenchParams {
    /// Check that every fiber's mode is guided at every wavelength of
    /// `band` (a step-index mode below its cutoff V at some λ is an error
    /// naming the fiber's `mode` key, the wavelength and the cutoff).
    pub fn check_guided(&self, band: &Band) -> Result<(), ParamError> {
        for (i, f) in self.fibers.iter().enumerate() {
            if let Some(s) = f.step_index() {
                for &wl in &band.wavelengths_m {
                    s.check_guided(wl).map_err(|e| ParamError {
                        key: format!("fibers[{i}].{}", e.key),
                        reason: e.reason,
                    })?;
                }
            }
        }
        Ok(())
    }
}

fn finite_in(key: &str, v: f64, lo: f64, hi: f64, what: &str) -> Result<(), ParamError> {
    if v.is_finite() && v >= lo && v <= hi {
        Ok(())
    } else {
        Err(ParamError::new(key, format!("must be {what}, got {v}")))
    }
}

impl BenchParams {
    /// Check every value and the cross-field rules.
    pub fn validate(&self) -> Result<(), ParamError> {
        finite_in(
            "lambda0_nm",
            self.lambda0_nm,
            100.0,
            20_000.0,
            "a wavelength in [100, 20000] nm",
        )?;
        if !(16..=2048).contains(&self.pupil_samples) || !self.pupil_samples.is_multiple_of(2) {
            return Err(ParamError::new(
                "pupil_samples",
                format!("must be even and in 16..=2048, got {}", self.pupil_samples),
            ));
        }
        let dm = &self.dm;
        if !(1..=128).contains(&dm.n_act) {
            return Err(ParamError::new(
                "dm.n_act",
                format!("must be in 1..=128, got {}", dm.n_act),
            ));
        }
        finite_in(
            "dm.act_across_pupil",
            dm.act_across_pupil,
            1.0,
            256.0,
            "in [1, 256]",
        )?;
        if dm.act_across_pupil > dm.n_act as f64 + 1e-9 {
            return Err(ParamError::new(
                "dm.act_across_pupil",
                format!(
                    "{} actuators across the pupil do not fit on a {}×{} DM (the pupil would be bigger than the DM)",
                    dm.act_across_pupil, dm.n_act, dm.n_act
                ),
            ));
        }
        if !(dm.coupling.is_finite() && dm.coupling > 0.0 && dm.coupling < 1.0) {
            return Err(ParamError::new(
                "dm.coupling",
                format!("must be in (0, 1), got {}", dm.coupling),
            ));
        }
        finite_in(
            "dm.illumination_threshold",
            dm.illumination_threshold,
            0.0,
            1.0,
            "in [0, 1]",
        )?;
        if self.pupil_samples as f64 / dm.act_across_pupil < 3.0 {
            return Err(ParamError::new(
                "pupil_samples",
                format!(
                    "{} samples across D give fewer than 3 per actuator pitch",
                    self.pupil_samples
                ),
            ));
        }
        let v = &self.coronagraph.vortex;
        if v.charge.abs() > 64 {
            return Err(ParamError::new(
                "coronagraph.vortex.charge",
                format!("|charge| must be ≤ 64, got {}", v.charge),
            ));
        }
        if !(2..=16).contains(&v.fft_pad) {
            return Err(ParamError::new(
                "coronagraph.vortex.fft_pad",
                format!("must be in 2..=16, got {}", v.fft_pad),
            ));
        }
        if v.levels > 8 {
            return Err(ParamError::new(
                "coronagraph.vortex.levels",
                format!("must be ≤ 8, got {}", v.levels),
            ));
        }
        if !(16..=1024).contains(&v.window_samples) || !v.window_samples.is_multiple_of(2) {
            return Err(ParamError::new(
                "coronagraph.vortex.window_samples",
                format!("must be even and in 16..=1024, got {}", v.window_samples),
            ));
        }
        finite_in(
            "coronagraph.vortex.level_scaling",
            v.level_scaling,
            2.0,
            16.0,
            "in [2, 16]",
        )?;
        let l = &self.coronagraph.lyot;
        finite_in(
            "coronagraph.lyot.diameter",
            l.diameter,
            0.05,
            1.0,
            "a fraction of D in [0.05, 1]",
        )?;
        for (i, &o) in l.offset.iter().enumerate() {
            finite_in(
                &format!("coronagraph.lyot.offset[{i}]"),
                o,
                -0.5,
                0.5,
                "in [-0.5, 0.5] D",
            )?;
        }
        if l.offset[0].hypot(l.offset[1]) + l.diameter / 2.0 > 0.5 + 1e-9 {
            return Err(ParamError::new(
                "coronagraph.lyot.offset",
                "the shifted stop must stay inside the pupil grid (|offset| + diameter/2 ≤ 0.5 D)",
            ));
        }
        if self.fibers.is_empty() {
            return Err(ParamError::new("fibers", "at least one fiber is needed"));
        }
        for (i, f) in self.fibers.iter().enumerate() {
            let key = format!("fibers[{i}]");
            for (j, &p) in f.position_lam0_d.iter().enumerate() {
                finite_in(
                    &format!("{key}.position_lam0_d[{j}]"),
                    p,
                    -1e3,
                    1e3,
                    "finite, |x| ≤ 1000 λ0/D",
                )?;
            }
            match (f.mode_fwhm_lam0_d, &f.mode) {
                (Some(_), Some(_)) => {
                    return Err(ParamError::new(
                        format!("{key}.mode"),
                        "give either mode_fwhm_lam0_d (a Gaussian mode) or a mode table, not both",
                    ));
                }
                (None, None) => {
                    return Err(ParamError::new(
                        format!("{key}.mode_fwhm_lam0_d"),
                        "missing field `mode_fwhm_lam0_d` (the Gaussian mode's FWHM [λ0/D]; or give a `mode` table)",
                    ));
                }
                (Some(fwhm), None) => finite_in(
                    &format!("{key}.mode_fwhm_lam0_d"),
                    fwhm,
                    0.05,
                    50.0,
                    "in [0.05, 50] λ0/D",
                )?,
                (None, Some(_)) => {
                    if let Some(s) = f.step_index() {
                        s.validate()
                            .map_err(|e| e.prefixed(&format!("{key}.mode")))?;
                    }
                }
            }
        }
        self.check_guided(&Band::mono(self.lambda0_nm))?;
        let c = &self.camera;
        finite_in(
            "camera.pixels_per_lam0_d",
            c.pixels_per_lam0_d,
            0.5,
            100.0,
            "in [0.5, 100]",
        )?;
        if !(8..=4096).contains(&c.n_pixels) {
            return Err(ParamError::new(
                "camera.n_pixels",
                format!("must be in 8..=4096, got {}", c.n_pixels),
            ));
        }
        self.aberrations
            .validate(self.pupil_samples)
            .map_err(|e| e.prefixed("aberrations"))?;
        finite_in(
            "metrics.aperture_radius_lam0_d",
            self.metrics.aperture_radius_lam0_d,
            0.05,
            20.0,
            "in [0.05, 20] λ0/D",
        )?;
        Ok(())
    }
}
