//! The DM writer's watch over its commanders (`[dm] watch`, `deadline_ms`),
//! issue 14 defect 2:
//! - the issue's configuration (`heartbeat_ms = 0.001`, `deadline_ms =
//!   0.002`, with which a SIGSTOP of the supervisor and the controller
//!   mid-run wrote no safe state and the run exited 0) is refused at load:
//!   `efcctl up` and `efc-dm` exit 2 naming `dm.deadline_ms` and the
//!   watched daemon's heartbeat;
//! - a watched daemon that never comes up is a loss one deadline after the
//!   writer's start: the DM stays in its safe state and no command reaches
//!   the device until every watched daemon is alive;
//! - with the smallest deadline validation accepts (3 heartbeat periods of
//!   the commanders) and the smallest heartbeat, a run does not flap into
//!   the safe state, the SIGSTOP of the supervisor and the controller puts
//!   the DM in its safe state within its deadline plus 500 ms, and the DM writer's CPU
//!   use stays small.

use crate::common::*;
use efc_bus::schema::*;
use efc_bus::topics::{DmApplied, DmUser, SimDm, Status};
use efc_bus::{Bus, Monitor};
use rustix::process::{Pid, Signal, kill_process};
use std::path::PathBuf;
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

/// The HCST-T config at N = 64 with `[dm]` keys `dm` set, in a temp file.
fn config(tb: &TestBus, dm: &[(&str, toml::Value)]) -> PathBuf {
    n64_config(tb, |t| {
        let section = t
            .entry("dm")
            .or_insert_with(|| toml::Value::Table(Default::default()))
            .as_table_mut()
            .unwrap();
        for (k, v) in dm {
            section.insert(k.to_string(), v.clone());
        }
    })
}

fn efcctl(cmd: &str, args: &[String], extra: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_efcctl"))
        .arg(cmd)
        .args(args)
        .args(extra)
        .stdin(Stdio::null())
        .output()
        .unwrap()
}

fn signal(pid: u32, sig: Signal) {
    let _ = kill_process(Pid::from_raw(pid as i32).unwrap(), sig);
}

/// User + system CPU time of process `pid` [s].
fn cpu_s(pid: u32) -> f64 {
    let s = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap();
    let f: Vec<&str> = s.rsplit_once(')').unwrap().1.split_whitespace().collect();
    // Fields 14 and 15 (utime, stime) are the 12th and 13th after the name.
    let ticks: f64 = f[11].parse::<f64>().unwrap() + f[12].parse::<f64>().unwrap();
    ticks / 100.0
}

/// The mid-run SIGSTOP of the supervisor and the controller on the bench
/// of `cfg_path`: up, a 12-iteration run, both stopped for 4 s after
/// iteration 2, continued. Returns (safe states published before the stop,
/// ms from the stop to the first safe state, the run's exit status and
/// stderr, the DM writer's CPU share during the run before the stop).
fn stop_commanders_mid_run(
    tb: &TestBus,
    args: &[String],
    cleanup: &mut Cleanup,
) -> (usize, Option<f64>, std::process::ExitStatus, String, f64) {
    let run_dir = std::env::temp_dir().join(format!("{}run", tb.params.prefix));
    cleanup.files.push(run_dir.clone());
    let bus = tb.open("watch-test");
    let status = bus.msg_subscriber::<Status>().unwrap();
    let applied = bus.subscriber::<DmApplied>().unwrap();
    let dm_pid = pid_of("efc-dm", &tb.params.prefix).expect("efc-dm's pid");
    let mut run = Proc(
        Command::new(env!("CARGO_BIN_EXE_efcctl"))
            .arg("run")
            .args(args)
            .args(["--iterations", "12", "--stall-s", "30"])
            .args(["--out", run_dir.to_str().unwrap()])
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap(),
    );
    let mut safe_before = 0;
    let mut started: Option<(Instant, f64)> = None;
    let end = Instant::now() + Duration::from_secs(120);
    loop {
        while let Some(a) = applied.receive().unwrap() {
            if started.is_some() && a.header().flags & APPLIED_SAFE != 0 {
                safe_before += 1;
            }
        }
        if let Some(st) = status.receive().unwrap()
            && st.ni_smf.is_finite()
        {
            if started.is_none() {
                started = Some((Instant::now(), cpu_s(dm_pid)));
            }
            if st.iteration >= 2 {
                break;
            }
        }
        assert!(
            Instant::now() < end,
            "the run did not reach iteration 2 (is the bench up?)"
        );
        status.wait(Duration::from_millis(5)).unwrap();
    }
    let (t_start, cpu_start) = started.unwrap();
    let cpu_share = (cpu_s(dm_pid) - cpu_start) / t_start.elapsed().as_secs_f64();
    while let Some(a) = applied.receive().unwrap() {
        if a.header().flags & APPLIED_SAFE != 0 {
            safe_before += 1;
        }
    }
    let sup = pid_of("efc-supervisor", &tb.params.prefix).unwrap();
    let ctrl = pid_of("efc-controller", &tb.params.prefix).unwrap();
    let t_stop = efc_bus::clock::now_ns();
    signal(sup, Signal::STOP);
    signal(ctrl, Signal::STOP);
    cleanup.stopped = vec![sup, ctrl];
    let mut safe_after = None;
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(4) {
        while let Some(a) = applied.receive().unwrap() {
            let h = a.header();
            if h.flags & APPLIED_SAFE != 0 && h.t_write_ns > t_stop && safe_after.is_none() {
                safe_after = Some((h.t_write_ns - t_stop) as f64 * 1e-6);
            }
        }
        applied.wait(Duration::from_millis(20)).unwrap();
    }
    signal(sup, Signal::CONT);
    signal(ctrl, Signal::CONT);
    cleanup.stopped.clear();
    let end = Instant::now() + Duration::from_secs(180);
    let st = loop {
        if let Some(st) = run.0.try_wait().unwrap() {
            break st;
        }
        assert!(Instant::now() < end, "efcctl run hung after the SIGCONT");
        std::thread::sleep(Duration::from_millis(50));
    };
    let mut err = String::new();
    if let Some(mut e) = run.0.stderr.take() {
        use std::io::Read;
        let _ = e.read_to_string(&mut err);
    }
    (safe_before, safe_after, st, err, cpu_share)
}

/// The issue's case: with `heartbeat_ms = 0.001, deadline_ms = 0.002` the
/// DM writer never saw a commander alive, so it never armed its watch.
/// That configuration is now refused before anything starts. (Should `up`
/// accept it, the issue's run is played to show what it does.)
#[test]
fn the_issues_tiny_deadline_is_refused_at_load() {
    let tb = TestBus::new("tiny");
    let cfg_path = config(
        &tb,
        &[
            ("heartbeat_ms", 0.001.into()),
            ("deadline_ms", 0.002.into()),
        ],
    );
    let mut args = s(&["--config", cfg_path.to_str().unwrap()]);
    args.extend(tb.args());
    let log_dir =
        std::env::temp_dir().join(format!("efc-{}-{}", tb.params.instance, tb.params.prefix));
    let mut cleanup = Cleanup {
        args: args.clone(),
        files: vec![cfg_path.clone(), log_dir],
        stopped: Vec::new(),
    };
    let up = efcctl("up", &args, &[]);
    if up.status.success() {
        let (_, safe_after, st, err, _) = stop_commanders_mid_run(&tb, &args, &mut cleanup);
        panic!(
            "efcctl up accepted dm.deadline_ms = 0.002 (heartbeat_ms = 0.001); with the supervisor \
             and the controller stopped 4 s mid-run the first safe state came after {safe_after:?} \
             ms and the run exited {st} ({})",
            err.lines().last().unwrap_or("")
        );
    }
    let err = String::from_utf8_lossy(&up.stderr);
    assert_eq!(up.status.code(), Some(2), "efcctl up: {err}");
    let file = cfg_path.display().to_string();
    for want in [
        format!("{file}: dm.deadline_ms: "),
        "efc-supervisor".into(),
        "dm.watch[0]".into(),
        "heartbeat period is 50 ms".into(),
    ] {
        assert!(err.contains(&want), "efcctl up: no `{want}` in: {err}");
    }
    // The DM writer itself refuses it the same way.
    let dm = Command::new(env!("CARGO_BIN_EXE_efc-dm"))
        .args(&args)
        .stdin(Stdio::null())
        .output()
        .unwrap();
    let dm_err = String::from_utf8_lossy(&dm.stderr);
    assert_eq!(dm.status.code(), Some(2), "efc-dm: {dm_err}");
    assert!(
        dm_err.contains("dm.deadline_ms") && dm_err.contains("efc-supervisor"),
        "efc-dm: {dm_err}"
    );
    drop(cleanup);
}

/// A commander that never comes up (here the controller; the supervisor is
/// a heartbeat stand-in) is a loss one deadline after the DM writer's
/// start: a user command is held, the device receives only the safe
/// state, and the writer's heartbeat says degraded. Once the controller
/// beats, commands reach the DM again.
#[test]
fn a_watched_daemon_that_never_comes_up_keeps_the_dm_safe() {
    let tb = TestBus::new("never");
    let deadline_ms = 300.0;
    let cfg_path = config(&tb, &[("deadline_ms", deadline_ms.into())]);
    let cfg = efc_config::Config::load(&cfg_path).unwrap();
    assert_eq!(
        cfg.dm.watch,
        ["efc-supervisor", "efc-controller"],
        "the shipped watch"
    );
    let mut args = s(&["--config", cfg_path.to_str().unwrap()]);
    args.extend(tb.args());
    let _files = Cleanup {
        args: Vec::new(),
        files: vec![cfg_path.clone()],
        stopped: Vec::new(),
    };
    let spawn = |bin: &str| {
        Proc(
            Command::new(bin)
                .args(&args)
                .env("RUST_LOG", "warn")
                .stdin(Stdio::null())
                .spawn()
                .unwrap(),
        )
    };
    let bus = Bus::open(&tb.params, "test-never", cfg.bus_sizing()).unwrap();
    let applied = bus.subscriber::<DmApplied>().unwrap();
    let device = bus.subscriber::<SimDm>().unwrap();
    let user = bus.publisher::<DmUser>().unwrap();
    let _plant = spawn(env!("CARGO_BIN_EXE_efc-plant"));
    let _dm = spawn(env!("CARGO_BIN_EXE_efc-dm"));
    let mut hb = s(&["bus"]);
    hb.extend(tb.args());
    hb.extend(s(&[
        "heartbeat",
        "--name",
        "efc-supervisor",
        "--period-ms",
        "50",
    ]));
    let _sup = Proc::efcctl(&hb);
    let mut mon = Monitor::new(&bus).unwrap();
    wait_alive(&mut mon, &["efc-plant", "efc-dm", "efc-supervisor"]);
    let t_alive = Instant::now();
    // The writer says so in its heartbeat (state 1, degraded) once its
    // deadline passed without the controller.
    let dm_state = |mon: &mut Monitor| {
        mon.poll()
            .unwrap()
            .iter()
            .find(|d| d.name == "efc-dm")
            .and_then(|d| d.last)
            .map(|h| h.state)
    };
    let end = Instant::now() + Duration::from_secs(10);
    while dm_state(&mut mon) != Some(1) && Instant::now() < end {
        std::thread::sleep(Duration::from_millis(20));
    }
    let waited = t_alive.elapsed();
    let n = cfg.optics.dm.n_act.pow(2);
    let poke: Vec<f64> = (0..n).map(|k| if k == 40 { 20e-9 } else { 0.0 }).collect();
    let send = |seq: u64| {
        user.send(
            &DmChannelHeader {
                seq,
                n: n as u32,
                role: ChannelRole::User as u32,
                cause_seq: NO_SEQ,
                ..Default::default()
            },
            &poke,
        )
        .unwrap();
    };
    // Past the deadline for sure, then a command.
    std::thread::sleep(Duration::from_secs_f64(2.0 * deadline_ms * 1e-3));
    send(1);
    let t0 = Instant::now();
    let mut leaked = Vec::new();
    while t0.elapsed() < Duration::from_millis(1500) {
        while let Some(a) = applied.receive().unwrap() {
            let h = a.header();
            if h.flags & APPLIED_SAFE == 0 {
                leaked.push(format!(
                    "dm/applied state {} (user seq {}) not safe",
                    h.applied_seq, h.channel_seq[3]
                ));
            }
        }
        while let Some(d) = device.receive().unwrap() {
            if d.payload().iter().any(|&v| v != 0.0) {
                leaked.push(format!(
                    "the device got state {} with a non-zero height",
                    d.header().applied_seq
                ));
            }
        }
        applied.wait(Duration::from_millis(20)).unwrap();
    }
    assert!(
        leaked.is_empty(),
        "efc-controller never came up, yet a command reached the DM: {leaked:?}"
    );
    assert_eq!(
        dm_state(&mut mon),
        Some(1),
        "the DM writer's heartbeat does not say degraded {waited:?} after it was alive"
    );
    // The controller comes up: the next command is applied.
    let mut hb = s(&["bus"]);
    hb.extend(tb.args());
    hb.extend(s(&[
        "heartbeat",
        "--name",
        "efc-controller",
        "--period-ms",
        "50",
    ]));
    let _ctrl = Proc::efcctl(&hb);
    wait_alive(&mut mon, &["efc-controller"]);
    let end = Instant::now() + Duration::from_secs(30);
    let mut seq = 2;
    'applied: loop {
        send(seq);
        let t0 = Instant::now();
        while t0.elapsed() < Duration::from_millis(300) {
            while let Some(a) = applied.receive().unwrap() {
                let h = a.header();
                if h.flags & APPLIED_SAFE == 0 && h.channel_seq[3] == seq {
                    assert_eq!(a.payload(), &poke[..]);
                    break 'applied;
                }
            }
            applied.wait(Duration::from_millis(20)).unwrap();
        }
        assert!(
            Instant::now() < end,
            "commands still held with both commanders alive"
        );
        seq += 1;
    }
}

/// The smallest deadline and heartbeat validation accepts (3 periods of
/// the commanders' 50 ms heartbeats; 5 ms): the run does not flap into
/// the safe state, the SIGSTOP of both commanders puts the DM in its safe
/// state within its deadline plus 500 ms, the run goes on after SIGCONT, and the DM
/// writer's CPU use stays low.
#[test]
fn the_smallest_valid_deadline_neither_flaps_nor_misses_a_stop() {
    let tb = TestBus::new("small");
    let deadline_ms = 150.0;
    let cfg_path = config(
        &tb,
        &[
            ("heartbeat_ms", 5.0.into()),
            ("deadline_ms", deadline_ms.into()),
        ],
    );
    let mut args = s(&["--config", cfg_path.to_str().unwrap()]);
    args.extend(tb.args());
    let log_dir =
        std::env::temp_dir().join(format!("efc-{}-{}", tb.params.instance, tb.params.prefix));
    let mut cleanup = Cleanup {
        args: args.clone(),
        files: vec![cfg_path.clone(), log_dir.clone()],
        stopped: Vec::new(),
    };
    let up = efcctl("up", &args, &[]);
    assert!(
        up.status.success(),
        "up: {}",
        String::from_utf8_lossy(&up.stderr)
    );
    let (safe_before, safe_after, st, err, cpu) = stop_commanders_mid_run(&tb, &args, &mut cleanup);
    println!(
        "safe states before the stop: {safe_before}; DM safe {safe_after:?} ms after it; \
         efc-dm CPU {:.1} %; run: {st}",
        cpu * 100.0
    );
    assert_eq!(
        safe_before, 0,
        "the DM flapped into its safe state before anything was stopped"
    );
    // The deadline, then the monitor's poll and the safe write on a loaded
    // machine (464 ms measured with 5 builds on 2 cores).
    let limit_ms = deadline_ms + 500.0;
    assert!(
        safe_after.is_some_and(|t| t <= limit_ms),
        "DM safe {safe_after:?} ms after the SIGSTOP (limit {limit_ms} ms)"
    );
    assert!(
        st.success(),
        "the run did not complete after SIGCONT: {err}\nthe daemons' logs:\n{}",
        log_tails(&log_dir, 8)
    );
    assert!(cpu < 0.25, "efc-dm used {:.0} % CPU", cpu * 100.0);
}
