//! A saturated photodiode is not data (issue 14 defect 7). With
//! `plant.photodiode.full_scale_e = 1.0` every sample is at the ADC's full
//! scale (the dark alone exceeds it); the run reported SMF NI −9.9e-8 at
//! every iteration and exited 0. Now the readings carry the count of
//! saturated samples, the estimator refuses to estimate from them, and the
//! supervisor ends the run saying the photodiode saturated: `efcctl run`
//! fails with that reason and writes no NI. And a negative NI (noise or a
//! bad calibration, never a physical intensity) is never reported as a
//! result: `efcctl run` writes it as NaN and says why.

use crate::common::*;
use efc_bus::recording::{self, Record};
use efc_bus::schema::*;
use efc_bus::topics::{ControlIn, ControlOut, Estimate, PdReading, Status, Topic};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn header<T: bytemuck::Pod>(r: &Record) -> T {
    bytemuck::pod_read_unaligned(&r.header[..std::mem::size_of::<T>()])
}

/// The SMF NI column of `iterations.csv` (empty if the file is missing).
fn smf_ni(out: &std::path::Path) -> Vec<f64> {
    std::fs::read_to_string(out.join("iterations.csv"))
        .unwrap_or_default()
        .lines()
        .skip(1)
        .map(|l| l.split(',').nth(1).unwrap().parse().unwrap())
        .collect()
}

#[test]
fn a_saturated_photodiode_ends_the_run_saying_so() {
    let tb = TestBus::new("sat");
    let cfg_path = n64_config(&tb, |t| {
        t["plant"]["photodiode"]["full_scale_e"] = toml::Value::Float(1.0);
    });
    let mut args = s(&["--config", cfg_path.to_str().unwrap()]);
    args.extend(tb.args());
    let run_dir = std::env::temp_dir().join(format!("{}run", tb.params.prefix));
    let log_dir =
        std::env::temp_dir().join(format!("efc-{}-{}", tb.params.instance, tb.params.prefix));
    let _cleanup = Cleanup {
        args: args.clone(),
        files: vec![cfg_path.clone(), run_dir.clone(), log_dir.clone()],
        stopped: Vec::new(),
    };
    let efcctl = env!("CARGO_BIN_EXE_efcctl");
    let up = Command::new(efcctl)
        .arg("up")
        .args(&args)
        .stdout(Stdio::null())
        .output()
        .unwrap();
    assert!(
        up.status.success(),
        "up: {}",
        String::from_utf8_lossy(&up.stderr)
    );
    let run = Command::new(efcctl)
        .arg("run")
        .args(&args)
        .args(["--iterations", "3", "--stall-s", "60"])
        .args(["--out", run_dir.to_str().unwrap()])
        .stdin(Stdio::null())
        .output()
        .unwrap();
    let out = String::from_utf8_lossy(&run.stdout);
    let err = String::from_utf8_lossy(&run.stderr);
    let ni = smf_ni(&run_dir);
    assert!(
        !run.status.success(),
        "the run exited 0 with SMF NI {ni:?} from a saturated photodiode:\n{out}{err}"
    );
    assert!(
        err.contains("photodiode saturated"),
        "the run failed without saying the photodiode saturated:\n{out}{err}"
    );
    assert!(
        ni.iter().all(|v| !v.is_finite()),
        "NI reported from saturated readings: {ni:?}"
    );
    // What the bus carried: every reading says how many samples saturated,
    // and no estimate was made from them.
    let records: Vec<Record> = recording::open_file(&run_dir.join("bus.efcrec"))
        .unwrap()
        .map(|r| r.expect("a valid recording"))
        .collect();
    let readings: Vec<PhotodiodeReading> = records
        .iter()
        .filter(|r| r.topic == PdReading::ID)
        .map(header)
        .collect();
    assert!(!readings.is_empty(), "no reading recorded");
    for r in &readings {
        assert_eq!(
            (r.saturated, r.n),
            (r.n, r.n),
            "a reading that does not count its saturated samples: {r:?}"
        );
    }
    let estimates = records.iter().filter(|r| r.topic == Estimate::ID).count();
    assert_eq!(estimates, 0, "estimates made from saturated readings");
    let estimator_log =
        std::fs::read_to_string(log_dir.join("efc-estimator.log")).unwrap_or_default();
    assert!(
        estimator_log.contains("saturated"),
        "the estimator's log does not say it refused saturated readings:\n{estimator_log}"
    );
}

/// A stand-in supervisor answers `efcctl run`'s start and publishes three
/// iterations, the first with a negative SMF NI: `efcctl run` must write
/// it as NaN (and say why), the others as they are.
#[test]
fn a_negative_ni_is_never_reported_as_a_result() {
    let tb = TestBus::new("negni");
    let cfg_path = n64_config(&tb, |_| {});
    let mut args = s(&["--config", cfg_path.to_str().unwrap()]);
    args.extend(tb.args());
    let run_dir = std::env::temp_dir().join(format!("{}run", tb.params.prefix));
    let _cleanup = Cleanup {
        args: Vec::new(),
        files: vec![cfg_path.clone(), run_dir.clone()],
        stopped: Vec::new(),
    };
    let cfg = efc_config::Config::load(&cfg_path).unwrap();
    let bus = efc_bus::Bus::open(&tb.params, "efc-supervisor", cfg.bus_sizing()).unwrap();
    let ctrl_in = bus.msg_subscriber::<ControlIn>().unwrap();
    let resp = bus.msg_publisher::<ControlOut>().unwrap();
    let status = bus.msg_publisher::<Status>().unwrap();
    let mut run = Proc(
        Command::new(env!("CARGO_BIN_EXE_efcctl"))
            .arg("run")
            .args(&args)
            .args(["--iterations", "2", "--stall-s", "30"])
            .args(["--out", run_dir.to_str().unwrap()])
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap(),
    );
    let end = Instant::now() + Duration::from_secs(30);
    let start = loop {
        if let Some(r) = ctrl_in.receive().unwrap()
            && r.command == ControlCommand::Start as u32
        {
            break r;
        }
        assert!(Instant::now() < end, "no start request from efcctl run");
        ctrl_in.wait(Duration::from_millis(20)).unwrap();
    };
    resp.send(&ControlResponse {
        request_seq: start.seq,
        state: 2,
        code: 0,
        message: ControlResponse::encode_message("started"),
        ..Default::default()
    })
    .unwrap();
    std::thread::sleep(Duration::from_millis(300));
    let nis = [-9.9e-8, 3.0e-6, 4.0e-7];
    for (i, &ni) in nis.iter().enumerate() {
        status
            .send(&LoopStatus {
                seq: i as u64,
                iteration: i as u64,
                t_write_ns: efc_bus::clock::now_ns(),
                ni_smf: ni,
                ni_camera: f64::NAN,
                dm_rms_m: 1e-9,
                dm_pv_m: 4e-9,
                state: 2,
                ..Default::default()
            })
            .unwrap();
        std::thread::sleep(Duration::from_millis(100));
    }
    status
        .send(&LoopStatus {
            seq: 3,
            iteration: 2,
            t_write_ns: efc_bus::clock::now_ns(),
            ni_smf: f64::NAN,
            ni_camera: f64::NAN,
            state: 0,
            ..Default::default()
        })
        .unwrap();
    let end = Instant::now() + Duration::from_secs(60);
    while run.0.try_wait().unwrap().is_none() {
        assert!(Instant::now() < end, "efcctl run did not end");
        std::thread::sleep(Duration::from_millis(50));
    }
    let mut out = String::new();
    if let Some(mut o) = run.0.stdout.take() {
        use std::io::Read;
        let _ = o.read_to_string(&mut out);
    }
    let ni = smf_ni(&run_dir);
    assert_eq!(ni.len(), 3, "rows of iterations.csv: {ni:?}\n{out}");
    assert!(
        ni[0].is_nan(),
        "a negative NI written as a result: {} (iterations.csv)\n{out}",
        ni[0]
    );
    assert_eq!(&ni[1..], &nis[1..], "the valid rows as published");
    let line0 = out.lines().find(|l| l.starts_with("it   0")).unwrap_or("");
    assert!(
        line0.contains("invalid") && line0.contains("negative"),
        "iteration 0 printed without saying its NI is invalid: `{line0}`\n{out}"
    );
}
