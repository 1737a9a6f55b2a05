//! The per-iteration run products, as FITS that astropy and ds9 read:
//!
//! * `dm_commands.fits` ([`dm_commands_fits`]): the primary HDU a cube of
//!   planes × n × n actuator heights [m] (`BUNIT = 'm'`; each plane the
//!   convention of `dm_command.fits`, which `efcctl flat --file` reads),
//!   plane 0 the start; the `ITERS` table gives each plane's iteration,
//!   `dm/applied` sequence number (−1: not a bus run's), SMF NI and MJD.
//! * `estimates.fits` ([`estimates_fits`]; of `efcctl simulate`,
//!   [`sim_estimates_fits`], with the truth's field too): an empty primary HDU with the
//!   provenance, the `ESTIMATES` table (one row per estimate: iteration,
//!   Re x̂ and Im x̂ of every element, wavelength-major, and the EKF's
//!   variances where sent) and, for a pixel-mode run, the image cubes `RE`
//!   and `IM` of the dark-hole field (planes estimates × wavelengths, NaN
//!   outside the dark hole) with the camera's WCS.
//! * `frames.fits` ([`frames_fits`]): a cube of the run's camera frames
//!   [ADU] and the `FRAMES` table of each frame's exposure, time,
//!   iteration and role.
//!
//! Every HDU has the provenance cards ([`FitsMeta`]), `CHECKSUM` and
//! `DATASUM`; the third axis of a cube is a plain plane index
//! (`CTYPE3 = 'PLANE'`, 0 for the first plane) whose iteration the table says.

use crate::RunsError;
use crate::fits_meta::FitsMeta;
use crate::traffic::{DmPlane, EstimateRow, FrameRow};
use efc_io::fits::{Bitpix, Card, CardValue};
use efc_io::fits_hdus::{Column, Cube, Hdu, HduData, write_hdus};
use std::path::Path;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

/// The per-iteration DM commands' file.
pub const DM_COMMANDS_FITS: &str = "dm_commands.fits";
/// The per-iteration estimates' file.
pub const ESTIMATES_FITS: &str = "estimates.fits";
/// The camera frames' file.
pub const FRAMES_FITS: &str = "frames.fits";

/// The MJD of 1970-01-01T00:00:00 UTC [d].
const MJD_OF_UNIX_EPOCH: f64 = 40_587.0;

fn mjd(t_unix_ns: u64) -> f64 {
    t_unix_ns as f64 / 86_400e9 + MJD_OF_UNIX_EPOCH
}

fn at(t_unix_ns: u64) -> SystemTime {
    UNIX_EPOCH + Duration::from_nanos(t_unix_ns)
}

fn i(v: u64) -> i64 {
    i64::try_from(v).unwrap_or(i64::MAX)
}

fn card(key: &str, v: CardValue, comment: &str) -> Card {
    Card::new(key, v, comment)
}

fn s(v: &str) -> CardValue {
    CardValue::Str(v.into())
}

/// The WCS of a cube: `two_d`'s (with `WCSAXES = 2`) and a third axis, the
/// plane index from 0.
pub fn cube_wcs(two_d: Vec<Card>) -> Vec<Card> {
    let f = CardValue::Float;
    let mut c: Vec<Card> = two_d.into_iter().filter(|c| c.key != "WCSAXES").collect();
    c.insert(0, card("WCSAXES", CardValue::Int(3), "linear WCS"));
    c.extend([
        card(
            "CTYPE3",
            s("PLANE"),
            "plane index; its iteration in the table",
        ),
        card("CUNIT3", s(""), ""),
        card("CRPIX3", f(1.0), "the first plane"),
        card("CRVAL3", f(0.0), "is plane 0"),
        card("CDELT3", f(1.0), ""),
    ]);
    c
}

/// The linear WCS of an n × n actuator grid, `act_across_pupil` pitches
/// spanning D, centred on the pupil: world coordinates in D.
pub fn actuator_wcs(n: usize, act_across_pupil: f64) -> Vec<Card> {
    let f = CardValue::Float;
    let centre = (n as f64 + 1.0) / 2.0; // 1-based
    let mut c = vec![card("WCSAXES", CardValue::Int(2), "linear WCS")];
    for (k, t) in ["PUPILX", "PUPILY"].iter().enumerate() {
        let key = |p: &str| format!("{p}{}", k + 1);
        c.extend([
            card(&key("CTYPE"), s(t), "actuator centre [D]"),
            card(&key("CUNIT"), s(""), "D (dimensionless)"),
            card(&key("CRPIX"), f(centre), "the array's centre (1-based)"),
            card(&key("CRVAL"), f(0.0), "the pupil's centre [D]"),
            card(
                &key("CDELT"),
                f(1.0 / act_across_pupil),
                "actuator pitch [D]",
            ),
        ]);
    }
    c
}

fn table(name: &str, rows: usize, columns: Vec<Column>, meta: &FitsMeta) -> Hdu {
    Hdu {
        name: name.into(),
        data: HduData::Table { rows, columns },
        cards: meta.cards(),
    }
}

/// Writes `dir/dm_commands.fits` of `planes` of an n×n DM (each plane's
/// heights n² [m]; a plane of another length is refused), the actuator
/// grid's WCS `wcs` (see [`actuator_wcs`]) and the provenance `meta`
/// (`DATE-OBS` the first plane's). Nothing is written without planes.
pub fn dm_commands_fits(
    dir: &Path,
    n: usize,
    planes: &[DmPlane],
    wcs: Vec<Card>,
    meta: &FitsMeta,
) -> Result<(), RunsError> {
    let Some(first) = planes.first() else {
        return Ok(());
    };
    if let Some(p) = planes.iter().find(|p| p.heights_m.len() != n * n) {
        return Err(RunsError::Input(format!(
            "{} DM heights at iteration {} for a {n}×{n} DM",
            p.heights_m.len(),
            p.iteration
        )));
    }
    let data = planes.iter().flat_map(|p| p.heights_m.iter().copied());
    let cube = Cube::new(n, n, planes.len(), data.collect())?;
    let meta = FitsMeta {
        date_obs: Some(at(first.t_unix_ns)),
        iteration: None,
        ..meta.clone()
    };
    let mut cards = vec![
        card("BUNIT", s("m"), "actuator heights"),
        card(
            "CONTENT",
            s("DM commands"),
            "a plane per iteration; see ITERS",
        ),
    ];
    cards.extend(cube_wcs(wcs));
    cards.extend(meta.cards());
    let rows = planes.len();
    let columns = vec![
        Column::int(
            "ITERATION",
            "",
            planes.iter().map(|p| i(p.iteration)).collect(),
        ),
        Column::int(
            "DM_SEQ",
            "",
            planes.iter().map(|p| p.applied_seq.map_or(-1, i)).collect(),
        ),
        Column::real("SMF_NI", "", 1, planes.iter().map(|p| p.ni_smf).collect()),
        Column::real(
            "MJD",
            "d",
            1,
            planes.iter().map(|p| mjd(p.t_unix_ns)).collect(),
        ),
    ];
    let hdus = [
        Hdu {
            name: String::new(),
            data: HduData::Image(cube, Bitpix::F64),
            cards,
        },
        table("ITERS", rows, columns, &meta),
    ];
    Ok(write_hdus(&dir.join(DM_COMMANDS_FITS), &hdus)?)
}

/// The dark hole of a pixel-mode run: the camera's side and the pixels
/// (row, column) of each wavelength's block of an estimate, in order.
#[derive(Debug, Clone, PartialEq)]
pub struct DarkHolePixels {
    /// The camera's side [px].
    pub n: usize,
    /// The pixels, in the estimate's order.
    pub pixels: Vec<(usize, usize)>,
    /// The camera's WCS (2-D, see [`crate::fits_meta::camera_wcs`]).
    pub wcs: Vec<Card>,
}

/// Writes `dir/estimates.fits` of `rows` (nothing without rows; all of the
/// first row's length `n`, others are left out and counted in `NSKIPPED`),
/// with the image cubes of the field on `dark_hole` when its pixels
/// (× the wavelengths) are the estimates' elements.
pub fn estimates_fits(
    dir: &Path,
    rows: &[EstimateRow],
    dark_hole: Option<&DarkHolePixels>,
    meta: &FitsMeta,
) -> Result<(), RunsError> {
    let Some(first) = rows.first() else {
        return Ok(());
    };
    let (n, cov) = (first.header.n as usize, first.header.has_covariance == 1);
    let width = if cov { 5 * n } else { 2 * n };
    let same = |r: &&EstimateRow| {
        r.header.n == first.header.n
            && (r.header.has_covariance == 1) == cov
            && r.values.len() == width
    };
    let kept: Vec<&EstimateRow> = rows.iter().filter(same).collect();
    let skipped = rows.len() - kept.len();
    let meta = FitsMeta {
        date_obs: Some(at(first.t_unix_ns)),
        ..meta.clone()
    };
    let ints = |f: &dyn Fn(&EstimateRow) -> u64| kept.iter().map(|r| i(f(r))).collect();
    let reals = |f: &dyn Fn(&EstimateRow) -> f64| kept.iter().map(|r| f(r)).collect();
    let part = |k: usize, stride: usize| -> Vec<f64> {
        kept.iter()
            .flat_map(|r| (0..n).map(move |e| r.values[stride * e + k]))
            .collect()
    };
    let mut columns = vec![
        Column::int("ITERATION", "", ints(&|r| r.header.iteration)),
        Column::int("SEQ", "", ints(&|r| r.header.seq)),
        Column::int("DM_SEQ", "", ints(&|r| r.header.dm_applied_seq)),
        Column::int("KIND", "", ints(&|r| u64::from(r.header.kind))),
        Column::int("NWAVE", "", ints(&|r| u64::from(r.header.n_wavelengths))),
        Column::real("CONDITION", "", 1, reals(&|r| r.header.condition)),
        Column::real("RESIDUAL", "", 1, reals(&|r| r.header.residual)),
        Column::real("MJD", "d", 1, reals(&|r| mjd(r.t_unix_ns))),
        Column::real("RE", "", n, part(0, 2)),
        Column::real("IM", "", n, part(1, 2)),
    ];
    if cov {
        let var = |k: usize| -> Vec<f64> {
            kept.iter()
                .flat_map(|r| (0..n).map(move |e| r.values[2 * n + 3 * e + k]))
                .collect()
        };
        columns.push(Column::real("VAR_RE", "", n, var(0)));
        columns.push(Column::real("VAR_IM", "", n, var(1)));
        columns.push(Column::real("COV_REIM", "", n, var(2)));
    }
    let mut hdus = estimates_hdus(kept.len(), skipped, columns, &meta);
    let waves = (first.header.n_wavelengths as usize).max(1);
    if let Some(dh) = dark_hole.filter(|d| !d.pixels.is_empty() && d.pixels.len() * waves == n) {
        for (name, k) in [("RE", 0), ("IM", 1)] {
            let mut data = vec![f64::NAN; kept.len() * waves * dh.n * dh.n];
            for (r, row) in kept.iter().enumerate() {
                for (e, &(y, x)) in dh.pixels.iter().cycle().take(n).enumerate() {
                    let plane = r * waves + e / dh.pixels.len();
                    if y < dh.n && x < dh.n {
                        data[(plane * dh.n + y) * dh.n + x] = row.values[2 * e + k];
                    }
                }
            }
            let cube = Cube::new(dh.n, dh.n, kept.len() * waves, data)?;
            let mut cards = vec![
                card("BUNIT", s(""), "model sqrt(power) units"),
                card(
                    "BTYPE",
                    s(if k == 0 { "Re E" } else { "Im E" }),
                    "estimated field",
                ),
                card(
                    "PLANES",
                    s("estimate-major"),
                    "plane = row * NWAVE + wavelength",
                ),
            ];
            cards.extend(cube_wcs(dh.wcs.clone()));
            cards.extend(meta.cards());
            hdus.push(Hdu {
                name: name.into(),
                data: HduData::Image(cube, Bitpix::F64),
                cards,
            });
        }
    }
    Ok(write_hdus(&dir.join(ESTIMATES_FITS), &hdus)?)
}

/// One in-process iteration's estimate (`efcctl simulate`): its
/// iteration, the estimate and the truth's field at its elements [model
/// √power], and the estimate's relative error.
#[derive(Debug, Clone, PartialEq)]
pub struct SimEstimate<'a> {
    /// The iteration.
    pub iteration: u64,
    /// The estimate x̂, every element.
    pub estimate: &'a [efc_optics::C64],
    /// The truth's x, the same elements.
    pub truth: &'a [efc_optics::C64],
    /// ‖x̂ − x‖ / ‖x‖ [fraction].
    pub error: f64,
}

/// Writes `dir/estimates.fits` of an in-process run's `rows` (nothing
/// without rows; rows of another length than the first's are left out and
/// counted in `NSKIPPED`): an empty primary HDU with the provenance `meta`
/// and the `ESTIMATES` table of each row's iteration, `RE` and `IM` of
/// the estimate, `TRUE_RE` and `TRUE_IM` of the truth (a simulation knows
/// it) and `ERROR`, the estimate's relative error.
pub fn sim_estimates_fits(
    dir: &Path,
    rows: &[SimEstimate<'_>],
    meta: &FitsMeta,
) -> Result<(), RunsError> {
    let Some(first) = rows.first() else {
        return Ok(());
    };
    let n = first.estimate.len();
    let kept: Vec<&SimEstimate<'_>> = rows
        .iter()
        .filter(|r| r.estimate.len() == n && r.truth.len() == n)
        .collect();
    let skipped = rows.len() - kept.len();
    let part = |f: &dyn Fn(&SimEstimate<'_>, usize) -> f64| -> Vec<f64> {
        kept.iter()
            .flat_map(|r| (0..n).map(move |e| f(r, e)))
            .collect()
    };
    let columns = vec![
        Column::int(
            "ITERATION",
            "",
            kept.iter().map(|r| i(r.iteration)).collect(),
        ),
        Column::real("RE", "", n, part(&|r, e| r.estimate[e].re)),
        Column::real("IM", "", n, part(&|r, e| r.estimate[e].im)),
        Column::real("TRUE_RE", "", n, part(&|r, e| r.truth[e].re)),
        Column::real("TRUE_IM", "", n, part(&|r, e| r.truth[e].im)),
        Column::real("ERROR", "", 1, kept.iter().map(|r| r.error).collect()),
    ];
    let hdus = estimates_hdus(kept.len(), skipped, columns, meta);
    Ok(write_hdus(&dir.join(ESTIMATES_FITS), &hdus)?)
}

/// The first two HDUs of `estimates.fits` (the bus runs' and
/// `simulate`'s): an empty primary with `CONTENT`, `NSKIPPED` (`skipped`
/// estimates of another length) and the provenance `meta`, and the
/// `ESTIMATES` table of `rows` rows of `columns`.
fn estimates_hdus(rows: usize, skipped: usize, columns: Vec<Column>, meta: &FitsMeta) -> Vec<Hdu> {
    let mut primary = vec![
        card("CONTENT", s("field estimates"), "see the ESTIMATES table"),
        card(
            "NSKIPPED",
            CardValue::Int(i(skipped as u64)),
            "estimates of another length",
        ),
    ];
    primary.extend(meta.cards());
    vec![
        Hdu {
            name: String::new(),
            data: HduData::Empty,
            cards: primary,
        },
        table("ESTIMATES", rows, columns, meta),
    ]
}

/// Writes `dir/frames.fits` of `frames` (nothing without frames; frames of
/// another size than the first's are left out and counted in
/// `NSKIPPED`), the camera's WCS `wcs` (2-D) and the provenance `meta`
/// (`DATE-OBS` the first frame's exposure, `EXPTIME` its exposure).
pub fn frames_fits(
    dir: &Path,
    frames: &[FrameRow],
    wcs: Vec<Card>,
    meta: &FitsMeta,
) -> Result<(), RunsError> {
    let Some(first) = frames.first() else {
        return Ok(());
    };
    let (w, h) = (first.header.width as usize, first.header.height as usize);
    let kept: Vec<&FrameRow> = frames
        .iter()
        .filter(|f| f.header.width == first.header.width && f.header.height == first.header.height)
        .filter(|f| f.pixels.len() == w * h)
        .collect();
    let skipped = frames.len() - kept.len();
    let data = kept
        .iter()
        .flat_map(|f| f.pixels.iter().map(|&v| f64::from(v)));
    let cube = Cube::new(w, h, kept.len(), data.collect())?;
    let meta = FitsMeta {
        date_obs: Some(at(first.t_unix_ns)),
        exptime_s: Some(first.header.exposure_s),
        iteration: None,
        ..meta.clone()
    };
    let mut cards = vec![
        card("BUNIT", s("adu"), "camera counts"),
        card(
            "CONTENT",
            s("camera frames"),
            "a plane per frame; see FRAMES",
        ),
        card(
            "NSKIPPED",
            CardValue::Int(i(skipped as u64)),
            "frames of another size",
        ),
    ];
    cards.extend(cube_wcs(wcs));
    cards.extend(meta.cards());
    let t0 = first.header.t_acq_ns;
    let opt = |v: Option<u64>| v.map_or(-1, i);
    let columns = vec![
        Column::int(
            "FRAME_SEQ",
            "",
            kept.iter().map(|f| i(f.header.frame_seq)).collect(),
        ),
        Column::int(
            "REQ_SEQ",
            "",
            kept.iter().map(|f| i(f.header.req_seq)).collect(),
        ),
        Column::int(
            "ITERATION",
            "",
            kept.iter().map(|f| opt(f.iteration)).collect(),
        ),
        Column::int(
            "ROLE",
            "",
            kept.iter()
                .map(|f| f.role.map_or(-1, |r| i64::from(r as u32)))
                .collect(),
        ),
        Column::int(
            "DM_SEQ",
            "",
            kept.iter().map(|f| i(f.header.dm_applied_seq)).collect(),
        ),
        Column::real(
            "EXPTIME",
            "s",
            1,
            kept.iter().map(|f| f.header.exposure_s).collect(),
        ),
        Column::real(
            "T_ACQ",
            "s",
            1,
            kept.iter()
                .map(|f| (f.header.t_acq_ns as f64 - t0 as f64) * 1e-9)
                .collect(),
        ),
        Column::real(
            "MJD",
            "d",
            1,
            kept.iter().map(|f| mjd(f.t_unix_ns)).collect(),
        ),
        Column::int(
            "SATURATED",
            "",
            kept.iter()
                .map(|f| i(u64::from(f.header.saturated)))
                .collect(),
        ),
    ];
    let hdus = [
        Hdu {
            name: String::new(),
            data: HduData::Image(cube, Bitpix::F32),
            cards,
        },
        table("FRAMES", kept.len(), columns, &meta),
    ];
    Ok(write_hdus(&dir.join(FRAMES_FITS), &hdus)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use efc_bus::schema::EstimateHeader;
    use efc_io::fits_hdus::{ColumnData, read_hdus};

    fn row(iteration: u64, values: Vec<f64>, cov: bool) -> EstimateRow {
        let header = EstimateHeader {
            iteration,
            n: 2,
            n_wavelengths: 1,
            has_covariance: u32::from(cov),
            kind: 1,
            ..Default::default()
        };
        EstimateRow {
            header,
            values,
            t_unix_ns: 1_700_000_000_000_000_000,
        }
    }

    #[test]
    fn estimates_with_covariances_map_onto_the_dark_hole() {
        let dir = crate::scratch("cubes-est");
        // Two elements x0 = 1 + 2i, x1 = 3 + 4i, then their (var re, var im, cov).
        let v = vec![1.0, 2.0, 3.0, 4.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6];
        let rows = [row(0, v.clone(), true), row(1, vec![0.0; 4], false)];
        let dh = DarkHolePixels {
            n: 3,
            pixels: vec![(0, 1), (2, 2)],
            wcs: crate::fits_meta::camera_wcs(3, 1.0),
        };
        estimates_fits(&dir, &rows, Some(&dh), &FitsMeta::default()).unwrap();
        let h = read_hdus(&dir.join(ESTIMATES_FITS)).unwrap();
        assert_eq!(h[0].card("NSKIPPED"), Some(&CardValue::Int(1))); // the row without covariances
        let col = |name: &str| h[1].column(name).unwrap().data.clone();
        assert_eq!(col("IM"), ColumnData::F64(vec![2.0, 4.0]));
        assert_eq!(col("VAR_IM"), ColumnData::F64(vec![0.2, 0.5]));
        assert_eq!(col("COV_REIM"), ColumnData::F64(vec![0.3, 0.6]));
        let HduData::Image(re, _) = &h[2].data else {
            panic!("{:?}", h[2])
        };
        assert_eq!(re.axes, [3, 3, 1]);
        // Pixel (row 0, column 1) at index 1, (2, 2) at 8; NaN elsewhere.
        assert_eq!((re.data[1], re.data[8]), (1.0, 3.0));
        assert_eq!(re.data.iter().filter(|v| v.is_nan()).count(), 7);
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_plane_of_another_size_is_refused_and_nothing_is_no_file() {
        let dir = crate::scratch("cubes-dm");
        let plane = DmPlane {
            iteration: 0,
            applied_seq: None,
            heights_m: vec![0.0; 3],
            ni_smf: f64::NAN,
            t_unix_ns: 0,
        };
        let e = dm_commands_fits(&dir, 2, &[plane], vec![], &FitsMeta::default());
        assert!(e.unwrap_err().to_string().contains("3 DM heights"));
        dm_commands_fits(&dir, 2, &[], vec![], &FitsMeta::default()).unwrap();
        frames_fits(&dir, &[], vec![], &FitsMeta::default()).unwrap();
        assert!(!dir.join(DM_COMMANDS_FITS).exists() && !dir.join(FRAMES_FITS).exists());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
