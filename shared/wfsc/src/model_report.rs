//! The evaluation of a bench's optical model (what `efcctl model` reports):
//! the bench built for one band with given aberrations, its figures of merit
//! at the flat DM per wavelength and over the band, and its band-averaged
//! camera images in normalized intensity, coronagraphic and not.

use efc_optics::report::{ModelReport, report};
use efc_optics::{Aberrations, Band, Bench, BenchError, BenchParams};
use nalgebra::DMatrix;
use std::time::Instant;

/// One band's model at the flat DM, with the time it took.
pub struct BandModel {
    /// The bench built for the band.
    pub bench: Bench,
    /// Time to build the model (all wavelengths) [s].
    pub build_seconds: f64,
    /// Time to evaluate the figures (all wavelengths) [s].
    pub evaluate_seconds: f64,
    /// The figures at the flat DM.
    pub report: ModelReport,
}

/// Builds the bench of `optics` for `band` with aberrations `ab` and
/// evaluates it at the flat DM (a bad parameter or map is the error).
pub fn evaluate_band(
    optics: &BenchParams,
    band: &Band,
    ab: &Aberrations,
) -> Result<BandModel, BenchError> {
    let tb = Instant::now();
    let bench = Bench::with_aberrations(optics, band, ab)?;
    let build_seconds = tb.elapsed().as_secs_f64();
    let te = Instant::now();
    let n = optics.pupil_samples;
    let report = report(&bench, &DMatrix::zeros(n, n));
    Ok(BandModel {
        bench,
        build_seconds,
        evaluate_seconds: te.elapsed().as_secs_f64(),
        report,
    })
}

/// Band-averaged coronagraphic camera image of `bench` in normalized
/// intensity (intensity / the non-coronagraphic peak) for DM surface `s` [m].
pub fn camera_ni(bench: &Bench, s: &DMatrix<f64>) -> DMatrix<f64> {
    let n = bench.params().camera.n_pixels;
    let mut img = DMatrix::zeros(n, n);
    for (c, ch) in bench.channels().iter().enumerate() {
        let out = bench.propagate(c, s);
        img += bench.camera_field(c, &out.lyot).intensity() * (ch.weight / ch.peak);
    }
    img
}

/// Band-averaged non-coronagraphic camera image of `bench` (no mask, the
/// same Lyot stop) in normalized intensity for DM surface `s` [m]: its peak
/// is 1 on axis for a flat, unaberrated pupil.
pub fn noncoronagraphic_ni(bench: &Bench, s: &DMatrix<f64>) -> DMatrix<f64> {
    let n = bench.params().camera.n_pixels;
    let mut img = DMatrix::zeros(n, n);
    for (c, ch) in bench.channels().iter().enumerate() {
        let e = bench.pupil_field(c, s);
        img += bench
            .camera_field(c, &bench.noncoronagraphic(&e))
            .intensity()
            * (ch.weight / ch.peak);
    }
    img
}

#[cfg(test)]
mod tests {
    use super::*;

    fn optics(n: usize) -> BenchParams {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../config/hcst-t.toml");
        let table: toml::Table = toml::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
        let mut p: BenchParams = table["optics"].clone().try_into().unwrap();
        p.pupil_samples = n;
        p
    }

    #[test]
    fn the_coronagraph_rejects_the_star_the_open_train_peaks_at_one() {
        let p = optics(64);
        let n = p.pupil_samples;
        let ab = Aberrations {
            phase_rad: DMatrix::zeros(n, n),
            amplitude: DMatrix::zeros(n, n),
        };
        let m = evaluate_band(&p, &Band::mono(p.lambda0_nm), &ab).unwrap();
        assert_eq!(m.report.channels.len(), 1);
        assert!(m.build_seconds >= 0.0 && m.evaluate_seconds >= 0.0);
        let flat = DMatrix::zeros(n, n);
        let open = noncoronagraphic_ni(&m.bench, &flat);
        let coro = camera_ni(&m.bench, &flat);
        assert!((open.max() - 1.0).abs() < 1e-6, "peak {}", open.max());
        assert!(coro.max() < 1e-3, "coronagraphic peak {}", coro.max());
        // A map of the wrong size is the error, not a panic.
        let bad = Aberrations {
            phase_rad: DMatrix::zeros(n + 1, n + 1),
            amplitude: DMatrix::zeros(n + 1, n + 1),
        };
        assert!(evaluate_band(&p, &Band::mono(p.lambda0_nm), &bad).is_err());
    }
}
