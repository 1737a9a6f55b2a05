//! DM probe shapes for pairwise probing, and their amplitude schedule.
//!
//! * Fiber probes: sinusoids at the fiber's spatial frequency, u_k =
//!   cos(2π (f_x x_k + f_y y_k) + φ_p) with f = fiber position [λ0/D] read as
//!   cycles/D and φ_p = p·π/P for P pairs (the paper's lab probes).
//! * Pixel probes (FALCO-style): u_k = sinc(W x_k) sinc(W y_k) cos(2π f·r_k + φ_p),
//!   which lights a W × W λ0/D square centred on ±f.
//!
//! Shapes are unit-peak on the controlled actuators (zero elsewhere); the
//! amplitude is chosen from the model so that the probe's modelled intensity
//! is a multiple of the measured one, within bounds.

use nalgebra::DVector;
use serde::{Deserialize, Serialize};

/// Probe settings (the `[control.probes]` table).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProbeParams {
    /// Number of probe pairs (2 or 3).
    pub pairs: usize,
    /// Target probe intensity as a multiple of the measured unprobed intensity.
    pub intensity_ratio: f64,
    /// Smallest probe amplitude [nm] (peak actuator height).
    pub min_amplitude_nm: f64,
    /// Largest probe amplitude [nm].
    pub max_amplitude_nm: f64,
    /// Width of the pixel-probe region [λ0/D].
    pub pixel_region_lam0_d: f64,
    /// Fiber mode behind a detector of several wavelengths (a filter or a
    /// spectrometer): probe each band alone, at the amplitude of its own
    /// unprobed intensity and Jacobian block, each probed DM state read in
    /// that band only; the unprobed state is still read in every band.
    /// Costs bands × the probed DM states; behind a filter it moves the
    /// filter once a band instead of once a band per DM state. false (the
    /// default): one amplitude for all bands, every DM state read in every
    /// band. Pairwise probing only.
    #[serde(default)]
    pub per_band: bool,
}

impl ProbeParams {
    /// A probe amplitude `a` [m] clamped to [`Self::min_amplitude_nm`,
    /// `Self::max_amplitude_nm`]; a non-finite one gives the largest.
    pub fn clamp_amplitude_m(&self, a: f64) -> f64 {
        let (lo, hi) = (self.min_amplitude_nm * 1e-9, self.max_amplitude_nm * 1e-9);
        if a.is_finite() { a.clamp(lo, hi) } else { hi }
    }
}

/// Actuator centres (x, y) [D] of an n×n DM with `act_across` across D.
pub fn actuator_positions(n_act: usize, act_across: f64) -> Vec<(f64, f64)> {
    let pitch = 1.0 / act_across;
    let c = |k: usize| (k as f64 - (n_act as f64 - 1.0) / 2.0) * pitch;
    (0..n_act * n_act)
        .map(|k| (c(k % n_act), c(k / n_act)))
        .collect()
}

fn sinc(x: f64) -> f64 {
    if x.abs() < 1e-12 {
        1.0
    } else {
        (std::f64::consts::PI * x).sin() / (std::f64::consts::PI * x)
    }
}

/// Unit-peak fiber probe shapes (one per pair) over all actuators, nonzero
/// only on `controlled`.
pub fn fiber_probes(
    positions: &[(f64, f64)],
    controlled: &[usize],
    freq: [f64; 2],
    pairs: usize,
) -> Vec<DVector<f64>> {
    fiber_probes_at(positions, controlled, &[freq], pairs)
}

/// Unit-peak fiber probes for several fibers at `freqs` [λ0/D, read as
/// cycles/D] (one per pair, over all actuators, nonzero only on
/// `controlled`): the sum of every fiber's sinusoid, each with the pair's
/// phase φ_p = p·π/P, so that each fiber sees its own quadrature probes
/// (the other fibers' sinusoids scatter light elsewhere in the focal
/// plane).
pub fn fiber_probes_at(
    positions: &[(f64, f64)],
    controlled: &[usize],
    freqs: &[[f64; 2]],
    pairs: usize,
) -> Vec<DVector<f64>> {
    (0..pairs)
        .map(|p| {
            let phi = p as f64 * std::f64::consts::PI / pairs as f64;
            shape(positions, controlled, |x, y| {
                (freqs.iter())
                    .map(|f| (2.0 * std::f64::consts::PI * (f[0] * x + f[1] * y) + phi).cos())
                    .sum()
            })
        })
        .collect()
}

/// Offset [λ0/D, cycles/D] of the two probe frequencies of
/// [`polarization_probes`] from the fiber, across the line from the axis
/// to the fiber.
pub const POLARIZATION_PROBE_OFFSET: f64 = 0.5;

/// Unit-peak fiber probes that tell the two circular polarizations apart
/// (`pairs` even, one per pair, over all actuators, nonzero on
/// `controlled`): half of them sinusoids at the frequency `freq` + δ n̂,
/// half at `freq` − δ n̂ (n̂ ⊥ `freq`, δ = [`POLARIZATION_PROBE_OFFSET`]),
/// each half with the phases p·π/(P/2). A speckle at azimuth θ behind a
/// charge-l vortex takes the phase e^{ilθ} and behind charge −l e^{−ilθ},
/// so the two speckles' responses in the two polarizations differ in
/// phase by ≈ 2l·δ/|f| (1 rad for l = 4 at 4 λ0/D): the probes' measurement
/// rows span the four real unknowns of x₊ and x₋, which probes at the
/// fiber's own frequency alone (θ = 0, both responses alike) do not.
pub fn polarization_probes(
    positions: &[(f64, f64)],
    controlled: &[usize],
    freq: [f64; 2],
    pairs: usize,
) -> Vec<DVector<f64>> {
    let r = freq[0].hypot(freq[1]);
    let n = if r > 0.0 {
        [-freq[1] / r, freq[0] / r]
    } else {
        [0.0, 1.0]
    };
    let d = POLARIZATION_PROBE_OFFSET;
    let half = (pairs / 2).max(1);
    [1.0, -1.0]
        .iter()
        .flat_map(|side| {
            let f = [freq[0] + side * d * n[0], freq[1] + side * d * n[1]];
            fiber_probes(positions, controlled, f, half)
        })
        .collect()
}

/// Unit-peak FALCO-style pixel probes (one per pair) lighting a `width` λ0/D
/// square centred on `center` [λ0/D].
pub fn pixel_probes(
    positions: &[(f64, f64)],
    controlled: &[usize],
    center: [f64; 2],
    width: f64,
    pairs: usize,
) -> Vec<DVector<f64>> {
    (0..pairs)
        .map(|p| {
            let phi = p as f64 * std::f64::consts::PI / pairs as f64;
            shape(positions, controlled, |x, y| {
                sinc(width * x)
                    * sinc(width * y)
                    * (2.0 * std::f64::consts::PI * (center[0] * x + center[1] * y) + phi).cos()
            })
        })
        .collect()
}

/// [`pixel_probes`] of a dark hole around several fibers: each probe the
/// sum of the fibers' own (a `width` λ0/D square centred on each of
/// `centers` [λ0/D], the pair's phase at each), unit peak, so that every
/// fiber's dark-hole pixels are probed. One centre: [`pixel_probes`]
/// itself.
pub fn pixel_probes_at(
    positions: &[(f64, f64)],
    controlled: &[usize],
    centers: &[[f64; 2]],
    width: f64,
    pairs: usize,
) -> Vec<DVector<f64>> {
    if let [center] = centers {
        return pixel_probes(positions, controlled, *center, width, pairs);
    }
    (0..pairs)
        .map(|p| {
            let phi = p as f64 * std::f64::consts::PI / pairs as f64;
            shape(positions, controlled, |x, y| {
                (centers.iter())
                    .map(|c| {
                        sinc(width * x)
                            * sinc(width * y)
                            * (2.0 * std::f64::consts::PI * (c[0] * x + c[1] * y) + phi).cos()
                    })
                    .sum()
            })
        })
        .collect()
}

fn shape(
    positions: &[(f64, f64)],
    controlled: &[usize],
    f: impl Fn(f64, f64) -> f64,
) -> DVector<f64> {
    let mut u = DVector::zeros(positions.len());
    for &k in controlled {
        let (x, y) = positions[k];
        u[k] = f(x, y);
    }
    let peak = u.amax();
    if peak > 0.0 { u / peak } else { u }
}

/// Probe amplitude [m] such that the modelled probe intensity (|G p̂|² per
/// unit amplitude², `unit_intensity`) equals `ratio` × `measured`, within
/// [min, max] [m]. A measured intensity ≤ 0 (a reading below the
/// detector's noise, after its dark is subtracted) gives `min`: the light
/// is at most the noise, and the largest probe could saturate the
/// detector. A non-finite `measured` or a non-positive or non-finite
/// `unit_intensity` gives `max`.
pub fn scheduled_amplitude(measured: f64, unit_intensity: f64, params: &ProbeParams) -> f64 {
    let (lo, hi) = (
        params.min_amplitude_nm * 1e-9,
        params.max_amplitude_nm * 1e-9,
    );
    if !(measured.is_finite() && unit_intensity.is_finite() && unit_intensity > 0.0) {
        return hi;
    }
    if measured <= 0.0 {
        return lo;
    }
    (params.intensity_ratio * measured / unit_intensity)
        .sqrt()
        .clamp(lo, hi)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One fiber: the probes of several are that fiber's own; two: each
    /// probe's spatial spectrum has the pair's phase at both frequencies
    /// (its projection on e^{-i2π f·r} over the actuators has the argument
    /// φ_p at each fiber's f, to the other sinusoid's leakage).
    #[test]
    fn probes_of_several_fibers_carry_each_fibers_sinusoid() {
        let pos = actuator_positions(12, 10.0);
        let ctrl: Vec<usize> = (0..144).collect();
        assert_eq!(
            fiber_probes_at(&pos, &ctrl, &[[4.0, 0.0]], 2),
            fiber_probes(&pos, &ctrl, [4.0, 0.0], 2)
        );
        let at = [[4.0, 0.0], [-2.5, 3.0]];
        let probes = fiber_probes_at(&pos, &ctrl, &at, 2);
        for (p, u) in probes.iter().enumerate() {
            let phi = p as f64 * std::f64::consts::PI / 2.0;
            for f in at {
                let (re, im) = pos
                    .iter()
                    .enumerate()
                    .fold((0.0, 0.0), |(re, im), (k, &(x, y))| {
                        let a = -2.0 * std::f64::consts::PI * (f[0] * x + f[1] * y);
                        (re + u[k] * a.cos(), im + u[k] * a.sin())
                    });
                let arg = im.atan2(re);
                let d = (arg - phi + std::f64::consts::PI).rem_euclid(2.0 * std::f64::consts::PI)
                    - std::f64::consts::PI;
                assert!(d.abs() < 0.15, "pair {p} at {f:?}: phase {arg} vs {phi}");
            }
        }
    }

    #[test]
    fn fiber_probe_pairs_are_in_quadrature() {
        let pos = actuator_positions(12, 10.0);
        let ctrl: Vec<usize> = (0..144).collect();
        let p = fiber_probes(&pos, &ctrl, [4.0, 0.0], 2);
        // Column 3 sits at x = −0.25 D where the phase ramp is −2π: the cosine
        // probe's peak is on an actuator, so its unit-peak scaling is exactly
        // 1; the quadrature probe is scaled by its own largest sample.
        let ph = |k: usize| 2.0 * std::f64::consts::PI * 4.0 * pos[k].0;
        let peak1 = (0..144)
            .map(|k| (ph(k) + std::f64::consts::FRAC_PI_2).cos().abs())
            .fold(0.0, f64::max);
        for col in 0..12 {
            assert!((p[0][col] - ph(col).cos()).abs() < 1e-12);
            assert!(
                (p[1][col] - (ph(col) + std::f64::consts::FRAC_PI_2).cos() / peak1).abs() < 1e-12
            );
            // Constant along y for a fiber on the x axis.
            assert!((p[0][11 * 12 + col] - p[0][col]).abs() < 1e-12);
        }
    }

    #[test]
    fn schedule_is_bounded() {
        let params = ProbeParams {
            pairs: 2,
            intensity_ratio: 1.0,
            min_amplitude_nm: 0.1,
            max_amplitude_nm: 10.0,
            pixel_region_lam0_d: 3.0,
            per_band: false,
        };
        // Unit amplitude (1 m) gives intensity 1e16 → 1e-4 measured needs 1e-10 m.
        let a = scheduled_amplitude(1e-4, 1e16, &params);
        assert!((a - 1e-10).abs() < 1e-22, "{a:e}");
        let close = |a: f64, b: f64| (a - b).abs() < 1e-15 * b;
        assert!(close(scheduled_amplitude(1e-30, 1e16, &params), 0.1e-9));
        assert!(close(scheduled_amplitude(1.0, 1e10, &params), 10e-9));
        assert!(close(scheduled_amplitude(f64::NAN, 1e10, &params), 10e-9));
        // A reading below the noise (negative after the dark): the smallest.
        assert!(close(scheduled_amplitude(-3e-9, 1e16, &params), 0.1e-9));
        assert!(close(scheduled_amplitude(0.0, 1e16, &params), 0.1e-9));
    }
}
