//! The vortex's numerical sampling: accuracy against cost.
//!
//! For each sampling (level-0 FFT padding, number of refined MFT levels,
//! their window samples and refinement factor) of the charge-4 vortex of
//! HCST-T (`config/hcst-t.toml`, at λ0, N = 128 and 256 pupil samples):
//!
//! * cost: one application of the level-by-level operator
//!   ([`VortexLevels`], median wall time, and its FLOP estimate), the build
//!   of the convolution [`Vortex`] from it (once per bench), and one
//!   application of the convolution (the same for every sampling);
//! * the perfect-pupil floor (no aberrations, flat DM): the SMF NI at the
//!   configured fiber and the mean camera NI over the dark hole (the
//!   camera pixels within `control.dark_hole_radius_lam0_d` of the fiber),
//!   both exactly 0 for the continuous problem (an even charge on a
//!   circular pupil), so what they show is sampling and pupil pixelation;
//! * the configured (aberrated) bench, flat DM: the SMF NI and the
//!   pixel-aperture NI at the fiber, relative to the converged reference
//!   (the last row: FFT ×8, five 256-sample levels ×4).
//!
//! Run: `cargo run --release -p efc-optics --example vortex_sampling
//! [-- --sizes 128 256]`

#[path = "../tests/common/mod.rs"]
mod common;

use efc_optics::{
    Aberrations, Band, Bench, BenchParams, Field, LinearOperator, Vortex, VortexLevels,
    VortexParams,
};
use nalgebra::DMatrix;
use std::hint::black_box;
use std::time::Instant;

/// Median wall time [ms] of `reps` runs of `f` after one warm-up run.
fn median_ms<T>(reps: usize, mut f: impl FnMut() -> T) -> f64 {
    black_box(f());
    let mut t: Vec<f64> = (0..reps)
        .map(|_| {
            let t0 = Instant::now();
            black_box(f());
            t0.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    t.sort_by(f64::total_cmp);
    t[t.len() / 2]
}

/// SMF NI at fiber 0, pixel-aperture NI at fiber 0 and the mean camera NI
/// over the dark hole, flat DM, at λ0.
fn figures(bench: &Bench, dark_hole_radius: f64) -> (f64, f64, f64) {
    let n = bench.grid().n;
    let out = bench.propagate(0, &DMatrix::zeros(n, n));
    let ni = bench.normalized_intensities(0, &out);
    let ch = &bench.channels()[0];
    let cam = bench.camera_field(0, &out.lyot);
    let [fx, fy] = bench.params().fibers[0].position_lam0_d;
    let g = cam.grid;
    let (mut sum, mut count) = (0.0, 0usize);
    for i in 0..g.n {
        for j in 0..g.n {
            if (g.x(j) - fx).hypot(g.y(i) - fy) <= dark_hole_radius {
                sum += cam.data[(i, j)].norm_sqr() / ch.peak;
                count += 1;
            }
        }
    }
    (ni.smf[0], ni.pixel_aperture[0], sum / count as f64)
}

fn sampling(
    fft_pad: usize,
    levels: usize,
    window_samples: usize,
    level_scaling: f64,
) -> VortexParams {
    VortexParams {
        charge: 4,
        fft_pad,
        levels,
        window_samples,
        level_scaling,
    }
}

fn main() {
    let mut sizes = vec![128usize, 256];
    let args: Vec<String> = std::env::args().skip(1).collect();
    if let Some(k) = args.iter().position(|a| a == "--sizes") {
        sizes = args[k + 1..]
            .iter()
            .filter_map(|s| s.parse().ok())
            .collect();
    }
    let radius = common::table()["control"]["dark_hole_radius_lam0_d"]
        .as_float()
        .expect("control.dark_hole_radius_lam0_d");
    let settings = [
        sampling(4, 4, 128, 4.0),
        sampling(4, 4, 64, 4.0),
        sampling(2, 4, 64, 4.0),
        sampling(2, 5, 32, 4.0),
        sampling(4, 3, 128, 4.0),
        sampling(4, 4, 32, 4.0),
        sampling(8, 4, 128, 4.0),
        sampling(4, 5, 256, 4.0),
        sampling(4, 4, 128, 2.0),
        sampling(8, 5, 256, 4.0),
    ];
    println!(
        "| N | fft_pad | levels | window | scaling | levels-operator [ms] | est. GFLOP | \
         convolution build [ms] | floor SMF NI | floor camera NI (dark hole) | \
         aberrated SMF NI | rel. to ref. | aberrated pixel-aperture NI | rel. to ref. |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|");
    for &n in &sizes {
        let base: BenchParams = common::hcst(n);
        let band = Band::mono(base.lambda0_nm);
        let grid = efc_optics::Grid::pupil(n);
        let ab = Aberrations::generate(&base).expect("the configured aberrations");
        let e = Field {
            grid,
            data: DMatrix::from_fn(n, n, |i, j| {
                efc_optics::C64::from_polar(1.0 + ab.amplitude[(i, j)], ab.phase_rad[(i, j)])
            }),
        };
        let rows: Vec<_> = settings
            .iter()
            .map(|v| {
                let mut p = base.clone();
                p.coronagraph.vortex = v.clone();
                let levels = VortexLevels::new(v, grid);
                let reps = if v.window_samples >= 256 || v.fft_pad >= 8 {
                    3
                } else {
                    7
                };
                let t_levels = median_ms(reps, || levels.forward(&e));
                let t_build = median_ms(1, || Vortex::from_levels(&levels));
                let clean =
                    Bench::with_aberrations(&p, &band, &Aberrations::none(n)).expect("bench");
                let floor = figures(&clean, radius);
                let aberrated = Bench::with_aberrations(&p, &band, &ab).expect("bench");
                let ab_fig = figures(&aberrated, radius);
                (
                    v.clone(),
                    t_levels,
                    levels.flops() * 1e-9,
                    t_build,
                    floor,
                    ab_fig,
                )
            })
            .collect();
        let reference = rows.last().expect("a reference").5;
        for (v, t_levels, gflop, t_build, floor, abf) in &rows {
            println!(
                "| {n} | {} | {} | {} | {} | {t_levels:.2} | {gflop:.3} | {t_build:.0} | {:.3e} | {:.3e} | \
                 {:.5e} | {:+.2e} | {:.5e} | {:+.2e} |",
                v.fft_pad,
                v.levels,
                v.window_samples,
                v.level_scaling,
                floor.0,
                floor.2,
                abf.0,
                abf.0 / reference.0 - 1.0,
                abf.1,
                abf.1 / reference.1 - 1.0,
            );
        }
        let conv = Vortex::new(&base.coronagraph.vortex, grid);
        let t_conv = median_ms(21, || conv.forward(&e));
        println!(
            "\nN = {n}: one application of the convolution (any sampling): {t_conv:.3} ms, \
             est. {:.3} GFLOP\n",
            conv.flops() * 1e-9
        );
    }
}
