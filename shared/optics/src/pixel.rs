//! A camera pixel's field as a linear functional: the focal field sampled at
//! one pixel of the camera grid, E ↦ E(row, col).
//!
//! With the area-weighted inner product of the focal plane, the adjoint of a
//! point read-out is a discrete delta: a ↦ a/dA at (row, col), zero
//! elsewhere, so that ⟨E, a δ/dA⟩ = conj(E(row, col))·a.

use crate::grid::{C64, Field, Grid};
use crate::operator::LinearOperator;

/// The read-out of pixel (`row`, `col`) of `grid` [√(power / area)].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pixel {
    /// The camera grid [λ0/D].
    pub grid: Grid,
    /// Row (y) of the pixel.
    pub row: usize,
    /// Column (x) of the pixel.
    pub col: usize,
}

impl LinearOperator for Pixel {
    type Domain = Field;
    type Range = C64;

    fn forward(&self, e: &Field) -> C64 {
        debug_assert_eq!(e.grid, self.grid);
        e.data[(self.row, self.col)]
    }

    /// a ↦ (a/dA) δ at the pixel.
    fn adjoint(&self, a: &C64) -> Field {
        let mut delta = Field::zeros(self.grid);
        delta.data[(self.row, self.col)] = *a * (1.0 / self.grid.area());
        delta
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::operator::dot_test;
    use crate::rng::SeededRng;

    #[test]
    fn pixel_dot_product_test() {
        let grid = Grid::pixel_centered_at(16, 1.0 / 3.2, 0.0, 0.0);
        let e = SeededRng::new(8).complex_field(grid);
        let px = Pixel {
            grid,
            row: 5,
            col: 11,
        };
        assert_eq!(px.forward(&e), e.data[(5, 11)]);
        assert!(dot_test(&px, &e, &C64::new(-0.4, 0.9)) < 1e-14);
    }
}
