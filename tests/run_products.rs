//! `efcctl run` owns its loop and its products (issue 14, defects 5, 6, 8):
//! - losing the observer — SIGTERM, SIGHUP, a closed stdout (`| head`),
//!   a full disk, or SIGKILL (the supervisor watches its heartbeat) — stops
//!   the loop (loop/status goes idle within seconds, no measurement follows),
//!   and what was recorded is in valid files: `bus.efcrec` reads to its end
//!   without a truncation error, `iterations.csv` holds every iteration the
//!   supervisor reported;
//! - every numeric flag of every command is checked before anything starts
//!   (exit 2, the flag named, no panic);
//! - an existing non-empty `--out` is refused unless `--force`, and without
//!   `--out` a run gets a new dated directory;
//! - the DM RMS and P-V of every row of `iterations.csv` and of every
//!   loop/status are those of the `dm/applied` state that the iteration's
//!   unprobed reading was taken of, computed here from the recording.
//!
//! `EFC_BIN_DIR=DIR` runs these tests with the binaries of DIR (efcctl and
//! the daemons, e.g. a build of an earlier commit) instead of this build's.
//! RELIABILITY.md has the outcomes.

use crate::common::*;
use efc_bus::recording::{self, Record};
use efc_bus::schema::*;
use efc_bus::topics::{DmApplied, Measure, PdReading, Status, Topic};
use rustix::process::{Pid, Signal, kill_process};
use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

/// The efcctl under test (the daemons are taken from its directory).
fn efcctl() -> PathBuf {
    match std::env::var_os("EFC_BIN_DIR") {
        Some(d) => PathBuf::from(d).join("efcctl"),
        None => PathBuf::from(env!("CARGO_BIN_EXE_efcctl")),
    }
}

/// The shipped configuration at N = 64 (as the fault tests), in a file of
/// this test's own.
fn config(tb: &TestBus) -> PathBuf {
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/config/hcst-t.toml"))
        .unwrap();
    let mut t: toml::Table = toml::from_str(&text).unwrap();
    t["optics"]["pupil_samples"] = toml::Value::Integer(64);
    let path = std::env::temp_dir().join(format!("{}.toml", tb.params.prefix));
    std::fs::write(&path, toml::to_string(&t).unwrap()).unwrap();
    path
}

/// An instance of this test: its config, `efcctl up`, and on drop `efcctl
/// down` and the removal of its files.
struct Bench {
    tb: TestBus,
    cfg: PathBuf,
    args: Vec<String>,
    files: Vec<PathBuf>,
}

impl Bench {
    /// Config and bus of an instance, not started.
    fn new(tag: &str) -> Bench {
        let tb = TestBus::new(tag);
        let cfg = config(&tb);
        let mut args = s(&["--config", cfg.to_str().unwrap()]);
        args.extend(tb.args());
        Bench {
            files: vec![cfg.clone()],
            tb,
            cfg,
            args,
        }
    }

    /// `efcctl up` of a new instance.
    fn up(tag: &str) -> Bench {
        let b = Bench::new(tag);
        let up = Command::new(efcctl())
            .arg("up")
            .args(&b.args)
            .stdout(Stdio::null())
            .output()
            .unwrap();
        assert!(
            up.status.success(),
            "up: {}",
            String::from_utf8_lossy(&up.stderr)
        );
        b
    }

    /// A directory of this test, removed at the end.
    fn dir(&mut self, name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("{}{name}", self.tb.params.prefix));
        let _ = std::fs::remove_dir_all(&d);
        self.files.push(d.clone());
        d
    }

    /// `efcctl <cmd>` on this instance.
    fn efcctl(&self, cmd: &[&str]) -> Command {
        let mut c = Command::new(efcctl());
        c.args(cmd).args(&self.args);
        c
    }
}

impl Drop for Bench {
    fn drop(&mut self) {
        let _ = Command::new(efcctl())
            .arg("down")
            .args(&self.args)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status();
        for p in &self.files {
            let _ = std::fs::remove_dir_all(p);
            let _ = std::fs::remove_file(p);
        }
    }
}

fn header<T: bytemuck::Pod>(r: &Record) -> T {
    bytemuck::pod_read_unaligned(&r.header[..std::mem::size_of::<T>()])
}

/// Every record of a recording, which must read to its end without error.
fn read_recording(path: &Path) -> Vec<Record> {
    let reader = recording::open_file(path)
        .unwrap_or_else(|e| panic!("{}: not a recording: {e}", path.display()));
    let (records, err) = reader.read_all();
    assert!(
        err.is_none(),
        "{}: {} records, then {}",
        path.display(),
        records.len(),
        err.unwrap()
    );
    records
}

/// `iterations.csv`: (iteration, DM rms [nm], DM pv [nm]) per row.
fn csv_rows(dir: &Path) -> Vec<(u64, f64, f64)> {
    let path = dir.join("iterations.csv");
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut lines = text.lines();
    assert_eq!(
        lines.next(),
        Some("iteration,smf_ni,camera_ni,dm_rms_nm,dm_pv_nm,t_s,dm_states"),
        "{}",
        path.display()
    );
    lines
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            assert_eq!(f.len(), 7, "{}: row `{l}`", path.display());
            (
                f[0].parse().unwrap(),
                f[3].parse().unwrap(),
                f[4].parse().unwrap(),
            )
        })
        .collect()
}

/// Waits (≤ `limit`) for a child's exit.
fn wait_exit(child: &mut Child, limit: Duration, what: &str) -> ExitStatus {
    let end = Instant::now() + limit;
    loop {
        if let Some(st) = child.try_wait().unwrap() {
            return st;
        }
        assert!(Instant::now() < end, "{what} did not exit within {limit:?}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn stderr_of(child: &mut Child) -> String {
    let mut e = String::new();
    if let Some(mut s) = child.stderr.take() {
        let _ = s.read_to_string(&mut e);
    }
    e
}

/// What the test's own subscribers saw of a run.
#[derive(Default)]
struct Seen {
    /// Iterations reported (finite SMF NI), in order.
    iterations: Vec<u64>,
    /// `t_write_ns` of the first idle status after `since`.
    idle_at: Option<u64>,
}

/// Takes in loop/status messages until `stop` says so or `limit` passes.
fn follow(
    status: &efc_bus::MsgSubscriber<Status>,
    seen: &mut Seen,
    since: u64,
    limit: Duration,
    stop: impl Fn(&Seen) -> bool,
) -> bool {
    let end = Instant::now() + limit;
    loop {
        while let Some(st) = status.receive().unwrap() {
            if st.ni_smf.is_finite() {
                seen.iterations.push(st.iteration);
            }
            if st.state == 0 && st.t_write_ns > since && seen.idle_at.is_none() {
                seen.idle_at = Some(st.t_write_ns);
            }
        }
        if stop(seen) {
            return true;
        }
        if Instant::now() > end {
            return false;
        }
        status.wait(Duration::from_millis(20)).unwrap();
    }
}

/// How the observer of the run is lost.
#[derive(Clone, Copy, PartialEq, Debug)]
enum Loss {
    Term,
    Hup,
    Kill,
    /// Its stdout closed by the reader after 3 lines (`efcctl run | head -n 3`).
    Head,
}

/// A long run whose `efcctl run` is lost mid-run: the loop stops, and the
/// products so far are valid.
fn observer_lost(loss: Loss) {
    let mut b = Bench::up(&format!("lost-{loss:?}").to_lowercase());
    let out = b.dir("run");
    let bus = b.tb.open("run-products-test");
    let status = bus.msg_subscriber::<Status>().unwrap();
    let measure = bus.msg_subscriber::<Measure>().unwrap();
    while status.receive().unwrap().is_some() {}
    let mut run = b
        .efcctl(&["run", "--iterations", "200", "--stall-s", "60"])
        .args(["--out", out.to_str().unwrap()])
        .stdout(if loss == Loss::Head {
            Stdio::piped()
        } else {
            Stdio::null()
        })
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut seen = Seen::default();
    let t_loss;
    if loss == Loss::Head {
        let stdout = run.stdout.take().unwrap();
        let mut lines = BufReader::new(stdout).lines();
        for _ in 0..3 {
            let l = lines.next().expect("3 lines of efcctl run").unwrap();
            println!("efcctl run: {l}");
        }
        // The reader goes, as `head -n 3` does after its third line.
        drop(lines);
        t_loss = efc_bus::clock::now_ns();
    } else {
        assert!(
            follow(&status, &mut seen, 0, Duration::from_secs(90), |s| {
                s.iterations.last().is_some_and(|&i| i >= 2)
            }),
            "the run did not reach iteration 2"
        );
        let sig = match loss {
            Loss::Term => Signal::TERM,
            Loss::Hup => Signal::HUP,
            _ => Signal::KILL,
        };
        t_loss = efc_bus::clock::now_ns();
        kill_process(Pid::from_raw(run.id() as i32).unwrap(), sig).unwrap();
    }
    if loss == Loss::Head {
        // What was reported up to the loss.
        follow(&status, &mut seen, 0, Duration::ZERO, |_| false);
    }
    let at_loss = seen.iterations.last().copied().unwrap_or(0);
    // efcctl run ends (reaped at once, as a shell would: a zombie's pid
    // still exists) ...
    let st = wait_exit(&mut run, Duration::from_secs(60), "efcctl run");
    let err = stderr_of(&mut run);
    // ... and the loop stops: an idle loop/status soon after the loss.
    let stopped = follow(&status, &mut seen, t_loss, Duration::from_secs(30), |s| {
        s.idle_at.is_some()
    });
    assert!(
        stopped,
        "{loss:?}: the loop went on without its efcctl run: iterations {:?} (efcctl run {st}: {err})",
        seen.iterations
    );
    let idle_ms = (seen.idle_at.unwrap() - t_loss) as f64 * 1e-6;
    let after = seen.iterations.last().copied().unwrap_or(0);
    assert!(
        after <= at_loss + 2,
        "{loss:?}: iterations went on from {at_loss} to {after} after the loss"
    );
    // No measurement follows the stop: the DM writer is not left looping.
    while measure.receive().unwrap().is_some() {}
    let quiet_end = Instant::now() + Duration::from_secs(1);
    while Instant::now() < quiet_end {
        assert!(
            measure.receive().unwrap().is_none(),
            "{loss:?}: a measurement was requested after the loop stopped"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(!err.contains("panicked"), "{loss:?}: {err}");
    assert!(!st.success(), "{loss:?}: efcctl run exited 0: {err}");
    match loss {
        Loss::Term => assert!(err.contains("SIGTERM") && err.contains("stopped"), "{err}"),
        Loss::Hup => assert!(err.contains("SIGHUP") && err.contains("stopped"), "{err}"),
        Loss::Head => assert!(err.contains("stdout") && err.contains("stopped"), "{err}"),
        Loss::Kill => {}
    }
    // The products so far. iterations.csv: every iteration reported (a
    // killed efcctl run may not have written the row in flight).
    let rows: Vec<u64> = csv_rows(&out).iter().map(|r| r.0).collect();
    if loss == Loss::Kill {
        assert!(
            seen.iterations.starts_with(&rows) && rows.len() + 1 >= seen.iterations.len(),
            "{loss:?}: iterations.csv has {rows:?}, the supervisor reported {:?}",
            seen.iterations
        );
    } else {
        assert_eq!(
            rows, seen.iterations,
            "{loss:?}: iterations.csv against the supervisor's reports"
        );
        // The recording reads to its end and holds the run's end.
        let records = read_recording(&out.join("bus.efcrec"));
        let idle = records.iter().any(|r| {
            r.topic == Status::ID && {
                let s: LoopStatus = header(r);
                s.state == 0 && s.t_write_ns > t_loss
            }
        });
        assert!(
            idle,
            "{loss:?}: the recording ({} records) ends before the loop stopped",
            records.len()
        );
        for f in ["config.toml", "ni.png", "dm.fits", "psf_before.fits"] {
            assert!(out.join(f).exists(), "{loss:?}: no {f}");
        }
    }
    println!(
        "| efcctl run {loss:?} at iteration {at_loss} | loop idle {idle_ms:.0} ms after | \
         {} rows | exit {st} | {} |",
        rows.len(),
        err.lines().last().unwrap_or("").trim()
    );
}

#[test]
fn sigterm_of_efcctl_run_stops_the_loop_and_keeps_valid_products() {
    observer_lost(Loss::Term);
}

#[test]
fn sighup_of_efcctl_run_stops_the_loop_and_keeps_valid_products() {
    observer_lost(Loss::Hup);
}

#[test]
fn a_closed_stdout_of_efcctl_run_stops_the_loop_and_keeps_valid_products() {
    observer_lost(Loss::Head);
}

#[test]
fn sigkill_of_efcctl_run_makes_the_supervisor_stop_the_loop() {
    observer_lost(Loss::Kill);
}

/// A small file system for the run directory: a tmpfs (as root), unmounted
/// on drop.
struct SmallDisk {
    mount: PathBuf,
}

impl SmallDisk {
    fn new(at: &Path, bytes: u64) -> SmallDisk {
        std::fs::create_dir_all(at).unwrap();
        let st = Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={bytes}"), "tmpfs"])
            .arg(at)
            .status()
            .expect("mount");
        assert!(
            st.success(),
            "mounting a {bytes}-byte tmpfs at {} failed ({st}): this test needs root",
            at.display()
        );
        SmallDisk {
            mount: at.to_path_buf(),
        }
    }
}

impl Drop for SmallDisk {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg("-l").arg(&self.mount).status();
        let _ = std::fs::remove_dir(&self.mount);
    }
}

/// The run directory on a file system that fills mid-run: the write error
/// names the file, the recording is cut back to a record boundary, the loop
/// stops, and iterations.csv holds every iteration reported.
#[test]
fn a_full_disk_stops_the_loop_names_the_file_and_keeps_valid_products() {
    let mut b = Bench::up("fulldisk");
    let mnt = b.dir("disk");
    // A few iterations of the recording (0.5 to 1 MB each at N = 64).
    let disk = SmallDisk::new(&mnt, 3 << 20);
    let out = mnt.join("run");
    let bus = b.tb.open("run-products-test");
    let status = bus.msg_subscriber::<Status>().unwrap();
    while status.receive().unwrap().is_some() {}
    let t0 = efc_bus::clock::now_ns();
    let mut run = b
        .efcctl(&["run", "--iterations", "200", "--stall-s", "60"])
        .args(["--out", out.to_str().unwrap()])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut seen = Seen::default();
    let stopped = follow(&status, &mut seen, t0, Duration::from_secs(120), |s| {
        s.idle_at.is_some()
    });
    let st = wait_exit(&mut run, Duration::from_secs(60), "efcctl run");
    let err = stderr_of(&mut run);
    assert!(
        stopped,
        "the loop went on with its products failing: iterations {:?} ({err})",
        seen.iterations
    );
    assert!(
        !seen.iterations.is_empty() && seen.iterations.len() < 200,
        "the disk filled before the first iteration or never: {:?}",
        seen.iterations
    );
    assert!(!st.success() && !err.contains("panicked"), "{st}: {err}");
    assert!(
        err.contains("bus.efcrec") && err.contains("No space left on device"),
        "the error does not name the file: {err}"
    );
    let records = read_recording(&out.join("bus.efcrec"));
    let rows: Vec<u64> = csv_rows(&out).iter().map(|r| r.0).collect();
    assert_eq!(rows, seen.iterations, "iterations.csv: {err}");
    println!(
        "| run directory on a full 3 MiB tmpfs | {} iterations, then stopped | recording {} records, \
         reads cleanly | {} rows | exit {st} | {} |",
        seen.iterations.len(),
        records.len(),
        rows.len(),
        err.lines().last().unwrap_or("").trim()
    );
    drop(disk);
}

/// Bad numbers on the command line: exit 2 naming the flag, no panic, and
/// nothing started (no iceoryx2 file of the instance, no run directory).
#[test]
fn every_bad_numeric_flag_exits_2_naming_it_before_anything_starts() {
    let mut b = Bench::new("badflags");
    let out = b.dir("out");
    let rec = b.dir("rec.efcrec");
    let cfg = b.cfg.to_str().unwrap().to_string();
    let out_s = out.to_str().unwrap().to_string();
    let rec_s = rec.to_str().unwrap().to_string();
    let huge = u64::MAX.to_string();
    // A valid recording for `replay`.
    std::fs::write(&rec, b"not used: the flag is refused first").unwrap();
    let cases: Vec<(Vec<&str>, &str)> = vec![
        (
            vec!["run", "--out", &out_s, "--stall-s", "nan"],
            "--stall-s",
        ),
        (vec!["run", "--out", &out_s, "--stall-s", "-1"], "--stall-s"),
        (
            vec!["run", "--out", &out_s, "--stall-s", "1e300"],
            "--stall-s",
        ),
        (
            vec!["run", "--out", &out_s, "--stall-s", "inf"],
            "--stall-s",
        ),
        (vec!["run", "--out", &out_s, "--stall-s", "0"], "--stall-s"),
        (
            vec!["run", "--out", &out_s, "--iterations", "-1"],
            "--iterations",
        ),
        (
            vec!["run", "--out", &out_s, "--iterations", "1e300"],
            "--iterations",
        ),
        (
            vec!["demo", "--out", &out_s, "--iterations", &huge],
            "--iterations",
        ),
        (vec!["up", "--timeout-s", "nan"], "--timeout-s"),
        (vec!["up", "--timeout-s", "-1"], "--timeout-s"),
        (vec!["up", "--timeout-s", "1e300"], "--timeout-s"),
        (vec!["status", "--listen-ms", &huge], "--listen-ms"),
        (vec!["status", "--listen-ms", "-1"], "--listen-ms"),
        (vec!["poke", "--actuator", "0", "--nm", "nan"], "--nm"),
        (vec!["poke", "--actuator", "0", "--nm", "inf"], "--nm"),
        (vec!["poke", "--actuator", "0", "--nm", "1e400"], "--nm"),
        (vec!["poke", "--sine", "nan,1"], "--sine"),
        (vec!["bus", "health", "--listen-ms", &huge], "--listen-ms"),
        (
            vec!["bus", "heartbeat", "--name", "x", "--period-ms", &huge],
            "--period-ms",
        ),
        (
            vec!["bus", "heartbeat", "--name", "x", "--period-ms", "0"],
            "--period-ms",
        ),
        (
            vec!["bus", "send", "--count", "1", "--interval-ms", &huge],
            "--interval-ms",
        ),
        (
            vec!["record", "--out", &out_s, "--duration-s", "nan"],
            "--duration-s",
        ),
        (
            vec!["record", "--out", &out_s, "--duration-s", "-1"],
            "--duration-s",
        ),
        (
            vec!["record", "--out", &out_s, "--duration-s", "1e300"],
            "--duration-s",
        ),
        (
            vec!["record", "--out", &out_s, "--poll-ms", &huge],
            "--poll-ms",
        ),
        (vec!["replay", &rec_s, "--linger-ms", &huge], "--linger-ms"),
        (vec!["bench", "bus", "--count", "0"], "--count"),
        (
            vec!["bench", "loop", "--iterations", "0", "--config", &cfg],
            "--iterations",
        ),
        (
            vec!["bench", "loop", "--pupil-samples", "3", "--config", &cfg],
            "--pupil-samples",
        ),
    ];
    // The bus options go before the subcommand's own for `bus`.
    let mut failures = Vec::new();
    for (cmd, flag) in &cases {
        let mut c = Command::new(efcctl());
        let (first, rest) = cmd.split_first().unwrap();
        c.arg(first);
        match *first {
            "bus" => {
                c.args(["--config", &cfg]).args(b.tb.args()).args(rest);
            }
            "bench" => {
                c.args(rest);
            }
            "demo" => {
                c.args(rest).args(["--config", &cfg]).args(b.tb.args());
            }
            _ => {
                c.args(rest).args(&b.args);
            }
        }
        let mut child = c
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let end = Instant::now() + Duration::from_secs(20);
        let st = loop {
            if let Some(st) = child.try_wait().unwrap() {
                break Some(st);
            }
            if Instant::now() > end {
                let _ = child.kill();
                let _ = child.wait();
                break None;
            }
            std::thread::sleep(Duration::from_millis(20));
        };
        let err = stderr_of(&mut child);
        let first_line = err.lines().next().unwrap_or("").to_string();
        let ok = st.is_some_and(|s| s.code() == Some(2))
            && err.contains(flag)
            && !err.contains("panicked");
        println!(
            "| `efcctl {}` | {} | {first_line} |",
            cmd.join(" ").replace(&out_s, "DIR").replace(&rec_s, "FILE"),
            st.map_or("hung (killed after 20 s)".to_string(), |s| s.to_string())
        );
        if !ok {
            failures.push(format!("efcctl {cmd:?}: {st:?}: {err}"));
        }
    }
    // Nothing started: no file of the instance's prefix, no run directory.
    let files = b.tb.params.files();
    assert!(
        failures.is_empty(),
        "{} of {} cases failed:\n{}",
        failures.len(),
        cases.len(),
        failures.join("\n")
    );
    assert!(files.is_empty(), "bus files appeared: {files:?}");
    assert!(!out.exists(), "{} was created", out.display());
}

/// `--out`: a non-empty directory is refused (nothing touched) unless
/// `--force`, which replaces the previous run's products; without `--out`,
/// each run gets a new dated directory under runs/, printed first.
#[test]
fn an_existing_out_is_refused_unless_forced_and_no_out_makes_a_dated_dir() {
    let mut b = Bench::new("out");
    let out = b.dir("old");
    std::fs::create_dir_all(&out).unwrap();
    std::fs::write(out.join("iterations.csv"), "stale\n").unwrap();
    std::fs::write(out.join("psf_after.fits"), "stale").unwrap();
    std::fs::write(out.join("notes.txt"), "mine").unwrap();
    let listing = |d: &Path| {
        let mut v: Vec<String> = std::fs::read_dir(d)
            .unwrap()
            .flatten()
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    };
    let before = listing(&out);
    // Refused, before the bus (no instance is up yet).
    for cmd in [vec!["run"], vec!["demo"]] {
        let o = b
            .efcctl(&cmd)
            .args(["--iterations", "1", "--out", out.to_str().unwrap()])
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            o.status.code() == Some(2) && err.contains("--out") && err.contains("--force"),
            "{cmd:?} --out non-empty: {}: {err}",
            o.status
        );
        assert_eq!(listing(&out), before, "{cmd:?} touched the directory");
        assert_eq!(
            std::fs::read_to_string(out.join("iterations.csv")).unwrap(),
            "stale\n"
        );
        println!(
            "| `efcctl {} --out NONEMPTY` | {} | {} |",
            cmd[0],
            o.status,
            err.trim()
        );
    }
    assert!(b.tb.params.files().is_empty(), "the bus was opened");

    let up = b.efcctl(&["up"]).stdout(Stdio::null()).output().unwrap();
    assert!(
        up.status.success(),
        "{}",
        String::from_utf8_lossy(&up.stderr)
    );
    // --force: this run's products replace the old ones; other files stay.
    let o = b
        .efcctl(&["run", "--iterations", "1", "--force"])
        .args(["--out", out.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "--force: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert_eq!(csv_rows(&out).len(), 2, "--force: iterations.csv");
    assert_ne!(
        std::fs::read(out.join("psf_after.fits")).unwrap_or_default(),
        b"stale",
        "--force left the old run's psf_after.fits"
    );
    assert_eq!(
        std::fs::read_to_string(out.join("notes.txt")).unwrap(),
        "mine"
    );
    read_recording(&out.join("bus.efcrec"));

    // No --out: runs/YYYYMMDD-HHMMSS[-n] under the working directory.
    let cwd = b.dir("cwd");
    std::fs::create_dir_all(&cwd).unwrap();
    let mut dirs = Vec::new();
    for _ in 0..2 {
        let o = b
            .efcctl(&["run", "--iterations", "1"])
            .current_dir(&cwd)
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&o.stdout);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let first = text.lines().next().unwrap_or("");
        let name = first
            .strip_prefix("run directory: runs/")
            .unwrap_or_else(|| panic!("first line: `{first}`"));
        let (stamp, n) = name.split_at(15.min(name.len()));
        let ok = stamp.len() == 15
            && stamp.as_bytes()[8] == b'-'
            && stamp
                .bytes()
                .enumerate()
                .all(|(i, c)| i == 8 || c.is_ascii_digit())
            && (n.is_empty()
                || n.strip_prefix('-')
                    .is_some_and(|k| k.parse::<u32>().is_ok()));
        assert!(ok, "not a dated directory: {name}");
        let dir = cwd.join("runs").join(name);
        assert_eq!(csv_rows(&dir).len(), 2, "{}", dir.display());
        dirs.push(dir);
    }
    assert_ne!(dirs[0], dirs[1], "two runs in one directory");
}

/// The DM RMS and P-V that efcctl run and loop/status report are those of
/// the `dm/applied` state each iteration's unprobed reading was taken of,
/// here with a sine on the user channel that the control command does not
/// hold (what the supervisor used to report).
#[test]
fn the_dm_rms_reported_is_that_of_the_applied_state_measured() {
    let mut b = Bench::up("dmrms");
    let out = b.dir("run");
    let cfg = efc_config::Config::load(&b.cfg).unwrap();
    let poke = b
        .efcctl(&["poke", "--sine", "2,1", "--nm", "2"])
        .output()
        .unwrap();
    assert!(
        poke.status.success(),
        "{}",
        String::from_utf8_lossy(&poke.stderr)
    );
    let o = b
        .efcctl(&["run", "--iterations", "3"])
        .args(["--out", out.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let records = read_recording(&out.join("bus.efcrec"));
    let bench = efc_optics::Bench::new(&cfg.optics, &efc_optics::Band::mono(cfg.optics.lambda0_nm))
        .unwrap();
    let stats = |u: &[f64]| {
        let s = efc_wfsc::metrics::dm_stats(
            &bench.dm().surface(&nalgebra::DVector::from_column_slice(u)),
            bench.pupil(),
        );
        (s.rms_m, s.pv_m)
    };
    let mut applied = std::collections::BTreeMap::new();
    let mut unprobed = Vec::new();
    let mut reading_state = std::collections::BTreeMap::new();
    let mut statuses = Vec::new();
    for r in &records {
        match r.topic {
            id if id == DmApplied::ID => {
                let h: DmAppliedHeader = header(r);
                let u: Vec<f64> = r
                    .payload
                    .chunks_exact(8)
                    .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
                    .collect();
                applied.insert(h.applied_seq, u);
            }
            id if id == Measure::ID => {
                let m: MeasureRequest = header(r);
                if m.role == MeasureRole::Unprobed as u32 {
                    unprobed.push((m.iteration, m.req_seq));
                }
            }
            id if id == PdReading::ID => {
                let p: PhotodiodeReading = header(r);
                reading_state.insert(p.req_seq, p.dm_applied_seq);
            }
            id if id == Status::ID => {
                let s: LoopStatus = header(r);
                if s.ni_smf.is_finite() {
                    statuses.push(s);
                }
            }
            _ => {}
        }
    }
    // Per iteration: the state its unprobed reading was taken of.
    let truth: Vec<(u64, f64, f64)> = unprobed
        .iter()
        .map(|&(it, req)| {
            let seq = reading_state[&req];
            let u = applied
                .get(&seq)
                .unwrap_or_else(|| panic!("applied state {seq} not recorded"));
            let (rms, pv) = stats(u);
            (it, rms, pv)
        })
        .collect();
    let rows = csv_rows(&out);
    assert_eq!(
        rows.len(),
        truth.len(),
        "rows {rows:?}, measurements {truth:?}"
    );
    assert_eq!(statuses.len(), truth.len());
    assert!(truth[0].1 > 1e-10, "the sine is on the DM: {truth:?}");
    let close = |a: f64, b: f64| (a - b).abs() <= 1e-9 * b.abs().max(1e-12);
    for ((row, t), s) in rows.iter().zip(&truth).zip(&statuses) {
        println!(
            "| iteration {} | dm/applied rms {:.4} nm, pv {:.4} nm | iterations.csv {:.4}, {:.4} | loop/status {:.4}, {:.4} |",
            t.0,
            t.1 * 1e9,
            t.2 * 1e9,
            row.1,
            row.2,
            s.dm_rms_m * 1e9,
            s.dm_pv_m * 1e9
        );
        assert_eq!(row.0, t.0);
        assert!(
            close(row.1 * 1e-9, t.1) && close(row.2 * 1e-9, t.2),
            "iteration {}: iterations.csv says DM rms {} nm, pv {} nm; dm/applied held {} nm, {} nm",
            t.0,
            row.1,
            row.2,
            t.1 * 1e9,
            t.2 * 1e9
        );
        assert!(
            close(s.dm_rms_m, t.1) && close(s.dm_pv_m, t.2),
            "iteration {}: loop/status says DM rms {} m; dm/applied held {} m",
            t.0,
            s.dm_rms_m,
            t.1
        );
    }
}
