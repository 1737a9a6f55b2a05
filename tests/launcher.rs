//! `efcctl up / status / down` and the launcher: the device daemons start
//! as separate supervised processes, a second `up` is refused, a killed
//! daemon is restarted, and `down` leaves no process, pid file or iceoryx2
//! file of the instance behind.

use crate::common::*;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

const DEVICES: [&str; 4] = ["efc-plant", "efc-dm", "efc-photodiode", "efc-camera"];

/// The HCST-T config at N = 64, in a temp file.
fn config(tb: &TestBus) -> PathBuf {
    let base = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/config/hcst-t.toml"))
        .unwrap()
        .replace("pupil_samples = 128", "pupil_samples = 64");
    let path = std::env::temp_dir().join(format!("{}.toml", tb.params.prefix));
    std::fs::write(&path, base).unwrap();
    path
}

fn efcctl(cmd: &str, bus: &[String], extra: &[&str]) -> Output {
    let out = Command::new(env!("CARGO_BIN_EXE_efcctl"))
        .arg(cmd)
        .args(bus)
        .args(extra)
        .output()
        .expect("run efcctl");
    eprintln!(
        "--- efcctl {cmd} {extra:?}: {}\n{}{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// Stops the instance whatever happens to the test (`efcctl down`), and
/// removes the temp config; the state directory (the logs) only on success.
struct Guard {
    bus: Vec<String>,
    cfg: PathBuf,
    state: PathBuf,
    passed: bool,
}

impl Guard {
    /// The bus and `--config` arguments of an instance on `tb`'s bus with
    /// the N = 64 configuration, and the guard that stops it and removes
    /// its files.
    fn of(tb: &TestBus) -> (Vec<String>, Guard) {
        let cfg = config(tb);
        let mut bus = tb.args();
        bus.extend(s(&["--config", cfg.to_str().unwrap()]));
        let state = PathBuf::from(format!(
            "/tmp/efc-{}-{}",
            tb.params.instance, tb.params.prefix
        ));
        let guard = Guard {
            bus: bus.clone(),
            cfg,
            state,
            passed: false,
        };
        (bus, guard)
    }
}

impl Drop for Guard {
    fn drop(&mut self) {
        let _ = Command::new(env!("CARGO_BIN_EXE_efcctl"))
            .arg("down")
            .args(&self.bus)
            .output();
        let _ = std::fs::remove_file(&self.cfg);
        if self.passed {
            let _ = std::fs::remove_dir_all(&self.state);
        } else {
            eprintln!("logs kept in {}", self.state.display());
        }
    }
}

/// A process exists (a zombie counts as gone).
fn alive(pid: u32) -> bool {
    stat(pid).is_some_and(|(state, _)| state != 'Z' && state != 'X')
}

/// State and parent pid of a process.
fn stat(pid: u32) -> Option<(char, u32)> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let mut f = s.rsplit_once(')')?.1.split_whitespace();
    let state = f.next()?.chars().next()?;
    Some((state, f.next()?.parse().ok()?))
}

#[derive(Debug, Clone, PartialEq)]
struct Row {
    state: String,
    pid: Option<u32>,
    restarts: u32,
}

/// The daemon rows of `efcctl status`.
fn rows(stdout: &str) -> BTreeMap<String, Row> {
    stdout
        .lines()
        .filter_map(|l| {
            let f: Vec<&str> = l.split_whitespace().collect();
            if f.len() < 5 || !f[0].starts_with("efc-") {
                return None;
            }
            Some((
                f[0].to_string(),
                Row {
                    state: f[1].to_string(),
                    pid: f[3].parse().ok(),
                    restarts: f[4].parse().ok()?,
                },
            ))
        })
        .collect()
}

fn status(bus: &[String]) -> (String, BTreeMap<String, Row>) {
    let out = efcctl("status", bus, &["--listen-ms", "400"]);
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    let r = rows(&text);
    (text, r)
}

/// Files whose names start with `prefix` in /dev/shm and under /tmp/iceoryx2.
fn files_of(prefix: &str) -> Vec<PathBuf> {
    fn walk(dir: &Path, prefix: &str, out: &mut Vec<PathBuf>) {
        let Ok(rd) = std::fs::read_dir(dir) else {
            return;
        };
        for e in rd.flatten() {
            if e.file_type().is_ok_and(|t| t.is_dir()) {
                walk(&e.path(), prefix, out);
            }
            if e.file_name().to_string_lossy().starts_with(prefix) {
                out.push(e.path());
            }
        }
    }
    let mut out = Vec::new();
    walk(Path::new("/dev/shm"), prefix, &mut out);
    walk(Path::new("/tmp/iceoryx2"), prefix, &mut out);
    out
}

#[test]
fn up_restarts_a_killed_daemon_and_down_leaves_nothing() {
    let tb = TestBus::new("launch");
    let (bus, mut guard) = Guard::of(&tb);
    let state = guard.state.clone();
    let only = DEVICES.join(",");

    // Up: every device daemon alive.
    let t0 = Instant::now();
    let out = efcctl("up", &bus, &["--only", &only, "--timeout-s", "120"]);
    assert_eq!(out.status.code(), Some(0), "efcctl up failed");
    let text = String::from_utf8_lossy(&out.stdout);
    for d in DEVICES {
        assert!(
            text.contains(&format!("{d:<16} alive")),
            "{d} not reported alive"
        );
    }
    eprintln!("up took {:?}", t0.elapsed());
    let launcher: u32 = std::fs::read_to_string(state.join("launcher.pid"))
        .expect("the pid file")
        .trim()
        .parse()
        .unwrap();
    assert!(alive(launcher));

    // Separate processes, children of the launcher.
    let (_, r) = status(&bus);
    let mut pids = BTreeMap::new();
    for d in DEVICES {
        let row = r.get(d).unwrap_or_else(|| panic!("{d} not in the status"));
        assert_eq!(row.state, "alive", "{d}: {row:?}");
        let pid = row.pid.unwrap();
        assert!(alive(pid), "{d}: pid {pid} not in /proc");
        assert_eq!(
            stat(pid).unwrap().1,
            launcher,
            "{d} is not the launcher's child"
        );
        pids.insert(d, pid);
    }
    let mut distinct: Vec<u32> = pids.values().copied().collect();
    distinct.push(launcher);
    distinct.sort();
    distinct.dedup();
    assert_eq!(
        distinct.len(),
        DEVICES.len() + 1,
        "pids {pids:?}, launcher {launcher}"
    );

    // A second up is refused.
    let again = efcctl("up", &bus, &["--only", &only, "--timeout-s", "5"]);
    assert_eq!(again.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&again.stderr).contains("already running"));
    assert_eq!(
        std::fs::read_to_string(state.join("launcher.pid"))
            .unwrap()
            .trim(),
        launcher.to_string()
    );

    // kill -9 the camera: the launcher starts a new one.
    let old = pids["efc-camera"];
    assert!(
        Command::new("kill")
            .args(["-KILL", &old.to_string()])
            .status()
            .unwrap()
            .success()
    );
    let t_kill = Instant::now();
    let new = loop {
        let (text, r) = status(&bus);
        if let Some(row) = r.get("efc-camera")
            && row.state == "alive"
            && row.pid.is_some_and(|p| p != old)
        {
            assert!(row.restarts >= 1, "{text}");
            break row.pid.unwrap();
        }
        assert!(
            t_kill.elapsed() < Duration::from_secs(10),
            "no new efc-camera alive 10 s after kill -9: {text}"
        );
        std::thread::sleep(Duration::from_millis(100));
    };
    eprintln!("efc-camera back as pid {new} after {:?}", t_kill.elapsed());
    assert!(!alive(old) && alive(new));
    assert_eq!(stat(new).unwrap().1, launcher);
    pids.insert("efc-camera", new);

    // Status: all alive, the others untouched.
    let (text, r) = status(&bus);
    assert!(
        text.contains(&format!("launcher: running (pid {launcher})")),
        "{text}"
    );
    for d in DEVICES {
        assert_eq!(r[d].state, "alive", "{text}");
        assert_eq!(r[d].pid, Some(pids[d]), "{text}");
    }

    // Down: nothing left.
    let out = efcctl("down", &bus, &[]);
    assert_eq!(out.status.code(), Some(0));
    for (d, pid) in pids
        .iter()
        .map(|(d, p)| (*d, *p))
        .chain([("launcher", launcher), ("killed camera", old)])
    {
        assert!(!alive(pid), "{d} (pid {pid}) still running after down");
    }
    assert!(!state.join("launcher.pid").exists(), "the pid file is left");
    let left = files_of(&tb.params.prefix);
    assert!(left.is_empty(), "iceoryx2 files left: {left:?}");
    let (text, r) = status(&bus);
    assert!(r.is_empty(), "{text}");
    assert!(text.contains("launcher: not running"), "{text}");
    assert!(
        text.contains("0 in /dev/shm, 0 under /tmp/iceoryx2"),
        "{text}"
    );
    assert!(files_of(&tb.params.prefix).is_empty(), "status left files");

    // Down again: not running.
    let out = efcctl("down", &bus, &[]);
    assert_eq!(out.status.code(), Some(0));
    assert!(String::from_utf8_lossy(&out.stdout).contains("not running"));
    guard.passed = true;
}

#[test]
fn up_refuses_an_unknown_daemon_and_a_missing_config() {
    let tb = TestBus::new("launch-bad");
    let cfg = config(&tb);
    let mut bus = tb.args();
    bus.extend(s(&["--config", cfg.to_str().unwrap()]));
    let out = efcctl("up", &bus, &["--only", "efc-plant,efc-nope"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("efc-nope"));
    let _ = std::fs::remove_file(&cfg);
    let mut missing = tb.args();
    missing.extend(s(&["--config", "/nonexistent/efc.toml"]));
    let out = efcctl("up", &missing, &[]);
    assert_eq!(out.status.code(), Some(2));
    assert!(files_of(&tb.params.prefix).is_empty());
    assert!(
        !Path::new(&format!(
            "/tmp/efc-{}-{}",
            tb.params.instance, tb.params.prefix
        ))
        .exists()
    );
}

/// The launcher restarts a daemon that dies at most 3 times a minute, then
/// gives up on it (README: "3 times per minute at most"); `down` stops the
/// others in the reverse start order (the supervisor first, the DM writer
/// after the loop's daemons, the plant last), each one gone before the
/// next is signalled (seen as the order in which their processes vanish).
#[test]
fn the_launcher_gives_up_after_three_restarts_and_down_stops_in_reverse_order() {
    const ALL: [&str; 7] = [
        "efc-plant",
        "efc-dm",
        "efc-photodiode",
        "efc-camera",
        "efc-estimator",
        "efc-controller",
        "efc-supervisor",
    ];
    let tb = TestBus::new("limit");
    let (bus, mut guard) = Guard::of(&tb);
    let out = efcctl("up", &bus, &["--timeout-s", "120"]);
    assert_eq!(out.status.code(), Some(0), "efcctl up failed");
    let (text, r) = status(&bus);
    let mut pids = BTreeMap::new();
    for d in ALL {
        let pid = r
            .get(d)
            .and_then(|row| row.pid)
            .unwrap_or_else(|| panic!("{d} has no pid: {text}"));
        pids.insert(d, pid);
    }

    // Four kills of the camera within a minute: three restarts, then none.
    let mut camera = pids["efc-camera"];
    let t_first = Instant::now();
    for k in 1..=4u32 {
        assert!(
            Command::new("kill")
                .args(["-KILL", &camera.to_string()])
                .status()
                .unwrap()
                .success()
        );
        let t_kill = Instant::now();
        if k <= 3 {
            camera = loop {
                let (text, r) = status(&bus);
                if let Some(row) = r.get("efc-camera")
                    && row.state == "alive"
                    && row.pid.is_some_and(|p| p != camera)
                {
                    assert_eq!(row.restarts, k, "{text}");
                    break row.pid.unwrap();
                }
                assert!(
                    t_kill.elapsed() < Duration::from_secs(30),
                    "restart {k}: no new efc-camera 30 s after kill -9: {text}"
                );
                std::thread::sleep(Duration::from_millis(100));
            };
        } else {
            // The launcher records that it gave up.
            loop {
                let (text, r) = status(&bus);
                if text.contains("gave-up") {
                    let row = &r["efc-camera"];
                    assert_eq!(row.restarts, 3, "{text}");
                    assert!(
                        !text
                            .lines()
                            .any(|l| l.starts_with("efc-camera") && l.contains(" alive ")),
                        "{text}"
                    );
                    break;
                }
                assert!(
                    t_kill.elapsed() < Duration::from_secs(30),
                    "the launcher did not give up on efc-camera: {text}"
                );
                std::thread::sleep(Duration::from_millis(100));
            }
        }
    }
    assert!(
        t_first.elapsed() < Duration::from_secs(60),
        "the four kills took {:?}: outside the restart window",
        t_first.elapsed()
    );
    assert!(!alive(camera), "efc-camera still running after the give-up");

    // `down`: the order in which the other six vanish.
    pids.remove("efc-camera");
    let mut down = Command::new(env!("CARGO_BIN_EXE_efcctl"))
        .arg("down")
        .args(&bus)
        .stdout(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let mut gone: Vec<&str> = Vec::new();
    let end = Instant::now() + Duration::from_secs(120);
    while gone.len() < pids.len() {
        for (d, pid) in &pids {
            if !gone.contains(d) && !alive(*pid) {
                gone.push(d);
            }
        }
        assert!(
            Instant::now() < end,
            "down: still running after 120 s: {gone:?}"
        );
        std::thread::sleep(Duration::from_millis(1));
    }
    assert!(down.wait().unwrap().success(), "efcctl down");
    let want: Vec<&str> = ALL
        .iter()
        .rev()
        .copied()
        .filter(|d| *d != "efc-camera")
        .collect();
    assert_eq!(gone, want, "stop order");
    guard.passed = true;
}

/// `efcctl down` whose stdout is closed before it writes (a pipe whose
/// reader is gone: `efcctl down | head -0`, or `efcctl bench loop | head`,
/// whose `down` inherits the closed stdout) still stops the instance: its
/// report's write fails, not the stop. Before, its first `println!` ended
/// it (exit 141) with the launcher and every daemon left running.
#[test]
fn down_with_a_closed_stdout_still_stops_everything() {
    let tb = TestBus::new("downpipe");
    let (bus, mut guard) = Guard::of(&tb);
    let out = efcctl(
        "up",
        &bus,
        &["--only", "efc-plant,efc-dm", "--timeout-s", "120"],
    );
    assert_eq!(out.status.code(), Some(0), "efcctl up failed");
    let pids: Vec<u32> = ["efc-plant", "efc-dm"]
        .iter()
        .map(|d| pid_of(d, &tb.params.prefix).expect("daemon running"))
        .collect();
    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader);
    let down = Command::new(env!("CARGO_BIN_EXE_efcctl"))
        .arg("down")
        .args(&bus)
        .stdout(writer)
        .output()
        .unwrap();
    assert_eq!(
        down.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&down.stderr)
    );
    let t0 = Instant::now();
    while pids.iter().any(|&p| alive(p)) {
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "daemons left running"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(
        files_of(&tb.params.prefix).is_empty(),
        "iceoryx2 files left"
    );
    guard.passed = true;
}
