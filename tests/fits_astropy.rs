//! The FITS products open in astropy (issue 19 item 2): every `.fits` of an
//! `efcctl simulate` run directory, of an `efcctl demo` run directory and
//! of `efcctl model --save-dir` passes `tests/python/check_fits.py` — `verify('exception')` with every
//! astropy warning an error, CHECKSUM and DATASUM verify, `BUNIT` parses as
//! a FITS unit, the provenance keywords are present, and the camera
//! images' WCS maps the first fiber's pixel (computed here from the run's
//! `config.toml`) to its position in λ0/D within 1e-9.
//!
//! Skipped, saying so, where `import astropy` fails, unless
//! `EFC_REQUIRE_PYTHON=1` (CI: `.ci/run` installs astropy).

use crate::common::TestBus;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

const ROOT: &str = env!("CARGO_MANIFEST_DIR");
const EFCCTL: &str = env!("CARGO_BIN_EXE_efcctl");

/// Why astropy cannot be used here (None: it can); panics instead when
/// `EFC_REQUIRE_PYTHON=1`.
fn skip() -> Option<String> {
    let out = Command::new("python3")
        .args(["-c", "import astropy"])
        .stdin(Stdio::null())
        .output();
    let why = match out {
        Ok(o) if o.status.success() => return None,
        Ok(o) => format!(
            "`import astropy` failed: {}",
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

/// Runs the checker on every `.fits` of `dir` (there must be `expected`),
/// products of the configuration `config`.
fn check_dir(dir: &Path, config: &Path, expected: usize) {
    let cfg = efc_config::Config::load(config).unwrap();
    let cam = &cfg.optics.camera;
    let pos = cfg.optics.fibers[0].position_lam0_d;
    // 0-based pixel of the fiber: the axis at (n/2, n/2), pixels_per_lam0_d per λ0/D.
    let pixel = pos.map(|p| (cam.n_pixels / 2) as f64 + p * cam.pixels_per_lam0_d);
    let mut files: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "fits"))
        .map(|p| p.display().to_string())
        .collect();
    files.sort();
    assert_eq!(files.len(), expected, "{files:?}");
    let spec = serde_json::json!({"files": files, "fiber_pixel": pixel, "fiber_lam0_d": pos});
    let script = Path::new(ROOT).join("tests/python/check_fits.py");
    let out = Command::new("python3")
        .arg(&script)
        .arg(spec.to_string())
        .stdin(Stdio::null())
        .output()
        .unwrap();
    println!("{}", String::from_utf8_lossy(&out.stdout));
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn the_products_of_efcctl_simulate_open_in_astropy() {
    if skip().is_some() {
        return;
    }
    let out = std::env::temp_dir().join(format!("efc-fits-sim-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let cfg = Path::new(ROOT).join("config/hcst-t.toml");
    let st = Command::new(EFCCTL)
        .args([
            "simulate",
            "--config",
            cfg.to_str().unwrap(),
            "--iterations",
            "2",
        ])
        .args(["--out", out.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(
        st.status.success(),
        "{}",
        String::from_utf8_lossy(&st.stderr)
    );
    check_dir(&out, &out.join("config.toml"), 3); // dm, psf_before, psf_after
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn the_products_of_efcctl_demo_open_in_astropy() {
    if skip().is_some() {
        return;
    }
    let tb = TestBus::new("fitsrun");
    let cfg = crate::common::n64_config(&tb, |_| {});
    let out: PathBuf = std::env::temp_dir().join(format!("{}-fitsrun", tb.params.prefix));
    let mut args = vec!["--config".to_string(), cfg.display().to_string()];
    args.extend(tb.args());
    let _clean = crate::common::Cleanup {
        args: args.clone(),
        files: vec![out.clone(), cfg.clone()],
        stopped: vec![],
    };
    let run = Command::new(EFCCTL)
        .arg("demo")
        .args(&args)
        .args(["--iterations", "2", "--out", out.to_str().unwrap()])
        .output()
        .expect("run efcctl demo");
    assert!(
        out.join("iterations.csv").exists(),
        "demo wrote no run: {}",
        String::from_utf8_lossy(&run.stderr)
    );
    check_dir(&out, &out.join("config.toml"), 3);
    // A camera frame is an exposure: its header says how long, and the
    // digest is the run's config.sha256.
    let (_, cards) = efc_io::fits::read(&out.join("psf_after.fits")).unwrap();
    let get = |k: &str| cards.iter().find(|c| c.key == k).map(|c| c.value.clone());
    assert!(matches!(get("EXPTIME"), Some(efc_io::fits::CardValue::Float(t)) if t > 0.0));
    let sha = std::fs::read_to_string(out.join("config.sha256")).unwrap();
    let sha = sha.split_whitespace().next().unwrap().to_string();
    assert_eq!(get("CFGSHA"), Some(efc_io::fits::CardValue::Str(sha)));
}

#[test]
fn the_products_of_efcctl_model_open_in_astropy() {
    if skip().is_some() {
        return;
    }
    let out = std::env::temp_dir().join(format!("efc-fits-model-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let cfg = Path::new(ROOT).join("config/hcst-t.toml");
    let st = Command::new(EFCCTL)
        .args(["model", "--config", cfg.to_str().unwrap()])
        .args(["--save-dir", out.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(
        st.status.success(),
        "{}",
        String::from_utf8_lossy(&st.stderr)
    );
    check_dir(&out, &cfg, 6); // two aberration maps, 2 × 2 PSFs
    let _ = std::fs::remove_dir_all(&out);
}
