//! The paper's studies as tests: estimation with noise, fiber versus pixel
//! EFC in a 10 % band, and the tip-tilt sensitivity of the fiber null.

use crate::common;
use common::*;
use efc_optics::Band;
use efc_wfsc::noise::PhotodiodeNoise;
use efc_wfsc::sim::{EstimatorKind, Mode, PlantParams, Simulation};

/// With photon, read and dark noise, the pairwise estimate error falls as the
/// photon count grows (mean over seeds; ~1/√N: 100× more photons must give
/// at least 5× less error; measured 6.7× and 8.5×, 0.081 → 0.012 → 0.0014,
/// short of 10× as the read and dark noise add). The ADC (32 bits over
/// NI = 1) is far below the photon noise here.
#[test]
fn pairwise_error_shrinks_with_photons() {
    let mono = Band::mono(635.0);
    let mut errs = Vec::new();
    for electrons in [1e5, 1e7, 1e9] {
        let mut sum = 0.0;
        for seed in 0..4 {
            let plant = PlantParams {
                photodiode: Some(PhotodiodeNoise {
                    electrons_at_p0: electrons,
                    read_noise_e: 2.0,
                    dark_e: 5.0,
                    adc_bits: 32,
                    full_scale_e: electrons,
                }),
                ..PlantParams::default()
            };
            let mut s = settings(Mode::Fiber, EstimatorKind::Pairwise, 1, plant);
            s.seed = seed;
            let mut sim = Simulation::new(&optics(64), &mono, &mono, s).unwrap();
            sum += sim.run(|_| {}).unwrap()[0].estimate_error;
        }
        errs.push(sum / 4.0);
    }
    eprintln!("estimate errors {errs:?}");
    assert!(
        errs[0] > 5.0 * errs[1] && errs[1] > 5.0 * errs[2],
        "errors {errs:?}"
    );
}

fn final_band(mode: Mode, control: &Band, eval: &Band) -> (f64, f64) {
    let s = settings(mode, EstimatorKind::Perfect, 8, PlantParams::default());
    let mut sim = Simulation::new(&optics(64), eval, control, s).unwrap();
    let r = sim.run(|_| {}).unwrap();
    let last = r.last().unwrap();
    (last.band.smf_ni[0], last.band.pixel_aperture_ni[0])
}

/// Same speckle field, 10 % band around λ0, perfect estimation: control at λ0
/// only and with the Jacobian stacked over the band, fiber and pixel mode.
/// Multi-wavelength fiber EFC reaches a lower band-averaged SMF NI than pixel
/// EFC (either way), and after fiber EFC the pixel-aperture NI stays above
/// the SMF NI. Measured (RESULTS.md): fiber multi-λ 5.6e-10, pixel
/// multi-λ 7.7e-9 (14×), pixel λ0 3.6e-8, fiber λ0 3.6e-6 (6400×: a null
/// made at λ0 only is chromatic); the test asks for 5× and 1000×.
#[test]
fn fiber_versus_pixel_in_a_10_percent_band() {
    let eval = band(603.25, 666.75, 5);
    let mono = Band::mono(635.0);
    let fiber_mono = final_band(Mode::Fiber, &mono, &eval);
    let fiber_multi = final_band(Mode::Fiber, &eval, &eval);
    let pixel_mono = final_band(Mode::Pixel, &mono, &eval);
    let pixel_multi = final_band(Mode::Pixel, &eval, &eval);
    eprintln!(
        "band SMF NI, pixel-aperture NI: fiber λ0 {fiber_mono:?}, fiber multi-λ {fiber_multi:?}, pixel λ0 {pixel_mono:?}, pixel multi-λ {pixel_multi:?}"
    );
    assert!(fiber_multi.0 < pixel_mono.0 / 5.0 && fiber_multi.0 < pixel_multi.0 / 5.0);
    assert!(fiber_mono.0 > 1000.0 * fiber_multi.0);
    assert!(fiber_multi.1 > fiber_multi.0 && fiber_mono.1 > fiber_mono.0);
}

/// After a monochromatic fiber-EFC null, displacing the fiber by r degrades
/// the SMF NI quadratically, NI(r) = NI(0) + a_d r² (the null is a zero of
/// the fibxel, which is linear in r near it), with a_d depending on the
/// direction d (paper §5.1, Fig. 5): the coefficient from r = 0.2 %, 0.5 %
/// and 1 % λ0/D agrees to QUAD_SPREAD, and the steepest direction's is
/// 4.82 times the flattest's (measured at N = 64; the test allows 10 %).
#[test]
fn tiptilt_degradation_grows_and_depends_on_direction() {
    let mono = Band::mono(635.0);
    let s = settings(
        Mode::Fiber,
        EstimatorKind::Perfect,
        6,
        PlantParams::default(),
    );
    let mut sim = Simulation::new(&optics(64), &mono, &mono, s).unwrap();
    sim.run(|_| {}).unwrap();
    let null = sim.displaced_smf_ni([0.0, 0.0])[0];
    // Measured at N = 64: a_d from the three displacements agree within
    // 5.5e-3 to 1.4e-2.
    const QUAD_SPREAD: f64 = 0.05;
    let mut coef = Vec::new();
    for d in 0..8 {
        let th = d as f64 * std::f64::consts::FRAC_PI_4;
        let ni = |r: f64| sim.displaced_smf_ni([r * th.cos(), r * th.sin()])[0];
        let k: Vec<f64> = [0.002, 0.005, 0.01]
            .iter()
            .map(|&r| (ni(r) - null) / (r * r))
            .collect();
        let (lo, hi) = k
            .iter()
            .fold((f64::INFINITY, 0.0f64), |(l, h), v| (l.min(*v), h.max(*v)));
        eprintln!("direction {d}: a {k:?} (spread {:.2e})", hi / lo - 1.0);
        assert!(
            lo > 0.0 && hi / lo - 1.0 <= QUAD_SPREAD,
            "direction {d}: (NI − null)/r² = {k:?}: not quadratic (null {null:e})"
        );
        coef.push(k[2]);
    }
    let max = coef.iter().cloned().fold(0.0, f64::max);
    let min = coef.iter().cloned().fold(f64::INFINITY, f64::min);
    eprintln!(
        "null {null:e}; a per direction {coef:?}; max/min {:.2}",
        max / min
    );
    assert!(
        (max / min / 4.82 - 1.0).abs() <= 0.1,
        "direction dependence: max/min {:.2}, measured 4.82",
        max / min
    );
}
