//! Measured aberration maps: a lab's phase-retrieval maps, named by
//! `[optics.aberrations]` (`phase_map`, `amplitude_map`) and read from FITS
//! files by efc-config (this crate reads no file: a map arrives as its
//! pixels, [`LoadedMap`]), checked and resampled onto the pupil grid.
//!
//! **Pixels.** Matrix row `r`, column `c` is the FITS image's row `r` (its
//! first row is the smallest y) and column `c` (NAXIS1, x). A phase map's
//! `unit` says what a pixel is ([`PhaseUnit`]); it becomes the phase [rad]
//! at λ0 that the bench scales as λ0/λ. An amplitude map holds the
//! fractional amplitude error a of E = A (1 + a) e^{iφ} (≥ −1).
//!
//! **Sampling.** Without `samples_across_d` a map must be on the pupil grid
//! itself: `pupil_samples` × `pupil_samples`, used as it is. With it (the map's
//! own samples per pupil diameter D, e.g. a camera-sampled retrieval), the
//! map is resampled by bilinear interpolation: both grids are cell-centred
//! about the optical axis, so pupil sample j (x = (j − (n−1)/2)/n D) falls on
//! the map's fractional index k = (j − (n−1)/2)·s/n + (N−1)/2 for an N × N map
//! of s samples across D. The map must span the pupil (N/s ≥ 1); a pupil
//! sample beyond the map's outermost sample centres (within half a map
//! sample of its edge) takes the edge value (the index is clamped to
//! [0, N−1]). Bilinear interpolation reproduces any map of the form
//! a + b·x + c·y + d·x·y exactly; a map finer than the pupil grid is point-
//! sampled by it (no area averaging), so smooth such a map to the pupil
//! sampling first.

use nalgebra::DMatrix;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;
use std::sync::Arc;

use crate::params::ParamError;

/// What a phase map's pixels are (`unit` of `phase_map`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PhaseUnit {
    /// Wavefront phase [rad] at `wavelength_nm` (default `optics.lambda0_nm`);
    /// the phase at λ0 is v·λ/λ0 (the unit of `efcctl model --save-dir`'s
    /// `aberration_phase.fits`).
    Rad,
    /// Wavefront error (optical path difference) [nm]: φ(λ0) = 2π w/λ0.
    WavefrontNm,
    /// Wavefront error (optical path difference) [m]: φ(λ0) = 2π w/λ0.
    WavefrontM,
    /// Surface height of a reflective optic at normal incidence [nm]:
    /// φ(λ0) = 4π s/λ0, as `[[optics.aberrations.surfaces]]`.
    SurfaceNm,
    /// Surface height of a reflective optic at normal incidence [m]:
    /// φ(λ0) = 4π s/λ0.
    SurfaceM,
}

impl PhaseUnit {
    /// The factor [rad per pixel unit] from a pixel to the phase at
    /// `lambda0_nm` [nm], for a phase in rad given at `wavelength_nm` [nm].
    pub fn to_rad_at_lambda0(self, lambda0_nm: f64, wavelength_nm: Option<f64>) -> f64 {
        let tau = 2.0 * std::f64::consts::PI;
        let lam0_m = lambda0_nm * 1e-9;
        match self {
            PhaseUnit::Rad => wavelength_nm.unwrap_or(lambda0_nm) / lambda0_nm,
            PhaseUnit::WavefrontNm => tau * 1e-9 / lam0_m,
            PhaseUnit::WavefrontM => tau / lam0_m,
            PhaseUnit::SurfaceNm => 2.0 * tau * 1e-9 / lam0_m,
            PhaseUnit::SurfaceM => 2.0 * tau / lam0_m,
        }
    }
}

/// A map's pixels as read from its file, and the path they were read from
/// (the file key resolved against the configuration's directory). Not a
/// key of the configuration: efc-config fills it in when it loads one.
#[derive(Clone, PartialEq)]
pub struct LoadedMap {
    /// The file read.
    pub path: PathBuf,
    /// Its pixels (row 0 = the FITS image's first row, the smallest y).
    pub pixels: Arc<DMatrix<f64>>,
}

impl std::fmt::Debug for LoadedMap {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "LoadedMap({}, {}×{})",
            self.path.display(),
            self.pixels.ncols(),
            self.pixels.nrows()
        )
    }
}

/// A measured phase map (`phase_map = { file = "...", unit = "..." }`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PhaseMapFile {
    /// The FITS file (a 2-D image); a relative path is relative to the
    /// configuration file's directory (the daemons' `--config-dir`).
    pub file: PathBuf,
    /// What the pixels are.
    pub unit: PhaseUnit,
    /// Wavelength [nm] at which a phase in rad is given (only with
    /// `unit = "rad"`; default `optics.lambda0_nm`).
    #[serde(default)]
    pub wavelength_nm: Option<f64>,
    /// The map's samples across the pupil diameter D (absent: the map is
    /// on the pupil grid, `pupil_samples` across). See the module doc.
    #[serde(default)]
    pub samples_across_d: Option<f64>,
    /// The pixels, once read (not a key).
    #[serde(skip)]
    pub loaded: Option<LoadedMap>,
}

/// A measured fractional amplitude map a, E = A (1 + a) e^{iφ}
/// (`amplitude_map = { file = "..." }`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AmplitudeMapFile {
    /// The FITS file (a 2-D image); a relative path is relative to the
    /// configuration file's directory (the daemons' `--config-dir`).
    pub file: PathBuf,
    /// The map's samples across the pupil diameter D (absent: the map is
    /// on the pupil grid, `pupil_samples` across). See the module doc.
    #[serde(default)]
    pub samples_across_d: Option<f64>,
    /// The pixels, once read (not a key).
    #[serde(skip)]
    pub loaded: Option<LoadedMap>,
}

/// Fewest samples a map may have across.
pub const MIN_MAP_SAMPLES: usize = 2;

/// The pixels of a map under `key` (its file's key is `<key>.file`), or why
/// there are none: it was not read.
fn pixels<'a>(
    key: &str,
    file: &std::path::Path,
    loaded: &'a Option<LoadedMap>,
) -> Result<&'a LoadedMap, ParamError> {
    loaded.as_ref().ok_or_else(|| {
        ParamError::new(
            format!("{key}.file"),
            format!(
                "{}: not read (efc-config's Config::load reads the map files)",
                file.display()
            ),
        )
    })
}

/// Checks the map under `key` for a pupil grid of `n` samples: read, square,
/// at least [`MIN_MAP_SAMPLES`] across, finite, values at least `min`; and
/// its sampling (`samples_across_d`: absent, the map is n × n; present, in
/// [2, 100000] and the map spans D). Errors name the file.
fn check_map(
    key: &str,
    file: &std::path::Path,
    loaded: &Option<LoadedMap>,
    samples_across_d: Option<f64>,
    n: usize,
    min: f64,
) -> Result<(), ParamError> {
    let map = pixels(key, file, loaded)?;
    let path = map.path.display();
    let bad = |reason: String| ParamError::new(format!("{key}.file"), format!("{path}: {reason}"));
    let m = &map.pixels;
    let (w, h) = (m.ncols(), m.nrows());
    if w != h {
        return Err(bad(format!(
            "the map is {w}×{h} (width×height); it must be square"
        )));
    }
    if w < MIN_MAP_SAMPLES {
        return Err(bad(format!(
            "the map is {w}×{h}; it needs at least {MIN_MAP_SAMPLES}×{MIN_MAP_SAMPLES} samples"
        )));
    }
    // Column-major storage: k = col·h + row.
    if let Some(k) = m.iter().position(|v| !v.is_finite()) {
        return Err(bad(format!(
            "pixel (x {}, y {}) is {} (0-based column and row from the FITS image's first); \
             every pixel must be finite (use 0 outside the pupil)",
            k / h,
            k % h,
            m[k]
        )));
    }
    if let Some(k) = m.iter().position(|v| *v < min) {
        return Err(bad(format!(
            "pixel (x {}, y {}) is {}, below {min} (the field's amplitude 1 + a would be negative)",
            k / h,
            k % h,
            m[k]
        )));
    }
    match samples_across_d {
        None if w != n => Err(bad(format!(
            "the map is {w}×{w} but optics.pupil_samples is {n}: sample it on the pupil grid \
             ({n}×{n} cell-centred samples spanning D) or give {key}.samples_across_d to \
             resample it"
        ))),
        None => Ok(()),
        Some(s) if !(s.is_finite() && (2.0..=1e5).contains(&s)) => Err(ParamError::new(
            format!("{key}.samples_across_d"),
            format!("must be in [2, 100000] samples across D, got {s}"),
        )),
        Some(s) if (w as f64) < s * (1.0 - 1e-9) => Err(ParamError::new(
            format!("{key}.samples_across_d"),
            format!(
                "{path}: the map's {w} samples at {s} across D span {} D: it must span the \
                 pupil (at least {s} samples across)",
                w as f64 / s
            ),
        )),
        Some(_) => Ok(()),
    }
}

impl PhaseMapFile {
    /// Checks the map (keys relative to the map's table `key`) for a pupil
    /// grid of `n` samples; see the module doc.
    pub fn validate(&self, key: &str, n: usize) -> Result<(), ParamError> {
        if let Some(l) = self.wavelength_nm {
            if self.unit != PhaseUnit::Rad {
                return Err(ParamError::new(
                    format!("{key}.wavelength_nm"),
                    "only a phase in rad (unit = \"rad\") has a wavelength",
                ));
            }
            if !(l.is_finite() && (100.0..=20_000.0).contains(&l)) {
                return Err(ParamError::new(
                    format!("{key}.wavelength_nm"),
                    format!("must be a wavelength in [100, 20000] nm, got {l}"),
                ));
            }
        }
        check_map(
            key,
            &self.file,
            &self.loaded,
            self.samples_across_d,
            n,
            f64::NEG_INFINITY,
        )
    }

    /// The phase [rad] at `lambda0_nm` [nm] on a pupil grid of `n` samples
    /// (`key` names the map in the error if it was not read).
    pub fn phase_rad(
        &self,
        key: &str,
        n: usize,
        lambda0_nm: f64,
    ) -> Result<DMatrix<f64>, ParamError> {
        let map = pixels(key, &self.file, &self.loaded)?;
        let k = self.unit.to_rad_at_lambda0(lambda0_nm, self.wavelength_nm);
        Ok(on_pupil_grid(&map.pixels, self.samples_across_d, n) * k)
    }
}

impl AmplitudeMapFile {
    /// Checks the map (keys relative to the map's table `key`) for a pupil
    /// grid of `n` samples; see the module doc.
    pub fn validate(&self, key: &str, n: usize) -> Result<(), ParamError> {
        check_map(
            key,
            &self.file,
            &self.loaded,
            self.samples_across_d,
            n,
            -1.0,
        )
    }

    /// The fractional amplitude a on a pupil grid of `n` samples (`key`
    /// names the map in the error if it was not read).
    pub fn amplitude(&self, key: &str, n: usize) -> Result<DMatrix<f64>, ParamError> {
        let map = pixels(key, &self.file, &self.loaded)?;
        Ok(on_pupil_grid(&map.pixels, self.samples_across_d, n))
    }
}

/// `map` on the pupil grid of `n` samples: as it is without
/// `samples_across_d`, else resampled ([`resample_bilinear`]).
fn on_pupil_grid(map: &DMatrix<f64>, samples_across_d: Option<f64>, n: usize) -> DMatrix<f64> {
    match samples_across_d {
        None => map.clone(),
        Some(s) => resample_bilinear(map, s, n),
    }
}

/// The square `map` of `samples_across_d` samples across D resampled by
/// bilinear interpolation onto the pupil grid of `n` samples, with the
/// index clamped to the map's extent (see the module doc). A map of one
/// sample across is constant.
pub fn resample_bilinear(map: &DMatrix<f64>, samples_across_d: f64, n: usize) -> DMatrix<f64> {
    let m = map.nrows().min(map.ncols());
    if m < 2 {
        let v = map.iter().next().copied().unwrap_or(0.0);
        return DMatrix::from_element(n, n, v);
    }
    let ratio = samples_across_d / n as f64;
    let (c_pupil, c_map) = ((n as f64 - 1.0) / 2.0, (m as f64 - 1.0) / 2.0);
    // Per pupil index: the map's lower index and the weight of the upper one.
    let at: Vec<(usize, f64)> = (0..n)
        .map(|j| {
            let k = ((j as f64 - c_pupil) * ratio + c_map).clamp(0.0, (m - 1) as f64);
            let lo = (k.floor() as usize).min(m - 2);
            (lo, k - lo as f64)
        })
        .collect();
    DMatrix::from_fn(n, n, |i, j| {
        let ((r, fr), (c, fc)) = (at[i], at[j]);
        let row = |r: usize| map[(r, c)] * (1.0 - fc) + map[(r, c + 1)] * fc;
        row(r) * (1.0 - fr) + row(r + 1) * fr
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grid::Grid;

    fn loaded(m: DMatrix<f64>) -> Option<LoadedMap> {
        Some(LoadedMap {
            path: "m.fits".into(),
            pixels: Arc::new(m),
        })
    }

    /// A bilinear map a + b·x + c·y + d·x·y sampled on an N-sample map of s
    /// across D is reproduced exactly on the pupil grid (here within 1e-12
    /// of its amplitude, round-off), finer and coarser than the pupil grid.
    #[test]
    fn a_bilinear_map_is_resampled_exactly() {
        let f = |x: f64, y: f64| 0.3 + 1.7 * x - 0.9 * y + 2.5 * x * y;
        for (big_n, s) in [(300usize, 250.0), (40, 33.0), (64, 64.0)] {
            let map = Grid::centered(big_n, 1.0 / s).map(f);
            let n = 64;
            let out = resample_bilinear(&map, s, n);
            let want = Grid::pupil(n).map(f);
            let err = (&out - &want).abs().max();
            assert!(err < 1e-12, "N {big_n}, s {s}: {err}");
        }
    }

    /// On the pupil grid's own sampling the resampling is the identity, bit
    /// for bit.
    #[test]
    fn the_pupil_sampling_is_the_identity() {
        let map = DMatrix::from_fn(32, 32, |i, j| ((i * 7 + j * 13) % 11) as f64 - 5.0);
        assert_eq!(resample_bilinear(&map, 32.0, 32), map);
    }

    /// A quadratic x² is interpolated within the bilinear bound h²/4 (h the
    /// map's spacing; |f''| = 2, error ≤ h²·|f''|/8 per axis).
    #[test]
    fn a_curved_map_is_within_the_interpolation_bound() {
        let f = |x: f64, _y: f64| x * x;
        let s = 20.0;
        let map = Grid::centered(22, 1.0 / s).map(f);
        let out = resample_bilinear(&map, s, 64);
        let want = Grid::pupil(64).map(f);
        let h = 1.0 / s;
        let err = (&out - &want).abs().max();
        assert!(err <= h * h / 4.0 + 1e-15 && err > 0.0, "{err}");
    }

    /// Beyond the map's outermost sample centres the edge value holds.
    #[test]
    fn the_edge_value_extends_past_the_outermost_samples() {
        // A map spanning exactly D at 4 samples: centres at ±0.375 D.
        let map = DMatrix::from_fn(4, 4, |_, j| j as f64);
        let out = resample_bilinear(&map, 4.0, 16);
        // Pupil column 0 is at x = −15/32 D, beyond the map's −0.375 D.
        assert_eq!(out[(5, 0)], 0.0);
        assert_eq!(out[(5, 15)], 3.0);
    }

    #[test]
    fn units_convert_to_the_phase_at_lambda0() {
        let pi = std::f64::consts::PI;
        let lam0 = 650.0;
        let k = |u: PhaseUnit| u.to_rad_at_lambda0(lam0, None);
        assert_eq!(k(PhaseUnit::Rad), 1.0);
        // 1 rad at 1300 nm is 2 rad at 650 nm (the same path difference).
        assert_eq!(PhaseUnit::Rad.to_rad_at_lambda0(lam0, Some(1300.0)), 2.0);
        // λ0 of wavefront is 2π; λ0/2 of surface is 2π.
        assert!((k(PhaseUnit::WavefrontNm) * 650.0 - 2.0 * pi).abs() < 1e-12);
        assert!((k(PhaseUnit::WavefrontM) * 650e-9 - 2.0 * pi).abs() < 1e-12);
        assert!((k(PhaseUnit::SurfaceNm) * 325.0 - 2.0 * pi).abs() < 1e-12);
        assert!((k(PhaseUnit::SurfaceM) * 325e-9 - 2.0 * pi).abs() < 1e-12);
    }

    /// Every bad map is refused naming its key, its file and the reason.
    #[test]
    fn bad_maps_are_refused_with_the_file_and_reason() {
        let phase = |m: Option<DMatrix<f64>>, s: Option<f64>| PhaseMapFile {
            file: "m.fits".into(),
            unit: PhaseUnit::Rad,
            wavelength_nm: None,
            samples_across_d: s,
            loaded: m.and_then(loaded),
        };
        let err = |p: PhaseMapFile| p.validate("phase_map", 16).unwrap_err();
        let cases = [
            (phase(None, None), "phase_map.file", "not read"),
            (
                phase(Some(DMatrix::zeros(16, 8)), None),
                "phase_map.file",
                "m.fits: the map is 8×16 (width×height); it must be square",
            ),
            (
                phase(Some(DMatrix::zeros(1, 1)), None),
                "phase_map.file",
                "at least 2×2",
            ),
            (
                phase(Some(DMatrix::zeros(8, 8)), None),
                "phase_map.file",
                "m.fits: the map is 8×8 but optics.pupil_samples is 16",
            ),
            (
                phase(
                    Some(DMatrix::from_fn(16, 16, |r, c| {
                        if (r, c) == (3, 5) { f64::NAN } else { 0.0 }
                    })),
                    None,
                ),
                "phase_map.file",
                "pixel (x 5, y 3) is NaN",
            ),
            (
                phase(Some(DMatrix::zeros(8, 8)), Some(10.0)),
                "phase_map.samples_across_d",
                "m.fits: the map's 8 samples at 10 across D span 0.8 D",
            ),
            (
                phase(Some(DMatrix::zeros(8, 8)), Some(0.5)),
                "phase_map.samples_across_d",
                "must be in [2, 100000]",
            ),
        ];
        for (p, key, reason) in cases {
            let e = err(p);
            assert_eq!(e.key, key, "{e}");
            assert!(e.reason.contains(reason), "{e}");
        }
        let mut p = phase(Some(DMatrix::zeros(16, 16)), None);
        p.validate("phase_map", 16).unwrap();
        p.wavelength_nm = Some(800.0);
        p.validate("phase_map", 16).unwrap();
        p.unit = PhaseUnit::SurfaceNm;
        let e = p.validate("phase_map", 16).unwrap_err();
        assert_eq!(e.key, "phase_map.wavelength_nm");
        let amp = AmplitudeMapFile {
            file: "m.fits".into(),
            samples_across_d: None,
            loaded: loaded(DMatrix::from_element(16, 16, -1.5)),
        };
        let e = amp.validate("amplitude_map", 16).unwrap_err();
        assert!(
            e.reason
                .contains("m.fits: pixel (x 0, y 0) is -1.5, below -1"),
            "{e}"
        );
    }
}
