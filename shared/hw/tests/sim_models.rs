//! The simulated bench's pieces against independent computations: the
//! plant's light equals the bench model's SMF NI without lab effects; the
//! two circular polarizations agree for a mirror-symmetric pupil; leakage
//! adds the unmodulated beam's coupling; the photodiode's sample statistics
//! follow the noise model; a reading never mixes two DM states.

use efc_bus::schema::{MeasureRequest, READING_INCOMPLETE};
use efc_hw::detectors::PhotodiodeModel;
use efc_hw::integrator::Integrator;
use efc_hw::plant::Plant;
use efc_optics::rng::SeededRng;
use efc_optics::{Band, Bench, BenchParams, LinearOperator};
use efc_wfsc::noise::PhotodiodeNoise;
use efc_wfsc::sim::PlantParams;
use nalgebra::DMatrix;

fn optics(n: usize, aberrated: bool) -> BenchParams {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../config/hcst-t.toml");
    let table: toml::Table = toml::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    let mut p: BenchParams = table["optics"].clone().try_into().unwrap();
    p.pupil_samples = n;
    if !aberrated {
        p.aberrations.surfaces.clear();
        p.aberrations.amplitude = None;
    }
    p
}

#[test]
fn plant_without_lab_effects_equals_the_model() {
    let p = optics(64, true);
    let band = Band::mono(635.0);
    let plant = Plant::new(&p, &band, &PlantParams::default(), 1).unwrap();
    let bench = Bench::new(&p, &band).unwrap();
    let mut rng = SeededRng::new(5);
    let u: Vec<f64> = (0..144).map(|_| 2e-9 * rng.normal()).collect();
    let light = plant.light(&u, [0.0, 0.0]);
    let surface = bench
        .dm()
        .surface(&nalgebra::DVector::from_column_slice(&u));
    let out = bench.propagate(0, &surface);
    let ni = bench.normalized_intensities(0, &out);
    let rel = (light.fiber_power[0] - ni.smf[0]).abs() / ni.smf[0];
    assert!(
        rel < 1e-12,
        "plant {:e} vs model {:e}",
        light.fiber_power[0],
        ni.smf[0]
    );
    // The camera image is the model's, normalised by the peak.
    let cam = bench.camera_field(0, &out.lyot).intensity() / bench.channels()[0].peak;
    let n = light.camera_size;
    let max_err = (0..n * n)
        .map(|k| (light.camera[k] - cam[(k / n, k % n)]).abs())
        .fold(0.0, f64::max);
    assert!(max_err < 1e-15, "camera differs by {max_err:e}");
}

#[test]
fn polarizations_agree_for_a_symmetric_pupil_and_leakage_adds_the_unmodulated_beam() {
    let p = optics(64, false);
    let band = Band::mono(635.0);
    let base = Plant::new(&p, &band, &PlantParams::default(), 1).unwrap();
    let unpol = Plant::new(
        &p,
        &band,
        &PlantParams {
            opposite_polarization: 0.5,
            ..PlantParams::default()
        },
        1,
    )
    .unwrap();
    // A DM shape symmetric about the x axis (the fiber's axis): rows mirrored.
    let mut u = vec![0.0; 144];
    for r in 0..12 {
        for c in 0..12 {
            let y = r as f64 - 5.5;
            u[r * 12 + c] = 1e-9 * (0.7 * c as f64).cos() * (1.0 + 0.1 * y * y);
        }
    }
    let a = base.light(&u, [0.0, 0.0]).fiber_power[0];
    let b = unpol.light(&u, [0.0, 0.0]).fiber_power[0];
    assert!((a - b).abs() <= 1e-9 * a, "{a:e} vs {b:e}");

    // Leakage ε with a flat DM: |√(1−ε) x_V + √ε x_0|² / P0, x_0 the
    // unmodulated pupil field's fibxel, computed here from the bench.
    let eps = 1e-3;
    let leaky = Plant::new(
        &p,
        &band,
        &PlantParams {
            vortex_leakage: eps,
            ..PlantParams::default()
        },
        1,
    )
    .unwrap();
    let bench = Bench::new(&p, &band).unwrap();
    let e = bench.pupil_field(0, &DMatrix::zeros(64, 64));
    let xv = bench.fibxels(0, &bench.vortex().forward(&e))[0];
    let x0 = bench.fibxels(0, &e)[0];
    let want = ((1.0 - eps).sqrt() * xv + eps.sqrt() * x0).norm_sqr() / bench.channels()[0].p0;
    let got = leaky.light(&vec![0.0; 144], [0.0, 0.0]).fiber_power[0];
    assert!((got - want).abs() <= 1e-9 * want, "{got:e} vs {want:e}");
    assert!(got > 10.0 * base.light(&vec![0.0; 144], [0.0, 0.0]).fiber_power[0]);
}

/// A fraction η of the light in the other circular polarization sees the
/// opposite charge: on the aberrated optics with an asymmetric DM shape,
/// where the two charges couple very differently, the plant's SMF NI is
/// (1−η)·NI(+l) + η·NI(−l), each computed here on its own bench (the model
/// with charge +4 and with charge −4). Fails if the plant ignored η (it
/// would give NI(+l)).
#[test]
fn the_other_polarization_adds_its_share_of_the_opposite_charge() {
    let p = optics(64, true);
    let band = Band::mono(635.0);
    let eta = 0.25;
    let plant = Plant::new(
        &p,
        &band,
        &PlantParams {
            opposite_polarization: eta,
            ..PlantParams::default()
        },
        1,
    )
    .unwrap();
    let mut rng = SeededRng::new(11);
    let u: Vec<f64> = (0..144).map(|_| 2e-9 * rng.normal()).collect();
    let ni_of = |charge: i32| {
        let mut q = p.clone();
        q.coronagraph.vortex.charge = charge;
        let bench = Bench::new(&q, &band).unwrap();
        let surface = bench
            .dm()
            .surface(&nalgebra::DVector::from_column_slice(&u));
        let out = bench.propagate(0, &surface);
        bench.normalized_intensities(0, &out).smf[0]
    };
    let charge = p.coronagraph.vortex.charge;
    let (plus, minus) = (ni_of(charge), ni_of(-charge));
    // The two charges must differ for the test to see η at all.
    assert!(
        (plus - minus).abs() > 0.5 * plus.max(minus),
        "NI(+l) {plus:e} and NI(−l) {minus:e} too close to tell η"
    );
    let want = (1.0 - eta) * plus + eta * minus;
    let got = plant.light(&u, [0.0, 0.0]).fiber_power[0];
    assert!(
        (got - want).abs() <= 1e-9 * want,
        "plant {got:e}, (1−η)·NI(+l) + η·NI(−l) = {want:e} (NI(+l) {plus:e}, NI(−l) {minus:e})"
    );
}

#[test]
fn tip_tilt_moves_the_psf_by_the_commanded_amount() {
    // With the coronagraph's light, a TTM offset of the PSF by (4, 0) λ0/D
    // puts the residual core... check instead the camera image of the
    // leak: with ε close to 1 the image is the PSF; its peak moves by
    // tip · 3.2 px.
    let p = optics(64, false);
    let band = Band::mono(635.0);
    let plant = Plant::new(
        &p,
        &band,
        &PlantParams {
            vortex_leakage: 0.999,
            ..PlantParams::default()
        },
        1,
    )
    .unwrap();
    let peak_of = |tt: [f64; 2]| {
        let l = plant.light(&vec![0.0; 144], tt);
        let (k, _) = l
            .camera
            .iter()
            .enumerate()
            .fold((0, f64::MIN), |a, (k, &v)| if v > a.1 { (k, v) } else { a });
        ((k % l.camera_size) as f64, (k / l.camera_size) as f64)
    };
    let (x0, y0) = peak_of([0.0, 0.0]);
    let (x1, y1) = peak_of([2.5, -1.25]);
    let scale = p.camera.pixels_per_lam0_d;
    assert!(
        (x1 - x0 - 2.5 * scale).abs() <= 1.0,
        "x moved {} px",
        x1 - x0
    );
    assert!(
        (y1 - y0 + 1.25 * scale).abs() <= 1.0,
        "y moved {} px",
        y1 - y0
    );
}

/// The shipped `[plant.photodiode]` (per reading).
fn shipped_photodiode() -> PhotodiodeNoise {
    PhotodiodeNoise {
        electrons_at_p0: 1e9,
        read_noise_e: 10.0,
        dark_e: 100.0,
        adc_bits: 16,
        full_scale_e: 2e6,
    }
}

#[test]
fn photodiode_samples_follow_the_noise_model() {
    let noise = shipped_photodiode();
    let m = PhotodiodeModel::new(Some(&noise), 100);
    let mut rng = SeededRng::new(9);
    // Signals well above the read noise (the model clips at 0 e⁻, which biases
    // readings of a few electrons; `expected` ignores that clipping).
    for p in [1e-5, 1e-4] {
        let (mean, var) = m.expected(p);
        let n = 200_000;
        let mut sat = false;
        let xs: Vec<f64> = (0..n).map(|_| m.sample(&mut rng, p, &mut sat)).collect();
        let mu = xs.iter().sum::<f64>() / n as f64;
        let v = xs.iter().map(|x| (x - mu).powi(2)).sum::<f64>() / (n - 1) as f64;
        // 5σ on the mean; the variance within 3 % (its relative σ is √(2/n) ≈ 0.3 %).
        assert!(
            (mu - mean).abs() < 5.0 * (var / n as f64).sqrt(),
            "p {p:e}: mean {mu} vs {mean}"
        );
        assert!(
            (v / var - 1.0).abs() < 0.03,
            "p {p:e}: variance {v} vs {var}"
        );
        assert!(
            (m.relative_power(mu) - p).abs()
                < 5.0 * (var / n as f64).sqrt() * m.electrons_per_adu() / m.electrons_at_p0 + 1e-12
        );
        assert!(!sat);
    }
}

/// A reading — the sum of its `samples_per_reading` samples — has the
/// in-process loop's noise for the same `[plant.photodiode]`: photon, dark
/// and read noise once per reading (`PhotodiodeNoise::variance`), with the
/// quantisation of n small ADC steps instead of one large one. Analytic:
/// var = S + D + σ² + n g²/12 [e⁻²] for S signal and D dark electrons per
/// reading, g the per-sample step [e⁻]; checked over 20 000 readings of
/// 100 samples to 4 % (the estimate's relative σ is √(2/20 000) = 1 %),
/// and within 1 % of the in-process variance at 1e-5 of P0.
#[test]
fn a_reading_of_many_samples_has_the_in_process_readings_noise() {
    let noise = shipped_photodiode();
    let n = 100;
    let m = PhotodiodeModel::new(Some(&noise), n);
    let g = m.electrons_per_adu();
    let mut rng = SeededRng::new(11);
    for p in [1e-6, 1e-5] {
        let readings = 20_000;
        let mut sat = false;
        let sums: Vec<f64> = (0..readings)
            .map(|_| (0..n).map(|_| m.sample(&mut rng, p, &mut sat)).sum::<f64>() * g)
            .collect();
        let mu = sums.iter().sum::<f64>() / readings as f64;
        let v = sums.iter().map(|x| (x - mu).powi(2)).sum::<f64>() / (readings - 1) as f64;
        let want = 1e9 * p + 100.0 + 100.0 + n as f64 * g * g / 12.0;
        assert!((v / want - 1.0).abs() < 0.04, "p {p:e}: {v} e² vs {want}");
        let in_process = noise.variance(p) * 1e18;
        if p >= 1e-5 {
            assert!(
                (want / in_process - 1.0).abs() < 0.01,
                "{want} vs {in_process}"
            );
        }
        assert!(!sat);
    }
}

#[test]
fn a_reading_never_mixes_two_dm_states() {
    let mut integ = Integrator::new(0, 10, 1_000_000_000);
    let req = |seq, state| MeasureRequest {
        req_seq: seq,
        dm_applied_seq: state,
        samples: 10,
        ..Default::default()
    };
    integ.request(req(1, 5), 0);
    integ.request(req(2, 6), 0);
    // Samples of state 4 (not yet applied) are ignored, 3 samples of state 5
    // count, then the DM changes to 6: request 1 ends incomplete with
    // exactly those 3, and request 2 takes only state-6 samples.
    assert!(integ.samples(4, 0, 10, &[100.0; 7], f64::MAX).is_empty());
    assert!(
        integ
            .samples(5, 100, 10, &[1.0, 2.0, 3.0], f64::MAX)
            .is_empty()
    );
    let r = integ.samples(6, 200, 10, &[50.0; 12], f64::MAX);
    assert_eq!(r.len(), 2);
    assert_eq!(
        (r[0].req_seq, r[0].n, r[0].flags),
        (1, 3, READING_INCOMPLETE)
    );
    assert!((r[0].mean - 2.0).abs() < 1e-12 && (r[0].variance - 1.0).abs() < 1e-12);
    assert_eq!((r[1].req_seq, r[1].n, r[1].flags), (2, 10, 0));
    assert_eq!(r[1].mean, 50.0);
    assert_eq!(r[1].dm_applied_seq, 6);
    assert_eq!(integ.pending(), 0);
}

#[test]
fn samples_taken_before_a_late_request_count_for_it() {
    // An armed request reaches the sampler bound to its DM state only when
    // `dm/applied` does, after the state took effect: the samples of that
    // state taken meanwhile are kept and belong to it; older ones do not.
    let mut integ = Integrator::new(0, 4, 1_000_000_000).keeping(6);
    let req = |seq, state| MeasureRequest {
        req_seq: seq,
        dm_applied_seq: state,
        samples: 4,
        ..Default::default()
    };
    assert!(integ.samples(8, 0, 10, &[9.0; 3], f64::MAX).is_empty());
    assert!(
        integ
            .samples(9, 30, 10, &[1.0, 2.0, 3.0], f64::MAX)
            .is_empty()
    );
    let r = integ.request(req(1, 9), 60);
    assert!(
        r.is_empty(),
        "three kept samples of state 9: one more needed"
    );
    let r = integ.samples(9, 60, 10, &[4.0, 5.0], f64::MAX);
    assert_eq!(r.len(), 1);
    assert_eq!((r[0].req_seq, r[0].n, r[0].dm_applied_seq), (1, 4, 9));
    assert_eq!((r[0].t0_ns, r[0].t1_ns), (30, 60));
    assert!((r[0].mean - 2.5).abs() < 1e-12);
    // The sample after the reading is kept; only the newest `keep` are.
    assert!(integ.samples(10, 80, 10, &[7.0; 8], f64::MAX).is_empty());
    let r = integ.request(req(2, 10), 200);
    assert_eq!((r.len(), r[0].n, r[0].t0_ns), (1, 4, 100));
    // A request for a state already gone ends at once, incomplete: the two
    // kept samples left over by request 2 are of a newer state.
    let r = integ.request(req(3, 9), 300);
    assert_eq!(
        (r[0].req_seq, r[0].n, r[0].flags),
        (3, 0, READING_INCOMPLETE)
    );
    assert_eq!(integ.pending(), 0);
}
