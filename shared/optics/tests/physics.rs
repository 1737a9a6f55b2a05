//! Physics checks of the optical model against analytic results, independent
//! computations and conservation laws (tolerances stated with each test).

use efc_optics::fiber::{FiberMode, FiberParams, gaussian};
use efc_optics::stops::circle;
use efc_optics::vortex::VortexParams;
use efc_optics::{C64, Field, Grid, LinearOperator, Mft, Vortex, dot_test};
use std::f64::consts::PI;

fn disc_field(grid: &Grid, diameter: f64) -> Field {
    let a = circle(grid, diameter, 0.0, 0.0);
    Field {
        grid: *grid,
        data: a.map(|v| C64::new(v, 0.0)),
    }
}

/// First dark ring of the Airy pattern of an unobstructed pupil at 1.2197 λ/D
/// (first zero of J1(πr)/r), found within 1 %.
#[test]
fn airy_first_dark_ring() {
    let pupil = Grid::pupil(256);
    let e = disc_field(&pupil, 1.0);
    // Fine window along the +x axis from 1.0 to 1.45 λ/D (row n/2 is y = 0).
    let dx = 0.002;
    let n = 226;
    let win = Grid {
        n,
        dx,
        x0: 1.0,
        y0: -((n / 2) as f64) * dx,
    };
    let psf = Mft::new(pupil, win, 1.0).forward(&e).intensity();
    let row = n / 2;
    assert!(win.y(row).abs() < 1e-12);
    let (jmin, _) = (0..n)
        .map(|j| (j, psf[(row, j)]))
        .fold((0, f64::INFINITY), |a, b| if b.1 < a.1 { b } else { a });
    let r = win.x(jmin);
    assert!(
        (r - 1.2197).abs() / 1.2197 < 0.01,
        "first dark ring at {r} λ/D"
    );
    // The minimum is a true zero: ≤ 1e-4 of the peak (π/4)².
    assert!(psf[(row, jmin)] < 1e-4 * (PI / 4.0).powi(2));
}

/// Parseval on the physical pupil: the focal window holding the whole
/// (periodic) focal plane carries the pupil's energy to 1e-9.
#[test]
fn energy_conservation_pupil_to_focal() {
    let pupil = Grid::pupil(128);
    let e = disc_field(&pupil, 1.0);
    let period = 1.0 / pupil.dx;
    for m in [128, 256] {
        let focal = Grid::centered(m, period / m as f64);
        let f = Mft::new(pupil, focal, 1.0).forward(&e);
        let rel = (f.power() - e.power()).abs() / e.power();
        assert!(rel < 1e-9, "relative energy error {rel:e}");
    }
}

/// Coupling of the Airy PSF into a Gaussian mode versus the mode's 1/e
/// amplitude radius w, compared with the closed form obtained in the pupil
/// plane (the mode's Fourier transform is a Gaussian):
/// η(w) = 2 (1 − exp(−β²))² / β², β = π w a, a = D/2.
/// Maximum 81.45 % at w = 0.7136 λ/D (Shaklan & Roddier 1988).
#[test]
fn airy_coupling_into_gaussian_mode() {
    // A binary pupil: its power and its overlap are integrals over the same
    // set of samples (a grey edge would lower the power by ∫(A − A²)).
    let pupil = Grid::pupil(256);
    let e = pupil.field(|x, y| C64::new(if x * x + y * y <= 0.25 { 1.0 } else { 0.0 }, 0.0));
    let p_total = e.power();
    let analytic = |w: f64| {
        let b = PI * w * 0.5;
        2.0 * (1.0 - (-b * b).exp()).powi(2) / (b * b)
    };
    let mut best = (0.0, 0.0);
    for i in 0..=24 {
        let w = 0.55 + 0.0125 * i as f64;
        let fwhm = w * 2.0 * std::f64::consts::LN_2.sqrt();
        let fiber = FiberParams::gaussian([0.0, 0.0], fwhm);
        let mode = FiberMode::standard(&fiber).expect("Gaussian");
        let x = Mft::new(pupil, *mode.grid(), 1.0)
            .forward(&e)
            .inner(&mode.mode);
        let eta = x.norm_sqr() / p_total;
        // The pixelated pupil differs from the disc by < 1e-4 in area.
        assert!(
            (eta - analytic(w)).abs() < 1e-3,
            "w={w}: model {eta}, analytic {}",
            analytic(w)
        );
        if eta > best.0 {
            best = (eta, w);
        }
    }
    assert!(
        (best.0 - 0.8145).abs() < 2e-3,
        "maximum coupling {}",
        best.0
    );
    assert!((best.1 - 0.7136).abs() < 0.02, "optimum at w = {}", best.1);
}

/// Residual of a charge-`charge` vortex with a 0.99 D Lyot stop for a
/// circular pupil sampled with `n` samples across D (edge samples weighted by
/// area) and a source `tilt` λ/D off axis. As in HCIPy's own vortex test, the
/// stop keeps only samples wholly inside 0.99 D and the residual is measured in
/// the final focal plane within 32 λ/D (q = 4): the power that the pupil's
/// pixelated edge scatters beyond the field (1e-4 at n = 128, 2e-5 at
/// n = 256, falling as 1/n²) is a sampling artefact, not starlight a DM could
/// see. Returns (power in the field / non-coronagraphic power, peak NI).
fn vortex_residual(charge: i32, n: usize, tilt: f64) -> (f64, f64) {
    let pupil = Grid::pupil(n);
    let a = circle(&pupil, 1.0, 0.0, 0.0);
    let e = Field {
        grid: pupil,
        data: efc_optics::grid::matrix_from(&pupil, |i, j, x, _| {
            C64::from_polar(a[(i, j)], 2.0 * PI * tilt * x)
        }),
    };
    let stop = circle(&pupil, 0.99, 0.0, 0.0).map(|v| if v > 1.0 - 1e-9 { 1.0 } else { 0.0 });
    let v = Vortex::new(&VortexParams::with_charge(charge), pupil);
    let mut out = v.forward(&e);
    out.mul_real(&stop);
    let mut reference = e.clone();
    reference.mul_real(&stop);
    let prop = Mft::new(pupil, Grid::centered(256, 0.25), 1.0);
    let img = prop.forward(&out);
    let ref_img = prop.forward(&reference);
    (
        img.power() / reference.power(),
        img.intensity().max() / ref_img.intensity().max(),
    )
}

/// An even-charge vortex nulls a perfect circular pupil: < 1e-6 of the
/// non-coronagraphic power passes a 0.99 D Lyot stop into the 32 λ/D field,
/// and the peak normalized intensity there is < 1e-8 (n = 256).
#[test]
fn vortex_even_charges_null_circular_pupil() {
    for charge in [2, 4, 6] {
        let (power, peak) = vortex_residual(charge, 256, 0.0);
        assert!(power < 1e-6, "charge {charge}: power {power:e}");
        assert!(peak < 1e-8, "charge {charge}: peak NI {peak:e}");
    }
}

/// Odd charges do not null a circular pupil (measured: 31 % for charge 1 and
/// 1.7 % for charge 3 at n = 128).
#[test]
fn vortex_odd_charges_leak() {
    let (l1, _) = vortex_residual(1, 128, 0.0);
    let (l3, _) = vortex_residual(3, 128, 0.0);
    assert!(l1 > 0.1, "charge 1 leak {l1:e}");
    assert!(l3 > 1e-2, "charge 3 leak {l3:e}");
    assert!(l1 > l3);
}

/// A tilted source leaks as tilt^l for an even charge l: the charge-l vortex
/// rejects the Zernike modes with n + |m| < l, and the first term of
/// exp(i α x) it passes is of order α^(l/2) in amplitude. Fitted exponent
/// within 15 %.
#[test]
fn vortex_tilt_leak_scales_as_tilt_to_the_charge() {
    for (charge, a1) in [(2, 0.02), (4, 0.06)] {
        let a2 = 2.0 * a1;
        let (l1, _) = vortex_residual(charge, 256, a1);
        let (l2, _) = vortex_residual(charge, 256, a2);
        let slope = (l2 / l1).ln() / (a2 / a1).ln();
        assert!(
            (slope - charge as f64).abs() < 0.15 * charge as f64,
            "charge {charge}: leak {l1:e} → {l2:e}, exponent {slope}"
        );
    }
}

fn random_field(grid: Grid, seed: u64) -> Field {
    let mut rng = efc_optics::rng::SeededRng::new(seed);
    grid.field(|_, _| C64::new(rng.normal(), rng.normal()))
}

/// ⟨V x, y⟩ = ⟨x, Vᴴ y⟩ to 1e-10 for the multi-resolution vortex.
#[test]
fn vortex_dot_product_test() {
    let pupil = Grid::pupil(64);
    for charge in [1, 4] {
        let v = Vortex::new(&VortexParams::with_charge(charge), pupil);
        let rel = dot_test(&v, &random_field(pupil, 1), &random_field(pupil, 2));
        assert!(rel < 1e-10, "charge {charge}: {rel:e}");
    }
}

/// The fiber overlap taken in the focal plane (MFT to a window around the
/// fiber, quadrature with the sampled mode) equals the overlap taken in the
/// Lyot plane with the analytically back-propagated mode
/// b(x) = s w √(2π) exp(−π² w² s² |x|²) exp(2π i s x·ξ_f), to 1e-6.
#[test]
fn overlap_focal_equals_lyot_plane() {
    let pupil = Grid::pupil(128);
    let a = circle(&pupil, 1.0, 0.0, 0.0);
    let stop = circle(&pupil, 0.9, 0.0, 0.0);
    // An aberrated pupil so that the coronagraphic field at the fiber is not trivial.
    let e = Field {
        grid: pupil,
        data: efc_optics::grid::matrix_from(&pupil, |i, j, x, y| {
            C64::from_polar(
                a[(i, j)],
                0.3 * (7.0 * x + 3.0 * y).sin() + 0.2 * (11.0 * y).cos(),
            )
        }),
    };
    let v = Vortex::new(&VortexParams::with_charge(4), pupil);
    let mut lyot = v.forward(&e);
    lyot.mul_real(&stop);
    let fiber = FiberParams::gaussian([4.0, -1.0], 1.4);
    let w = fiber.waist().expect("Gaussian");
    for s in [1.0, 635.0 / 600.0] {
        let mode = FiberMode::new(&fiber, 128, 6.0).expect("Gaussian");
        let focal = Mft::new(pupil, *mode.grid(), s).forward(&lyot);
        let x_focal = mode.mode.inner(&focal);
        let b = pupil.field(|x, y| {
            let amp = s * w * (2.0 * PI).sqrt() * (-(PI * w * s).powi(2) * (x * x + y * y)).exp();
            C64::from_polar(amp, 2.0 * PI * s * (4.0 * x - y))
        });
        let x_lyot = b.inner(&lyot);
        let rel = (x_focal - x_lyot).norm() / x_lyot.norm();
        assert!(
            rel < 1e-6,
            "s={s}: focal {x_focal}, Lyot {x_lyot}, rel {rel:e}"
        );
        // And the mode samples agree with the analytic Gaussian at the centre.
        assert!((gaussian(&fiber, 4.0, -1.0) - (2.0 / (PI * w * w)).sqrt()).abs() < 1e-12);
    }
}
