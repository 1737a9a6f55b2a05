//! The deformable mirror: actuator heights [m] → mirror surface [m] on the
//! pupil grid.
//!
//! `n × n` actuators on a square grid, `act_across_pupil` of them spanning D
//! (pitch p = D / act_across_pupil), centred on the pupil. Influence function
//! h_k(r) = exp(ln(c)·(r/p)²) with neighbour coupling c (the fraction of a
//! poke seen at the next actuator, 0.15 for Boston Micromachines DMs). The
//! surface is s = Σ u_k h_k; the Gaussian is separable, so s = G_y U G_xᵀ with
//! U the n×n actuator array (actuator k = row·n + col, row = y).
//! A reflective DM adds the phase 4π s/λ to the field; linearised at a pupil
//! field E that is the operator [`LinearizedDm`], u ↦ (4π i/λ) E·(D u).

use crate::grid::{C64, Field, Grid};
use crate::operator::{InnerProduct, LinearOperator};
use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};

/// DM geometry and influence-function parameters (the `[optics.dm]` table).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DmParams {
    /// Actuators along each side of the square array.
    pub n_act: usize,
    /// Number of actuator pitches spanning the pupil diameter D.
    pub act_across_pupil: f64,
    /// Neighbour coupling c ∈ (0, 1): influence at one pitch from a poked actuator.
    pub coupling: f64,
    /// An actuator is *illuminated* (controlled by default) when at least this
    /// fraction of its influence function's volume falls inside the pupil.
    #[serde(default = "default_illumination_threshold")]
    pub illumination_threshold: f64,
}

fn default_illumination_threshold() -> f64 {
    0.5
}

/// A real map on a grid (a mirror surface [m], a phase map [rad]).
#[derive(Clone, Debug, PartialEq)]
pub struct RealMap {
    /// Where the samples are.
    pub grid: Grid,
    /// Samples `(row, col) = (y, x)`.
    pub data: DMatrix<f64>,
}

impl InnerProduct for RealMap {
    fn inner(&self, other: &Self) -> C64 {
        C64::new(self.data.dot(&other.data) * self.grid.area(), 0.0)
    }
}

/// The DM as a linear operator from actuator heights [m] to surface [m].
#[derive(Clone, Debug)]
pub struct Dm {
    params: DmParams,
    grid: Grid,
    /// G[i, k] = g(coordinate_i − actuator_k), 1-D factor of the influence function.
    g: DMatrix<f64>,
    pitch: f64,
}

impl Dm {
    /// Build the DM on the pupil grid `grid` (units of D).
    pub fn new(params: &DmParams, grid: Grid) -> Self {
        let n = params.n_act;
        let pitch = 1.0 / params.act_across_pupil;
        let ln_c = params.coupling.ln();
        let centers: Vec<f64> = (0..n)
            .map(|k| (k as f64 - (n as f64 - 1.0) / 2.0) * pitch)
            .collect();
        let g = DMatrix::from_fn(grid.n, n, |i, k| {
            let d = (grid.x(i) - centers[k]) / pitch;
            (ln_c * d * d).exp()
        });
        Dm {
            params: params.clone(),
            grid,
            g,
            pitch,
        }
    }

    /// Number of actuators n².
    pub fn n_actuators(&self) -> usize {
        self.params.n_act * self.params.n_act
    }

    /// Actuator pitch [D].
    pub fn pitch(&self) -> f64 {
        self.pitch
    }

    /// The parameters the DM was built from.
    pub fn params(&self) -> &DmParams {
        &self.params
    }

    /// The pupil grid the surface is sampled on.
    pub fn grid(&self) -> &Grid {
        &self.grid
    }

    fn as_array(&self, u: &DVector<f64>) -> DMatrix<f64> {
        let n = self.params.n_act;
        // Actuator k = row·n + col; DMatrix::from_row_slice fills row by row.
        DMatrix::from_row_slice(n, n, u.as_slice())
    }

    fn to_vector(&self, a: &DMatrix<f64>) -> DVector<f64> {
        let n = self.params.n_act;
        DVector::from_fn(n * n, |k, _| a[(k / n, k % n)])
    }

    /// Surface [m] for actuator heights `u` [m].
    pub fn surface(&self, u: &DVector<f64>) -> DMatrix<f64> {
        &self.g * self.as_array(u) * self.g.transpose()
    }

    /// Adjoint of [`Dm::surface`] for a complex map `m` on the pupil grid,
    /// with the area weight: returns Σ_pixels h_k·m·dA for each actuator k.
    pub fn adjoint_complex(&self, m: &DMatrix<C64>) -> DVector<C64> {
        let re = self.adjoint_real(&m.map(|v| v.re));
        let im = self.adjoint_real(&m.map(|v| v.im));
        re.zip_map(&im, C64::new)
    }

    /// Adjoint of [`Dm::surface`] for a real map: Σ_pixels h_k·m·dA.
    pub fn adjoint_real(&self, m: &DMatrix<f64>) -> DVector<f64> {
        let a = self.g.transpose() * m * &self.g * self.grid.area();
        self.to_vector(&a)
    }

    /// Which actuators are illuminated by the pupil amplitude `pupil`: the
    /// fraction ∫ h_k·A da / ∫ h_k da over the whole plane is at least the
    /// configured threshold (∫ h_k da = π p² / |ln c| for the Gaussian).
    pub fn illuminated(&self, pupil: &DMatrix<f64>) -> Vec<bool> {
        let total =
            std::f64::consts::PI * self.pitch * self.pitch / self.params.coupling.ln().abs();
        self.adjoint_real(pupil)
            .iter()
            .map(|v| v / total >= self.params.illumination_threshold)
            .collect()
    }

    /// The phase screen exp(i 4π s/λ) of a surface `s` [m] at wavelength λ [m].
    pub fn phasor(surface: &DMatrix<f64>, wavelength_m: f64) -> DMatrix<C64> {
        let k = 4.0 * std::f64::consts::PI / wavelength_m;
        surface.map(|s| C64::from_polar(1.0, k * s))
    }

    /// Apply the DM's reflective phase of surface `s` [m] to a field.
    pub fn apply(field: &mut Field, surface: &DMatrix<f64>, wavelength_m: f64) {
        let k = 4.0 * std::f64::consts::PI / wavelength_m;
        // In chunks, so that the phasor loop vectorises (crate::phasor).
        const CHUNK: usize = 256;
        let (mut th, mut sin, mut cos) = ([0.0; CHUNK], [0.0; CHUNK], [0.0; CHUNK]);
        debug_assert_eq!(field.data.shape(), surface.shape());
        let values = field.data.as_mut_slice().chunks_mut(CHUNK);
        for (v, s) in values.zip(surface.as_slice().chunks(CHUNK)) {
            let len = v.len();
            th[..len].iter_mut().zip(s).for_each(|(t, s)| *t = k * s);
            crate::phasor::sin_cos_into(&th[..len], &mut sin[..len], &mut cos[..len]);
            for ((v, s), c) in v.iter_mut().zip(&sin[..len]).zip(&cos[..len]) {
                *v *= C64::new(*c, *s);
            }
        }
    }
}

impl LinearOperator for Dm {
    type Domain = DVector<f64>;
    type Range = RealMap;

    fn forward(&self, u: &DVector<f64>) -> RealMap {
        RealMap {
            grid: self.grid,
            data: self.surface(u),
        }
    }

    fn adjoint(&self, m: &RealMap) -> DVector<f64> {
        self.adjoint_real(&m.data)
    }
}

/// The DM's reflective phase linearised at the pupil field E (wavelength λ):
/// δE = (4π i/λ) E·(D u) for a change u of the actuator heights [m].
///
/// The domain is the actuator heights extended to complex values, so that
/// the adjoint of a complex functional exists: for a functional ⟨m, ·⟩ on the
/// pupil plane, ⟨m, L u⟩ = Σ_k J_k u_k with Jacobian row J = conj(Lᴴ m)
/// ([`LinearizedDm::jacobian_row`]).
#[derive(Clone, Copy, Debug)]
pub struct LinearizedDm<'a> {
    dm: &'a Dm,
    field: &'a Field,
    wavelength_m: f64,
}

impl<'a> LinearizedDm<'a> {
    /// `dm` linearised at pupil field `field` (the field with the current DM
    /// surface applied) at wavelength `wavelength_m` [m].
    pub fn new(dm: &'a Dm, field: &'a Field, wavelength_m: f64) -> Self {
        LinearizedDm {
            dm,
            field,
            wavelength_m,
        }
    }

    /// The derivative of the phase with respect to the surface, 4π i/λ [rad/m].
    fn k(&self) -> C64 {
        C64::new(0.0, 4.0 * std::f64::consts::PI / self.wavelength_m)
    }

    /// The Jacobian row of the pupil-plane functional ⟨m, ·⟩ with respect to
    /// the actuator heights [field units / m]: J = conj(Lᴴ m), one DM adjoint.
    pub fn jacobian_row(&self, m: &Field) -> DVector<C64> {
        let mut row = self.adjoint(m);
        row.iter_mut().for_each(|v| *v = v.conj());
        row
    }
}

impl LinearOperator for LinearizedDm<'_> {
    type Domain = DVector<C64>;
    type Range = Field;

    /// u ↦ (4π i/λ) E·(D u), D applied to the real and imaginary parts.
    fn forward(&self, u: &DVector<C64>) -> Field {
        let re = self.dm.surface(&u.map(|v| v.re));
        let im = self.dm.surface(&u.map(|v| v.im));
        let k = self.k();
        Field {
            grid: self.field.grid,
            data: self
                .field
                .data
                .zip_zip_map(&re, &im, |e, r, i| e * C64::new(r, i) * k),
        }
    }

    /// y ↦ conj(4π i/λ) Dᴴ(conj(E)·y) (the scalar applied last).
    fn adjoint(&self, y: &Field) -> DVector<C64> {
        debug_assert_eq!(y.grid, self.field.grid);
        let prod = self.field.data.zip_map(&y.data, |e, y| e.conj() * y);
        self.dm.adjoint_complex(&prod) * self.k().conj()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::operator::dot_test;
    use crate::rng::SeededRng;

    /// The linearised DM passes the dot-product test on complex actuator
    /// vectors, and its Jacobian row of ⟨m, ·⟩ equals ⟨m, L e_k⟩ for a poke.
    #[test]
    fn linearized_dm_dot_product_test_and_row() {
        let grid = Grid::pupil(40);
        let dm = Dm::new(&hcst(), grid);
        let mut rng = SeededRng::new(6);
        let (e, m) = (rng.complex_field(grid), rng.complex_field(grid));
        let lin = LinearizedDm::new(&dm, &e, 635e-9);
        let u = rng.complex_vector(144);
        assert!(dot_test(&lin, &u, &m) < 1e-12);
        let row = lin.jacobian_row(&m);
        let mut poke = DVector::zeros(144);
        poke[37] = C64::new(1.0, 0.0);
        let direct = m.inner(&lin.forward(&poke));
        assert!((row[37] - direct).norm() < 1e-12 * direct.norm());
    }

    fn hcst() -> DmParams {
        DmParams {
            n_act: 12,
            act_across_pupil: 10.0,
            coupling: 0.15,
            illumination_threshold: 0.5,
        }
    }

    #[test]
    fn dot_product_test() {
        let grid = Grid::pupil(40);
        let dm = Dm::new(&hcst(), grid);
        let mut rng = SeededRng::new(5);
        let u = DVector::from_fn(144, |_, _| rng.normal());
        let m = RealMap {
            grid,
            data: grid.map(|_, _| rng.normal()),
        };
        assert!(dot_test(&dm, &u, &m) < 1e-12);
    }

    /// A single poke has unit height at its centre and height c one pitch away
    /// (neighbours' tails excluded because only one actuator is poked).
    #[test]
    fn poke_has_coupling_at_one_pitch() {
        // 100 samples across D with 10 actuators: pitch = 10 samples. Actuator
        // (row 6, col 6) is centred at +0.05 D = between samples 54 and 55.
        let grid = Grid::pupil(100);
        let dm = Dm::new(&hcst(), grid);
        let mut u = DVector::zeros(144);
        u[6 * 12 + 6] = 1.0;
        let s = dm.surface(&u);
        let h = |r: f64| (0.15f64.ln() * r * r).exp();
        // Sample (54, 54) is 0.005 D = 0.05 pitch from the centre on each axis.
        let d = 0.05f64;
        assert!((s[(54, 54)] - h((2.0 * d * d).sqrt())).abs() < 1e-12);
        // One pitch (10 samples) to the right.
        assert!((s[(54, 64)] - h(((1.0 - d).powi(2) + d * d).sqrt())).abs() < 1e-12);
        let at_one_pitch = h(1.0);
        assert!((at_one_pitch - 0.15).abs() < 1e-12);
    }

    #[test]
    fn illuminated_actuators_of_hcst() {
        let grid = Grid::pupil(128);
        let dm = Dm::new(&hcst(), grid);
        let pupil = grid.map(|x, y| if x * x + y * y <= 0.25 { 1.0 } else { 0.0 });
        let ill = dm.illuminated(&pupil);
        // Corner actuators are far outside; the four central ones inside.
        assert!(!ill[0] && !ill[11] && !ill[132] && !ill[143]);
        for k in [5 * 12 + 5, 5 * 12 + 6, 6 * 12 + 5, 6 * 12 + 6] {
            assert!(ill[k]);
        }
        // Fourfold symmetry of the selection.
        for r in 0..12 {
            for c in 0..12 {
                assert_eq!(ill[r * 12 + c], ill[c * 12 + (11 - r)]);
            }
        }
        // The illuminated actuators are exactly those whose centre lies in
        // the pupil (within 0.5 D of its centre; pitch D/10, centres at
        // ((c − 5.5)/10, (r − 5.5)/10) D): 80 of them (π·5² ≈ 79).
        let inside: Vec<bool> = (0..144)
            .map(|k| {
                let (r, c) = ((k / 12) as f64 - 5.5, (k % 12) as f64 - 5.5);
                r * r + c * c <= 25.0
            })
            .collect();
        let count = ill.iter().filter(|&&b| b).count();
        assert_eq!(count, 80, "{count} illuminated");
        assert_eq!(
            ill, inside,
            "the illuminated set is not the pupil's actuators"
        );
    }
}
