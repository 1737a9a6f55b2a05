//! `efcctl calibrate` writes the model Jacobian (checked against the model's
//! Jacobian computed here and, column by column, against finite
//! differences of the bench's fibxel); the controller uses it when the
//! config names it (its first command is the one the model's own Jacobian
//! gives, and a file scaled by 2 halves it), and refuses a file made for
//! another DM, other controlled actuators, other wavelengths or other
//! optics with a message that says why (exit code 2). "Accepted" is the
//! controller's first heartbeat on the bus, which it opens only once the
//! config and its Jacobian file are good.

use crate::common::*;
use efc_bus::recording::{self, Record};
use efc_bus::schema::{DmChannelHeader, NO_SEQ};
use efc_bus::tap::sink;
use efc_bus::topics::{DmControl, Estimate, Topic};
use efc_bus::{Bus, Monitor};
use efc_wfsc::jacobian_file::JacobianFile;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const REPLAY: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/replay");

/// A scratch directory of this test process, removed on drop.
struct Dir(PathBuf);

impl Dir {
    fn new(tag: &str) -> Dir {
        let d = std::env::temp_dir().join(format!("efc-cal-{}-{tag}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        Dir(d)
    }
}

impl Drop for Dir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// `base` (a config file) edited by `edit`, written as `dir/name`.
fn config_from(
    base: &Path,
    dir: &Path,
    name: &str,
    edit: impl Fn(&mut toml::Table),
) -> std::path::PathBuf {
    let text = std::fs::read_to_string(base).unwrap();
    let mut t: toml::Table = toml::from_str(&text).unwrap();
    edit(&mut t);
    let p = dir.join(name);
    std::fs::write(&p, toml::to_string(&t).unwrap()).unwrap();
    p
}

/// HCST-T at N = 64, edited by `edit`, as `dir/name`.
fn config(dir: &Path, name: &str, edit: impl Fn(&mut toml::Table)) -> std::path::PathBuf {
    let base = Path::new(env!("CARGO_MANIFEST_DIR")).join("config/hcst-t.toml");
    config_from(&base, dir, name, |t| {
        t["optics"]["pupil_samples"] = toml::Value::Integer(64);
        edit(t)
    })
}

fn calibrate(cfg: &Path, out: &Path) {
    let o = Command::new(env!("CARGO_BIN_EXE_efcctl"))
        .args(["calibrate", "--config", cfg.to_str().unwrap()])
        .args(["--out", out.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "efcctl calibrate: {}",
        String::from_utf8_lossy(&o.stderr)
    );
}

/// `cfg` with `[control] jacobian_file = file`, as `dir/name`.
fn with_file(cfg: &Path, dir: &Path, name: &str, file: &Path) -> PathBuf {
    config_from(cfg, dir, name, |t| {
        t["control"].as_table_mut().unwrap().insert(
            "jacobian_file".into(),
            toml::Value::String(file.to_str().unwrap().into()),
        );
    })
}

/// How the controller took its configuration.
#[derive(Debug, PartialEq)]
enum Outcome {
    /// It beat on the bus: config and Jacobian file accepted.
    Accepted,
    /// It exited (code) before beating, saying (stderr) why.
    Refused(Option<i32>, String),
}

/// A controller on `cfg` on bus `tb` (≤ 60 s for its first heartbeat or
/// its exit); `Some(process)` while it runs.
fn controller(cfg: &Path, tb: &TestBus, bus: &Bus) -> (Outcome, Option<Proc>) {
    let mut mon = Monitor::new(bus).unwrap();
    mon.watch("efc-controller", Duration::from_secs(2));
    let mut p = Proc(
        Command::new(env!("CARGO_BIN_EXE_efc-controller"))
            .args(["--config", cfg.to_str().unwrap()])
            .args(tb.args())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap(),
    );
    let end = Instant::now() + Duration::from_secs(60);
    loop {
        if let Some(st) = p.0.try_wait().unwrap() {
            let mut err = String::new();
            use std::io::Read;
            if let Some(mut e) = p.0.stderr.take() {
                let _ = e.read_to_string(&mut err);
            }
            return (Outcome::Refused(st.code(), err), None);
        }
        let r = mon.poll().unwrap();
        if r.iter()
            .any(|d| d.name == "efc-controller" && d.liveness == efc_bus::Liveness::Alive)
        {
            return (Outcome::Accepted, Some(p));
        }
        assert!(
            Instant::now() < end,
            "the controller neither beat nor exited"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// An edit of a parsed config.
type Edit = dyn Fn(&mut toml::Table);

#[test]
fn a_jacobian_for_another_dm_actuators_wavelengths_or_optics_is_refused_with_the_reason() {
    let dir = Dir::new("refuse");
    let tb = TestBus::new("cal");
    let bus = tb.open("cal-test");
    let good = config(&dir.0, "good.toml", |_| {});
    let controller_with = |name: &str, file: &Path| {
        let cfg = with_file(&good, &dir.0, &format!("with-{name}.toml"), file);
        controller(&cfg, &tb, &bus).0
    };
    let j_good = dir.0.join("good.json");
    calibrate(&good, &j_good);
    assert_eq!(
        controller_with("good", &j_good),
        Outcome::Accepted,
        "the right file is accepted"
    );

    let cases: [(&str, &Edit, &str); 4] = [
        (
            "big-dm",
            &|t| t["optics"]["dm"]["n_act"] = toml::Value::Integer(16),
            "made for a 16×16 DM, this bench has 12×12",
        ),
        (
            "frozen",
            &|t| {
                t["control"]["frozen_actuators"] = toml::Value::Array(vec![65.into()]);
            },
            "controlled actuators, this config controls",
        ),
        (
            "wavelength",
            &|t| {
                t["bands"]["mono"]["wavelengths_nm"] = toml::Value::Array(vec![640.0.into()]);
            },
            "made at wavelengths [6.4e-7] m, this config controls at [6.35",
        ),
        (
            "moved-fiber",
            &|t| {
                t["optics"]["fibers"][0]["position_lam0_d"] =
                    toml::Value::Array(vec![5.0.into(), 0.0.into()]);
            },
            "made for other optics",
        ),
    ];
    for (name, edit, reason) in cases {
        let other = config(&dir.0, &format!("{name}.toml"), edit);
        let j = dir.0.join(format!("{name}.json"));
        calibrate(&other, &j);
        match controller_with(name, &j) {
            Outcome::Refused(code, err) => {
                assert_eq!(code, Some(2), "{name}: {err}");
                assert!(
                    err.contains("jacobian_file") && err.contains(reason),
                    "{name}: no `{reason}` in: {err}"
                );
            }
            Outcome::Accepted => panic!("{name}: a file for another bench was accepted"),
        }
    }
}

fn f64s(b: &[u8]) -> Vec<f64> {
    b.chunks_exact(8)
        .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
        .collect()
}

/// The first control command (not the start-up zero) on `sub`, ≤ 60 s.
fn first_command(sub: &efc_bus::SliceSubscriber<DmControl>) -> Vec<f64> {
    let end = Instant::now() + Duration::from_secs(60);
    loop {
        while let Some(s) = sub.receive().unwrap() {
            if s.header().seq != NO_SEQ {
                return s.payload().to_vec();
            }
        }
        assert!(Instant::now() < end, "no control command");
        sub.wait(Duration::from_millis(20)).unwrap();
    }
}

/// The file's content is the model's Jacobian at the flat DM (the
/// controlled actuators' columns, bit for bit against `LoopModel` here,
/// and within 1e-5 of central finite differences of the bench's fibxel:
/// the second-order error of a 0.1 nm step), and the controller uses it:
/// fed the recorded estimate of iteration 0 of tests/data/replay (whose
/// config the file is made for), it publishes exactly the recorded
/// command, made from the model's own Jacobian; with the file's matrix
/// doubled, half of it (EFC's step −(GᴴG + β)⁻¹Gᴴx̂ with β ∝ max diag GᴴG
/// scales as 1/G).
#[test]
fn the_jacobian_file_is_the_models_and_the_controller_uses_it() {
    use efc_wfsc::engine::LoopModel;
    use efc_wfsc::sim::{EstimatorKind, Mode, PlantParams, SimSettings, Simulation};
    let dir = Dir::new("use");
    let base = Path::new(REPLAY).join("config.toml");
    let cfg_path = config_from(&base, &dir.0, "replay.toml", |_| {});
    let j = dir.0.join("j.json");
    calibrate(&cfg_path, &j);
    let file: JacobianFile = serde_json::from_str(&std::fs::read_to_string(&j).unwrap()).unwrap();
    let cfg = efc_config::Config::load(&cfg_path).unwrap();
    let band = cfg.band(efc_config::BandKind::Mono).unwrap();
    let model = LoopModel::new(&cfg.optics, &band, &cfg.control, Mode::Fiber).unwrap();
    let lin = model
        .linearize(&nalgebra::DVector::zeros(model.bench().dm().n_actuators()))
        .unwrap();
    let g = LoopModel::stacked(&lin);
    let m = file.matrix();
    assert_eq!(m.shape(), g.shape(), "Jacobian shape");
    assert_eq!(file.controlled, model.controlled(), "controlled actuators");
    let n_diff = m
        .iter()
        .zip(g.iter())
        .filter(|(a, b)| a.re.to_bits() != b.re.to_bits() || a.im.to_bits() != b.im.to_bits())
        .count();
    assert_eq!(
        n_diff, 0,
        "{n_diff} Jacobian entries differ from the model's"
    );
    numpy_reads_the_same(&j);
    // Finite differences of the noiseless model fibxel (truth = model).
    let settings = SimSettings {
        mode: Mode::Fiber,
        estimator: EstimatorKind::Perfect,
        iterations: 0,
        control: cfg.control.clone(),
        plant: PlantParams::default(),
        seed: 1,
        readout: efc_wfsc::sim::Readout::PerChannel,
    };
    let sim = Simulation::new(&cfg.optics, &band, &band, settings).unwrap();
    let n_act = model.bench().dm().n_actuators();
    let h = 1e-10;
    let scale = m.iter().fold(0.0f64, |a, v| a.max(v.norm()));
    let mut worst = 0.0f64;
    for (col, &k) in file.controlled.iter().enumerate().step_by(7) {
        let mut up = nalgebra::DVector::zeros(n_act);
        up[k] = h;
        let down = -up.clone();
        let (p, q) = (sim.truth_values(0, &up), sim.truth_values(0, &down));
        for r in 0..m.nrows() {
            let fd = (p[r] - q[r]) / (2.0 * h);
            worst = worst.max((fd - m[(r, col)]).norm() / scale);
        }
    }
    println!("Jacobian vs central differences: worst {worst:.2e} of the largest entry");
    assert!(worst < 1e-5, "Jacobian vs finite differences: {worst:e}");

    // The controller with the file, then with the file doubled.
    let record: Record = recording::open_file(&Path::new(REPLAY).join("run.efcrec"))
        .unwrap()
        .map(|r| r.unwrap())
        .find(|r| {
            r.topic == Estimate::ID
                && bytemuck::pod_read_unaligned::<efc_bus::schema::EstimateHeader>(&r.header)
                    .iteration
                    == 0
        })
        .expect("the recorded estimate of iteration 0");
    let recorded: Vec<f64> = recording::open_file(&Path::new(REPLAY).join("run.efcrec"))
        .unwrap()
        .map(|r| r.unwrap())
        .find(|r| {
            r.topic == DmControl::ID && {
                let h: DmChannelHeader = bytemuck::pod_read_unaligned(&r.header);
                h.seq != NO_SEQ && h.iteration == 0
            }
        })
        .map(|r| f64s(&r.payload))
        .expect("the recorded command of iteration 0");
    let mut doubled = file.clone();
    doubled.re.iter_mut().for_each(|v| *v *= 2.0);
    doubled.im.iter_mut().for_each(|v| *v *= 2.0);
    let j2 = dir.0.join("j2.json");
    std::fs::write(&j2, serde_json::to_string(&doubled).unwrap()).unwrap();
    let mut commands = Vec::new();
    for (name, file) in [("file", &j), ("doubled", &j2)] {
        let tb = TestBus::new(&format!("caluse-{name}"));
        let bus = Bus::open(&tb.params, "cal-use", cfg.bus_sizing()).unwrap();
        let controls = bus.subscriber::<DmControl>().unwrap();
        let est = sink(&bus, Estimate::ID).unwrap().unwrap();
        let with = with_file(&cfg_path, &dir.0, &format!("{name}.toml"), file);
        let (outcome, proc) = controller(&with, &tb, &bus);
        assert_eq!(outcome, Outcome::Accepted, "{name}");
        est.publish_bytes(&record.header, &record.payload).unwrap();
        commands.push(first_command(&controls));
        drop(proc);
    }
    let n_diff = commands[0]
        .iter()
        .zip(&recorded)
        .filter(|(a, b)| a.to_bits() != b.to_bits())
        .count();
    assert!(
        commands[0].len() == recorded.len() && n_diff == 0,
        "with the file: {n_diff} heights differ from the recorded command"
    );
    let max = recorded.iter().fold(0.0f64, |a, v| a.max(v.abs()));
    assert!(max > 0.0, "the recorded command is zero");
    let off = commands[1]
        .iter()
        .zip(&recorded)
        .fold(0.0f64, |a, (d, r)| a.max((d - r / 2.0).abs()));
    println!(
        "doubled file: command − recorded/2 at most {:.2e} of the largest height",
        off / max
    );
    assert!(
        off <= 1e-9 * max,
        "with the doubled file the command is not half the recorded one ({off:e} m off)"
    );
}

/// `numpy.load` of the `.npy` that `efcctl calibrate` writes beside `json`
/// gives the JSON's Jacobian: complex128 of shape (rows, controlled), every
/// entry bit for bit. Skipped (saying so) where numpy is missing, unless
/// `EFC_REQUIRE_PYTHON=1` (CI).
fn numpy_reads_the_same(json: &Path) {
    let script = r#"
import json, sys, numpy as np
j = json.load(open(sys.argv[1]))
a = np.load(sys.argv[2])
want = (np.array(j["re"]) + 1j * np.array(j["im"])).reshape(j["rows"], len(j["controlled"]))
assert a.dtype == np.complex128, a.dtype
assert a.shape == want.shape, (a.shape, want.shape)
assert (a.view(np.uint64) == want.view(np.uint64)).all(), "values differ"
print("ok", a.shape)
"#;
    let npy = json.with_extension("npy");
    let out = std::process::Command::new("python3")
        .args(["-c", script, json.to_str().unwrap(), npy.to_str().unwrap()])
        .output();
    let required = std::env::var("EFC_REQUIRE_PYTHON").is_ok_and(|v| v == "1");
    match out {
        Ok(o) if o.status.success() => {
            assert!(String::from_utf8_lossy(&o.stdout).starts_with("ok"));
        }
        Ok(o)
            if !required
                && String::from_utf8_lossy(&o.stderr).contains("No module named 'numpy'") =>
        {
            eprintln!("skipped: numpy is missing (EFC_REQUIRE_PYTHON=1 makes it required)");
        }
        Ok(o) => panic!(
            "numpy.load of {}: {}",
            npy.display(),
            String::from_utf8_lossy(&o.stderr)
        ),
        Err(e) if !required => eprintln!("skipped: no python3 ({e})"),
        Err(e) => panic!("python3: {e}"),
    }
}
