//! `efcctl calibrate --measured`: a fibxel's Jacobian measured on the bench
//! (issue 20), beside the model's.
//!
//! **How.** Each controlled actuator k is poked by ±δ (the DM's user
//! channel), and at each poke the fibxel's field is estimated by pairwise
//! probing ([`pairwise_field`]): the unprobed state and the model's probe
//! pairs ±a s_j, a from the unpoked intensity by the loop's own schedule.
//! The column is the central difference G_k = (x̂(+δe_k) − x̂(−δe_k)) / 2δ
//! [√NI / m], whose error is O(δ²) (the even terms cancel).
//!
//! **What it rests on.** The estimates solve Re(x conj r_j) = (I₊ − I₋)/4 −
//! Re(q_j conj r_j) with the *model's* probe responses at the poked state:
//! r_j = (x_m(u + a s_j) − x_m(u − a s_j))/2 and q_j = (x_m(u + a s_j) +
//! x_m(u − a s_j))/2 − x_m(u), of the model fibxel x_m (not its Jacobian
//! at the flat DM: a poke of δ changes the response of the probes through
//! actuator k by ≈ 4πδ/λ of its share, which would bias G_k by a few per
//! cent). So the measured Jacobian is the bench's as seen through the
//! model's probes: an error common to every probe (a DM gain, say) scales
//! every column alike, while what differs from actuator to actuator (their
//! gains, a misregistration, the fiber's position) is the bench's own.
//!
//! **Its noise.** The unpoked field is estimated `repeats` times; the
//! scatter σ_x of those estimates [√NI] gives each column's σ_G = σ_x / (√2
//! δ) (per complex entry, rms) — the noise of the measurement itself, not a
//! model of the detector.

use crate::RunsError;
use efc_optics::C64;
use efc_wfsc::engine::{Linearization, LoopModel};
use nalgebra::{DMatrix, DVector};
use serde::Serialize;

/// What `efcctl calibrate --measured` measures.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PokeParams {
    /// The poke's height δ [m].
    pub poke_m: f64,
    /// Estimates of the unpoked field for the noise (≥ 2).
    pub repeats: usize,
}

impl PokeParams {
    /// Check the values (each error names its flag).
    pub fn validate(&self) -> Result<(), RunsError> {
        if !(self.poke_m.is_finite() && self.poke_m > 0.0 && self.poke_m <= 20e-9) {
            return Err(RunsError::Input(format!(
                "--poke-nm {}: must be in (0, 20] nm",
                self.poke_m * 1e9
            )));
        }
        if !(2..=100).contains(&self.repeats) {
            return Err(RunsError::Input(format!(
                "--repeats {}: must be 2 to 100",
                self.repeats
            )));
        }
        Ok(())
    }
}

/// One field estimate's probing: the model's unit-peak probe shapes (all
/// actuators) at amplitude `amplitude_m` [m].
#[derive(Clone, Debug)]
pub struct Probing {
    /// The probe shapes s_j (1 m peak), one per pair.
    pub shapes: Vec<DVector<f64>>,
    /// The probes' amplitude a [m].
    pub amplitude_m: f64,
}

impl Probing {
    /// The DM states of one estimate at command `u` [m]: u, then u + a s_j
    /// and u − a s_j for each pair j.
    pub fn states(&self, u: &DVector<f64>) -> Vec<DVector<f64>> {
        let mut s = vec![u.clone()];
        for p in &self.shapes {
            s.push(u + p * self.amplitude_m);
            s.push(u - p * self.amplitude_m);
        }
        s
    }
}

/// Every model fibxel's field [√NI of its wavelength's P0] at each of
/// `states` [m]: `[state][row]`, the rows every wavelength's fibers in
/// turn (wavelength-major: a spectrometer's channel order).
pub fn model_fields(model: &LoopModel, states: &[DVector<f64>]) -> Vec<Vec<C64>> {
    let channels = model.bench().channels().len();
    states
        .iter()
        .map(|u| {
            let surface = model.bench().dm().surface(u);
            (0..channels)
                .flat_map(|c| {
                    let root = model.norm(c).sqrt();
                    (model.element_values(c, &surface).into_iter()).map(move |x| x / root)
                })
                .collect()
        })
        .collect()
}

/// The pairwise estimate [√NI] of a fibxel's field from the readings
/// `readings` [NI] of [`Probing::states`] (unprobed, then + and − of each
/// pair), given the model's fields `model` [√NI] at the same states: the
/// least-squares solution of Re(x conj r_j) = (I₊ − I₋)/4 − Re(q_j conj
/// r_j) (see the module doc). None when the pairs do not span the field
/// (their responses are parallel) or a reading is not finite.
pub fn pairwise_field(readings: &[f64], model: &[C64]) -> Option<C64> {
    let pairs = (readings.len().checked_sub(1)?) / 2;
    if pairs == 0 || readings.len() != 1 + 2 * pairs || model.len() != readings.len() {
        return None;
    }
    if readings.iter().any(|v| !v.is_finite()) {
        return None;
    }
    // Normal equations of the 2-unknown least squares.
    let (mut a11, mut a12, mut a22, mut b1, mut b2) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for j in 0..pairs {
        let (plus, minus) = (model[1 + 2 * j], model[2 + 2 * j]);
        let r = (plus - minus) * 0.5;
        let q = (plus + minus) * 0.5 - model[0];
        let z = (readings[1 + 2 * j] - readings[2 + 2 * j]) / 4.0 - (q * r.conj()).re;
        a11 += r.re * r.re;
        a12 += r.re * r.im;
        a22 += r.im * r.im;
        b1 += r.re * z;
        b2 += r.im * z;
    }
    let det = a11 * a22 - a12 * a12;
    if !(det.is_finite() && det > 1e-12 * (a11 + a22).powi(2)) {
        return None;
    }
    Some(C64::new(
        (a22 * b1 - a12 * b2) / det,
        (a11 * b2 - a12 * b1) / det,
    ))
}

/// The scatter of repeated estimates `x` [√NI]: sqrt(Σ |x_i − x̄|² / (n −
/// 1)), the rms error of one complex estimate (0 for fewer than 2).
pub fn scatter(x: &[C64]) -> f64 {
    if x.len() < 2 {
        return 0.0;
    }
    let mean = x.iter().sum::<C64>() / x.len() as f64;
    let ss: f64 = x.iter().map(|v| (v - mean).norm_sqr()).sum();
    (ss / (x.len() - 1) as f64).sqrt()
}

/// One row of a measured Jacobian: a fibxel at a wavelength.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Row {
    /// The fiber (index in `[[optics.fibers]]`).
    pub fiber: usize,
    /// The wavelength [m] (a channel's centre behind a spectrometer).
    pub wavelength_m: f64,
}

/// The measured Jacobian of the fibxels (a row per fiber of each
/// wavelength the detector resolves) and its comparison with the model's
/// (what `efcctl calibrate --measured` writes as JSON).
#[derive(Clone, Debug, Serialize)]
pub struct Measured {
    /// The rows: every fiber of each wavelength in turn.
    pub rows: Vec<Row>,
    /// The controlled actuators (indices into the DM's n × n), the
    /// columns' order.
    pub actuators: Vec<usize>,
    /// The poke δ [m] and the probes' amplitude a [m].
    pub poke_m: f64,
    /// See `poke_m`.
    pub probe_m: f64,
    /// The measured Jacobian [√NI / m]: a row of each of `rows`, [Re, Im]
    /// each.
    pub measured: Vec<Vec<[f64; 2]>>,
    /// The model's Jacobian at the flat DM [√NI / m], as `measured`.
    pub model: Vec<Vec<[f64; 2]>>,
    /// Each row's unpoked field [√NI] (the mean of the repeats).
    pub field: Vec<[f64; 2]>,
    /// The scatter of one field estimate [√NI] (the rms over the rows of
    /// each one's, [`scatter`]) and each entry's noise σ_G = σ_x / (√2 δ)
    /// [√NI / m] (rms per complex entry).
    pub field_sd: f64,
    /// See `field_sd`.
    pub noise_sd: f64,
    /// ‖G_measured − G_model‖ / ‖G_model‖ (Frobenius), and the part of it
    /// the noise explains: σ_G √(entries) / ‖G_model‖.
    pub relative_difference: f64,
    /// See `relative_difference`.
    pub noise_relative: f64,
    /// Per actuator (a column over the rows): ‖G_measured,k‖ /
    /// ‖G_model,k‖ and arg(G_model,kᴴ G_measured,k) [rad] (one fiber:
    /// |G_measured,k| / |G_model,k| and arg(G_measured,k / G_model,k)).
    pub gain_ratio: Vec<f64>,
    /// See `gain_ratio`.
    pub phase_rad: Vec<f64>,
    /// The rms of `gain_ratio` − 1 and of `phase_rad` [rad] over the
    /// actuators whose model column is at least a tenth of the largest (the
    /// dimmer ones are mostly noise).
    pub gain_rms: f64,
    /// See `gain_rms`.
    pub phase_rms_rad: f64,
    /// DM states measured.
    pub dm_states: usize,
    /// Whether EFC with the model's Jacobian can null this bench: the
    /// fraction of the unpoked fields (`field`) that one step of the
    /// model's EFC (the loop's first log10reg and gain) leaves on the
    /// measured bench ([`efc_residual`]), and on the model itself (what the
    /// regularisation and gain leave anyway). Below 1 the loop converges.
    pub efc_residual: f64,
    /// See `efc_residual`.
    pub efc_residual_model: f64,
}

/// A complex matrix as rows of [Re, Im].
fn pairs_of(g: &DMatrix<C64>) -> Vec<Vec<[f64; 2]>> {
    (0..g.nrows())
        .map(|r| g.row(r).iter().map(|v| [v.re, v.im]).collect())
        .collect()
}

/// Rows of [Re, Im] as a complex matrix (empty rows: 0 columns).
fn matrix_of(rows: &[Vec<[f64; 2]>]) -> DMatrix<C64> {
    let cols = rows.first().map_or(0, Vec::len);
    DMatrix::from_fn(rows.len(), cols, |r, c| {
        C64::new(rows[r][c][0], rows[r][c][1])
    })
}

impl Measured {
    /// The comparison of the measured Jacobian `measured` with the model's
    /// `model` [√NI / m] (a row of each of `rows`, a column per actuator of
    /// `actuators`), each row's unpoked field estimates `repeats[row][repeat]`
    /// [√NI], poke `poke_m` and probe `probe_m` [m].
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        rows: Vec<Row>,
        actuators: Vec<usize>,
        measured: &DMatrix<C64>,
        model: &DMatrix<C64>,
        repeats: &[Vec<C64>],
        poke_m: f64,
        probe_m: f64,
        dm_states: usize,
    ) -> Measured {
        let sds: Vec<f64> = repeats.iter().map(|r| scatter(r)).collect();
        let field_sd = (sds.iter().map(|v| v * v).sum::<f64>() / sds.len().max(1) as f64).sqrt();
        let noise_sd = field_sd / (std::f64::consts::SQRT_2 * poke_m);
        let model_norm = model.norm();
        let columns: Vec<(f64, C64)> = (0..model.ncols())
            .map(|k| {
                let (g, m) = (model.column(k), measured.column(k));
                (m.norm() / g.norm(), g.dotc(&m))
            })
            .collect();
        let largest = (0..model.ncols())
            .map(|k| model.column(k).norm())
            .fold(0.0, f64::max);
        let bright: Vec<usize> = (0..model.ncols())
            .filter(|&k| model.column(k).norm() >= 0.1 * largest)
            .collect();
        let rms = |f: &dyn Fn(usize) -> f64| {
            (bright.iter().map(|&k| f(k).powi(2)).sum::<f64>() / bright.len().max(1) as f64).sqrt()
        };
        let field = repeats
            .iter()
            .map(|r| {
                let m = r.iter().sum::<C64>() / r.len().max(1) as f64;
                [m.re, m.im]
            })
            .collect();
        Measured {
            rows,
            actuators,
            poke_m,
            probe_m,
            measured: pairs_of(measured),
            model: pairs_of(model),
            field,
            field_sd,
            noise_sd,
            relative_difference: (measured - model).norm() / model_norm,
            noise_relative: noise_sd * ((model.nrows() * model.ncols()) as f64).sqrt() / model_norm,
            gain_rms: rms(&|k| columns[k].0 - 1.0),
            phase_rms_rad: rms(&|k| columns[k].1.arg()),
            gain_ratio: columns.iter().map(|c| c.0).collect(),
            phase_rad: columns.iter().map(|c| c.1.arg()).collect(),
            dm_states,
            efc_residual: f64::NAN,
            efc_residual_model: f64::NAN,
        }
    }

    /// Sets [`Self::efc_residual`] and [`Self::efc_residual_model`] for
    /// the loop's `log10reg` and `gain`.
    pub fn with_efc(mut self, log10reg: f64, gain: f64) -> Result<Measured, RunsError> {
        let (measured, model) = (self.jacobian(), matrix_of(&self.model));
        let x0: Vec<C64> = self.field.iter().map(|f| C64::new(f[0], f[1])).collect();
        self.efc_residual = efc_residual(&measured, &model, &x0, log10reg, gain)?;
        self.efc_residual_model = efc_residual(&model, &model, &x0, log10reg, gain)?;
        Ok(self)
    }

    /// Maps on the DM's `n` × `n` actuators (row-major, as the command):
    /// the measured gain ratio − 1 and the phase [deg] of each controlled
    /// actuator, 0 elsewhere.
    pub fn maps(&self, n: usize) -> (DMatrix<f64>, DMatrix<f64>) {
        let (mut gain, mut phase) = (DMatrix::zeros(n, n), DMatrix::zeros(n, n));
        for (i, &k) in self.actuators.iter().enumerate() {
            if k < n * n {
                gain[(k / n, k % n)] = self.gain_ratio[i] - 1.0;
                phase[(k / n, k % n)] = self.phase_rad[i].to_degrees();
            }
        }
        (gain, phase)
    }

    /// The measured Jacobian as a rows × actuators complex matrix [√NI / m].
    pub fn jacobian(&self) -> DMatrix<C64> {
        matrix_of(&self.measured)
    }
}

/// √P0 [√power] of each row of the stacked Jacobian of `lin` (a row per
/// fiber of each wavelength, the order of [`model_fields`]): its
/// wavelength's normalisation, which turns model power into NI.
pub fn row_roots(model: &LoopModel, lin: &Linearization) -> Vec<f64> {
    (lin.blocks.iter().enumerate())
        .flat_map(|(c, b)| std::iter::repeat_n(model.norm(c).sqrt(), b.nrows()))
        .collect()
}

/// `g` with each row r multiplied by `scale[r]`.
pub fn scale_rows(g: &DMatrix<C64>, scale: &[f64]) -> DMatrix<C64> {
    DMatrix::from_fn(g.nrows(), g.ncols(), |r, c| g[(r, c)] * scale[r])
}

/// The fraction of the fibxels' fields `x0` [√NI] that one EFC step
/// computed with the Jacobian `model` leaves on a bench whose Jacobian is
/// `bench` (both rows × m [√NI / m]): the step Δu = efc-wfsc's
/// `EfcSolver::step` of x0 at `log10reg` and `gain`, and the fields after
/// it: ‖x0 + bench · Δu‖ / ‖x0‖. 1 − gain when the two are
/// equal and the regularisation is weak (with several rows, what the
/// regularisation leaves of x0 besides); below 1 the loop converges from
/// x0.
pub fn efc_residual(
    bench: &DMatrix<C64>,
    model: &DMatrix<C64>,
    x0: &[C64],
    log10reg: f64,
    gain: f64,
) -> Result<f64, RunsError> {
    let fail =
        |e: &dyn std::fmt::Display| RunsError::Failed(format!("the EFC step of the model: {e}"));
    let mut solver = efc_wfsc::efc::EfcSolver::new(model).map_err(|e| fail(&e))?;
    let du = solver.step(x0, log10reg, gain).map_err(|e| fail(&e))?;
    let du = DVector::from_iterator(du.len(), du.iter().map(|&u| C64::new(u, 0.0)));
    let x = DVector::from_column_slice(x0);
    Ok((&x + bench * du).norm() / x.norm())
}

/// A map of the DM's actuators (`maps`) as a PNG at `path`: a diverging
/// colour scale symmetric about 0, the colorbar labelled `unit`, the axes
/// in actuator indices.
pub fn map_png(path: &std::path::Path, map: &DMatrix<f64>, unit: &str) -> Result<(), RunsError> {
    use efc_io::figure::{FigureSpec, write_figure};
    use efc_io::render::{Colormap, Scale};
    let spec = FigureSpec {
        scale: Scale::SymmetricLinear {
            max_abs: map.amax().max(1e-12),
        },
        cmap: Colormap::Diverging,
        markers: &[],
        upscale: 24,
        axes: Some(efc_io::figure::ImageAxes {
            origin: [0.0, 0.0],
            step: 1.0,
            unit: "actuator".into(),
        }),
        bar_label: unit,
    };
    Ok(write_figure(path, &crate::maps::to_image(map), &spec)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A field read through exactly quadratic probes: the estimate is the
    /// field to rounding, whatever the even part q of the responses.
    #[test]
    fn pairwise_field_inverts_noiseless_readings_with_an_even_part() {
        let x = C64::new(3e-3, -1.2e-3);
        let r = [C64::new(2e-3, 1e-3), C64::new(-5e-4, 2.5e-3)];
        let q = [C64::new(1e-4, -2e-4), C64::new(-3e-4, 5e-5)];
        let x_m0 = C64::new(7e-3, 4e-3);
        // The model's fields at the states: x_m(u) and x_m(u ± a s_j) =
        // x_m(u) + q_j ± r_j; the bench's readings |x + q_j ± r_j|².
        let mut model = vec![x_m0];
        let mut readings = vec![x.norm_sqr()];
        for j in 0..2 {
            for s in [1.0, -1.0] {
                model.push(x_m0 + q[j] + r[j] * s);
                readings.push((x + q[j] + r[j] * s).norm_sqr());
            }
        }
        let est = pairwise_field(&readings, &model).unwrap();
        assert!((est - x).norm() < 1e-12 * x.norm(), "{est} against {x}");
        // Parallel responses do not span the field.
        let mut flat = model.clone();
        flat[3] = x_m0 + q[1] + r[0];
        flat[4] = x_m0 + q[1] - r[0];
        assert!(pairwise_field(&readings, &flat).is_none());
        assert!(pairwise_field(&readings[..4], &model[..4]).is_none());
        let mut bad = readings.clone();
        bad[2] = f64::NAN;
        assert!(pairwise_field(&bad, &model).is_none());
    }

    /// The scatter of n estimates is the sample rms about their mean.
    #[test]
    fn scatter_is_the_sample_rms() {
        let x = [C64::new(1.0, 0.0), C64::new(-1.0, 0.0), C64::new(0.0, 2.0)];
        // Mean (0, 2/3); Σ|x − x̄|² = 2 · (1 + 4/9) + 16/9 = 42/9.
        assert!((scatter(&x) - (42.0f64 / 9.0 / 2.0).sqrt()).abs() < 1e-15);
        assert_eq!(scatter(&x[..1]), 0.0);
    }

    /// One EFC step with the model's own Jacobian leaves 1 − gain of the
    /// field (weak regularisation); on a bench 10 % stronger, 1 − 1.1 ·
    /// gain; on one 90° off, the step turns the field instead of nulling
    /// it: |1 − i · gain| = √2 at gain 1. With two fibers, a bench whose
    /// second row alone is 20 % weak leaves 0.2 of a field on that row.
    #[test]
    fn the_efc_residual_is_one_minus_the_gain_times_the_bench_over_the_model() {
        let g = DMatrix::from_fn(1, 8, |_, k| {
            C64::new(1.0 + 0.3 * k as f64, 0.5 - 0.2 * k as f64)
        });
        let x = [C64::new(2e-3, -1e-3)];
        let r = |bench: &DMatrix<C64>, model: &DMatrix<C64>, x: &[C64], gain| {
            efc_residual(bench, model, x, -8.0, gain).unwrap()
        };
        assert!(r(&g, &g, &x, 1.0) < 1e-6, "{}", r(&g, &g, &x, 1.0));
        assert!((r(&g, &g, &x, 0.5) - 0.5).abs() < 1e-6);
        let strong = g.map(|v| v * 1.1);
        assert!((r(&strong, &g, &x, 1.0) - 0.1).abs() < 1e-6);
        let turned = g.map(|v| v * C64::new(0.0, 1.0));
        assert!((r(&turned, &g, &x, 1.0) - 2f64.sqrt()).abs() < 1e-6);
        let two = DMatrix::from_fn(2, 8, |j, k| {
            let (j, k) = (j as f64, k as f64);
            C64::new(1.0 + 0.3 * k + j * k.cos(), 0.5 - 0.2 * k + j * k.sin())
        });
        let mut weak = two.clone();
        weak.row_mut(1).scale_mut(0.8);
        let second = [C64::new(0.0, 0.0), C64::new(1e-3, 1e-3)];
        assert!(r(&two, &two, &second, 1.0) < 1e-6);
        assert!((r(&weak, &two, &second, 1.0) - 0.2).abs() < 1e-6);
    }

    /// Measured columns 5 % larger than the model's on every actuator: a
    /// gain ratio of 1.05, no phase, a relative difference of 0.05.
    #[test]
    fn the_comparison_states_gain_phase_and_difference() {
        let model = DMatrix::from_fn(1, 6, |_, k| C64::new(1.0 + k as f64, -0.5));
        let measured = model.map(|g| g * 1.05);
        let repeats = [vec![C64::new(1e-3, 0.0), C64::new(1.2e-3, 0.0)]];
        let m = Measured::new(
            vec![Row {
                fiber: 0,
                wavelength_m: 6.35e-7,
            }],
            (0..6).collect(),
            &measured,
            &model,
            &repeats,
            2e-9,
            1e-9,
            10,
        );
        assert!((m.relative_difference - 0.05).abs() < 1e-12);
        assert!((m.gain_rms - 0.05).abs() < 1e-12);
        assert!(m.phase_rms_rad < 1e-12);
        // Two estimates 2e-4 apart: deviations ±1e-4, sd = √(2e-8 / 1).
        assert!(
            (m.field_sd - 2e-8f64.sqrt()).abs() < 1e-18,
            "{}",
            m.field_sd
        );
        let sigma_g = 2e-8f64.sqrt() / (std::f64::consts::SQRT_2 * 2e-9);
        assert!((m.noise_sd - sigma_g).abs() < 1e-9 * sigma_g);
        assert_eq!(m.jacobian().ncols(), 6);
    }
}
