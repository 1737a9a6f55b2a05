//! Matrix Fourier transforms between a pupil-like plane and a focal plane.
//!
//! The focal field of a pupil field E(x, y) (x, y in D) at focal coordinates
//! ξ, η (in λ0/D) observed at wavelength λ is
//!
//! E_f(ξ, η) = s ∫ E(x, y) exp(−2πi s (xξ + yη)) dx dy,  s = λ0/λ,
//!
//! which conserves energy: ∫|E_f|² dξ dη = ∫|E|² dx dy. Discretised on two
//! free grids it is two dense products, E_f = s·dA·K_y E K_xᵀ, so the focal
//! window and its sampling are free choices (Soummer et al. 2007). The
//! adjoint with respect to the area-weighted inner products of both planes is
//! the inverse transform, E = s·dA_f·K_yᴴ E_f conj(K_x).

use crate::grid::{C64, Field, Grid};
use crate::operator::LinearOperator;
use nalgebra::DMatrix;

/// A complex matrix held as separate real and imaginary parts, so products use
/// the optimised real `dgemm` of nalgebra four times.
#[derive(Clone, Debug)]
pub struct SplitMatrix {
    /// Real part.
    pub re: DMatrix<f64>,
    /// Imaginary part.
    pub im: DMatrix<f64>,
}

impl SplitMatrix {
    /// Split a complex matrix.
    pub fn from_complex(m: &DMatrix<C64>) -> Self {
        SplitMatrix {
            re: m.map(|v| v.re),
            im: m.map(|v| v.im),
        }
    }

    /// Recombine into a complex matrix.
    pub fn to_complex(&self) -> DMatrix<C64> {
        self.re.zip_map(&self.im, C64::new)
    }

    /// Complex product self · other.
    pub fn mul(&self, other: &SplitMatrix) -> SplitMatrix {
        let (r, c) = (self.re.nrows(), other.re.ncols());
        let mut re = DMatrix::zeros(r, c);
        let mut im = DMatrix::zeros(r, c);
        re.gemm(1.0, &self.re, &other.re, 0.0);
        re.gemm(-1.0, &self.im, &other.im, 1.0);
        im.gemm(1.0, &self.re, &other.im, 0.0);
        im.gemm(1.0, &self.im, &other.re, 1.0);
        SplitMatrix { re, im }
    }

    /// Complex conjugate transpose.
    pub fn adjoint(&self) -> SplitMatrix {
        SplitMatrix {
            re: self.re.transpose(),
            im: -self.im.transpose(),
        }
    }

    /// Transpose (no conjugation).
    pub fn transpose(&self) -> SplitMatrix {
        SplitMatrix {
            re: self.re.transpose(),
            im: self.im.transpose(),
        }
    }

    /// Complex conjugate.
    pub fn conj(&self) -> SplitMatrix {
        SplitMatrix {
            re: self.re.clone(),
            im: -&self.im,
        }
    }
}

/// 1-D kernel K[i, j] = exp(−2πi s u_i x_j) between output coordinates u and
/// input coordinates x.
fn kernel(out: &[f64], inp: &[f64], s: f64) -> SplitMatrix {
    let tau = 2.0 * std::f64::consts::PI * s;
    let ph = DMatrix::from_fn(out.len(), inp.len(), |i, j| -tau * out[i] * inp[j]);
    SplitMatrix {
        re: ph.map(f64::cos),
        im: ph.map(f64::sin),
    }
}

/// Matrix Fourier transform from grid `input` (pupil-like, units D) to grid
/// `output` (focal, units λ0/D) at scale s = λ0/λ; see the module doc.
#[derive(Clone, Debug)]
pub struct Mft {
    input: Grid,
    output: Grid,
    scale: f64,
    ky: SplitMatrix,
    kx_t: SplitMatrix,
    ky_h: SplitMatrix,
    kx_c: SplitMatrix,
}

impl Mft {
    /// Transform from `input` to `output` for light of wavelength λ with
    /// `scale` = λ0/λ (1 when the focal grid is in λ/D of that wavelength).
    pub fn new(input: Grid, output: Grid, scale: f64) -> Self {
        let ky = kernel(&output.ys(), &input.ys(), scale);
        let kx = kernel(&output.xs(), &input.xs(), scale);
        Mft {
            input,
            output,
            scale,
            ky_h: ky.adjoint(),
            kx_t: kx.transpose(),
            kx_c: kx.conj(),
            ky,
        }
    }

    /// Input (pupil-like) grid.
    pub fn input(&self) -> &Grid {
        &self.input
    }

    /// Output (focal) grid.
    pub fn output(&self) -> &Grid {
        &self.output
    }

    /// The wavelength scale s = λ0/λ.
    pub fn scale(&self) -> f64 {
        self.scale
    }

    /// Real floating-point operations of one forward or adjoint application
    /// (four real gemms per complex product, two products).
    pub fn flops(&self) -> f64 {
        let (n, m) = (self.input.n as f64, self.output.n as f64);
        // E·Kxᵀ: n×n by n×m, then Ky·T: m×n by n×m; 4 real products of 2 flop/MAC.
        8.0 * (n * n * m + m * n * m)
    }
}

impl LinearOperator for Mft {
    type Domain = Field;
    type Range = Field;

    fn forward(&self, x: &Field) -> Field {
        debug_assert_eq!(x.grid, self.input);
        let e = SplitMatrix::from_complex(&x.data);
        let t = e.mul(&self.kx_t);
        let mut y = self.ky.mul(&t);
        let c = self.scale * self.input.area();
        y.re *= c;
        y.im *= c;
        Field {
            grid: self.output,
            data: y.to_complex(),
        }
    }

    fn adjoint(&self, y: &Field) -> Field {
        debug_assert_eq!(y.grid, self.output);
        let e = SplitMatrix::from_complex(&y.data);
        let t = e.mul(&self.kx_c);
        let mut x = self.ky_h.mul(&t);
        let c = self.scale * self.output.area();
        x.re *= c;
        x.im *= c;
        Field {
            grid: self.input,
            data: x.to_complex(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::operator::dot_test;
    use crate::rng::SeededRng;

    fn random_field(grid: Grid, seed: u64) -> Field {
        let mut rng = SeededRng::new(seed);
        grid.field(|_, _| C64::new(rng.normal(), rng.normal()))
    }

    #[test]
    fn dot_product_test() {
        for &(n, m, s, c) in &[
            (32, 20, 1.0, 0.0),
            (24, 33, 635.0 / 600.0, 4.0),
            (16, 16, 0.9, -2.5),
        ] {
            let inp = Grid::pupil(n);
            let out = Grid::centered_at(m, 0.37, c, 0.5 * c);
            let mft = Mft::new(inp, out, s);
            let rel = dot_test(&mft, &random_field(inp, 1), &random_field(out, 2));
            assert!(rel < 1e-10, "dot test {rel:e} for n={n} m={m}");
        }
    }

    /// A full-period focal window (M ≥ N samples spanning 1/dx) makes the
    /// MFT a DFT: Parseval holds to rounding and the adjoint inverts it.
    #[test]
    fn energy_conserved_on_full_period_window() {
        for &(n, m) in &[(32usize, 32usize), (32, 64), (48, 96)] {
            let inp = Grid::pupil(n);
            let period = 1.0 / inp.dx;
            let out = Grid::centered(m, period / m as f64);
            let mft = Mft::new(inp, out, 1.0);
            let e = random_field(inp, 3);
            let f = mft.forward(&e);
            let rel = (f.power() - e.power()).abs() / e.power();
            assert!(rel < 1e-9, "Parseval error {rel:e} (n={n}, m={m})");
            let back = mft.adjoint(&f);
            let err = (&back.data - &e.data).norm() / e.data.norm();
            assert!(err < 1e-9, "inverse error {err:e}");
        }
    }
}
