//! Sampled planes: square grids and the complex fields that live on them.
//!
//! A [`Grid`] is a square array of `n × n` samples with spacing `dx`; its
//! coordinates are in units of the pupil diameter D in pupil-like planes
//! (entrance pupil, DM, Lyot plane) and in λ0/D in focal planes. Arrays are
//! indexed `[row][col] = [y][x]`, stored in `nalgebra::DMatrix` with
//! `(row, col)` indexing.

use nalgebra::DMatrix;
use num_complex::Complex64;

/// Complex scalar used for all fields.
pub type C64 = Complex64;

/// A square sampling grid: sample `j` along either axis sits at `x0 + j·dx`
/// (and `y0 + j·dx`). Units are those of the plane: D in pupil planes, λ0/D
/// in focal planes.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Grid {
    /// Number of samples along each axis.
    pub n: usize,
    /// Sample spacing [D or λ0/D].
    pub dx: f64,
    /// Coordinate of the first column [D or λ0/D].
    pub x0: f64,
    /// Coordinate of the first row [D or λ0/D].
    pub y0: f64,
}

impl Grid {
    /// Grid symmetric about `(cx, cy)`: with even `n` no sample sits on the
    /// centre (cell-centred sampling, as for a pupil of `n` samples across).
    pub fn centered_at(n: usize, dx: f64, cx: f64, cy: f64) -> Self {
        let half = (n as f64 - 1.0) / 2.0 * dx;
        Grid {
            n,
            dx,
            x0: cx - half,
            y0: cy - half,
        }
    }

    /// Grid symmetric about the origin (see [`Grid::centered_at`]).
    pub fn centered(n: usize, dx: f64) -> Self {
        Self::centered_at(n, dx, 0.0, 0.0)
    }

    /// FFT-style grid about `(cx, cy)`: sample `n/2` sits exactly on the
    /// centre, as camera pixels are laid out around the optical axis.
    pub fn pixel_centered_at(n: usize, dx: f64, cx: f64, cy: f64) -> Self {
        let half = (n / 2) as f64 * dx;
        Grid {
            n,
            dx,
            x0: cx - half,
            y0: cy - half,
        }
    }

    /// The pupil grid: `n` cell-centred samples spanning exactly one pupil
    /// diameter D, so `dx = 1/n` [D].
    pub fn pupil(n: usize) -> Self {
        Self::centered(n, 1.0 / n as f64)
    }

    /// x coordinate of column `j`.
    pub fn x(&self, j: usize) -> f64 {
        self.x0 + j as f64 * self.dx
    }

    /// y coordinate of row `i`.
    pub fn y(&self, i: usize) -> f64 {
        self.y0 + i as f64 * self.dx
    }

    /// Column coordinates.
    pub fn xs(&self) -> Vec<f64> {
        (0..self.n).map(|j| self.x(j)).collect()
    }

    /// Row coordinates.
    pub fn ys(&self) -> Vec<f64> {
        (0..self.n).map(|i| self.y(i)).collect()
    }

    /// Area of one sample [D² or (λ0/D)²], the weight of the inner product.
    pub fn area(&self) -> f64 {
        self.dx * self.dx
    }

    /// A real map evaluated from `f(x, y)` on this grid.
    pub fn map(&self, mut f: impl FnMut(f64, f64) -> f64) -> DMatrix<f64> {
        DMatrix::from_fn(self.n, self.n, |i, j| f(self.x(j), self.y(i)))
    }

    /// A complex field evaluated from `f(x, y)` on this grid.
    pub fn field(&self, mut f: impl FnMut(f64, f64) -> C64) -> Field {
        Field {
            grid: *self,
            data: DMatrix::from_fn(self.n, self.n, |i, j| f(self.x(j), self.y(i))),
        }
    }
}

/// A complex scalar field on a grid (the grid travels with the data, so a
/// field always knows its plane's sampling).
#[derive(Clone, Debug, PartialEq)]
pub struct Field {
    /// Where the samples are.
    pub grid: Grid,
    /// Samples, `(row, col) = (y, x)`; units of √(power / area).
    pub data: DMatrix<C64>,
}

impl Field {
    /// The zero field on `grid`.
    pub fn zeros(grid: Grid) -> Self {
        Field {
            grid,
            data: DMatrix::zeros(grid.n, grid.n),
        }
    }

    /// Weighted inner product ⟨a, b⟩ = Σ conj(a)·b·dA, the discrete form of
    /// ∫ conj(a) b da (both fields must share a grid).
    pub fn inner(&self, other: &Field) -> C64 {
        debug_assert_eq!(self.grid.n, other.grid.n);
        // Four partial sums, so the additions do not wait on each other.
        let mut acc = [C64::new(0.0, 0.0); 4];
        let (a, b) = (self.data.as_slice(), other.data.as_slice());
        let (a4, b4) = (a.chunks_exact(4), b.chunks_exact(4));
        let tail: C64 = a4
            .remainder()
            .iter()
            .zip(b4.remainder())
            .map(|(a, b)| a.conj() * b)
            .sum();
        for (a, b) in a4.zip(b4) {
            for k in 0..4 {
                acc[k] += a[k].conj() * b[k];
            }
        }
        (acc[0] + acc[1] + acc[2] + acc[3] + tail) * self.grid.area()
    }

    /// Total power ∫|E|² da.
    pub fn power(&self) -> f64 {
        self.data.iter().map(|v| v.norm_sqr()).sum::<f64>() * self.grid.area()
    }

    /// Intensity |E|² per sample.
    pub fn intensity(&self) -> DMatrix<f64> {
        self.data.map(|v| v.norm_sqr())
    }

    /// Multiply in place by a real mask of the same shape.
    pub fn mul_real(&mut self, mask: &DMatrix<f64>) {
        self.data.zip_apply(mask, |v, m| *v *= m);
    }
}

/// Build a complex matrix on `grid` from `f(row, col, x, y)`.
pub fn matrix_from(grid: &Grid, f: impl Fn(usize, usize, f64, f64) -> C64) -> DMatrix<C64> {
    DMatrix::from_fn(grid.n, grid.n, |i, j| f(i, j, grid.x(j), grid.y(i)))
}
