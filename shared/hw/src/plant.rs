//! The true bench of a simulation (what efc-plant computes): the config's
//! `[plant]` errors (efc-wfsc's [`PlantParams`], with its rules and the
//! actuator gain draw the in-process loop shares) on top of the model, plus two limits of the paper's lab
//! (§7.4) that the model does not know: vortex leakage and the second
//! circular polarization, which sees the opposite charge.
//!
//! For a DM command and a tip-tilt position it gives the light the
//! detectors receive: the power coupled into each fiber relative to P0 and
//! the camera irradiance relative to the non-coronagraphic peak, both
//! weighted over the plant's band.
//!
//! Physics: the pupil field E (the truth's aberrations, the DM surface with
//! the actuator gain errors, the TTM tilt phase 2π(λ0/λ)(tip·x + tilt·y))
//! reaches the Lyot plane as √(1−ε)·V_l(E) + √ε·E, where ε is the leaked
//! intensity fraction (a retardance error passes part of the beam
//! unmodulated). A fraction η of the light is in the other circular
//! polarization, which sees V_−l (η = ½ for unpolarized light, small behind
//! circular polarizers); the detectors add the intensities:
//! I = (1−η)|x_+|² + η|x_−|².

use efc_optics::rng::SeededRng;
use efc_optics::{Band, Bench, BenchParams, C64, Field, LinearOperator, Vortex};
use efc_wfsc::plant::PlantParams;
use nalgebra::{DMatrix, DVector};

/// Errors building the plant.
#[derive(Debug, thiserror::Error)]
pub enum PlantError {
    /// The truth bench could not be built.
    #[error("the plant's optics: {0}")]
    Optics(#[from] efc_optics::BenchError),
    /// A parameter is out of range (key and reason).
    #[error("plant.{key}: {reason}")]
    Param {
        /// The key under `[plant]`.
        key: String,
        /// Why.
        reason: String,
    },
}

/// The light of one bench state.
#[derive(Debug, Clone, PartialEq)]
pub struct Light {
    /// Power coupled into each fiber relative to P0 (= SMF NI, band-weighted).
    pub fiber_power: Vec<f64>,
    /// Camera irradiance relative to the non-coronagraphic peak, row-major, row 0 at the bottom.
    pub camera: Vec<f64>,
    /// Camera width and height [px].
    pub camera_size: usize,
}

/// The true bench.
pub struct Plant {
    truth: Bench,
    opposite: Option<(Vortex, f64)>,
    leakage: f64,
    gains: DVector<f64>,
    lambda0_m: f64,
}

impl Plant {
    /// The truth for the `model` optics, evaluated over `band`, with the
    /// `[plant]` errors; `seed` draws the actuator gain errors exactly as
    /// `efcctl simulate` does for the same seed.
    pub fn new(
        model: &BenchParams,
        band: &Band,
        plant: &PlantParams,
        seed: u64,
    ) -> Result<Self, PlantError> {
        plant.validate().map_err(|e| PlantError::Param {
            key: e.key,
            reason: e.reason,
        })?;
        let truth = Bench::new(&plant.truth_params(model), band)?;
        let eta = plant.opposite_polarization;
        let opposite = (eta > 0.0).then(|| {
            let mut vp = truth.params().coronagraph.vortex.clone();
            vp.charge = -vp.charge;
            (Vortex::new(&vp, *truth.grid()), eta)
        });
        let gains = plant.actuator_gains(truth.dm().n_actuators(), &mut SeededRng::new(seed));
        Ok(Plant {
            lambda0_m: model.lambda0_nm * 1e-9,
            truth,
            opposite,
            leakage: plant.vortex_leakage,
            gains,
        })
    }

    /// The truth bench (its optics, without leakage and polarization).
    pub fn bench(&self) -> &Bench {
        &self.truth
    }

    /// Number of DM actuators.
    pub fn n_actuators(&self) -> usize {
        self.gains.len()
    }

    /// The light for DM heights `heights_m` [m] (all actuators) and TTM
    /// position `tip_tilt` [λ0/D].
    pub fn light(&self, heights_m: &[f64], tip_tilt: [f64; 2]) -> Light {
        let u = DVector::from_column_slice(heights_m).component_mul(&self.gains);
        let surface = self.truth.dm().surface(&u);
        let cam_n = self.truth.channels()[0].camera.output().n;
        let mut camera = DMatrix::<f64>::zeros(cam_n, cam_n);
        let mut fiber_power = vec![0.0; self.truth.channels()[0].lyot_modes.len()];
        let (a, b) = ((1.0 - self.leakage).sqrt(), self.leakage.sqrt());
        for (c, ch) in self.truth.channels().iter().enumerate() {
            let mut e = self.truth.pupil_field(c, &surface);
            if tip_tilt != [0.0, 0.0] {
                let k = 2.0 * std::f64::consts::PI * self.lambda0_m / ch.wavelength_m;
                let g = e.grid;
                for i in 0..g.n {
                    for j in 0..g.n {
                        let phase = k * (tip_tilt[0] * g.x(j) + tip_tilt[1] * g.y(i));
                        e.data[(i, j)] *= C64::from_polar(1.0, phase);
                    }
                }
            }
            let eta = self.opposite.as_ref().map_or(0.0, |o| o.1);
            let mut polarizations: Vec<(Field, f64)> =
                vec![(self.truth.vortex().forward(&e), 1.0 - eta)];
            if let Some((v, eta)) = &self.opposite {
                polarizations.push((v.forward(&e), *eta));
            }
            for (mut lyot, share) in polarizations {
                if self.leakage > 0.0 {
                    lyot.data.zip_apply(&e.data, |l, p| *l = *l * a + p * b);
                }
                for (f, x) in self.truth.fibxels(c, &lyot).iter().enumerate() {
                    fiber_power[f] += ch.weight * share * x.norm_sqr() / ch.p0;
                }
                lyot.mul_real(self.truth.lyot_stop());
                let img = self.truth.camera_field(c, &lyot).intensity();
                camera += img * (ch.weight * share / ch.peak);
            }
        }
        // DMatrix is column-major with [row][col] = [y][x]: emit row-major.
        let camera = (0..cam_n)
            .flat_map(|i| (0..cam_n).map(move |j| (i, j)))
            .map(|(i, j)| camera[(i, j)])
            .collect();
        Light {
            fiber_power,
            camera,
            camera_size: cam_n,
        }
    }
}
