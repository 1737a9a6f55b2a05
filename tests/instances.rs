//! Instances side by side, the configuration fixed at `efcctl up`, and a
//! killed launcher (issue 14, defects 1, 9 and 11):
//! - `down` and `status` of one instance leave another working, whatever
//!   their names: a prefix that extends another (`P` and `Pc_`), two
//!   instances on one prefix, and two pairs of names whose launcher state
//!   directories used to be the same (`--instance I-x --prefix P` and
//!   `--instance I --prefix x-P`);
//! - every daemon the launcher starts or restarts runs the configuration of
//!   `up`; `efcctl run` refuses a file that is not that one, names what each
//!   daemon runs, and records the configuration the daemons use; a daemon
//!   that exits with code 2 is not restarted;
//! - with the launcher killed, `status` and the running `efcctl run` say so,
//!   and `down` stops the daemons in order and removes what is left, also
//!   when no launcher and no daemon is left.
//!
//! Every step waits for an observable state (an exit, a line, a file, a
//! heartbeat), with generous deadlines: the machine is shared.

use crate::common::*;
use std::collections::BTreeMap;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

/// The daemons `efcctl up` launches (the roster's).
static ALL: std::sync::LazyLock<Vec<&str>> = std::sync::LazyLock::new(|| {
    efc_bus::roster::Daemon::launched()
        .map(|d| d.name())
        .collect()
});

/// The HCST-T config at N = 64 (with `extra` TOML appended), in a temp file.
fn config(name: &str, extra: &str) -> PathBuf {
    let base = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/config/hcst-t.toml"))
        .unwrap()
        .replace("pupil_samples = 128", "pupil_samples = 64");
    assert!(base.contains("pupil_samples = 64"));
    let path = std::env::temp_dir().join(format!("{name}.toml"));
    std::fs::write(&path, base + extra).unwrap();
    path
}

fn efcctl(cmd: &str, args: &[String], extra: &[&str]) -> Output {
    let out = Command::new(env!("CARGO_BIN_EXE_efcctl"))
        .arg(cmd)
        .args(args)
        .args(extra)
        .output()
        .expect("run efcctl");
    eprintln!(
        "--- efcctl {cmd} {args:?} {extra:?}: {}\n{}{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

/// One instance of a test: its bus, its config, its command-line arguments.
struct Inst {
    params: efc_bus::BusParams,
    cfg: PathBuf,
}

impl Inst {
    fn new(instance: String, prefix: String, cfg: &Path) -> Inst {
        Inst {
            params: efc_bus::BusParams {
                instance,
                prefix,
                root: None,
            },
            cfg: cfg.to_path_buf(),
        }
    }
    fn args(&self) -> Vec<String> {
        let mut a = args_of(&self.params);
        a.extend(s(&["--config", self.cfg.to_str().unwrap()]));
        a
    }
    /// The launcher's state directory (these tests give it only prefixes
    /// without `-`, whose directory name is `/tmp/efc-<instance>-<prefix>`).
    fn state(&self) -> PathBuf {
        assert!(!self.params.prefix.contains('-'));
        PathBuf::from(format!(
            "/tmp/efc-{}-{}",
            self.params.instance, self.params.prefix
        ))
    }
    fn up(&self, only: &[&str]) {
        let mut extra = vec!["--timeout-s", "180"];
        let list = only.join(",");
        if only != ALL.as_slice() {
            extra.extend(["--only", &list]);
        }
        let out = efcctl("up", &self.args(), &extra);
        assert_eq!(out.status.code(), Some(0), "up of {}", self.params.instance);
    }
    fn launcher(&self) -> u32 {
        std::fs::read_to_string(self.state().join("launcher.pid"))
            .unwrap()
            .trim()
            .parse()
            .unwrap()
    }
    /// `efcctl status`: its text and the state of each daemon row.
    fn status(&self) -> (String, BTreeMap<String, String>) {
        let out = efcctl("status", &self.args(), &["--listen-ms", "600"]);
        assert!(out.status.success());
        let t = text(&out.stdout);
        let rows = t
            .lines()
            .filter_map(|l| {
                let f: Vec<&str> = l.split_whitespace().collect();
                (f.len() >= 5 && f[0].starts_with("efc-")).then(|| (f[0].into(), f[1].into()))
            })
            .collect();
        (t, rows)
    }
    /// Waits (≤ 60 s) until `status` shows each of `names` alive.
    fn all_alive(&self, names: &[&str], when: &str) {
        let t0 = Instant::now();
        loop {
            let (t, rows) = self.status();
            if names
                .iter()
                .all(|n| rows.get(*n).is_some_and(|s| s == "alive"))
            {
                return;
            }
            assert!(
                t0.elapsed() < Duration::from_secs(60),
                "{when}: instance {} not all alive: {t}",
                self.params.instance
            );
            std::thread::sleep(Duration::from_millis(200));
        }
    }
    /// `efcctl poke` of actuator 5 by `nm`: the largest height the DM
    /// writer applied [nm].
    fn poke(&self, nm: f64, when: &str) -> f64 {
        let out = efcctl(
            "poke",
            &self.args(),
            &["--actuator", "5", "--nm", &nm.to_string()],
        );
        assert_eq!(
            out.status.code(),
            Some(0),
            "{when}: poke on {} failed: {}",
            self.params.instance,
            text(&out.stderr)
        );
        let t = text(&out.stdout);
        t.split("largest height ")
            .nth(1)
            .and_then(|r| r.split_whitespace().next())
            .and_then(|v| v.parse().ok())
            .unwrap_or_else(|| panic!("{when}: no height in {t:?}"))
    }
    /// Its up and working: the launcher running, `names` alive, a poke
    /// applied in full.
    fn working(&self, launcher: u32, names: &[&str], when: &str) {
        assert!(
            pid_alive(launcher),
            "{when}: the launcher of {} (pid {launcher}) is gone",
            self.params.instance
        );
        self.all_alive(names, when);
        let h = self.poke(3.0, when);
        assert!((h - 3.0).abs() < 1e-6, "{when}: poke applied as {h} nm");
    }
}

impl Drop for Inst {
    fn drop(&mut self) {
        let _ = Command::new(env!("CARGO_BIN_EXE_efcctl"))
            .arg("down")
            .args(self.args())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status();
        self.params.remove_files();
        if !std::thread::panicking() && !self.params.prefix.contains('-') {
            let _ = std::fs::remove_dir_all(self.state());
        }
    }
}

/// Removes a file when dropped.
struct TempFile(PathBuf);

impl Drop for TempFile {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
        let _ = std::fs::remove_file(&self.0);
    }
}

fn pid_alive(pid: u32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat")).is_ok_and(|s| {
        s.rsplit_once(')')
            .and_then(|(_, r)| r.trim_start().chars().next())
            .is_some_and(|c| c != 'Z' && c != 'X')
    })
}

fn kill9(pid: u32) {
    let _ = rustix::process::kill_process(
        rustix::process::Pid::from_raw(pid as i32).unwrap(),
        rustix::process::Signal::KILL,
    );
}

fn wait_gone(pid: u32, what: &str) {
    let t0 = Instant::now();
    while pid_alive(pid) {
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "{what} (pid {pid}) still alive"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// The pids of each daemon in the launcher's `daemons.state`.
fn daemon_pids(state: &Path) -> BTreeMap<String, u32> {
    std::fs::read_to_string(state.join("daemons.state"))
        .unwrap_or_default()
        .lines()
        .filter_map(|l| {
            let f: Vec<&str> = l.split_whitespace().collect();
            Some((f.first()?.to_string(), f.get(1)?.parse().ok()?))
        })
        .collect()
}

/// Defect 1, the state directory: `--instance I-x --prefix P` and
/// `--instance I --prefix x-P` were both `/tmp/efc-I-x-P`, so `status` of
/// the second, never up, showed the first's launcher, and its `down`
/// stopped it.
#[test]
fn status_and_down_of_an_instance_not_up_leave_one_of_a_similar_name_alone() {
    let tb = TestBus::new("isod");
    let cfg = config(&format!("{}isod", tb.params.prefix), "");
    let _cfg = TempFile(cfg.clone());
    let (i, p) = (tb.params.instance.clone(), tb.params.prefix.clone());
    let live = Inst::new(format!("{i}-x"), p.clone(), &cfg);
    let other = Inst::new(i.clone(), format!("x-{p}"), &cfg);
    live.up(&ALL);
    let launcher = live.launcher();
    live.working(launcher, &ALL, "after up");

    let (t, rows) = other.status();
    assert!(
        t.contains("launcher: not running"),
        "status of {i}/x-{p}, never up: {t}"
    );
    assert!(rows.is_empty(), "status of the instance not up: {t}");
    live.working(launcher, &ALL, "after status of the other instance");

    let out = efcctl("down", &other.args(), &[]);
    assert_eq!(out.status.code(), Some(0));
    assert!(
        text(&out.stdout).contains("not running"),
        "down of the instance not up: {}",
        text(&out.stdout)
    );
    live.working(launcher, &ALL, "after down of the other instance");
}

/// The files of prefix `params` once two looks 300 ms apart agree (at most
/// 5 s): a live instance removes a finished client's files itself.
fn settled_files(params: &efc_bus::BusParams) -> Vec<PathBuf> {
    let t0 = Instant::now();
    let look = || {
        let mut f = params.files();
        f.sort();
        f
    };
    let mut last = look();
    loop {
        std::thread::sleep(Duration::from_millis(300));
        let now = look();
        if now == last || t0.elapsed() > Duration::from_secs(5) {
            return now;
        }
        last = now;
    }
}

/// Defect 1, the files: removal by plain name prefix let `down` of prefix
/// `P` delete the files of a live instance of prefix `Pc_`; and the files of
/// one prefix are shared by its instances.
#[test]
fn down_of_one_instance_leaves_a_longer_prefix_and_its_own_prefix_working() {
    let tb = TestBus::new("isop");
    let cfg = config(&format!("{}isop", tb.params.prefix), "");
    let _cfg = TempFile(cfg.clone());
    let (i, p) = (tb.params.instance.clone(), tb.params.prefix.clone());
    let live = Inst::new(format!("{i}-b"), format!("{p}c_"), &cfg);
    let shorter = Inst::new(format!("{i}-a"), p.clone(), &cfg);
    let same = Inst::new(format!("{i}-c"), format!("{p}c_"), &cfg);
    live.up(&ALL);
    let launcher = live.launcher();
    live.working(launcher, &ALL, "after up");
    shorter.up(&["efc-plant"]);
    same.up(&["efc-plant"]);

    // Down of prefix P: the live instance of prefix Pc_ keeps its files.
    // Its own processes remove what a finished client (`poke`) left, so the
    // files are taken once that has settled: two looks 300 ms apart agree.
    let before = settled_files(&live.params);
    assert!(!before.is_empty());
    let out = efcctl("down", &shorter.args(), &[]);
    assert_eq!(out.status.code(), Some(0));
    let gone: Vec<&PathBuf> = before.iter().filter(|f| !f.exists()).collect();
    assert!(
        gone.is_empty(),
        "down of prefix {p} removed {} of the {} files of prefix {p}c_: {gone:?}",
        gone.len(),
        before.len()
    );
    assert!(
        shorter.params.files().is_empty(),
        "down of {p} left its files: {:?}",
        shorter.params.files()
    );
    live.working(launcher, &ALL, "after down of the shorter prefix");

    // Down of another instance of the same prefix.
    let out = efcctl("down", &same.args(), &[]);
    assert_eq!(out.status.code(), Some(0));
    live.working(
        launcher,
        &ALL,
        "after down of another instance of its prefix",
    );
    let out = efcctl("status", &same.args(), &["--listen-ms", "300"]);
    assert!(
        text(&out.stdout).contains("launcher: not running"),
        "{}",
        text(&out.stdout)
    );
}

/// Defect 9: the launcher's daemons run the configuration of `up`, whatever
/// becomes of the file; `run` refuses the edited file, saying what each
/// daemon runs, and records the configuration the daemons use.
#[test]
fn the_configuration_is_the_one_of_up_for_restarts_and_runs() {
    let tb = TestBus::new("cfgfix");
    let cfg = config(&format!("{}cfgfix", tb.params.prefix), "");
    let _cfg = TempFile(cfg.clone());
    let original = std::fs::read(&cfg).unwrap();
    let inst = Inst::new(tb.params.instance.clone(), tb.params.prefix.clone(), &cfg);
    inst.up(&ALL);
    let launcher = inst.launcher();
    inst.all_alive(&ALL, "after up");
    assert!((inst.poke(10.0, "with the config of up") - 10.0).abs() < 1e-6);

    // The file is edited after up: a 2 nm stroke.
    std::fs::write(
        &cfg,
        [original.as_slice(), b"\n[dm]\nstroke_max_nm = 2.0\n"].concat(),
    )
    .unwrap();
    let run_dir = std::env::temp_dir().join(format!("{}cfgfix-run", tb.params.prefix));
    let _run_dir = TempFile(run_dir.clone());
    let out = efcctl(
        "run",
        &inst.args(),
        &["--iterations", "1", "--out", run_dir.to_str().unwrap()],
    );
    let err = text(&out.stderr);
    assert_eq!(
        out.status.code(),
        Some(2),
        "a run on the edited file was not refused: {err}"
    );
    let copy = inst.state().join("config.toml");
    for what in ["efc-dm", "efc-supervisor", copy.to_str().unwrap()] {
        assert!(
            err.contains(what),
            "the refusal does not name {what}: {err}"
        );
    }
    assert!(!run_dir.join("iterations.csv").exists());

    // A restarted DM writer runs the configuration of up: full stroke.
    let old = daemon_pids(&inst.state())["efc-dm"];
    kill9(old);
    wait_gone(old, "the killed efc-dm");
    let t0 = Instant::now();
    let new = loop {
        if let Some(&p) = daemon_pids(&inst.state()).get("efc-dm")
            && p != old
            && pid_alive(p)
        {
            break p;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "efc-dm not restarted"
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    inst.all_alive(&ALL, "after the restart of efc-dm");
    let h = inst.poke(10.0, "after the restart");
    assert!(
        (h - 10.0).abs() < 1e-6,
        "the restarted efc-dm (pid {new}) applied {h} nm of 10: it runs the edited file"
    );
    assert!(pid_alive(launcher));

    // A run with the launcher's copy: the daemons' configuration recorded.
    let mut args = args_of(&inst.params);
    args.extend(s(&["--config", copy.to_str().unwrap()]));
    let run_dir = std::env::temp_dir().join(format!("{}cfgfix-run2", tb.params.prefix));
    let _run_dir2 = TempFile(run_dir.clone());
    let out = efcctl(
        "run",
        &args,
        &["--iterations", "1", "--out", run_dir.to_str().unwrap()],
    );
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    assert_eq!(
        std::fs::read(run_dir.join("config.toml")).unwrap(),
        original
    );
    let sum = std::fs::read_to_string(run_dir.join("config.sha256")).unwrap();
    let (hex, name) = sum.trim_end().split_once("  ").unwrap();
    assert_eq!(name, "config.toml");
    assert_eq!(hex.len(), 64);
    // Every daemon states it in `status`.
    let (t, _) = inst.status();
    for &d in ALL.iter() {
        let row = t.lines().find(|l| l.starts_with(d)).unwrap();
        assert!(row.contains(&hex[..16]), "{d} does not state {hex}: {t}");
    }
}

/// Defect 9: a daemon that exits with code 2 (bad configuration) is not
/// restarted, and `up` says so at once.
#[test]
fn a_daemon_that_exits_with_code_2_is_not_restarted() {
    let tb = TestBus::new("exit2");
    let cfg = config(&format!("{}exit2", tb.params.prefix), "");
    // The controller refuses a Jacobian file that does not exist (exit 2).
    let text_cfg = std::fs::read_to_string(&cfg).unwrap().replace(
        "[control]\n",
        "[control]\njacobian_file = \"no-such-jacobian.json\"\n",
    );
    assert!(text_cfg.contains("no-such-jacobian"));
    std::fs::write(&cfg, text_cfg).unwrap();
    let _cfg = TempFile(cfg.clone());
    let inst = Inst::new(tb.params.instance.clone(), tb.params.prefix.clone(), &cfg);
    let t0 = Instant::now();
    let out = efcctl(
        "up",
        &inst.args(),
        &["--only", "efc-controller", "--timeout-s", "40"],
    );
    let took = t0.elapsed();
    let err = text(&out.stderr);
    let log = std::fs::read_to_string(inst.state().join("efc-controller.log")).unwrap();
    let starts = log.matches("starting efc-controller").count();
    assert_eq!(starts, 1, "efc-controller started {starts} times:\n{log}");
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains("efc-controller exited with code 2") && err.contains("jacobian_file"),
        "{err}"
    );
    assert!(took < Duration::from_secs(40), "up took {took:?}");
    let state = std::fs::read_to_string(inst.state().join("daemons.state")).unwrap();
    assert!(state.contains("efc-controller - 0 exited-2"), "{state}");
}

/// Defect 11: the launcher killed mid-run. The run goes on and says so;
/// `status` says so; `down` stops the daemons in order and removes the
/// instance's files.
#[test]
fn a_killed_launcher_is_reported_and_down_still_stops_everything() {
    let tb = TestBus::new("nolaunch");
    let cfg = config(&format!("{}nolaunch", tb.params.prefix), "");
    let _cfg = TempFile(cfg.clone());
    let inst = Inst::new(tb.params.instance.clone(), tb.params.prefix.clone(), &cfg);
    inst.up(&ALL);
    let launcher = inst.launcher();
    let pids = daemon_pids(&inst.state());
    let run_dir = std::env::temp_dir().join(format!("{}nolaunch-run", tb.params.prefix));
    let _run_dir = TempFile(run_dir.clone());
    let out_path = run_dir.with_extension("out");
    let err_path = run_dir.with_extension("err");
    let _o = TempFile(out_path.clone());
    let _e = TempFile(err_path.clone());
    let mut run = Proc(
        Command::new(env!("CARGO_BIN_EXE_efcctl"))
            .arg("run")
            .args(inst.args())
            // Long enough (≈ 2.5 s at 65 ms per iteration) that the run is
            // still going when the launcher watch (every 250 ms) looks.
            .args(["--iterations", "40", "--out", run_dir.to_str().unwrap()])
            .stdout(std::fs::File::create(&out_path).unwrap())
            .stderr(std::fs::File::create(&err_path).unwrap())
            .spawn()
            .unwrap(),
    );
    let wait_for = |path: &Path, what: &str, secs: u64| {
        let t0 = Instant::now();
        loop {
            let t = std::fs::read_to_string(path).unwrap_or_default();
            if t.contains(what) {
                return t;
            }
            assert!(
                t0.elapsed() < Duration::from_secs(secs),
                "no {what:?} in {} after {secs} s: {t}",
                path.display()
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    };
    wait_for(&out_path, "it   1", 180);
    kill9(launcher);
    wait_gone(launcher, "the killed launcher");
    let err = wait_for(&err_path, "launcher", 30);
    assert!(
        err.contains("GONE") && err.contains("no longer restarted"),
        "the run's warning: {err}"
    );
    let (t, rows) = inst.status();
    assert!(
        t.contains("launcher: GONE") && t.contains("no longer restarted"),
        "status: {t}"
    );
    for &d in ALL.iter() {
        assert_eq!(rows.get(d).map(String::as_str), Some("alive"), "{t}");
    }
    // The run goes on to its end.
    let t0 = Instant::now();
    let status = loop {
        if let Some(s) = run.0.try_wait().unwrap() {
            break s;
        }
        assert!(t0.elapsed() < Duration::from_secs(240), "the run hangs");
        std::thread::sleep(Duration::from_millis(100));
    };
    let mut rest = String::new();
    let _ = std::fs::File::open(&err_path)
        .unwrap()
        .read_to_string(&mut rest);
    assert!(status.success(), "the run failed: {rest}");

    // Down: every daemon stopped, in the launcher's reverse order.
    let out = efcctl("down", &inst.args(), &[]);
    assert_eq!(out.status.code(), Some(0));
    let o = text(&out.stdout);
    let order: Vec<&str> = o
        .lines()
        .filter_map(|l| l.strip_prefix("stopped ")?.split_whitespace().next())
        .collect();
    let mut want = ALL.to_vec();
    want.reverse();
    assert_eq!(order, want, "{o}");
    for (d, p) in &pids {
        assert!(!pid_alive(*p), "{d} (pid {p}) still runs after down");
    }
    let left = inst.params.files();
    assert!(left.is_empty(), "files left after down: {left:?}");
}

/// Defect 11: with no launcher and no daemon left (all killed), `down`
/// still removes what they left of the instance.
#[test]
fn down_removes_what_killed_processes_left() {
    let tb = TestBus::new("leftover");
    let cfg = config(&format!("{}leftover", tb.params.prefix), "");
    let _cfg = TempFile(cfg.clone());
    let inst = Inst::new(tb.params.instance.clone(), tb.params.prefix.clone(), &cfg);
    inst.up(&["efc-plant", "efc-dm"]);
    let launcher = inst.launcher();
    let pids = daemon_pids(&inst.state());
    kill9(launcher);
    wait_gone(launcher, "the launcher");
    for (d, p) in &pids {
        kill9(*p);
        wait_gone(*p, d);
    }
    assert!(!inst.params.files().is_empty(), "SIGKILL left no file");
    let out = efcctl("down", &inst.args(), &[]);
    assert_eq!(out.status.code(), Some(0));
    let left = inst.params.files();
    assert!(
        left.is_empty(),
        "down with nothing running left {} files: {left:?}",
        left.len()
    );
    let (t, rows) = inst.status();
    assert!(
        rows.is_empty() && t.contains("launcher: not running"),
        "{t}"
    );
}
