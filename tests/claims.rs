//! Claims of the README that no other test checked, each on a bus of its
//! own: `efcctl poke` and `flat --file` reach the device as sent;
//! `pause`, `resume`, `stop` and Ctrl-C in `efcctl run` do what they say
//! to the running loop, and the supervisor holds its PM QoS request
//! (`/dev/cpu_dma_latency`) for the length of a run and withdraws it when
//! the run ends; efc-recorder rotates its file at `--max-mb` without losing
//! or splitting a record. Every wait is for an observable state (a message,
//! a file, an exit), with a generous deadline.

use crate::common::*;
use efc_bus::recording;
use efc_bus::schema::*;
use efc_bus::topics::{DmApplied, SimDm, Status};
use efc_bus::{Bus, Monitor};
use rustix::process::{Pid, Signal, kill_process};
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

fn efcctl(args: &[String]) -> Output {
    let out = Command::new(env!("CARGO_BIN_EXE_efcctl"))
        .args(args)
        .output()
        .expect("run efcctl");
    eprintln!(
        "--- efcctl {args:?}: {}\n{}{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn daemon(exe: &str, cfg: &Path, tb: &TestBus, extra: &[&str]) -> Proc {
    Proc(
        Command::new(exe)
            .args(["--config", cfg.to_str().unwrap()])
            .args(tb.args())
            .args(extra)
            .env("RUST_LOG", "warn")
            .spawn()
            .unwrap(),
    )
}

/// The next write the simulated DM (`sim/dm`) receives, ≤ 30 s.
fn next_device_write(sub: &efc_bus::SliceSubscriber<SimDm>) -> (SimDmHeader, Vec<f64>) {
    let end = Instant::now() + Duration::from_secs(30);
    loop {
        if let Some(s) = sub.receive().unwrap() {
            return (*s.header(), s.payload().to_vec());
        }
        assert!(Instant::now() < end, "no device write within 30 s");
        sub.wait(Duration::from_millis(20)).unwrap();
    }
}

/// Drains `applied` and `device`, runs efcctl `args` (it waits until the
/// DM writer applied what it sent), and returns the device write of the
/// state efcctl reported: `applied as state S`.
fn through_the_device(
    args: &[String],
    applied: &efc_bus::SliceSubscriber<DmApplied>,
    device: &efc_bus::SliceSubscriber<SimDm>,
) -> Vec<f64> {
    while applied.receive().unwrap().is_some() {}
    let out = efcctl(args);
    assert!(out.status.success(), "efcctl {args:?} failed");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let state: u64 = stdout
        .split("applied as state ")
        .nth(1)
        .and_then(|r| r.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no `applied as state` in: {stdout}"));
    loop {
        let (h, u) = next_device_write(device);
        if h.applied_seq == state {
            return u;
        }
        assert!(
            h.applied_seq < state,
            "the device skipped state {state} (got {})",
            h.applied_seq
        );
    }
}

/// `efcctl poke` (an actuator, a sine, zero) and `efcctl flat` (a FITS
/// file, then none) against a live DM writer: what the device receives is
/// the command, bit for bit (the channels add: flat + user), and a poke of
/// an actuator the DM lacks is refused (exit 2) without a write.
#[test]
fn poke_and_flat_reach_the_device_as_sent() {
    let tb = TestBus::new("poke");
    // No watched daemon: the DM writer takes the operator's channels alone.
    let cfg_path = n64_config(&tb, |t| {
        let mut dm = toml::Table::new();
        dm.insert("watch".into(), toml::Value::Array(vec![]));
        t.insert("dm".into(), toml::Value::Table(dm));
    });
    let dir = std::env::temp_dir().join(format!("{}flat", tb.params.prefix));
    std::fs::create_dir_all(&dir).unwrap();
    let _cleanup = Cleanup {
        args: Vec::new(),
        files: vec![cfg_path.clone(), dir.clone()],
        stopped: Vec::new(),
    };
    let cfg = efc_config::Config::load(&cfg_path).unwrap();
    let _plant = daemon(env!("CARGO_BIN_EXE_efc-plant"), &cfg_path, &tb, &[]);
    let _dm = daemon(env!("CARGO_BIN_EXE_efc-dm"), &cfg_path, &tb, &[]);
    let bus = Bus::open(&tb.params, "test-poke", cfg.bus_sizing()).unwrap();
    let mut mon = Monitor::new(&bus).unwrap();
    wait_alive(&mut mon, &["efc-plant", "efc-dm"]);
    let applied = bus.subscriber::<DmApplied>().unwrap();
    let device = bus.subscriber::<SimDm>().unwrap();
    let n = cfg.optics.dm.n_act;
    let across = cfg.optics.dm.act_across_pupil;
    let mut base = s(&["--config", cfg_path.to_str().unwrap()]);
    base.extend(tb.args());
    let cmd = |verb: &str, extra: &[&str]| {
        let mut a = s(&[verb]);
        a.extend(base.clone());
        a.extend(s(extra));
        a
    };

    let u = through_the_device(
        &cmd("poke", &["--actuator", "17", "--nm", "3"]),
        &applied,
        &device,
    );
    let want: Vec<f64> = (0..n * n)
        .map(|k| if k == 17 { 3.0 * 1e-9 } else { 0.0 })
        .collect();
    assert_eq!(u, want, "poke --actuator 17 --nm 3");

    let u = through_the_device(
        &cmd("poke", &["--sine", "3,2", "--nm", "2"]),
        &applied,
        &device,
    );
    let c = (n as f64 - 1.0) / 2.0;
    let sine: Vec<f64> = (0..n * n)
        .map(|k| {
            let (x, y) = (((k % n) as f64 - c) / across, ((k / n) as f64 - c) / across);
            2.0 * 1e-9 * (2.0 * std::f64::consts::PI * (3.0 * x + 2.0 * y)).cos()
        })
        .collect();
    assert_eq!(u, sine, "poke --sine 3,2 --nm 2");

    // A flat map (rows = DM rows, row 0 first) on top of the sine.
    let flat: Vec<f64> = (0..n * n)
        .map(|k| 1e-9 * ((k % n) as f64 - 2.0 * (k / n) as f64) / 7.0)
        .collect();
    let fits = dir.join("flat.fits");
    efc_io::fits::write(
        &fits,
        &efc_io::Image::new(n, n, flat.clone()).unwrap(),
        efc_io::fits::Bitpix::F64,
        &[],
    )
    .unwrap();
    let u = through_the_device(
        &cmd("flat", &["--file", fits.to_str().unwrap()]),
        &applied,
        &device,
    );
    let sum: Vec<f64> = flat.iter().zip(&sine).map(|(f, s)| f + s).collect();
    assert_eq!(u, sum, "flat --file on top of the sine poke");

    let u = through_the_device(&cmd("poke", &["--zero"]), &applied, &device);
    assert_eq!(u, flat, "poke --zero leaves the flat");
    let u = through_the_device(&cmd("flat", &[]), &applied, &device);
    assert!(u.iter().all(|v| *v == 0.0), "flat without a file: {u:?}");

    // An actuator the DM does not have: refused before anything is sent.
    while device.receive().unwrap().is_some() {}
    let out = efcctl(&cmd("poke", &["--actuator", "144"]));
    assert_eq!(out.status.code(), Some(2));
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("actuator 144 outside the 12×12 DM"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        device.receive().unwrap().is_none(),
        "a refused poke reached the device"
    );
}

/// The next `loop/status` that `accept` takes, ≤ `within`.
fn status_where(
    sub: &efc_bus::MsgSubscriber<Status>,
    within: Duration,
    what: &str,
    accept: impl Fn(&LoopStatus) -> bool,
) -> LoopStatus {
    let end = Instant::now() + within;
    loop {
        while let Some(st) = sub.receive().unwrap() {
            if accept(&st) {
                return st;
            }
        }
        assert!(
            Instant::now() < end,
            "no loop status {what} within {within:?}"
        );
        sub.wait(Duration::from_millis(20)).unwrap();
    }
}

/// Whether process `pid` holds `/dev/cpu_dma_latency` open.
fn holds_pm_qos(pid: u32) -> bool {
    std::fs::read_dir(format!("/proc/{pid}/fd"))
        .map(|d| {
            d.flatten().any(|e| {
                std::fs::read_link(e.path()).is_ok_and(|l| l == Path::new("/dev/cpu_dma_latency"))
            })
        })
        .unwrap_or(false)
}

const RUNNING: u32 = 2;
const PAUSED: u32 = 3;
const IDLE: u32 = 0;

/// A run of 40 iterations on the shipped config (N = 64): `efcctl pause`
/// pauses it (the supervisor says Paused, and no iteration follows while
/// it is paused), `resume` continues from the same iteration, Ctrl-C
/// (SIGINT) in `efcctl run` pauses the loop and efcctl says how to go on,
/// and `stop` ends the run (the supervisor idle). The supervisor holds
/// `/dev/cpu_dma_latency` open from the start of the run (the shipped
/// `cpu_wakeup_latency_us = 0`) until it ends, and not before or after.
#[test]
fn pause_resume_ctrl_c_and_stop_drive_the_loop_and_the_pm_qos_request_lasts_the_run() {
    let tb = TestBus::new("claims-run");
    let cfg_path = n64_config(&tb, |_| {});
    let out_dir = std::env::temp_dir().join(format!("{}run", tb.params.prefix));
    let mut args = s(&["--config", cfg_path.to_str().unwrap()]);
    args.extend(tb.args());
    let mut up = s(&["up"]);
    up.extend(args.clone());
    let _cleanup = Cleanup {
        args: args.clone(),
        files: vec![cfg_path.clone(), out_dir.clone()],
        stopped: Vec::new(),
    };
    assert!(efcctl(&up).status.success(), "efcctl up");
    let cfg = efc_config::Config::load(&cfg_path).unwrap();
    assert_eq!(
        cfg.supervisor.cpu_wakeup_latency_us,
        Some(0),
        "the shipped config asks for the PM QoS bound"
    );
    let bus = Bus::open(&tb.params, "test-claims-run", cfg.bus_sizing()).unwrap();
    let status = bus.msg_subscriber::<Status>().unwrap();
    let sup = pid_of("efc-supervisor", &tb.params.prefix).expect("the supervisor's pid");
    let pm_qos = Path::new("/dev/cpu_dma_latency").exists();
    if pm_qos {
        assert!(!holds_pm_qos(sup), "PM QoS held before any run");
    } else {
        eprintln!("no /dev/cpu_dma_latency here: the PM QoS part is not checked");
    }
    let ctl = |verb: &str| {
        let mut a = s(&[verb]);
        a.extend(args.clone());
        let o = efcctl(&a);
        assert!(o.status.success(), "efcctl {verb}");
        String::from_utf8_lossy(&o.stdout).into_owned()
    };

    let mut run = Proc(
        Command::new(env!("CARGO_BIN_EXE_efcctl"))
            .arg("run")
            .args(&args)
            .args(["--iterations", "40", "--out", out_dir.to_str().unwrap()])
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap(),
    );
    let long = Duration::from_secs(60);
    status_where(&status, long, "of iteration 1", |st| {
        st.state == RUNNING && st.iteration >= 1 && st.ni_smf.is_finite()
    });
    if pm_qos {
        assert!(holds_pm_qos(sup), "PM QoS not held during the run");
    }

    // Pause: the supervisor says so, and while paused no iteration follows.
    ctl("pause");
    let p = status_where(&status, long, "Paused", |st| st.state == PAUSED);
    let t_paused = Instant::now();
    while t_paused.elapsed() < Duration::from_millis(1500) {
        while let Some(st) = status.receive().unwrap() {
            assert!(
                st.state == PAUSED && st.iteration == p.iteration,
                "the loop went on while paused: {st:?}"
            );
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    if pm_qos {
        assert!(holds_pm_qos(sup), "PM QoS dropped while paused mid-run");
    }
    // Resume: the next iterations follow.
    ctl("resume");
    status_where(&status, long, "of a later iteration", |st| {
        st.state == RUNNING && st.iteration > p.iteration && st.ni_smf.is_finite()
    });

    // Ctrl-C in `efcctl run`: it pauses the loop and exits saying how to
    // resume or stop.
    kill_process(Pid::from_raw(run.pid() as i32).unwrap(), Signal::INT).unwrap();
    let p2 = status_where(&status, long, "Paused after Ctrl-C", |st| {
        st.state == PAUSED
    });
    let end = Instant::now() + long;
    let code = loop {
        if let Some(st) = run.0.try_wait().unwrap() {
            break st;
        }
        assert!(Instant::now() < end, "efcctl run did not exit after Ctrl-C");
        std::thread::sleep(Duration::from_millis(20));
    };
    let mut stdout = String::new();
    use std::io::Read;
    run.0
        .stdout
        .take()
        .unwrap()
        .read_to_string(&mut stdout)
        .unwrap();
    assert!(code.success(), "efcctl run after Ctrl-C: {code}\n{stdout}");
    assert!(
        stdout.contains("interrupted") && stdout.contains("efcctl resume"),
        "efcctl run after Ctrl-C: {stdout}"
    );
    assert!(p2.iteration < 40, "the run had finished before Ctrl-C");

    // Stop: the run ends, the supervisor is idle and withdraws the bound.
    ctl("stop");
    status_where(&status, long, "Idle after stop", |st| st.state == IDLE);
    if pm_qos {
        let end = Instant::now() + long;
        while holds_pm_qos(sup) {
            assert!(
                Instant::now() < end,
                "PM QoS still held after the run ended"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }
    let text = ctl("status");
    assert!(!text.contains("state running"), "{text}");
}

/// A recorded message: header and payload bytes.
type Message = (Vec<u8>, Vec<u8>);

/// efc-recorder with `--max-mb 1` under `efcctl bus send` traffic (every
/// topic, camera frames up to 64 KiB): it writes several files, each a
/// valid recording read to its end, the first closed just past 1 MiB (at a
/// record boundary), and together they hold every message sent, once.
#[test]

fn the_recorder_rotates_at_max_mb_without_losing_a_message() {
    let tb = TestBus::new("rotate");
    let cfg_path = n64_config(&tb, |_| {});
    let dir = std::env::temp_dir().join(format!("{}rec", tb.params.prefix));
    let _cleanup = Cleanup {
        args: Vec::new(),
        files: vec![cfg_path.clone(), dir.clone()],
        stopped: Vec::new(),
    };
    let cfg = efc_config::Config::load(&cfg_path).unwrap();
    let bus = Bus::open(&tb.params, "test-rotate", cfg.bus_sizing()).unwrap();
    let mut mon = Monitor::new(&bus).unwrap();
    let mut rec = daemon(
        env!("CARGO_BIN_EXE_efc-recorder"),
        &cfg_path,
        &tb,
        &[
            "--dir",
            dir.to_str().unwrap(),
            "--max-mb",
            "1",
            "--poll-ms",
            "2",
        ],
    );
    wait_alive(&mut mon, &["efc-recorder"]);
    let count = 40u64;
    let mut send = s(&["bus", "--config", cfg_path.to_str().unwrap()]);
    send.extend(tb.args());
    send.extend(s(&[
        "send",
        "--count",
        &count.to_string(),
        "--interval-ms",
        "10",
    ]));
    let out = efcctl(&send);
    assert!(out.status.success(), "efcctl bus send");
    // Every message of the last round is in before the recorder stops:
    // SIGTERM drains the subscribers.
    kill_process(Pid::from_raw(rec.pid() as i32).unwrap(), Signal::TERM).unwrap();
    assert!(rec.0.wait().unwrap().success(), "the recorder's exit");
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|e| e == "efcrec"))
        .collect();
    // `<instance>-<unix s>-<k>.efcrec`: in the order written.
    files.sort_by_key(|p| {
        p.file_stem()
            .and_then(|s| s.to_str())
            .and_then(|s| s.rsplit('-').next())
            .and_then(|k| k.parse::<u64>().ok())
    });
    assert!(files.len() >= 2, "no rotation: {files:?}");
    let mib = 1024 * 1024;
    let mut per_topic: std::collections::BTreeMap<u16, Vec<Message>> = Default::default();
    for (i, f) in files.iter().enumerate() {
        let len = std::fs::metadata(f).unwrap().len();
        let records: Vec<recording::Record> = recording::open_file(f)
            .unwrap()
            .map(|r| r.unwrap_or_else(|e| panic!("{}: {e}", f.display())))
            .collect();
        if i + 1 < files.len() {
            // Closed once past the limit: by less than one record (a
            // camera frame, 64 KiB, the largest).
            let largest = records
                .iter()
                .map(|r| r.payload.len() as u64)
                .max()
                .unwrap();
            assert!(
                len >= mib && len < mib + largest + 4096,
                "{}: {len} bytes",
                f.display()
            );
        }
        for r in records {
            per_topic
                .entry(r.topic)
                .or_default()
                .push((r.header, r.payload));
        }
    }
    // Every test message sent (efc-bus `testdata`: distinct headers),
    // exactly once across the files.
    let sizing = cfg.bus_sizing();
    for t in efc_bus::topics::all_topics() {
        let got = per_topic.remove(&t.id).unwrap_or_default();
        for k in 0..count {
            let (h, p) =
                efc_bus::testdata::pattern(&t, k, efc_bus::testdata::max_len(t.id, &sizing));
            let n = got.iter().filter(|r| r.0 == h && r.1 == p).count();
            assert_eq!(n, 1, "topic {} message {k}: recorded {n} times", t.name);
        }
    }
}
