//! The FITS products open in astropy (issue 19 items 2, 3): every HDU of every `.fits` of an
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
/// products of the configuration `config`; every HDU's `CFGSHA` must be
/// `dir/config.sha256`'s digest where that file exists.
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
    let sha = std::fs::read_to_string(dir.join("config.sha256")).unwrap_or_default();
    let sha = sha.split_whitespace().next().unwrap_or("");
    let spec = serde_json::json!({"files": files, "fiber_pixel": pixel, "fiber_lam0_d": pos,
        "cfgsha": sha});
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
        &[
            "simulate",
            "--config",
            cfg_s,
            "--iterations",
            "2",
            "--estimator",
            "pairwise",
        ],
        "--out",
    );
    // dm, dm_command, dm_commands, estimates, psf_before, psf_after; all
    // with the CFGSHA of the config.sha256 simulate writes, the digest of
    // config.toml.
    check_dir(&out, &out.join("config.toml"), 6);
    // Every iteration's DM command (0, 1, 2), the last dm_command.fits
    // exactly; every correction's estimate (iterations 0 and 1) with the
    // truth, its ERROR column ‖x̂ − x‖/‖x‖ of the table's own columns.
    use efc_io::fits_hdus::read_hdus;
    let dm = read_hdus(&out.join("dm_commands.fits")).unwrap();
    let planes = cube(&dm[0]);
    assert_eq!(planes.axes, [12, 12, 3]);
    assert_eq!(column(&dm[1], "ITERATION"), [0.0, 1.0, 2.0]);
    let (last, _) = efc_io::fits::read(&out.join("dm_command.fits")).unwrap();
    assert_eq!(planes.data[2 * 144..], last.data[..]);
    assert!(
        planes.data[..144].iter().all(|&h| h == 0.0),
        "the start is flat"
    );
    assert!(
        planes.data[144..288].iter().any(|&h| h != 0.0),
        "iteration 1 moved the DM"
    );
    let est = read_hdus(&out.join("estimates.fits")).unwrap();
    assert_eq!(column(&est[1], "ITERATION"), [0.0, 1.0]);
    let (re, im) = (column(&est[1], "RE"), column(&est[1], "IM"));
    let (tre, tim) = (column(&est[1], "TRUE_RE"), column(&est[1], "TRUE_IM"));
    let n = re.len() / 2;
    for (r, e) in column(&est[1], "ERROR").iter().enumerate() {
        let k = r * n..(r + 1) * n;
        let d2: f64 = k
            .clone()
            .map(|j| (re[j] - tre[j]).powi(2) + (im[j] - tim[j]).powi(2))
            .sum();
        let t2: f64 = k.map(|j| tre[j].powi(2) + tim[j].powi(2)).sum();
        let want = (d2 / t2).sqrt();
        assert!(
            (e - want).abs() <= 1e-12 * want.max(1e-300),
            "row {r}: {e:e} vs {want:e}"
        );
        assert!(t2 > 0.0, "the truth's field is in the table");
        assert!(
            want > 0.0,
            "pairwise probing under the shipped noise is not exact"
        );
    }
    let sha = std::fs::read_to_string(out.join("config.sha256")).unwrap();
    let cfg_bytes = std::fs::read(out.join("config.toml")).unwrap();
    assert_eq!(cfg_bytes, std::fs::read(&cfg).unwrap());
    let digest = efc_launch::instance::ConfigDigest::of(&cfg_bytes).hex();
    assert_eq!(sha, format!("{digest}  config.toml\n"));
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn the_products_of_efcctl_demo_open_in_astropy() {
    if skip().is_some() {
        return;
    }
    let tb = TestBus::new("fitsrun");
    let (out, _clean) = crate::common::short_demo(&tb, "fitsrun", 2);
    // dm, dm_command, dm_commands, estimates, frames, psf_before, psf_after.
    check_dir(&out, &out.join("config.toml"), 7);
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

/// The image of HDU `h` (panics if it has none).
fn cube(h: &efc_io::fits_hdus::ReadHdu) -> &efc_io::fits_hdus::Cube {
    match &h.data {
        efc_io::fits_hdus::HduData::Image(c, _) => c,
        d => panic!("not an image: {d:?}"),
    }
}

/// The values of column `name` of table HDU `h`, as reals.
fn column(h: &efc_io::fits_hdus::ReadHdu, name: &str) -> Vec<f64> {
    match &h
        .column(name)
        .unwrap_or_else(|| panic!("no column {name}"))
        .data
    {
        efc_io::fits_hdus::ColumnData::I64(v) => v.iter().map(|&x| x as f64).collect(),
        efc_io::fits_hdus::ColumnData::F64(v) => v.clone(),
    }
}

/// A pixel-mode demo's per-iteration products (issue 19 item 3) open in
/// astropy (11 HDUs) and hold what the run did, each against an
/// independent source: `dm_commands.fits` is one plane per iteration
/// 0..=3, its last plane `dm_command.fits` (the observer's last DM state)
/// exactly and its `SMF_NI` the `iterations.csv` column (within 1e-12);
/// `frames.fits` is every `camera/frame` of the recording, pixel for pixel
/// (efc_bus's reader); `estimates.fits`'s `RE` cube holds the table's `RE`
/// values at the dark hole's pixels and NaN elsewhere.
#[test]
fn the_cubes_of_a_pixel_demo_are_what_the_run_did() {
    if skip().is_some() {
        return;
    }
    use efc_io::fits_hdus::read_hdus;
    let tb = TestBus::new("fitspix");
    let (out, _clean) = crate::common::short_demo_with(&tb, "fitspix", 3, &["--mode", "pixel"]);
    check_dir(&out, &out.join("config.toml"), 7);
    let dm = read_hdus(&out.join("dm_commands.fits")).unwrap();
    let planes = cube(&dm[0]);
    assert_eq!(planes.axes, [12, 12, 4]);
    assert_eq!(column(&dm[1], "ITERATION"), [0.0, 1.0, 2.0, 3.0]);
    let (last, _) = efc_io::fits::read(&out.join("dm_command.fits")).unwrap();
    assert_eq!(planes.data[3 * 144..], last.data[..]);
    let (measured, _) = crate::common::ni_columns(&out);
    let ni = column(&dm[1], "SMF_NI");
    assert_eq!(ni.len(), measured.len());
    for (a, b) in ni.iter().zip(&measured) {
        assert!((a / b - 1.0).abs() < 1e-12, "{ni:?} vs {measured:?}");
    }
    // The frames: every recorded camera/frame, in order, exactly.
    let (records, _) = efc_bus::recording::open_file(&out.join("bus.efcrec"))
        .unwrap()
        .read_all();
    let frame_id = <efc_bus::topics::Frame as efc_bus::Topic>::ID;
    let pixels: Vec<f64> = records
        .iter()
        .filter(|r| r.topic == frame_id)
        .flat_map(|r| r.payload.chunks_exact(4))
        .map(|b| f64::from(f32::from_le_bytes(b.try_into().unwrap())))
        .collect();
    let frames = read_hdus(&out.join("frames.fits")).unwrap();
    let n_frames = records.iter().filter(|r| r.topic == frame_id).count();
    assert!(n_frames >= 4, "{n_frames} frames");
    assert_eq!(cube(&frames[0]).axes[2], n_frames);
    assert_eq!(cube(&frames[0]).data, pixels);
    assert!(column(&frames[1], "EXPTIME").iter().all(|&t| t > 0.0));
    // The estimates: the RE cube at the dark hole is the table's RE.
    let est = read_hdus(&out.join("estimates.fits")).unwrap();
    let re = column(&est[1], "RE");
    let rows = column(&est[1], "ITERATION").len();
    assert_eq!(rows, 3); // iterations 0, 1, 2 estimate; 3 is the result
    let cube_re = cube(&est[2]);
    let n = cube_re.axes[0];
    let per_plane = re.len() / rows;
    for r in 0..rows {
        let plane = &cube_re.data[r * n * n..(r + 1) * n * n];
        let mut finite: Vec<f64> = plane.iter().copied().filter(|v| !v.is_nan()).collect();
        let mut table: Vec<f64> = re[r * per_plane..(r + 1) * per_plane].to_vec();
        finite.sort_by(f64::total_cmp);
        table.sort_by(f64::total_cmp);
        assert_eq!(finite, table, "row {r}");
    }
}
