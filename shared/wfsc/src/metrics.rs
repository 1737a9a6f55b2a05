//! Figures of merit of a control iteration beyond the bench's normalized
//! intensities: DM stroke statistics and estimate error.

use efc_optics::C64;
use nalgebra::DMatrix;
use serde::Serialize;

/// RMS and peak-to-valley of a DM surface over the pupil.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct DmStats {
    /// RMS about the mean within the pupil [m].
    pub rms_m: f64,
    /// Peak-to-valley within the pupil [m].
    pub pv_m: f64,
}

/// DM RMS and P-V of `surface` [m] over samples where `pupil` ≥ 0.5.
pub fn dm_stats(surface: &DMatrix<f64>, pupil: &DMatrix<f64>) -> DmStats {
    let vals: Vec<f64> = surface
        .iter()
        .zip(pupil.iter())
        .filter(|(_, p)| **p >= 0.5)
        .map(|(s, _)| *s)
        .collect();
    if vals.is_empty() {
        return DmStats {
            rms_m: 0.0,
            pv_m: 0.0,
        };
    }
    let mean = vals.iter().sum::<f64>() / vals.len() as f64;
    let rms = (vals.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / vals.len() as f64).sqrt();
    let (lo, hi) = vals
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| {
            (a.min(v), b.max(v))
        });
    DmStats {
        rms_m: rms,
        pv_m: hi - lo,
    }
}

/// Relative estimate error |x̂ − x| / |x| over all elements (0 if x = 0 = x̂).
pub fn estimate_error(estimate: &[C64], truth: &[C64]) -> f64 {
    let num: f64 = estimate
        .iter()
        .zip(truth)
        .map(|(a, b)| (a - b).norm_sqr())
        .sum();
    let den: f64 = truth.iter().map(|b| b.norm_sqr()).sum();
    if den > 0.0 {
        (num / den).sqrt()
    } else if num > 0.0 {
        f64::INFINITY
    } else {
        0.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stats_of_a_known_surface() {
        let pupil = DMatrix::from_fn(4, 4, |i, _| if i < 2 { 1.0 } else { 0.0 });
        let s = DMatrix::from_fn(4, 4, |i, j| {
            if i < 2 {
                if j % 2 == 0 { 1e-9 } else { -1e-9 }
            } else {
                5.0
            }
        });
        let st = dm_stats(&s, &pupil);
        assert!((st.rms_m - 1e-9).abs() < 1e-21);
        assert!((st.pv_m - 2e-9).abs() < 1e-21);
        let x = [C64::new(3.0, 0.0), C64::new(0.0, 4.0)];
        let e = [C64::new(3.0, 0.5), C64::new(0.0, 4.0)];
        assert!((estimate_error(&e, &x) - 0.1).abs() < 1e-12);
    }
}

/// Why a measured normalized intensity is not a result.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum InvalidNi {
    /// Below zero: detector noise below its floor after the dark is
    /// subtracted, or a wrong calibration; never an intensity.
    #[error("negative ({0:.3e}): below the detector's noise floor or a bad calibration")]
    Negative(f64),
    /// NaN or infinite.
    #[error("not finite ({0})")]
    NonFinite(f64),
}

/// A measured normalized intensity `ni` (dimensionless) as a result: a
/// negative or non-finite one is not, and says why.
pub fn reportable_ni(ni: f64) -> Result<f64, InvalidNi> {
    if !ni.is_finite() {
        Err(InvalidNi::NonFinite(ni))
    } else if ni < 0.0 {
        Err(InvalidNi::Negative(ni))
    } else {
        Ok(ni)
    }
}

#[cfg(test)]
mod reportable_tests {
    use super::*;

    #[test]
    fn only_finite_non_negative_ni_is_a_result() {
        assert_eq!(reportable_ni(1e-8), Ok(1e-8));
        assert_eq!(reportable_ni(0.0), Ok(0.0));
        assert_eq!(reportable_ni(-9.9e-8), Err(InvalidNi::Negative(-9.9e-8)));
        assert!(reportable_ni(f64::NAN).is_err());
        assert!(reportable_ni(f64::INFINITY).is_err());
        let why = reportable_ni(-9.9e-8).unwrap_err().to_string();
        assert!(why.starts_with("negative (-9.900e-8)"), "{why}");
    }
}
