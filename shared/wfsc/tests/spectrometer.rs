//! Broadband fiber EFC read by a spectrometer in process
//! (`Readout::Spectrometer`): one pairwise estimate of every channel per
//! iteration from whole-spectrum readings, against the channel-by-channel
//! loop, the truth's field, the DM-state count and the detector noise.

use crate::common;
use common::*;
use efc_optics::Band;
use efc_wfsc::noise::PhotodiodeNoise;
use efc_wfsc::sim::{
    EstimatorKind, IterationRecord, Mode, PlantParams, Readout, SimSettings, Simulation,
};

/// 10 % band around λ0 = 635 nm, `n` wavelengths, equal weights.
fn broad(n: usize) -> Band {
    band(603.25, 666.75, n)
}

fn spectrometer(mut s: SimSettings) -> SimSettings {
    s.readout = Readout::Spectrometer;
    s
}

fn run(s: SimSettings, b: &Band) -> (Vec<IterationRecord>, Vec<usize>) {
    let mut sim = Simulation::new(&optics(64), b, b, s).unwrap();
    let recs = sim.run(|_| {}).unwrap();
    (recs, sim.dm_states().to_vec())
}

/// The bits of every number of a record the loop's arithmetic makes.
fn bits(r: &IterationRecord) -> Vec<u64> {
    let c = |v: &[efc_optics::C64]| -> Vec<f64> { v.iter().flat_map(|z| [z.re, z.im]).collect() };
    [
        r.band.smf_ni.clone(),
        vec![
            r.estimate_error,
            r.log10reg,
            r.beta,
            r.probe_amplitude_m,
            r.worst_condition,
            r.dm.rms_m,
        ],
        r.command_m.clone(),
        c(&r.estimate),
        c(&r.true_field),
    ]
    .concat()
    .iter()
    .map(|v| v.to_bits())
    .collect()
}

/// With one channel (a monochromatic band) a spectrometer's reading is the
/// photodiode's: the spectrometer loop and the channel-by-channel loop make
/// bit-identical records and DM-state counts, with the shipped `[plant]`'s
/// noise (the same draws in the same order; the channel's band weight is
/// exactly 1).
#[test]
fn one_channel_spectrometer_equals_per_channel() {
    let mono = Band::mono(635.0);
    let s = settings(Mode::Fiber, EstimatorKind::Pairwise, 3, plant());
    let (a, sa) = run(s.clone(), &mono);
    let (b, sb) = run(spectrometer(s), &mono);
    assert_eq!(sa, sb, "DM states");
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().zip(&b) {
        assert!(bits(x) == bits(y), "iteration {} differs", x.iteration);
    }
    // Not a loop that did nothing: the null deepened.
    let (first, last) = (a[0].band.smf_ni[0], a[3].band.smf_ni[0]);
    assert!(last < first / 100.0, "SMF NI {first:e} → {last:e}");
}

/// Noiseless, truth = model, 3 wavelengths over a 10 % band: the
/// spectrometer's one estimate of every channel (one probe amplitude for
/// all, the smallest of the channels' own schedules)
/// equals the truth's field. As in the monochromatic pairwise-vs-truth
/// check (`in_process_loop`), the residual is the probe's nonlinearity
/// (the second-order term of the field in the probe amplitude a, an error
/// ∝ a²), so it is stated at the shipped schedule with a 3× margin for
/// rounding that differs between CPUs (measured 9.864e-4 at a = 3.14 nm;
/// the mono test's 1.06e-3), and the probe at half the amplitude
/// (`intensity_ratio` / 4) must cut it to a quarter (measured 2.467e-4,
/// 0.250; the test allows 0.25 ± 0.05).
#[test]
fn spectrometer_estimate_equals_the_truth_in_the_linear_regime() {
    let b = broad(3);
    let err = |ratio: f64| {
        let mut s = settings(
            Mode::Fiber,
            EstimatorKind::Pairwise,
            1,
            PlantParams::default(),
        );
        s.control.probes.intensity_ratio = ratio;
        let (recs, _) = run(spectrometer(s), &b);
        let r = &recs[0];
        eprintln!(
            "intensity ratio {ratio}: amplitude {:.3e} m, estimate error {:.3e}, cond {:.2}",
            r.probe_amplitude_m, r.estimate_error, r.worst_condition
        );
        assert_eq!(r.estimate.len(), 3, "one fibxel per channel");
        (r.estimate_error, r.probe_amplitude_m)
    };
    let (shipped, a1) = err(1.0);
    let (half, a2) = err(0.25);
    assert!(
        (a2 / a1 - 0.5).abs() < 1e-9,
        "amplitudes {a1:e}, {a2:e}: not halved (the schedule clamps?)"
    );
    assert!(
        shipped < 3.0 * MEASURED_BROAD_ERROR,
        "estimate error {shipped:e}"
    );
    let ratio = half / shipped;
    assert!(
        (ratio - 0.25).abs() < 0.05,
        "error {shipped:e} → {half:e} at half the probe: ratio {ratio:.3}, not ∝ a²"
    );
}

/// The estimate error measured at the shipped probe schedule (N = 64,
/// noiseless, 3 wavelengths over 10 %; deterministic).
const MEASURED_BROAD_ERROR: f64 = 9.864e-4;

/// DM states per iteration: a spectrometer reads every channel of a DM
/// state at once, 1 + 2 × pairs per iteration; channel by channel it is
/// n_channels × (1 + 2 × pairs).
#[test]
fn spectrometer_dm_states_per_iteration() {
    let b = broad(3);
    let s = settings(
        Mode::Fiber,
        EstimatorKind::Pairwise,
        2,
        PlantParams::default(),
    );
    let per_state = 1 + 2 * s.control.probes.pairs;
    let (_, per) = run(s.clone(), &b);
    let (_, spec) = run(spectrometer(s), &b);
    let steps = |v: &[usize]| v.windows(2).map(|w| w[1] - w[0]).collect::<Vec<_>>();
    assert_eq!(steps(&spec), vec![per_state; 2], "spectrometer {spec:?}");
    assert_eq!(steps(&per), vec![3 * per_state; 2], "per channel {per:?}");
}

/// Behind a spectrometer, channel c's detector gets its band weight w_c of
/// the photons: at a fixed DM, the sample variance of channel c's readings
/// [NI²] is `pd.channel(w_c).variance(NI_c)`. With n readings,
/// (n − 1) s² / σ² is χ²(n − 1) (the Poisson counts of ≈ 1e3 e⁻ are
/// Gaussian to 4 %), held within z = ±4 (Wilson–Hilferty, ±13 % at
/// n = 2000); the whole photodiode's variance is ≈ w_c times the channel's
/// (measured 0.48, 0.27, 0.17), far outside. The means agree
/// within 4 standard errors. Unequal weights (0.5, 0.3, 0.2) show that each
/// channel has its own.
#[test]
fn spectrometer_channels_have_their_own_noise() {
    let mut b = broad(3);
    b.weights = vec![0.5, 0.3, 0.2];
    let pd = PhotodiodeNoise {
        electrons_at_p0: 1e7,
        read_noise_e: 10.0,
        dark_e: 100.0,
        adc_bits: 32,
        full_scale_e: 1e7,
    };
    let plant = PlantParams {
        photodiode: Some(pd.clone()),
        ..PlantParams::default()
    };
    let s = spectrometer(settings(Mode::Fiber, EstimatorKind::Pairwise, 1, plant));
    let mut sim = Simulation::new(&optics(64), &b, &b, s).unwrap();
    let u = sim.command.clone();
    let n = 2000;
    let readings: Vec<Vec<f64>> = (0..n).map(|_| sim.measure_spectrum(&u)).collect();
    let k = (n - 1) as f64;
    let (lo, hi) = (chi2_quantile(k, -4.0) / k, chi2_quantile(k, 4.0) / k);
    for c in 0..3 {
        let w = sim.truth().channels()[c].weight;
        assert_eq!(w, b.weights[c]);
        let ni = sim.truth_powers(c, &u)[0] / sim.truth().channels()[c].p0;
        let p0 = sim.model().channels()[c].p0;
        let x: Vec<f64> = readings.iter().map(|r| r[c] / p0).collect();
        let mean = x.iter().sum::<f64>() / n as f64;
        let s2 = x.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / k;
        let var = pd.channel(w).variance(ni);
        eprintln!(
            "channel {c}: w {w}, NI {ni:.3e}, mean {mean:.4e}, s²/σ² {:.3} (χ² band [{lo:.3}, {hi:.3}]), whole photodiode's σ² / channel's {:.3}",
            s2 / var,
            pd.variance(ni) / var
        );
        assert!(
            (lo..=hi).contains(&(s2 / var)),
            "channel {c}: s² {s2:e}, expected {var:e}"
        );
        assert!(
            (mean - ni).abs() < 4.0 * (var / n as f64).sqrt(),
            "channel {c}: mean {mean:e}, NI {ni:e}"
        );
    }
}

/// With a model of both polarizations (η = 0.5 %, 4 pairs) and one
/// channel, the spectrometer's 5-state EKF (one filter over the stacked
/// G₊ and G₋) is the per-channel one to the bit, with the shipped
/// `[plant]`'s noise.
#[test]
fn one_channel_spectrometer_pol_ekf_equals_per_channel() {
    let mono = Band::mono(635.0);
    let mut s = settings(Mode::Fiber, EstimatorKind::Ekf, 3, plant());
    s.control.opposite_polarization = 0.005;
    s.control.probes.pairs = 4;
    let (a, sa) = run(s.clone(), &mono);
    let (b, sb) = run(spectrometer(s), &mono);
    assert_eq!(sa, sb, "DM states");
    for (x, y) in a.iter().zip(&b) {
        assert!(bits(x) == bits(y), "iteration {} differs", x.iteration);
    }
    assert_eq!(a[1].estimate.len(), 2, "x₊ and x₋");
}

/// With one channel the spectrometer's EKF (one filter over the stacked
/// rows, the fiber rule's amplitude) is the per-channel EKF, to the bit,
/// with the shipped `[plant]`'s noise: the same draws, the same updates.
#[test]
fn one_channel_spectrometer_ekf_equals_per_channel() {
    let mono = Band::mono(635.0);
    let s = settings(Mode::Fiber, EstimatorKind::Ekf, 4, plant());
    let (a, sa) = run(s.clone(), &mono);
    let (b, sb) = run(spectrometer(s), &mono);
    assert_eq!(sa, sb, "DM states");
    for (x, y) in a.iter().zip(&b) {
        assert!(bits(x) == bits(y), "iteration {} differs", x.iteration);
    }
    let (first, last) = (a[0].band.smf_ni[0], a[4].band.smf_ni[0]);
    assert!(last < first / 100.0, "SMF NI {first:e} → {last:e}");
}

/// A band whose first channel's detector saturates (0.8 of the photons
/// behind a full scale of 3e5 e⁻, the others 0.1 each), and its plant.
fn saturating() -> (Band, PlantParams) {
    let b = Band {
        weights: vec![0.8, 0.1, 0.1],
        ..broad(3)
    };
    let mut p = plant();
    let pd = p
        .photodiode
        .as_mut()
        .expect("the shipped [plant.photodiode]");
    pd.full_scale_e = 3e5;
    (b, p)
}

/// A channel whose detector saturates (here the band's first, with 0.8
/// of the photons behind a full scale of 3e5 e⁻, the others 0.1 each) is
/// left out of the spectrometer's estimate, as over the bus: its fibxel
/// zero, the others estimated; with the shipped full scale none is.
#[test]
fn a_saturated_channel_is_left_out_of_the_estimate() {
    let (b, p) = saturating();
    let s = spectrometer(settings(Mode::Fiber, EstimatorKind::Pairwise, 1, p));
    let (recs, _) = run(s, &b);
    let x = &recs[0].estimate;
    assert_eq!(x.len(), 3);
    assert_eq!(
        x[0],
        efc_optics::C64::new(0.0, 0.0),
        "channel 0 saturated: left out"
    );
    assert!(x[1].norm() > 0.0 && x[2].norm() > 0.0, "{x:?}");
    let (shipped, _) = run(
        spectrometer(settings(Mode::Fiber, EstimatorKind::Pairwise, 1, plant())),
        &b,
    );
    assert!(shipped[0].estimate.iter().all(|z| z.norm() > 0.0));
}

/// The EKF behind the spectrometer leaves a saturated channel out of each
/// update as pairwise does (the same plant as above: channel 0 saturates):
/// its fibxel keeps its prior's zero mean while the others are estimated;
/// noiseless it nulls every channel of the 10 % band within 20
/// iterations, with fewer DM states than pairwise (measured 6.34e-11 at
/// 20 with 62 states against pairwise's 5.82e-11 with 100, N = 128; here
/// N = 64, 3 channels: the test asks ≤ 1e-9 and fewer states).
#[test]
fn the_spectrometer_ekf_nulls_the_band_and_leaves_a_saturated_channel_out() {
    let (b, p) = saturating();
    let (recs, _) = run(
        spectrometer(settings(Mode::Fiber, EstimatorKind::Ekf, 1, p)),
        &b,
    );
    let x = &recs[0].estimate;
    assert_eq!(x.len(), 3);
    assert_eq!(x[0], efc_optics::C64::new(0.0, 0.0), "channel 0 left out");
    assert!(x[1].norm() > 0.0 && x[2].norm() > 0.0, "{x:?}");

    let b = broad(3);
    let ideal = |kind| spectrometer(settings(Mode::Fiber, kind, 20, PlantParams::default()));
    let (ekf, se) = run(ideal(EstimatorKind::Ekf), &b);
    let (pw, sp) = run(ideal(EstimatorKind::Pairwise), &b);
    let band = |r: &IterationRecord| r.band.smf_ni[0];
    let (first, last) = (band(&ekf[0]), band(&ekf[20]));
    eprintln!(
        "EKF {first:e} → {last:e} in {} states; pairwise {:e} in {}",
        se.last().unwrap(),
        band(&pw[20]),
        sp.last().unwrap()
    );
    assert!(last <= 1e-9, "band SMF NI {first:e} → {last:e}");
    assert!(se.last() < sp.last(), "DM states {se:?} against {sp:?}");
}

/// With the shipped `[plant]` (0.5 % of the light in the other
/// polarization) behind the spectrometer, the model of both polarizations
/// (η = 0.5 %, 4 pairs) digs below the one-polarization model's floor,
/// which the other polarization's light sets: the median true band SMF NI
/// of iterations 10–20 at least 3× lower (N = 64, 3 channels over 10 %;
/// measured 2.07e-6 against 9.17e-8, 22.5×).
#[test]
fn both_polarizations_behind_the_spectrometer_dig_below_one() {
    let b = broad(3);
    let floor = |eta: f64, pairs: usize| {
        let mut s = spectrometer(settings(Mode::Fiber, EstimatorKind::Ekf, 20, plant()));
        s.control.opposite_polarization = eta;
        s.control.probes.pairs = pairs;
        let (recs, _) = run(s, &b);
        let mut v: Vec<f64> = recs[10..].iter().map(|r| r.band.smf_ni[0]).collect();
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let (one, two) = (floor(0.0, 2), floor(0.005, 4));
    eprintln!(
        "median true band SMF NI, iterations 10–20: one polarization {one:e}, both {two:e}, {:.1}×",
        one / two
    );
    assert!(two * 3.0 <= one, "one polarization {one:e}, both {two:e}");
}

fn per_band(mut s: SimSettings) -> SimSettings {
    s.readout = Readout::PerBand;
    s.control.probes.per_band = true;
    s
}

/// Per band (`[control.probes] per_band`), each band's probe meets its own
/// intensity target: a² × mean |G_c s_k|² = ratio × I0_c for band c (one
/// fibxel a band, amplitudes inside the bounds), so the bands' amplitudes
/// differ as their intensities do; the spectrometer's one amplitude is
/// the smallest of them, exactly (its per-element schedule is the same
/// arithmetic), and the plans run the last band first.
#[test]
fn each_band_is_probed_at_its_own_intensity_target() {
    let b = broad(3);
    let c = control();
    let engine = efc_wfsc::engine::LoopModel::new(&optics(64), &b, &c, Mode::Fiber).unwrap();
    let lin = engine.linearize(&nalgebra::DVector::zeros(144)).unwrap();
    // Unequal unprobed intensities: 1e-6, 4e-6 and 2e-5 of each P0.
    let ni = [1e-6, 4e-6, 2e-5];
    let i0: Vec<f64> = (0..3).map(|k| ni[k] * engine.norm(k)).collect();
    let plans = engine.per_band_plans(&lin, &i0);
    assert_eq!(plans.iter().map(|p| p.0).collect::<Vec<_>>(), [2, 1, 0]);
    let p = &c.probes;
    for (band, rows, plan) in &plans {
        assert_eq!(*rows, *band..*band + 1, "one fibxel a band");
        let a = plan.amplitude_m;
        assert!(
            a > p.min_amplitude_nm * 1e-9 && a < p.max_amplitude_nm * 1e-9,
            "{a:e}"
        );
        let mean: f64 = plan.responses.iter().map(|r| r[0].norm_sqr()).sum::<f64>()
            / plan.responses.len() as f64;
        let want = p.intensity_ratio * i0[*band];
        assert!(
            (mean - want).abs() <= 1e-9 * want,
            "band {band}: {mean:e} vs {want:e}"
        );
    }
    let a: Vec<f64> = plans.iter().map(|p| p.2.amplitude_m).collect();
    assert!(
        a[0] > 2.0 * a[2],
        "the brightest band's probe is the largest: {a:?}"
    );
    let g = efc_wfsc::engine::LoopModel::stacked(&lin);
    let shared = engine.probe_plan(&g, &i0).amplitude_m;
    let smallest = a.iter().copied().fold(f64::INFINITY, f64::min);
    assert_eq!(
        shared.to_bits(),
        smallest.to_bits(),
        "{shared:e} vs {smallest:e}"
    );
}

/// With one band, per band is the spectrometer's loop: bit-identical
/// records and DM-state counts with the shipped `[plant]`'s noise (the
/// same plan, the same draws in the same order).
#[test]
fn one_band_per_band_equals_the_spectrometer() {
    let mono = Band::mono(635.0);
    let s = settings(Mode::Fiber, EstimatorKind::Pairwise, 3, plant());
    let (a, sa) = run(spectrometer(s.clone()), &mono);
    let (b, sb) = run(per_band(s), &mono);
    assert_eq!(sa, sb, "DM states");
    for (x, y) in a.iter().zip(&b) {
        assert!(bits(x) == bits(y), "iteration {} differs", x.iteration);
    }
}

/// DM states per iteration per band: the unprobed state once, each band's
/// probes on their own, 1 + n_bands × 2 × pairs. Noiseless over 3
/// wavelengths of a 10 % band the loop nulls every band as the
/// spectrometer's does: within 5 % of its SMF NI after 3 iterations
/// (measured 1.2722e-8 against 1.2691e-8, from 4.88e-4), both ≥ 1e3
/// below the start.
#[test]
fn per_band_probing_nulls_the_band_with_a_state_per_band_probe() {
    let b = broad(3);
    let s = settings(
        Mode::Fiber,
        EstimatorKind::Pairwise,
        3,
        PlantParams::default(),
    );
    let pairs = s.control.probes.pairs;
    let (pb, states) = run(per_band(s.clone()), &b);
    let (sp, _) = run(spectrometer(s), &b);
    let steps: Vec<usize> = states.windows(2).map(|w| w[1] - w[0]).collect();
    assert_eq!(steps, vec![1 + 3 * 2 * pairs; 3], "{states:?}");
    let (start, end, spec) = (
        pb[0].band.smf_ni[0],
        pb[3].band.smf_ni[0],
        sp[3].band.smf_ni[0],
    );
    eprintln!("per band {start:e} → {end:e}, spectrometer {spec:e}");
    assert!(end < start / 1e3 && spec < start / 1e3);
    assert!(
        (end / spec - 1.0).abs() < 0.05,
        "per band {end:e}, spectrometer {spec:e}"
    );
}

/// Per band with the EKF is refused, naming the key: the EKF chooses its
/// own probes, one amplitude for every band.
#[test]
fn per_band_with_the_ekf_is_refused_naming_the_key() {
    let b = broad(3);
    let s = settings(Mode::Fiber, EstimatorKind::Ekf, 1, PlantParams::default());
    let e = Simulation::new(&optics(64), &b, &b, per_band(s))
        .err()
        .unwrap();
    assert!(e.to_string().contains("control.probes.per_band"), "{e}");
}
