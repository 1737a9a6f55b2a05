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
