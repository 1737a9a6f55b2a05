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

/// The forward kernels of an input grid symmetric about its centre (even n,
/// x_{n−1−j} = −x_j), folded: the samples j and n−1−j share cos and flip
/// sin, so E·Kxᵀ = (E_j + E_{n−1−j})·C − i (E_j − E_{n−1−j})·S over j < n/2
/// (and the same along y): half the multiply-adds of the direct product.
/// Output samples at opposite coordinates (±u, as on a camera or a centred
/// window) share the same columns of C and S with the sign of S flipped, so
/// only one of each pair is computed: half again.
#[derive(Clone, Debug)]
struct Folded {
    /// cos(2π s u_k x_j), j < n/2, over the distinct |u_k| (n/2 × kx).
    cx: DMatrix<f64>,
    /// sin(2π s u_k x_j), j < n/2 (n/2 × kx).
    sx: DMatrix<f64>,
    /// Per output column b: its representative k and the sign of u_b / u_k.
    map_x: Vec<(usize, f64)>,
    /// cos(2π s v_k y_i), i < n/2, over the distinct |v_k| (ky × n/2).
    cy_t: DMatrix<f64>,
    /// sin(2π s v_k y_i), i < n/2 (ky × n/2).
    sy_t: DMatrix<f64>,
    /// Per output row a: its representative k and the sign of v_a / v_k.
    map_y: Vec<(usize, f64)>,
}

/// The distinct coordinates of `us` up to sign and, per sample, which one it
/// is with which sign (u_b = σ_b · reps[k_b], to 1e-12 of the spacing).
fn fold_coordinates(us: &[f64], tol: f64) -> (Vec<f64>, Vec<(usize, f64)>) {
    let mut reps: Vec<f64> = Vec::new();
    let map = us
        .iter()
        .map(|&u| match reps.iter().position(|&r| (r + u).abs() <= tol) {
            Some(k) if u != 0.0 => (k, -1.0),
            _ => {
                reps.push(u);
                (reps.len() - 1, 1.0)
            }
        })
        .collect();
    (reps, map)
}

impl Folded {
    /// The folded kernels, or `None` when `input` is not symmetric.
    fn new(input: &Grid, output: &Grid, scale: f64) -> Option<Self> {
        let n = input.n;
        let asym = (2.0 * input.x0 + (n as f64 - 1.0) * input.dx).abs()
            + (2.0 * input.y0 + (n as f64 - 1.0) * input.dx).abs();
        if !n.is_multiple_of(2) || n == 0 || asym > 1e-12 * input.dx {
            return None;
        }
        let h = n / 2;
        let tau = 2.0 * std::f64::consts::PI * scale;
        let (xs, ys) = (input.xs(), input.ys());
        let tol = 1e-12 * output.dx;
        let (us, map_x) = fold_coordinates(&output.xs(), tol);
        let (vs, map_y) = fold_coordinates(&output.ys(), tol);
        let ph_x = DMatrix::from_fn(h, us.len(), |j, b| tau * us[b] * xs[j]);
        let ph_y = DMatrix::from_fn(vs.len(), h, |a, i| tau * vs[a] * ys[i]);
        Some(Folded {
            cx: ph_x.map(f64::cos),
            sx: ph_x.map(f64::sin),
            map_x,
            cy_t: ph_y.map(f64::cos),
            sy_t: ph_y.map(f64::sin),
            map_y,
        })
    }

    /// Y = Ky X Kxᵀ (unscaled) for an n × n input, skipping the outermost
    /// row and column pairs that are zero (a stop's or pupil's support).
    /// Real and imaginary parts are stacked so that each step is two real
    /// gemms.
    fn apply(&self, x: &DMatrix<C64>) -> SplitMatrix {
        let n = x.nrows();
        let h = n / 2;
        let xs = x.as_slice();
        let col = |j: usize| &xs[j * n..(j + 1) * n];
        let is_zero = |v: &C64| v.re == 0.0 && v.im == 0.0;
        let col_zero = |j: usize| col(j).iter().all(is_zero);
        let row_zero = |i: usize| (0..n).all(|j| is_zero(&xs[j * n + i]));
        let tc = (0..h)
            .find(|&j| !(col_zero(j) && col_zero(n - 1 - j)))
            .unwrap_or(h);
        let tr = (0..h)
            .find(|&i| !(row_zero(i) && row_zero(n - 1 - i)))
            .unwrap_or(h);
        let (hc, rows, hr) = (h - tc, n - 2 * tr, h - tr);
        let (m_y, m_x) = (self.map_y.len(), self.map_x.len());
        // Step 1, along x: T = P·C − i M·S over the rows tr..n−tr, with P, M
        // the sums and differences of the column pairs, [re; im] stacked.
        let mut p = DMatrix::<f64>::zeros(2 * rows, hc);
        let mut m = DMatrix::<f64>::zeros(2 * rows, hc);
        for j in 0..hc {
            let (a, b) = (&col(tc + j)[tr..n - tr], &col(n - 1 - tc - j)[tr..n - tr]);
            let (pc, mc) = (p.column_mut(j), m.column_mut(j));
            let (pc, mc) = (pc.data.into_slice_mut(), mc.data.into_slice_mut());
            for i in 0..rows {
                let (u, v) = (a[i] + b[i], a[i] - b[i]);
                pc[i] = u.re;
                pc[rows + i] = u.im;
                mc[i] = v.re;
                mc[rows + i] = v.im;
            }
        }
        let mut pc = DMatrix::zeros(2 * rows, self.cx.ncols());
        let mut ms = DMatrix::zeros(2 * rows, self.sx.ncols());
        pc.gemm(1.0, &p, &self.cx.rows(tc, hc), 0.0);
        ms.gemm(1.0, &m, &self.sx.rows(tc, hc), 0.0);
        // T[:, b] = PC[:, k] − i σ MS[:, k]; then the row pairs' sums and
        // differences, [re | im] side by side: P₂, M₂ (hr × 2m_x).
        let mut p2 = DMatrix::<f64>::zeros(hr, 2 * m_x);
        let mut m2 = DMatrix::<f64>::zeros(hr, 2 * m_x);
        let mut t_re = vec![0.0; rows];
        let mut t_im = vec![0.0; rows];
        for (b, &(k, sg)) in self.map_x.iter().enumerate() {
            let (pk, mk) = (pc.column(k), ms.column(k));
            for i in 0..rows {
                t_re[i] = pk[i] + sg * mk[rows + i];
                t_im[i] = pk[rows + i] - sg * mk[i];
            }
            for i in 0..hr {
                let lo = rows - 1 - i;
                p2[(i, b)] = t_re[i] + t_re[lo];
                p2[(i, m_x + b)] = t_im[i] + t_im[lo];
                m2[(i, b)] = t_re[i] - t_re[lo];
                m2[(i, m_x + b)] = t_im[i] - t_im[lo];
            }
        }
        // Step 2, along y: Y = Cyᵀ·P₂ − i Syᵀ·M₂.
        let mut yc = DMatrix::zeros(self.cy_t.nrows(), 2 * m_x);
        let mut ys = DMatrix::zeros(self.sy_t.nrows(), 2 * m_x);
        yc.gemm(1.0, &self.cy_t.columns(tr, hr), &p2, 0.0);
        ys.gemm(1.0, &self.sy_t.columns(tr, hr), &m2, 0.0);
        let mut y = SplitMatrix {
            re: DMatrix::zeros(m_y, m_x),
            im: DMatrix::zeros(m_y, m_x),
        };
        for b in 0..m_x {
            for (a, &(k, sg)) in self.map_y.iter().enumerate() {
                y.re[(a, b)] = yc[(k, b)] + sg * ys[(k, m_x + b)];
                y.im[(a, b)] = yc[(k, m_x + b)] - sg * ys[(k, b)];
            }
        }
        y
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
    folded: Option<Folded>,
}

impl Mft {
    /// Transform from `input` to `output` for light of wavelength λ with
    /// `scale` = λ0/λ (1 when the focal grid is in λ/D of that wavelength).
    pub fn new(input: Grid, output: Grid, scale: f64) -> Self {
        let ky = kernel(&output.ys(), &input.ys(), scale);
        let kx = kernel(&output.xs(), &input.xs(), scale);
        Mft {
            folded: Folded::new(&input, &output, scale),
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

    /// The forward product Ky X Kxᵀ (unscaled) without folding: the direct
    /// computation the folded one is tested against.
    fn direct(&self, x: &DMatrix<C64>) -> SplitMatrix {
        let e = SplitMatrix::from_complex(x);
        let t = e.mul(&self.kx_t);
        self.ky.mul(&t)
    }

    /// Real floating-point operations of one forward application: folded
    /// when the input grid is symmetric (four real products n × n/2 × kx, then
    /// four of ky × n/2 × m, kx and ky the distinct |u| and |v|; the skipped
    /// zero border not counted), else as [`Mft::adjoint_flops`].
    pub fn flops(&self) -> f64 {
        match &self.folded {
            Some(f) => {
                let (n, m) = (self.input.n as f64, self.output.n as f64);
                let (kx, ky) = (f.cx.ncols() as f64, f.cy_t.nrows() as f64);
                4.0 * (n * n * kx + ky * n * m)
            }
            None => self.adjoint_flops(),
        }
    }

    /// Real floating-point operations of one adjoint application (four real
    /// gemms per complex product, two products).
    pub fn adjoint_flops(&self) -> f64 {
        let (n, m) = (self.input.n as f64, self.output.n as f64);
        // F·conj(Kx): m×m by m×n, then Kyᴴ·T: n×m by m×n; 4 real products of 2 flop/MAC.
        8.0 * (m * m * n + n * m * n)
    }
}

impl LinearOperator for Mft {
    type Domain = Field;
    type Range = Field;

    fn forward(&self, x: &Field) -> Field {
        debug_assert_eq!(x.grid, self.input);
        let mut y = match &self.folded {
            Some(f) => f.apply(&x.data),
            None => self.direct(&x.data),
        };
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

    /// The folded forward product (symmetric input grid, zero outer rows
    /// and columns skipped, ±u output pairs shared) equals the direct one to
    /// 1e-13 of its norm, for a full field, fields with a stop's zero border,
    /// centred (folded) and off-centre (unfolded) output windows, a camera's
    /// pixel-centred grid and a wavelength scale ≠ 1.
    #[test]
    fn folded_equals_direct() {
        for &(n, m, s, c, border) in &[
            (32usize, 20usize, 1.0, 0.0, 0usize),
            (36, 28, 1.0, 0.0, 5),
            (24, 33, 635.0 / 600.0, 4.0, 3),
            (40, 16, 0.9, -2.5, 7),
        ] {
            let inp = Grid::pupil(n);
            let out = if border == 3 {
                Grid::pixel_centered_at(m + 1, 0.37, 0.0, 0.0)
            } else {
                Grid::centered_at(m, 0.37, c, 0.5 * c)
            };
            let mft = Mft::new(inp, out, s);
            assert!(mft.folded.is_some(), "pupil grids are symmetric");
            let mut e = random_field(inp, 5);
            for i in 0..n {
                for j in 0..n {
                    if i < border || j < border + 1 || i >= n - border || j >= n - border {
                        e.data[(i, j)] = C64::new(0.0, 0.0);
                    }
                }
            }
            let folded = mft
                .folded
                .as_ref()
                .map(|f| f.apply(&e.data))
                .unwrap()
                .to_complex();
            let direct = mft.direct(&e.data).to_complex();
            let rel = (&folded - &direct).norm() / direct.norm();
            assert!(rel < 1e-13, "n={n} m={m} border={border}: {rel:e}");
        }
        // An asymmetric input grid is not folded.
        let mft = Mft::new(
            Grid::centered_at(16, 0.1, 0.3, 0.0),
            Grid::centered(8, 0.5),
            1.0,
        );
        assert!(mft.folded.is_none());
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
