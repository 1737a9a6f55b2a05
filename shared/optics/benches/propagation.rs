//! Benchmarks of the optical model on the HCST-T configuration
//! (`config/hcst-t.toml`), monochromatic, at N = 64, 128, 256 pupil samples:
//! one fibxel evaluation (DM surface → pupil field → vortex → fibxel) and one
//! camera image (the same plus the Lyot stop and the MFT to the camera).
//! The estimated floating-point operation count of each is printed first.
//!
//! Run: `cargo bench -p efc-optics --bench propagation`

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use efc_optics::{Band, Bench, BenchParams};
use nalgebra::{DMatrix, DVector};
use std::hint::black_box;

fn hcst(n: usize) -> BenchParams {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../config/hcst-t.toml");
    let text = std::fs::read_to_string(path).expect("config/hcst-t.toml");
    let table: toml::Table = toml::from_str(&text).expect("valid TOML");
    let mut p: BenchParams = table["optics"].clone().try_into().expect("valid [optics]");
    p.pupil_samples = n;
    p
}

fn flops(bench: &Bench) -> (f64, f64) {
    let n = bench.grid().n as f64;
    let na = bench.params().dm.n_act as f64;
    // Surface G U Gᵀ (2 real gemms), phasor (≈ 20 flop / sample for sin, cos,
    // complex multiply), vortex, inner product (8 flop / sample).
    let surface = 2.0 * (n * na * na + n * n * na);
    let pupil = 20.0 * n * n;
    let fibxel = surface + pupil + bench.vortex().flops() + 8.0 * n * n;
    let camera = fibxel + 2.0 * n * n + bench.channels()[0].camera.flops();
    (fibxel, camera)
}

fn propagation(c: &mut Criterion) {
    let mut group = c.benchmark_group("propagation");
    group.sample_size(20);
    for n in [64usize, 128, 256] {
        let bench = Bench::new(&hcst(n), &Band::mono(635.0)).expect("bench");
        let u = DVector::from_fn(144, |k, _| 1e-9 * ((k as f64) * 0.37).sin());
        let (f_fib, f_cam) = flops(&bench);
        eprintln!(
            "N = {n}: fibxel ≈ {:.3e} flop, camera image ≈ {:.3e} flop",
            f_fib, f_cam
        );
        group.bench_with_input(BenchmarkId::new("fibxel", n), &n, |b, _| {
            b.iter(|| {
                let s = bench.dm().surface(black_box(&u));
                black_box(bench.propagate(0, &s).fibxels[0])
            })
        });
        group.bench_with_input(BenchmarkId::new("camera_image", n), &n, |b, _| {
            b.iter(|| {
                let s: DMatrix<f64> = bench.dm().surface(black_box(&u));
                let out = bench.propagate(0, &s);
                black_box(bench.camera_field(0, &out.lyot).intensity())
            })
        });
    }
    group.finish();
}

criterion_group!(benches, propagation);
criterion_main!(benches);
