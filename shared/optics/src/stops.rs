//! Pupil-plane apertures: the circular entrance pupil and the Lyot stop.
//!
//! Both are real transmission masks on the pupil grid, so each is its own
//! adjoint. Edge samples get their geometric area fraction (supersampled
//! 8 × 8), which keeps the discrete pupil close to a true circle.

use crate::grid::Grid;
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

#[cfg(test)]
mod tests {
    use super::*;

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
