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
//!
//! The kernels are generic over how a multiply-add rounds ([`MulAdd`]):
//! [`Separate`] is [`sin_cos`] itself, [`Fused`] (for a caller compiled
//! with FMA, [`crate::floor`]) stays within the same 2 ulp. Phases within
//! ±π/4 need no reduction ([`sin_cos_small`]; the same bits, as there the
//! reduction is exact), which [`sin_cos_into_with`] uses when a whole slice
//! fits: DM phases are small.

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

/// How the kernels evaluate a multiply-add a·b + c: [`Separate`] (two
/// roundings, any CPU) or [`Fused`] (one rounding; fast only where the CPU
/// has FMA and the caller is compiled for it, see [`crate::floor`]).
pub trait MulAdd {
    /// Whether the multiply-add is fused.
    const FUSED: bool;
    /// a·b + c.
    fn mul_add(a: f64, b: f64, c: f64) -> f64;
}

/// a·b + c with two roundings: [`sin_cos`]'s arithmetic.
pub enum Separate {}

/// a·b + c with one rounding (`f64::mul_add`).
pub enum Fused {}

impl MulAdd for Separate {
    const FUSED: bool = false;
    #[inline(always)]
    fn mul_add(a: f64, b: f64, c: f64) -> f64 {
        a * b + c
    }
}

impl MulAdd for Fused {
    const FUSED: bool = true;
    #[inline(always)]
    fn mul_add(a: f64, b: f64, c: f64) -> f64 {
        a.mul_add(b, c)
    }
}

/// Phases up to this magnitude [rad] need no range reduction
/// ([`sin_cos_small`]).
pub const SMALL: f64 = std::f64::consts::FRAC_PI_4;

/// (sin θ, cos θ) for a phase θ [rad].
#[inline(always)]
pub fn sin_cos(theta: f64) -> (f64, f64) {
    sin_cos_with::<Separate>(theta)
}

/// (sin r, cos r) for |r| ≤ π/4 [rad]: the fdlibm kernels.
#[inline(always)]
fn kernel<M: MulAdd>(r: f64) -> (f64, f64) {
    let z = r * r;
    let horner = |k: &[f64; 6]| {
        let p = M::mul_add(z, k[5], k[4]);
        let p = M::mul_add(z, p, k[3]);
        let p = M::mul_add(z, p, k[2]);
        let p = M::mul_add(z, p, k[1]);
        M::mul_add(z, p, k[0])
    };
    let sin_r = M::mul_add(r * z, horner(&S), r);
    let hz = 0.5 * z;
    let w = 1.0 - hz;
    let cos_r = w + M::mul_add(z * z, horner(&C), (1.0 - w) - hz);
    (sin_r, cos_r)
}

/// [`sin_cos`] with the multiply-adds of `M` (with [`Separate`], the same
/// bits as [`sin_cos`]; with [`Fused`], within the same 2 ulp of libm).
#[inline(always)]
pub fn sin_cos_with<M: MulAdd>(theta: f64) -> (f64, f64) {
    // Nearest multiple q of π/2 and the remainder r ∈ [−π/4, π/4].
    let qf = M::mul_add(theta, INV_PIO2, ROUNDER) - ROUNDER;
    let r = M::mul_add(-qf, PIO2_1, theta);
    let r = M::mul_add(-qf, PIO2_2, r);
    let r = M::mul_add(-qf, PIO2_2T, r);
    let (sin_r, cos_r) = kernel::<M>(r);
    // Quadrant q mod 4 from the rounded value's low bits (exact: |q| < 2⁵¹).
    let q = (qf + ROUNDER).to_bits() & 3;
    let (s, c) = if q & 1 == 0 {
        (sin_r, cos_r)
    } else {
        (cos_r, -sin_r)
    };
    if q & 2 == 0 { (s, c) } else { (-s, -c) }
}

/// [`sin_cos_with`] for a phase |θ| ≤ [`SMALL`] [rad], without the range
/// reduction: there q = 0 and the reduction is exact, so the result has
/// the same bits as [`sin_cos_with`].
#[inline(always)]
pub fn sin_cos_small<M: MulAdd>(theta: f64) -> (f64, f64) {
    kernel::<M>(theta)
}

/// sin and cos of every phase in `theta` [rad] into `sin` and `cos` (the
/// three slices have one length; extra output samples are left alone).
#[inline(always)]
pub fn sin_cos_into(theta: &[f64], sin: &mut [f64], cos: &mut [f64]) {
    sin_cos_into_with::<Separate>(theta, sin, cos)
}

/// [`sin_cos_into`] with the multiply-adds of `M`, skipping the range
/// reduction when every |θ| ≤ [`SMALL`] (the same bits either way).
#[inline(always)]
pub fn sin_cos_into_with<M: MulAdd>(theta: &[f64], sin: &mut [f64], cos: &mut [f64]) {
    let largest = theta.iter().fold(0.0f64, |m, t| m.max(t.abs()));
    let out = theta.iter().zip(sin.iter_mut()).zip(cos.iter_mut());
    if largest <= SMALL {
        for ((t, s), c) in out {
            (*s, *c) = sin_cos_small::<M>(*t);
        }
    } else {
        for ((t, s), c) in out {
            (*s, *c) = sin_cos_with::<M>(*t);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::SeededRng;

    /// The worst absolute error of `f` against libm over the phases a DM
    /// gives (|θ| ≤ 200 rad), the quadrant boundaries and large arguments.
    fn worst_error(f: impl Fn(f64) -> (f64, f64)) -> f64 {
        let mut rng = SeededRng::new(3);
        let mut worst = 0.0f64;
        let mut check = |t: f64| {
            let (s, c) = f(t);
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
        worst
    }

    /// Separate and fused multiply-adds: within 2 ulp of 1 of libm.
    #[test]
    fn matches_libm() {
        let separate = worst_error(sin_cos);
        let fused = worst_error(sin_cos_with::<Fused>);
        assert!(separate <= 2.0 * f64::EPSILON, "worst error {separate:e}");
        assert!(fused <= 2.0 * f64::EPSILON, "worst error (fused) {fused:e}");
        let mut s = [0.0; 3];
        let mut c = [0.0; 3];
        sin_cos_into(&[0.0, 1.0, -2.0], &mut s, &mut c);
        assert_eq!((s[0], c[0]), (0.0, 1.0));
        assert!((s[2] - (-2.0f64).sin()).abs() <= 2.0 * f64::EPSILON);
    }

    /// Without the reduction, |θ| ≤ π/4 gives the same bits as with it
    /// (and the slice version takes either branch with the same result).
    #[test]
    fn small_phases_skip_the_reduction_exactly() {
        let mut rng = SeededRng::new(4);
        let theta: Vec<f64> = (0..10_000)
            .map(|_| SMALL * (2.0 * rng.uniform() - 1.0))
            .chain([SMALL, -SMALL, 0.0, -0.0, 1e-300])
            .collect();
        for &t in &theta {
            assert_eq!(sin_cos_small::<Separate>(t), sin_cos(t), "θ = {t:e}");
            assert_eq!(
                sin_cos_small::<Fused>(t),
                sin_cos_with::<Fused>(t),
                "θ = {t:e}"
            );
        }
        let n = theta.len();
        let (mut s, mut c) = (vec![0.0; n + 1], vec![0.0; n + 1]);
        let mut wide = theta.clone();
        wide.push(3.0);
        sin_cos_into(&theta, &mut s[..n], &mut c[..n]);
        let (small_s, small_c) = (s.clone(), c.clone());
        sin_cos_into(&wide, &mut s, &mut c);
        assert_eq!((&small_s[..n], &small_c[..n]), (&s[..n], &c[..n]));
    }
}
