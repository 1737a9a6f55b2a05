//! What every FITS product's header says besides its pixels: when the data
//! were taken and written, the iteration, the wavelengths, the exposure,
//! the efc version and the run's configuration digest; and the linear WCS
//! of the camera (λ0/D) and pupil (D) grids.

use efc_io::fits::{Card, CardValue};
use efc_io::fits_checksum::iso_utc;
use std::path::Path;
use std::time::{SystemTime, UNIX_EPOCH};

/// The Modified Julian Date of 1970-01-01T00:00:00 UTC [d].
const MJD_OF_UNIX_EPOCH: f64 = 40_587.0;

/// The provenance of one FITS product (see the module doc).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FitsMeta {
    /// When the data were taken (`DATE-OBS`, UTC); `None`: when written.
    pub date_obs: Option<SystemTime>,
    /// The EFC iteration whose state the data show (`ITERATN`; 0 before any
    /// correction); `None` for data of no iteration.
    pub iteration: Option<u64>,
    /// The reference wavelength λ0 [nm] (`LAMBDA0`); `None` if unknown.
    pub lambda0_nm: Option<f64>,
    /// The band's wavelengths [nm] (`NWAVE`, `WAVE1` … `WAVEn`).
    pub wavelengths_nm: Vec<f64>,
    /// The exposure time [s] (`EXPTIME`) where the data are an exposure.
    pub exptime_s: Option<f64>,
    /// The SHA-256 of the run's configuration, 64 hexadecimal digits
    /// (`CFGSHA`), as in the run directory's `config.sha256`.
    pub config_sha256: Option<String>,
}

impl FitsMeta {
    /// The metadata of a product of the run directory `dir`: its
    /// `config.sha256` (if present and well formed), λ0 `lambda0_nm` [nm]
    /// and the band's wavelengths `wavelengths_nm` [nm].
    pub fn for_run(dir: &Path, lambda0_nm: f64, wavelengths_nm: Vec<f64>) -> FitsMeta {
        let digest = std::fs::read_to_string(dir.join("config.sha256")).ok();
        let digest = digest.and_then(|s| s.split_whitespace().next().map(str::to_owned));
        let digest = digest.filter(|d| d.len() == 64 && d.bytes().all(|b| b.is_ascii_hexdigit()));
        FitsMeta {
            lambda0_nm: Some(lambda0_nm),
            wavelengths_nm,
            config_sha256: digest,
            ..FitsMeta::default()
        }
    }

    /// The same, at iteration `iteration`.
    pub fn at(&self, iteration: u64) -> FitsMeta {
        let iteration = Some(iteration);
        FitsMeta {
            iteration,
            ..self.clone()
        }
    }

    /// The header cards, `DATE` being now.
    pub fn cards(&self) -> Vec<Card> {
        let now = SystemTime::now();
        let mut c = vec![
            Card::new("DATE", s(&iso_utc(now)), "UTC date the file was written"),
            Card::new(
                "DATE-OBS",
                s(&iso_utc(self.date_obs.unwrap_or(now))),
                "UTC date the data were taken",
            ),
        ];
        let obs = self.date_obs.unwrap_or(now).duration_since(UNIX_EPOCH);
        let mjd = obs.map_or(0.0, |d| d.as_secs_f64()) / 86_400.0 + MJD_OF_UNIX_EPOCH;
        c.push(Card::new(
            "MJD-OBS",
            CardValue::Float(mjd),
            "DATE-OBS as MJD [d]",
        ));
        if let Some(t) = self.exptime_s {
            c.push(Card::new(
                "EXPTIME",
                CardValue::Float(t),
                "exposure time [s]",
            ));
        }
        if let Some(i) = self.iteration {
            let i = i64::try_from(i).unwrap_or(i64::MAX);
            c.push(Card::new("ITERATN", CardValue::Int(i), "EFC iteration"));
        }
        if let Some(l) = self.lambda0_nm {
            let l = CardValue::Float(l);
            c.push(Card::new("LAMBDA0", l, "reference wavelength lambda0 [nm]"));
        }
        if !self.wavelengths_nm.is_empty() {
            let n = CardValue::Int(self.wavelengths_nm.len() as i64);
            c.push(Card::new("NWAVE", n, "wavelengths in the band"));
            for (i, &w) in self.wavelengths_nm.iter().enumerate().take(99) {
                let key = format!("WAVE{}", i + 1);
                c.push(Card::new(&key, CardValue::Float(w), "wavelength [nm]"));
            }
        }
        let version = s(env!("CARGO_PKG_VERSION"));
        c.push(Card::new("EFCVERS", version, "efc version"));
        if let Some(d) = &self.config_sha256 {
            c.push(Card::new("CFGSHA", s(d), "")); // 64 digits fill the card
        }
        c
    }
}

fn s(v: &str) -> CardValue {
    CardValue::Str(v.into())
}

/// The linear WCS of a square camera image of `n` pixels of
/// `pixels_per_lam0_d` per λ0/D, the optical axis at 0-based pixel (n/2, n/2):
/// world coordinates are offsets from the axis in λ0/D (dimensionless, so
/// `CUNIT` is empty).
pub fn camera_wcs(n: usize, pixels_per_lam0_d: f64) -> Vec<Card> {
    let axis = (n / 2 + 1) as f64; // 1-based
    linear_wcs(
        ["XOFFSET", "YOFFSET"],
        axis,
        1.0 / pixels_per_lam0_d,
        "lambda0/D",
    )
}

/// The linear WCS of the pupil grid of `n` × `n` cell-centred samples
/// spanning D: world coordinates in units of D from the pupil's centre.
pub fn pupil_wcs(n: usize) -> Vec<Card> {
    let centre = (n as f64 + 1.0) / 2.0; // 1-based
    linear_wcs(["PUPILX", "PUPILY"], centre, 1.0 / n.max(1) as f64, "D")
}

fn linear_wcs(ctype: [&str; 2], crpix: f64, cdelt: f64, unit: &str) -> Vec<Card> {
    let f = CardValue::Float;
    let mut c = vec![Card::new("WCSAXES", CardValue::Int(2), "linear WCS")];
    for (i, t) in ctype.iter().enumerate() {
        let k = |key: &str| format!("{key}{}", i + 1);
        c.extend([
            Card::new(&k("CTYPE"), s(t), &format!("offset [{unit}]")),
            Card::new(&k("CUNIT"), s(""), &format!("{unit} (dimensionless)")),
            Card::new(
                &k("CRPIX"),
                f(crpix),
                "reference pixel (1-based): the centre",
            ),
            Card::new(&k("CRVAL"), f(0.0), &format!("offset there [{unit}]")),
            Card::new(&k("CDELT"), f(cdelt), &format!("pixel pitch [{unit}]")),
        ]);
    }
    c
}

#[cfg(test)]
mod tests {
    use super::*;

    fn value<'a>(cards: &'a [Card], key: &str) -> &'a CardValue {
        &cards.iter().find(|c| c.key == key).unwrap().value
    }

    #[test]
    fn the_wcs_maps_the_centre_and_a_fiber() {
        // A fiber 3.25 λ0/D right of the axis, 4 pixels per λ0/D, n = 64:
        // 0-based pixel 32 + 13 = 45, i.e. 1-based 46.
        let c = camera_wcs(64, 4.0);
        let (CardValue::Float(crpix), CardValue::Float(cdelt)) =
            (value(&c, "CRPIX1"), value(&c, "CDELT1"))
        else {
            panic!("{c:?}")
        };
        assert_eq!((46.0 - crpix) * cdelt, 3.25);
        // The pupil grid: sample 0 is centred at −(n−1)/(2n) D.
        let p = pupil_wcs(8);
        let (CardValue::Float(crpix), CardValue::Float(cdelt)) =
            (value(&p, "CRPIX1"), value(&p, "CDELT1"))
        else {
            panic!("{p:?}")
        };
        assert!(((1.0 - crpix) * cdelt + 7.0 / 16.0).abs() < 1e-15);
    }

    #[test]
    fn a_run_directory_gives_its_digest() {
        let dir = crate::scratch("fits-meta");
        let d = "ab".repeat(32);
        std::fs::write(dir.join("config.sha256"), format!("{d}  config.toml\n")).unwrap();
        let m = FitsMeta::for_run(&dir, 650.0, vec![630.0, 650.0]).at(3);
        let cards = m.cards();
        let bytes = efc_io::fits::encode(
            &efc_io::Image::new(1, 1, vec![0.0]).unwrap(),
            efc_io::fits::Bitpix::F64,
            &cards,
        );
        assert!(bytes.is_ok(), "{bytes:?}"); // every card fits
        assert_eq!(value(&cards, "CFGSHA"), &CardValue::Str(d));
        assert_eq!(value(&cards, "ITERATN"), &CardValue::Int(3));
        assert_eq!(value(&cards, "WAVE2"), &CardValue::Float(650.0));
        std::fs::write(dir.join("config.sha256"), "not a digest").unwrap();
        assert_eq!(FitsMeta::for_run(&dir, 650.0, vec![]).config_sha256, None);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
