//! Helpers of the system tests: a unique bus per test, and child processes
//! that are always stopped.

#![allow(dead_code)]

use efc_bus::{Bus, BusParams, Sizing};
use std::process::{Child, Command};
use std::sync::atomic::{AtomicUsize, Ordering};

static COUNTER: AtomicUsize = AtomicUsize::new(0);

/// A bus instance and iceoryx2 prefix of this test alone; its files are
/// removed when it is dropped.
pub struct TestBus {
    pub params: BusParams,
}

impl TestBus {
    pub fn new(tag: &str) -> TestBus {
        let n = COUNTER.fetch_add(1, Ordering::SeqCst);
        let pid = std::process::id();
        TestBus {
            params: BusParams {
                instance: format!("t{pid}-{n}-{tag}"),
                prefix: format!("efct{pid}x{n}_"),
                root: None,
            },
        }
    }

    /// Another instance on the same prefix.
    pub fn instance(&self, suffix: &str) -> BusParams {
        BusParams {
            instance: format!("{}-{suffix}", self.params.instance),
            ..self.params.clone()
        }
    }

    pub fn open(&self, node: &str) -> Bus {
        Bus::open(&self.params, node, Sizing::default()).expect("open the test bus")
    }

    /// `--instance I --prefix P` for efcctl.
    pub fn args(&self) -> Vec<String> {
        args_of(&self.params)
    }
}

pub fn args_of(p: &BusParams) -> Vec<String> {
    vec![
        "--instance".into(),
        p.instance.clone(),
        "--prefix".into(),
        p.prefix.clone(),
    ]
}

impl Drop for TestBus {
    fn drop(&mut self) {
        self.params.remove_files();
        // The launcher's log directory (`efcctl up`): kept when the test
        // failed, for its logs.
        if !std::thread::panicking() {
            let _ = std::fs::remove_dir_all(efc_daemon::instance::state_dir(&self.params));
        }
    }
}

/// A child process killed and reaped when dropped.
pub struct Proc(pub Child);

impl Proc {
    pub fn efcctl(args: &[String]) -> Proc {
        Proc(
            Command::new(env!("CARGO_BIN_EXE_efcctl"))
                .args(args)
                .spawn()
                .expect("start efcctl"),
        )
    }
    pub fn pid(&self) -> u32 {
        self.0.id()
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

pub fn s(v: &[&str]) -> Vec<String> {
    v.iter().map(|x| x.to_string()).collect()
}

/// Waits (≤ 60 s) until every daemon of `names` sends heartbeats.
pub fn wait_alive(mon: &mut efc_bus::Monitor, names: &[&str]) {
    for n in names {
        mon.watch(n, std::time::Duration::from_secs(2));
    }
    let t0 = std::time::Instant::now();
    loop {
        let r = mon.poll().unwrap();
        if names.iter().all(|n| {
            r.iter()
                .any(|d| d.name == *n && d.liveness == efc_bus::Liveness::Alive)
        }) {
            return;
        }
        assert!(
            t0.elapsed() < std::time::Duration::from_secs(60),
            "daemons not alive: {r:?}"
        );
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
}

/// The per-iteration SMF NI and camera dark-hole NI columns of a run's
/// `iterations.csv`.
pub fn ni_columns(out: &std::path::Path) -> (Vec<f64>, Vec<f64>) {
    let csv = std::fs::read_to_string(out.join("iterations.csv")).unwrap();
    let mut lines = csv.lines();
    assert_eq!(
        lines.next(),
        Some("iteration,smf_ni,camera_ni,dm_rms_nm,dm_pv_nm,t_s,dm_states")
    );
    lines
        .map(|l| {
            let f: Vec<f64> = l.split(',').map(|v| v.parse().unwrap()).collect();
            (f[1], f[2])
        })
        .unzip()
}

/// The pid of daemon `name` of the instance with iceoryx2 prefix `prefix`
/// (its command line names the prefix).
pub fn pid_of(name: &str, prefix: &str) -> Option<u32> {
    for e in std::fs::read_dir("/proc").ok()?.flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<u32>() else {
            continue;
        };
        let Ok(cmd) = std::fs::read(format!("/proc/{pid}/cmdline")) else {
            continue;
        };
        let args: Vec<&[u8]> = cmd.split(|&b| b == 0).collect();
        if args.first().is_some_and(|a| a.ends_with(name.as_bytes()))
            && args.contains(&prefix.as_bytes())
        {
            return Some(pid);
        }
    }
    None
}

/// `efcctl <cmd> <args> <extra>` run to its end (stdin closed): its output.
pub fn efcctl_output(cmd: &str, args: &[String], extra: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_efcctl"))
        .arg(cmd)
        .args(args)
        .args(extra)
        .stdin(std::process::Stdio::null())
        .output()
        .expect("run efcctl")
}

/// HCST-T (`config/hcst-t.toml`) at N = 64 with `edit` applied, written
/// to a temp file named after `tb`'s prefix.
pub fn n64_config(tb: &TestBus, edit: impl FnOnce(&mut toml::Table)) -> std::path::PathBuf {
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/config/hcst-t.toml"))
        .unwrap();
    let mut t: toml::Table = toml::from_str(&text).unwrap();
    t["optics"]["pupil_samples"] = toml::Value::Integer(64);
    edit(&mut t);
    let path = std::env::temp_dir().join(format!("{}.toml", tb.params.prefix));
    std::fs::write(&path, toml::to_string(&t).unwrap()).unwrap();
    path
}

/// A short real run: `efcctl demo` of `tb`'s instance on HCST-T at N = 64
/// for `iterations`, into a temp directory named after the prefix and
/// `name`; the directory and what undoes the instance (and removes it).
/// Panics with the demo's stderr if it wrote no `iterations.csv`.
pub fn short_demo(tb: &TestBus, name: &str, iterations: u32) -> (std::path::PathBuf, Cleanup) {
    short_demo_with(tb, name, iterations, &[])
}

/// [`short_demo`] with the further flags `extra` (e.g. `--mode pixel`).
pub fn short_demo_with(
    tb: &TestBus,
    name: &str,
    iterations: u32,
    extra: &[&str],
) -> (std::path::PathBuf, Cleanup) {
    demo_of(tb, n64_config(tb, |_| {}), name, iterations, extra)
}

/// [`short_demo_with`] of the configuration file `cfg` (removed with the
/// run).
pub fn demo_of(
    tb: &TestBus,
    cfg: std::path::PathBuf,
    name: &str,
    iterations: u32,
    extra: &[&str],
) -> (std::path::PathBuf, Cleanup) {
    let out = std::env::temp_dir().join(format!("{}-{name}", tb.params.prefix));
    let mut args = vec!["--config".to_string(), cfg.display().to_string()];
    args.extend(tb.args());
    let clean = Cleanup {
        args: args.clone(),
        files: vec![out.clone(), cfg.clone()],
        stopped: vec![],
    };
    let run = Command::new(env!("CARGO_BIN_EXE_efcctl"))
        .arg("demo")
        .args(&args)
        .args(extra)
        .args(["--iterations", &iterations.to_string(), "--out"])
        .arg(&out)
        .output()
        .expect("run efcctl demo");
    assert!(
        out.join("iterations.csv").exists(),
        "demo wrote no run: {}",
        String::from_utf8_lossy(&run.stderr)
    );
    (out, clean)
}

/// Why Python tests cannot run here (None: they can): `python -c "import
/// <imports>"` fails; panics instead when `EFC_REQUIRE_PYTHON=1`.
pub fn python_missing(mut python: Command, imports: &str) -> Option<String> {
    let code = format!("import {imports}");
    let why = match python.args(["-c", &code]).output() {
        Ok(o) if o.status.success() => return None,
        Ok(o) => format!(
            "`{code}` failed: {}",
            String::from_utf8_lossy(&o.stderr)
                .lines()
                .last()
                .unwrap_or("")
        ),
        Err(e) => format!("cannot run python3: {e}"),
    };
    if std::env::var("EFC_REQUIRE_PYTHON").as_deref() == Ok("1") {
        panic!("EFC_REQUIRE_PYTHON=1 but {why}");
    }
    eprintln!("skipped: {why}");
    Some(why)
}

/// Sends `sig` to process `pid` (an error, such as a process gone, is ignored).
pub fn signal(pid: u32, sig: rustix::process::Signal) {
    if let Some(p) = rustix::process::Pid::from_raw(pid as i32) {
        let _ = rustix::process::kill_process(p, sig);
    }
}

/// What a test leaves behind, undone however it ends: the `stopped`
/// processes continued (SIGCONT), then `efcctl down <args>` (when `args`
/// is not empty), then `files` (files or directories) removed.
pub struct Cleanup {
    pub args: Vec<String>,
    pub files: Vec<std::path::PathBuf>,
    pub stopped: Vec<u32>,
}

impl Drop for Cleanup {
    fn drop(&mut self) {
        for &pid in &self.stopped {
            signal(pid, rustix::process::Signal::CONT);
        }
        if !self.args.is_empty() {
            let _ = Command::new(env!("CARGO_BIN_EXE_efcctl"))
                .arg("down")
                .args(&self.args)
                .stdout(std::process::Stdio::null())
                .stderr(std::process::Stdio::null())
                .status();
        }
        for p in &self.files {
            let _ = std::fs::remove_dir_all(p);
            let _ = std::fs::remove_file(p);
        }
    }
}

/// The end of every `.log` file in `dir` (the launcher's daemon logs),
/// `keep` lines each (`efc-supervisor.log`: 25), for a failure message.
pub fn log_tails(dir: &std::path::Path, keep: usize) -> String {
    let mut names: Vec<std::path::PathBuf> = std::fs::read_dir(dir)
        .map(|d| d.flatten().map(|e| e.path()).collect())
        .unwrap_or_default();
    names.sort();
    names
        .iter()
        .filter(|p| p.extension().is_some_and(|e| e == "log"))
        .map(|p| {
            let text = std::fs::read_to_string(p).unwrap_or_default();
            let lines: Vec<&str> = text.lines().collect();
            let keep = if p.ends_with("efc-supervisor.log") {
                25
            } else {
                keep
            };
            format!(
                "--- {}:\n{}",
                p.display(),
                lines[lines.len().saturating_sub(keep)..].join("\n")
            )
        })
        .collect::<Vec<_>>()
        .join("\n")
}

/// The `iterations.csv` of run directory `out`: its header and its rows
/// as numbers.
pub fn iterations_csv(out: &std::path::Path) -> (Vec<String>, Vec<Vec<f64>>) {
    let text = std::fs::read_to_string(out.join("iterations.csv")).unwrap();
    let mut lines = text.lines();
    let header = lines.next().unwrap().split(',').map(String::from).collect();
    let rows = lines
        .map(|l| l.split(',').map(|v| v.parse().unwrap()).collect())
        .collect();
    (header, rows)
}

/// `efcctl up` of the N = 64 bench with `edit` fails, its stderr holding
/// every one of `needles`.
pub fn refused_at_up(tag: &str, edit: impl FnOnce(&mut toml::Table), needles: &[&str]) {
    let tb = TestBus::new(tag);
    let cfg = n64_config(&tb, edit);
    let mut args = vec!["--config".to_string(), cfg.display().to_string()];
    args.extend(tb.args());
    let _clean = Cleanup {
        args: args.clone(),
        files: vec![cfg.clone()],
        stopped: vec![],
    };
    let up = efcctl_output("up", &args, &[]);
    let err = String::from_utf8_lossy(&up.stderr);
    assert!(!up.status.success(), "must be refused: {err}");
    assert!(
        needles.iter().all(|n| err.contains(n)),
        "{needles:?} not all in: {err}"
    );
}

/// The in-process simulation whose truth is efc-plant's for `cfg` (its
/// `[plant]`, seed 1) at `[bands.mono]`: `truth_values` gives the plant's
/// fibxel field at a DM command.
pub fn plant_truth(cfg: &efc_config::Config) -> efc_wfsc::sim::Simulation {
    plant_truth_in(cfg, efc_config::BandKind::Mono)
}

/// [`plant_truth`] at the band `kind` (each wavelength a channel of
/// `truth_values`).
pub fn plant_truth_in(
    cfg: &efc_config::Config,
    kind: efc_config::BandKind,
) -> efc_wfsc::sim::Simulation {
    use efc_wfsc::sim::{EstimatorKind, Mode, Readout, SimSettings, Simulation};
    let band = cfg.band(kind).unwrap();
    let settings = SimSettings {
        mode: Mode::Fiber,
        estimator: EstimatorKind::Pairwise,
        iterations: 0,
        control: cfg.control.clone(),
        plant: cfg.plant.clone(),
        seed: 1,
        readout: Readout::PerChannel,
    };
    Simulation::new(&cfg.optics, &band, &band, settings).unwrap()
}

/// `efcctl up` of `tb`'s instance on configuration `cfg` (asserted to
/// succeed): the instance's arguments (`--config`, `--instance`,
/// `--prefix`) and what takes it down and removes `files` and `cfg`
/// however the test ends.
pub fn up_instance(
    tb: &TestBus,
    cfg: &std::path::Path,
    files: Vec<std::path::PathBuf>,
) -> (Vec<String>, Cleanup) {
    let mut args = vec!["--config".to_string(), cfg.display().to_string()];
    args.extend(tb.args());
    let clean = Cleanup {
        args: args.clone(),
        files: files.into_iter().chain([cfg.to_path_buf()]).collect(),
        stopped: vec![],
    };
    let up = efcctl_output("up", &args, &[]);
    assert!(
        up.status.success(),
        "{}",
        String::from_utf8_lossy(&up.stderr)
    );
    (args, clean)
}

/// `[bands] light = "broad"` and `[photodiode] backend = backend` in `t`.
pub fn set_broad(t: &mut toml::Table, backend: &str) {
    t["bands"]
        .as_table_mut()
        .unwrap()
        .insert("light".into(), "broad".into());
    t.entry("photodiode")
        .or_insert_with(|| toml::Value::Table(Default::default()))
        .as_table_mut()
        .unwrap()
        .insert("backend".into(), backend.into());
}
