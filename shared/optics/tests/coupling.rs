//! The reported coupling efficiency P0 / (power through the Lyot stop) of
//! the clear bench against the continuous aperture: a uniform disc of the
//! stop's diameter coupled into the Gaussian mode, computed here by radial
//! quadrature in the pupil plane, where the mode's Fourier transform is a
//! Gaussian. It never exceeds the Airy–Gaussian maximum (≈ 0.8145, found
//! here by maximising the same quadrature over the mode size) and equals
//! the continuous value to 1e-3 at every wavelength of the broad band.

use crate::common;

use efc_optics::{Band, Bench, report};
use nalgebra::DMatrix;
use std::f64::consts::PI;

/// Coupling of a uniform disc of radius `r` [D] into the fiber mode of 1/e
/// amplitude radius `w` [λ/D]: the mode's pupil-plane image is
/// Ψ̃(ρ) = √(2π) w exp(−π² w² ρ²) (∫|Ψ̃|² = 1), so
/// η = (∫₀ʳ 2πρ Ψ̃ dρ)² / (π r²). Composite Simpson, 4000 intervals.
fn disc_coupling(w: f64, r: f64) -> f64 {
    let n = 4000;
    let h = r / n as f64;
    let f = |rho: f64| 2.0 * PI * rho * (2.0 * PI).sqrt() * w * (-(PI * w * rho).powi(2)).exp();
    let mut sum = f(0.0) + f(r);
    for i in 1..n {
        sum += f(i as f64 * h) * if i % 2 == 1 { 4.0 } else { 2.0 };
    }
    let overlap = sum * h / 3.0;
    overlap * overlap / (PI * r * r)
}

/// The maximum over the mode size of [`disc_coupling`] (golden section).
fn max_coupling() -> f64 {
    let g = (5f64.sqrt() - 1.0) / 2.0;
    let (mut a, mut b) = (0.3, 1.5);
    while b - a > 1e-9 {
        let (c, d) = (b - g * (b - a), a + g * (b - a));
        if disc_coupling(c, 0.5) > disc_coupling(d, 0.5) {
            b = d;
        } else {
            a = c;
        }
    }
    disc_coupling(0.5 * (a + b), 0.5)
}

/// Coupling of every channel of the clear (unaberrated) shipped bench at
/// `n` samples over `band`, with the continuous value at its wavelength.
fn check_clear_bench(n: usize, band: &Band, eta_max: f64) {
    let mut p = common::hcst(n);
    p.aberrations.surfaces.clear();
    p.aberrations.amplitude = None;
    let bench = Bench::new(&p, band).expect("bench");
    let r = p.coronagraph.lyot.diameter / 2.0;
    let w = p.fibers[0].waist().expect("Gaussian");
    let rep = report(&bench, &DMatrix::zeros(n, n));
    for (ch, cr) in bench.channels().iter().zip(&rep.channels) {
        let eta = cr.figures.coupling_efficiency;
        // The mode's waist in λ/D at this wavelength: w · λ0/λ.
        let want = disc_coupling(w * ch.scale, r);
        eprintln!(
            "N = {n}, {:.1} nm: coupling {eta:.5}, continuous {want:.5}",
            cr.wavelength_nm
        );
        assert!(eta <= eta_max, "coupling {eta} above the maximum {eta_max}");
        assert!(
            (eta - want).abs() <= 1e-3,
            "N = {n}, {} nm: coupling {eta}, continuous aperture {want}",
            cr.wavelength_nm
        );
    }
}

#[test]
fn coupling_is_the_continuous_apertures_and_below_the_maximum() {
    let eta_max = max_coupling();
    assert!((eta_max - 0.8145).abs() < 1e-4, "maximum {eta_max}");
    // The quadrature against the closed form 2(1 − e^{−β²})²/β², β = π w r.
    let b: f64 = PI * 0.84 * 0.45;
    let closed = 2.0 * (1.0 - (-b * b).exp()).powi(2) / (b * b);
    assert!((disc_coupling(0.84, 0.45) - closed).abs() < 1e-12);
    check_clear_bench(64, &common::broad(), eta_max);
    check_clear_bench(128, &Band::mono(635.0), eta_max);
    // The aberrated shipped bench couples less than the clear one.
    let p = common::hcst(64);
    let bench = Bench::new(&p, &Band::mono(635.0)).expect("bench");
    let eta = report(&bench, &DMatrix::zeros(64, 64))
        .band
        .coupling_efficiency;
    assert!(eta < eta_max, "aberrated coupling {eta}");
}
