//! The run products every loop writes, one writer for all: the NI plot
//! (`ni.png`), the DM surface (`dm.fits` in nm, `dm.png`) and a PSF in
//! normalized intensity (`<name>.fits`, `<name>.png` with the fibers
//! marked). The bus run ([`crate::bus_run`]) and the in-process simulation
//! ([`crate::sim_run`]) differ only in what they plot and where their
//! images come from.

use crate::RunsError;
use crate::maps::{card, to_image, write_fits};
use efc_io::fits::{Card, CardValue};
use efc_io::plot::{PlotOptions, Series, write_line_plot};
use efc_io::render::{Colormap, Marker, Scale, write_png};
use efc_optics::Bench;
use nalgebra::DMatrix;
use std::path::Path;

/// The NI plot's file.
pub const NI_PLOT: &str = "ni.png";
/// The DM surface's FITS file [nm].
pub const DM_FITS: &str = "dm.fits";
/// The DM surface's rendering.
pub const DM_PNG: &str = "dm.png";

/// The bus run's plot of the SMF NI against the DM states measured.
pub const NI_STATES_PLOT: &str = "ni_states.png";
/// The bus run's plot of the SMF NI against the time since the run's start.
pub const NI_TIME_PLOT: &str = "ni_time.png";

/// Writes `dir/ni.png`: `series` of normalized intensity against the
/// iteration, on a log scale, titled `title`.
pub fn ni_plot(dir: &Path, title: &str, series: &[Series]) -> Result<(), RunsError> {
    ni_against(dir, NI_PLOT, title, "iteration", series)
}

/// Writes `dir/file`: `series` of normalized intensity (log scale) against
/// the quantity named `x_label` (the series' x), titled `title`.
pub fn ni_against(
    dir: &Path,
    file: &str,
    title: &str,
    x_label: &str,
    series: &[Series],
) -> Result<(), RunsError> {
    let opts = PlotOptions {
        width: 800,
        height: 560,
        title: title.into(),
        x_label: x_label.into(),
        y_label: "normalized intensity".into(),
        log_y: true,
    };
    Ok(write_line_plot(&dir.join(file), series, &opts)?)
}

/// The DM solution as actuator heights: `dm_command.fits`.
pub const DM_COMMAND_FITS: &str = "dm_command.fits";

/// Writes `dir/dm_command.fits`: the `heights_m` [m] of an n×n DM,
/// actuator k = row × n + column at image pixel (column, row) — the
/// convention `efcctl flat --file` and `[dm] flat_file` read, so the file
/// reapplies the solution (`BUNIT = 'm'`). Refused if there are not n² heights.
pub fn dm_command_fits(dir: &Path, heights_m: &[f64], n: usize) -> Result<(), RunsError> {
    if heights_m.len() != n * n {
        return Err(RunsError::Input(format!(
            "{} DM heights for a {n}×{n} DM",
            heights_m.len()
        )));
    }
    let m = DMatrix::from_fn(n, n, |r, c| heights_m[r * n + c]);
    let unit = card("BUNIT", CardValue::Str("m".into()), "actuator heights");
    let what = card(
        "CONTENT",
        CardValue::Str("DM command".into()),
        "efcctl flat --file reapplies it",
    );
    Ok(write_fits(&dir.join(DM_COMMAND_FITS), &m, &[unit, what])?)
}

/// Writes `dir/dm.fits`: the DM surface `nm` [nm] (`BUNIT = 'nm'`).
pub fn dm_fits(dir: &Path, nm: &DMatrix<f64>) -> Result<(), RunsError> {
    let unit = card("BUNIT", CardValue::Str("nm".into()), "DM surface");
    Ok(write_fits(&dir.join(DM_FITS), nm, &[unit])?)
}

/// Writes `dir/dm.png`: the DM surface `nm` [nm] on a diverging colour
/// map symmetric about 0.
pub fn dm_png(dir: &Path, nm: &DMatrix<f64>) -> Result<(), RunsError> {
    let max_abs = nm.amax().max(1e-3);
    Ok(write_png(
        &dir.join(DM_PNG),
        &to_image(nm),
        Scale::SymmetricLinear { max_abs },
        Colormap::Diverging,
        &[],
        4,
    )?)
}

/// The FITS header of a camera image of `bench` in normalized intensity:
/// `BUNIT`, the pixel pitch [λ0/D] and the optical axis (1-based).
pub fn psf_cards(bench: &Bench) -> [Card; 4] {
    let ppl = bench.params().camera.pixels_per_lam0_d;
    let axis = (bench.params().camera.n_pixels / 2 + 1) as i64;
    [
        card(
            "BUNIT",
            CardValue::Str("NI".into()),
            "intensity / non-coronagraphic peak",
        ),
        card(
            "PIXSCALE",
            CardValue::Float(1.0 / ppl),
            "pixel pitch [lambda0/D]",
        ),
        card("CRPIX1", CardValue::Int(axis), "optical axis (1-based)"),
        card("CRPIX2", CardValue::Int(axis), "optical axis (1-based)"),
    ]
}

/// The fibers of `bench` as markers on its camera image [pixels]: each
/// fiber's position, with the radius of the metrics' aperture.
pub fn fiber_markers(bench: &Bench) -> Vec<Marker> {
    let ppl = bench.params().camera.pixels_per_lam0_d;
    let n = bench.params().camera.n_pixels;
    bench
        .params()
        .fibers
        .iter()
        .map(|f| Marker {
            x: (n / 2) as f64 + f.position_lam0_d[0] * ppl,
            y: (n / 2) as f64 + f.position_lam0_d[1] * ppl,
            radius: bench.params().metrics.aperture_radius_lam0_d * ppl,
        })
        .collect()
}

/// Writes `dir/<name>.fits` and `dir/<name>.png`: the camera image `img` in
/// normalized intensity (intensity / the non-coronagraphic peak) on
/// `bench`'s camera grid, the optical axis at pixel (n/2, n/2), the fibers'
/// apertures marked on the PNG.
pub fn psf(dir: &Path, name: &str, bench: &Bench, img: &DMatrix<f64>) -> Result<(), RunsError> {
    write_fits(&dir.join(format!("{name}.fits")), img, &psf_cards(bench))?;
    let markers = fiber_markers(bench);
    write_png(
        &dir.join(format!("{name}.png")),
        &to_image(img),
        Scale::Log10 {
            min: -10.0,
            max: -2.0,
        },
        Colormap::Inferno,
        &markers,
        4,
    )?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use efc_io::plot::PALETTE;

    #[test]
    fn the_dm_and_the_plot_are_written_and_read_back() {
        let dir = std::env::temp_dir().join(format!("efc-products-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let nm = DMatrix::from_fn(4, 4, |r, c| r as f64 - c as f64);
        dm_fits(&dir, &nm).unwrap();
        dm_png(&dir, &nm).unwrap();
        let (img, cards) = efc_io::fits::read(&dir.join(DM_FITS)).unwrap();
        assert_eq!(crate::maps::from_image(&img), nm);
        assert!(cards.iter().any(|c| c.key == "BUNIT"));
        let s = Series {
            label: "SMF NI".into(),
            x: vec![0.0, 1.0],
            y: vec![1e-4, 1e-6],
            color: PALETTE[0],
            marker: true,
        };
        ni_plot(&dir, "t", &[s]).unwrap();
        assert!(std::fs::metadata(dir.join(NI_PLOT)).unwrap().len() > 0);
        // A missing directory is named in the error.
        let e = dm_png(&dir.join("none"), &nm).unwrap_err();
        assert!(e.to_string().contains("none"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
