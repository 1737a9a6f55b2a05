//! efc-estimator fed measurements by the test (it plays the supervisor and
//! the photodiode): a retried iteration's readings mixed with those of the
//! attempt it replaced, and an incomplete probe set, never end the
//! process; the retried attempt gets its estimate.

use crate::common::*;
use efc_bus::clock::now_ns;
use efc_bus::schema::*;
use efc_bus::topics::{Estimate, Measure, PdReading};
use std::process::Command;
use std::time::{Duration, Instant};

/// One request of iteration 0 and its reading (`mean` [ADU]).
fn measure(
    req: &efc_bus::MsgPublisher<Measure>,
    reading: &efc_bus::MsgPublisher<PdReading>,
    req_seq: u64,
    role: MeasureRole,
    probe: (i32, i32),
    mean: f64,
) {
    req.send(&MeasureRequest {
        req_seq,
        dm_applied_seq: 7,
        iteration: 0,
        t_write_ns: now_ns(),
        exposure_s: 0.0,
        role: role as u32,
        probe_index: probe.0,
        probe_sign: probe.1,
        samples: 10,
        devices: DEVICE_PHOTODIODE,
        mode: 0,
        after_channel_seq: [NO_SEQ; 4],
        ..Default::default()
    })
    .unwrap();
    let t = now_ns();
    reading
        .send(&PhotodiodeReading {
            seq: req_seq,
            req_seq,
            dm_applied_seq: 7,
            t0_ns: t,
            t1_ns: t,
            t_write_ns: t,
            mean,
            variance: 1.0,
            n: 10,
            fiber: 0,
            saturated: 0,
            flags: 0,
        })
        .unwrap();
    // The estimator takes each message before the next (its loop wakes on
    // readings; a burst would be taken as well, this keeps the order plain).
    std::thread::sleep(Duration::from_millis(50));
}

/// efc-estimator on `tb`'s bus with the configuration `cfg_path`, alive
/// (its heartbeat heard on `bus`).
fn start_estimator(tb: &TestBus, cfg_path: &std::path::Path, bus: &efc_bus::Bus) -> Proc {
    let mut mon = efc_bus::Monitor::new(bus).unwrap();
    let est = Proc(
        Command::new(env!("CARGO_BIN_EXE_efc-estimator"))
            .args(["--config", cfg_path.to_str().unwrap()])
            .args(tb.args())
            .env("RUST_LOG", "info")
            .spawn()
            .unwrap(),
    );
    wait_alive(&mut mon, &["efc-estimator"]);
    est
}

/// The shipped 2 probe pairs: an attempt with its unprobed reading and the
/// first probe, then the supervisor's retry (a new unprobed reading), then
/// the old attempt's last probe reading, then the retry's four probes. The
/// old reading is ignored (before: the estimator found the pairs of the
/// retry incomplete and exited), the process stays alive, and one estimate
/// of iteration 0 comes, from the retry's requests.
#[test]
fn a_retried_iteration_with_a_stale_probe_reading_gets_its_estimate() {
    let tb = TestBus::new("est-retry");
    let cfg_path = n64_config(&tb, |_| {});
    let _files = Cleanup {
        args: Vec::new(),
        files: vec![cfg_path.clone()],
        stopped: Vec::new(),
    };
    let cfg = efc_config::Config::load(&cfg_path).unwrap();
    let bus = efc_bus::Bus::open(&tb.params, "test-est", cfg.bus_sizing()).unwrap();
    let req = bus.msg_publisher::<Measure>().unwrap();
    let reading = bus.msg_publisher::<PdReading>().unwrap();
    let estimates = bus.subscriber::<Estimate>().unwrap();
    let mut est = start_estimator(&tb, &cfg_path, &bus);
    use MeasureRole::{Probe, Unprobed};
    measure(&req, &reading, 1, Unprobed, (-1, 0), 1000.0);
    measure(&req, &reading, 2, Probe, (0, 1), 1500.0);
    // The retry.
    measure(&req, &reading, 5, Unprobed, (-1, 0), 1000.0);
    // The first attempt's last probe, late.
    measure(&req, &reading, 3, Probe, (1, -1), 900.0);
    for (k, (probe, mean)) in [
        ((0, 1), 1400.0),
        ((0, -1), 800.0),
        ((1, 1), 1300.0),
        ((1, -1), 900.0),
    ]
    .into_iter()
    .enumerate()
    {
        measure(&req, &reading, 6 + k as u64, Probe, probe, mean);
    }
    let end = Instant::now() + Duration::from_secs(20);
    let h = loop {
        if let Some(e) = estimates.receive().unwrap() {
            break *e.header();
        }
        assert!(est.0.try_wait().unwrap().is_none(), "the estimator exited");
        assert!(Instant::now() < end, "no estimate within 20 s");
        estimates.wait(Duration::from_millis(20)).unwrap();
    };
    assert_eq!(h.iteration, 0);
    assert_eq!((h.first_req_seq, h.last_req_seq), (5, 9), "{h:?}");
    std::thread::sleep(Duration::from_millis(200));
    assert!(estimates.receive().unwrap().is_none(), "a second estimate");
    assert!(est.0.try_wait().unwrap().is_none(), "the estimator exited");
}

/// Behind a spectrometer (5 channels): a probe reading whose channel 2
/// saturated leaves that channel out of the iteration's estimate (its
/// fibxel zero: the controller holds it) and the others in; a spectrum of
/// other channels (3 of them) is refused, and its iteration gets no
/// estimate, while the process lives on.
#[test]
fn a_saturated_channel_is_left_out_and_a_foreign_spectrum_refused() {
    use efc_bus::topics::PdSpectrum;
    let tb = TestBus::new("est-spec");
    let cfg_path = n64_config(&tb, |t| {
        t.entry("photodiode")
            .or_insert_with(|| toml::Value::Table(Default::default()))
            .as_table_mut()
            .unwrap()
            .insert("backend".into(), "sim-spectrometer".into());
    });
    let _files = Cleanup {
        args: Vec::new(),
        files: vec![cfg_path.clone()],
        stopped: Vec::new(),
    };
    let cfg = efc_config::Config::load(&cfg_path).unwrap();
    let band = |k| cfg.band(k).unwrap();
    let channels = efc_kit::Channels::new(
        &cfg.photodiode,
        cfg.plant.photodiode.as_ref(),
        1,
        &band(efc_config::BandKind::Broad),
        &band(efc_config::BandKind::Broad),
    );
    let bus = efc_bus::Bus::open(&tb.params, "test-est", cfg.bus_sizing()).unwrap();
    let req = bus.msg_publisher::<Measure>().unwrap();
    let reading = bus.msg_publisher::<PdReading>().unwrap();
    let spectra = bus.publisher::<PdSpectrum>().unwrap();
    let estimates = bus.subscriber::<Estimate>().unwrap();
    let mut est = start_estimator(&tb, &cfg_path, &bus);
    // Request `req_seq` of iteration `it` and its spectrum: each channel's
    // mean `mean` × (1 + channel / 10) [ADU], channel `sat` saturated;
    // `n` channels (5: the configured ones).
    let send = |req_seq: u64,
                it: u64,
                role: MeasureRole,
                probe: (i32, i32),
                mean: f64,
                sat: Option<usize>,
                n: usize| {
        req.send(&MeasureRequest {
            req_seq,
            dm_applied_seq: 7,
            iteration: it,
            role: role as u32,
            probe_index: probe.0,
            probe_sign: probe.1,
            samples: 10,
            devices: DEVICE_PHOTODIODE,
            ..Default::default()
        })
        .unwrap();
        let rs: Vec<PhotodiodeReading> = (0..n)
            .map(|c| PhotodiodeReading {
                seq: req_seq,
                req_seq,
                dm_applied_seq: 7,
                mean: mean * (1.0 + c as f64 / 10.0),
                variance: 1.0,
                n: 10,
                saturated: if sat == Some(c) { 10 } else { 0 },
                ..Default::default()
            })
            .collect();
        let (mut h, p) = channels.spectrum(&rs[..n.min(5)]);
        h.n_channels = n as u32;
        let p: Vec<f64> = p
            .iter()
            .copied()
            .cycle()
            .take(n * SPECTRUM_FIELDS)
            .collect();
        spectra
            .send_parts(&h, &[&p], |h| h.t_write_ns = now_ns())
            .unwrap();
        reading.send(&channels.summary(&rs[..n.min(5)])).unwrap();
        std::thread::sleep(Duration::from_millis(50));
    };
    use MeasureRole::{Probe, Unprobed};
    let probes = [
        ((0, 1), 1400.0),
        ((0, -1), 800.0),
        ((1, 1), 1300.0),
        ((1, -1), 900.0),
    ];
    // Iteration 0: channel 2 saturated in the first probe.
    send(1, 0, Unprobed, (-1, 0), 1000.0, None, 5);
    for (k, (probe, mean)) in probes.into_iter().enumerate() {
        send(
            2 + k as u64,
            0,
            Probe,
            probe,
            mean,
            (k == 0).then_some(2),
            5,
        );
    }
    let end = Instant::now() + Duration::from_secs(20);
    let (h, field) = loop {
        if let Some(e) = estimates.receive().unwrap() {
            break (*e.header(), e.payload().to_vec());
        }
        assert!(est.0.try_wait().unwrap().is_none(), "the estimator exited");
        assert!(Instant::now() < end, "no estimate within 20 s");
        estimates.wait(Duration::from_millis(20)).unwrap();
    };
    assert_eq!((h.iteration, h.n, h.n_wavelengths), (0, 5, 5), "{h:?}");
    for c in 0..5 {
        let (re, im) = (field[2 * c], field[2 * c + 1]);
        if c == 2 {
            assert_eq!((re, im), (0.0, 0.0), "the saturated channel is left out");
        } else {
            assert!(
                re.hypot(im) > 0.0 && re.is_finite(),
                "channel {c}: {re} {im}"
            );
        }
    }
    // Iteration 1: a spectrum of 3 channels is refused; no estimate.
    send(10, 1, Unprobed, (-1, 0), 1000.0, None, 3);
    for (k, (probe, mean)) in probes.into_iter().enumerate() {
        send(11 + k as u64, 1, Probe, probe, mean, None, 5);
    }
    std::thread::sleep(Duration::from_millis(300));
    assert!(
        estimates.receive().unwrap().is_none(),
        "an estimate of a refused spectrum"
    );
    assert!(est.0.try_wait().unwrap().is_none(), "the estimator exited");
}
