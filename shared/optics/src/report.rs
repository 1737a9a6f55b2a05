//! The bench's figures of merit for a DM surface: per wavelength and averaged
//! over the band (what `efcctl model` prints).

use crate::bench::Bench;
use crate::floor::FiberFloor;
use nalgebra::DMatrix;
use serde::Serialize;

/// The figures of merit at one wavelength, or their weighted band average.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Figures {
    /// Fraction of the non-coronagraphic power (through the Lyot stop) that
    /// couples into the fiber centred on the PSF: P0 / ∫ L |E|² da
    /// ([`crate::Channel::total_power`]); at most the Airy–Gaussian maximum 0.8145.
    pub coupling_efficiency: f64,
    /// P0, power coupled with the fiber centred on the non-coronagraphic PSF
    /// [pupil-normalised units: a unit-amplitude pupil carries π/4].
    pub p0: f64,
    /// SMF normalized intensity per fiber.
    pub smf_ni: Vec<f64>,
    /// Pixel-aperture normalized intensity per fiber.
    pub pixel_aperture_ni: Vec<f64>,
    /// Mean normalized intensity in the aperture disc at each fiber.
    pub mean_disc_ni: Vec<f64>,
}

/// Figures of one wavelength channel.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ChannelReport {
    /// Wavelength [nm].
    pub wavelength_nm: f64,
    /// Weight in the band.
    pub weight: f64,
    /// The figures at this wavelength.
    #[serde(flatten)]
    pub figures: Figures,
}

/// Per-wavelength and band-averaged figures for one DM surface.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ModelReport {
    /// One entry per wavelength.
    pub channels: Vec<ChannelReport>,
    /// Averages over the band, weighted by the band's weights.
    pub band: Figures,
}

fn weighted(chs: &[ChannelReport], f: impl Fn(&Figures) -> &Vec<f64>) -> Vec<f64> {
    let n = chs.first().map_or(0, |c| f(&c.figures).len());
    (0..n)
        .map(|i| chs.iter().map(|c| c.weight * f(&c.figures)[i]).sum())
        .collect()
}

/// Evaluate the bench at DM surface `surface` [m].
pub fn report(bench: &Bench, surface: &DMatrix<f64>) -> ModelReport {
    report_with(bench, surface, None)
}

/// [`report`] with the SMF NI of every fiber from `floor` (built from
/// `bench`: the fibxels from the pupil-plane modes, as the simulated
/// bench computes them, equal to the propagated ones to rounding) and the
/// camera's figures propagated.
pub fn report_at_floor(bench: &Bench, floor: &FiberFloor, surface: &DMatrix<f64>) -> ModelReport {
    report_with(bench, surface, Some(floor))
}

fn report_with(bench: &Bench, surface: &DMatrix<f64>, floor: Option<&FiberFloor>) -> ModelReport {
    let channels: Vec<ChannelReport> = (0..bench.channels().len())
        .map(|c| {
            let ch = &bench.channels()[c];
            let out = bench.propagate(c, surface);
            let mut ni = bench.normalized_intensities(c, &out);
            if let Some(x) = floor.and_then(|f| f.channel_values(c, surface, [0.0, 0.0])) {
                ni.smf = x.iter().map(|x| x.norm_sqr() / ch.p0).collect();
            }
            ChannelReport {
                wavelength_nm: ch.wavelength_m * 1e9,
                weight: ch.weight,
                figures: Figures {
                    coupling_efficiency: ch.p0 / ch.total_power,
                    p0: ch.p0,
                    smf_ni: ni.smf,
                    pixel_aperture_ni: ni.pixel_aperture,
                    mean_disc_ni: ni.mean_disc,
                },
            }
        })
        .collect();
    let band = Figures {
        coupling_efficiency: channels
            .iter()
            .map(|c| c.weight * c.figures.coupling_efficiency)
            .sum(),
        p0: channels.iter().map(|c| c.weight * c.figures.p0).sum(),
        smf_ni: weighted(&channels, |c| &c.smf_ni),
        pixel_aperture_ni: weighted(&channels, |c| &c.pixel_aperture_ni),
        mean_disc_ni: weighted(&channels, |c| &c.mean_disc_ni),
    };
    ModelReport { channels, band }
}
