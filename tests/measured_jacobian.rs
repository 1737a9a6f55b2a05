//! `efcctl calibrate --measured` on the simulated bench: the fibxel's
//! Jacobian measured through the instance's DM writer and photodiode is the
//! *bench's* (the plant's truth, computed here by central differences of
//! its fibxel field), not the model's, which the truth's 5 % actuator gain
//! errors, Lyot shift and fiber offset make differ.

use crate::common::*;
use efc_optics::C64;
use nalgebra::DVector;

/// The shipped HCST-T at N = 64 without the lab's limits (vortex leakage,
/// the other polarization: light the fibxel's field does not carry), its
/// model errors kept, and a second fiber at (−2.5, 3) λ0/D, both read at
/// once; ±5 nm pokes (the default), 8 repeats. Measured (2-core VM): the
/// measured Jacobian is 2.2–2.3 % from the truth's, its own noise estimate
/// 1.0–1.8 %; the model's is 5.5 % from it.
#[test]
fn the_measured_jacobian_is_the_benchs_not_the_models() {
    let tb = TestBus::new("measj");
    let cfg_path = n64_config(&tb, |t| {
        let plant = t["plant"].as_table_mut().unwrap();
        plant.insert("vortex_leakage".into(), 0.0.into());
        plant.insert("opposite_polarization".into(), 0.0.into());
        // A second fiber, read with the first (each its own photodiode).
        let fibers = t["optics"]["fibers"].as_array_mut().unwrap();
        let mut second = fibers[0].as_table().unwrap().clone();
        second.insert(
            "position_lam0_d".into(),
            toml::Value::try_from([-2.5, 3.0]).unwrap(),
        );
        fibers.push(toml::Value::Table(second));
    });
    let out = std::env::temp_dir().join(format!("{}-measj.json", tb.params.prefix));
    let npy = out.with_extension("npy");
    let products = ["json", "npy", "-gain.png", "-phase.png", "-jacobian.json"]
        .iter()
        .map(|e| match e.strip_prefix('-') {
            Some(tail) => out.with_file_name(format!("{}-measj-{tail}", tb.params.prefix)),
            None => out.with_extension(e),
        })
        .collect();
    let (args, _clean) = up_instance(&tb, &cfg_path, products);
    // A poke out of range is refused before anything moves (exit 2).
    let bad = efcctl_output(
        "calibrate",
        &args,
        &[
            "--measured",
            "--poke-nm",
            "30",
            "--out",
            out.to_str().unwrap(),
        ],
    );
    assert_eq!(bad.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&bad.stderr).contains("--poke-nm 30"));
    assert!(!out.exists());
    let run = efcctl_output(
        "calibrate",
        &args,
        &[
            "--measured",
            "--repeats",
            "8",
            "--out",
            out.to_str().unwrap(),
        ],
    );
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let m: serde_json::Value = serde_json::from_slice(&std::fs::read(&out).unwrap()).unwrap();
    // Every fiber's row, one after the other.
    let cols = |key: &str| -> Vec<C64> {
        let rows = m[key].as_array().unwrap();
        assert_eq!(rows.len(), 2, "a row per fiber");
        (rows.iter().flat_map(|r| r.as_array().unwrap()))
            .map(|v| C64::new(v[0].as_f64().unwrap(), v[1].as_f64().unwrap()))
            .collect()
    };
    let (measured, model) = (cols("measured"), cols("model"));
    let actuators: Vec<usize> = (m["actuators"].as_array().unwrap().iter())
        .map(|v| v.as_u64().unwrap() as usize)
        .collect();
    // The truth's Jacobian: central differences (±0.1 nm) of the plant's
    // fibxel field (efc-plant's seed 1), in √NI of the truth's P0.
    let cfg = efc_config::Config::load(&cfg_path).unwrap();
    let sim = plant_truth(&cfg);
    let root = sim.truth().channels()[0].p0.sqrt();
    let n = cfg.optics.dm.n_act * cfg.optics.dm.n_act;
    let h = 1e-10;
    let truth: Vec<C64> = (0..2)
        .flat_map(|f| actuators.iter().map(move |&k| (f, k)))
        .map(|(f, k)| {
            let at = |s: f64| {
                let mut u = DVector::zeros(n);
                u[k] = s * h;
                sim.truth_values(0, &u)[f] / root
            };
            (at(1.0) - at(-1.0)) / (2.0 * h)
        })
        .collect();
    let rel = |a: &[C64]| {
        let d: f64 = a.iter().zip(&truth).map(|(x, t)| (x - t).norm_sqr()).sum();
        let t: f64 = truth.iter().map(|t| t.norm_sqr()).sum();
        (d / t).sqrt()
    };
    let (of_measured, of_model) = (rel(&measured), rel(&model));
    let noise = m["noise_relative"].as_f64().unwrap();
    println!(
        "|G − G_truth| / |G_truth|: measured {of_measured:.4}, model {of_model:.4}; noise {noise:.4}"
    );
    assert!(
        of_model > 0.03,
        "the model must differ from the bench here: {of_model}"
    );
    assert!(
        of_measured < 0.5 * of_model,
        "measured {of_measured} against the model's {of_model}"
    );
    // What is left is the noise (measured ≈ its own noise estimate) and a
    // bias of the model's probes below 1.5 %.
    assert!(noise > 0.0, "noise {noise}");
    assert!(
        of_measured < (noise.powi(2) + 0.015f64.powi(2)).sqrt() * 1.5,
        "measured {of_measured}, noise {noise}"
    );
    // One EFC step of the model converges on this bench (its errors are
    // a few per cent): measured 0.03 of the field left.
    let residual = m["efc_residual"].as_f64().unwrap();
    assert!(residual > 0.0 && residual < 0.2, "efc_residual {residual}");
    for map in ["gain", "phase"] {
        let png =
            std::fs::read(out.with_file_name(format!("{}-measj-{map}.png", tb.params.prefix)))
                .unwrap();
        assert!(png.starts_with(b"\x89PNG"), "{map} map");
    }
    // The measured Jacobian as the controller's file: its first step digs
    // deeper than the model's (measured: 2.5e-8 against 1.3e-7 of 4.7e-4),
    // the bench's gain errors being in it.
    let down = efcctl_output("down", &args, &[]);
    assert!(down.status.success());
    let file = out.with_file_name(format!("{}-measj-jacobian.json", tb.params.prefix));
    let first_step = |jacobian: Option<&std::path::Path>, name: &str| {
        let mut t: toml::Table =
            toml::from_str(&std::fs::read_to_string(&cfg_path).unwrap()).unwrap();
        if let Some(j) = jacobian {
            t["control"]
                .as_table_mut()
                .unwrap()
                .insert("jacobian_file".into(), j.display().to_string().into());
        }
        let c = std::env::temp_dir().join(format!("{}-{name}.toml", tb.params.prefix));
        std::fs::write(&c, toml::to_string(&t).unwrap()).unwrap();
        let (dir, _clean) = demo_of(&tb, c, name, 1, &[]);
        let (head, rows) = iterations_csv(&dir);
        let col = head.iter().position(|h| h == "smf_ni").unwrap();
        rows[1][col]
    };
    let with_model = first_step(None, "measj-model");
    let with_measured = first_step(Some(&file), "measj-bench");
    println!(
        "first step: {with_model:e} with the model's Jacobian, {with_measured:e} with the measured"
    );
    assert!(
        with_measured < 0.5 * with_model,
        "measured {with_measured:e}, model {with_model:e}"
    );
    // The .npy beside it: fibers × the controlled actuators, complex128.
    let bytes = std::fs::read(&npy).unwrap();
    assert!(bytes.starts_with(b"\x93NUMPY"), "not a .npy");
    let header = String::from_utf8_lossy(&bytes[..128]);
    assert!(
        header.contains("'<c16'") && header.contains(&format!("(2, {},", actuators.len())),
        "{header}"
    );
}
