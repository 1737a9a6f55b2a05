//! The DM's physical limits (issue 14 defect 10): the device declares its
//! stroke and step (the simulated DM: a BMC Multi-3.5, ±1.75 µm about
//! mid-stroke, a step of up to the whole 3.5 µm), and `[dm]` can only narrow
//! them. `dm.stroke_min_nm/max_nm = ∓1e9, max_step_nm = 1e9` (the issue's
//! case, with which `efcctl poke --nm 1e6` applied 1 mm) is refused at
//! load; limits that pass validation but exceed the device's make efc-dm
//! exit 2 naming the key and the device's limit; and `poke --nm 1e6` on
//! the shipped limits gives the device no height beyond the stroke.

use crate::common::*;
use efc_bus::Bus;
use efc_bus::topics::SimDm;
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// The HCST-T config at N = 64, watching no commander (so a poke applies
/// without a supervisor), with `[dm]` keys `dm` set, in a temp file.
fn config(tb: &TestBus, dm: &[(&str, toml::Value)]) -> PathBuf {
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/config/hcst-t.toml"))
        .unwrap();
    let mut t: toml::Table = toml::from_str(&text).unwrap();
    t["optics"]["pupil_samples"] = toml::Value::Integer(64);
    let section = t
        .entry("dm")
        .or_insert_with(|| toml::Value::Table(Default::default()))
        .as_table_mut()
        .unwrap();
    section.insert("watch".into(), toml::Value::Array(Vec::new()));
    for (k, v) in dm {
        section.insert(k.to_string(), v.clone());
    }
    let path = std::env::temp_dir().join(format!("{}.toml", tb.params.prefix));
    std::fs::write(&path, toml::to_string(&t).unwrap()).unwrap();
    path
}

struct Remove(PathBuf);
impl Drop for Remove {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

fn args_of_cfg(cfg: &std::path::Path, tb: &TestBus) -> Vec<String> {
    let mut args = s(&["--config", cfg.to_str().unwrap()]);
    args.extend(tb.args());
    args
}

/// Starts efc-plant and efc-dm on `cfg`; returns the DM writer's exit
/// status and stderr if it exits within 30 s, or `None` (and the two
/// processes, running) once it beats.
fn start_dm(cfg: &std::path::Path, tb: &TestBus) -> (Option<(i32, String)>, Vec<Proc>) {
    let args = args_of_cfg(cfg, tb);
    let plant = Proc(
        Command::new(env!("CARGO_BIN_EXE_efc-plant"))
            .args(&args)
            .env("RUST_LOG", "warn")
            .stdin(Stdio::null())
            .spawn()
            .unwrap(),
    );
    let mut dm = Proc(
        Command::new(env!("CARGO_BIN_EXE_efc-dm"))
            .args(&args)
            .env("RUST_LOG", "warn")
            .stdin(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap(),
    );
    let bus = Bus::open(
        &tb.params,
        "test-limits-mon",
        efc_config::Config::load(cfg).map_or_else(|_| Default::default(), |c| c.bus_sizing()),
    )
    .unwrap();
    let mut mon = efc_bus::Monitor::new(&bus).unwrap();
    mon.watch("efc-dm", Duration::from_secs(2));
    let end = Instant::now() + Duration::from_secs(30);
    loop {
        if let Some(st) = dm.0.try_wait().unwrap() {
            let mut err = String::new();
            if let Some(mut e) = dm.0.stderr.take() {
                use std::io::Read;
                let _ = e.read_to_string(&mut err);
            }
            return (Some((st.code().unwrap_or(-1), err)), vec![plant]);
        }
        let alive = mon
            .poll()
            .unwrap()
            .iter()
            .any(|d| d.name == "efc-dm" && d.liveness == efc_bus::Liveness::Alive);
        if alive {
            return (None, vec![plant, dm]);
        }
        assert!(Instant::now() < end, "efc-dm neither exited nor beat");
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// `efcctl poke --actuator 40 --nm NM` on the bus of `tb`; then the
/// largest |height| [m] the simulated device received.
fn poke_and_peak(cfg: &std::path::Path, tb: &TestBus, nm: &str) -> (String, f64) {
    let sizing =
        efc_config::Config::load(cfg).map_or_else(|_| Default::default(), |c| c.bus_sizing());
    let bus = Bus::open(&tb.params, "test-limits", sizing).unwrap();
    let device = bus.subscriber::<SimDm>().unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_efcctl"))
        .arg("poke")
        .args(args_of_cfg(cfg, tb))
        .args(["--actuator", "40", "--nm", nm])
        .stdin(Stdio::null())
        .output()
        .unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(out.status.success(), "efcctl poke: {text}");
    std::thread::sleep(Duration::from_millis(200));
    let mut peak = 0.0f64;
    while let Some(d) = device.receive().unwrap() {
        peak = d.payload().iter().fold(peak, |m, v| m.max(v.abs()));
    }
    (text, peak)
}

/// The issue's limits (∓1e9 nm of stroke, 1e9 nm per step): refused by
/// validation, naming the key. (Should efc-dm start on them, the issue's
/// poke is played to show what the device gets.)
#[test]
fn the_issues_unbounded_limits_are_refused_naming_the_key() {
    let tb = TestBus::new("lim-1e9");
    let cfg = config(
        &tb,
        &[
            ("stroke_min_nm", (-1e9).into()),
            ("stroke_max_nm", 1e9.into()),
            ("max_step_nm", 1e9.into()),
        ],
    );
    let _rm = Remove(cfg.clone());
    let (exit, _procs) = start_dm(&cfg, &tb);
    let Some((code, err)) = exit else {
        let (text, peak) = poke_and_peak(&cfg, &tb, "1e6");
        panic!(
            "efc-dm started on stroke ∓1e9 nm, max_step 1e9 nm; `poke --nm 1e6`: {} — the \
             device received {peak:e} m",
            text.trim()
        );
    };
    assert_eq!(code, 2, "efc-dm: {err}");
    assert!(
        err.contains("dm.stroke_min_nm: ") && err.contains("100000 nm"),
        "efc-dm: {err}"
    );
}

/// Limits that validation accepts but the device cannot reach: efc-dm
/// exits 2 naming the key and the device's limit, before any write.
#[test]
fn limits_beyond_the_devices_make_the_dm_writer_exit_2() {
    for (key, value, limit) in [
        ("stroke_max_nm", 2000.0, "1750 nm"),
        ("stroke_min_nm", -1800.0, "-1750 nm"),
        ("max_step_nm", 4000.0, "3500 nm"),
    ] {
        let tb = TestBus::new("lim-dev");
        let cfg = config(&tb, &[(key, value.into())]);
        let _rm = Remove(cfg.clone());
        efc_config::Config::load(&cfg).expect("a configuration validation accepts");
        let sizing = efc_config::Config::load(&cfg).unwrap().bus_sizing();
        let bus = Bus::open(&tb.params, "test-lim-dev", sizing).unwrap();
        let device = bus.subscriber::<SimDm>().unwrap();
        let (exit, _procs) = start_dm(&cfg, &tb);
        let Some((code, err)) = exit else {
            panic!("efc-dm started with dm.{key} = {value} (beyond the BMC Multi-3.5's)");
        };
        assert_eq!(code, 2, "{key}: {err}");
        assert!(
            err.contains(&format!("dm.{key}: ")) && err.contains(limit) && err.contains("BMC"),
            "{key}: no `dm.{key}: ` and the device's {limit} in: {err}"
        );
        assert!(
            device.receive().unwrap().is_none(),
            "{key}: the device was written"
        );
    }
}

/// `efcctl poke --nm 1e6` (1 mm) on the shipped limits: the device gets at
/// most the stroke (500 nm), never a millimetre.
#[test]
fn a_millimetre_poke_never_reaches_the_device() {
    let tb = TestBus::new("lim-poke");
    let cfg = config(&tb, &[]);
    let _rm = Remove(cfg.clone());
    let c = efc_config::Config::load(&cfg).unwrap();
    let (exit, _procs) = start_dm(&cfg, &tb);
    assert!(
        exit.is_none(),
        "efc-dm exited on the shipped limits: {exit:?}"
    );
    let (text, peak) = poke_and_peak(&cfg, &tb, "1e6");
    println!("{}", text.trim());
    assert!(
        peak > 0.0 && peak <= c.dm.stroke_max_nm * 1e-9 + 1e-15,
        "the device received {peak:e} m for a 1 mm poke (stroke {} nm): {text}",
        c.dm.stroke_max_nm
    );
    assert!(peak <= 1.75e-6, "beyond the device's stroke: {peak:e} m");
}
