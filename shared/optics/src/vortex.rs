//! The charge-l vortex focal-plane mask, pupil → Lyot plane.
//!
//! The mask exp(i l θ) is scale invariant, so in λ/D units of each wavelength
//! it is the same operator for all λ. Its phase is singular at the centre, so
//! the focal plane is sampled by a multi-resolution MFT (the method of FALCO
//! and HCIPy, written anew here):
//!
//! * level 0: a zero-padded FFT over the whole periodic focal plane (sampling
//!   1/`fft_pad` λ/D) with the mask multiplied by (1 − w₁);
//! * levels i = 1..L: an MFT onto a window of `window_samples` samples with
//!   sampling `level_scaling` times finer than the level before, mask
//!   multiplied by wᵢ (1 − wᵢ₊₁) (the last level keeps wᴸ alone);
//!
//! where wᵢ is a radial Tukey window that is 1 inside half its radius and
//! falls to 0 with a cosine taper at the edge of level i's window. The windows
//! form a partition of unity, so the levels sum to the whole mask, each level
//! sampling its annulus finely enough. Every level is A_iᴴ diag(M_i) A_i, so
//! the adjoint is the same computation with the conjugate masks.
//!
//! [`VortexLevels`] computes the levels one by one. Each level is a
//! convolution in the pupil plane (A_i is a Fourier transform on a uniform
//! grid), so their sum is one convolution kernel; [`Vortex`], the operator
//! the bench uses, is built from [`VortexLevels`] once and applies that
//! kernel by FFTs of twice the pupil samples. Its cost (≈ 0.4 ms at N = 128,
//! ≈ 2 ms at N = 256, one core) is the same for any sampling; only the build
//! grows with it (`examples/vortex_sampling.rs` measures accuracy against
//! cost).

use crate::fft2::{Fft2, bin_frequency};
use crate::grid::{C64, Field, Grid};
use crate::mft::Mft;
use crate::operator::LinearOperator;
use nalgebra::DMatrix;
use rustfft::{Fft, FftDirection, FftPlanner};
use serde::{Deserialize, Serialize};
use std::sync::{Arc, Mutex};

/// Vortex mask and numerical sampling (the `[optics.coronagraph]` table's
/// mask part).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VortexParams {
    /// Topological charge l (even charges null an on-axis circular pupil).
    pub charge: i32,
    /// Zero-padding factor of the level-0 FFT (its sampling is 1/fft_pad λ/D).
    #[serde(default = "default_fft_pad")]
    pub fft_pad: usize,
    /// Number of refined MFT levels around the singularity.
    #[serde(default = "default_levels")]
    pub levels: usize,
    /// Samples across each refined level's window (even).
    #[serde(default = "default_window_samples")]
    pub window_samples: usize,
    /// Sampling refinement factor between successive levels.
    #[serde(default = "default_level_scaling")]
    pub level_scaling: f64,
}

fn default_fft_pad() -> usize {
    4
}
fn default_levels() -> usize {
    4
}
fn default_window_samples() -> usize {
    128
}
fn default_level_scaling() -> f64 {
    4.0
}

impl VortexParams {
    /// A charge-`charge` vortex with the default sampling.
    pub fn with_charge(charge: i32) -> Self {
        VortexParams {
            charge,
            fft_pad: default_fft_pad(),
            levels: default_levels(),
            window_samples: default_window_samples(),
            level_scaling: default_level_scaling(),
        }
    }
}

/// Radial Tukey window: 1 for r ≤ a, cosine taper to 0 at r = b.
fn tukey(r: f64, a: f64, b: f64) -> f64 {
    if r <= a {
        1.0
    } else if r >= b {
        0.0
    } else {
        0.5 * (1.0 + (std::f64::consts::PI * (r - a) / (b - a)).cos())
    }
}

/// The vortex phase exp(i l θ) at (ξ, η); 0 at the exact centre.
fn vortex_phase(charge: i32, x: f64, y: f64) -> C64 {
    if x == 0.0 && y == 0.0 {
        return C64::new(0.0, 0.0);
    }
    C64::from_polar(1.0, charge as f64 * y.atan2(x))
}

#[derive(Clone, Debug)]
struct Level {
    mft: Mft,
    mask: DMatrix<C64>,
}

/// The multi-resolution vortex computed directly, level by level (the
/// module doc): the reference [`Vortex`] is built from and tested against,
/// and the cost model of the sampling study (`examples/vortex_sampling.rs`).
#[derive(Clone, Debug)]
pub struct VortexLevels {
    grid: Grid,
    pad: usize,
    fwd: Fft2,
    inv: Fft2,
    mask0: DMatrix<C64>,
    levels: Vec<Level>,
}

impl VortexLevels {
    /// Build the operator for pupil grid `grid` (units D, sampled across D).
    pub fn new(params: &VortexParams, grid: Grid) -> Self {
        let n = grid.n;
        let pad = params.fft_pad * n;
        let d0 = 1.0 / (pad as f64 * grid.dx);
        let m = params.window_samples;
        let level_grid = |i: usize| Grid::centered(m, d0 / params.level_scaling.powi(i as i32));
        // Window of level i (i ≥ 1): falls to zero just inside its grid.
        let window = |i: usize, r: f64| -> f64 {
            if i == 0 || i > params.levels {
                return if i == 0 { 1.0 } else { 0.0 };
            }
            let g = level_grid(i);
            let b = (m as f64 / 2.0 - 1.0) * g.dx;
            tukey(r, 0.5 * b, b)
        };
        let freq = |k: usize| bin_frequency(k, pad, d0);
        let mask0 = DMatrix::from_fn(pad, pad, |i, j| {
            let (x, y) = (freq(j), freq(i));
            let r = x.hypot(y);
            vortex_phase(params.charge, x, y) * (1.0 - window(1, r))
        });
        let levels = (1..=params.levels)
            .map(|i| {
                let g = level_grid(i);
                let mask = DMatrix::from_fn(m, m, |row, col| {
                    let (x, y) = (g.x(col), g.y(row));
                    let r = x.hypot(y);
                    vortex_phase(params.charge, x, y) * window(i, r) * (1.0 - window(i + 1, r))
                });
                Level {
                    mft: Mft::new(grid, g, 1.0),
                    mask,
                }
            })
            .collect();
        VortexLevels {
            grid,
            pad,
            fwd: Fft2::new(pad, FftDirection::Forward),
            inv: Fft2::new(pad, FftDirection::Inverse),
            mask0,
            levels,
        }
    }

    /// Real floating-point operations of one application (FFT counted as
    /// 5 P² log2 P per 2-D pass over the rows/columns actually transformed).
    pub fn flops(&self) -> f64 {
        let (n, p) = (self.grid.n as f64, self.pad as f64);
        let fft_1d = 5.0 * p * p.log2();
        // Forward: n columns + p rows; inverse: p columns + n rows.
        let ffts = fft_1d * (n + p + p + n);
        let mask = 6.0 * p * p;
        let lv: f64 = self
            .levels
            .iter()
            .map(|l| {
                l.mft.flops() + l.mft.adjoint_flops() + 6.0 * (l.mft.output().n as f64).powi(2)
            })
            .sum();
        ffts + mask + lv
    }

    fn apply(&self, e: &Field, conj: bool) -> Field {
        let n = self.grid.n;
        let p = self.pad;
        let mut big = DMatrix::<C64>::zeros(p, p);
        big.view_mut((0, 0), (n, n)).copy_from(&e.data);
        self.fwd.process_partial(&mut big, 0..n, 0..p);
        if conj {
            big.zip_apply(&self.mask0, |v, m| *v *= m.conj());
        } else {
            big.component_mul_assign(&self.mask0);
        }
        self.inv.process_partial(&mut big, 0..p, 0..n);
        let norm = 1.0 / (p as f64 * p as f64);
        let mut out = Field {
            grid: self.grid,
            data: big.view((0, 0), (n, n)).map(|v| v * norm),
        };
        for level in &self.levels {
            let mut f = level.mft.forward(e);
            if conj {
                f.data.zip_apply(&level.mask, |v, m| *v *= m.conj());
            } else {
                f.data.component_mul_assign(&level.mask);
            }
            out.data += level.mft.adjoint(&f).data;
        }
        out
    }
}

/// The operator of a type whose `apply(e, conj)` applies the masks
/// (`conj = false`) or their conjugates, which is the adjoint (module doc).
macro_rules! masked_operator {
    ($t:ty) => {
        impl LinearOperator for $t {
            type Domain = Field;
            type Range = Field;

            fn forward(&self, e: &Field) -> Field {
                self.apply(e, false)
            }

            fn adjoint(&self, e: &Field) -> Field {
                self.apply(e, true)
            }
        }
    };
}

masked_operator!(VortexLevels);

/// Rows of the Q × Q spectrum transformed at a time (a block of Q = 512 is
/// 64 KiB: it stays in L2 between the forward and inverse row FFTs).
const ROW_BLOCK: usize = 8;

/// Padding of the column pass's leading dimension: a stride of Q complex
/// values (a power of two) would map a row's N samples onto a few cache sets.
const COL_PAD: usize = 8;

/// Scratch of one application of [`Vortex`]: the column pass (N columns of
/// Q samples), a block of the row pass and rustfft's scratch.
struct Workspace {
    cols: Vec<C64>,
    rows: Vec<C64>,
    fft: Vec<C64>,
}

/// The vortex coronagraph's focal-plane mask as an operator from the pupil
/// field to the Lyot-plane field (before the Lyot stop), both on the pupil grid.
///
/// Every level of the multi-resolution sampling is Aᴴ diag(M) A with A a
/// Fourier transform on a uniform grid, so the whole operator is a discrete
/// convolution, (V E)(x) = Σ_x' k(x − x') E(x'), with a kernel k on the
/// (2N − 1)² pupil-sample offsets. It is built once from [`VortexLevels`]
/// (four unit impulses at the grid's corners give k over all four quadrants
/// of offsets) and applied as a linear convolution by FFTs of Q = 2N: the
/// input's N columns, then Q rows, the transfer function K̂ = FFT(k)/Q², then
/// the inverse on Q rows and on the N output columns. The cost no longer
/// depends on the sampling (only the build does); the result equals
/// [`VortexLevels`] to rounding. The adjoint is the same convolution with
/// conj(K̂).
pub struct Vortex {
    grid: Grid,
    q: usize,
    fwd: Arc<dyn Fft<f64>>,
    inv: Arc<dyn Fft<f64>>,
    /// K̂ on the Q × Q frequency grid, row-major `[fy·Q + fx]`, including 1/Q².
    transfer: Vec<C64>,
    scratch_len: usize,
    pool: Mutex<Vec<Workspace>>,
}

impl Clone for Vortex {
    fn clone(&self) -> Self {
        Vortex {
            grid: self.grid,
            q: self.q,
            fwd: Arc::clone(&self.fwd),
            inv: Arc::clone(&self.inv),
            transfer: self.transfer.clone(),
            scratch_len: self.scratch_len,
            pool: Mutex::new(Vec::new()),
        }
    }
}

impl std::fmt::Debug for Vortex {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "Vortex(N = {}, convolution by FFTs of {}²)",
            self.grid.n, self.q
        )
    }
}

/// Transpose the first `cols` columns of the row-major `rows × stride` array
/// `src` into the column-major `dst` (column c at `dst[c·rows ..]`), in tiles.
fn transpose_into(src: &[C64], stride: usize, rows: usize, cols: usize, dst: &mut [C64]) {
    const T: usize = 8;
    for r0 in (0..rows).step_by(T) {
        for c0 in (0..cols).step_by(T) {
            for r in r0..(r0 + T).min(rows) {
                let line = &src[r * stride..r * stride + cols];
                for c in c0..(c0 + T).min(cols) {
                    dst[c * rows + r] = line[c];
                }
            }
        }
    }
}

impl Vortex {
    /// Build the operator for pupil grid `grid` (units D, sampled across D)
    /// with the sampling of `params`.
    pub fn new(params: &VortexParams, grid: Grid) -> Self {
        Self::from_levels(&VortexLevels::new(params, grid))
    }

    /// The convolution equal to the multi-resolution operator `levels`.
    pub fn from_levels(levels: &VortexLevels) -> Self {
        let grid = levels.grid;
        let n = grid.n;
        let q = 2 * n;
        // Kernel on the Q × Q periodic offset grid (offset d at d mod Q; the
        // offset ±N is never used and stays 0). An impulse at (r0, c0) gives
        // k(r − r0, c − c0) at every output sample (r, c).
        let mut k = vec![C64::new(0.0, 0.0); q * q];
        let corners = [(0, 0), (0, n - 1), (n - 1, 0), (n - 1, n - 1)];
        // The four responses are independent: one per core.
        let responses = crate::par::map(&corners, |&(r0, c0)| {
            let mut delta = Field::zeros(grid);
            delta.data[(r0, c0)] = C64::new(1.0, 0.0);
            levels.forward(&delta)
        });
        for (&(r0, c0), out) in corners.iter().zip(&responses) {
            for c in 0..n {
                for r in 0..n {
                    let dr = (r + q - r0) % q;
                    let dc = (c + q - c0) % q;
                    k[dr * q + dc] = out.data[(r, c)];
                }
            }
        }
        let mut planner = FftPlanner::new();
        let fwd = planner.plan_fft_forward(q);
        let inv = planner.plan_fft_inverse(q);
        let scratch_len = fwd
            .get_inplace_scratch_len()
            .max(inv.get_inplace_scratch_len());
        let mut scratch = vec![C64::new(0.0, 0.0); scratch_len];
        // 2-D FFT of k: rows (contiguous), then columns through a transpose.
        fwd.process_with_scratch(&mut k, &mut scratch);
        let mut t = vec![C64::new(0.0, 0.0); q * q];
        transpose_into(&k, q, q, q, &mut t);
        fwd.process_with_scratch(&mut t, &mut scratch);
        let norm = 1.0 / (q as f64 * q as f64);
        // t is column-major in (fy, fx): t[fx·Q + fy]; store row-major.
        let mut transfer = vec![C64::new(0.0, 0.0); q * q];
        transpose_into(&t, q, q, q, &mut transfer);
        for v in &mut transfer {
            *v *= norm;
        }
        Vortex {
            grid,
            q,
            fwd,
            inv,
            transfer,
            scratch_len,
            pool: Mutex::new(Vec::new()),
        }
    }

    /// Real floating-point operations of one application (5 Q log2 Q per
    /// Q-point FFT: N + Q forward and Q + N inverse, and the Q² products).
    pub fn flops(&self) -> f64 {
        let (n, q) = (self.grid.n as f64, self.q as f64);
        5.0 * q * q.log2() * (2.0 * n + 2.0 * q) + 6.0 * q * q
    }

    fn workspace(&self) -> Workspace {
        let popped = self
            .pool
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
            .pop();
        popped.unwrap_or_else(|| {
            let zero = C64::new(0.0, 0.0);
            Workspace {
                cols: vec![zero; (self.q + COL_PAD) * self.grid.n],
                rows: vec![zero; ROW_BLOCK * self.q],
                fft: vec![zero; self.scratch_len],
            }
        })
    }

    fn apply(&self, e: &Field, conj: bool) -> Field {
        let (n, q) = (self.grid.n, self.q);
        let ld = q + COL_PAD;
        let zero = C64::new(0.0, 0.0);
        let mut ws = self.workspace();
        let Workspace { cols, rows, fft } = &mut ws;
        // Columns: the N input columns zero-padded to Q, transformed along y.
        let input = e.data.as_slice();
        for c in 0..n {
            let col = &mut cols[c * ld..c * ld + q];
            col[..n].copy_from_slice(&input[c * n..(c + 1) * n]);
            col[n..].fill(zero);
            self.fwd.process_with_scratch(col, fft);
        }
        // Rows, a block at a time (the block stays in cache): N values
        // zero-padded to Q, transformed along x, times K̂, transformed back,
        // the first N written back where they came from.
        for r0 in (0..q).step_by(ROW_BLOCK) {
            let b = ROW_BLOCK.min(q - r0);
            let block = &mut rows[..b * q];
            for row in block.chunks_exact_mut(q) {
                row[n..].fill(zero);
            }
            for c in 0..n {
                let src = &cols[c * ld + r0..c * ld + r0 + b];
                for (i, v) in src.iter().enumerate() {
                    block[i * q + c] = *v;
                }
            }
            self.fwd.process_with_scratch(block, fft);
            let t = &self.transfer[r0 * q..(r0 + b) * q];
            if conj {
                block.iter_mut().zip(t).for_each(|(v, t)| *v *= t.conj());
            } else {
                block.iter_mut().zip(t).for_each(|(v, t)| *v *= t);
            }
            self.inv.process_with_scratch(block, fft);
            for c in 0..n {
                let dst = &mut cols[c * ld + r0..c * ld + r0 + b];
                for (i, v) in dst.iter_mut().enumerate() {
                    *v = block[i * q + c];
                }
            }
        }
        // The N output columns, transformed back along y and cropped.
        for c in 0..n {
            self.inv
                .process_with_scratch(&mut cols[c * ld..c * ld + q], fft);
        }
        let data = DMatrix::from_fn(n, n, |r, c| cols[c * ld + r]);
        self.pool
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
            .push(ws);
        Field {
            grid: self.grid,
            data,
        }
    }
}

masked_operator!(Vortex);

#[cfg(test)]
mod tests {
    use super::*;
    use crate::operator::dot_test;
    use crate::rng::SeededRng;

    fn random_field(grid: Grid, seed: u64) -> Field {
        let mut rng = SeededRng::new(seed);
        grid.field(|_, _| C64::new(rng.normal(), rng.normal()))
    }

    fn rel_diff(a: &Field, b: &Field) -> f64 {
        (&a.data - &b.data).norm() / b.data.norm()
    }

    /// The convolution equals the level-by-level operator, forward and
    /// adjoint, to 1e-12 (relative 2-norm) on random fields, for several
    /// samplings and sizes (the shipped one at N = 128, and an odd charge,
    /// whose kernel has no symmetry).
    #[test]
    fn convolution_equals_levels() {
        let cases = [
            (32, VortexParams::with_charge(4)),
            (128, VortexParams::with_charge(4)),
            (
                48,
                VortexParams {
                    charge: 3,
                    fft_pad: 2,
                    levels: 2,
                    window_samples: 40,
                    level_scaling: 3.0,
                },
            ),
        ];
        for (n, params) in cases {
            let grid = Grid::pupil(n);
            let levels = VortexLevels::new(&params, grid);
            let conv = Vortex::from_levels(&levels);
            let e = random_field(grid, 7);
            let fwd = rel_diff(&conv.forward(&e), &levels.forward(&e));
            let adj = rel_diff(&conv.adjoint(&e), &levels.adjoint(&e));
            eprintln!("n={n}: forward {fwd:.1e}, adjoint {adj:.1e}");
            assert!(fwd < 1e-12, "n={n}: forward differs by {fwd:e}");
            assert!(adj < 1e-12, "n={n}: adjoint differs by {adj:e}");
        }
    }

    /// ⟨V x, y⟩ = ⟨x, Vᴴ y⟩ to 1e-12 for both forms of the operator.
    #[test]
    fn dot_product_tests() {
        let grid = Grid::pupil(40);
        let levels = VortexLevels::new(&VortexParams::with_charge(4), grid);
        let conv = Vortex::from_levels(&levels);
        let (x, y) = (random_field(grid, 1), random_field(grid, 2));
        let rel = dot_test(&levels, &x, &y);
        assert!(rel < 1e-12, "levels: {rel:e}");
        let rel = dot_test(&conv, &x, &y);
        assert!(rel < 1e-12, "convolution: {rel:e}");
    }

    /// A workspace is reused: repeated and cloned applications give the
    /// same result bit for bit.
    #[test]
    fn workspace_reuse_is_exact() {
        let grid = Grid::pupil(24);
        let v = Vortex::new(&VortexParams::with_charge(4), grid);
        let e = random_field(grid, 3);
        let a = v.forward(&e);
        let _ = v.adjoint(&random_field(grid, 4));
        assert_eq!(a.data, v.forward(&e).data);
        assert_eq!(a.data, v.clone().forward(&e).data);
    }
}
