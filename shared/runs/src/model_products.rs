//! The products of `efcctl model --save-dir`: each band's camera images in
//! normalized intensity, coronagraphic and not (`psf_coronagraphic_<band>`,
//! `psf_noncoronagraphic_<band>`, FITS and PNG with the fibers marked), and
//! the aberration maps (`aberration_phase.fits` [rad at λ0],
//! `aberration_amplitude.fits` [fraction]), which `efcctl model
//! --aberrations` reads back.

use crate::RunsError;
use crate::fits_meta::{FitsMeta, pupil_wcs};
use crate::maps::{card, write_fits};
use crate::products::psf_cards;
use efc_io::fits::CardValue;
use efc_optics::{Aberrations, Bench};
use efc_wfsc::model_report::{camera_ni, noncoronagraphic_ni};
use nalgebra::DMatrix;
use std::path::Path;

/// Writes into `dir` (created) the band-averaged camera images of `bench`
/// for DM surface `surface` [m], their names ending in `_<tag>`.
pub fn save_psfs(
    dir: &Path,
    bench: &Bench,
    tag: &str,
    surface: &DMatrix<f64>,
) -> Result<(), RunsError> {
    std::fs::create_dir_all(dir)
        .map_err(RunsError::io(format!("cannot create {}", dir.display())))?;
    let coro = camera_ni(bench, surface);
    let noncoro = noncoronagraphic_ni(bench, surface);
    let mut cards = psf_cards(bench);
    cards.extend(crate::products::meta(dir, bench).cards());
    for (name, img) in [
        ("psf_coronagraphic", &coro),
        ("psf_noncoronagraphic", &noncoro),
    ] {
        write_fits(&dir.join(format!("{name}_{tag}.fits")), img, &cards)?;
        let png = dir.join(format!("{name}_{tag}.png"));
        crate::products::psf_png(&png, bench, img, [-8.0, 0.0])?;
    }
    Ok(())
}

/// Writes the maps of `ab` into `dir` (which exists), with the reference
/// wavelength `lambda0_nm` [nm] and the unit in their headers.
pub fn save_aberrations(dir: &Path, ab: &Aberrations, lambda0_nm: f64) -> Result<(), RunsError> {
    let lam0 = card(
        "LAMBDA0",
        CardValue::Float(lambda0_nm),
        "reference wavelength [nm]",
    );
    let mut common = pupil_wcs(ab.phase_rad.nrows());
    let meta = FitsMeta::for_run(dir, lambda0_nm, Vec::new());
    common.extend(meta.cards().into_iter().filter(|c| c.key != "LAMBDA0"));
    let unit = card("BUNIT", CardValue::Str("rad".into()), "phase at LAMBDA0");
    let cards: Vec<_> = [lam0.clone(), unit]
        .into_iter()
        .chain(common.clone())
        .collect();
    write_fits(&dir.join("aberration_phase.fits"), &ab.phase_rad, &cards)?;
    let unit = card(
        "BUNIT",
        CardValue::Str(String::new()),
        "fraction: field = A (1 + a)",
    );
    let cards: Vec<_> = [lam0, unit].into_iter().chain(common).collect();
    write_fits(
        &dir.join("aberration_amplitude.fits"),
        &ab.amplitude,
        &cards,
    )?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::maps::read_pupil_map;

    #[test]
    fn the_maps_are_read_back_as_written() {
        let dir = crate::scratch("model-products");
        let ab = Aberrations {
            phase_rad: DMatrix::from_fn(4, 4, |r, c| 0.01 * (r as f64 - c as f64)),
            amplitude: DMatrix::from_fn(4, 4, |r, c| 0.001 * (r * c) as f64),
        };
        save_aberrations(&dir, &ab, 650.0).unwrap();
        let phase = read_pupil_map(&dir.join("aberration_phase.fits"), "phase", 4).unwrap();
        let amp = read_pupil_map(&dir.join("aberration_amplitude.fits"), "amplitude", 4).unwrap();
        assert_eq!((phase, amp), (ab.phase_rad.clone(), ab.amplitude.clone()));
        let (_, cards) = efc_io::fits::read(&dir.join("aberration_phase.fits")).unwrap();
        assert!(cards.iter().any(|c| c.key == "LAMBDA0"));
        // A directory that cannot be written is named in the error.
        let e = save_aberrations(&dir.join("none"), &ab, 650.0).unwrap_err();
        assert!(e.to_string().contains("none"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
