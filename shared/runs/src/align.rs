//! Fiber alignment by a DM sine scan (`efcctl align`): where the fiber is
//! on the focal plane, measured on the bench through its own detector.
//!
//! A DM cosine of spatial frequency f [cycles/D] and height ±a puts a
//! speckle at ±f λ0/D; the fiber's reading of the pair against the DM
//! without it gives the probe's own coupling, C(f) = (I₊ + I₋)/2 − I₀
//! (the star's field cancels, as in pairwise probing), which peaks where
//! the speckle sits on the fiber. The scan takes C on a grid of f around
//! the model's fiber position and fits ln C with a quadratic in f, whose
//! vertex is the peak. That vertex is biased by the DM's influence
//! function (the speckle's amplitude falls with f) and by the profile's
//! departure from a Gaussian; the same scan and fit on the model's own
//! prediction at the model's fiber position measures that bias, and the
//! estimate is the bench's vertex less it ([`estimate`]).

use efc_optics::C64;
use efc_wfsc::engine::LoopModel;
use nalgebra::{DMatrix, DVector};

/// The scan's grid: `n` × `n` frequencies [cycles/D] (= focal positions
/// [λ0/D]) centred on `center`, `step` apart.
pub fn grid(center: [f64; 2], step: f64, n: usize) -> Vec<[f64; 2]> {
    let h = (n as f64 - 1.0) / 2.0;
    (0..n * n)
        .map(|k| {
            let (i, j) = ((k % n) as f64 - h, (k / n) as f64 - h);
            [center[0] + i * step, center[1] + j * step]
        })
        .collect()
}

/// The phases of the scan's sines at each frequency [rad]: a cosine and
/// a sine, whose couplings are averaged (each sees the DM's actuator
/// errors through another pattern; with the shipped `[plant]` the y error
/// was −0.0042 to −0.0059 λ0/D with the cosine alone, −0.0028 to −0.0040
/// with both; four phases did no better).
pub const PHASES: [f64; 2] = [0.0, std::f64::consts::FRAC_PI_2];

/// The DM heights [m] of a sinusoid a cos(2π f·x + φ) of frequency `f`
/// [cycles/D], height `a` [m] and phase `phase` [rad] on an `n`×`n` DM
/// with `across` actuators across the pupil, x in D from its centre
/// (with φ = 0, `efcctl poke --sine`'s pattern).
pub fn sine(n: usize, across: f64, f: [f64; 2], a: f64, phase: f64) -> Vec<f64> {
    let c = (n as f64 - 1.0) / 2.0;
    (0..n * n)
        .map(|k| {
            let x = ((k % n) as f64 - c) / across;
            let y = ((k / n) as f64 - c) / across;
            a * (2.0 * std::f64::consts::PI * (f[0] * x + f[1] * y) + phase).cos()
        })
        .collect()
}

/// The probe's coupling C = (I₊ + I₋)/2 − I₀ of readings `plus`, `minus`
/// and `none` (any one unit).
pub fn coupling(plus: f64, minus: f64, none: f64) -> f64 {
    (plus + minus) / 2.0 - none
}

/// The vertex [λ0/D] of the quadratic ln C = c₀ + c₁x + c₂y + c₃x² +
/// c₄y² + c₅xy fitted (least squares) to couplings `c` at points `at`;
/// points with C ≤ 0 are left out. None when fewer than 6 remain, the fit
/// is singular, or it has no maximum (not concave).
pub fn vertex(at: &[[f64; 2]], c: &[f64]) -> Option<[f64; 2]> {
    let rows: Vec<([f64; 2], f64)> = (at.iter().zip(c))
        .filter(|(_, v)| **v > 0.0 && v.is_finite())
        .map(|(p, v)| (*p, v.ln()))
        .collect();
    if rows.len() < 6 {
        return None;
    }
    // Centred on the grid's mean for conditioning.
    let m = rows
        .iter()
        .fold([0.0, 0.0], |s, (p, _)| [s[0] + p[0], s[1] + p[1]]);
    let m = [m[0] / rows.len() as f64, m[1] / rows.len() as f64];
    let a = DMatrix::from_fn(rows.len(), 6, |r, k| {
        let (x, y) = (rows[r].0[0] - m[0], rows[r].0[1] - m[1]);
        [1.0, x, y, x * x, y * y, x * y][k]
    });
    let b = DVector::from_iterator(rows.len(), rows.iter().map(|r| r.1));
    let q = a.clone().svd(true, true).solve(&b, 1e-12).ok()?;
    // ∇ = 0: [2c₃ c₅; c₅ 2c₄] v = −[c₁; c₂], a maximum when negative definite.
    let h = nalgebra::Matrix2::new(2.0 * q[3], q[5], q[5], 2.0 * q[4]);
    if !(h[(0, 0)] < 0.0 && h.determinant() > 0.0) {
        return None;
    }
    let v = h.try_inverse()? * nalgebra::Vector2::new(-q[1], -q[2]);
    Some([v[0] + m[0], v[1] + m[1]])
}

/// The model's couplings at the scan's points `at` for fiber `fiber`
/// [model NI: power / P0], of heights ±`a` [m] about the flat DM, in the
/// model's first channel (λ0).
pub fn model_couplings(model: &LoopModel, fiber: usize, at: &[[f64; 2]], a: f64) -> Vec<f64> {
    let dm = model.bench().dm();
    let n = (dm.n_actuators() as f64).sqrt().round() as usize;
    let across = model.bench().params().dm.act_across_pupil;
    let norm = model.norm(0);
    let power = |u: &[f64]| -> f64 {
        let surface = dm.surface(&DVector::from_column_slice(u));
        let x: Vec<C64> = model.element_values(0, &surface);
        x.get(fiber).map_or(f64::NAN, |v| v.norm_sqr() / norm)
    };
    let none = power(&vec![0.0; n * n]);
    at.iter()
        .map(|&f| {
            let c = PHASES.iter().map(|&ph| {
                coupling(
                    power(&sine(n, across, f, a, ph)),
                    power(&sine(n, across, f, -a, ph)),
                    none,
                )
            });
            c.sum::<f64>() / PHASES.len() as f64
        })
        .collect()
}

/// The alignment's result.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Alignment {
    /// The fiber (its index in `[[optics.fibers]]`).
    pub fiber: usize,
    /// Its position in the model [λ0/D].
    pub model_lam0_d: [f64; 2],
    /// The fit's vertex on the model's own prediction [λ0/D].
    pub model_vertex_lam0_d: [f64; 2],
    /// The fit's vertex on the bench's readings [λ0/D].
    pub bench_vertex_lam0_d: [f64; 2],
    /// The fiber's position on the bench [λ0/D]: the bench's vertex less
    /// the fit's bias on the model.
    pub bench_lam0_d: [f64; 2],
    /// The bench's position less the model's [λ0/D].
    pub offset_lam0_d: [f64; 2],
    /// The scan: frequencies [cycles/D] and the couplings measured and
    /// predicted [NI].
    pub points: Vec<[f64; 2]>,
    /// See `points`.
    pub measured: Vec<f64>,
    /// See `points`.
    pub predicted: Vec<f64>,
}

/// The estimate of fiber `fiber` at model position `model_pos` [λ0/D]
/// from the couplings `measured` and `predicted` at `points`; None when
/// either fit fails.
pub fn estimate(
    fiber: usize,
    model_pos: [f64; 2],
    points: Vec<[f64; 2]>,
    measured: Vec<f64>,
    predicted: Vec<f64>,
) -> Option<Alignment> {
    let mv = vertex(&points, &predicted)?;
    let bv = vertex(&points, &measured)?;
    let bench = [
        bv[0] - (mv[0] - model_pos[0]),
        bv[1] - (mv[1] - model_pos[1]),
    ];
    Some(Alignment {
        fiber,
        model_lam0_d: model_pos,
        model_vertex_lam0_d: mv,
        bench_vertex_lam0_d: bv,
        bench_lam0_d: bench,
        offset_lam0_d: [bench[0] - model_pos[0], bench[1] - model_pos[1]],
        points,
        measured,
        predicted,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A Gaussian peak's vertex is found to 1e-9 from a grid around it,
    /// off-centre; a flat or convex surface has none.
    #[test]
    fn the_vertex_of_a_gaussian_peak() {
        let at = grid([4.0, 0.0], 0.2, 5);
        let peak = [4.037, -0.021];
        let c: Vec<f64> = (at.iter())
            .map(|p| {
                let (dx, dy) = (p[0] - peak[0], p[1] - peak[1]);
                3e-4 * (-(dx * dx + 1.3 * dy * dy + 0.2 * dx * dy) / 0.5).exp()
            })
            .collect();
        let v = vertex(&at, &c).unwrap();
        assert!(
            (v[0] - peak[0]).abs() < 1e-9 && (v[1] - peak[1]).abs() < 1e-9,
            "{v:?}"
        );
        assert!(vertex(&at, &vec![1e-4; at.len()]).is_none(), "flat");
        let convex: Vec<f64> = c.iter().map(|v| 1.0 / v).collect();
        assert!(vertex(&at, &convex).is_none(), "a minimum is no peak");
        assert!(vertex(&at[..5], &c[..5]).is_none(), "too few points");
    }

    /// Noiseless, with a "bench" that is the model with its fiber moved by
    /// (0.01, 0) λ0/D (HCST-T at N = 64): the bias-corrected vertex finds
    /// the move to 1e-3 λ0/D (measured 0.0094, 0.0000: the bias of the fit
    /// is the model's at its own position, −0.19 λ0/D in x, and it changes
    /// a little over the move); uncorrected, the vertex is 0.19 off.
    #[test]
    fn the_bias_corrected_vertex_finds_a_moved_fiber() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../config/hcst-t.toml");
        let cfg = efc_config::Config::load(std::path::Path::new(path)).unwrap();
        let band = cfg.band(efc_config::BandKind::Mono).unwrap();
        let mut optics = cfg.optics.clone();
        optics.pupil_samples = 64;
        let mode = efc_wfsc::sim::Mode::Fiber;
        let model = LoopModel::new(&optics, &band, &cfg.control, mode).unwrap();
        let mut moved = optics.clone();
        moved.fibers[0].position_lam0_d = [4.01, 0.0];
        let bench = LoopModel::new(&moved, &band, &cfg.control, mode).unwrap();
        let at = grid([4.0, 0.0], 0.25, 5);
        let (a, pos) = (2e-9, [4.0, 0.0]);
        let r = estimate(
            0,
            pos,
            at.clone(),
            model_couplings(&bench, 0, &at, a),
            model_couplings(&model, 0, &at, a),
        )
        .unwrap();
        let off = r.offset_lam0_d;
        assert!(
            (off[0] - 0.01).abs() < 1e-3 && off[1].abs() < 1e-3,
            "{off:?}"
        );
        assert!(
            (r.model_vertex_lam0_d[0] - 4.0).abs() > 0.1,
            "the fit's bias"
        );
    }

    /// The grid is centred and spaced as asked.
    #[test]
    fn the_grid_is_centred() {
        let g = grid([1.0, 2.0], 0.5, 3);
        assert_eq!(g.len(), 9);
        assert_eq!(g[0], [0.5, 1.5]);
        assert_eq!(g[4], [1.0, 2.0]);
        assert_eq!(g[8], [1.5, 2.5]);
    }
}
