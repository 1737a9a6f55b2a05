//! The fiber path at its floor: the fibxels of a DM state without a
//! propagation.
//!
//! Everything after the DM is linear in the pupil field, so any read-out of
//! the train is a pupil-plane functional x_m = ⟨M_m, E⟩ with M_m its
//! pupil-plane mode (for a fibxel the train's adjoint Cᴴ Ψ,
//! [`crate::Channel::pupil_modes`]). With a DM surface s [m] and a tip-tilt
//! (tip, tilt) [λ0/D], the pupil field at wavelength λ is
//! E = E₀ e^{iθ}, θ = 4π s/λ + 2π (λ0/λ)(tip·x + tilt·y), so
//!
//! x_m = Σ_j w_mj e^{iθ_j},  w_mj = conj(M_mj) E₀_j dA,
//!
//! a sum over the samples j where the entrance pupil transmits (E₀ ≠ 0; the
//! corners of the grid are dark). A [`FiberFloor`] holds the weights w of
//! every mode and wavelength on that support in contiguous, split real and
//! imaginary buffers; one evaluation is the phasor e^{iθ} ([`crate::phasor`])
//! and one multiply-add per sample, mode and wavelength: O(N²) instead of a
//! vortex propagation. The sum over j is the linear operator
//! [`Projection`] (phasor on the support → mode values), with its adjoint.

use crate::bench::Bench;
use crate::grid::{C64, Field};
use crate::operator::LinearOperator;
use crate::phasor::{MulAdd, Separate, sin_cos_into_with};
use crate::vortex::Vortex;
use nalgebra::{DMatrix, DVector};

/// Samples per block of the evaluation (its phases live on the stack).
const BLOCK: usize = 512;

/// Errors building a [`FiberFloor`] from given modes.
#[derive(Debug, thiserror::Error)]
pub enum FloorError {
    /// The mode lists do not cover the bench's wavelengths.
    #[error("{given} lists of pupil-plane modes for a bench of {channels} wavelengths")]
    Channels {
        /// Lists given.
        given: usize,
        /// The bench's wavelength channels.
        channels: usize,
    },
    /// A mode is not sampled on the bench's pupil grid.
    #[error("mode {mode} of channel {channel} is not on the bench's {n}×{n} pupil grid")]
    Grid {
        /// Channel index.
        channel: usize,
        /// Mode index in that channel.
        mode: usize,
        /// Pupil samples across.
        n: usize,
    },
}

/// The sum over the pupil's support of one wavelength: a phasor p on the
/// support ↦ the mode values x_m = Σ_j w_mj p_j (a matrix with one row per
/// mode), with the adjoint y ↦ Σ_m conj(w_mj) y_m. Both spaces carry the
/// plain (unweighted) inner product: the area dA is in the weights.
#[derive(Clone, Debug)]
pub struct Projection {
    /// Wavelength [m].
    pub wavelength_m: f64,
    /// λ0/λ (the tip-tilt phase scales with it).
    pub scale: f64,
    n_modes: usize,
    n_support: usize,
    /// Re w, mode-major: w_mj at `m * n_support + j` [field units · D²].
    re: Vec<f64>,
    /// Im w, same layout.
    im: Vec<f64>,
}

impl Projection {
    /// Number of modes (rows).
    pub fn n_modes(&self) -> usize {
        self.n_modes
    }

    /// Number of support samples (columns).
    pub fn n_support(&self) -> usize {
        self.n_support
    }

    /// x_m = Σ_j w_mj (cos θ_j + i sin θ_j) for the block of samples
    /// starting at `j0`, added to `acc`, with the multiply-adds of `M`.
    #[inline(always)]
    fn accumulate<M: MulAdd>(&self, j0: usize, cos: &[f64], sin: &[f64], acc: &mut [C64]) {
        for (m, a) in acc.iter_mut().enumerate() {
            let start = m * self.n_support + j0;
            let re = &self.re[start..start + cos.len()];
            let im = &self.im[start..start + cos.len()];
            *a += if M::FUSED {
                fused_sum(re, im, cos, sin)
            } else {
                separate_sum(re, im, cos, sin)
            };
        }
    }
}

/// Σ_j (re_j + i im_j)(cos_j + i sin_j), four lanes, two roundings per
/// multiply-add.
#[inline(always)]
fn separate_sum(re: &[f64], im: &[f64], cos: &[f64], sin: &[f64]) -> C64 {
    let (mut sr, mut si) = ([0.0f64; 4], [0.0f64; 4]);
    let mut chunks = re
        .chunks_exact(4)
        .zip(im.chunks_exact(4))
        .zip(cos.chunks_exact(4).zip(sin.chunks_exact(4)));
    for ((wr, wi), (c, s)) in &mut chunks {
        for l in 0..4 {
            sr[l] += wr[l] * c[l] - wi[l] * s[l];
            si[l] += wr[l] * s[l] + wi[l] * c[l];
        }
    }
    let tail = cos.len() - cos.len() % 4;
    for j in tail..cos.len() {
        sr[0] += re[j] * cos[j] - im[j] * sin[j];
        si[0] += re[j] * sin[j] + im[j] * cos[j];
    }
    C64::new(
        (sr[0] + sr[1]) + (sr[2] + sr[3]),
        (si[0] + si[1]) + (si[2] + si[3]),
    )
}

/// [`separate_sum`] with fused multiply-adds: four lanes and one
/// accumulator per product (re·cos, im·sin, re·sin, im·cos), so that no
/// chain of dependent multiply-adds limits the loop.
#[inline(always)]
fn fused_sum(re: &[f64], im: &[f64], cos: &[f64], sin: &[f64]) -> C64 {
    use crate::phasor::Fused;
    const L: usize = 4;
    let (mut rc, mut rs, mut is, mut ic) = ([0.0f64; L], [0.0f64; L], [0.0f64; L], [0.0f64; L]);
    let mut chunks = re
        .chunks_exact(L)
        .zip(im.chunks_exact(L))
        .zip(cos.chunks_exact(L).zip(sin.chunks_exact(L)));
    for ((wr, wi), (c, s)) in &mut chunks {
        for l in 0..L {
            rc[l] = Fused::mul_add(wr[l], c[l], rc[l]);
            rs[l] = Fused::mul_add(wi[l], s[l], rs[l]);
            is[l] = Fused::mul_add(wr[l], s[l], is[l]);
            ic[l] = Fused::mul_add(wi[l], c[l], ic[l]);
        }
    }
    let tail = cos.len() - cos.len() % L;
    for j in tail..cos.len() {
        rc[0] = Fused::mul_add(re[j], cos[j], rc[0]);
        rs[0] = Fused::mul_add(im[j], sin[j], rs[0]);
        is[0] = Fused::mul_add(re[j], sin[j], is[0]);
        ic[0] = Fused::mul_add(im[j], cos[j], ic[0]);
    }
    let lanes = |a: [f64; L], b: [f64; L], sign: f64| {
        let v: [f64; L] = std::array::from_fn(|l| a[l] + sign * b[l]);
        (v[0] + v[1]) + (v[2] + v[3])
    };
    C64::new(lanes(rc, rs, -1.0), lanes(is, ic, 1.0))
}

impl LinearOperator for Projection {
    type Domain = DVector<C64>;
    type Range = DVector<C64>;

    /// p ↦ (Σ_j w_mj p_j)_m.
    fn forward(&self, p: &DVector<C64>) -> DVector<C64> {
        DVector::from_fn(self.n_modes, |m, _| {
            let off = m * self.n_support;
            (0..self.n_support)
                .map(|j| C64::new(self.re[off + j], self.im[off + j]) * p[j])
                .sum()
        })
    }

    /// y ↦ (Σ_m conj(w_mj) y_m)_j.
    fn adjoint(&self, y: &DVector<C64>) -> DVector<C64> {
        DVector::from_fn(self.n_support, |j, _| {
            (0..self.n_modes)
                .map(|m| {
                    let k = m * self.n_support + j;
                    C64::new(self.re[k], -self.im[k]) * y[m]
                })
                .sum()
        })
    }
}

/// Pupil-plane modes of every wavelength of a bench, restricted to the
/// entrance pupil's support, for evaluating their read-outs of a DM state
/// without a propagation (see the module doc).
#[derive(Clone, Debug)]
pub struct FiberFloor {
    n: usize,
    lambda0_m: f64,
    /// Column-major indices (DMatrix storage) of the support samples.
    support: Vec<usize>,
    /// The support as runs of consecutive indices: (first index, length).
    runs: Vec<(usize, usize)>,
    /// x [D] of each support sample.
    x: Vec<f64>,
    /// y [D] of each support sample.
    y: Vec<f64>,
    channels: Vec<Projection>,
}

impl FiberFloor {
    /// The fibxels of `bench`: its pupil-plane modes Cᴴ Ψ_f, every fiber and
    /// wavelength (mode m of channel c is fiber m).
    pub fn new(bench: &Bench) -> Self {
        let modes: Vec<&[Field]> = bench
            .channels()
            .iter()
            .map(|c| c.pupil_modes.as_slice())
            .collect();
        Self::build(bench, &modes)
    }

    /// The read-outs of the given pupil-plane modes: `modes[c]` are the
    /// modes M_m of channel c of `bench`, on its pupil grid.
    pub fn from_modes(bench: &Bench, modes: &[Vec<Field>]) -> Result<Self, FloorError> {
        let n = bench.grid().n;
        if modes.len() != bench.channels().len() {
            return Err(FloorError::Channels {
                given: modes.len(),
                channels: bench.channels().len(),
            });
        }
        for (channel, list) in modes.iter().enumerate() {
            if let Some(mode) = list.iter().position(|f| f.grid != *bench.grid()) {
                return Err(FloorError::Grid { channel, mode, n });
            }
        }
        let refs: Vec<&[Field]> = modes.iter().map(|v| v.as_slice()).collect();
        Ok(Self::build(bench, &refs))
    }

    fn build(bench: &Bench, modes: &[&[Field]]) -> Self {
        let grid = *bench.grid();
        let n = grid.n;
        let lambda0_m = bench.params().lambda0_nm * 1e-9;
        // The support: where any channel's flat-DM pupil field is non-zero
        // (the entrance pupil; the aberrations do not change it).
        let support: Vec<usize> = (0..n * n)
            .filter(|&k| {
                bench
                    .channels()
                    .iter()
                    .any(|c| c.pupil_field.data.as_slice()[k] != C64::new(0.0, 0.0))
            })
            .collect();
        let mut runs: Vec<(usize, usize)> = Vec::new();
        for &k in &support {
            match runs.last_mut() {
                Some((start, len)) if *start + *len == k => *len += 1,
                _ => runs.push((k, 1)),
            }
        }
        // Column-major: k = col·n + row.
        let x = support.iter().map(|&k| grid.x(k / n)).collect();
        let y = support.iter().map(|&k| grid.y(k % n)).collect();
        let da = grid.area();
        let channels = bench
            .channels()
            .iter()
            .zip(modes)
            .map(|(ch, list)| {
                let e0 = ch.pupil_field.data.as_slice();
                let mut re = Vec::with_capacity(list.len() * support.len());
                let mut im = Vec::with_capacity(list.len() * support.len());
                for m in list.iter() {
                    let md = m.data.as_slice();
                    for &k in &support {
                        let w = md[k].conj() * e0[k] * da;
                        re.push(w.re);
                        im.push(w.im);
                    }
                }
                Projection {
                    wavelength_m: ch.wavelength_m,
                    scale: ch.scale,
                    n_modes: list.len(),
                    n_support: support.len(),
                    re,
                    im,
                }
            })
            .collect();
        FiberFloor {
            n,
            lambda0_m,
            support,
            runs,
            x,
            y,
            channels,
        }
    }

    /// Number of pupil samples in the support.
    pub fn n_support(&self) -> usize {
        self.support.len()
    }

    /// The per-wavelength projections, in the bench's channel order.
    pub fn channels(&self) -> &[Projection] {
        &self.channels
    }

    /// The mode values x_m [√power] of channel `c` for DM surface `surface`
    /// [m] (an n×n map on the pupil grid) and tip-tilt `tip_tilt` [λ0/D];
    /// `None` if `c` is not a channel or the surface is not n×n.
    pub fn channel_values(
        &self,
        c: usize,
        surface: &DMatrix<f64>,
        tip_tilt: [f64; 2],
    ) -> Option<Vec<C64>> {
        let p = self.channels.get(c)?;
        let s = self.on_support(surface)?;
        Some(self.evaluate(p, &s, tip_tilt))
    }

    /// The mode values of every channel (outer: channel, inner: mode) for
    /// DM surface `surface` [m] and tip-tilt `tip_tilt` [λ0/D]; empty if the
    /// surface is not n×n.
    pub fn values(&self, surface: &DMatrix<f64>, tip_tilt: [f64; 2]) -> Vec<Vec<C64>> {
        let Some(s) = self.on_support(surface) else {
            return Vec::new();
        };
        self.channels
            .iter()
            .map(|p| self.evaluate(p, &s, tip_tilt))
            .collect()
    }

    /// The surface [m] on the support (support order); `None` if it is not
    /// n×n.
    fn on_support(&self, surface: &DMatrix<f64>) -> Option<Vec<f64>> {
        if surface.shape() != (self.n, self.n) {
            return None;
        }
        let s = surface.as_slice();
        let mut out = Vec::with_capacity(self.support.len());
        for &(k, len) in &self.runs {
            out.extend_from_slice(&s[k..k + len]);
        }
        Some(out)
    }

    /// The mode values of projection `p` for the surface `s` [m] on the
    /// support. The kernel is chosen once per CPU (the same CPU always
    /// takes the same path, so equal inputs give equal bits): AVX2 with FMA
    /// (fused multiply-adds), else AVX2, else the generic build (these two
    /// give the same bits).
    fn evaluate(&self, p: &Projection, s: &[f64], tip_tilt: [f64; 2]) -> Vec<C64> {
        let mut acc = vec![C64::new(0.0, 0.0); p.n_modes];
        let block = Block {
            floor: self,
            p,
            s,
            tip_tilt,
        };
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::is_x86_feature_detected;
            if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
                // SAFETY: the CPU has AVX2 and FMA (checked just above).
                unsafe { block.run_fma(&mut acc) };
                return acc;
            }
            if is_x86_feature_detected!("avx2") {
                // SAFETY: the CPU has AVX2 (checked just above).
                unsafe { block.run_avx2(&mut acc) };
                return acc;
            }
        }
        block.run::<Separate>(&mut acc);
        acc
    }

    /// The phasor e^{iθ} of channel `c` on the support (as
    /// [`FiberFloor::channel_values`] forms it, for tests of [`Projection`]).
    pub fn phasor(&self, c: usize, surface: &DMatrix<f64>, tip_tilt: [f64; 2]) -> DVector<C64> {
        let Some(p) = self.channels.get(c) else {
            return DVector::zeros(0);
        };
        let k = 4.0 * std::f64::consts::PI / p.wavelength_m;
        let kt = 2.0 * std::f64::consts::PI * p.scale;
        DVector::from_fn(self.support.len(), |j, _| {
            let t = k * surface.as_slice()[self.support[j]]
                + kt * (tip_tilt[0] * self.x[j] + tip_tilt[1] * self.y[j]);
            C64::from_polar(1.0, t)
        })
    }

    /// λ0 [m] of the bench the floor was built from.
    pub fn lambda0_m(&self) -> f64 {
        self.lambda0_m
    }
}

/// The vortex of the other circular polarization: `bench`'s vortex with
/// the opposite charge −l (same sampling, same grid).
pub fn opposite_vortex(bench: &Bench) -> Vortex {
    let mut vp = bench.params().coronagraph.vortex.clone();
    vp.charge = -vp.charge;
    Vortex::new(&vp, *bench.grid())
}

/// The pupil-plane modes of a bench's fibxels with the lab's two limits,
/// per wavelength channel: with vortex leakage ε (the intensity fraction
/// that a retardance error passes unmodulated, so the Lyot field is
/// √(1−ε) V E + √ε E), fibxel f is ⟨b_f, √(1−ε) V E + √ε E⟩ = ⟨√(1−ε) Vᴴ
/// b_f + √ε b_f, E⟩ with b_f its Lyot mode. Per channel: the modes of every
/// fiber through `bench`'s vortex V_l, then, when `opposite` is given (the
/// other circular polarization's V_−l, [`opposite_vortex`]), every fiber's
/// through it. With ε = 0 the first modes are the bench's own
/// [`crate::Channel::pupil_modes`], unchanged.
pub fn polarized_modes(bench: &Bench, opposite: Option<&Vortex>, leakage: f64) -> Vec<Vec<Field>> {
    polarized_modes_of(bench, opposite, leakage, None)
}

/// [`polarized_modes`] for fibers whose Lyot modes are `moved` (per
/// channel, one per fiber: e.g. a fiber moved by a drift) instead of the
/// bench's own; their first-polarization pupil-plane modes are then V_lᴴ b
/// through `bench`'s vortex. `None`: the bench's own, as [`polarized_modes`].
pub fn polarized_modes_of(
    bench: &Bench,
    opposite: Option<&Vortex>,
    leakage: f64,
    moved: Option<&[Vec<Field>]>,
) -> Vec<Vec<Field>> {
    let (a, b) = ((1.0 - leakage).sqrt(), leakage.sqrt());
    let leaky = |mut m: Field, lyot: &Field| {
        if leakage > 0.0 {
            m.data.zip_apply(&lyot.data, |v, l| *v = *v * a + l * b);
        }
        m
    };
    bench
        .channels()
        .iter()
        .enumerate()
        .map(|(c, ch)| {
            let (pupil, lyot): (Vec<Field>, &[Field]) = match moved {
                Some(m) => (
                    m[c].iter().map(|l| bench.vortex().adjoint(l)).collect(),
                    &m[c],
                ),
                None => (ch.pupil_modes.clone(), &ch.lyot_modes),
            };
            let plus = pupil.into_iter().zip(lyot).map(|(m, l)| leaky(m, l));
            let minus = opposite
                .into_iter()
                .flat_map(|v| lyot.iter().map(move |l| leaky(v.adjoint(l), l)));
            plus.chain(minus).collect()
        })
        .collect()
}

/// One channel's evaluation: phases, phasor and sums, block by block.
struct Block<'a> {
    floor: &'a FiberFloor,
    p: &'a Projection,
    /// The surface [m] on the support (support order).
    s: &'a [f64],
    tip_tilt: [f64; 2],
}

impl Block<'_> {
    /// Adds the mode values to `acc` (one entry per mode).
    #[inline(always)]
    fn run<M: MulAdd>(&self, acc: &mut [C64]) {
        let (floor, p) = (self.floor, self.p);
        let k = 4.0 * std::f64::consts::PI / p.wavelength_m;
        let kt = 2.0 * std::f64::consts::PI * p.scale;
        let [tip, tilt] = self.tip_tilt;
        let tilted = self.tip_tilt != [0.0, 0.0];
        let (mut theta, mut sin, mut cos) = ([0.0; BLOCK], [0.0; BLOCK], [0.0; BLOCK]);
        for j0 in (0..floor.support.len()).step_by(BLOCK) {
            let len = BLOCK.min(floor.support.len() - j0);
            for (t, s) in theta.iter_mut().zip(&self.s[j0..j0 + len]) {
                *t = k * s;
            }
            if tilted {
                let (xs, ys) = (&floor.x[j0..j0 + len], &floor.y[j0..j0 + len]);
                for ((t, x), y) in theta.iter_mut().zip(xs).zip(ys) {
                    *t += kt * (tip * x + tilt * y);
                }
            }
            sin_cos_into_with::<M>(&theta[..len], &mut sin[..len], &mut cos[..len]);
            p.accumulate::<M>(j0, &cos[..len], &sin[..len], acc);
        }
    }

    /// [`Block::run`] compiled for AVX2 (the same operations, four lanes:
    /// the same result to the last bit, as no multiply-add is fused).
    ///
    /// # Safety
    /// The CPU must support AVX2.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn run_avx2(&self, acc: &mut [C64]) {
        self.run::<Separate>(acc)
    }

    /// [`Block::run`] compiled for AVX2 and FMA, with fused multiply-adds
    /// (within rounding of the other builds, not the same bits).
    ///
    /// # Safety
    /// The CPU must support AVX2 and FMA.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn run_fma(&self, acc: &mut [C64]) {
        self.run::<crate::phasor::Fused>(acc)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::operator::dot_test;
    use crate::rng::SeededRng;

    fn random(n_modes: usize, n_support: usize) -> Projection {
        let mut rng = SeededRng::new(21);
        let len = n_modes * n_support;
        Projection {
            wavelength_m: 635e-9,
            scale: 1.0,
            n_modes,
            n_support,
            re: (0..len).map(|_| rng.normal()).collect(),
            im: (0..len).map(|_| rng.normal()).collect(),
        }
    }

    #[test]
    fn projection_dot_product_test() {
        let p = random(3, 1001);
        let mut rng = SeededRng::new(22);
        let x = rng.complex_vector(p.n_support());
        let y = rng.complex_vector(p.n_modes());
        assert!(dot_test(&p, &x, &y) < 1e-12);
    }

    /// The blocked sum (four lanes and a tail), with separate and with
    /// fused multiply-adds, equals the projection.
    #[test]
    fn blocked_sum_is_the_projection() {
        blocked_sum::<Separate>();
        blocked_sum::<crate::phasor::Fused>();
    }

    fn blocked_sum<M: MulAdd>() {
        let p = random(2, 1031);
        let t: Vec<f64> = (0..1031).map(|j| 0.01 * j as f64).collect();
        let (cos, sin): (Vec<f64>, Vec<f64>) = t.iter().map(|t| (t.cos(), t.sin())).unzip();
        let mut acc = vec![C64::new(0.0, 0.0); 2];
        for j0 in (0..1031).step_by(BLOCK) {
            let end = (j0 + BLOCK).min(1031);
            p.accumulate::<M>(j0, &cos[j0..end], &sin[j0..end], &mut acc);
        }
        let phasor = DVector::from_fn(1031, |j, _| C64::new(cos[j], sin[j]));
        let want = p.forward(&phasor);
        for (g, w) in acc.iter().zip(want.iter()) {
            assert!((g - w).norm() <= 1e-12 * w.norm(), "{g} vs {w}");
        }
    }
}
