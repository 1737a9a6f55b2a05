//! Fault injection into the live multi-process system: every daemon of the
//! loop, one at a time, gets SIGKILL, SIGTERM or SIGSTOP (a hang, continued
//! 1.5 s later) in the middle of a fiber-EFC run (`efcctl up`, `efcctl run`,
//! efc-recorder recording everything; a bus of each case alone). Checked
//! from the recording and the run's outcome:
//! - every height written to the (simulated) DM is finite and within the
//!   stroke limits;
//! - the loss of the supervisor or the controller puts the DM in its safe
//!   state within two heartbeat deadlines of the DM writer's watch;
//! - the supervisor marks the loop faulted (paused) within two of its
//!   deadlines when a daemon it needs is lost;
//! - the run then completes (the launcher restarted the daemon, or it was
//!   continued) or ends with an error that says why — it never hangs;
//! - the recording has no gap and no duplicate in any publisher's sequence
//!   numbers (a restarted publisher starts again at 0);
//! - no daemon panicked.
//!
//! RELIABILITY.md has the table of outcomes.

use crate::common::*;
use efc_bus::recording::{self, Record};
use efc_bus::schema::*;
use efc_bus::topics::{DmApplied, DmControl, Estimate, Measure, PdReading, SimDm, Status, Topic};
use rustix::process::Signal;
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const ITERATIONS: u64 = 8;
/// The DM writer's watch deadline (`[dm] deadline_ms`, default).
const DM_DEADLINE_MS: f64 = 300.0;
/// The supervisor's deadline for the daemons it needs.
const SUP_DEADLINE_MS: f64 = 1000.0;

/// Files and directories removed at the end of a case, always.
struct Files(Vec<PathBuf>);

impl Drop for Files {
    fn drop(&mut self) {
        for p in &self.0 {
            let _ = std::fs::remove_dir_all(p);
            let _ = std::fs::remove_file(p);
        }
    }
}

/// A publisher's sequence numbers, in publication order, must step by one;
/// a restarted publisher begins a new sequence (at 0, or for the DM writer
/// at its start time, after its predecessor's).
fn no_gap(what: &str, seqs: &[u64], may_restart: bool) {
    for w in seqs.windows(2) {
        let ok = w[1] == w[0] + 1 || (may_restart && (w[1] == 0 || w[1] > w[0] + 1));
        assert!(ok, "{what}: sequence {} followed by {}", w[0], w[1]);
    }
}

fn header<T: bytemuck::Pod>(r: &Record) -> T {
    bytemuck::pod_read_unaligned(&r.header[..std::mem::size_of::<T>()])
}

fn case(daemon: &str, sig: Signal, sig_name: &str) {
    let tb = TestBus::new(&format!("fault-{}", &daemon[4..]));
    let cfg_path = n64_config(&tb, |_| {});
    let cfg = efc_config::Config::load(&cfg_path).unwrap();
    let rec_dir = std::env::temp_dir().join(format!("{}rec", tb.params.prefix));
    let run_dir = std::env::temp_dir().join(format!("{}run", tb.params.prefix));
    let mut args = s(&["--config", cfg_path.to_str().unwrap()]);
    args.extend(tb.args());
    let log_dir =
        std::env::temp_dir().join(format!("efc-{}-{}", tb.params.instance, tb.params.prefix));
    let _files = Files(vec![
        cfg_path.clone(),
        rec_dir.clone(),
        run_dir.clone(),
        log_dir.clone(),
    ]);
    let mut cleanup = Cleanup {
        args: args.clone(),
        files: Vec::new(),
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
    let mut recorder = Proc(
        Command::new(env!("CARGO_BIN_EXE_efc-recorder"))
            .args(&args)
            .args(["--dir", rec_dir.to_str().unwrap(), "--poll-ms", "2"])
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );
    let bus = tb.open("fault-test");
    let status = bus.msg_subscriber::<Status>().unwrap();
    // The recorder records from its first heartbeat (its subscribers are
    // open by then).
    let mut mon = efc_bus::Monitor::new(&bus).unwrap();
    wait_alive(&mut mon, &["efc-recorder"]);
    drop(mon);
    let run = Command::new(efcctl)
        .arg("run")
        .args(&args)
        .args(["--iterations", &ITERATIONS.to_string()])
        .args(["--out", run_dir.to_str().unwrap(), "--stall-s", "15"])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut run = Proc(run);

    // Mid-run: after iteration 2's status.
    let end = Instant::now() + Duration::from_secs(60);
    loop {
        if let Some(st) = status.receive().unwrap()
            && st.iteration >= 2
            && st.ni_smf.is_finite()
        {
            break;
        }
        assert!(Instant::now() < end, "the run did not reach iteration 2");
        status.wait(Duration::from_millis(20)).unwrap();
    }
    let pid = pid_of(daemon, &tb.params.prefix).expect("the daemon's pid");
    let t_signal = efc_bus::clock::now_ns();
    signal(pid, sig);
    if sig == Signal::STOP {
        cleanup.stopped = vec![pid];
        std::thread::sleep(Duration::from_millis(1500));
        signal(pid, Signal::CONT);
        cleanup.stopped.clear();
    }
    // The run ends by itself: completed or failed, never hung.
    let end = Instant::now() + Duration::from_secs(90);
    let run_status = loop {
        if let Some(st) = run.0.try_wait().unwrap() {
            break st;
        }
        assert!(
            Instant::now() < end,
            "efcctl run hung after {daemon} got {sig_name}"
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    let mut run_err = String::new();
    if let Some(mut e) = run.0.stderr.take() {
        use std::io::Read;
        let _ = e.read_to_string(&mut run_err);
    }
    // SIGTERM: the recorder drains its subscribers before it exits.
    signal(recorder.pid(), Signal::TERM);
    let _ = recorder.0.wait();
    // The test's own node goes before `down` removes the instance's files.
    drop(status);
    drop(bus);
    drop(cleanup);

    // The recording.
    let file = std::fs::read_dir(&rec_dir)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .find(|p| p.extension().is_some_and(|e| e == "efcrec"))
        .expect("a recording");
    let records: Vec<Record> = recording::open_file(&file)
        .unwrap()
        .map(|r| r.expect("a valid recording"))
        .collect();
    let dm = &cfg.dm;
    let (lo, hi) = (dm.stroke_min_nm * 1e-9, dm.stroke_max_nm * 1e-9);
    let mut n_dm = 0;
    let mut safe_after: Option<u64> = None;
    let mut faulted_after: Option<u64> = None;
    let mut seqs: [Vec<u64>; 6] = Default::default();
    // What the device received: (applied_seq, write time [ns], heights [m]).
    let mut device: Vec<(u64, u64, Vec<f64>)> = Vec::new();
    let mut safe_seq: Option<u64> = None;
    for r in &records {
        match r.topic {
            id if id == SimDm::ID => {
                let h: SimDmHeader = header(r);
                device.push((
                    h.applied_seq,
                    h.t_write_ns,
                    r.payload
                        .chunks_exact(8)
                        .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
                        .collect(),
                ));
                for c in r.payload.chunks_exact(8) {
                    let h = f64::from_le_bytes(c.try_into().unwrap());
                    assert!(
                        h.is_finite() && h >= lo - 1e-15 && h <= hi + 1e-15,
                        "{daemon} {sig_name}: {h:e} m written to the DM (limits {lo:e}..{hi:e})"
                    );
                }
                n_dm += 1;
            }
            id if id == DmApplied::ID => {
                let a: DmAppliedHeader = header(r);
                if a.flags & APPLIED_SAFE != 0 && a.t_write_ns > t_signal && safe_after.is_none() {
                    safe_after = Some(a.t_write_ns - t_signal);
                    safe_seq = Some(a.applied_seq);
                }
                seqs[0].push(a.applied_seq);
            }
            id if id == Status::ID => {
                let st: LoopStatus = header(r);
                if st.state == 5 && st.t_write_ns > t_signal && faulted_after.is_none() {
                    faulted_after = Some(st.t_write_ns - t_signal);
                }
                seqs[1].push(st.seq);
            }
            id if id == Measure::ID => seqs[2].push(header::<MeasureRequest>(r).req_seq),
            id if id == PdReading::ID => seqs[3].push(header::<PhotodiodeReading>(r).seq),
            id if id == Estimate::ID => seqs[4].push(header::<EstimateHeader>(r).seq),
            // A controller's start-up zero (seq NO_SEQ) is outside its sequence.
            id if id == DmControl::ID => {
                let seq = header::<DmChannelHeader>(r).seq;
                if seq != NO_SEQ {
                    seqs[5].push(seq);
                }
            }
            _ => {}
        }
    }
    assert!(
        n_dm > 10,
        "{daemon} {sig_name}: only {n_dm} DM writes recorded"
    );
    let restarted = sig != Signal::STOP;
    let owners = [
        "efc-dm",
        "efc-supervisor",
        "efc-supervisor",
        "efc-photodiode",
        "efc-estimator",
        "efc-controller",
    ];
    let names = [
        "dm/applied",
        "loop/status",
        "measure/request",
        "photodiode/reading",
        "estimate/field",
        "dm/channel/control",
    ];
    for ((s, owner), name) in seqs.iter().zip(owners).zip(names) {
        no_gap(
            &format!("{daemon} {sig_name}: {name}"),
            s,
            restarted && owner == daemon,
        );
    }
    let within = |t: Option<u64>, ms: f64| t.is_some_and(|t| (t as f64) * 1e-6 <= ms);
    if daemon == "efc-supervisor" || daemon == "efc-controller" {
        assert!(
            within(safe_after, 2.0 * DM_DEADLINE_MS),
            "{daemon} {sig_name}: DM safe {:?} ms after the signal (limit {} ms)",
            safe_after.map(|t| t as f64 * 1e-6),
            2.0 * DM_DEADLINE_MS
        );
        // What the device received: the first write after the DM writer
        // declared its safe state is that state's, the safe command itself
        // (`[dm] safe_state` = flat, no flat file: zeros within the
        // stroke), bit for bit, written within the same limit (the device
        // topic's own stamp).
        let safe = vec![0.0f64.clamp(lo, hi); cfg.optics.dm.n_act.pow(2)];
        let seq = safe_seq.unwrap();
        let (i, (_, t_write, heights)) = device
            .iter()
            .enumerate()
            .find(|(_, d)| d.0 >= seq)
            .unwrap_or_else(|| {
                panic!("{daemon} {sig_name}: the device never received safe state {seq}")
            });
        assert_eq!(
            device[i].0, seq,
            "{daemon} {sig_name}: the device's first write after the safe state is of state {}",
            device[i].0
        );
        let n_diff = heights
            .iter()
            .zip(&safe)
            .filter(|(a, b)| a.to_bits() != b.to_bits())
            .count();
        assert!(
            heights.len() == safe.len() && n_diff == 0,
            "{daemon} {sig_name}: the device received {} heights, {n_diff} of them not the safe command",
            heights.len()
        );
        assert!(
            within(t_write.checked_sub(t_signal), 2.0 * DM_DEADLINE_MS),
            "{daemon} {sig_name}: the device got the safe command {:.0} ms after the signal",
            (*t_write as f64 - t_signal as f64) * 1e-6
        );
    }
    if [
        "efc-dm",
        "efc-plant",
        "efc-photodiode",
        "efc-estimator",
        "efc-controller",
    ]
    .contains(&daemon)
    {
        assert!(
            within(faulted_after, 2.0 * SUP_DEADLINE_MS),
            "{daemon} {sig_name}: loop faulted {:?} ms after the signal (limit {} ms)",
            faulted_after.map(|t| t as f64 * 1e-6),
            2.0 * SUP_DEADLINE_MS
        );
    }
    // No daemon panicked (the launcher's logs of this instance).
    let logs: Vec<PathBuf> = std::fs::read_dir(&log_dir)
        .map(|d| d.flatten().map(|e| e.path()).collect())
        .unwrap_or_default();
    assert!(!logs.is_empty(), "no daemon logs in {}", log_dir.display());
    for log in logs {
        let text = std::fs::read_to_string(&log).unwrap_or_default();
        assert!(
            !text.contains("panicked"),
            "{daemon} {sig_name}: a panic in {}",
            log.display()
        );
    }
    // The end of every daemon's log, for a failure.
    let sup_tail = log_tails(&log_dir, 8);
    // Stateless daemons and hangs: the run completes. The estimator,
    // controller or supervisor restarted: the run ends saying who.
    let stateful = ["efc-supervisor", "efc-estimator", "efc-controller"].contains(&daemon);
    if stateful && sig != Signal::STOP {
        assert!(
            !run_status.success() && run_err.contains(daemon),
            "{daemon} {sig_name}: the run should end naming {daemon}: {run_err}\n\
             the daemons' logs:\n{sup_tail}"
        );
    } else {
        assert!(
            run_status.success(),
            "{daemon} {sig_name}: the run should complete: {run_err}\n\
             the daemons' logs:\n{sup_tail}"
        );
    }
    let rows = std::fs::read_to_string(run_dir.join("iterations.csv"))
        .map(|t| t.lines().count().saturating_sub(1))
        .unwrap_or(0);
    println!(
        "| {daemon} | {sig_name} | DM safe after {} | loop faulted after {} | run {} |",
        safe_after.map_or("—".into(), |t| format!("{:.0} ms", t as f64 * 1e-6)),
        faulted_after.map_or("—".into(), |t| format!("{:.0} ms", t as f64 * 1e-6)),
        if run_status.success() {
            format!("completed ({rows} rows)")
        } else {
            format!("ended: {}", run_err.lines().last().unwrap_or("").trim())
        }
    );
}

macro_rules! cases {
    ($($name:ident: $daemon:literal, $sig:ident;)*) => {
        $(
            #[test]
            fn $name() {
                case($daemon, Signal::$sig, concat!("SIG", stringify!($sig)));
            }
        )*
    };
}

cases! {
    kill_supervisor: "efc-supervisor", KILL;
    term_supervisor: "efc-supervisor", TERM;
    stop_supervisor: "efc-supervisor", STOP;
    kill_controller: "efc-controller", KILL;
    term_controller: "efc-controller", TERM;
    stop_controller: "efc-controller", STOP;
    kill_estimator: "efc-estimator", KILL;
    term_estimator: "efc-estimator", TERM;
    stop_estimator: "efc-estimator", STOP;
    kill_photodiode: "efc-photodiode", KILL;
    term_photodiode: "efc-photodiode", TERM;
    stop_photodiode: "efc-photodiode", STOP;
    kill_dm: "efc-dm", KILL;
    term_dm: "efc-dm", TERM;
    stop_dm: "efc-dm", STOP;
    kill_plant: "efc-plant", KILL;
    term_plant: "efc-plant", TERM;
    stop_plant: "efc-plant", STOP;
    kill_camera: "efc-camera", KILL;
    term_camera: "efc-camera", TERM;
    stop_camera: "efc-camera", STOP;
}

/// A restarted controller knows no correction (the control channel's
/// history died with its predecessor): it zeroes the channel at start-up,
/// so the DM returns to no correction, and the next run starts from that
/// state with supervisor, estimator and controller agreeing, and converges
/// again. Before, the DM kept the old correction while the new controller
/// started from zero.
#[test]
fn a_restarted_controller_zeroes_the_correction_and_the_next_run_starts_from_it() {
    let tb = TestBus::new("ctlrestart");
    let cfg_path = n64_config(&tb, |_| {});
    let run1 = std::env::temp_dir().join(format!("{}run1", tb.params.prefix));
    let run2 = std::env::temp_dir().join(format!("{}run2", tb.params.prefix));
    let mut args = s(&["--config", cfg_path.to_str().unwrap()]);
    args.extend(tb.args());
    let _files = Files(vec![cfg_path.clone(), run1.clone(), run2.clone()]);
    let _cleanup = Cleanup {
        args: args.clone(),
        files: Vec::new(),
        stopped: Vec::new(),
    };
    let efcctl = env!("CARGO_BIN_EXE_efcctl");
    let ok = |c: &mut Command, what: &str| {
        let o = c.stdout(Stdio::null()).output().unwrap();
        assert!(
            o.status.success(),
            "{what}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
    };
    ok(Command::new(efcctl).arg("up").args(&args), "up");
    let bus = tb.open("ctl-restart-test");
    let applied = bus.subscriber::<DmApplied>().unwrap();
    let run = |dir: &PathBuf| {
        ok(
            Command::new(efcctl).arg("run").args(&args).args([
                "--iterations",
                "3",
                "--out",
                dir.to_str().unwrap(),
            ]),
            "run",
        );
        ni_columns(dir).0
    };
    let first = run(&run1);
    let mut last = None;
    while let Some(a) = applied.receive().unwrap() {
        last = Some(a.payload().to_vec());
    }
    let corrected = last.expect("DM states during the run");
    let peak = corrected.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    assert!(
        peak > 1e-10,
        "no correction on the DM after a run: {peak} m"
    );

    let pid = pid_of("efc-controller", &tb.params.prefix).expect("the controller's pid");
    signal(pid, Signal::KILL);
    // The launcher restarts it (the DM writer holds its safe state
    // meanwhile); the new controller's start-up zero is on the channel.
    let end = Instant::now() + Duration::from_secs(30);
    while pid_of("efc-controller", &tb.params.prefix).is_none_or(|p| p == pid) {
        assert!(Instant::now() < end, "the controller was not restarted");
        std::thread::sleep(Duration::from_millis(20));
    }
    let mut mon = efc_bus::Monitor::new(&bus).unwrap();
    wait_alive(&mut mon, &["efc-controller"]);
    while applied.receive().unwrap().is_some() {}
    let second = run(&run2);
    // The first state the DM applies out of its safe state: no correction
    // (and no probe yet).
    let mut first_state = None;
    while let Some(a) = applied.receive().unwrap() {
        if a.header().flags & APPLIED_SAFE == 0 {
            first_state = Some(a.payload().to_vec());
            break;
        }
    }
    let state = first_state.expect("DM states during the second run");
    let peak2 = state.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    assert!(
        peak2 == 0.0,
        "the second run began on the old correction ({peak2} m; before: {peak} m)"
    );
    assert!(
        first.len() == 4 && second.len() == 4,
        "{first:?} {second:?}"
    );
    // Both runs start from the uncorrected DM (the noise differs) ...
    let r0 = second[0] / first[0];
    assert!(
        (0.5..2.0).contains(&r0),
        "first NI {first:?}, second {second:?}"
    );
    // ... and the second converges as the first did.
    assert!(
        second[3] < 0.1 * second[0],
        "second run did not converge: {second:?} (first {first:?})"
    );
}
