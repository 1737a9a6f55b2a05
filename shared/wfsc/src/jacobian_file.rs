//! A Jacobian saved for later use (`efcctl calibrate` → the controller),
//! with what identifies the bench it belongs to, so a file for another
//! bench, DM or set of controlled actuators is refused with the reason.

use crate::engine::LoopModel;
use efc_optics::C64;
use nalgebra::DMatrix;
use serde::{Deserialize, Serialize};

/// Version of the file layout.
pub const JACOBIAN_FILE_VERSION: u32 = 1;

/// A Jacobian and its provenance (serialised as JSON by the tools).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JacobianFile {
    /// Layout version ([`JACOBIAN_FILE_VERSION`]).
    pub version: u32,
    /// Bench name of the config it was made with.
    pub bench: String,
    /// Digest (FNV-1a 64) of the optics parameters (the model it came from).
    pub optics_digest: String,
    /// DM actuators across (n of n×n).
    pub n_act: usize,
    /// Controlled actuator indices (the columns).
    pub controlled: Vec<usize>,
    /// Control wavelengths [m] (the row blocks).
    pub wavelengths_m: Vec<f64>,
    /// Rows (elements × wavelengths).
    pub rows: usize,
    /// Real parts, row-major [√power / m].
    pub re: Vec<f64>,
    /// Imaginary parts, row-major.
    pub im: Vec<f64>,
}

/// FNV-1a 64 of `bytes`, hex.
pub fn digest(bytes: &[u8]) -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in bytes {
        h ^= *b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    format!("{h:016x}")
}

impl JacobianFile {
    /// The file of Jacobian `g` of `model` (its stacked blocks), for a bench
    /// named `bench` whose optics serialise to `optics_text`.
    pub fn new(model: &LoopModel, g: &DMatrix<C64>, bench: &str, optics_text: &str) -> Self {
        let (rows, cols) = g.shape();
        let mut re = Vec::with_capacity(rows * cols);
        let mut im = Vec::with_capacity(rows * cols);
        for r in 0..rows {
            for c in 0..cols {
                re.push(g[(r, c)].re);
                im.push(g[(r, c)].im);
            }
        }
        JacobianFile {
            version: JACOBIAN_FILE_VERSION,
            bench: bench.into(),
            optics_digest: digest(optics_text.as_bytes()),
            n_act: model.bench().params().dm.n_act,
            controlled: model.controlled().to_vec(),
            wavelengths_m: model
                .bench()
                .channels()
                .iter()
                .map(|c| c.wavelength_m)
                .collect(),
            rows,
            re,
            im,
        }
    }

    /// Checks that the file belongs to `model` (optics serialised as
    /// `optics_text`); the error says what differs.
    pub fn check(&self, model: &LoopModel, optics_text: &str) -> Result<(), String> {
        if self.version != JACOBIAN_FILE_VERSION {
            return Err(format!(
                "file version {}, this build reads {JACOBIAN_FILE_VERSION}",
                self.version
            ));
        }
        let n = model.bench().params().dm.n_act;
        if self.n_act != n {
            return Err(format!(
                "made for a {0}×{0} DM, this bench has {n}×{n}",
                self.n_act
            ));
        }
        if self.controlled != model.controlled() {
            return Err(format!(
                "made for {} controlled actuators, this config controls {} (or others)",
                self.controlled.len(),
                model.controlled().len()
            ));
        }
        let wl: Vec<f64> = model
            .bench()
            .channels()
            .iter()
            .map(|c| c.wavelength_m)
            .collect();
        if self.wavelengths_m != wl {
            return Err(format!(
                "made at wavelengths {:?} m, this config controls at {wl:?} m",
                self.wavelengths_m
            ));
        }
        let d = digest(optics_text.as_bytes());
        if self.optics_digest != d {
            return Err(format!(
                "made for other optics (bench \"{}\", digest {}; this config's optics: {d})",
                self.bench, self.optics_digest
            ));
        }
        let cols = self.controlled.len();
        if self.re.len() != self.rows * cols || self.im.len() != self.rows * cols {
            return Err(format!(
                "{} values for a {}×{cols} matrix",
                self.re.len(),
                self.rows
            ));
        }
        Ok(())
    }

    /// The matrix.
    pub fn matrix(&self) -> DMatrix<C64> {
        let cols = self.controlled.len();
        DMatrix::from_fn(self.rows, cols, |r, c| {
            C64::new(self.re[r * cols + c], self.im[r * cols + c])
        })
    }
}
