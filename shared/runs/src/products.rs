//! The run products every loop writes, one writer for all: the NI plot
//! (`ni.png`), the DM surface (`dm.fits` in nm, `dm.png`) and a PSF in
//! normalized intensity (`<name>.fits`, `<name>.png` with the fibers
//! marked). The bus run ([`crate::bus_run`]) and the in-process simulation
//! ([`crate::sim_run`]) differ only in what they plot and where their
//! images come from.

use crate::RunsError;
use crate::fits_meta::{FitsMeta, camera_wcs, pupil_wcs};
use crate::maps::{card, to_image, write_fits};
use efc_io::figure::{FigureSpec, ImageAxes, write_figure};
use efc_io::fits::{Card, CardValue};
use efc_io::plot::{PlotOptions, Series, write_line_plot};
use efc_io::render::{Colormap, Marker, Scale};
use efc_optics::{Bench, Grid};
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
/// reapplies the solution (`BUNIT = 'm'`), with the provenance `meta`.
/// Refused if there are not n² heights.
pub fn dm_command_fits(
    dir: &Path,
    heights_m: &[f64],
    n: usize,
    meta: &FitsMeta,
) -> Result<(), RunsError> {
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
    let cards: Vec<Card> = [unit, what].into_iter().chain(meta.cards()).collect();
    Ok(write_fits(&dir.join(DM_COMMAND_FITS), &m, &cards)?)
}

/// Writes `dir/dm.fits`: the DM surface `nm` [nm] (`BUNIT = 'nm'`) on the
/// pupil grid (a WCS in D), with the provenance `meta`.
pub fn dm_fits(dir: &Path, nm: &DMatrix<f64>, meta: &FitsMeta) -> Result<(), RunsError> {
    let mut cards = vec![card("BUNIT", CardValue::Str("nm".into()), "DM surface")];
    cards.extend(pupil_wcs(nm.nrows()));
    cards.extend(meta.cards());
    Ok(write_fits(&dir.join(DM_FITS), nm, &cards)?)
}

/// The provenance of the products of `bench` in the run directory `dir`:
/// its λ0 and wavelengths [nm] and the run's configuration digest.
pub fn meta(dir: &Path, bench: &Bench) -> FitsMeta {
    let wavelengths = bench.channels().iter().map(|c| c.wavelength_m * 1e9);
    FitsMeta::for_run(dir, bench.params().lambda0_nm, wavelengths.collect())
}

/// Writes `dir/dm.png`: the DM surface `nm` [nm] on the pupil grid
/// `pupil` (axes in D), a diverging colour map symmetric about 0, with
/// its colorbar in nm.
pub fn dm_png(dir: &Path, nm: &DMatrix<f64>, pupil: &Grid) -> Result<(), RunsError> {
    let max_abs = nm.amax().max(1e-3);
    let spec = FigureSpec {
        scale: Scale::SymmetricLinear { max_abs },
        cmap: Colormap::Diverging,
        markers: &[],
        upscale: 4,
        axes: Some(ImageAxes {
            origin: [pupil.x0, pupil.y0],
            step: pupil.dx,
            unit: "D".into(),
        }),
        bar_label: "nm",
    };
    Ok(write_figure(&dir.join(DM_PNG), &to_image(nm), &spec)?)
}

/// The axes of `bench`'s camera image in λ0/D: the optical axis at pixel
/// (n/2, n/2), `1/pixels_per_lam0_d` a pixel.
pub fn camera_axes(bench: &Bench) -> ImageAxes {
    let ppl = bench.params().camera.pixels_per_lam0_d;
    let c = -((bench.params().camera.n_pixels / 2) as f64) / ppl;
    ImageAxes {
        origin: [c, c],
        step: 1.0 / ppl,
        unit: "lam0/D".into(),
    }
}

/// The FITS header of a camera image of `bench` in normalized intensity
/// (NI, dimensionless: `BUNIT = ''`, named in its comment and `BTYPE`) and
/// its linear WCS in λ0/D (the optical axis at 1-based pixel n/2 + 1).
pub fn psf_cards(bench: &Bench) -> Vec<Card> {
    let ppl = bench.params().camera.pixels_per_lam0_d;
    let n = bench.params().camera.n_pixels;
    let mut cards = vec![
        card(
            "BUNIT",
            CardValue::Str(String::new()),
            "normalized intensity (NI): I / non-coronagraphic peak",
        ),
        card("BTYPE", CardValue::Str("NI".into()), "normalized intensity"),
    ];
    cards.extend(camera_wcs(n, ppl));
    cards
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
/// apertures marked on the PNG; the FITS header has the provenance `meta`.
pub fn psf(
    dir: &Path,
    name: &str,
    bench: &Bench,
    img: &DMatrix<f64>,
    meta: &FitsMeta,
) -> Result<(), RunsError> {
    let mut cards = psf_cards(bench);
    cards.extend(meta.cards());
    write_fits(&dir.join(format!("{name}.fits")), img, &cards)?;
    psf_png(&dir.join(format!("{name}.png")), bench, img, [-10.0, -2.0])
}

/// Writes the PNG figure of camera image `img` [NI] of `bench`: log scale
/// over the decades `decades` (log10 of NI), axes in λ0/D, the fibers'
/// apertures marked, a colorbar in NI.
pub fn psf_png(
    path: &Path,
    bench: &Bench,
    img: &DMatrix<f64>,
    decades: [f64; 2],
) -> Result<(), RunsError> {
    let markers = fiber_markers(bench);
    let spec = FigureSpec {
        scale: Scale::Log10 {
            min: decades[0],
            max: decades[1],
        },
        cmap: Colormap::Inferno,
        markers: &markers,
        upscale: 4,
        axes: Some(camera_axes(bench)),
        bar_label: "NI",
    };
    Ok(write_figure(path, &to_image(img), &spec)?)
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
        dm_fits(&dir, &nm, &FitsMeta::default()).unwrap();
        let pupil = Grid::pupil(4);
        dm_png(&dir, &nm, &pupil).unwrap();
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
        let e = dm_png(&dir.join("none"), &nm, &pupil).unwrap_err();
        assert!(e.to_string().contains("none"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
