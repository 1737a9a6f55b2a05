//! The DM's state through hostile traffic and a lost DM writer (issue 14,
//! defects 3–5), on the live multi-process system (`efcctl up`, `efcctl
//! run`, HCST-T at N = 64; a bus of each test alone):
//! - a NaN control message injected mid-run is refused by every consumer of
//!   the control channel (the DM writer, the estimator, the supervisor): the
//!   run completes and no daemon restarts;
//! - a trip (too many actuators at their stroke limits) puts the DM — what
//!   the device receives — in its safe state, ends the run saying why, is
//!   kept until an operator's `efcctl dm reset` (refused while the cause
//!   persists), after which runs work again;
//! - a step-limited command goes on ramping to the commanded heights
//!   without new commands;
//! - a DM writer killed mid-run restores the loop's correction (the
//!   controller's channel history) so that every state measured after the
//!   restart holds it; one that lost an operator's channel ends the run,
//!   saying which.
//!
//! RELIABILITY.md has the rows.

use crate::common::*;
use efc_bus::SlicePublisher;
use efc_bus::schema::*;
use efc_bus::topics::{DmApplied, DmControl, SimDm, Status};
use rustix::process::{Pid, Signal, kill_process};
use std::path::PathBuf;
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

const EFCCTL: &str = env!("CARGO_BIN_EXE_efcctl");
/// Actuators of the HCST-T DM (12 × 12).
const N_ACT: usize = 144;

/// One test's instance: its config (N = 64), the bus, and `efcctl down`
/// plus the removal of its files when dropped.
struct Bench {
    tb: TestBus,
    cfg: PathBuf,
    args: Vec<String>,
}

impl Bench {
    fn up(tag: &str) -> Bench {
        let tb = TestBus::new(tag);
        let text =
            std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/config/hcst-t.toml"))
                .unwrap();
        let mut t: toml::Table = toml::from_str(&text).unwrap();
        t["optics"]["pupil_samples"] = toml::Value::Integer(64);
        let cfg = std::env::temp_dir().join(format!("{}.toml", tb.params.prefix));
        std::fs::write(&cfg, toml::to_string(&t).unwrap()).unwrap();
        let mut args = s(&["--config", cfg.to_str().unwrap()]);
        args.extend(tb.args());
        let b = Bench { tb, cfg, args };
        let up = b.efcctl(&["up"], &[]);
        assert!(up.status.success(), "up: {}", text_of(&up.stderr));
        b
    }

    /// `efcctl <words> <this instance's args> <flags>`, waited for.
    fn efcctl(&self, words: &[&str], flags: &[&str]) -> Output {
        Command::new(EFCCTL)
            .args(words)
            .args(&self.args)
            .args(flags)
            .stdin(Stdio::null())
            .output()
            .unwrap()
    }

    /// The run directory `name` of this test.
    fn run_dir(&self, name: &str) -> PathBuf {
        std::env::temp_dir().join(format!("{}{name}", self.tb.params.prefix))
    }

    /// `efcctl run` of `iterations` into a fresh directory, started.
    fn start_run(&self, iterations: u64, name: &str) -> Proc {
        let dir = self.run_dir(name);
        let _ = std::fs::remove_dir_all(&dir);
        Proc(
            Command::new(EFCCTL)
                .arg("run")
                .args(&self.args)
                .args(["--iterations", &iterations.to_string()])
                .args(["--out", dir.to_str().unwrap(), "--stall-s", "30"])
                .stdin(Stdio::null())
                .stdout(Stdio::piped())
                .stderr(Stdio::piped())
                .spawn()
                .unwrap(),
        )
    }

    /// The state directory of this instance's launcher (logs).
    fn log(&self, daemon: &str) -> String {
        let dir = std::env::temp_dir().join(format!(
            "efc-{}-{}",
            self.tb.params.instance, self.tb.params.prefix
        ));
        std::fs::read_to_string(dir.join(format!("{daemon}.log"))).unwrap_or_default()
    }
}

impl Drop for Bench {
    fn drop(&mut self) {
        let _ = Command::new(EFCCTL)
            .arg("down")
            .args(&self.args)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status();
        let _ = std::fs::remove_file(&self.cfg);
        // Run directories.
        for e in std::fs::read_dir(std::env::temp_dir())
            .into_iter()
            .flatten()
            .flatten()
        {
            if e.file_name()
                .to_string_lossy()
                .starts_with(&self.tb.params.prefix)
            {
                let _ = std::fs::remove_dir_all(e.path());
            }
        }
    }
}

fn text_of(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

/// Waits (≤ 120 s) for `run` to exit; its status, stdout and stderr.
fn finish(mut run: Proc) -> (std::process::ExitStatus, String, String) {
    let end = Instant::now() + Duration::from_secs(120);
    let status = loop {
        if let Some(st) = run.0.try_wait().unwrap() {
            break st;
        }
        assert!(Instant::now() < end, "efcctl run hung");
        std::thread::sleep(Duration::from_millis(50));
    };
    use std::io::Read;
    let (mut out, mut err) = (String::new(), String::new());
    if let Some(mut o) = run.0.stdout.take() {
        let _ = o.read_to_string(&mut out);
    }
    if let Some(mut e) = run.0.stderr.take() {
        let _ = e.read_to_string(&mut err);
    }
    (status, out, err)
}

/// Waits (≤ 90 s) until `loop/status` reports iteration ≥ `it` with a
/// measured NI.
fn wait_iteration(status: &efc_bus::MsgSubscriber<Status>, it: u64) -> LoopStatus {
    let end = Instant::now() + Duration::from_secs(90);
    loop {
        while let Some(st) = status.receive().unwrap() {
            if st.iteration >= it && st.ni_smf.is_finite() {
                return st;
            }
        }
        assert!(Instant::now() < end, "the run did not reach iteration {it}");
        status.wait(Duration::from_millis(20)).unwrap();
    }
}

/// Sends control command `u` [m] as if from a controller (seq `seq`, for
/// iteration `it`).
fn send_control(p: &SlicePublisher<DmControl>, seq: u64, it: u64, u: &[f64]) {
    let t = efc_bus::clock::now_ns();
    p.send(
        &DmChannelHeader {
            seq,
            iteration: it,
            cause_seq: NO_SEQ,
            t_acq_ns: t,
            t_write_ns: t,
            role: ChannelRole::Control as u32,
            probe_index: -1,
            probe_sign: 0,
            n: u.len() as u32,
        },
        u,
    )
    .unwrap();
}

/// Defect 3: one `dm/channel/control` message of 144 NaN, sent mid-run with
/// the current iteration (so that the supervisor's filter would take it),
/// is refused by the DM writer, the estimator and the supervisor alike: the
/// run completes all its iterations, no daemon restarts (same pids), and
/// the NI keeps falling.
#[test]
fn a_nan_control_message_mid_run_is_refused_by_every_consumer() {
    let b = Bench::up("dmsafe-nan");
    let bus = b.tb.open("dmsafe-nan-test");
    let status = bus.msg_subscriber::<Status>().unwrap();
    let control = bus.publisher::<DmControl>().unwrap();
    let pids: Vec<Option<u32>> = ["efc-estimator", "efc-supervisor", "efc-dm"]
        .iter()
        .map(|n| pid_of(n, &b.tb.params.prefix))
        .collect();
    assert!(pids.iter().all(Option::is_some), "{pids:?}");
    let run = b.start_run(6, "nan");
    let st = wait_iteration(&status, 2);
    send_control(&control, 1 << 40, st.iteration, &[f64::NAN; N_ACT]);
    let (code, out, err) = finish(run);
    assert!(code.success(), "the run failed: {err}\n{out}");
    let after: Vec<Option<u32>> = ["efc-estimator", "efc-supervisor", "efc-dm"]
        .iter()
        .map(|n| pid_of(n, &b.tb.params.prefix))
        .collect();
    assert_eq!(pids, after, "a daemon restarted");
    assert!(
        b.log("efc-estimator")
            .contains("control command ignored, as the DM writer refuses it"),
        "the estimator did not log the refusal"
    );
    assert!(
        b.log("efc-dm").contains("command rejected"),
        "the DM writer did not reject it"
    );
    // The loop kept converging: the last NI is well below the first.
    let (ni, _) = ni_columns(&b.run_dir("nan"));
    assert_eq!(ni.len(), 7, "rows: {ni:?}");
    assert!(ni[6] < ni[0] / 10.0, "NI {ni:?}");
}

/// Defect 4 and the step limiter: 1 mm control commands trip the loop
/// open; the device then receives the safe state (the flat channel, zero
/// here) at once, `dm/applied` says safe and tripped, the run ends saying
/// so, a new run is refused, `efcctl dm reset` is refused while a user
/// offset alone would clip every actuator and accepted once it is gone;
/// then runs work again, the estimator linearising at what the DM holds,
/// not at a command sent while it was tripped. A 450 nm offset, 4.5 steps of `max_step_nm`,
/// is reached by the ramp without another command.
#[test]
fn a_trip_puts_the_device_in_its_safe_state_until_an_operator_resets_it() {
    let b = Bench::up("dmsafe-trip");
    let bus = b.tb.open("dmsafe-trip-test");
    let status = bus.msg_subscriber::<Status>().unwrap();
    let control = bus.publisher::<DmControl>().unwrap();
    let applied = bus.subscriber::<DmApplied>().unwrap();
    let sim = bus.subscriber::<SimDm>().unwrap();

    // The ramp: 450 nm everywhere on the user channel, then nothing.
    let poke = b.efcctl(&["poke"], &["--sine", "0,0", "--nm", "450"]);
    assert!(poke.status.success(), "poke: {}", text_of(&poke.stderr));
    let end = Instant::now() + Duration::from_secs(10);
    let mut last = vec![0.0_f64; N_ACT];
    while last.iter().any(|&h| (h - 450e-9).abs() > 1e-15) {
        while let Some(s) = sim.receive().unwrap() {
            last = s.payload().to_vec();
        }
        assert!(
            Instant::now() < end,
            "the DM stopped ramping at {:.1} nm (commanded 450 nm)",
            last[0] * 1e9
        );
        sim.wait(Duration::from_millis(20)).unwrap();
    }
    let zero = b.efcctl(&["poke"], &["--zero"]);
    assert!(
        zero.status.success(),
        "poke --zero: {}",
        text_of(&zero.stderr)
    );

    let run = b.start_run(20, "trip");
    let st = wait_iteration(&status, 1);
    while applied.receive().unwrap().is_some() {}
    while sim.receive().unwrap().is_some() {}
    // Up to eight, until the DM says it tripped (the 5th, `trip_updates`).
    let mut states = Vec::new();
    for i in 0..8 {
        send_control(&control, (1 << 40) + i, st.iteration, &[1e-3; N_ACT]);
        let t = Instant::now();
        while t.elapsed() < Duration::from_millis(30) {
            while let Some(s) = applied.receive().unwrap() {
                states.push((*s.header(), s.payload().to_vec()));
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        if states.iter().any(|(h, _)| h.flags & APPLIED_TRIPPED != 0) {
            break;
        }
    }
    let (code, out, err) = finish(run);
    assert!(!code.success(), "the run went on after a trip: {out}");
    assert!(
        err.contains("tripped"),
        "the run's error does not say why: {err}"
    );

    // What the device and dm/applied got: the trip's state is the safe
    // state (zeros: no flat), flagged safe and tripped; nothing after it.
    while let Some(s) = applied.receive().unwrap() {
        states.push((*s.header(), s.payload().to_vec()));
    }
    let trip = states
        .iter()
        .position(|(h, _)| h.flags & APPLIED_TRIPPED != 0)
        .expect("a tripped state on dm/applied");
    let (h, u) = &states[trip];
    assert!(
        h.flags & APPLIED_SAFE != 0,
        "the trip's state is not the safe state: {h:?}"
    );
    assert!(
        u.iter().all(|&v| v == 0.0),
        "the trip's state is not zero: {u:?}"
    );
    assert!(
        states[trip..]
            .iter()
            .all(|(h, _)| h.flags & APPLIED_TRIPPED != 0),
        "a state after the trip is not flagged tripped"
    );
    let mut device = Vec::new();
    while let Some(s) = sim.receive().unwrap() {
        device.push((s.header().applied_seq, s.payload().to_vec()));
    }
    let (_, d) = device
        .iter()
        .find(|(seq, _)| *seq == h.applied_seq)
        .expect("the device received the trip's state");
    assert!(d.iter().all(|&v| v == 0.0), "the device got {d:?}");
    assert!(
        device
            .iter()
            .all(|(_, d)| d.iter().all(|&v| v.abs() <= 500e-9)),
        "the device got a height beyond the stroke"
    );

    // No run while tripped.
    let refused = finish(b.start_run(2, "refused"));
    assert!(!refused.0.success(), "a run started while tripped");
    assert!(refused.2.contains("tripped"), "{}", refused.2);
    let st = b.efcctl(&["dm", "status"], &[]);
    assert!(
        text_of(&st.stdout).contains("tripped"),
        "{}",
        text_of(&st.stdout)
    );

    // A valid command while tripped (30 nm, a different sign on each
    // actuator): the DM writer holds it back, so nobody may take it as
    // what the DM holds — the estimator linearises at the DM's state.
    let injected: Vec<f64> = (0..N_ACT)
        .map(|k| {
            if (k * 7 + k / 12) % 3 == 0 {
                30e-9
            } else {
                -30e-9
            }
        })
        .collect();
    send_control(&control, 1 << 41, 0, &injected);
    std::thread::sleep(Duration::from_millis(300));

    // The cause persisting: a user offset clipping every actuator.
    let poke = b.efcctl(&["poke"], &["--sine", "0,0", "--nm", "900"]);
    assert!(poke.status.success(), "poke: {}", text_of(&poke.stderr));
    let reset = b.efcctl(&["dm", "reset"], &[]);
    assert!(
        !reset.status.success(),
        "reset accepted while the cause persists"
    );
    assert!(
        text_of(&reset.stderr).contains("cause persists"),
        "{}",
        text_of(&reset.stderr)
    );
    let zero = b.efcctl(&["poke"], &["--zero"]);
    assert!(
        zero.status.success(),
        "poke --zero: {}",
        text_of(&zero.stderr)
    );
    let reset = b.efcctl(&["dm", "reset"], &[]);
    assert!(reset.status.success(), "reset: {}", text_of(&reset.stderr));
    assert!(b.log("efc-dm").contains("trip reset by the operator"));
    let again = b.efcctl(&["dm", "reset"], &[]);
    assert!(!again.status.success(), "a second reset was accepted");
    assert!(text_of(&again.stderr).contains("not tripped"));

    // Runs work again, from no correction (the command injected while
    // tripped is not where the DM is, and not where the estimate starts).
    let (code, out, err) = finish(b.start_run(2, "after"));
    assert!(
        code.success(),
        "the run after the reset failed: {err}\n{out}"
    );
    assert!(
        b.log("efc-estimator")
            .contains("the DM does not hold the last control command"),
        "the estimator did not follow the DM's state"
    );
    let (ni, _) = ni_columns(&b.run_dir("after"));
    assert!(ni[2] < ni[0] / 10.0, "NI {ni:?}");
}

/// Defect 5: `kill -9` of the DM writer mid-run. The new writer takes the
/// loop's correction from the controller's channel history, so every state
/// measured after the restart holds the control command the loop last
/// sent (never the uncorrected DM, never a correction added on top of a
/// lost one), the run completes, and no NI after the kill reaches 10× the
/// NI before it (the uncorrected bench is 300× brighter).
#[test]
fn a_killed_dm_writer_restores_the_loop_correction() {
    let b = Bench::up("dmsafe-kill");
    let bus = b.tb.open("dmsafe-kill-test");
    let status = bus.msg_subscriber::<Status>().unwrap();
    let applied = bus.subscriber::<DmApplied>().unwrap();
    let control = bus.subscriber::<DmControl>().unwrap();
    let run = b.start_run(8, "kill");
    let before = wait_iteration(&status, 3);
    // The correction on the DM before the kill: the newest control command.
    let mut last_control = None;
    while let Some(c) = control.receive().unwrap() {
        last_control = Some((c.header().seq, c.payload().to_vec()));
    }
    let (want_seq, want) = last_control.expect("a control command before the kill");
    while applied.receive().unwrap().is_some() {}
    let pid = pid_of("efc-dm", &b.tb.params.prefix).unwrap();
    let _ = kill_process(Pid::from_raw(pid as i32).unwrap(), Signal::KILL);
    let (code, out, err) = finish(run);
    assert!(code.success(), "the run failed: {err}\n{out}");
    // Every state of the new writer that carries no probe and is not a safe
    // state holds the loop's command of that moment: the one before the
    // kill, or a later one of the controller.
    let mut later = vec![(want_seq, want)];
    while let Some(c) = control.receive().unwrap() {
        later.push((c.header().seq, c.payload().to_vec()));
    }
    let mut checked = 0;
    while let Some(s) = applied.receive().unwrap() {
        let h = s.header();
        if h.flags & APPLIED_SAFE != 0 {
            continue;
        }
        let c = h.channel_seq[ChannelRole::Control as usize];
        assert!(
            later.iter().any(|(seq, _)| *seq == c),
            "state {} holds control {c}, not the loop's ({:?})",
            h.applied_seq,
            later.iter().map(|l| l.0).collect::<Vec<_>>()
        );
        checked += 1;
    }
    assert!(checked > 10, "only {checked} states after the restart");
    // At the floor (≈ 1.6e-6 here) the NI scatters by tens of per cent; the
    // uncorrected bench is 300× brighter (5e-4).
    let (ni, _) = ni_columns(&b.run_dir("kill"));
    let after = &ni[before.iteration as usize + 1..];
    assert!(
        after.iter().all(|&x| x < 10.0 * before.ni_smf),
        "NI {after:?} after the kill, {:e} before it: the correction was lost",
        before.ni_smf
    );
}

/// Defect 5, the other branch: an operator's user offset (`efcctl poke`)
/// dies with a killed DM writer (its publisher is gone); the run must end
/// saying that the DM lost the user channel, not go on with another DM.
#[test]
fn a_killed_dm_writer_that_lost_a_channel_ends_the_run_saying_so() {
    let b = Bench::up("dmsafe-lost");
    let bus = b.tb.open("dmsafe-lost-test");
    let status = bus.msg_subscriber::<Status>().unwrap();
    // Small: a larger offset saturates the photodiode on the probes.
    let poke = b.efcctl(&["poke"], &["--actuator", "66", "--nm", "0.2"]);
    assert!(poke.status.success(), "poke: {}", text_of(&poke.stderr));
    let run = b.start_run(8, "lost");
    wait_iteration(&status, 2);
    let pid = pid_of("efc-dm", &b.tb.params.prefix).unwrap();
    let _ = kill_process(Pid::from_raw(pid as i32).unwrap(), Signal::KILL);
    let (code, out, err) = finish(run);
    assert!(!code.success(), "the run went on with another DM: {out}");
    assert!(
        err.contains("efc-dm lost the user channel"),
        "the run's error does not say what was lost: {err}"
    );
}
