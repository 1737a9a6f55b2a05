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
    let mut python = Command::new("python3");
    python.stdin(Stdio::null());
    crate::common::python_missing(python, "astropy")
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

/// Runs `efcctl <args> <out_flag> DIR` (it must succeed) into a new temp
/// directory named after `name`; the directory.
fn efcctl_into(name: &str, args: &[&str], out_flag: &str) -> PathBuf {
    let out = std::env::temp_dir().join(format!("efc-fits-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let st = Command::new(EFCCTL)
        .args(args)
        .arg(out_flag)
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        st.status.success(),
        "{}",
        String::from_utf8_lossy(&st.stderr)
    );
    out
}

#[test]
fn the_products_of_efcctl_simulate_open_in_astropy() {
    if skip().is_some() {
        return;
    }
    let cfg = Path::new(ROOT).join("config/hcst-t.toml");
    let cfg_s = cfg.to_str().unwrap();
    let out = efcctl_into(
        "sim",
        &["simulate", "--config", cfg_s, "--iterations", "2"],
        "--out",
    );
    check_dir(&out, &out.join("config.toml"), 4); // dm, dm_command, psf_before, psf_after
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn the_products_of_efcctl_demo_open_in_astropy() {
    if skip().is_some() {
        return;
    }
    let tb = TestBus::new("fitsrun");
    let (out, _clean) = crate::common::short_demo(&tb, "fitsrun", 2);
    check_dir(&out, &out.join("config.toml"), 4);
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
    let cfg = Path::new(ROOT).join("config/hcst-t.toml");
    let out = efcctl_into(
        "model",
        &["model", "--config", cfg.to_str().unwrap()],
        "--save-dir",
    );
    check_dir(&out, &cfg, 6); // two aberration maps, 2 × 2 PSFs
    let _ = std::fs::remove_dir_all(&out);
}
