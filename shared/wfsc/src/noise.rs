//! Detector noise of the simulated bench: photon (Poisson), dark and read
//! noise, ADC quantisation and full-well saturation.

use efc_optics::rng::SeededRng;
use serde::{Deserialize, Serialize};

/// Noise of the photodiode behind the fiber (`[plant.photodiode]`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PhotodiodeNoise {
    /// Photoelectrons per reading for SMF NI = 1 (the fiber on the PSF core).
    pub electrons_at_p0: f64,
    /// Read noise per reading [e⁻ RMS].
    pub read_noise_e: f64,
    /// Mean dark signal per reading [e⁻] (subtracted, its shot noise stays).
    pub dark_e: f64,
    /// ADC resolution [bits] over the full scale.
    pub adc_bits: u32,
    /// ADC full scale [e⁻]; readings above it saturate.
    pub full_scale_e: f64,
}

/// Noise of the science camera (`[plant.camera]`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraNoise {
    /// Photoelectrons in the pixel at the non-coronagraphic peak per exposure.
    pub electrons_at_peak: f64,
    /// Read noise [e⁻ RMS per pixel].
    pub read_noise_e: f64,
    /// Mean dark signal per pixel and exposure [e⁻].
    pub dark_e: f64,
    /// Full well [e⁻]; pixels above it saturate.
    pub full_well_e: f64,
    /// Bias [e⁻] added by the electronics (and subtracted by the reduction).
    pub bias_e: f64,
}

/// A Poisson deviate of mean `lambda` (Knuth's product method below 30,
/// a continuity-corrected normal approximation above).
pub fn poisson(rng: &mut SeededRng, lambda: f64) -> f64 {
    if lambda <= 0.0 {
        return 0.0;
    }
    if lambda < 30.0 {
        let l = (-lambda).exp();
        let mut k = 0.0;
        let mut p = 1.0;
        loop {
            p *= rng.uniform();
            if p <= l {
                return k;
            }
            k += 1.0;
        }
    }
    (lambda + lambda.sqrt() * rng.normal() + 0.5)
        .floor()
        .max(0.0)
}

impl PhotodiodeNoise {
    /// The detector of one spectral channel of a spectrometer behind the
    /// same fiber, which receives `fraction` (0 < fraction ≤ 1) of the
    /// band's photons (the channel's band weight × its throughput): its
    /// photoelectrons at P0 are `fraction` × this detector's; its read
    /// noise, dark signal, ADC and full scale are its own, the same.
    pub fn channel(&self, fraction: f64) -> PhotodiodeNoise {
        PhotodiodeNoise {
            electrons_at_p0: self.electrons_at_p0 * fraction,
            ..self.clone()
        }
    }

    /// A noisy reading of normalized intensity `ni`, returned in NI units.
    pub fn read(&self, rng: &mut SeededRng, ni: f64) -> f64 {
        let signal = poisson(rng, self.electrons_at_p0 * ni.max(0.0) + self.dark_e);
        let mut e = signal + self.read_noise_e * rng.normal();
        e = e.clamp(0.0, self.full_scale_e);
        let lsb = self.full_scale_e / 2f64.powi(self.adc_bits as i32);
        e = (e / lsb).round() * lsb;
        (e - self.dark_e) / self.electrons_at_p0
    }

    /// The variance [NI²] of a reading of normalized intensity `ni` as
    /// [`Self::read`] makes it: photon and dark shot noise, read noise and
    /// the ADC's quantisation (a step² / 12), over electrons_at_p0². What a
    /// photodiode publishes with a reading, computed from the reading itself
    /// (a negative reading counts as 0 photons).
    pub fn variance(&self, ni: f64) -> f64 {
        let lsb = self.full_scale_e / 2f64.powi(self.adc_bits as i32);
        let e2 = self.electrons_at_p0 * ni.max(0.0)
            + self.dark_e
            + self.read_noise_e.powi(2)
            + lsb * lsb / 12.0;
        e2 / self.electrons_at_p0.powi(2)
    }

    /// Whether a reading [NI] sits at the ADC's full scale (saturated).
    pub fn saturated(&self, ni: f64) -> bool {
        ni >= (self.full_scale_e - self.dark_e) / self.electrons_at_p0 * (1.0 - 1e-12)
    }
}

impl CameraNoise {
    /// A noisy pixel value of normalized intensity `ni` (NI units, bias and
    /// mean dark removed); `saturated` is set when the pixel hit the full well.
    pub fn read(&self, rng: &mut SeededRng, ni: f64, saturated: &mut bool) -> f64 {
        let signal = poisson(rng, self.electrons_at_peak * ni.max(0.0) + self.dark_e);
        let mut e = signal + self.bias_e + self.read_noise_e * rng.normal();
        if e >= self.full_well_e {
            e = self.full_well_e;
            *saturated = true;
        }
        (e - self.bias_e - self.dark_e) / self.electrons_at_peak
    }

    /// The variance [NI²] of a pixel value of normalized intensity `ni` as
    /// [`Self::read`] makes it: photon and dark shot noise and read noise,
    /// over electrons_at_peak² (a negative value counts as 0 photons).
    pub fn variance(&self, ni: f64) -> f64 {
        (self.electrons_at_peak * ni.max(0.0) + self.dark_e + self.read_noise_e.powi(2))
            / self.electrons_at_peak.powi(2)
    }

    /// Whether a pixel value [NI] sits at the full well (saturated).
    pub fn saturated(&self, ni: f64) -> bool {
        ni >= (self.full_well_e - self.bias_e - self.dark_e) / self.electrons_at_peak
            * (1.0 - 1e-12)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn poisson_mean_and_variance() {
        let mut rng = SeededRng::new(3);
        for lambda in [0.7, 12.0, 400.0] {
            let n = 100_000;
            let xs: Vec<f64> = (0..n).map(|_| poisson(&mut rng, lambda)).collect();
            let mean = xs.iter().sum::<f64>() / n as f64;
            let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64;
            // 5-sigma bounds on the sample mean and a 3 % band on the variance.
            assert!(
                (mean - lambda).abs() < 5.0 * (lambda / n as f64).sqrt(),
                "λ={lambda}: mean {mean}"
            );
            assert!((var / lambda - 1.0).abs() < 0.03, "λ={lambda}: var {var}");
        }
    }

    #[test]
    fn photodiode_reading_is_unbiased_and_saturates() {
        let pd = PhotodiodeNoise {
            electrons_at_p0: 1e9,
            read_noise_e: 5.0,
            dark_e: 10.0,
            adc_bits: 16,
            full_scale_e: 1e6,
        };
        let mut rng = SeededRng::new(1);
        let n = 20_000;
        let ni = 1e-4; // 1e5 e⁻
        let mean = (0..n).map(|_| pd.read(&mut rng, ni)).sum::<f64>() / n as f64;
        // σ of one reading: photon, read and dark noise and the ADC's
        // quantisation (1e6 e⁻ / 2¹⁶ per step); the mean of n is within
        // 5 σ/√n of the truth (σ/√n/signal ≈ 2.3e-5 here).
        let step: f64 = 1e6 / 65536.0;
        let sigma_e = (1e5 + 25.0 + 10.0 + step * step / 12.0).sqrt();
        let bound = 5.0 * sigma_e / (n as f64).sqrt() / 1e5;
        let err = (mean / ni - 1.0).abs();
        eprintln!("relative error of the mean {err:.2e}, bound {bound:.2e}");
        assert!(
            err < bound,
            "mean {mean:e}: relative error {err:e} > {bound:e}"
        );
        // Above full scale the reading clips at the full scale.
        let sat = pd.read(&mut rng, 1e-2);
        assert!((sat - (1e6 - 10.0) / 1e9).abs() < 1e-12);
        assert!(pd.saturated(sat) && !pd.saturated(ni));
    }

    /// The published variance of a reading against the sample variance of
    /// 40 000 readings, from read-noise- and quantisation-dominated to
    /// photon-dominated signals: within 5 % (photodiode: measured 2.9 %,
    /// 0.6 %, 0.4 %: the sample variance's relative σ is √(2/n) = 0.7 %,
    /// and a quantisation step of 30 e⁻ against a 15 e⁻ σ is not quite the
    /// uniform step²/12 of the model; camera: 0.1 %, 1.2 %, 1.2 %).
    #[test]
    fn detector_variances_match_the_readings() {
        let pd = PhotodiodeNoise {
            electrons_at_p0: 1e9,
            read_noise_e: 10.0,
            dark_e: 100.0,
            adc_bits: 16,
            full_scale_e: 2e6,
        };
        let mut rng = SeededRng::new(5);
        let n = 40_000;
        for ni in [1e-8, 1e-6, 1e-4] {
            let xs: Vec<f64> = (0..n).map(|_| pd.read(&mut rng, ni)).collect();
            let mean = xs.iter().sum::<f64>() / n as f64;
            let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
            let model = pd.variance(ni);
            eprintln!("NI {ni:e}: sample variance {var:.4e}, model {model:.4e}");
            assert!(
                (var / model - 1.0).abs() < 0.05,
                "NI {ni:e}: {var:e} vs {model:e}"
            );
        }
        // The camera's (no quantisation): within 5 % too.
        let cam = CameraNoise {
            electrons_at_peak: 1e9,
            read_noise_e: 3.0,
            dark_e: 1.0,
            full_well_e: 1e5,
            bias_e: 100.0,
        };
        for ni in [1e-8, 1e-6, 5e-5] {
            let mut sat = false;
            let xs: Vec<f64> = (0..n).map(|_| cam.read(&mut rng, ni, &mut sat)).collect();
            let mean = xs.iter().sum::<f64>() / n as f64;
            let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
            let model = cam.variance(ni);
            eprintln!("camera NI {ni:e}: sample variance {var:.4e}, model {model:.4e}");
            assert!(
                !sat && (var / model - 1.0).abs() < 0.05,
                "NI {ni:e}: {var:e} vs {model:e}"
            );
        }
        let mut sat = false;
        assert!(cam.saturated(cam.read(&mut rng, 1e-3, &mut sat)) && sat);
    }
}
