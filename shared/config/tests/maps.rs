//! Measured aberration maps named by the configuration: read relative to
//! the configuration's directory, added to the seeded PSD maps, resampled
//! from their own sampling, added to the truth only under
//! `[plant.extra_aberrations]`, and every bad file refused naming the
//! configuration, the key, the file and the reason.

use efc_config::Config;
use efc_io::fits::{self, Bitpix, Image};
use efc_optics::{Aberrations, Band, Bench, Grid};
use nalgebra::DMatrix;
use std::f64::consts::PI;
use std::path::{Path, PathBuf};

fn shipped() -> String {
    std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../config/hcst-t.toml"
    ))
    .unwrap()
}

/// A fresh scratch directory of this test.
fn scratch(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("efc-config-maps-{}-{tag}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(d.join("maps")).unwrap();
    d
}

/// Writes `m` (row 0 = the FITS image's first row) as a float FITS image.
fn write_map(path: &Path, m: &DMatrix<f64>) {
    let (h, w) = (m.nrows(), m.ncols());
    let data = (0..h)
        .flat_map(|r| (0..w).map(move |c| m[(r, c)]))
        .collect();
    let img = Image {
        width: w,
        height: h,
        data,
    };
    fits::write(path, &img, Bitpix::F64, &[]).unwrap();
}

/// The shipped configuration with `extra` appended, written to
/// `dir/config.toml` and loaded.
fn load_with(dir: &Path, extra: &str) -> Result<Config, efc_config::ConfigError> {
    let path = dir.join("config.toml");
    std::fs::write(&path, format!("{}\n{extra}", shipped())).unwrap();
    Config::load(&path)
}

fn max_abs(m: &DMatrix<f64>) -> f64 {
    m.abs().max()
}

/// A file phase map and amplitude map on the pupil grid are added to the
/// seeded ones: the maps' difference from the shipped bench's is the file
/// maps' phase at λ0 (2π w/λ0 for a wavefront in nm) and fraction, to
/// round-off (1e-12 of the map); the relative path is the config's.
#[test]
fn file_maps_are_added_to_the_psd_maps() {
    let dir = scratch("added");
    let n = 128;
    let grid = Grid::pupil(n);
    let w_nm = grid.map(|x, y| 12.0 * x - 5.0 * y + 3.0 * x * y);
    let a = grid.map(|x, y| 0.02 * y - 0.01 * x);
    write_map(&dir.join("maps/w.fits"), &w_nm);
    write_map(&dir.join("maps/a.fits"), &a);
    let keys = "[optics.aberrations.phase_map]\nfile = \"maps/w.fits\"\nunit = \"wavefront_nm\"\n\n\
                [optics.aberrations.amplitude_map]\nfile = \"maps/a.fits\"\n";
    let cfg = load_with(&dir, keys).unwrap();
    let base = Config::from_toml(&shipped(), "hcst-t.toml").unwrap();
    let with = Aberrations::generate(&cfg.optics).unwrap();
    let without = Aberrations::generate(&base.optics).unwrap();
    let lam0 = cfg.optics.lambda0_nm;
    let want_phase = &w_nm * (2.0 * PI / lam0);
    let d_phase = &with.phase_rad - &without.phase_rad - &want_phase;
    assert!(
        max_abs(&d_phase) < 1e-12 * max_abs(&want_phase),
        "{}",
        max_abs(&d_phase)
    );
    let d_amp = &with.amplitude - &without.amplitude - &a;
    assert!(max_abs(&d_amp) < 1e-12 * max_abs(&a), "{}", max_abs(&d_amp));
    // The same text read from elsewhere finds no `maps/w.fits` there.
    let text = std::fs::read_to_string(dir.join("config.toml")).unwrap();
    let e = Config::from_toml(&text, "/nonexistent/c.toml").unwrap_err();
    let msg = e.to_string();
    assert!(
        msg.starts_with("/nonexistent/c.toml: optics.aberrations.phase_map.file: /nonexistent/maps/w.fits: cannot read:"),
        "{msg}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// A surface map sampled at its own 280 samples across D on a 300 × 300 grid
/// (a camera-sampled retrieval) is resampled onto the 128-sample pupil grid:
/// for a bilinear surface a + b·x + c·y + d·x·y bilinear interpolation is
/// exact, so the phase added is 4π s/λ0 at the pupil samples to 1e-12.
#[test]
fn a_map_at_its_own_sampling_is_resampled() {
    let dir = scratch("resampled");
    let s_nm = |x: f64, y: f64| 1.5 + 20.0 * x + 8.0 * y - 14.0 * x * y;
    write_map(
        &dir.join("maps/s.fits"),
        &Grid::centered(300, 1.0 / 280.0).map(s_nm),
    );
    let keys = "[optics.aberrations.phase_map]\nfile = \"maps/s.fits\"\nunit = \"surface_nm\"\n\
                samples_across_d = 280.0\n";
    let cfg = load_with(&dir, keys).unwrap();
    let mut psd_free = cfg.optics.clone();
    psd_free.aberrations.surfaces.clear();
    psd_free.aberrations.amplitude = None;
    let ab = Aberrations::generate(&psd_free).unwrap();
    let want = Grid::pupil(128).map(s_nm) * (4.0 * PI / cfg.optics.lambda0_nm);
    let err = max_abs(&(&ab.phase_rad - &want));
    assert!(err < 1e-12 * max_abs(&want), "{err}");
    assert_eq!(max_abs(&ab.amplitude), 0.0);
    let _ = std::fs::remove_dir_all(&dir);
}

/// A phase in rad at another wavelength is the same path difference: 1 rad
/// at 2λ0 is ½ rad at λ0.
#[test]
fn a_phase_in_rad_is_scaled_from_its_wavelength() {
    let dir = scratch("rad");
    let phi = Grid::pupil(128).map(|x, y| x + 2.0 * y);
    write_map(&dir.join("maps/p.fits"), &phi);
    let keys = "[optics.aberrations.phase_map]\nfile = \"maps/p.fits\"\nunit = \"rad\"\n\
                wavelength_nm = 1270.0\n";
    let mut cfg = load_with(&dir, keys).unwrap();
    cfg.optics.aberrations.surfaces.clear();
    cfg.optics.aberrations.amplitude = None;
    let ab = Aberrations::generate(&cfg.optics).unwrap();
    let err = max_abs(&(&ab.phase_rad - &phi * 2.0));
    assert!(err < 1e-15, "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// `[plant.extra_aberrations]` changes the truth only: the truth bench is
/// the model's maps plus the extra map (SMF NI equal to 1e-12 relative to a
/// bench built from the summed maps), and the model is the shipped one.
#[test]
fn the_plant_extra_maps_are_added_on_the_truth_only() {
    let dir = scratch("plant");
    let w_nm = Grid::pupil(128).map(|x, y| 4.0 * x * y - 2.0 * y);
    write_map(&dir.join("maps/extra.fits"), &w_nm);
    // `[plant]` is a table of the shipped file: its sub-table goes at the end.
    let keys = "[plant.extra_aberrations.phase_map]\nfile = \"maps/extra.fits\"\n\
                unit = \"wavefront_nm\"\n";
    let cfg = load_with(&dir, keys).unwrap();
    let base = Config::from_toml(&shipped(), "hcst-t.toml").unwrap();
    assert_eq!(cfg.optics, base.optics);
    let band = Band::mono(cfg.optics.lambda0_nm);
    let truth = cfg.plant.truth_bench(&cfg.optics, &band).unwrap();
    let tp = cfg.plant.truth_params(&cfg.optics);
    let summed = Aberrations::generate(&tp).unwrap().plus(&Aberrations {
        phase_rad: &w_nm * (2.0 * PI / cfg.optics.lambda0_nm),
        amplitude: DMatrix::zeros(128, 128),
    });
    let reference = Bench::with_aberrations(&tp, &band, &summed).unwrap();
    let untouched = base.plant.truth_bench(&base.optics, &band).unwrap();
    let flat = DMatrix::zeros(128, 128);
    let ni = |b: &Bench| b.normalized_intensities(0, &b.propagate(0, &flat)).smf[0];
    let (t, r, u) = (ni(&truth), ni(&reference), ni(&untouched));
    assert!((t - r).abs() <= 1e-12 * r, "{t} vs {r}");
    // The extra map moves the truth (by 4e-4 of its NI, far beyond 1e-12).
    assert!((t - u).abs() > 1e-4 * u, "{t} vs {u}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Each bad map file or key is refused naming the configuration, the key,
/// the file and the reason.
#[test]
fn bad_maps_are_refused_naming_the_file_and_the_reason() {
    let dir = scratch("bad");
    let cfg_path = dir.join("config.toml");
    let file = |name: &str| dir.join("maps").join(name).display().to_string();
    write_map(&dir.join("maps/ok.fits"), &DMatrix::zeros(128, 128));
    write_map(&dir.join("maps/oblong.fits"), &DMatrix::zeros(128, 64));
    write_map(&dir.join("maps/small.fits"), &DMatrix::zeros(64, 64));
    let mut nan = DMatrix::zeros(128, 128);
    nan[(7, 9)] = f64::NAN;
    write_map(&dir.join("maps/nan.fits"), &nan);
    write_map(
        &dir.join("maps/negative.fits"),
        &DMatrix::from_element(128, 128, -2.0),
    );
    std::fs::write(dir.join("maps/text.fits"), "not a FITS file").unwrap();
    std::fs::create_dir_all(dir.join("maps/dir.fits")).unwrap();
    let phase = |f: &str, more: &str| {
        format!("[optics.aberrations.phase_map]\nfile = \"maps/{f}\"\nunit = \"rad\"\n{more}")
    };
    let cases: Vec<(String, &str, String)> = vec![
        (
            phase("absent.fits", ""),
            "optics.aberrations.phase_map.file",
            format!("{}: cannot read: No such file", file("absent.fits")),
        ),
        (
            phase("dir.fits", ""),
            "optics.aberrations.phase_map.file",
            format!("{}: cannot read: not a regular file", file("dir.fits")),
        ),
        (
            phase("text.fits", ""),
            "optics.aberrations.phase_map.file",
            format!("{}: invalid FITS at byte 0", file("text.fits")),
        ),
        (
            phase("oblong.fits", ""),
            "optics.aberrations.phase_map.file",
            format!(
                "{}: the map is 64×128 (width×height); it must be square",
                file("oblong.fits")
            ),
        ),
        (
            phase("small.fits", ""),
            "optics.aberrations.phase_map.file",
            format!(
                "{}: the map is 64×64 but optics.pupil_samples is 128",
                file("small.fits")
            ),
        ),
        (
            phase("small.fits", "samples_across_d = 80.0\n"),
            "optics.aberrations.phase_map.samples_across_d",
            format!(
                "{}: the map's 64 samples at 80 across D span 0.8 D",
                file("small.fits")
            ),
        ),
        (
            phase("nan.fits", ""),
            "optics.aberrations.phase_map.file",
            format!("{}: pixel (x 9, y 7) is NaN", file("nan.fits")),
        ),
        (
            "[optics.aberrations.phase_map]\nfile = \"maps/ok.fits\"\nunit = \"furlong\"\n".into(),
            "optics.aberrations.phase_map.unit",
            "unknown variant `furlong`".into(),
        ),
        (
            "[optics.aberrations.phase_map]\nfile = \"maps/ok.fits\"\n".into(),
            "optics.aberrations.phase_map.unit",
            "missing field `unit`".into(),
        ),
        (
            "[optics.aberrations.phase_map]\nfile = \"maps/ok.fits\"\nunit = \"surface_nm\"\n\
             wavelength_nm = 800.0\n"
                .into(),
            "optics.aberrations.phase_map.wavelength_nm",
            "only a phase in rad".into(),
        ),
        (
            "[optics.aberrations.amplitude_map]\nfile = \"maps/negative.fits\"\n".into(),
            "optics.aberrations.amplitude_map.file",
            format!(
                "{}: pixel (x 0, y 0) is -2, below -1",
                file("negative.fits")
            ),
        ),
        (
            "[plant.extra_aberrations.amplitude_map]\nfile = \"maps/small.fits\"\n".into(),
            "plant.extra_aberrations.amplitude_map.file",
            format!("{}: the map is 64×64", file("small.fits")),
        ),
        (
            "[plant.aberrations.phase_map]\nfile = \"maps/absent.fits\"\nunit = \"rad\"\n".into(),
            "plant.aberrations.phase_map.file",
            format!("{}: cannot read", file("absent.fits")),
        ),
    ];
    for (keys, key, reason) in cases {
        let e = load_with(&dir, &keys).unwrap_err();
        let msg = e.to_string();
        assert_eq!(e.key(), key, "{msg}");
        assert!(
            msg.starts_with(&format!("{}: {key}: ", cfg_path.display())),
            "{msg}"
        );
        assert!(msg.contains(&reason), "`{msg}` lacks `{reason}`");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
