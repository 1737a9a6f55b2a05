//! The channels of a run over the bus behind a detector of several (a
//! spectrometer's wavelengths, several fibers): each iteration's SMF NI per
//! channel from its `photodiode/spectrum`, as `iterations.csv` columns and
//! in the run's plots (NI against iteration per channel, the null's final
//! spectrum).

use efc_bus::schema::{MeasureRole, SPECTRUM_FIELDS, SpectrumHeader};
use efc_io::plot::{PALETTE, Series};
use efc_kit::Channels;

/// The channels of a configuration's fiber detector and their names.
#[derive(Debug, Clone)]
pub struct ChannelReport {
    channels: Channels,
}

impl ChannelReport {
    /// The channels of `cfg`'s detector, or None when it reads one (a
    /// photodiode behind one fiber: `iterations.csv` has no channel
    /// columns).
    pub fn of(cfg: &efc_config::Config) -> Option<ChannelReport> {
        let light = cfg.band(cfg.bands.light).ok()?;
        let broad = cfg.band(efc_config::BandKind::Broad).ok()?;
        let channels = Channels::new(
            &cfg.photodiode,
            cfg.plant.photodiode.as_ref(),
            cfg.optics.fibers.len(),
            &light,
            &broad,
        );
        (!channels.is_single()).then_some(ChannelReport { channels })
    }

    /// Number of channels.
    pub fn len(&self) -> usize {
        self.channels.len()
    }

    /// Whether there are none (never: [`Self::of`] gives None instead).
    pub fn is_empty(&self) -> bool {
        self.channels.is_empty()
    }

    /// Channel `k`'s centre wavelength [nm] (a photodiode's: its band's centre).
    pub fn wavelength_nm(&self, k: usize) -> f64 {
        let (lo, hi) = self.channels.bands_m[k];
        (lo + hi) / 2.0 * 1e9
    }

    /// Channel `k`'s fiber.
    pub fn fiber(&self, k: usize) -> usize {
        self.channels.specs[k].fiber
    }

    /// The `iterations.csv` column of each channel: `smf_ni_<λ>nm` behind a
    /// spectrometer (`_f<fiber>` added with several fibers), `smf_ni_f<fiber>`
    /// for photodiodes behind several fibers.
    pub fn columns(&self) -> Vec<String> {
        let c = &self.channels;
        (0..c.len())
            .map(|k| {
                let f = self.fiber(k);
                match (c.n_wavelengths > 1, c.n_fibers > 1) {
                    (true, false) => format!("smf_ni_{:.1}nm", self.wavelength_nm(k)),
                    (true, true) => format!("smf_ni_{:.1}nm_f{f}", self.wavelength_nm(k)),
                    _ => format!("smf_ni_f{f}"),
                }
            })
            .collect()
    }

    /// The SMF NI of each channel of spectrum `h`, `payload` (each with its
    /// own calibration); why not, for a spectrum of other channels.
    pub fn ni(&self, h: &SpectrumHeader, payload: &[f64]) -> Result<Vec<f64>, String> {
        self.channels.check(h, payload)?;
        Ok(payload
            .chunks(SPECTRUM_FIELDS)
            .enumerate()
            .map(|(k, v)| self.channels.ni(k, v[2]))
            .collect())
    }
}

/// The channels' SMF NI of each iteration as a run reports it: from the
/// spectrum of the iteration's last unprobed (or result) measurement, the
/// reading its `loop/status` reports.
#[derive(Debug, Default)]
pub struct SpectraByIteration {
    by_iteration: std::collections::BTreeMap<u64, Vec<f64>>,
    /// Spectra refused (other channels than the configuration's).
    pub refused: u64,
}

impl SpectraByIteration {
    /// Takes spectrum `h`, `payload` whose request was of `iteration` with
    /// `role`; only unprobed and result measurements count.
    pub fn take(
        &mut self,
        report: &ChannelReport,
        iteration: u64,
        role: Option<MeasureRole>,
        h: &SpectrumHeader,
        payload: &[f64],
    ) {
        if !matches!(role, Some(MeasureRole::Unprobed | MeasureRole::Result)) {
            return;
        }
        match report.ni(h, payload) {
            Ok(ni) => {
                self.by_iteration.insert(iteration, ni);
            }
            Err(e) => {
                self.refused += 1;
                tracing::warn!(req = h.req_seq, "spectrum not reported: {e}");
            }
        }
    }

    /// The channels' SMF NI of iteration `it` (empty if none was seen).
    pub fn of(&self, it: u64) -> Vec<f64> {
        self.by_iteration.get(&it).cloned().unwrap_or_default()
    }
}

/// The run's final spectrum of the null: `spectrum.png`.
pub const SPECTRUM_PLOT: &str = "spectrum.png";

/// The SMF NI of each channel against iteration (dashed colours after the
/// photodiode's summary), from `rows`' channel columns.
pub fn channel_series(report: &ChannelReport, rows: &[crate::bus_run::Row]) -> Vec<Series> {
    (0..report.len())
        .map(|k| {
            let pts: Vec<(f64, f64)> = (rows.iter())
                .filter_map(|r| r.channels.get(k).map(|&v| (r.iteration as f64, v)))
                .filter(|(_, v)| v.is_finite())
                .collect();
            Series {
                label: report.columns()[k].replace("smf_ni_", "SMF NI "),
                x: pts.iter().map(|p| p.0).collect(),
                y: pts.iter().map(|p| p.1.max(1e-30)).collect(),
                color: PALETTE[(k + 2) % PALETTE.len()],
                marker: false,
            }
        })
        .collect()
}

/// Writes `dir/spectrum.png`: the SMF NI of each channel at the first and
/// the last iteration against wavelength [nm], one line per fiber and
/// iteration.
pub fn spectrum_plot(
    dir: &std::path::Path,
    title: &str,
    report: &ChannelReport,
    rows: &[crate::bus_run::Row],
) -> Result<(), crate::RunsError> {
    let with: Vec<&crate::bus_run::Row> = (rows.iter())
        .filter(|r| r.channels.len() == report.len() && r.channels.iter().all(|v| v.is_finite()))
        .collect();
    let (Some(first), Some(last)) = (with.first(), with.last()) else {
        return Err(crate::RunsError::Failed(
            "no iteration's spectrum was seen".into(),
        ));
    };
    let mut series = Vec::new();
    for fiber in 0..report.channels.n_fibers {
        let ks: Vec<usize> = (0..report.len())
            .filter(|&k| report.fiber(k) == fiber)
            .collect();
        for (i, (row, when)) in [(first, "start"), (last, "end")].into_iter().enumerate() {
            series.push(Series {
                label: format!("fiber {fiber}, iteration {} ({when})", row.iteration),
                x: ks.iter().map(|&k| report.wavelength_nm(k)).collect(),
                y: ks.iter().map(|&k| row.channels[k].max(1e-30)).collect(),
                color: PALETTE[(2 * fiber + i) % PALETTE.len()],
                marker: true,
            });
        }
    }
    crate::products::ni_against(dir, SPECTRUM_PLOT, title, "wavelength [nm]", &series)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config(edit: &str) -> efc_config::Config {
        let text = std::fs::read_to_string(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../config/hcst-t.toml"
        ))
        .expect("the shipped config");
        let text = format!(
            "{}\n{edit}",
            text.replace("# [photodiode]\n# backend = \"sim\"", "")
        );
        efc_config::Config::from_toml(&text, "test").expect("valid")
    }

    #[test]
    fn a_spectrometer_names_a_column_per_wavelength_and_a_photodiode_none() {
        assert!(ChannelReport::of(&config("")).is_none());
        let r = ChannelReport::of(&config("[photodiode]\nbackend = \"sim-spectrometer\"\n"))
            .expect("5 channels");
        assert_eq!(
            r.columns(),
            [
                "smf_ni_600.0nm",
                "smf_ni_612.5nm",
                "smf_ni_625.0nm",
                "smf_ni_637.5nm",
                "smf_ni_650.0nm"
            ]
        );
    }

    #[test]
    fn an_iteration_reports_its_unprobed_spectrum_and_refuses_another_detectors() {
        let cfg = config("[photodiode]\nbackend = \"sim-spectrometer\"\n");
        let r = ChannelReport::of(&cfg).expect("channels");
        let k = r.len();
        let truth: Vec<f64> = (0..k).map(|c| 1e-6 * (c + 1) as f64).collect();
        let mut payload = Vec::new();
        for (c, ni) in truth.iter().enumerate() {
            let (lo, hi) = r.channels.bands_m[c];
            // Each channel's own detector (its share of the photons).
            let (mean, var) = r.channels.specs[c].model.expected(*ni);
            payload.extend([lo, hi, mean, var, 0.0]);
        }
        let h = SpectrumHeader {
            n_channels: k as u32,
            n_fibers: 1,
            ..Default::default()
        };
        let mut s = SpectraByIteration::default();
        s.take(&r, 2, Some(MeasureRole::Probe), &h, &payload);
        assert!(
            s.of(2).is_empty(),
            "a probe's spectrum is not the iteration's"
        );
        s.take(&r, 2, Some(MeasureRole::Unprobed), &h, &payload);
        let ni = s.of(2);
        assert_eq!(ni.len(), k);
        for (got, want) in ni.iter().zip(&truth) {
            assert!((got - want).abs() <= 1e-12 * want, "{got} vs {want}");
        }
        let bad = SpectrumHeader { n_channels: 3, ..h };
        s.take(&r, 3, Some(MeasureRole::Unprobed), &bad, &payload);
        assert_eq!((s.refused, s.of(3).len()), (1, 0));
    }
}
