//! The simulated bench's light per DM state at N = 128 with the shipped
//! config: the broad band (5 wavelengths), `[plant]` with both
//! polarizations and the vortex leakage. `fiber_power` is the fast path
//! (pupil-plane modes, no propagation); `fiber_power_propagated` the same
//! powers by propagation (two vortex propagations per wavelength).
//!
//! Run: `cargo bench -p efc-hw --bench plant`

use criterion::{Criterion, criterion_group, criterion_main};
use efc_hw::plant::Plant;
use efc_optics::{BandParams, BenchParams};
use efc_wfsc::sim::PlantParams;
use std::hint::black_box;

fn plant(c: &mut Criterion) {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../config/hcst-t.toml");
    let t: toml::Table =
        toml::from_str(&std::fs::read_to_string(path).expect("config")).expect("valid TOML");
    let mut optics: BenchParams = t["optics"].clone().try_into().expect("[optics]");
    optics.pupil_samples = 128;
    let band: BandParams = t["bands"]["broad"]
        .clone()
        .try_into()
        .expect("[bands.broad]");
    let band = band.resolve().expect("a band");
    let params: PlantParams = t["plant"].clone().try_into().expect("[plant]");
    let plant = Plant::new(&optics, &band, &params, 1).expect("plant");
    let u: Vec<f64> = (0..plant.n_actuators())
        .map(|k| 1e-9 * ((k as f64) * 0.37).sin())
        .collect();
    let mut group = c.benchmark_group("plant");
    group.bench_function("fiber_power/128", |b| {
        b.iter(|| black_box(plant.fiber_power(black_box(&u), [0.0, 0.0])))
    });
    group.sample_size(10);
    group.bench_function("fiber_power_propagated/128", |b| {
        b.iter(|| black_box(plant.fiber_power_propagated(black_box(&u), [0.0, 0.0])))
    });
    group.finish();
}

criterion_group!(benches, plant);
criterion_main!(benches);
