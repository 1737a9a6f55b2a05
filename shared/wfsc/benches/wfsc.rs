//! Benchmarks of wavefront sensing and control on the HCST-T model at λ0:
//! the fibxel and pixel Jacobians by the adjoint method and by central finite
//! differences (N = 64, 128, 256 pupil samples, 80 illuminated actuators of
//! the 12×12 DM), one EFC step and one pairwise estimate.
//!
//! Run: `cargo bench -p efc-wfsc --bench wfsc`

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use efc_optics::{Band, Bench, BenchParams, C64};
use efc_wfsc::efc::EfcSolver;
use efc_wfsc::estimator::{Estimator, Measurement, PairwiseEstimator, Sign, Step};
use efc_wfsc::jacobian::{Elements, pixels_in_disc};
use nalgebra::{DMatrix, DVector};
use std::hint::black_box;

fn hcst(n: usize) -> BenchParams {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../config/hcst-t.toml");
    let table: toml::Table =
        toml::from_str(&std::fs::read_to_string(path).expect("config")).expect("TOML");
    let mut p: BenchParams = table["optics"].clone().try_into().expect("[optics]");
    p.pupil_samples = n;
    p
}

fn jacobians(c: &mut Criterion) {
    let mut g = c.benchmark_group("jacobian");
    g.sample_size(10);
    for n in [64usize, 128, 256] {
        let bench = Bench::new(&hcst(n), &Band::mono(635.0)).expect("bench");
        let illum = bench.dm().illuminated(bench.pupil());
        let acts: Vec<usize> = (0..144).filter(|&k| illum[k]).collect();
        let u = DVector::zeros(144);
        let e = bench.pupil_field(0, &bench.dm().surface(&u));
        let fib = Elements::fibxels(&bench, 0);
        let px = pixels_in_disc(&bench, [4.0, 0.0], 0.5);
        // The adjoint pixel Jacobian includes building the per-pixel adjoints
        // (one vortex adjoint per pixel), as a first linearisation does.
        g.bench_with_input(BenchmarkId::new("fibxel_adjoint", n), &n, |b, _| {
            b.iter(|| black_box(fib.jacobian(&bench, &e, &acts)))
        });
        g.bench_with_input(BenchmarkId::new("fibxel_fd", n), &n, |b, _| {
            b.iter(|| black_box(fib.jacobian_fd(&bench, &u, &acts, 1e-11)))
        });
        g.bench_with_input(
            BenchmarkId::new(format!("pixel{}_adjoint_with_setup", px.len()), n),
            &n,
            |b, _| {
                b.iter(|| black_box(Elements::pixels(&bench, 0, &px).jacobian(&bench, &e, &acts)))
            },
        );
        let pel = Elements::pixels(&bench, 0, &px);
        g.bench_with_input(
            BenchmarkId::new(format!("pixel{}_adjoint_relinearise", px.len()), n),
            &n,
            |b, _| b.iter(|| black_box(pel.jacobian(&bench, &e, &acts))),
        );
        g.bench_with_input(
            BenchmarkId::new(format!("pixel{}_fd", px.len()), n),
            &n,
            |b, _| b.iter(|| black_box(pel.jacobian_fd(&bench, &u, &acts, 1e-11))),
        );
    }
    g.finish();
}

fn step_and_estimate(c: &mut Criterion) {
    let bench = Bench::new(&hcst(128), &Band::mono(635.0)).expect("bench");
    let illum = bench.dm().illuminated(bench.pupil());
    let acts: Vec<usize> = (0..144).filter(|&k| illum[k]).collect();
    let e = bench.pupil_field(0, &DMatrix::zeros(128, 128));
    let jac = Elements::fibxels(&bench, 0).jacobian(&bench, &e, &acts);
    let mut solver = EfcSolver::new(&jac).expect("solver");
    let x = [C64::new(1e-3, -2e-3)];
    solver.step(&x, -3.0, 1.0).expect("step");
    c.bench_function("efc_step_fiber_80act_cached", |b| {
        b.iter(|| black_box(solver.step(black_box(&x), -3.0, 1.0)))
    });
    let px = pixels_in_disc(&bench, [4.0, 0.0], 1.5);
    let pjac = Elements::pixels(&bench, 0, &px).jacobian(&bench, &e, &acts);
    let mut psolver = EfcSolver::new(&pjac).expect("solver");
    let xp = vec![C64::new(1e-3, -2e-3); px.len()];
    psolver.step(&xp, -3.0, 1.0).expect("step");
    c.bench_function(&format!("efc_step_pixel{}_80act_cached", px.len()), |b| {
        b.iter(|| black_box(psolver.step(black_box(&xp), -3.0, 1.0)))
    });
    c.bench_function(&format!("efc_factor_pixel{}_80act", px.len()), |b| {
        b.iter(|| black_box(EfcSolver::new(&pjac)))
    });
    let resp = vec![vec![C64::new(2e-3, 1e-3)], vec![C64::new(-1e-3, 2e-3)]];
    c.bench_function("pairwise_estimate_1fibxel_2pairs", |b| {
        b.iter(|| {
            let mut est = PairwiseEstimator::new(1, 2);
            est.begin(resp.clone());
            for k in 0..2 {
                for (sign, v) in [(Sign::Plus, 3e-6), (Sign::Minus, 1e-6)] {
                    est.update(&Measurement::Intensity {
                        step: Step::Probe { k, sign },
                        values: vec![v],
                    })
                    .expect("update");
                }
            }
            black_box(est.estimate().expect("estimate"))
        })
    });
}

criterion_group!(benches, jacobians, step_and_estimate);
criterion_main!(benches);
