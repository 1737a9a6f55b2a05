//! The step-index fiber's LP modes (efc_optics::lp): the characteristic
//! equation's roots against an independent bisection and the cutoff, the
//! sampled modes' orthonormality, the Gaussian approximation's known
//! coupling (Marcuse 1977), the mode's size against V(λ), the overlap's
//! adjoint, the bench with several ports, and the config's errors.

use crate::common;
use efc_optics::fiber::{FiberMode, FiberParams};
use efc_optics::lp::{LpMode, ModeParams, Parity, StepIndexParams, bessel_zero, solve_u};
use efc_optics::operator::{LinearOperator, dot_test};
use efc_optics::rng::SeededRng;
use efc_optics::{Band, Bench, C64, Field, Grid};
use puruspe::{Jn, Kn};

/// J_n for any integer n (J_{−1} = −J_1).
fn j(n: i64, x: f64) -> f64 {
    let v = Jn(n.unsigned_abs() as u32, x);
    if n < 0 && n % 2 != 0 { -v } else { v }
}

/// K_n for any integer n (K_{−1} = K_1).
fn k(n: i64, x: f64) -> f64 {
    Kn(n.unsigned_abs() as u32, x)
}

/// Zeros of J_n [dimensionless] (Abramowitz & Stegun, Table 9.5).
const J0_1: f64 = 2.404_825_557_695_773;
const J1_1: f64 = 3.831_705_970_207_512;
const J0_2: f64 = 5.520_078_110_286_311;
const J2_1: f64 = 5.135_622_301_840_683;

/// The other form of the characteristic equation (by the recurrences
/// J_{l−1} + J_{l+1} = 2l/x J_l, K_{l−1} − K_{l+1} = −2l/x K_l):
/// u J_{l+1}(u)/J_l(u) − w K_{l+1}(w)/K_l(w) = 0, solved by plain bisection.
fn bisect_other_form(l: i64, v: f64, lo: f64, hi: f64) -> f64 {
    let f = |u: f64| {
        let w = (v * v - u * u).sqrt();
        u * j(l + 1, u) / j(l, u) - w * k(l + 1, w) / k(l, w)
    };
    let (mut a, mut b) = (lo, hi);
    let fa = f(a);
    for _ in 0..200 {
        let mid = 0.5 * (a + b);
        if (f(mid) < 0.0) == (fa < 0.0) {
            a = mid;
        } else {
            b = mid;
        }
    }
    0.5 * (a + b)
}

#[test]
fn bessel_functions_and_zeros_match_tables() {
    // A&S Tables 9.1, 9.8: J0(1), K0(1), K1(1).
    assert!((Jn(0, 1.0) - 0.765_197_686_557_966_6).abs() < 1e-14);
    assert!((Kn(0, 1.0) - 0.421_024_438_240_708_3).abs() < 1e-14);
    assert!((Kn(1, 1.0) - 0.601_907_230_197_234_6).abs() < 1e-14);
    for (n, kk, want) in [(0, 1, J0_1), (1, 1, J1_1), (0, 2, J0_2), (2, 1, J2_1)] {
        let z = bessel_zero(n, kk);
        assert!((z - want).abs() < 1e-12, "j_{n},{kk} = {z}, table {want}");
    }
    // Orders outside 0..=20 (n) and 1..=20 (k) have no answer, not a hang.
    assert!(
        bessel_zero(0, 0).is_nan() && bessel_zero(21, 1).is_nan() && bessel_zero(0, 21).is_nan()
    );
}

#[test]
fn characteristic_root_to_1e_9_against_bisection() {
    // (l, m, V, the bracket of u: (cutoff, min(V, j_{l,m})))
    let cases = [
        (0, 1, 1.2, 0.0, 1.2),
        (0, 1, 2.0, 0.0, 2.0),
        (0, 1, 2.4, 0.0, 2.4),
        (0, 1, 3.5, 0.0, J0_1),
        (1, 1, 2.6, J0_1, 2.6),
        (1, 1, 3.5, J0_1, 3.5),
        (1, 1, 5.0, J0_1, J1_1),
        (0, 2, 4.5, J1_1, 4.5),
        (2, 1, 4.5, J1_1, 4.5),
    ];
    for (l, m, v, lo, hi) in cases {
        let u = solve_u(l, m, v).expect("guided");
        let li = i64::from(l);
        let w = (v * v - u * u).sqrt();
        // The brief's form: u J_{l−1}/J_l + w K_{l−1}/K_l = 0.
        let residual = u * j(li - 1, u) / j(li, u) + w * k(li - 1, w) / k(li, w);
        let eps = 1e-12 * hi;
        let reference = bisect_other_form(li, v, lo + eps, hi - eps);
        eprintln!(
            "LP{l}{m} V = {v}: u = {u:.12}, bisection {reference:.12}, residual {residual:.1e}"
        );
        assert!(
            residual.abs() < 1e-9,
            "LP{l}{m} V={v}: residual {residual:e}"
        );
        assert!(
            (u - reference).abs() < 1e-9,
            "LP{l}{m} V={v}: u {u}, bisection {reference}"
        );
        assert!(
            u > lo && u < hi,
            "LP{l}{m} V={v}: u {u} outside ({lo}, {hi})"
        );
    }
}

#[test]
fn lp11_reaches_its_cutoff() {
    // LP11 at its cutoff V = j_{0,1}: u → V (w → 0) from above; not guided below.
    for (dv, tol) in [(1e-2, 2e-2), (1e-3, 3e-3), (1e-5, 1e-4)] {
        let v = J0_1 * (1.0 + dv);
        let u = solve_u(1, 1, v).expect("guided");
        eprintln!("LP11 V = j01·(1 + {dv:e}): 1 − u/V = {:.2e}", 1.0 - u / v);
        assert!(u < v && 1.0 - u / v < tol, "V={v}: u {u}");
    }
    assert!(solve_u(1, 1, J0_1 * (1.0 - 1e-6)).is_err());
    assert!(solve_u(1, 1, 2.0).is_err());
    assert!(solve_u(0, 2, 3.8).is_err());
}

/// A few-mode fiber at λ0 = 635 nm: V = 3.5 (LP01, LP11 guided; LP21 and
/// LP02 cut off at 3.832).
fn few_mode(l: u32, parity: Parity) -> StepIndexParams {
    let na = 0.12;
    let lambda0_um = 0.635;
    StepIndexParams {
        core_radius_um: 3.5 * lambda0_um / (2.0 * std::f64::consts::PI * na),
        na,
        f_number: 4.0,
        l,
        m: 1,
        parity,
    }
}

#[test]
fn sampled_modes_are_orthonormal_to_1e_6() {
    let pos = [4.0, 0.0];
    let fibers = [
        few_mode(0, Parity::Cos),
        few_mode(1, Parity::Cos),
        few_mode(1, Parity::Sin),
    ];
    let modes: Vec<LpMode> = fibers
        .iter()
        .map(|f| LpMode::of(f, 635.0, 635e-9).expect("guided"))
        .collect();
    // Each on its own bench window: ∫|Ψ|² = 1.
    for (f, lp) in fibers.iter().zip(&modes) {
        let m = FiberMode::lp(lp, pos);
        let p = m.mode.power();
        eprintln!(
            "LP{}{} {:?}: V = {:.3}, window ±{:.3} λ0/D, {} samples, power − 1 = {:.1e}",
            f.l,
            f.m,
            f.parity,
            lp.v,
            lp.tail_radius(),
            m.grid().n,
            p - 1.0
        );
        assert!((p - 1.0).abs() < 1e-6, "power {p}");
    }
    // All three on the widest window, at its spacing: the Gram matrix is I.
    let widest = modes
        .iter()
        .map(|lp| *FiberMode::lp(lp, pos).grid())
        .fold(None::<Grid>, |acc, g| match acc {
            Some(a) if a.n as f64 * a.dx >= g.n as f64 * g.dx => Some(a),
            _ => Some(g),
        })
        .expect("three grids");
    let fields: Vec<Field> = modes
        .iter()
        .map(|lp| FiberMode::lp_on(lp, pos, widest).mode)
        .collect();
    let mut worst = 0.0f64;
    for (a, fa) in fields.iter().enumerate() {
        for (b, fb) in fields.iter().enumerate() {
            let g = fa.inner(fb);
            let want = if a == b { 1.0 } else { 0.0 };
            worst = worst.max((g - C64::new(want, 0.0)).norm());
        }
    }
    eprintln!("Gram matrix − I: max {worst:.1e}");
    assert!(worst < 1e-6, "Gram − I = {worst:e}");
}

/// The normalised Gaussian of 1/e amplitude radius `w` on `grid` about `pos`.
fn gaussian_field(grid: Grid, pos: [f64; 2], w: f64) -> Field {
    grid.field(|x, y| {
        let r2 = (x - pos[0]).powi(2) + (y - pos[1]).powi(2);
        C64::new(
            (2.0 / (std::f64::consts::PI * w * w)).sqrt() * (-r2 / (w * w)).exp(),
            0.0,
        )
    })
}

/// Marcuse's (1977) Gaussian fit of LP01: w/a = 0.65 + 1.619 V^−1.5 + 2.879 V^−6.
fn marcuse(v: f64) -> f64 {
    0.65 + 1.619 * v.powf(-1.5) + 2.879 * v.powi(-6)
}

/// The waist [λ0/D] of the Gaussian with the largest overlap with `m`
/// (golden-section search in [lo, hi]), and that overlap |⟨Ψ, G⟩|².
fn best_gaussian(m: &FiberMode, pos: [f64; 2], lo: f64, hi: f64) -> (f64, f64) {
    let eta = |w: f64| m.mode.inner(&gaussian_field(*m.grid(), pos, w)).norm_sqr();
    let g = (5f64.sqrt() - 1.0) / 2.0;
    let (mut a, mut b) = (lo, hi);
    for _ in 0..40 {
        let c = b - g * (b - a);
        let d = a + g * (b - a);
        if eta(c) > eta(d) {
            b = d;
        } else {
            a = c;
        }
    }
    let w = 0.5 * (a + b);
    (w, eta(w))
}

/// |⟨LP01, G_w⟩|² by Simpson's rule in r (a 1-D integral, independent of
/// the 2-D sampling): 2π ∫ N F(r/a) · √(2/(π w²)) e^{−r²/w²} r dr, squared.
fn radial_coupling(v: f64, a: f64, w: f64) -> f64 {
    let lp = LpMode::new(0, 1, Parity::Cos, v, a).expect("guided");
    let f = |r: f64| {
        lp.norm
            * lp.radial(r / a)
            * (2.0 / (std::f64::consts::PI * w * w)).sqrt()
            * (-(r * r) / (w * w)).exp()
            * r
    };
    let (r_max, n) = (12.0 * w, 200_000);
    let h = r_max / n as f64;
    let mut sum = f(0.0) + f(r_max);
    for i in 1..n {
        sum += f(i as f64 * h) * if i % 2 == 1 { 4.0 } else { 2.0 };
    }
    (2.0 * std::f64::consts::PI * sum * h / 3.0).powi(2)
}

#[test]
fn gaussian_approximation_couples_as_marcuse_says() {
    // Marcuse (BSTJ 56, 703, 1977) fitted w/a = 0.65 + 1.619 V^−1.5 +
    // 2.879 V^−6 to the best-overlap Gaussian waist over 1.2 ≤ V ≤ 2.4, to
    // about 1 %: the sampled LP01's best waist must agree to 1 %. Its power
    // coupling with that Gaussian is ≥ 0.99 for V ≥ 2 (measured: 0.9916 at
    // V = 2, 0.9966 at 2.4); below, the K_0 tail is too long for a Gaussian
    // (measured: 0.944 at V = 1.2, 0.986 at 1.8), checked here against a
    // 1-D radial quadrature of the same overlap to 1e-6.
    let a = 0.7; // core radius [λ0/D]
    let pos = [0.0, 0.0];
    let mut rows = Vec::new();
    for v in [1.2, 1.4, 1.6, 1.8, 2.0, 2.2, 2.4] {
        let lp = LpMode::new(0, 1, Parity::Cos, v, a).expect("guided");
        let m = FiberMode::lp(&lp, pos);
        let w_m = marcuse(v) * a;
        let eta = m
            .mode
            .inner(&gaussian_field(*m.grid(), pos, w_m))
            .norm_sqr();
        let (w_best, eta_best) = best_gaussian(&m, pos, 0.5 * w_m, 1.5 * w_m);
        eprintln!(
            "V = {v}: Marcuse w/a {:.4}, coupling {eta:.5}; best w/a {:.4}, coupling {eta_best:.5}",
            w_m / a,
            w_best / a
        );
        rows.push((v, eta, eta_best, w_best / w_m));
    }
    for (v, eta, eta_best, ratio) in rows {
        let radial = radial_coupling(v, a, marcuse(v) * a);
        assert!(
            (eta - radial).abs() < 1e-6,
            "V={v}: 2-D {eta}, radial {radial}"
        );
        if v >= 2.0 {
            assert!(eta >= 0.99, "V={v}: coupling {eta}");
        }
        assert!(eta <= eta_best + 1e-12 && eta_best <= 1.0 + 1e-9);
        assert!(
            (ratio - 1.0).abs() < 0.01,
            "V={v}: best w / Marcuse's {ratio}"
        );
    }
}

#[test]
fn mode_size_follows_v_of_lambda() {
    // An SMF with V = 2.2 at λ0 = 635 nm; at 600 and 650 nm its core is the
    // same in λ0/D and V = 2.2 λ0/λ, so the mode's size (its best Gaussian
    // waist) follows Marcuse's w(V) (to his formula's 1 %), and is larger
    // at the longer wavelength.
    let na = 0.12;
    let fiber = StepIndexParams {
        core_radius_um: 2.2 * 0.635 / (2.0 * std::f64::consts::PI * na),
        na,
        f_number: 4.0,
        l: 0,
        m: 1,
        parity: Parity::Cos,
    };
    let a = fiber.core_radius_lam0_d(635.0);
    let pos = [4.0, 0.0];
    let f = FiberParams {
        position_lam0_d: pos,
        mode_fwhm_lam0_d: None,
        mode: Some(ModeParams::StepIndex(fiber.clone())),
    };
    let mut sizes = Vec::new();
    for nm in [600.0, 650.0] {
        let v = fiber.v_number(nm * 1e-9);
        assert!((v - 2.2 * 635.0 / nm).abs() < 1e-12);
        let m = FiberMode::at_wavelength(&f, 635.0, nm * 1e-9).expect("guided");
        let (w, _) = best_gaussian(&m, pos, 0.5 * a, 2.0 * a);
        let want = marcuse(v) * a;
        eprintln!("{nm} nm: V = {v:.4}, best waist {w:.4} λ0/D, Marcuse {want:.4}");
        assert!(
            (w / want - 1.0).abs() < 0.01,
            "{nm} nm: w {w}, Marcuse {want}"
        );
        sizes.push((w, want));
    }
    let (r, r_want) = (sizes[1].0 / sizes[0].0, sizes[1].1 / sizes[0].1);
    eprintln!("w(650)/w(600) = {r:.5}, Marcuse {r_want:.5}");
    assert!(
        r > 1.0 && (r / r_want - 1.0).abs() < 0.005,
        "ratio {r}, Marcuse {r_want}"
    );
}

#[test]
fn lp_overlap_dot_product_test() {
    for parity in [Parity::Cos, Parity::Sin] {
        let lp = LpMode::of(&few_mode(1, parity), 635.0, 620e-9).expect("guided");
        let mode = FiberMode::lp(&lp, [3.0, -1.0]);
        let e = SeededRng::new(5).complex_field(*mode.grid());
        let rel = dot_test(&mode, &e, &C64::new(0.3, -1.7));
        assert!(rel < 1e-13, "{parity:?}: {rel:e}");
        // The adjoint of 1 is the mode itself: its power is 1.
        let back = mode.adjoint(&C64::new(1.0, 0.0));
        eprintln!("{parity:?}: power − 1 = {:.1e}", back.power() - 1.0);
        assert!((back.power() - 1.0).abs() < 1e-6);
    }
}

/// HCST-T's [optics] with three ports at its fiber's position: LP01, LP11a,
/// LP11b of the few-mode fiber.
fn lantern(n: usize) -> efc_optics::BenchParams {
    let mut p = common::hcst(n);
    let pos = p.fibers[0].position_lam0_d;
    p.fibers = [(0, Parity::Cos), (1, Parity::Cos), (1, Parity::Sin)]
        .into_iter()
        .map(|(l, par)| FiberParams {
            position_lam0_d: pos,
            mode_fwhm_lam0_d: None,
            mode: Some(ModeParams::StepIndex(few_mode(l, par))),
        })
        .collect();
    p
}

#[test]
fn bench_with_three_lp_ports_has_exact_jacobians_per_wavelength() {
    let p = lantern(64);
    p.validate().expect("valid");
    let band = common::broad();
    let bench = Bench::new(&p, &band).expect("bench");
    let e_dm = SeededRng::new(9).complex_vector(p.dm.n_act * p.dm.n_act);
    let mut rng = SeededRng::new(3);
    let mut first_modes = Vec::new();
    for c in 0..bench.channels().len() {
        let ch = &bench.channels()[c];
        let e = bench.pupil_field(c, &nalgebra::DMatrix::zeros(64, 64));
        let jac = bench.fibxel_jacobian(c, &e);
        assert_eq!(jac.nrows(), 3);
        for f in 0..3 {
            let mode = &ch.fiber_modes[f];
            let train = bench
                .linearized_dm(c, &e)
                .then(bench.train(bench.fiber_readout(c, mode)));
            let rel = dot_test(&train, &e_dm, &rng.complex_normal());
            assert!(rel < 1e-10, "channel {c}, port {f}: {rel:e}");
            let row = train.adjoint(&C64::new(1.0, 0.0)).map(|v| v.conj());
            assert_eq!(jac.row(f).transpose(), row, "channel {c}, port {f}");
        }
        // Each port's mode is that of V(λ) at this channel's wavelength.
        for f in 0..3 {
            let want =
                FiberMode::at_wavelength(&p.fibers[f], 635.0, ch.wavelength_m).expect("guided");
            assert_eq!(
                ch.fiber_modes[f].mode.data, want.mode.data,
                "channel {c}, port {f}"
            );
        }
        first_modes.push(ch.fiber_modes[0].mode.power());
        // P0 is LP01's on axis: the same as a lone LP01 fiber's.
        assert!(ch.p0 > 0.3, "P0 {}", ch.p0);
    }
    // ... and so differs between the band's ends (V = 3.70 → 3.42).
    let (first, last) = (&bench.channels()[0], &bench.channels()[4]);
    assert!(first.fiber_modes[0].mode.data != last.fiber_modes[0].mode.data);
    assert!(first_modes.iter().all(|p| (p - 1.0).abs() < 1e-6));
}

#[test]
fn unguided_or_ambiguous_modes_are_config_errors() {
    let band = Band {
        wavelengths_m: vec![600e-9, 635e-9, 650e-9],
        weights: vec![1.0 / 3.0; 3],
    };
    // LP11 guided at 600 and 635 nm but cut off at 650 nm.
    let mut p = common::hcst(64);
    let mut s = few_mode(1, Parity::Cos);
    s.core_radius_um = J0_1 * 1.01 * 0.635 / (2.0 * std::f64::consts::PI * s.na);
    p.fibers[0].mode_fwhm_lam0_d = None;
    p.fibers[0].mode = Some(ModeParams::StepIndex(s));
    p.validate().expect("guided at λ0");
    let e = p.check_guided(&band).expect_err("cut off at 650 nm");
    assert_eq!(e.key, "fibers[0].mode");
    assert!(
        e.reason.contains("650.00 nm") && e.reason.contains("2.4048"),
        "{e}"
    );
    let msg = Bench::new(&p, &band).expect_err("not guided").to_string();
    assert!(
        msg.contains("fibers[0].mode") && msg.contains("650.00 nm"),
        "{msg}"
    );
    // Both kinds, or neither.
    let mut both = p.clone();
    both.fibers[0].mode_fwhm_lam0_d = Some(1.4);
    assert_eq!(both.validate().expect_err("both").key, "fibers[0].mode");
    let mut neither = p.clone();
    neither.fibers[0].mode = None;
    let e = neither.validate().expect_err("neither");
    assert_eq!(e.key, "fibers[0].mode_fwhm_lam0_d");
    assert!(e.reason.contains("missing field `mode_fwhm_lam0_d`"));
    // LP01 has no sin variant; m = 0 does not exist.
    let mut sin = p.clone();
    sin.fibers[0].mode = Some(ModeParams::StepIndex(few_mode(0, Parity::Sin)));
    assert_eq!(
        sin.validate().expect_err("sin").key,
        "fibers[0].mode.parity"
    );
    let mut m0 = few_mode(0, Parity::Cos);
    m0.m = 0;
    sin.fibers[0].mode = Some(ModeParams::StepIndex(m0));
    assert_eq!(sin.validate().expect_err("m = 0").key, "fibers[0].mode.m");
}

#[test]
fn mode_table_parses_from_toml() {
    let f: FiberParams = toml::from_str(
        "position_lam0_d = [4.0, 0.0]\n\
         mode = { kind = \"step_index\", core_radius_um = 2.0, na = 0.12, f_number = 4.0, l = 1, parity = \"sin\" }\n",
    )
    .expect("parses");
    let s = f.step_index().expect("step index");
    assert_eq!((s.l, s.m, s.parity), (1, 1, Parity::Sin));
    assert!(f.mode_fwhm_lam0_d.is_none() && f.waist().is_none());
    let bad = toml::from_str::<FiberParams>(
        "position_lam0_d = [4.0, 0.0]\nmode = { kind = \"step_index\", core_radius_um = 2.0, na = 0.12, f_number = 4.0, radius = 1 }\n",
    );
    assert!(bad.is_err_and(|e| e.to_string().contains("radius")));
    let bad_kind = toml::from_str::<FiberParams>(
        "position_lam0_d = [4.0, 0.0]\nmode = { kind = \"graded\", na = 0.12 }\n",
    );
    assert!(bad_kind.is_err_and(|e| e.to_string().contains("graded")));
}

#[test]
fn results_lp01_matches_the_shipped_gaussian_at_lambda0() {
    // RESULTS.md's step-index SMF (a = 1.853 µm, NA = 0.12, F# = 4.03;
    // V = 2.200 at 635 nm) against config/hcst-t.toml's Gaussian (amplitude
    // FWHM 1.4 λ0/D, w = 0.8408 λ0/D): the best waist agrees to 0.5 % and
    // the two modes couple ≥ 0.99.
    let s = StepIndexParams {
        core_radius_um: 1.853,
        na: 0.12,
        f_number: 4.03,
        l: 0,
        m: 1,
        parity: Parity::Cos,
    };
    let pos = [4.0, 0.0];
    let lp = LpMode::of(&s, 635.0, 635e-9).expect("guided");
    let m = FiberMode::lp(&lp, pos);
    let w_gauss = FiberParams::gaussian(pos, 1.4).waist().expect("Gaussian");
    let eta = m
        .mode
        .inner(&gaussian_field(*m.grid(), pos, w_gauss))
        .norm_sqr();
    let (w_best, _) = best_gaussian(&m, pos, 0.5 * w_gauss, 1.5 * w_gauss);
    eprintln!(
        "V = {:.4}, a = {:.4} λ0/D: coupling with the Gaussian {eta:.5}, best waist {w_best:.4} (Gaussian {w_gauss:.4})",
        lp.v, lp.core_radius
    );
    assert!((lp.v - 2.2).abs() < 1e-3);
    assert!(eta >= 0.99, "coupling {eta}");
    assert!(
        (w_best / w_gauss - 1.0).abs() < 0.005,
        "best waist {w_best}"
    );
}

#[test]
fn a_displaced_lp_port_is_its_mode_sampled_at_the_moved_position() {
    // The drift model and the tip-tilt study move a fiber: the bench's
    // moved step-index mode must be the LP mode sampled about the new
    // position (and the Gaussian's, the Gaussian sampled there).
    let p = lantern(64);
    let band = Band::mono(635.0);
    let bench = Bench::new(&p, &band).expect("bench");
    let offset = [0.013, -0.007];
    for f in 0..3 {
        let moved = bench.displaced_mode(0, f, offset).expect("a port");
        let s = p.fibers[f].step_index().expect("step index");
        let lp = LpMode::of(s, 635.0, 635e-9).expect("guided");
        let pos = p.fibers[f].position_lam0_d;
        let fresh = FiberMode::lp_on(&lp, [pos[0] + offset[0], pos[1] + offset[1]], *moved.grid());
        let worst = moved
            .mode
            .data
            .iter()
            .zip(fresh.mode.data.iter())
            .map(|(a, b)| (a - b).norm())
            .fold(0.0, f64::max);
        let peak = fresh.mode.data.iter().map(|v| v.norm()).fold(0.0, f64::max);
        assert!(worst <= 1e-12 * peak, "port {f}: {worst:e} of {peak:e}");
        assert!(bench.displaced_mode(0, 3, offset).is_none());
    }
}
