//! The products of the closed loop in one process (`efcctl simulate`): the
//! line printed per iteration ([`iteration_line`]), `iterations.csv` with every figure of each iteration ([`csv`]), and the
//! NI plot, the DM surface and the PSFs before and after through the one
//! writer ([`write_products`]); and the tip-tilt study's table
//! ([`tiptilt`]).

use crate::RunsError;
use crate::cubes;
use crate::fits_meta::FitsMeta;
use crate::products;
use crate::traffic::DmPlane;
use efc_io::plot::{PALETTE, PlotOptions, Series, write_line_plot};
use efc_optics::Bench;
use efc_optics::report::Figures;
use efc_wfsc::sim::{IterationRecord, Simulation};
use nalgebra::DMatrix;
use std::fmt::Write as _;
use std::path::Path;

/// One iteration's line as `efcctl simulate` prints it: the band's NI of
/// the first fiber (SMF, pixel aperture, mean disc), the DM rms [nm], the
/// estimate's error, the regularization and the clipped actuators.
pub fn iteration_line(r: &IterationRecord) -> String {
    let first = |v: &[f64]| v.first().copied().unwrap_or(f64::NAN);
    format!(
        "it {:3}  SMF NI {:.3e}  pix-ap NI {:.3e}  mean NI {:.3e}  DM rms {:6.2} nm  est err {:.2e}  log10reg {:5.1}  clipped {}",
        r.iteration,
        first(&r.band.smf_ni),
        first(&r.band.pixel_aperture_ni),
        first(&r.band.mean_disc_ni),
        r.dm.rms_m * 1e9,
        r.estimate_error,
        r.log10reg,
        r.clipped
    )
}

/// The text of `iterations.csv` of records `recs`: per fiber f the SMF,
/// pixel-aperture and mean disc NI of the band, then of each wavelength,
/// then the DM (nm), the estimate's error, the regularization, the clipped
/// actuators, the probe amplitude (nm) and the worst condition number.
pub fn csv(recs: &[IterationRecord]) -> String {
    let mut s = String::new();
    let Some(first) = recs.first() else {
        return s;
    };
    let nf = first.band.smf_ni.len();
    let mut header = vec!["iteration".to_string()];
    let names = |f: usize, tail: &str| {
        [
            format!("smf_ni_f{f}{tail}"),
            format!("pixel_aperture_ni_f{f}{tail}"),
            format!("mean_ni_f{f}{tail}"),
        ]
    };
    for f in 0..nf {
        header.extend(names(f, ""));
    }
    for (wl, _) in &first.per_wavelength {
        for f in 0..nf {
            header.extend(names(f, &format!("_{wl:.1}nm")));
        }
    }
    header.extend(
        [
            "dm_rms_nm",
            "dm_pv_nm",
            "estimate_error",
            "log10reg",
            "beta",
            "clipped",
            "probe_amplitude_nm",
            "worst_condition",
        ]
        .map(String::from),
    );
    let _ = writeln!(s, "{}", header.join(","));
    for r in recs {
        let mut row = vec![r.iteration.to_string()];
        let push = |row: &mut Vec<String>, fig: &Figures| {
            for f in 0..nf {
                row.extend(
                    [fig.smf_ni[f], fig.pixel_aperture_ni[f], fig.mean_disc_ni[f]]
                        .map(|v| format!("{v:e}")),
                );
            }
        };
        push(&mut row, &r.band);
        for (_, fig) in &r.per_wavelength {
            push(&mut row, fig);
        }
        row.extend(
            [
                r.dm.rms_m * 1e9,
                r.dm.pv_m * 1e9,
                r.estimate_error,
                r.log10reg,
                r.beta,
                r.clipped as f64,
                r.probe_amplitude_m * 1e9,
                r.worst_condition,
            ]
            .map(|v| format!("{v:e}")),
        );
        let _ = writeln!(s, "{}", row.join(","));
    }
    s
}

/// Writes the products of a simulated run into `dir`: `iterations.csv` of
/// `recs` (recorded at the times `times`, one per record), `ni.png`
/// titled `title`, each record's DM command (`dm_commands.fits`, and the
/// last record's, after the final correction, as `dm_command.fits`), each
/// iteration's estimate with the truth's field (`estimates.fits`), the DM
/// surface `surface_m` [m] and the PSFs `before` and `after` [NI] on the
/// `truth` bench.
#[allow(clippy::too_many_arguments)]
pub fn write_products(
    dir: &Path,
    title: &str,
    recs: &[IterationRecord],
    times: &[std::time::SystemTime],
    truth: &Bench,
    surface_m: &DMatrix<f64>,
    before: &DMatrix<f64>,
    after: &DMatrix<f64>,
) -> Result<(), RunsError> {
    let path = dir.join("iterations.csv");
    std::fs::write(&path, csv(recs))
        .map_err(RunsError::io(format!("cannot write {}", path.display())))?;
    let x: Vec<f64> = recs.iter().map(|r| r.iteration as f64).collect();
    let series = [
        Series {
            label: "SMF NI".into(),
            x: x.clone(),
            y: recs.iter().map(|r| r.band.smf_ni[0]).collect(),
            color: PALETTE[0],
            marker: true,
        },
        Series {
            label: "pixel-aperture NI".into(),
            x,
            y: recs.iter().map(|r| r.band.pixel_aperture_ni[0]).collect(),
            color: PALETTE[1],
            marker: true,
        },
    ];
    products::ni_plot(dir, title, &series)?;
    let nm = surface_m.map(|v| v * 1e9);
    let meta = products::meta(dir, truth);
    let last = recs.last().map_or(0, |r| r.iteration as u64);
    products::dm_fits(dir, &nm, &meta.at(last))?;
    let dm = truth.dm().params();
    if let Some(r) = recs.last() {
        products::dm_command_fits(dir, &r.command_m, dm.n_act, &meta.at(last))?;
    }
    let unix_ns = |t: &std::time::SystemTime| {
        let d = t.duration_since(std::time::UNIX_EPOCH).unwrap_or_default();
        u64::try_from(d.as_nanos()).unwrap_or(u64::MAX)
    };
    let now = std::time::SystemTime::now();
    let planes: Vec<DmPlane> = recs
        .iter()
        .enumerate()
        .map(|(k, r)| DmPlane {
            iteration: r.iteration as u64,
            applied_seq: None,
            heights_m: r.command_m.clone(),
            ni_smf: r.band.smf_ni.first().copied().unwrap_or(f64::NAN),
            t_unix_ns: unix_ns(times.get(k).unwrap_or(&now)),
        })
        .collect();
    let estimates: Vec<cubes::SimEstimate<'_>> = recs
        .iter()
        .filter(|r| !r.estimate.is_empty())
        .map(|r| cubes::SimEstimate {
            iteration: r.iteration as u64,
            estimate: &r.estimate,
            truth: &r.true_field,
            error: r.estimate_error,
        })
        .collect();
    let est_meta = FitsMeta {
        date_obs: times.first().copied(),
        ..meta.clone()
    };
    cubes::sim_estimates_fits(dir, &estimates, &est_meta)?;
    let wcs = cubes::actuator_wcs(dm.n_act, dm.act_across_pupil);
    cubes::dm_commands_fits(dir, dm.n_act, &planes, wcs, &meta)?;
    products::dm_png(dir, &nm, truth.dm().grid())?;
    products::psf(dir, "psf_before", truth, before, &meta.at(0))?;
    products::psf(dir, "psf_after", truth, after, &meta.at(last))
}

/// The tip-tilt study (paper §5.1, Fig. 5) on `study` (its command the
/// null, its band the wavelengths `wls` [m], λ0 the second): the fiber
/// displaced in 8 directions by 0 to 1 % λ0/D. Returns `tiptilt.csv`'s text
/// and the series of the SMF NI at λ0 per direction against the
/// displacement [% λ0/D].
pub fn tiptilt(study: &Simulation, wls: &[f64]) -> (String, Vec<Series>) {
    let offsets: Vec<f64> = (0..=10).map(|i| i as f64 * 0.001).collect();
    let mut csv = String::from("direction_deg,offset_lam0_d");
    for wl in wls {
        let _ = write!(csv, ",smf_ni_{:.1}nm", wl * 1e9);
    }
    csv.push('\n');
    let mut series = Vec::new();
    for d in 0..8 {
        let th = d as f64 * std::f64::consts::FRAC_PI_4;
        let mut at_lam0 = Vec::new();
        for &r in &offsets {
            let ni = study.displaced_smf_ni([r * th.cos(), r * th.sin()]);
            let _ = write!(csv, "{},{r}", d * 45);
            for v in &ni {
                let _ = write!(csv, ",{v:e}");
            }
            csv.push('\n');
            at_lam0.push(ni[1]);
        }
        series.push(Series {
            label: format!("{} deg", d * 45),
            x: offsets.iter().map(|o| o * 100.0).collect(),
            y: at_lam0,
            color: PALETTE[d % PALETTE.len()],
            marker: true,
        });
    }
    (csv, series)
}

/// Writes `tiptilt.png` of the study's `series` into `dir`, λ0 `lam0_m` [m].
pub fn tiptilt_plot(dir: &Path, series: &[Series], lam0_m: f64) -> Result<(), RunsError> {
    let opts = PlotOptions {
        width: 800,
        height: 560,
        title: format!("SMF NI at {:.0} nm vs fiber displacement", lam0_m * 1e9),
        x_label: "displacement [% lambda0/D]".into(),
        y_label: "SMF NI".into(),
        log_y: true,
    };
    Ok(write_line_plot(&dir.join("tiptilt.png"), series, &opts)?)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// Figures of a single fiber with SMF NI `ni` (a test fixture).
    pub(crate) fn figures(ni: f64) -> Figures {
        Figures {
            coupling_efficiency: 0.8,
            p0: 0.5,
            smf_ni: vec![ni],
            pixel_aperture_ni: vec![2.0 * ni],
            mean_disc_ni: vec![4.0 * ni],
        }
    }

    #[test]
    fn the_table_has_the_band_then_each_wavelength_then_the_step() {
        assert_eq!(csv(&[]), "");
        let r = IterationRecord {
            iteration: 1,
            per_wavelength: vec![(650.0, figures(1e-6))],
            band: figures(1e-7),
            dm: efc_wfsc::metrics::DmStats {
                rms_m: 0.0,
                pv_m: 0.0,
            },
            estimate_error: 0.1,
            log10reg: -3.0,
            beta: 1e-3,
            clipped: 0,
            probe_amplitude_m: 0.0,
            worst_condition: 4.0,
            command_m: Vec::new(),
            estimate: Vec::new(),
            true_field: Vec::new(),
        };
        let text = csv(std::slice::from_ref(&r));
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(
            lines[0],
            "iteration,smf_ni_f0,pixel_aperture_ni_f0,mean_ni_f0,smf_ni_f0_650.0nm,\
             pixel_aperture_ni_f0_650.0nm,mean_ni_f0_650.0nm,dm_rms_nm,dm_pv_nm,estimate_error,\
             log10reg,beta,clipped,probe_amplitude_nm,worst_condition"
        );
        assert_eq!(
            lines[1],
            "1,1e-7,2e-7,4e-7,1e-6,2e-6,4e-6,0e0,0e0,1e-1,-3e0,1e-3,0e0,0e0,4e0"
        );
        assert_eq!(
            iteration_line(&r),
            "it   1  SMF NI 1.000e-7  pix-ap NI 2.000e-7  mean NI 4.000e-7  DM rms   0.00 nm  \
             est err 1.00e-1  log10reg  -3.0  clipped 0"
        );
    }
}
