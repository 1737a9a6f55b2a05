//! Shared fixtures of the optics tests and benchmarks: the shipped HCST-T
//! configuration (`config/hcst-t.toml`).

use efc_optics::{Band, BandParams, BenchParams};

/// The configuration file as a TOML table.
pub fn table() -> toml::Table {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../config/hcst-t.toml");
    let text = std::fs::read_to_string(path).expect("config/hcst-t.toml");
    toml::from_str(&text).expect("valid TOML")
}

/// Its `[optics]` at `n` pupil samples across D.
pub fn hcst(n: usize) -> BenchParams {
    let mut p: BenchParams = table()["optics"]
        .clone()
        .try_into()
        .expect("valid [optics]");
    p.pupil_samples = n;
    p
}

/// Its broad band (`[bands.broad]`: 5 wavelengths over 8 % at 625 nm).
#[allow(dead_code)]
pub fn broad() -> Band {
    let b: BandParams = table()["bands"]["broad"]
        .clone()
        .try_into()
        .expect("valid [bands.broad]");
    b.resolve().expect("a band")
}
