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
    let mut mon = efc_bus::Monitor::new(&bus).unwrap();
    let mut est = Proc(
        Command::new(env!("CARGO_BIN_EXE_efc-estimator"))
            .args(["--config", cfg_path.to_str().unwrap()])
            .args(tb.args())
            .env("RUST_LOG", "info")
            .spawn()
            .unwrap(),
    );
    wait_alive(&mut mon, &["efc-estimator"]);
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
