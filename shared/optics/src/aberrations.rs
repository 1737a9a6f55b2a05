//! Static aberrations of the optics: seeded power-law-PSD maps.
//!
//! A map is drawn as white complex Gaussian noise in the Fourier domain of a
//! grid twice the pupil size (so it is not periodic over the pupil), shaped by
//! √PSD with PSD(f) ∝ 1 / (1 + (f/f_knee)^index) (a pure power law f^(−index)
//! without a knee; piston excluded), transformed, cropped to
//! the pupil grid, de-pistoned over the pupil, and scaled to the requested RMS
//! over the pupil. Polishing errors of optics have index ≈ 2–3.

use crate::fft2::{Fft2, bin_frequency};
use crate::grid::{C64, Grid};
use crate::rng::SeededRng;
use nalgebra::DMatrix;
use rustfft::FftDirection;
use serde::{Deserialize, Serialize};

/// A power-law-PSD random map (one optic's surface, or an amplitude map).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PsdMapParams {
    /// RMS over the pupil, in the unit of the quantity (see its use).
    pub rms: f64,
    /// Power-law index of the PSD, PSD ∝ f^(−index).
    pub index: f64,
    /// Random seed; the same seed gives the same map bit for bit.
    pub seed: u64,
    /// Knee frequency [cycles/D] below which the PSD flattens (none: pure
    /// power law). PROPER's `prop_psd_errormap` uses the same form.
    pub knee_cycles_per_d: Option<f64>,
}

/// Draw a power-law-PSD map on `grid` (a pupil grid), with zero mean and RMS
/// `params.rms` over the samples where `pupil > 0`.
pub fn power_law_map(params: &PsdMapParams, grid: &Grid, pupil: &DMatrix<f64>) -> DMatrix<f64> {
    let n = grid.n;
    let m = 2 * n;
    let mut rng = SeededRng::new(params.seed);
    // Frequencies in cycles per D on the 2n grid of spacing dx.
    let df = 1.0 / (m as f64 * grid.dx);
    let freq = |k: usize| bin_frequency(k, m, df);
    let mut spec = DMatrix::from_fn(m, m, |i, j| {
        let f = (freq(i).powi(2) + freq(j).powi(2)).sqrt();
        let psd = match params.knee_cycles_per_d {
            _ if f == 0.0 => 0.0,
            Some(k) => 1.0 / (1.0 + (f / k).powf(params.index)),
            None => f.powf(-params.index),
        };
        let amp = psd.sqrt();
        C64::new(rng.normal(), rng.normal()) * amp
    });
    Fft2::new(m, FftDirection::Inverse).process(&mut spec);
    let mut map = DMatrix::from_fn(n, n, |i, j| spec[(i, j)].re);
    scale_to_rms(&mut map, pupil, params.rms);
    map
}

/// Remove the mean over the pupil and scale the map to `rms` there.
pub fn scale_to_rms(map: &mut DMatrix<f64>, pupil: &DMatrix<f64>, rms: f64) {
    let (mean, cur) = pupil_stats(map, pupil);
    let k = if cur > 0.0 { rms / cur } else { 0.0 };
    map.apply(|v| *v = (*v - mean) * k);
}

/// Mean and RMS (about the mean) of `map` over samples where `pupil > 0`.
pub fn pupil_stats(map: &DMatrix<f64>, pupil: &DMatrix<f64>) -> (f64, f64) {
    let vals: Vec<f64> = map
        .iter()
        .zip(pupil.iter())
        .filter(|(_, p)| **p > 0.0)
        .map(|(v, _)| *v)
        .collect();
    if vals.is_empty() {
        return (0.0, 0.0);
    }
    let mean = vals.iter().sum::<f64>() / vals.len() as f64;
    let var = vals.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / vals.len() as f64;
    (mean, var.sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn disc(grid: &Grid) -> DMatrix<f64> {
        grid.map(|x, y| if x * x + y * y <= 0.25 { 1.0 } else { 0.0 })
    }

    #[test]
    fn rms_mean_and_reproducibility() {
        let grid = Grid::pupil(64);
        let pupil = disc(&grid);
        let p = PsdMapParams {
            rms: 3e-9,
            index: 2.5,
            seed: 11,
            knee_cycles_per_d: None,
        };
        let a = power_law_map(&p, &grid, &pupil);
        let (mean, rms) = pupil_stats(&a, &pupil);
        assert!(mean.abs() < 1e-20);
        assert!((rms - 3e-9).abs() < 1e-21);
        assert_eq!(a, power_law_map(&p, &grid, &pupil));
        let b = power_law_map(&PsdMapParams { seed: 12, ..p }, &grid, &pupil);
        assert_ne!(a, b);
    }

    /// The azimuthally averaged PSD of many maps follows the requested power
    /// law: fitted slope within 0.3 of −index between 2 and 12 cycles/D.
    #[test]
    fn psd_slope() {
        let grid = Grid::pupil(64);
        let ones = DMatrix::from_element(64, 64, 1.0);
        let n = 64;
        let mut power = vec![0.0; n / 2];
        let mut count = vec![0.0; n / 2];
        for seed in 0..20 {
            let map = power_law_map(
                &PsdMapParams {
                    rms: 1.0,
                    index: 2.5,
                    seed,
                    knee_cycles_per_d: None,
                },
                &grid,
                &ones,
            );
            let mut spec = map.map(|v| C64::new(v, 0.0));
            Fft2::new(n, FftDirection::Forward).process(&mut spec);
            for i in 0..n {
                for j in 0..n {
                    let fi = if i < n / 2 {
                        i as f64
                    } else {
                        i as f64 - n as f64
                    };
                    let fj = if j < n / 2 {
                        j as f64
                    } else {
                        j as f64 - n as f64
                    };
                    let r = (fi * fi + fj * fj).sqrt().round() as usize;
                    if r < n / 2 {
                        power[r] += spec[(i, j)].norm_sqr();
                        count[r] += 1.0;
                    }
                }
            }
        }
        let (xs, ys): (Vec<f64>, Vec<f64>) = (2..=12)
            .map(|r| ((r as f64).ln(), (power[r] / count[r]).ln()))
            .unzip();
        let mx = xs.iter().sum::<f64>() / xs.len() as f64;
        let my = ys.iter().sum::<f64>() / ys.len() as f64;
        let slope = xs
            .iter()
            .zip(&ys)
            .map(|(x, y)| (x - mx) * (y - my))
            .sum::<f64>()
            / xs.iter().map(|x| (x - mx).powi(2)).sum::<f64>();
        assert!((slope + 2.5).abs() < 0.3, "slope {slope}");
    }
}
