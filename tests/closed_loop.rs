//! The closed loop over the bus against the in-process simulation: every
//! daemon as its own process (`efcctl up`), 5 noiseless fiber-EFC iterations
//! with truth = model (`efcctl run`), the same per-iteration SMF NI as
//! efc-wfsc's `Simulation` with the same config and seed, to 1e-9 relative
//! while the NI is above 1e-14: the bus adds no error.

mod common;
use common::*;
use efc_wfsc::sim::{EstimatorKind, Mode, PlantParams, SimSettings, Simulation};
use std::process::Command;

#[test]
fn five_iterations_over_the_bus_equal_the_in_process_loop() {
    let tb = TestBus::new("loop");
    // HCST-T at N = 64 with truth = model: no [plant].
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/config/hcst-t.toml"))
        .unwrap();
    let mut table: toml::Table = toml::from_str(&text).unwrap();
    table.remove("plant");
    table["optics"]["pupil_samples"] = toml::Value::Integer(64);
    let cfg_path = std::env::temp_dir().join(format!("{}.toml", tb.params.prefix));
    std::fs::write(&cfg_path, toml::to_string(&table).unwrap()).unwrap();
    let cfg = efc_config::Config::load(&cfg_path).unwrap();
    let out = std::env::temp_dir().join(format!("{}-run", tb.params.prefix));
    let efcctl = env!("CARGO_BIN_EXE_efcctl");
    let mut bus = s(&["--config", cfg_path.to_str().unwrap()]);
    bus.extend(tb.args());

    /// Always `efcctl down`, then remove the config it needs.
    struct Down(Vec<String>, std::path::PathBuf);
    impl Drop for Down {
        fn drop(&mut self) {
            let _ = Command::new(env!("CARGO_BIN_EXE_efcctl"))
                .arg("down")
                .args(&self.0)
                .status();
            let _ = std::fs::remove_file(&self.1);
        }
    }
    let up = Command::new(efcctl).arg("up").args(&bus).status().unwrap();
    let _down = Down(bus.clone(), cfg_path.clone());
    assert!(up.success(), "efcctl up failed");
    let run = Command::new(efcctl)
        .arg("run")
        .args(&bus)
        .args(["--iterations", "5", "--out", out.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "efcctl run: {}",
        String::from_utf8_lossy(&run.stderr)
    );
    let csv = std::fs::read_to_string(out.join("iterations.csv")).unwrap();
    let bus_ni: Vec<f64> = csv
        .lines()
        .skip(1)
        .map(|l| l.split(',').nth(1).unwrap().parse().unwrap())
        .collect();
    for f in [
        "config.toml",
        "ni.png",
        "dm.fits",
        "dm.png",
        "psf_before.fits",
        "psf_after.png",
        "bus.efcrec",
    ] {
        assert!(out.join(f).exists(), "run product {f} missing");
    }

    let band = cfg.band(efc_config::BandKind::Mono).unwrap();
    let settings = SimSettings {
        mode: Mode::Fiber,
        estimator: EstimatorKind::Pairwise,
        iterations: 5,
        control: cfg.control.clone(),
        plant: PlantParams::default(),
        seed: 1,
    };
    let mut sim = Simulation::new(&cfg.optics, &band, &band, settings).unwrap();
    let sim_ni: Vec<f64> = sim
        .run(|_| {})
        .unwrap()
        .iter()
        .map(|r| r.band.smf_ni[0])
        .collect();
    eprintln!("bus {bus_ni:?}\nsim {sim_ni:?}");
    assert_eq!(bus_ni.len(), 6);
    assert!(sim_ni[0] / sim_ni[2] > 1e4, "the loop converges");
    for (i, (b, s)) in bus_ni.iter().zip(&sim_ni).enumerate() {
        if *s > 1e-14 {
            assert!(
                (b - s).abs() <= 1e-9 * s,
                "iteration {i}: bus {b:e}, in-process {s:e}"
            );
        }
    }
    let _ = std::fs::remove_dir_all(&out);
}

/// `efcctl demo` with the shipped HCST-T config (its noisy, mismatched
/// [plant] with the lab's limits): every daemon runs as its own process, the
/// SMF NI falls ≥ 100× (the paper's lab factor) within 10 iterations, the
/// run directory holds every product, and after `down` nothing is left.
#[test]
fn the_demo_reduces_the_smf_ni_100_times_and_leaves_nothing_behind() {
    let tb = TestBus::new("demo");
    let out = std::env::temp_dir().join(format!("{}-demo", tb.params.prefix));
    let cfg = concat!(env!("CARGO_MANIFEST_DIR"), "/config/hcst-t.toml");
    let run = Command::new(env!("CARGO_BIN_EXE_efcctl"))
        .args([
            "demo",
            "--config",
            cfg,
            "--iterations",
            "10",
            "--out",
            out.to_str().unwrap(),
        ])
        .args([
            "--instance",
            &tb.params.instance,
            "--prefix",
            &tb.params.prefix,
        ])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(
        run.status.success(),
        "demo failed: {stdout}\n{}",
        String::from_utf8_lossy(&run.stderr)
    );
    // Seven daemons came up as separate processes.
    let pids: std::collections::BTreeSet<&str> = stdout
        .lines()
        .filter(|l| l.contains(" alive (pid "))
        .filter_map(|l| l.split("(pid ").nth(1))
        .collect();
    assert_eq!(pids.len(), 7, "{stdout}");
    let csv = std::fs::read_to_string(out.join("iterations.csv")).unwrap();
    let ni: Vec<f64> = csv
        .lines()
        .skip(1)
        .map(|l| l.split(',').nth(1).unwrap().parse().unwrap())
        .collect();
    assert_eq!(ni.len(), 11);
    let best = ni.iter().copied().fold(f64::INFINITY, f64::min);
    assert!(ni[0] / best >= 100.0, "SMF NI {:e} → best {best:e}", ni[0]);
    for f in [
        "config.toml",
        "iterations.csv",
        "ni.png",
        "dm.fits",
        "dm.png",
        "psf_before.fits",
        "psf_before.png",
        "psf_after.fits",
        "psf_after.png",
        "bus.efcrec",
    ] {
        assert!(out.join(f).exists(), "run product {f} missing");
    }
    let status = Command::new(env!("CARGO_BIN_EXE_efcctl"))
        .args([
            "status",
            "--config",
            cfg,
            "--instance",
            &tb.params.instance,
            "--prefix",
            &tb.params.prefix,
        ])
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&status.stdout);
    assert!(
        text.contains("nothing left") || text.contains(" 0 files"),
        "status after down: {text}"
    );
    let _ = std::fs::remove_dir_all(&out);
}
