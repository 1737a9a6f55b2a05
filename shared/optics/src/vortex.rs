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

use crate::fft2::{Fft2, bin_frequency};
use crate::grid::{C64, Field, Grid};
use crate::mft::Mft;
use crate::operator::LinearOperator;
use nalgebra::DMatrix;
use rustfft::FftDirection;
use serde::{Deserialize, Serialize};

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

/// The vortex coronagraph's focal-plane mask as an operator from the pupil
/// field to the Lyot-plane field (before the Lyot stop), both on the pupil grid.
#[derive(Clone, Debug)]
pub struct Vortex {
    grid: Grid,
    pad: usize,
    fwd: Fft2,
    inv: Fft2,
    mask0: DMatrix<C64>,
    levels: Vec<Level>,
}

impl Vortex {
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
        Vortex {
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
            .map(|l| 2.0 * l.mft.flops() + 6.0 * (l.mft.output().n as f64).powi(2))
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

impl LinearOperator for Vortex {
    type Domain = Field;
    type Range = Field;

    fn forward(&self, e: &Field) -> Field {
        self.apply(e, false)
    }

    fn adjoint(&self, e: &Field) -> Field {
        self.apply(e, true)
    }
}
