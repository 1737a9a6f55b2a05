//! `efcctl calibrate --measured` on the simulated bench: the fibxels'
//! Jacobian measured through the instance's DM writer and photodiode (or
//! spectrometer) is the *bench's* (the plant's truth, computed here by
//! central differences of its fibxel fields), not the model's, which the
//! truth's 5 % actuator gain errors, Lyot shift and fiber offset make
//! differ; the controller given it as its Jacobian file digs deeper in its
//! first step than with the model's.

use crate::common::*;
use efc_config::BandKind;
use efc_optics::C64;
use nalgebra::DVector;

/// The shipped HCST-T at N = 64 without the lab's limits (vortex leakage,
/// the other polarization: light the fibxel's field does not carry), its
/// model errors kept, and a second fiber at (−2.5, 3) λ0/D, both read at
/// once; ±5 nm pokes (the default), 8 repeats. Measured (2-core VM): the
/// measured Jacobian is 2.2–2.3 % from the truth's, its own noise estimate
/// 1.8–1.9 %; the model's is 5.5 % from it. The first step with it: fiber
/// 0 at 1.4–3.9e-8 against 1.8–2.1e-7 with the model's Jacobian.
#[test]
fn the_measured_jacobian_is_the_benchs_not_the_models() {
    measured_against_truth("measj", BandKind::Mono, 2, ("5", 0.5), |t| {
        let fibers = t["optics"]["fibers"].as_array_mut().unwrap();
        let mut second = fibers[0].as_table().unwrap().clone();
        second.insert(
            "position_lam0_d".into(),
            toml::Value::try_from([-2.5, 3.0]).unwrap(),
        );
        fibers.push(toml::Value::Table(second));
    });
}

/// The same behind the spectrometer in the 8 % band: a row per wavelength,
/// each channel by its own calibration (its band weight of the photons,
/// so ±8 nm pokes against a fifth of the photons a channel), and the
/// Jacobian file the broadband controller's. Measured (2-core VM): with
/// ±5 nm the measured Jacobian was 3.6 % from the truth's, all of it its
/// noise (3.5 %), the model's 5.3 %; with ±8 nm 2.4–2.5 % (noise
/// 2.0–2.5 %). The first step: 1.1–1.8e-7 against 2.9–3.7e-7 (band SMF
/// NI, 3 runs), so at most 0.8 of it is asked.
#[test]
fn the_measured_jacobian_behind_a_spectrometer_has_a_row_per_wavelength() {
    measured_against_truth("measjs", BandKind::Broad, 5, ("8", 0.8), |t| {
        set_broad(t, "sim-spectrometer")
    });
}

/// Measures `tag`'s bench (N = 64, no lab limits, `edit` applied) with
/// pokes of `poke_nm` and checks it against the truth at `band` (`rows`
/// fibxels, wavelength-major), the products, and that the first step with
/// the measured Jacobian leaves at most `ratio` of the model's.
fn measured_against_truth(
    tag: &str,
    band: BandKind,
    rows: usize,
    (poke_nm, ratio): (&str, f64),
    edit: impl FnOnce(&mut toml::Table),
) {
    let tb = TestBus::new(tag);
    let cfg_path = n64_config(&tb, |t| {
        let plant = t["plant"].as_table_mut().unwrap();
        plant.insert("vortex_leakage".into(), 0.0.into());
        plant.insert("opposite_polarization".into(), 0.0.into());
        edit(t);
    });
    let out = std::env::temp_dir().join(format!("{}-{tag}.json", tb.params.prefix));
    let sibling = |tail: &str| out.with_file_name(format!("{}-{tag}-{tail}", tb.params.prefix));
    let npy = out.with_extension("npy");
    let mut products = vec![out.clone(), npy.clone()];
    products.extend(["gain.png", "phase.png", "jacobian.json"].map(sibling));
    let (args, _clean) = up_instance(&tb, &cfg_path, products);
    // A poke out of range is refused before anything moves (exit 2).
    let out_arg = out.to_str().unwrap();
    let bad = efcctl_output(
        "calibrate",
        &args,
        &["--measured", "--poke-nm", "30", "--out", out_arg],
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
            "--poke-nm",
            poke_nm,
            "--out",
            out_arg,
        ],
    );
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let m: serde_json::Value = serde_json::from_slice(&std::fs::read(&out).unwrap()).unwrap();
    // Every row, one after the other.
    let entries = |key: &str| -> Vec<C64> {
        let r = m[key].as_array().unwrap();
        assert_eq!(r.len(), rows, "{key}: a row per fibxel");
        (r.iter().flat_map(|r| r.as_array().unwrap()))
            .map(|v| C64::new(v[0].as_f64().unwrap(), v[1].as_f64().unwrap()))
            .collect()
    };
    let (measured, model) = (entries("measured"), entries("model"));
    let actuators: Vec<usize> = (m["actuators"].as_array().unwrap().iter())
        .map(|v| v.as_u64().unwrap() as usize)
        .collect();
    // The truth's Jacobian: central differences (±0.1 nm) of the plant's
    // fibxel fields (efc-plant's seed 1), in √NI of each wavelength's P0.
    let cfg = efc_config::Config::load(&cfg_path).unwrap();
    let sim = plant_truth_in(&cfg, band);
    let fibers = cfg.optics.fibers.len();
    let n = cfg.optics.dm.n_act * cfg.optics.dm.n_act;
    let h = 1e-10;
    let truth: Vec<C64> = (0..rows)
        .flat_map(|row| actuators.iter().map(move |&k| (row, k)))
        .map(|(row, k)| {
            let (c, f) = (row / fibers, row % fibers);
            let root = sim.truth().channels()[c].p0.sqrt();
            let at = |s: f64| {
                let mut u = DVector::zeros(n);
                u[k] = s * h;
                sim.truth_values(c, &u)[f] / root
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
    // a few per cent): measured 0.03 of the unpoked field left.
    let residual = m["efc_residual"].as_f64().unwrap();
    assert!(residual > 0.0 && residual < 0.2, "efc_residual {residual}");
    for map in ["gain", "phase"] {
        let png = std::fs::read(sibling(&format!("{map}.png"))).unwrap();
        assert!(png.starts_with(b"\x89PNG"), "{map} map");
    }
    // The .npy beside it: rows × the controlled actuators, complex128.
    let bytes = std::fs::read(&npy).unwrap();
    assert!(bytes.starts_with(b"\x93NUMPY"), "not a .npy");
    let header = String::from_utf8_lossy(&bytes[..128]);
    assert!(
        header.contains("'<c16'") && header.contains(&format!("({rows}, {},", actuators.len())),
        "{header}"
    );
    // The measured Jacobian as the controller's file: its first step digs
    // deeper than the model's, the bench's gain errors being in it.
    let down = efcctl_output("down", &args, &[]);
    assert!(down.status.success());
    let file = sibling("jacobian.json");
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
    let with_model = first_step(None, &format!("{tag}-model"));
    let with_measured = first_step(Some(&file), &format!("{tag}-bench"));
    println!(
        "first step: {with_model:e} with the model's Jacobian, {with_measured:e} with the measured"
    );
    assert!(
        with_measured < ratio * with_model,
        "measured {with_measured:e}, model {with_model:e}"
    );
}
