//! `efcctl model` end to end: the shipped HCST-T configuration, JSON output,
//! saved products, FITS aberration maps in and out, and bad input.

use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::Command;

fn efcctl() -> Command {
    Command::new(env!("CARGO_BIN_EXE_efcctl"))
}

fn repo(p: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(p)
}

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("efc-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn run_json(args: &[&str]) -> Value {
    let out = efcctl().args(args).output().unwrap();
    assert!(
        out.status.success(),
        "efcctl failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

fn band<'a>(v: &'a Value, name: &str) -> &'a Value {
    v["bands"]
        .as_array()
        .unwrap()
        .iter()
        .find(|b| b["name"] == name)
        .unwrap()
}

/// The shipped bench's initial state: `efcctl model --json` gives the
/// figures efc-optics computes in process for the same config (to 1e-12:
/// the JSON's decimal round trip), and the SMF NI RESULTS.md states
/// (1.42e-4 at λ0, 1.33e-4 over the 8 % band, printed to 3 digits: within
/// half a unit of the last digit, 0.4 %).
#[test]
fn hcst_t_initial_state() {
    let cfg = repo("config/hcst-t.toml");
    let v = run_json(&["model", "--config", cfg.to_str().unwrap(), "--json"]);
    let config = efc_config::Config::load(&cfg).unwrap();
    for (name, kind, documented) in [
        ("mono", efc_config::BandKind::Mono, 1.42e-4),
        ("broad", efc_config::BandKind::Broad, 1.33e-4),
    ] {
        let b = band(&v, name);
        let smf = b["band"]["smf_ni"][0].as_f64().unwrap();
        let pix = b["band"]["pixel_aperture_ni"][0].as_f64().unwrap();
        let eta = b["band"]["coupling_efficiency"].as_f64().unwrap();
        let bench = efc_optics::Bench::new(&config.optics, &config.band(kind).unwrap()).unwrap();
        let n = config.optics.pupil_samples;
        let rep = efc_optics::report::report(&bench, &nalgebra::DMatrix::zeros(n, n));
        for (what, got, want) in [
            ("SMF NI", smf, rep.band.smf_ni[0]),
            ("pixel-aperture NI", pix, rep.band.pixel_aperture_ni[0]),
            ("coupling", eta, rep.band.coupling_efficiency),
        ] {
            assert!(
                (got - want).abs() <= 1e-12 * want.abs(),
                "{name}: {what} {got:e} printed, {want:e} in process"
            );
        }
        assert!(
            (smf - documented).abs() <= 0.005e-4,
            "{name}: SMF NI {smf:e}, RESULTS.md {documented:e}"
        );
        assert!(
            pix > smf,
            "{name}: pixel-aperture NI {pix:e} ≤ SMF NI {smf:e}"
        );
        // A Gaussian mode of 1.4 λ0/D FWHM on the PSF of a 0.9 D stop couples
        // close to the 81.45 % maximum (its optimum waist is 0.79 λ0/D here).
        assert!((0.75..0.8145).contains(&eta), "{name}: coupling {eta}");
        assert!(b["evaluate_seconds"].as_f64().unwrap() > 0.0);
    }
    assert_eq!(band(&v, "broad")["channels"].as_array().unwrap().len(), 5);
}

/// Maps written by --save-dir and read back by --aberrations give the same
/// figures (FITS round trip of the pupil maps), and the PSFs are written.
#[test]
fn fits_maps_round_trip() {
    let cfg = repo("config/hcst-t.toml");
    let dir = scratch("roundtrip");
    let a = run_json(&[
        "model",
        "--config",
        cfg.to_str().unwrap(),
        "--band",
        "mono",
        "--json",
        "--save-dir",
        dir.to_str().unwrap(),
    ]);
    for f in [
        "psf_coronagraphic_mono.fits",
        "psf_coronagraphic_mono.png",
        "psf_noncoronagraphic_mono.fits",
        "aberration_phase.fits",
    ] {
        assert!(dir.join(f).is_file(), "{f} missing");
    }
    // The saved non-coronagraphic PSF peaks at 1 (NI units) on the axis pixel.
    let (psf, _) = efc_io::fits::read(&dir.join("psf_noncoronagraphic_mono.fits")).unwrap();
    let axis = psf.get(psf.width / 2, psf.height / 2).unwrap();
    assert!((axis - 1.0).abs() < 1e-9, "axis NI {axis}");
    let phase = dir.join("aberration_phase.fits");
    let amp = dir.join("aberration_amplitude.fits");
    let b = run_json(&[
        "model",
        "--config",
        cfg.to_str().unwrap(),
        "--band",
        "mono",
        "--json",
        "--aberrations",
        phase.to_str().unwrap(),
        "--amplitude",
        amp.to_str().unwrap(),
    ]);
    let x = band(&a, "mono")["band"]["smf_ni"][0].as_f64().unwrap();
    let y = band(&b, "mono")["band"]["smf_ni"][0].as_f64().unwrap();
    assert!(
        (x - y).abs() <= 1e-12 * x,
        "SMF NI {x:e} vs {y:e} after FITS round trip"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn bad_input_exits_2_with_a_clear_message() {
    let dir = scratch("bad");
    // A 32×32 map for a 128-sample pupil.
    let img = efc_io::Image::new(32, 32, vec![0.0; 1024]).unwrap();
    let small = dir.join("small.fits");
    efc_io::fits::write(&small, &img, efc_io::fits::Bitpix::F64, &[]).unwrap();
    let cfg = repo("config/hcst-t.toml");
    let out = efcctl()
        .args([
            "model",
            "--config",
            cfg.to_str().unwrap(),
            "--aberrations",
            small.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("32×32") && err.contains("pupil_samples is 128"),
        "{err}"
    );
    // A truncated FITS file.
    let bytes = std::fs::read(&small).unwrap();
    let cut = dir.join("cut.fits");
    std::fs::write(&cut, &bytes[..3000]).unwrap();
    let out = efcctl()
        .args([
            "model",
            "--config",
            cfg.to_str().unwrap(),
            "--aberrations",
            cut.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("from byte 2880"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // A bad config value.
    let text = std::fs::read_to_string(&cfg)
        .unwrap()
        .replace("charge = 4", "charge = \"four\"");
    let bad = dir.join("bad.toml");
    std::fs::write(&bad, text).unwrap();
    let out = efcctl()
        .args(["model", "--config", bad.to_str().unwrap()])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("optics.coronagraph.vortex.charge"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}
