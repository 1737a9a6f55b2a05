//! exp(iθ) for many phases at once, without a libm call per sample.
//!
//! The DM's phase screen exp(i 4π s/λ) is the part of a fibxel evaluation
//! that is not a multiply-add ([`crate::floor`]): one cosine and one sine per
//! pupil sample and wavelength. [`sin_cos`] computes both at once with the
//! fdlibm kernels (Cody–Waite reduction by π/2, then the minimax polynomials
//! of sin and cos on [−π/4, π/4]), branch-free so that a loop over a slice
//! ([`sin_cos_into`]) vectorises. Error ≤ 2 ulp of 1 for |θ| ≤ 2²⁰ π/2
//! [rad] (a DM phase is tens of radians at most); beyond that the reduction
//! loses bits and the result degrades gracefully (it stays in [−1, 1]).

// The constants are written with the digits fdlibm publishes (more than a
// double holds; each literal rounds to the double fdlibm uses).

/// π/2 split in three parts (fdlibm's `pio2_1`, `pio2_2`, `pio2_2t`): the
/// first two have 33 significant bits, so q·part is exact for |q| < 2²⁰.
#[allow(clippy::excessive_precision)]
const PIO2_1: f64 = 1.570_796_326_734_125_614_17e0;
#[allow(clippy::excessive_precision)]
const PIO2_2: f64 = 6.077_100_506_303_965_976_6e-11;
#[allow(clippy::excessive_precision)]
const PIO2_2T: f64 = 2.022_266_248_795_950_631_54e-21;
/// 2/π.
const INV_PIO2: f64 = std::f64::consts::FRAC_2_PI;
/// 1.5·2⁵²: adding and subtracting it rounds to the nearest integer.
const ROUNDER: f64 = 6_755_399_441_055_744.0;

/// sin coefficients on [−π/4, π/4] (fdlibm `__kernel_sin`).
#[allow(clippy::excessive_precision)]
const S: [f64; 6] = [
    -1.666_666_666_666_663_243_48e-1,
    8.333_333_333_322_489_461_24e-3,
    -1.984_126_982_985_794_931_34e-4,
    2.755_731_370_707_006_767_89e-6,
    -2.505_076_025_340_686_341_95e-8,
    1.589_690_995_211_550_102_21e-10,
];
/// cos coefficients on [−π/4, π/4] (fdlibm `__kernel_cos`).
#[allow(clippy::excessive_precision)]
const C: [f64; 6] = [
    4.166_666_666_666_660_190_37e-2,
    -1.388_888_888_887_410_957_49e-3,
    2.480_158_728_947_672_941_78e-5,
    -2.755_731_435_139_066_330_35e-7,
    2.087_572_321_298_174_827_90e-9,
    -1.135_964_755_778_819_482_65e-11,
];

/// (sin θ, cos θ) for a phase θ [rad].
#[inline(always)]
pub fn sin_cos(theta: f64) -> (f64, f64) {
    // Nearest multiple q of π/2 and the remainder r ∈ [−π/4, π/4].
    let qf = (theta * INV_PIO2 + ROUNDER) - ROUNDER;
    let r = ((theta - qf * PIO2_1) - qf * PIO2_2) - qf * PIO2_2T;
    let z = r * r;
    let ps = S[0] + z * (S[1] + z * (S[2] + z * (S[3] + z * (S[4] + z * S[5]))));
    let sin_r = r + r * z * ps;
    let pc = C[0] + z * (C[1] + z * (C[2] + z * (C[3] + z * (C[4] + z * C[5]))));
    let hz = 0.5 * z;
    let w = 1.0 - hz;
    let cos_r = w + (((1.0 - w) - hz) + z * z * pc);
    // Quadrant q mod 4 from the rounded value's low bits (exact: |q| < 2⁵¹).
    let q = (qf + ROUNDER).to_bits() & 3;
    let (s, c) = if q & 1 == 0 {
        (sin_r, cos_r)
    } else {
        (cos_r, -sin_r)
    };
    if q & 2 == 0 { (s, c) } else { (-s, -c) }
}

/// sin and cos of every phase in `theta` [rad] into `sin` and `cos` (the
/// three slices have one length; extra output samples are left alone).
#[inline(always)]
pub fn sin_cos_into(theta: &[f64], sin: &mut [f64], cos: &mut [f64]) {
    for ((t, s), c) in theta.iter().zip(sin.iter_mut()).zip(cos.iter_mut()) {
        (*s, *c) = sin_cos(*t);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::SeededRng;

    /// Against libm over the phases a DM gives (|θ| ≤ 200 rad), the quadrant
    /// boundaries and large arguments: within 2 ulp of 1.
    #[test]
    fn matches_libm() {
        let mut rng = SeededRng::new(3);
        let mut worst = 0.0f64;
        let mut check = |t: f64| {
            let (s, c) = sin_cos(t);
            let (s0, c0) = t.sin_cos();
            worst = worst.max((s - s0).abs()).max((c - c0).abs());
        };
        for _ in 0..200_000 {
            check(200.0 * (2.0 * rng.uniform() - 1.0));
        }
        for k in -64..=64 {
            let b = k as f64 * std::f64::consts::FRAC_PI_4;
            for d in [-1e-12, 0.0, 1e-12] {
                check(b + d);
            }
        }
        for t in [0.0, -0.0, 1e-300, 1e5, -3.7e5, 1.6e6] {
            check(t);
        }
        assert!(worst <= 2.0 * f64::EPSILON, "worst error {worst:e}");
        let mut s = [0.0; 3];
        let mut c = [0.0; 3];
        sin_cos_into(&[0.0, 1.0, -2.0], &mut s, &mut c);
        assert_eq!((s[0], c[0]), (0.0, 1.0));
        assert!((s[2] - (-2.0f64).sin()).abs() <= 2.0 * f64::EPSILON);
    }
}
