//! `efcctl simulate` end to end on the shipped HCST-T configuration.

use std::path::{Path, PathBuf};
use std::process::Command;

fn efcctl() -> Command {
    Command::new(env!("CARGO_BIN_EXE_efcctl"))
}

fn cfg() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("config/hcst-t.toml")
}

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("efc-sim-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

/// The largest relative spread of (NI(r) − NI(0))/r² over the
/// displacements of one direction (measured: 1.7e-3 to 2.9e-2, largest
/// across the fiber's radial direction where a is smallest).
const QUAD_SPREAD: f64 = 0.1;
/// a(0°)/a(90°): RESULTS.md's tip-tilt table, 7.1e-8 – 7.2e-8 along x over
/// 4.0e-9 – 4.3e-9 along y at 1 % λ0/D (16.5 – 18.0); the test allows 10 %.
const RADIAL_OVER_ACROSS: f64 = 17.0;

fn column(csv: &str, name: &str) -> Vec<f64> {
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let i = header
        .iter()
        .position(|h| *h == name)
        .unwrap_or_else(|| panic!("no column {name}"));
    lines
        .map(|l| l.split(',').nth(i).unwrap().parse().unwrap())
        .collect()
}

/// The shipped config without the lab's limits (`[plant]` vortex_leakage
/// and opposite_polarization 0, which floor a one-polarization model at
/// ≈ 7e-7), written into `dir`.
fn cfg_without_limits(dir: &Path) -> PathBuf {
    let text = std::fs::read_to_string(cfg()).unwrap();
    let (leak, pol) = (
        "vortex_leakage = 0.0015\n",
        "opposite_polarization = 0.005\n",
    );
    assert!(text.contains(leak) && text.contains(pol));
    let text = text
        .replace(leak, "vortex_leakage = 0.0\n")
        .replace(pol, "opposite_polarization = 0.0\n");
    std::fs::create_dir_all(dir).unwrap();
    let path = dir.join("hcst-t-without-limits.toml");
    std::fs::write(&path, text).unwrap();
    path
}

/// The default (noisy, mismatched) plant without the lab's limits: fiber
/// EFC with pairwise probing lowers the SMF NI by more than 1e5× in 4
/// iterations (measured 4.0e5×: 1.37e-4 → 3.4e-10, where the shipped
/// photodiode noise stalls it), the run directory has every product, and
/// the pixel-aperture NI, which fiber EFC does not dig, stays more than
/// 1e5× above the SMF NI (measured 5.2e5×).
#[test]
fn closed_loop_writes_products_and_converges() {
    let out = scratch("loop");
    let config = cfg_without_limits(&scratch("loop-config"));
    let st = efcctl()
        .args([
            "simulate",
            "--config",
            config.to_str().unwrap(),
            "--iterations",
            "4",
            "--out",
            out.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(
        st.status.success(),
        "{}",
        String::from_utf8_lossy(&st.stderr)
    );
    for f in [
        "iterations.csv",
        "ni.png",
        "dm.png",
        "dm.fits",
        "psf_before.png",
        "psf_before.fits",
        "psf_after.png",
        "psf_after.fits",
        "config.toml",
    ] {
        assert!(out.join(f).is_file(), "{f} missing");
    }
    let csv = std::fs::read_to_string(out.join("iterations.csv")).unwrap();
    let smf = column(&csv, "smf_ni_f0");
    let pix = column(&csv, "pixel_aperture_ni_f0");
    assert_eq!(smf.len(), 5);
    assert!(smf[4] < smf[0] / 1e5, "SMF NI {smf:?}");
    assert!(
        pix[4] > 1e5 * smf[4],
        "pixel-aperture {pix:?} vs SMF {smf:?}"
    );
    // The DM map written is the one the loop left (nonzero, finite).
    let (dm, _) = efc_io::fits::read(&out.join("dm.fits")).unwrap();
    assert!(dm.data.iter().all(|v| v.is_finite()) && dm.data.iter().any(|v| v.abs() > 1e-3));
    std::fs::remove_dir_all(&out).unwrap();
    std::fs::remove_dir_all(config.parent().unwrap()).unwrap();
}

#[test]
fn tiptilt_study_writes_eight_directions() {
    let out = scratch("tiptilt");
    let st = efcctl()
        .args([
            "simulate",
            "tiptilt",
            "--config",
            cfg().to_str().unwrap(),
            "--ideal-plant",
            "--estimator",
            "perfect",
            "--iterations",
            "4",
            "--out",
            out.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(
        st.status.success(),
        "{}",
        String::from_utf8_lossy(&st.stderr)
    );
    let csv = std::fs::read_to_string(out.join("tiptilt.csv")).unwrap();
    assert_eq!(csv.lines().count(), 1 + 8 * 11);
    assert!(out.join("tiptilt.png").is_file());
    // The content (paper §5.1, Fig. 5; RESULTS.md): at λ0 the null is
    // quadratic in the displacement r, NI(r) = NI(0) + a_d r², a_d
    // depending on the direction d, largest along the fiber's radial
    // direction (x) and smallest across it (y).
    let dirs = column(&csv, "direction_deg");
    let offs = column(&csv, "offset_lam0_d");
    let ni = column(&csv, "smf_ni_635.0nm");
    let mut a = Vec::new();
    for d in 0..8 {
        let rows: Vec<usize> = (0..dirs.len())
            .filter(|&i| dirs[i] == (d * 45) as f64)
            .collect();
        assert_eq!(rows.len(), 11, "direction {}", d * 45);
        let null = ni[rows[0]];
        assert_eq!(offs[rows[0]], 0.0);
        // Every direction starts from the same null.
        assert_eq!(null, ni[0], "direction {}: null {null:e}", d * 45);
        // a_d from each displacement ≥ 0.2 % λ0/D: equal within QUAD_SPREAD.
        let k: Vec<f64> = rows[2..]
            .iter()
            .map(|&i| (ni[i] - null) / (offs[i] * offs[i]))
            .collect();
        let (lo, hi) = k
            .iter()
            .fold((f64::INFINITY, 0.0f64), |(l, h), v| (l.min(*v), h.max(*v)));
        eprintln!(
            "direction {}: null {null:e}, a {lo:e} .. {hi:e} ({:.2e})",
            d * 45,
            hi / lo - 1.0
        );
        assert!(
            lo > 0.0 && hi / lo - 1.0 <= QUAD_SPREAD,
            "direction {}: NI − null over r² from {lo:e} to {hi:e}: not quadratic",
            d * 45
        );
        a.push(hi);
    }
    // Directions: x (0°, 180°) the steepest, y (90°, 270°) the flattest,
    // mirror-symmetric pairs alike.
    eprintln!("a per direction {a:?}");
    let (x, y, diag) = (a[0], a[2], a[1]);
    assert!(
        (x / y - RADIAL_OVER_ACROSS).abs() <= 0.1 * RADIAL_OVER_ACROSS,
        "x over y {:.2}, measured {RADIAL_OVER_ACROSS}",
        x / y
    );
    assert!(y < diag && diag < x, "x {x:e}, diagonal {diag:e}, y {y:e}");
    for (i, j) in [(0, 4), (2, 6), (1, 7), (3, 5)] {
        assert!(
            (a[i] / a[j] - 1.0).abs() <= 0.1,
            "directions {} and {}: {:e} vs {:e}",
            i * 45,
            j * 45,
            a[i],
            a[j]
        );
    }
    std::fs::remove_dir_all(&out).unwrap();
}

#[test]
fn bad_arguments_exit_2() {
    let out = scratch("bad");
    let text = std::fs::read_to_string(cfg())
        .unwrap()
        .replace("gain = 1.0", "gain = 0.0");
    std::fs::create_dir_all(&out).unwrap();
    let bad = out.join("bad.toml");
    std::fs::write(&bad, text).unwrap();
    let st = efcctl()
        .args([
            "simulate",
            "--config",
            bad.to_str().unwrap(),
            "--out",
            out.join("run").to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert_eq!(st.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&st.stderr).contains("control.gain"));
    std::fs::remove_dir_all(&out).unwrap();
}
