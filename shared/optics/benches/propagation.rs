//! Benchmarks of the optical model on the HCST-T configuration
//! (`config/hcst-t.toml`), monochromatic, at N = 64, 128, 256 pupil samples:
//! one fibxel evaluation (DM surface → pupil field → vortex → fibxel) and one
//! camera image (the same plus the Lyot stop and the MFT to the camera).
//! The estimated floating-point operation count of each is printed first.
//! Then the fiber path at its floor at N = 128 (`fiber_floor`): one
//! wavelength's fibxel of a DM state by propagation and from the pupil-plane
//! mode ([`FiberFloor`]: DM surface, phasor and inner product), and the DM
//! surface alone (G U Gᵀ), in the same run.
//!
//! Run: `cargo bench -p efc-optics --bench propagation`

#[path = "../tests/common/mod.rs"]
mod common;

use common::hcst;
use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use efc_optics::{Band, Bench, FiberFloor};
use nalgebra::{DMatrix, DVector};
use std::hint::black_box;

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

fn fiber_floor(c: &mut Criterion) {
    let mut group = c.benchmark_group("fiber_floor");
    let bench = Bench::new(&hcst(128), &Band::mono(635.0)).expect("bench");
    let floor = FiberFloor::new(&bench);
    let u = DVector::from_fn(144, |k, _| 1e-9 * ((k as f64) * 0.37).sin());
    eprintln!(
        "N = 128: {} of {} pupil samples in the support",
        floor.n_support(),
        128 * 128
    );
    group.sample_size(20);
    group.bench_function("propagation/128", |b| {
        b.iter(|| {
            let s = bench.dm().surface(black_box(&u));
            black_box(bench.propagate(0, &s).fibxels[0])
        })
    });
    group.sample_size(100);
    group.bench_function("floor/128", |b| {
        b.iter(|| {
            let s = bench.dm().surface(black_box(&u));
            black_box(floor.channel_values(0, &s, [0.0, 0.0]))
        })
    });
    group.bench_function("dm_surface/128", |b| {
        b.iter(|| black_box(bench.dm().surface(black_box(&u))))
    });
    let s = bench.dm().surface(&u);
    group.bench_function("phasor_and_inner_product/128", |b| {
        b.iter(|| black_box(floor.channel_values(0, black_box(&s), [0.0, 0.0])))
    });
    group.finish();
}

criterion_group!(benches, propagation, fiber_floor);
criterion_main!(benches);
