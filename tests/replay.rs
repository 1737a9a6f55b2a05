//! Replay of a recorded run (tests/data/replay/: 3 fiber-EFC iterations of
//! the HCST-T demo at N = 64 with the shipped noisy plant, recorded by
//! efc-recorder). Its measurement requests, photodiode readings and
//! `dm/applied` states are published, in their recorded order, into a fresh
//! efc-estimator and efc-controller (separate processes, a bus of this test
//! alone); they must publish the recorded estimates and control commands.
//!
//! Integer header fields (sequence numbers, iteration, the requests an
//! estimate spans, the estimate a command answers) must be equal; the
//! floating-point values must be bit-identical (same code, same input) on
//! a CPU with AVX and FMA, as the machines that recorded the data: no
//! value may differ. Elsewhere rustfft selects another SIMD path at run
//! time, whose roundings differ: there each value must be within 1e-12
//! relative. A deliberate change of the estimator or controller regenerates
//! the data with tests/data/replay/regenerate.sh.
//!
//! Since the fixture is regenerated from the implementation, the recorded
//! estimates are also checked against the plant's truth, computed here
//! without the estimator: the fibxel field of the truth bench (the
//! config's `[plant]`, efc-plant's seed 1) at the DM state each estimate
//! names, in √NI units.

use crate::common::*;
use efc_bus::recording::{self, Record};
use efc_bus::schema::*;
use efc_bus::tap::sink;
use efc_bus::topics::{DmApplied, DmControl, Estimate, Measure, PdReading, Topic};
use efc_bus::{Bus, Monitor};
use std::path::Path;
use std::time::{Duration, Instant};

const DATA: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/replay");

/// When a recorded message was published [ns, monotonic], from its header.
fn published_ns(r: &Record) -> Option<u64> {
    let h = &r.header;
    Some(match r.topic {
        id if id == Measure::ID => bytemuck::pod_read_unaligned::<MeasureRequest>(h).t_write_ns,
        id if id == PdReading::ID => {
            bytemuck::pod_read_unaligned::<PhotodiodeReading>(h).t_write_ns
        }
        id if id == DmApplied::ID => {
            bytemuck::pod_read_unaligned::<DmAppliedHeader>(h).t_settled_ns
        }
        id if id == DmControl::ID => bytemuck::pod_read_unaligned::<DmChannelHeader>(h).t_write_ns,
        id if id == Estimate::ID => bytemuck::pod_read_unaligned::<EstimateHeader>(h).t_write_ns,
        _ => return None,
    })
}

fn f64s(bytes: &[u8]) -> Vec<f64> {
    bytes
        .chunks_exact(8)
        .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
        .collect()
}

/// Equal to 1e-12 relative (of the vector's largest value); counts the
/// values that are not bit-identical.
fn close(what: &str, got: &[f64], want: &[f64], not_bitwise: &mut usize) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let scale = want.iter().fold(0.0f64, |m, v| m.max(v.abs())).max(1e-300);
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        if g.to_bits() != w.to_bits() {
            *not_bitwise += 1;
        }
        assert!(
            (g - w).abs() <= 1e-12 * scale,
            "{what}[{i}]: replayed {g:e}, recorded {w:e}"
        );
    }
}

#[test]
fn a_recorded_run_replayed_into_a_fresh_estimator_and_controller_gives_the_same_output() {
    let tb = TestBus::new("replay");
    let cfg_path = Path::new(DATA).join("config.toml");
    let cfg = efc_config::Config::load(&cfg_path).expect("tests/data/replay/config.toml");
    let mut records: Vec<(u64, Record)> = recording::open_file(&Path::new(DATA).join("run.efcrec"))
        .expect("tests/data/replay/run.efcrec")
        .map(|r| r.expect("a valid recording"))
        .filter_map(|r| published_ns(&r).map(|t| (t, r)))
        .collect();
    // The recorder drains topic by topic: the publication order is the
    // headers' own timestamps (one clock for all processes).
    records.sort_by_key(|(t, r)| (*t, r.topic));
    let n_est = records
        .iter()
        .filter(|(_, r)| r.topic == Estimate::ID)
        .count();
    // A controller's start-up zero (seq NO_SEQ) answers no estimate: the
    // comparison is of the commands that answer estimates.
    let startup = |h: &[u8]| bytemuck::pod_read_unaligned::<DmChannelHeader>(h).seq == NO_SEQ;
    let n_ctl = records
        .iter()
        .filter(|(_, r)| r.topic == DmControl::ID && !startup(&r.header))
        .count();
    assert!(
        n_est >= 3 && n_ctl >= 3,
        "the recording holds {n_est} estimates and {n_ctl} control commands; regenerate it"
    );

    let bus = Bus::open(&tb.params, "replay-test", cfg.bus_sizing()).unwrap();
    let estimates = bus.subscriber::<Estimate>().unwrap();
    let controls = bus.subscriber::<DmControl>().unwrap();
    let sinks: Vec<_> = [Measure::ID, PdReading::ID, DmApplied::ID]
        .iter()
        .map(|id| (*id, sink(&bus, *id).unwrap().unwrap()))
        .collect();
    let mut args = s(&["--config", cfg_path.to_str().unwrap()]);
    args.extend(tb.args());
    let spawn = |exe: &str| {
        Proc(
            std::process::Command::new(exe)
                .args(&args)
                .stderr(std::process::Stdio::null())
                .spawn()
                .unwrap(),
        )
    };
    let _est = spawn(env!("CARGO_BIN_EXE_efc-estimator"));
    let _ctl = spawn(env!("CARGO_BIN_EXE_efc-controller"));
    let mut mon = Monitor::new(&bus).unwrap();
    wait_alive(&mut mon, &["efc-estimator", "efc-controller"]);

    let mut not_bitwise = 0;
    let (mut seen_est, mut seen_ctl) = (0, 0);
    let wait = Duration::from_secs(30);
    for (_, r) in &records {
        match r.topic {
            id if id == Estimate::ID => {
                let want: EstimateHeader = bytemuck::pod_read_unaligned(&r.header);
                let end = Instant::now() + wait;
                let s = loop {
                    if let Some(s) = estimates.receive().unwrap() {
                        break s;
                    }
                    assert!(
                        Instant::now() < end,
                        "no estimate for iteration {}",
                        want.iteration
                    );
                    estimates.wait(Duration::from_millis(10)).unwrap();
                };
                let got = *s.header();
                let ints = |h: &EstimateHeader| {
                    (
                        h.seq,
                        h.iteration,
                        h.first_req_seq,
                        h.last_req_seq,
                        h.dm_applied_seq,
                        h.kind,
                        h.n,
                        h.n_wavelengths,
                        h.has_covariance,
                    )
                };
                assert_eq!(ints(&got), ints(&want), "estimate header");
                close(
                    "estimate condition, residual",
                    &[got.condition, got.residual],
                    &[want.condition, want.residual],
                    &mut not_bitwise,
                );
                close(
                    &format!("estimate of iteration {}", want.iteration),
                    s.payload(),
                    &f64s(&r.payload),
                    &mut not_bitwise,
                );
                seen_est += 1;
            }
            id if id == DmControl::ID && startup(&r.header) => {}
            id if id == DmControl::ID => {
                let want: DmChannelHeader = bytemuck::pod_read_unaligned(&r.header);
                let end = Instant::now() + wait;
                let s = loop {
                    if let Some(s) = controls.receive().unwrap() {
                        if s.header().seq == NO_SEQ {
                            assert!(
                                s.payload().iter().all(|&v| v == 0.0),
                                "start-up command not zero"
                            );
                            continue;
                        }
                        break s;
                    }
                    assert!(
                        Instant::now() < end,
                        "no control for iteration {}",
                        want.iteration
                    );
                    controls.wait(Duration::from_millis(10)).unwrap();
                };
                let got = *s.header();
                let ints = |h: &DmChannelHeader| {
                    (
                        h.seq,
                        h.iteration,
                        h.cause_seq,
                        h.role,
                        h.probe_index,
                        h.probe_sign,
                        h.n,
                    )
                };
                assert_eq!(ints(&got), ints(&want), "control header");
                close(
                    &format!("control command of iteration {}", want.iteration),
                    s.payload(),
                    &f64s(&r.payload),
                    &mut not_bitwise,
                );
                seen_ctl += 1;
            }
            id => {
                let (_, sink) = sinks.iter().find(|(i, _)| *i == id).unwrap();
                sink.publish_bytes(&r.header, &r.payload).unwrap();
            }
        }
    }
    assert_eq!((seen_est, seen_ctl), (n_est, n_ctl));
    // The same SIMD path as the recording: bit for bit (measured: 0 values
    // differ of the 3 estimates' and 3 commands' 2 × 6 + 3 × 144).
    let same_fft_path = cfg!(target_arch = "x86_64") && {
        #[cfg(target_arch = "x86_64")]
        {
            std::arch::is_x86_feature_detected!("avx") && std::arch::is_x86_feature_detected!("fma")
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            false
        }
    };
    if same_fft_path {
        assert_eq!(
            not_bitwise, 0,
            "{not_bitwise} replayed values are not bit-identical to the recording"
        );
    }
    // Nothing more than what was recorded.
    std::thread::sleep(Duration::from_millis(200));
    assert!(estimates.receive().unwrap().is_none(), "an extra estimate");
    while let Some(c) = controls.receive().unwrap() {
        assert_eq!(c.header().seq, NO_SEQ, "an extra control command");
    }
    println!(
        "replayed {} messages: {n_est} estimates and {n_ctl} control commands as recorded \
         ({not_bitwise} values not bit-identical)",
        records.len()
    );
}

/// The recorded estimates against the plant's truth. For each estimate,
/// the truth is the truth bench's fibxel field at the `dm/applied` heights
/// of the unprobed state the estimate names (efc-wfsc's
/// `Simulation::truth_values` with the config's `[plant]` and seed 1: the
/// actuator gain errors efc-plant draws), divided by √P0 of the truth.
///
/// Two checks, with what was measured on the fixture (3 iterations, N = 64):
/// - the truth is the light the photodiode measured: the recorded SMF NI of
///   each iteration is the truth's |x|² plus the plant's incoherent floor
///   (the other polarization, the leakage: 1.7–1.8e-6 where the coherent
///   truth is 2e-7), within `0.1·|x|² + FLOOR` (measured: 8 % at 4.7e-4,
///   +1.0e-6 at 4.9e-6, +1.5e-6 at 2.0e-7);
/// - where the coherent truth dominates (|x|² ≥ 2·FLOOR), the pairwise
///   estimate is within `BOUND` of it in |x̂ − x| / |x| (measured 0.24 and
///   0.36: the model lacks the plant's gain errors, Lyot shift and fiber
///   offset). Below that the estimate measures the floor, not the field.
#[test]
fn the_recorded_estimates_match_the_plants_true_fibxel_field() {
    const BOUND: f64 = 0.5;
    const FLOOR: f64 = 2e-6;
    let cfg = efc_config::Config::load(&Path::new(DATA).join("config.toml")).unwrap();
    let records: Vec<Record> = recording::open_file(&Path::new(DATA).join("run.efcrec"))
        .unwrap()
        .map(|r| r.expect("a valid recording"))
        .collect();
    let applied: std::collections::BTreeMap<u64, Vec<f64>> = records
        .iter()
        .filter(|r| r.topic == DmApplied::ID)
        .map(|r| {
            let h: DmAppliedHeader = bytemuck::pod_read_unaligned(&r.header);
            (h.applied_seq, f64s(&r.payload))
        })
        .collect();
    // The SMF NI measured at each iteration's unprobed state.
    let mut measured = std::collections::BTreeMap::new();
    for r in records
        .iter()
        .filter(|r| r.topic == efc_bus::topics::Status::ID)
    {
        let st: LoopStatus = bytemuck::pod_read_unaligned(&r.header);
        if st.ni_smf.is_finite() {
            measured.entry(st.iteration).or_insert(st.ni_smf);
        }
    }
    let sim = plant_truth(&cfg);
    let p0 = sim.truth().channels()[0].p0;
    let (mut against_light, mut against_estimate) = (0, 0);
    for r in records.iter().filter(|r| r.topic == Estimate::ID) {
        let h: EstimateHeader = bytemuck::pod_read_unaligned(&r.header);
        assert_eq!(h.n_wavelengths, 1, "the fixture is monochromatic");
        assert_eq!(h.n, 1, "the fixture has one fiber");
        let u = applied
            .get(&h.dm_applied_seq)
            .unwrap_or_else(|| panic!("estimate {} names an unrecorded DM state", h.seq));
        let x = sim.truth_values(0, &nalgebra::DVector::from_column_slice(u))[0] / p0.sqrt();
        let v = f64s(&r.payload);
        let est = efc_optics::C64::new(v[0], v[1]);
        let rel = (est - x).norm() / x.norm();
        let ni = x.norm_sqr();
        let m = measured[&h.iteration];
        println!(
            "iteration {}: truth NI {ni:.3e}, measured {m:.3e}; estimate {est:.3e}, \
             truth {x:.3e}, relative error {rel:.3e}",
            h.iteration
        );
        assert!(
            (m - ni).abs() <= 0.1 * ni + FLOOR,
            "iteration {}: measured NI {m:e} is not the truth's {ni:e} plus the floor",
            h.iteration
        );
        against_light += 1;
        if ni >= 2.0 * FLOOR {
            assert!(
                rel <= BOUND,
                "iteration {}: estimate {est:e}, truth {x:e}: relative error {rel:e}",
                h.iteration
            );
            against_estimate += 1;
        }
    }
    assert!(
        against_light >= 3 && against_estimate >= 2,
        "only {against_light} estimates checked against the light, {against_estimate} against the field"
    );
}
