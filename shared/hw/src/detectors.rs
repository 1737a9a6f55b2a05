//! The simulated detectors: a photodiode sampled by an ADC and a camera,
//! turning the plant's light into ADU with photon, dark and read noise,
//! quantisation, full well and bias (the config's `[plant.photodiode]` and
//! `[plant.camera]`; without them the detectors are noiseless).

use efc_optics::rng::SeededRng;
use efc_wfsc::noise::{CameraNoise, PhotodiodeNoise, poisson};

/// One photodiode sample from relative power (1 = P0).
///
/// `[plant.photodiode]` gives its numbers per *reading* of n =
/// `samples_per_reading` samples (as `efcctl simulate` uses them); a sample
/// gets 1/n of the signal, the dark, the ADC full scale and the read-noise
/// variance (read noise σ/√n), so that a reading, the sum of its n samples,
/// has the configured photon, dark and read noise: the in-process loop's
/// reading (`PhotodiodeNoise::variance`; only the quantisation differs, n
/// steps of full scale/(n 2^bits) against one of full scale/2^bits).
/// 1 ADU = one LSB of the per-sample full scale.
#[derive(Debug, Clone, PartialEq)]
pub struct PhotodiodeModel {
    /// Photoelectrons per sample at P0.
    pub electrons_at_p0: f64,
    /// Mean dark electrons per sample.
    pub dark_e: f64,
    /// Read noise per sample [e⁻ RMS].
    pub read_noise_e: f64,
    /// ADC full scale per sample [e⁻].
    pub full_scale_e: f64,
    /// ADC bits.
    pub adc_bits: u32,
    noiseless: bool,
}

impl PhotodiodeModel {
    /// The per-sample model of `noise` spread over `samples_per_reading`;
    /// `None` gives a noiseless detector with 2³⁰ ADU at P0.
    pub fn new(noise: Option<&PhotodiodeNoise>, samples_per_reading: usize) -> Self {
        let n = samples_per_reading.max(1) as f64;
        match noise {
            Some(p) => PhotodiodeModel {
                electrons_at_p0: p.electrons_at_p0 / n,
                dark_e: p.dark_e / n,
                read_noise_e: p.read_noise_e / n.sqrt(),
                full_scale_e: p.full_scale_e / n,
                adc_bits: p.adc_bits,
                noiseless: false,
            },
            None => PhotodiodeModel {
                electrons_at_p0: 2f64.powi(30),
                dark_e: 0.0,
                read_noise_e: 0.0,
                full_scale_e: f64::MAX,
                adc_bits: 64,
                noiseless: true,
            },
        }
    }

    /// Whether this is the noiseless detector (no `[plant.photodiode]`).
    pub fn is_noiseless(&self) -> bool {
        self.noiseless
    }

    /// Electrons per ADU.
    pub fn electrons_per_adu(&self) -> f64 {
        if self.noiseless {
            1.0
        } else {
            self.full_scale_e / 2f64.powi(self.adc_bits as i32)
        }
    }

    /// Relative power (1 = P0) of a mean reading in ADU: the calibration a
    /// scientist applies (dark subtracted, divided by the P0 signal).
    pub fn relative_power(&self, mean_adu: f64) -> f64 {
        (mean_adu * self.electrons_per_adu() - self.dark_e) / self.electrons_at_p0
    }

    /// Expected mean [ADU] and variance [ADU²] of a sample at relative power
    /// `p` (the noise model: photon + dark shot noise, read noise, and the
    /// quantisation LSB²/12), ignoring clipping at 0 and full scale, so valid
    /// when the mean is many σ above zero.
    pub fn expected(&self, p: f64) -> (f64, f64) {
        let g = self.electrons_per_adu();
        let mean_e = self.electrons_at_p0 * p.max(0.0) + self.dark_e;
        let var_e = if self.noiseless {
            0.0
        } else {
            mean_e + self.read_noise_e.powi(2)
        };
        (
            mean_e / g,
            var_e / (g * g) + if self.noiseless { 0.0 } else { 1.0 / 12.0 },
        )
    }

    /// A sample [ADU] at relative power `p`; `saturated` is set at full scale.
    pub fn sample(&self, rng: &mut SeededRng, p: f64, saturated: &mut bool) -> f64 {
        let mean_e = self.electrons_at_p0 * p.max(0.0) + self.dark_e;
        if self.noiseless {
            return mean_e;
        }
        let mut e = poisson(rng, mean_e) + self.read_noise_e * rng.normal();
        if e >= self.full_scale_e {
            e = self.full_scale_e;
            *saturated = true;
        }
        (e.max(0.0) / self.electrons_per_adu()).round()
    }
}

/// The simulated camera: 1 ADU per electron, bias included.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraModel {
    noise: Option<CameraNoise>,
    reference_exposure_s: f64,
}

impl CameraModel {
    /// A camera with `noise` defined for exposures of `reference_exposure_s`.
    pub fn new(noise: Option<&CameraNoise>, reference_exposure_s: f64) -> Self {
        CameraModel {
            noise: noise.cloned(),
            reference_exposure_s,
        }
    }

    /// Electrons at the non-coronagraphic peak for an exposure (noiseless:
    /// 2³⁰ per reference exposure).
    pub fn electrons_at_peak(&self, exposure_s: f64) -> f64 {
        let ref_e = self
            .noise
            .as_ref()
            .map_or(2f64.powi(30), |n| n.electrons_at_peak);
        ref_e * exposure_s / self.reference_exposure_s
    }

    /// Bias + mean dark [ADU] that a reduction subtracts.
    pub fn offset_adu(&self) -> f64 {
        self.noise.as_ref().map_or(0.0, |n| n.bias_e + n.dark_e)
    }

    /// A frame [ADU] from irradiance relative to the peak; returns the pixels
    /// and how many saturated.
    pub fn expose(
        &self,
        rng: &mut SeededRng,
        irradiance: &[f64],
        exposure_s: f64,
    ) -> (Vec<f32>, u32) {
        let e_peak = self.electrons_at_peak(exposure_s);
        let mut saturated = 0;
        let px = irradiance
            .iter()
            .map(|&i| match &self.noise {
                None => (e_peak * i.max(0.0)) as f32,
                Some(n) => {
                    let signal = poisson(rng, e_peak * i.max(0.0) + n.dark_e);
                    let mut e = signal + n.bias_e + n.read_noise_e * rng.normal();
                    if e >= n.full_well_e {
                        e = n.full_well_e;
                        saturated += 1;
                    }
                    e.max(0.0).round() as f32
                }
            })
            .collect();
        (px, saturated)
    }
}
