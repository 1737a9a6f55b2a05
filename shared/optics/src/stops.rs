//! Pupil-plane apertures: the circular entrance pupil and the Lyot stop.
//!
//! Both are real transmission masks on the pupil grid, so each is its own
//! adjoint ([`Stop`]). Edge samples get their geometric area fraction
//! (supersampled 8 × 8), which keeps the discrete pupil close to a true circle.

use crate::grid::{Field, Grid};
use crate::operator::LinearOperator;
use nalgebra::DMatrix;
use serde::{Deserialize, Serialize};

/// Lyot stop geometry (the `[optics.coronagraph]` table's stop part).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LyotParams {
    /// Stop diameter as a fraction of the pupil diameter D.
    pub diameter: f64,
    /// Offset of the stop centre (x, y) [D].
    #[serde(default)]
    pub offset: [f64; 2],
}

/// Transmission of a circle of `diameter` [D] centred at `(cx, cy)` [D],
/// each sample weighted by the fraction of its area inside.
pub fn circle(grid: &Grid, diameter: f64, cx: f64, cy: f64) -> DMatrix<f64> {
    const SUB: usize = 8;
    let r2 = (diameter / 2.0).powi(2);
    let r = diameter / 2.0;
    let half_diag = grid.dx * std::f64::consts::FRAC_1_SQRT_2;
    grid.map(|x, y| {
        let d = (x - cx).hypot(y - cy);
        if d <= r - half_diag {
            return 1.0;
        }
        if d >= r + half_diag {
            return 0.0;
        }
        let mut inside = 0usize;
        for a in 0..SUB {
            for b in 0..SUB {
                let sx = x + ((a as f64 + 0.5) / SUB as f64 - 0.5) * grid.dx - cx;
                let sy = y + ((b as f64 + 0.5) / SUB as f64 - 0.5) * grid.dx - cy;
                if sx * sx + sy * sy <= r2 {
                    inside += 1;
                }
            }
        }
        inside as f64 / (SUB * SUB) as f64
    })
}

/// The Lyot stop's transmission on `grid`.
pub fn lyot_stop(params: &LyotParams, grid: &Grid) -> DMatrix<f64> {
    circle(grid, params.diameter, params.offset[0], params.offset[1])
}

/// A real transmission mask T on a grid as an operator, E ↦ T·E (a Lyot
/// stop, an entrance pupil). T is real, so the operator is its own adjoint.
#[derive(Clone, Debug, PartialEq)]
pub struct Stop {
    grid: Grid,
    transmission: DMatrix<f64>,
}

impl Stop {
    /// The mask of `transmission` (amplitude, 0 to 1) sampled on `grid`.
    pub fn new(grid: Grid, transmission: DMatrix<f64>) -> Self {
        debug_assert_eq!(transmission.shape(), (grid.n, grid.n));
        Stop { grid, transmission }
    }

    /// The grid the mask is sampled on.
    pub fn grid(&self) -> &Grid {
        &self.grid
    }

    /// The amplitude transmission T per sample.
    pub fn transmission(&self) -> &DMatrix<f64> {
        &self.transmission
    }

    /// T·E in place.
    pub fn apply(&self, e: &mut Field) {
        debug_assert_eq!(e.grid, self.grid);
        e.mul_real(&self.transmission);
    }

    fn applied(&self, mut e: Field) -> Field {
        self.apply(&mut e);
        e
    }
}

impl LinearOperator for Stop {
    type Domain = Field;
    type Range = Field;

    fn forward(&self, e: &Field) -> Field {
        self.applied(e.clone())
    }

    /// T is real: the adjoint is the mask again.
    fn adjoint(&self, e: &Field) -> Field {
        self.applied(e.clone())
    }

    fn forward_owned(&self, e: Field) -> Field {
        self.applied(e)
    }

    fn adjoint_owned(&self, e: Field) -> Field {
        self.applied(e)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::operator::dot_test;
    use crate::rng::SeededRng;

    #[test]
    fn stop_is_self_adjoint() {
        let g = Grid::pupil(48);
        let stop = Stop::new(g, circle(&g, 0.9, 0.02, 0.0));
        let mut rng = SeededRng::new(11);
        let (x, y) = (rng.complex_field(g), rng.complex_field(g));
        assert!(dot_test(&stop, &x, &y) < 1e-14);
        assert_eq!(stop.forward(&x), stop.adjoint(&x));
        assert_eq!(stop.forward_owned(x.clone()), stop.forward(&x));
    }

    #[test]
    fn circle_area() {
        let g = Grid::pupil(128);
        let a = circle(&g, 1.0, 0.0, 0.0).sum() * g.area();
        let exact = std::f64::consts::PI / 4.0;
        // Supersampled edge: area error well below one edge sample's area fraction.
        assert!((a - exact).abs() / exact < 2e-4, "area {a}");
        let s = circle(&g, 0.9, 0.03, -0.02).sum() * g.area();
        let exact = std::f64::consts::PI * 0.45f64.powi(2);
        assert!((s - exact).abs() / exact < 2e-4);
    }
}
