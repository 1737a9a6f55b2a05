//! Bad input gets a clear error and loses nothing (the bad-input part of the
//! fault-injection matrix, RELIABILITY.md):
//!
//! * a malformed configuration — derived from `config/hcst-t.toml` by
//!   editing its parsed TOML — makes every daemon and the `efcctl`
//!   subcommands that read one exit with code 2, naming the file, the full
//!   dotted key and the reason on stderr, without a panic and before the
//!   process opens the bus (no iceoryx2 file of its prefix appears);
//! * a malformed recording makes `efcctl replay` exit with code 2 and name
//!   the byte offset of the bad point, replaying every record before it.

use crate::common;
use crate::common::s;
use efc_bus::recording::{RecordingHeader, RecordingReader, RecordingWriter};
use efc_bus::topics::all_topics;
use efc_bus::{BusParams, SCHEMA_VERSION, Sizing, tap, testdata};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};
use toml::{Table, Value};

/// Longest a process may take to reject its input (it is killed after).
const EXIT_TIMEOUT: Duration = Duration::from_secs(20);

static UNIQUE: AtomicUsize = AtomicUsize::new(0);

/// A bus of this invocation alone (instance and iceoryx2 prefix).
fn unique_bus(tag: &str) -> BusParams {
    let n = UNIQUE.fetch_add(1, Ordering::SeqCst);
    let pid = std::process::id();
    BusParams {
        instance: format!("bad{pid}-{n}-{tag}"),
        prefix: format!("efcbad{pid}x{n}_"),
        root: None,
    }
}

/// A scratch directory of one test (`tag`) of this process, removed when dropped.
struct Scratch(PathBuf);

impl Scratch {
    fn new(tag: &str) -> Scratch {
        let d = std::env::temp_dir().join(format!("efc-bad-input-{}-{tag}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        Scratch(d)
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// What a process did with its input.
struct Outcome {
    /// Exit code (`None`: killed after [`EXIT_TIMEOUT`] or by a signal).
    code: Option<i32>,
    stderr: String,
    timed_out: bool,
}

/// Runs `bin args`, killing it if it has not exited after [`EXIT_TIMEOUT`].
fn run(bin: &str, args: &[String]) -> Outcome {
    let mut child = Command::new(bin)
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .env("RUST_BACKTRACE", "0")
        .spawn()
        .unwrap_or_else(|e| panic!("start {bin}: {e}"));
    // Read stderr on a thread so a chatty child never blocks on a full pipe.
    let mut pipe = child.stderr.take().unwrap();
    let reader = std::thread::spawn(move || {
        let mut s = String::new();
        let _ = std::io::Read::read_to_string(&mut pipe, &mut s);
        s
    });
    let t0 = Instant::now();
    let (code, timed_out) = loop {
        if let Some(st) = child.try_wait().unwrap() {
            break (st.code(), false);
        }
        if t0.elapsed() > EXIT_TIMEOUT {
            let _ = child.kill();
            let _ = child.wait();
            break (None, true);
        }
        std::thread::sleep(Duration::from_millis(5));
    };
    Outcome {
        code,
        stderr: reader.join().unwrap(),
        timed_out,
    }
}

// ----------------------------------------------------------------- configs

/// One edit of the parsed shipped configuration.
enum Edit {
    /// Set the value at a dotted path (`a.b[0].c`; tables are created).
    Set(String, Value),
    /// Remove the key at a dotted path.
    Remove(String),
}

/// The file a case gives the program.
enum Input {
    /// The shipped configuration with these edits.
    Edits(Vec<Edit>),
    /// This text.
    Text(String),
    /// These bytes.
    Bytes(Vec<u8>),
    /// A directory where the file should be.
    Directory,
    /// No file at all.
    Missing,
}

/// A malformed configuration and what its error must say.
struct Case {
    name: String,
    input: Input,
    /// The dotted key stderr must name as `FILE: KEY: `; `None` when the
    /// file cannot be read (then stderr must say `FILE: cannot read: `).
    key: Option<String>,
    /// A part of the reason.
    reason: String,
}

fn case(name: &str, edits: Vec<Edit>, key: &str, reason: &str) -> Case {
    Case {
        name: name.into(),
        input: Input::Edits(edits),
        key: Some(key.into()),
        reason: reason.into(),
    }
}

fn set(path: &str, v: impl Into<Value>) -> Edit {
    Edit::Set(path.into(), v.into())
}

fn remove(path: &str) -> Edit {
    Edit::Remove(path.into())
}

/// `a.b[2].c` → [("a", None), ("b", Some(2)), ("c", None)].
fn segments(path: &str) -> Vec<(&str, Option<usize>)> {
    path.split('.')
        .map(|seg| match seg.split_once('[') {
            Some((name, idx)) => (name, Some(idx.trim_end_matches(']').parse().unwrap())),
            None => (seg, None),
        })
        .collect()
}

/// The value at a path segment (created as a table if absent).
fn step<'a>(v: &'a mut Value, (name, idx): (&str, Option<usize>)) -> &'a mut Value {
    let t = v
        .as_table_mut()
        .unwrap_or_else(|| panic!("`{name}`: parent is not a table"));
    let entry = t
        .entry(name.to_string())
        .or_insert_with(|| Value::Table(Table::new()));
    match idx {
        Some(i) => &mut entry.as_array_mut().unwrap()[i],
        None => entry,
    }
}

fn apply(doc: &mut Value, edit: &Edit) {
    let (path, new) = match edit {
        Edit::Set(p, v) => (p.as_str(), Some(v)),
        Edit::Remove(p) => (p.as_str(), None),
    };
    let segs = segments(path);
    let (last, parents) = segs.split_last().unwrap();
    let mut v = doc;
    for &seg in parents {
        v = step(v, seg);
    }
    match (new, last.1) {
        (Some(new), None) => {
            v.as_table_mut()
                .unwrap()
                .insert(last.0.to_string(), new.clone());
        }
        (Some(new), Some(i)) => step(v, (last.0, None)).as_array_mut().unwrap()[i] = new.clone(),
        (None, None) => {
            v.as_table_mut()
                .unwrap()
                .remove(last.0)
                .unwrap_or_else(|| panic!("no `{path}` to remove"));
        }
        (None, Some(i)) => {
            step(v, (last.0, None)).as_array_mut().unwrap().remove(i);
        }
    }
}

/// The shipped configuration, parsed.
fn shipped() -> Value {
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/config/hcst-t.toml"))
        .unwrap();
    Value::Table(toml::from_str(&text).unwrap())
}

/// The shipped configuration on a bus of its own, as TOML text.
fn base_text(bus: &BusParams) -> String {
    let mut doc = shipped();
    apply(&mut doc, &set("bus.instance", bus.instance.as_str()));
    apply(&mut doc, &set("bus.prefix", bus.prefix.as_str()));
    toml::to_string(&doc).unwrap()
}

/// Every malformed configuration. `base` is the text the `Text` cases start
/// from (the shipped configuration as [`base_text`] writes it).
fn cases(base: &str) -> Vec<Case> {
    let (nan, inf) = (f64::NAN, f64::INFINITY);
    let floats = |v: &[f64]| Value::Array(v.iter().map(|&x| x.into()).collect());
    let empty = || Value::Array(Vec::new());
    // One value at one key; the error must name that key.
    #[rustfmt::skip]
    let one: Vec<(&str, &str, Value, &str)> = vec![
        // (what, key, value, part of the reason)
        ("wrong type", "optics.dm.n_act", "twelve".into(), "invalid type"),
        ("wrong type", "optics.pupil_samples", 128.5.into(), "invalid type"),
        ("wrong type", "photodiode.rate_hz", "fast".into(), "invalid type"),
        ("wrong type", "control.frozen_actuators", 3.into(), "invalid type"),
        ("wrong type", "optics", 5.into(), "invalid type"),
        ("wrong type", "bus.instance", 7.into(), "invalid type"),
        ("wrong type", "dm.safe_state", "sideways".into(), "unknown variant"),
        ("NaN", "optics.dm.coupling", nan.into(), "must be a finite number, got NaN"),
        ("NaN", "photodiode.rate_hz", nan.into(), "got NaN"),
        ("NaN", "plant.photodiode.read_noise_e", nan.into(), "got NaN"),
        ("NaN", "dm.max_step_nm", nan.into(), "got NaN"),
        ("NaN", "control.log10reg[0]", nan.into(), "got NaN"),
        ("NaN", "optics.fibers[0].position_lam0_d[1]", nan.into(), "got NaN"),
        ("NaN", "optics.aberrations.surfaces[4].knee_cycles_per_d", nan.into(), "got NaN"),
        ("+inf", "optics.lambda0_nm", inf.into(), "must be a finite number, got inf"),
        ("+inf", "camera.exposure_s", inf.into(), "got inf"),
        ("+inf", "plant.camera.full_well_e", inf.into(), "got inf"),
        ("+inf", "plant.photodiode.read_noise_e", inf.into(), "got inf"),
        ("+inf", "dm.stroke_max_nm", inf.into(), "got inf"),
        ("-inf", "control.gain", (-inf).into(), "got -inf"),
        ("-inf", "bands.broad.center_nm", (-inf).into(), "got -inf"),
        ("negative size", "optics.pupil_samples", (-128).into(), "invalid value"),
        ("negative size", "optics.dm.n_act", (-12).into(), "invalid value"),
        ("negative size", "optics.camera.n_pixels", (-128).into(), "invalid value"),
        ("negative size", "photodiode.samples_per_reading", (-100).into(), "invalid value"),
        ("negative size", "photodiode.block", (-1).into(), "invalid value"),
        ("negative size", "bands.broad.samples", (-5).into(), "invalid value"),
        ("negative", "photodiode.rate_hz", (-1.0e4).into(), "must be in [1, 1e6] Hz"),
        ("negative", "optics.lambda0_nm", (-635.0).into(), "in [100, 20000] nm"),
        ("zero size", "optics.pupil_samples", 0.into(), "must be even and in 16..=2048"),
        ("zero size", "optics.dm.n_act", 0.into(), "must be in 1..=128"),
        ("zero size", "optics.dm.act_across_pupil", 0.0.into(), "must be in [1, 256]"),
        ("zero size", "optics.camera.n_pixels", 0.into(), "must be in 8..=4096"),
        ("zero size", "optics.coronagraph.vortex.window_samples", 0.into(), "16..=1024"),
        ("zero size", "photodiode.rate_hz", 0.0.into(), "must be in [1, 1e6] Hz"),
        ("zero size", "photodiode.samples_per_reading", 0.into(), "must be ≥ 1"),
        ("zero size", "photodiode.block", 0.into(), "must be in [1, 100000]"),
        ("zero size", "bands.broad.samples", 0.into(), "must be 1..=64"),
        ("zero size", "control.relinearize_every", 0.into(), "must be ≥ 1"),
        ("zero size", "camera.exposure_s", 0.0.into(), "must be in (0, 60] s"),
        ("zero size", "dm.trip_updates", 0.into(), "must be ≥ 1"),
        ("empty list", "optics.fibers", empty(), "at least one fiber"),
        ("empty list", "bands.mono.wavelengths_nm", empty(), "must not be empty"),
        ("empty list", "control.log10reg", empty(), "at least one value"),
        ("too big", "photodiode.samples_per_reading", 5_000_000_000_i64.into(), "32-bit count"),
        ("too big", "photodiode.block", 100_001.into(), "must be in [1, 100000]"),
        ("out of range", "optics.dm.coupling", 1.5.into(), "must be in (0, 1)"),
        ("out of range", "optics.pupil_samples", 127.into(), "must be even"),
        ("out of range", "bus.prefix", "no/slashes".into(), "characters of [A-Za-z0-9_.-]"),
        ("out of range", "plant.lyot_shift", floats(&[0.08, 0.0]), "inside the pupil grid"),
        // A DM bigger than the bench allows: more than the model's 128
        // across, a pupil wider than the DM, an actuator that is not there.
        ("DM too big", "optics.dm.n_act", 129.into(), "must be in 1..=128"),
        ("DM too big", "optics.dm.act_across_pupil", 13.0.into(), "do not fit on a 12×12 DM"),
        ("DM too big", "control.frozen_actuators", Value::Array(vec![144.into()]), "actuator 144 does not exist"),
        // Issue 14: DM limits beyond any DM, numbers a Duration cannot
        // hold, and a watch deadline shorter than the watched heartbeats.
        ("absurd DM limit", "dm.stroke_max_nm", 1e9.into(), "must be within ±100000 nm"),
        ("absurd DM limit", "dm.stroke_min_nm", (-1e9).into(), "must be within ±100000 nm"),
        ("absurd DM limit", "dm.max_step_nm", 1e9.into(), "must be within ±100000 nm"),
        ("too big", "dm.settle_ms", 1e300.into(), "must be in [0, 1000] ms"),
        ("too big", "dm.deadline_ms", 1e300.into(), "must be in (0, 60000] ms"),
        ("heartbeat too fast", "dm.heartbeat_ms", 0.5.into(), "must be at least 5 ms"),
        // Issue 17: the daemons' estimator.
        ("unknown estimator", "estimator.kind", "kalman".into(), "unknown variant `kalman`"),
        ("simulation-only estimator", "estimator.kind", "perfect".into(), "reads the truth's field"),
    ];
    let mut v: Vec<Case> = one
        .into_iter()
        .map(|(what, key, value, reason)| {
            case(
                &format!("{what}: {key} = {value}"),
                vec![set(key, value)],
                key,
                reason,
            )
        })
        .collect();
    #[rustfmt::skip]
    v.extend([
        // A missing required key or section.
        case("missing key", vec![remove("optics.dm.coupling")], "optics.dm.coupling", "missing field `coupling`"),
        case("missing key", vec![remove("optics.fibers[0].mode_fwhm_lam0_d")],
            "optics.fibers[0].mode_fwhm_lam0_d", "missing field `mode_fwhm_lam0_d`"),
        case("missing key", vec![remove("bench.name")], "bench.name", "missing field `name`"),
        case("missing section", vec![remove("control")], "control", "missing field `control`"),
        // More actuators across than the pupil sampling resolves (< 3
        // samples per pitch): the error names the sampling.
        case("DM too fine for the pupil sampling",
            vec![set("optics.dm.n_act", 64), set("optics.dm.act_across_pupil", 60.0)],
            "optics.pupil_samples", "fewer than 3 per actuator pitch"),
        case("stroke range upside down", vec![set("dm.stroke_min_nm", 100.0), set("dm.stroke_max_nm", -100.0)],
            "dm.stroke_max_nm", "above stroke_min_nm"),
        // Issue 14's case: the DM writer never saw a commander alive.
        case("the issue's tiny watch deadline", vec![set("dm.heartbeat_ms", 0.001), set("dm.deadline_ms", 0.002)],
            "dm.deadline_ms", "0.002 ms is shorter than 3 heartbeat periods of efc-supervisor"),
        case("the issue's flapping watch deadline", vec![set("dm.heartbeat_ms", 10.0), set("dm.deadline_ms", 20.0)],
            "dm.deadline_ms", "20 ms is shorter than 3 heartbeat periods of efc-supervisor (its heartbeat period is 50 ms"),
        case("DM heartbeat too slow for the supervisor's deadline",
            vec![set("dm.heartbeat_ms", 400.0), set("dm.deadline_ms", 2000.0)],
            "dm.heartbeat_ms", "efc-supervisor declares efc-dm lost after 1000 ms"),
        case("the camera watched without its exposures",
            vec![set("dm.watch", Value::Array(vec!["efc-camera".into()])), set("dm.deadline_ms", 310.0)],
            "dm.deadline_ms", "plus its exposures"),
        case("an unknown daemon watched", vec![set("dm.watch", Value::Array(vec!["efc-supervisr".into()]))],
            "dm.watch[0]", "`efc-supervisr` is no daemon of efc"),
        case("the DM writer watching itself", vec![set("dm.watch", Value::Array(vec!["efc-dm".into()]))],
            "dm.watch[0]", "efc-dm cannot watch itself"),
        // Measured aberration maps: the file is read relative to the
        // configuration's directory, and named with the reason.
        case("a phase map that is not there",
            vec![set("optics.aberrations.phase_map.file", "absent.fits"), set("optics.aberrations.phase_map.unit", "rad")],
            "optics.aberrations.phase_map.file", "absent.fits: cannot read: No such file"),
        case("a phase map that is no FITS file (the configuration itself)",
            vec![set("optics.aberrations.phase_map.file", "config.toml"), set("optics.aberrations.phase_map.unit", "rad")],
            "optics.aberrations.phase_map.file", "config.toml: invalid FITS at byte 0"),
        case("a phase map of an unknown unit",
            vec![set("optics.aberrations.phase_map.file", "absent.fits"), set("optics.aberrations.phase_map.unit", "furlong")],
            "optics.aberrations.phase_map.unit", "unknown variant `furlong`"),
        case("the truth's extra amplitude map not there",
            vec![set("plant.extra_aberrations.amplitude_map.file", "absent.fits")],
            "plant.extra_aberrations.amplitude_map.file", "absent.fits: cannot read: No such file"),
    ]);
    // An unknown key in every section, and at the top level.
    for section in [
        "",
        "bench",
        "optics",
        "optics.dm",
        "optics.coronagraph",
        "optics.coronagraph.vortex",
        "optics.coronagraph.lyot",
        "optics.fibers[0]",
        "optics.camera",
        "optics.aberrations",
        "optics.aberrations.surfaces[7]",
        "optics.aberrations.amplitude",
        "optics.aberrations.phase_map",
        "optics.aberrations.amplitude_map",
        "optics.metrics",
        "bands",
        "bands.mono",
        "bands.broad",
        "control",
        "control.probes",
        "estimator",
        "plant",
        "plant.photodiode",
        "plant.camera",
        "plant.extra_aberrations",
        "bus",
        "dm",
        "photodiode",
        "camera",
    ] {
        let key = if section.is_empty() {
            "typo".to_string()
        } else {
            format!("{section}.typo")
        };
        let name = match section {
            "" => "unknown key at the top level".to_string(),
            s => format!("unknown key in [{s}]"),
        };
        v.push(case(
            &name,
            vec![set(&key, 1)],
            &key,
            "unknown field `typo`",
        ));
    }
    // Text that is not a configuration.
    let line_of = |t: &str, needle: &str| t.lines().position(|l| l.contains(needle)).unwrap() + 1;
    let text = |name: &str, t: String, key: Option<&str>, reason: String| Case {
        name: name.into(),
        input: Input::Text(t),
        key: key.map(str::to_string),
        reason,
    };
    let t = base.replacen("coupling = 0.15\n", "coupling = 0.15\nbroken = = 1\n", 1);
    let line = line_of(&t, "broken = = 1");
    v.push(text(
        "TOML syntax error",
        t,
        Some("optics.dm.broken"),
        format!("extra `=`, expected nothing (line {line}, column 10)"),
    ));
    let t = base.replacen("[optics.dm]", "[optics.dm", 1);
    let line = line_of(&t, "[optics.dm");
    v.push(text(
        "unclosed table header",
        t,
        Some("optics.dm"),
        format!("unclosed table, expected `]` (line {line}, column 11)"),
    ));
    let t = base.replacen("coupling = 0.15\n", "coupling = 0.15\ncoupling = 0.2\n", 1);
    let line = line_of(&t, "coupling = 0.2");
    v.push(text(
        "duplicate key",
        t,
        Some("optics.dm.coupling"),
        format!("duplicate key (line {line}, column 1)"),
    ));
    v.push(text(
        "empty file",
        String::new(),
        Some("bench"),
        "missing field `bench`".into(),
    ));
    v.push(text(
        "only a comment",
        "# nothing\n".into(),
        Some("bench"),
        "missing field `bench`".into(),
    ));
    let unreadable = |name: &str, input: Input, reason: &str| Case {
        name: name.into(),
        input,
        key: None,
        reason: reason.into(),
    };
    v.push(unreadable(
        "not UTF-8",
        Input::Bytes(vec![0x5b, 0xff, 0xfe, 0x5d, 0x0a]),
        "did not contain valid UTF-8",
    ));
    v.push(unreadable(
        "a directory",
        Input::Directory,
        "Is a directory",
    ));
    v.push(unreadable(
        "nonexistent file",
        Input::Missing,
        "No such file or directory",
    ));
    v
}

/// The programs that read a configuration: every daemon, and the efcctl
/// subcommands that load one (name, binary, arguments), each with its
/// outputs in `out`. Left out: `efcctl up` and `demo`, which would leave a
/// detached launcher running if they ever accepted a bad file; they load
/// it through the same code as `status` and `down` (`BusOpts::resolve`).
fn programs(
    config: &Path,
    bus: &BusParams,
    out: &Path,
) -> Vec<(&'static str, &'static str, Vec<String>)> {
    let cfg = config.to_str().unwrap();
    let daemon = || {
        s(&[
            "--config",
            cfg,
            "--instance",
            &bus.instance,
            "--prefix",
            &bus.prefix,
        ])
    };
    let out = out.to_str().unwrap();
    let ctl = env!("CARGO_BIN_EXE_efcctl");
    // `efcctl SUBCOMMAND --config F --instance I --prefix P ...`.
    let on_bus = |sub: &[&str]| {
        let (name, rest) = sub.split_first().unwrap();
        [s(&[name]), daemon(), s(rest)].concat()
    };
    vec![
        ("efc-plant", env!("CARGO_BIN_EXE_efc-plant"), daemon()),
        ("efc-camera", env!("CARGO_BIN_EXE_efc-camera"), daemon()),
        (
            "efc-photodiode",
            env!("CARGO_BIN_EXE_efc-photodiode"),
            daemon(),
        ),
        ("efc-dm", env!("CARGO_BIN_EXE_efc-dm"), daemon()),
        (
            "efc-estimator",
            env!("CARGO_BIN_EXE_efc-estimator"),
            daemon(),
        ),
        (
            "efc-controller",
            env!("CARGO_BIN_EXE_efc-controller"),
            daemon(),
        ),
        (
            "efc-supervisor",
            env!("CARGO_BIN_EXE_efc-supervisor"),
            daemon(),
        ),
        (
            "efc-recorder",
            env!("CARGO_BIN_EXE_efc-recorder"),
            [daemon(), s(&["--dir", &format!("{out}/rec")])].concat(),
        ),
        (
            "efcctl model",
            env!("CARGO_BIN_EXE_efcctl"),
            s(&["model", "--config", cfg]),
        ),
        (
            "efcctl simulate",
            env!("CARGO_BIN_EXE_efcctl"),
            s(&[
                "simulate",
                "--config",
                cfg,
                "--iterations",
                "1",
                "--out",
                &format!("{out}/sim"),
            ]),
        ),
        (
            "efcctl calibrate",
            env!("CARGO_BIN_EXE_efcctl"),
            s(&[
                "calibrate",
                "--config",
                cfg,
                "--out",
                &format!("{out}/j.json"),
            ]),
        ),
        (
            "efcctl bus topics",
            env!("CARGO_BIN_EXE_efcctl"),
            s(&[
                "bus",
                "--config",
                cfg,
                "--instance",
                &bus.instance,
                "--prefix",
                &bus.prefix,
                "topics",
            ]),
        ),
        ("efcctl status", ctl, on_bus(&["status"])),
        ("efcctl down", ctl, on_bus(&["down"])),
        ("efcctl stop", ctl, on_bus(&["stop"])),
        ("efcctl poke", ctl, on_bus(&["poke", "--zero"])),
        ("efcctl flat", ctl, on_bus(&["flat"])),
        (
            "efcctl run",
            ctl,
            on_bus(&["run", "--iterations", "1", "--out", &format!("{out}/run")]),
        ),
    ]
}

/// Writes the case's file; returns its path.
fn write_input(c: &Case, dir: &Path, base: &Value) -> PathBuf {
    let path = dir.join("config.toml");
    match &c.input {
        Input::Edits(edits) => {
            let mut doc = base.clone();
            for e in edits {
                apply(&mut doc, e);
            }
            std::fs::write(&path, toml::to_string(&doc).unwrap()).unwrap();
        }
        Input::Text(t) => std::fs::write(&path, t).unwrap(),
        Input::Bytes(b) => std::fs::write(&path, b).unwrap(),
        Input::Directory => std::fs::create_dir_all(&path).unwrap(),
        Input::Missing => {}
    }
    path
}

/// Runs one case through every program; returns the failures and a line
/// for the table of results (printed with `--nocapture`). `text_bus` is the
/// `[bus]` of the `Text` cases' base.
fn check_case(
    c: &Case,
    index: usize,
    text_bus: &BusParams,
    scratch: &Path,
) -> (Vec<String>, String) {
    let dir = scratch.join(format!("case{index}"));
    std::fs::create_dir_all(&dir).unwrap();
    // The file's own [bus] is unique too, in case a program ignored the flags.
    let file_bus = unique_bus("file");
    let mut base = shipped();
    apply(&mut base, &set("bus.instance", file_bus.instance.as_str()));
    apply(&mut base, &set("bus.prefix", file_bus.prefix.as_str()));
    let path = write_input(c, &dir, &base);
    let mut failures = Vec::new();
    let mut fail = |who: &str, why: String, stderr: &str| {
        failures.push(format!(
            "case `{}` / {who}: {why}\n  --- stderr ---\n  {}",
            c.name,
            stderr.trim_end().replace('\n', "\n  ")
        ));
    };

    // In process: the loader's own key.
    let expected_line = match &c.key {
        Some(k) => format!("{}: {k}: ", path.display()),
        None => format!("{}: cannot read: ", path.display()),
    };
    match (efc_config::Config::load(&path), &c.key) {
        (Ok(_), _) => fail("Config::load", "accepted".into(), ""),
        (Err(e), Some(k)) if e.key() != k => fail(
            "Config::load",
            format!("key `{}`, expected `{k}`", e.key()),
            &e.to_string(),
        ),
        (Err(e), None) if !matches!(e, efc_config::ConfigError::Io { .. }) => {
            fail("Config::load", "not an I/O error".into(), &e.to_string())
        }
        (Err(e), _) if !e.to_string().contains(&c.reason) => fail(
            "Config::load",
            format!("reason lacks `{}`", c.reason),
            &e.to_string(),
        ),
        _ => {}
    }

    let flag_bus = unique_bus("flag");
    let mut codes = std::collections::BTreeSet::new();
    let mut message = String::new();
    for (who, bin, args) in programs(&path, &flag_bus, &dir) {
        let out = run(bin, &args);
        let e = &out.stderr;
        codes.insert(out.code);
        if who == "efcctl model" {
            message = e
                .trim()
                .trim_start_matches("efcctl: error: ")
                .replace(&path.display().to_string(), "FILE");
        }
        if out.timed_out {
            fail(
                who,
                format!("still running after {EXIT_TIMEOUT:?}: it accepted the file"),
                e,
            );
        } else if out.code != Some(2) {
            fail(who, format!("exit code {:?}, expected 2", out.code), e);
        }
        if e.contains("panicked") {
            fail(who, "panicked".into(), e);
        }
        if !e.contains(&expected_line) {
            fail(who, format!("stderr lacks `{expected_line}`"), e);
        }
        if !e.contains(&c.reason) {
            fail(who, format!("stderr lacks the reason `{}`", c.reason), e);
        }
        // Its outputs (run directory, Jacobian, recordings) are not begun.
        let created: Vec<_> = std::fs::read_dir(&dir)
            .unwrap()
            .flatten()
            .map(|d| d.file_name())
            .filter(|n| n != "config.toml")
            .collect();
        if !created.is_empty() {
            fail(who, format!("created {created:?}"), e);
        }
        for bus in [&flag_bus, &file_bus, text_bus] {
            let files = bus.files();
            if !files.is_empty() {
                fail(who, format!("opened the bus: {files:?}"), e);
                bus.remove_files();
            }
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
    let summary = format!(
        "{} | {} | {} | exit {codes:?} | {message}",
        c.name,
        c.key.as_deref().unwrap_or("(cannot read)"),
        c.reason
    );
    (failures, summary)
}

#[test]
fn malformed_configs_exit_2_naming_key_and_reason_before_the_bus() {
    let text_bus = unique_bus("text");
    let scratch = Scratch::new("configs");
    let all = cases(&base_text(&text_bus));
    let next = AtomicUsize::new(0);
    let failures = Mutex::new(Vec::new());
    let summaries = Mutex::new(Vec::new());
    std::thread::scope(|sc| {
        for _ in 0..3 {
            sc.spawn(|| {
                loop {
                    let i = next.fetch_add(1, Ordering::SeqCst);
                    let Some(c) = all.get(i) else { break };
                    let (f, line) = check_case(c, i, &text_bus, &scratch.0);
                    failures.lock().unwrap().extend(f);
                    summaries.lock().unwrap().push((i, line));
                }
            });
        }
    });
    let mut summaries = summaries.into_inner().unwrap();
    summaries.sort();
    for (_, line) in &summaries {
        println!("{line}");
    }
    let failures = failures.into_inner().unwrap();
    let n_programs = programs(Path::new("x"), &unique_bus("n"), Path::new("x")).len();
    println!("{} cases × {n_programs} programs", all.len());
    assert!(
        failures.is_empty(),
        "{} failures in {} cases × {n_programs} programs:\n\n{}",
        failures.len(),
        all.len(),
        failures.join("\n\n")
    );
}

/// The harness's checks can fail: the unedited base configuration is
/// accepted, and a daemon given it opens the bus (its files appear).
#[test]
fn the_base_config_is_valid_and_a_daemon_on_it_opens_the_bus() {
    let bus = unique_bus("ok");
    let file_bus = unique_bus("okfile");
    let scratch = Scratch::new("ok");
    let dir = &scratch.0;
    let path = dir.join("config.toml");
    std::fs::write(&path, base_text(&file_bus)).unwrap();
    efc_config::Config::load(&path).expect("the base configuration is valid");
    for c in cases(&base_text(&file_bus)) {
        if let Input::Edits(edits) = &c.input {
            let mut doc = shipped();
            for e in edits {
                apply(&mut doc, e);
            }
            assert_ne!(doc, shipped(), "case `{}` edits nothing", c.name);
        }
    }

    let mut child = Command::new(env!("CARGO_BIN_EXE_efc-camera"))
        .args(s(&[
            "--config",
            path.to_str().unwrap(),
            "--instance",
            &bus.instance,
            "--prefix",
            &bus.prefix,
        ]))
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    let mut opened = false;
    while t0.elapsed() < Duration::from_secs(20) {
        if !bus.files().is_empty() {
            opened = true;
            break;
        }
        if child.try_wait().unwrap().is_some() {
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let _ = rustix::process::kill_process(
        rustix::process::Pid::from_raw(child.id() as i32).unwrap(),
        rustix::process::Signal::TERM,
    );
    let status = child.wait().unwrap();
    bus.remove_files();
    file_bus.remove_files();
    assert!(
        opened,
        "efc-camera on the valid base config made no iceoryx2 file ({status})"
    );
}

// -------------------------------------------------------------- recordings

/// A good recording of this build's topic table: `n` deterministic test
/// messages, round-robin over the topics, sized for the default bench.
fn good_recording(n: u64) -> Vec<u8> {
    recording_with(SCHEMA_VERSION, n)
}

/// A good recording whose record `at` (of `n`) carries one slice element
/// more than its topic holds on the default bench (its CRC is right).
fn recording_with_oversized(n: u64, at: u64) -> Vec<u8> {
    let header = RecordingHeader {
        schema_version: SCHEMA_VERSION,
        start_unix_ns: 1_700_000_000_000_000_000,
        instance: "bad-input".into(),
        topics: tap::topic_table(),
    };
    let topics = all_topics();
    let t = topics.iter().find(|t| t.element_size > 0).unwrap();
    let mut w = RecordingWriter::new(Vec::new(), &header).unwrap();
    for k in 0..n {
        let max = testdata::max_len(t.id, &Sizing::default());
        let (h, mut p) = testdata::pattern(t, 4, max);
        if k == at {
            p.extend(std::iter::repeat_n(0u8, t.element_size));
        }
        w.write(t.id, k * 1000, &h, &p).unwrap();
    }
    w.into_inner().unwrap()
}

fn recording_with(schema_version: u32, n: u64) -> Vec<u8> {
    let header = RecordingHeader {
        schema_version,
        start_unix_ns: 1_700_000_000_000_000_000,
        instance: "bad-input".into(),
        topics: tap::topic_table(),
    };
    let topics = all_topics();
    let mut w = RecordingWriter::new(Vec::new(), &header).unwrap();
    for k in 0..n {
        let t = &topics[k as usize % topics.len()];
        let (h, p) = testdata::pattern(t, k, testdata::max_len(t.id, &Sizing::default()));
        w.write(t.id, k * 1000, &h, &p).unwrap();
    }
    w.into_inner().unwrap()
}

/// A malformed recording and what `efcctl replay` must say.
struct RecCase {
    name: &'static str,
    bytes: Option<Vec<u8>>,
    /// Parts stderr must hold (the offset among them).
    expect: Vec<String>,
    /// Messages replayed before the bad point (`None`: the file is refused
    /// before the bus is opened).
    replayed: Option<usize>,
}

fn rec_cases() -> Vec<RecCase> {
    let good = good_recording(40);
    let (records, err) = RecordingReader::new(&good[..]).unwrap().read_all();
    assert!(err.is_none() && records.len() == 40);
    let header_len = records[0].offset as usize;
    // A record with a payload of at least 8 bytes, not the first.
    let (ri, r) = records
        .iter()
        .enumerate()
        .skip(5)
        .find(|(_, r)| r.payload.len() >= 8)
        .unwrap();
    let (ro, hl, pl) = (r.offset as usize, r.header.len(), r.payload.len());
    let payload_at = ro + 32 + hl;
    let at = |o: usize| format!("at byte {o}");
    let cut = |n: usize| Some(good[..n].to_vec());
    let flip = |i: usize| {
        let mut b = good.clone();
        b[i] ^= 0xff;
        Some(b)
    };
    let mut wrong_magic = good.clone();
    wrong_magic[..8].copy_from_slice(b"NOTEFCRC");
    let mut unknown_topic = good.clone();
    unknown_topic[ro + 4..ro + 6].copy_from_slice(&999u16.to_le_bytes());
    let mut bad_len = good.clone();
    bad_len[ro + 24..ro + 28].copy_from_slice(&(hl as u32 + 1).to_le_bytes());
    vec![
        RecCase {
            name: "empty file",
            bytes: Some(Vec::new()),
            expect: vec![format!("truncated {} while reading file magic", at(0))],
            replayed: None,
        },
        RecCase {
            name: "wrong magic",
            bytes: Some(wrong_magic),
            expect: vec![format!("bad magic {}", at(0))],
            replayed: None,
        },
        // Magic 8 + version 4 + schema 4: byte 20 is inside the start time (16..24).
        RecCase {
            name: "cut in the file header (start time)",
            bytes: cut(20),
            expect: vec![format!("truncated {} while reading start time", at(16))],
            replayed: None,
        },
        RecCase {
            name: "cut in the file header (checksum)",
            bytes: cut(header_len - 2),
            expect: vec![format!(
                "truncated {} while reading header checksum",
                at(header_len - 4)
            )],
            replayed: None,
        },
        RecCase {
            name: "flipped file-header byte",
            bytes: flip(30),
            expect: vec!["header checksum mismatch (header starting at byte 0)".into()],
            replayed: None,
        },
        RecCase {
            name: "cut in a record header",
            bytes: cut(ro + 10),
            expect: vec![format!("truncated {} while reading record header", at(ro))],
            replayed: Some(ri),
        },
        RecCase {
            name: "cut in a payload",
            bytes: cut(payload_at + pl / 2),
            expect: vec![format!("truncated {} while reading record payload", at(ro))],
            replayed: Some(ri),
        },
        RecCase {
            name: "cut in a record checksum",
            bytes: cut(payload_at + pl + 2),
            expect: vec![format!(
                "truncated {} while reading record checksum",
                at(ro)
            )],
            replayed: Some(ri),
        },
        RecCase {
            name: "cut in the record magic",
            bytes: cut(ro + 2),
            expect: vec![format!("truncated {} while reading record magic", at(ro))],
            replayed: Some(ri),
        },
        RecCase {
            name: "flipped payload byte (CRC)",
            bytes: flip(payload_at + 1),
            expect: vec![format!("record checksum mismatch {}", at(ro))],
            replayed: Some(ri),
        },
        RecCase {
            name: "flipped record magic",
            bytes: flip(ro),
            expect: vec![format!("bad magic {}", at(ro))],
            replayed: Some(ri),
        },
        RecCase {
            name: "record of an unknown topic",
            bytes: Some(unknown_topic),
            expect: vec![format!("record {} names unknown topic 999", at(ro))],
            replayed: Some(ri),
        },
        RecCase {
            name: "record header length off by one",
            bytes: Some(bad_len),
            expect: vec![format!("record {} of topic", at(ro)), "bad size".into()],
            replayed: Some(ri),
        },
        RecCase {
            name: "another bus schema",
            bytes: Some(recording_with(SCHEMA_VERSION + 1, 3)),
            expect: vec![format!("recorded with bus schema v{}", SCHEMA_VERSION + 1)],
            replayed: Some(0),
        },
        RecCase {
            name: "nonexistent file",
            bytes: None,
            expect: vec!["I/O error at byte 0".into()],
            replayed: None,
        },
    ]
}

#[test]
fn a_good_recording_replays_with_exit_0() {
    let bus = unique_bus("recok");
    let scratch = Scratch::new("good-rec");
    let path = scratch.0.join("good.efcrec");
    std::fs::write(&path, good_recording(40)).unwrap();
    let mut args = s(&["replay", "--fast", "--linger-ms", "0"]);
    args.extend(common::args_of(&bus));
    args.push(path.to_str().unwrap().into());
    let out = run(env!("CARGO_BIN_EXE_efcctl"), &args);
    bus.remove_files();
    assert_eq!(out.code, Some(0), "stderr: {}", out.stderr);
    assert!(
        out.stderr.contains("replayed 40 messages"),
        "stderr: {}",
        out.stderr
    );
}

/// Replays one case; returns why it failed, if it did.
fn check_recording(i: usize, c: &RecCase) -> Option<String> {
    let bus = unique_bus("rec");
    let scratch = Scratch::new(&format!("rec{i}"));
    let path = scratch.0.join("recording.efcrec");
    if let Some(b) = &c.bytes {
        std::fs::write(&path, b).unwrap();
    }
    let mut args = s(&["replay", "--fast", "--linger-ms", "0"]);
    args.extend(common::args_of(&bus));
    args.push(path.to_str().unwrap().into());
    let out = run(env!("CARGO_BIN_EXE_efcctl"), &args);
    let opened = !bus.files().is_empty();
    bus.remove_files();
    let _ = std::fs::remove_file(&path);
    let e = &out.stderr;
    println!(
        "{} | {} | exit {:?} | bus opened: {opened} | {}",
        c.name,
        c.expect.join(" · "),
        out.code,
        e.lines()
            .filter(|l| l.contains("error"))
            .collect::<Vec<_>>()
            .join(" / ")
            .replace(&path.display().to_string(), "FILE")
    );
    let mut why = Vec::new();
    if out.code != Some(2) {
        why.push(format!("exit code {:?}, expected 2", out.code));
    }
    if e.contains("panicked") {
        why.push("panicked".into());
    }
    let file_line = format!("{}: ", path.display());
    if !e.contains(&file_line) {
        why.push(format!("stderr does not name the file `{file_line}`"));
    }
    for part in &c.expect {
        if !e.contains(part.as_str()) {
            why.push(format!("stderr lacks `{part}`"));
        }
    }
    match c.replayed {
        None if opened => why.push("opened the bus for a file it refuses".into()),
        Some(n) if n > 0 && !e.contains(&format!("replayed {n} messages")) => why.push(format!(
            "stderr does not say the {n} messages before were replayed"
        )),
        _ => {}
    }
    (!why.is_empty()).then(|| {
        format!(
            "case `{}`: {}\n  --- stderr ---\n  {}",
            c.name,
            why.join("; "),
            e.trim_end().replace('\n', "\n  ")
        )
    })
}

#[test]
fn malformed_recordings_exit_2_naming_the_offset_and_keep_what_came_before() {
    let failures: Vec<String> = rec_cases()
        .iter()
        .enumerate()
        .filter_map(|(i, c)| check_recording(i, c))
        .collect();
    assert!(failures.is_empty(), "{}", failures.join("\n\n"));
}

/// A record whose CRC is right but whose slice is longer than the bench's
/// topic holds: the replay stops there with exit code 2, naming the file,
/// the record's offset and the messages replayed before it.
#[test]
fn a_record_longer_than_its_topic_is_an_input_error_with_its_offset() {
    let good = recording_with_oversized(6, 3);
    let (records, err) = RecordingReader::new(&good[..]).unwrap().read_all();
    assert!(err.is_none(), "the file itself is well formed");
    let c = RecCase {
        name: "record longer than its topic allows",
        bytes: Some(good),
        expect: vec![format!("byte {}", records[3].offset)],
        replayed: Some(3),
    };
    if let Some(why) = check_recording(1000, &c) {
        panic!("{why}");
    }
}

/// A configuration that gives the model the other circular polarization
/// and estimates with pairwise probing (which estimates one field: a
/// valid file, refused by `efcctl simulate` too) is refused by the daemons
/// that build the model, exit code 2 naming the key.
#[test]
fn the_daemons_refuse_pairwise_probing_of_a_two_polarization_model() {
    let bus = unique_bus("pol");
    let scratch = Scratch::new("pol");
    let mut doc = shipped();
    for e in [
        set("bus.instance", bus.instance.as_str()),
        set("bus.prefix", bus.prefix.as_str()),
        set("control.opposite_polarization", 0.005),
        set("control.probes.pairs", 4),
        set("estimator.kind", "pairwise"),
    ] {
        apply(&mut doc, &e);
    }
    let path = scratch.0.join("config.toml");
    std::fs::write(&path, toml::to_string(&doc).unwrap()).unwrap();
    efc_config::Config::load(&path).expect("the two-polarization configuration is valid");
    for (name, exe) in [
        ("efc-supervisor", env!("CARGO_BIN_EXE_efc-supervisor")),
        ("efc-estimator", env!("CARGO_BIN_EXE_efc-estimator")),
        ("efc-controller", env!("CARGO_BIN_EXE_efc-controller")),
    ] {
        let mut child = Command::new(exe)
            .args(["--config", path.to_str().unwrap()])
            .args(["--instance", &bus.instance, "--prefix", &bus.prefix])
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        let end = std::time::Instant::now() + std::time::Duration::from_secs(30);
        let status = loop {
            if let Some(st) = child.try_wait().unwrap() {
                break st;
            }
            if std::time::Instant::now() > end {
                let _ = child.kill();
                let _ = child.wait();
                panic!("{name} did not exit on pairwise probing of two polarizations");
            }
            std::thread::sleep(std::time::Duration::from_millis(20));
        };
        let mut err = String::new();
        std::io::Read::read_to_string(&mut child.stderr.take().unwrap(), &mut err).unwrap();
        assert_eq!(status.code(), Some(2), "{name}: {status:?}\n{err}");
        assert!(
            err.contains("control.opposite_polarization"),
            "{name} does not name the key:\n{err}"
        );
    }
}
