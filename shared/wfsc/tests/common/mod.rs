//! Shared fixtures: the shipped HCST-T configuration's tables.

use efc_optics::{Band, BenchParams};
use efc_wfsc::sim::{ControlParams, EstimatorKind, Mode, PlantParams, SimSettings};

pub fn table() -> toml::Table {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../config/hcst-t.toml");
    toml::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

#[allow(dead_code)]
pub fn optics(n: usize) -> BenchParams {
    let mut p: BenchParams = table()["optics"].clone().try_into().unwrap();
    p.pupil_samples = n;
    p
}

#[allow(dead_code)]
pub fn control() -> ControlParams {
    table()["control"].clone().try_into().unwrap()
}

#[allow(dead_code)]
pub fn plant() -> PlantParams {
    table()["plant"].clone().try_into().unwrap()
}

#[allow(dead_code)]
pub fn band(lo_nm: f64, hi_nm: f64, n: usize) -> Band {
    Band {
        wavelengths_m: (0..n)
            .map(|i| (lo_nm + (hi_nm - lo_nm) * i as f64 / (n - 1).max(1) as f64) * 1e-9)
            .collect(),
        weights: vec![1.0 / n as f64; n],
    }
}

#[allow(dead_code)]
pub fn settings(
    mode: Mode,
    estimator: EstimatorKind,
    iterations: usize,
    plant: PlantParams,
) -> SimSettings {
    SimSettings {
        mode,
        estimator,
        iterations,
        control: control(),
        plant,
        seed: 1,
        readout: efc_wfsc::sim::Readout::PerChannel,
    }
}

/// χ² quantile by Wilson–Hilferty (accurate to < 1e-3 relative for k ≥ 100).
#[allow(dead_code)]
pub fn chi2_quantile(k: f64, z: f64) -> f64 {
    let a = 2.0 / (9.0 * k);
    k * (1.0 - a + z * a.sqrt()).powi(3)
}

/// The largest difference of two Jacobians relative to the largest entry
/// of each row of `an` (an entry of a row can be ~0).
#[allow(dead_code)]
pub fn max_rel_error(
    an: &nalgebra::DMatrix<efc_optics::C64>,
    fd: &nalgebra::DMatrix<efc_optics::C64>,
) -> f64 {
    (0..an.nrows())
        .map(|r| {
            let scale = an.row(r).iter().map(|v| v.norm()).fold(0.0, f64::max);
            an.row(r)
                .iter()
                .zip(fd.row(r).iter())
                .map(|(a, f)| (a - f).norm() / scale)
                .fold(0.0, f64::max)
        })
        .fold(0.0, f64::max)
}
