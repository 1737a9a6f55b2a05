//! Checks of the assembled bench: adjoint of the whole chain, linear response
//! of the fibxel to a DM poke, Jacobian against finite differences.

use efc_optics::chain::ONE;
use efc_optics::dm::DmParams;
use efc_optics::fiber::{FiberMode, FiberParams};
use efc_optics::params::{
    AberrationParams, CameraParams, CoronagraphParams, MetricParams, SurfaceMapParams,
};
use efc_optics::stops::LyotParams;
use efc_optics::{Band, Bench, BenchParams, C64, Field, LinearOperator, VortexParams, dot_test};
use nalgebra::{DMatrix, DVector};

fn params(n: usize) -> BenchParams {
    BenchParams {
        lambda0_nm: 635.0,
        pupil_samples: n,
        dm: DmParams {
            n_act: 12,
            act_across_pupil: 10.0,
            coupling: 0.15,
            illumination_threshold: 0.5,
        },
        coronagraph: CoronagraphParams {
            vortex: VortexParams::with_charge(4),
            lyot: LyotParams {
                diameter: 0.9,
                offset: [0.0, 0.0],
            },
        },
        fibers: vec![
            FiberParams::gaussian([4.0, 0.0], 1.4),
            FiberParams::gaussian([-2.5, 3.0], 1.4),
        ],
        camera: CameraParams {
            pixels_per_lam0_d: 3.2,
            n_pixels: 64,
        },
        aberrations: AberrationParams {
            surfaces: vec![SurfaceMapParams {
                rms_nm: 5.0,
                index: 3.0,
                seed: 3,
                knee_cycles_per_d: Some(5.0),
            }],
            amplitude: None,
            ..Default::default()
        },
        metrics: MetricParams {
            aperture_radius_lam0_d: 0.7,
        },
    }
}

fn random_field(grid: efc_optics::Grid, seed: u64) -> Field {
    let mut rng = efc_optics::rng::SeededRng::new(seed);
    grid.field(|_, _| C64::new(rng.normal(), rng.normal()))
}

/// The bench at 600 and 650 nm.
fn two_wavelength_bench() -> Bench {
    let band = Band {
        wavelengths_m: vec![600e-9, 650e-9],
        weights: vec![0.5, 0.5],
    };
    Bench::new(&params(64), &band).unwrap()
}

#[test]
fn whole_chain_dot_product_test() {
    let bench = two_wavelength_bench();
    for c in 0..2 {
        // The coronagraphic chain, pupil field → camera field: F_cam · L · V.
        let chain = bench.train(bench.camera_readout(c));
        let e = random_field(*bench.grid(), 4);
        assert_eq!(
            chain.forward(&e),
            bench.camera_field(c, &bench.coronagraph(&e))
        );
        let cam_grid = bench.channels()[c].camera.output().to_owned();
        let rel = dot_test(
            &chain,
            &random_field(*bench.grid(), 1),
            &random_field(cam_grid, 2),
        );
        assert!(rel < 1e-10, "camera chain: {rel:e}");
        // Fibxel chain: ⟨x(E), a⟩ = conj(x)·a must equal ⟨E, a·CᴴΨ⟩.
        let e = random_field(*bench.grid(), 3);
        let lyot = bench.vortex().forward(&e);
        let x = bench.fibxels(c, &lyot);
        for (f, xf) in x.iter().enumerate() {
            let a = C64::new(0.3, -1.7);
            let lhs = xf.conj() * a;
            let pm = &bench.channels()[c].pupil_modes[f];
            let rhs = e.inner(&Field {
                grid: pm.grid,
                data: pm.data.map(|v| v * a),
            });
            let rel = (lhs - rhs).norm() / (lhs.norm() + rhs.norm());
            assert!(rel < 1e-10, "fibxel chain fiber {f}: {rel:e}");
        }
    }
}

/// The dot-product test over the whole linearised train, actuators → DM
/// (linearised at an aberrated, non-flat pupil field) → vortex → Lyot stop →
/// camera field or fibxel, at each wavelength and for each fiber: the
/// relative mismatch is < 1e-10 (measured 1e-16 to 7e-15 at N = 64, the
/// rounding of the FFTs and MFT sums). The fibxel Jacobian is that train's
/// adjoint of 1, conjugated, bit for bit.
#[test]
fn whole_train_dot_product_test() {
    const TOLERANCE: f64 = 1e-10;
    let bench = two_wavelength_bench();
    let mut rng = efc_optics::rng::SeededRng::new(12);
    // A non-flat linearisation point: 2 nm rms of random actuator heights.
    let s0 = bench
        .dm()
        .surface(&rng.complex_vector(144).map(|v| 2e-9 * v.re));
    for c in 0..2 {
        let e = bench.pupil_field(c, &s0);
        let camera = bench
            .linearized_dm(c, &e)
            .then(bench.train(bench.camera_readout(c)));
        let cam_grid = *bench.channels()[c].camera.output();
        let rel = dot_test(
            &camera,
            &rng.complex_vector(144),
            &rng.complex_field(cam_grid),
        );
        eprintln!("channel {c}, camera train: {rel:.1e}");
        assert!(rel < TOLERANCE, "channel {c}, camera train: {rel:e}");
        let jac = bench.fibxel_jacobian(c, &e);
        for (f, fiber) in bench.params().fibers.iter().enumerate() {
            let mode = FiberMode::standard(fiber).expect("Gaussian");
            let train = bench
                .linearized_dm(c, &e)
                .then(bench.train(bench.fiber_readout(c, &mode)));
            let rel = dot_test(&train, &rng.complex_vector(144), &rng.complex_normal());
            eprintln!("channel {c}, fiber {f} train: {rel:.1e}");
            assert!(rel < TOLERANCE, "channel {c}, fiber {f} train: {rel:e}");
            let row = train.adjoint(&ONE).map(|v| v.conj());
            assert_eq!(jac.row(f).transpose(), row, "channel {c}, fiber {f}");
        }
    }
}

/// A small poke of actuator k by ε changes the fibxel by
/// ε (4π i/λ) C{E·h_k} to first order; the relative error of that prediction
/// is proportional to ε (halving ε halves it, within 10 %).
#[test]
fn dm_poke_changes_fibxel_to_first_order() {
    let bench = Bench::new(&params(64), &Band::mono(635.0)).unwrap();
    let n = bench.grid().n;
    let lambda = 635e-9;
    let flat = DMatrix::zeros(n, n);
    let x0 = bench.propagate(0, &flat).fibxels[0];
    let e = bench.pupil_field(0, &flat);
    let k = 5 * 12 + 8;
    let mut u = DVector::zeros(144);
    u[k] = 1.0;
    let h = bench.dm().surface(&u);
    // C{E·h_k}: propagate the pupil field times the influence function.
    let eh = Field {
        grid: e.grid,
        data: e.data.zip_map(&h, |v, hk| v * hk),
    };
    let lin = bench.fibxels(0, &bench.vortex().forward(&eh))[0]
        * C64::new(0.0, 4.0 * std::f64::consts::PI / lambda);
    let mut errs = Vec::new();
    for eps in [2e-9, 1e-9, 0.5e-9] {
        let x1 = bench.propagate(0, &(&h * eps)).fibxels[0];
        let rel = ((x1 - x0) - lin * eps).norm() / (lin * eps).norm();
        errs.push(rel);
    }
    assert!(errs[0] < 0.05, "relative error {errs:?}");
    for w in errs.windows(2) {
        let ratio = w[0] / w[1];
        assert!(
            (ratio - 2.0).abs() < 0.2,
            "error ratio {ratio} (errors {errs:?})"
        );
    }
}

/// The adjoint-method Jacobian equals central finite differences of the full
/// nonlinear model (relative error ∝ ε², < 1e-5 at ε = 0.1 nm), for every
/// fiber and wavelength, at a non-flat linearisation point.
#[test]
fn fibxel_jacobian_matches_finite_differences() {
    let band = Band {
        wavelengths_m: vec![605e-9, 645e-9],
        weights: vec![0.5, 0.5],
    };
    let bench = Bench::new(&params(64), &band).unwrap();
    let mut rng = efc_optics::rng::SeededRng::new(9);
    let u0 = DVector::from_fn(144, |_, _| 2e-9 * rng.normal());
    let s0 = bench.dm().surface(&u0);
    let eps = 1e-10;
    for c in 0..2 {
        let e = bench.pupil_field(c, &s0);
        let jac = bench.fibxel_jacobian(c, &e);
        assert_eq!(jac.shape(), (2, 144));
        for k in [0usize, 30, 66, 77, 100, 143] {
            let mut du = DVector::zeros(144);
            du[k] = eps;
            let xp = bench
                .propagate(c, &bench.dm().surface(&(&u0 + &du)))
                .fibxels;
            let xm = bench
                .propagate(c, &bench.dm().surface(&(&u0 - &du)))
                .fibxels;
            for f in 0..2 {
                let fd = (xp[f] - xm[f]) / (2.0 * eps);
                let an = jac[(f, k)];
                let scale = jac.row(f).iter().map(|v| v.norm()).fold(0.0, f64::max);
                let rel = (fd - an).norm() / scale;
                assert!(
                    rel < 1e-5,
                    "c={c} f={f} k={k}: fd {fd}, adjoint {an}, rel {rel:e}"
                );
            }
        }
    }
}

#[test]
fn mismatched_aberration_map_is_rejected() {
    let p = params(64);
    let ab = efc_optics::Aberrations::none(32);
    let err = Bench::with_aberrations(&p, &Band::mono(635.0), &ab).unwrap_err();
    assert!(err.to_string().contains("32×32"), "{err}");
    let mut ab = efc_optics::Aberrations::none(64);
    ab.phase_rad[(3, 7)] = f64::NAN;
    let err = Bench::with_aberrations(&p, &Band::mono(635.0), &ab).unwrap_err();
    assert!(err.to_string().contains("row 3, column 7"), "{err}");
}
