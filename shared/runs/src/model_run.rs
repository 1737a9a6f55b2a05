//! `efcctl model`'s run: the aberrations (generated, or FITS maps), each
//! band's model evaluated at the flat DM ([`efc_wfsc::model_report`]), its
//! products saved ([`crate::model_products`]), and the result as one JSON
//! object ([`ModelOutput::json`]) or as tables ([`ModelOutput::tables`]).

use crate::RunsError;
use crate::maps::read_pupil_map;
use crate::model_products;
use efc_config::{BandKind, Config};
use efc_optics::report::{Figures, ModelReport};
use efc_optics::{Aberrations, BenchParams};
use efc_wfsc::model_report::evaluate_band;
use nalgebra::DMatrix;
use serde::Serialize;
use std::fmt::Write as _;
use std::path::Path;

/// Which band(s) `efcctl model` evaluates.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum BandChoice {
    /// `[bands.mono]`.
    Mono,
    /// `[bands.broad]`.
    Broad,
    /// Both, monochromatic first.
    Both,
}

impl BandChoice {
    /// The bands of the choice, in order.
    pub fn kinds(self) -> &'static [BandKind] {
        match self {
            BandChoice::Mono => &[BandKind::Mono],
            BandChoice::Broad => &[BandKind::Broad],
            BandChoice::Both => &[BandKind::Mono, BandKind::Broad],
        }
    }
}

/// What `efcctl model` evaluates and where its inputs and products are.
pub struct ModelRequest<'a> {
    /// The configuration file (named in errors and in the output).
    pub config: &'a Path,
    /// A FITS pupil phase map [rad at λ0] replacing the configured aberrations.
    pub phase: Option<&'a Path>,
    /// A FITS pupil fractional amplitude map (only with `phase`).
    pub amplitude: Option<&'a Path>,
    /// The bands, in order.
    pub bands: &'a [BandKind],
    /// Where the PSFs and the aberration maps are written (none: not saved).
    pub save_dir: Option<&'a Path>,
}

/// One band's evaluation.
#[derive(Serialize)]
pub struct BandOutput {
    /// Which band of the config.
    pub name: BandKind,
    /// Time to build the model (all wavelengths) [s].
    pub build_seconds: f64,
    /// Time to evaluate the figures (all wavelengths) [s].
    pub evaluate_seconds: f64,
    /// The figures per wavelength and over the band.
    #[serde(flatten)]
    pub report: ModelReport,
}

/// The whole evaluation, as `efcctl model` prints it.
#[derive(Serialize)]
pub struct ModelOutput {
    /// The bench's name (`[bench] name`).
    pub bench: String,
    /// The configuration file.
    pub config: String,
    /// Pupil samples across D.
    pub pupil_samples: usize,
    /// Where the aberrations came from.
    pub aberrations: String,
    /// One entry per band evaluated.
    pub bands: Vec<BandOutput>,
    /// Time of the whole command [s] (the caller's clock).
    pub total_seconds: f64,
}

/// The aberrations of `req` on the pupil grid of `optics` and where they
/// came from: the FITS maps (a bad map is a [`RunsError::Input`]) or
/// `[optics.aberrations]`.
pub fn aberrations(
    optics: &BenchParams,
    req: &ModelRequest,
) -> Result<(Aberrations, String), RunsError> {
    let n = optics.pupil_samples;
    let Some(p) = req.phase else {
        let ab = Aberrations::of(&optics.aberrations, n, optics.lambda0_nm).map_err(|e| {
            let e = e.prefixed("optics.aberrations");
            RunsError::Input(format!("{}: {e}", req.config.display()))
        })?;
        let files = [
            optics.aberrations.phase_map.as_ref().map(|m| &m.file),
            optics.aberrations.amplitude_map.as_ref().map(|m| &m.file),
        ];
        let files: Vec<String> = files
            .into_iter()
            .flatten()
            .map(|f| f.display().to_string())
            .collect();
        let desc = match files.is_empty() {
            true => "generated from [optics.aberrations]".to_string(),
            false => format!("from [optics.aberrations] with {}", files.join(", ")),
        };
        return Ok((ab, desc));
    };
    let phase_rad = read_pupil_map(p, "phase", n)?;
    let amplitude = match req.amplitude {
        Some(a) => read_pupil_map(a, "amplitude", n)?,
        None => DMatrix::zeros(n, n),
    };
    let ab = Aberrations {
        phase_rad,
        amplitude,
    };
    Ok((ab, format!("FITS {}", p.display())))
}

/// Evaluates the model of `cfg` for `req` (a band or bench the config cannot
/// build is a [`RunsError::Input`] naming the file), saving the products if
/// asked; `total_seconds` is left 0 for the caller to set.
pub fn evaluate(cfg: &Config, req: &ModelRequest) -> Result<ModelOutput, RunsError> {
    let (ab, aberrations) = aberrations(&cfg.optics, req)?;
    let bad =
        |e: &dyn std::fmt::Display| RunsError::Input(format!("{}: {e}", req.config.display()));
    let n = cfg.optics.pupil_samples;
    let mut bands = Vec::new();
    for &kind in req.bands {
        let band = cfg.band(kind).map_err(|e| bad(&e))?;
        let m = evaluate_band(&cfg.optics, &band, &ab).map_err(|e| bad(&e))?;
        if let Some(dir) = req.save_dir {
            model_products::save_psfs(dir, &m.bench, &kind.to_string(), &DMatrix::zeros(n, n))?;
        }
        bands.push(BandOutput {
            name: kind,
            build_seconds: m.build_seconds,
            evaluate_seconds: m.evaluate_seconds,
            report: m.report,
        });
    }
    if let Some(dir) = req.save_dir {
        model_products::save_aberrations(dir, &ab, cfg.optics.lambda0_nm)?;
    }
    Ok(ModelOutput {
        bench: cfg.bench.name.clone(),
        config: req.config.display().to_string(),
        pupil_samples: n,
        aberrations,
        bands,
        total_seconds: 0.0,
    })
}

impl ModelOutput {
    /// The output as `efcctl model` prints it: [`Self::json`] and a newline
    /// if `json`, else [`Self::tables`].
    pub fn text(&self, json: bool) -> Result<String, RunsError> {
        Ok(if json {
            self.json()? + "\n"
        } else {
            self.tables()
        })
    }

    /// The output as one pretty-printed JSON object.
    pub fn json(&self) -> Result<String, RunsError> {
        serde_json::to_string_pretty(self).map_err(|e| RunsError::Failed(e.to_string()))
    }

    /// The output as tables: a line on the bench, per band a header and a
    /// row per wavelength then the band's, and the total time (each line
    /// ends in a newline).
    pub fn tables(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(
            s,
            "bench {} ({}), {} pupil samples, aberrations {}",
            self.bench, self.config, self.pupil_samples, self.aberrations
        );
        for b in &self.bands {
            let _ = writeln!(
                s,
                "\nband {:?}: model built in {:.3} s, evaluated in {:.3} s",
                b.name, b.build_seconds, b.evaluate_seconds
            );
            let _ = writeln!(
                s,
                "{:>10} {:>7} {:>10} {:>11} {:>11} {:>13} {:>11}",
                "λ [nm]", "weight", "coupling", "P0", "SMF NI", "pix-ap NI", "disc NI"
            );
            for c in &b.report.channels {
                let (wl, weight) = (
                    format!("{:.2}", c.wavelength_nm),
                    format!("{:.3}", c.weight),
                );
                row(&mut s, &wl, &weight, &c.figures);
            }
            row(&mut s, "band", "", &b.report.band);
        }
        let _ = writeln!(s, "\ntotal time {:.3} s", self.total_seconds);
        s
    }
}

fn fmt_list(v: &[f64]) -> String {
    v.iter()
        .map(|x| format!("{x:.3e}"))
        .collect::<Vec<_>>()
        .join(",")
}

fn row(s: &mut String, label: &str, weight: &str, f: &Figures) {
    let _ = writeln!(
        s,
        "{:>10} {:>7} {:>10.4} {:>11.4e} {:>11} {:>13} {:>11}",
        label,
        weight,
        f.coupling_efficiency,
        f.p0,
        fmt_list(&f.smf_ni),
        fmt_list(&f.pixel_aperture_ni),
        fmt_list(&f.mean_disc_ni)
    );
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim_run::tests::figures;
    use efc_optics::report::ChannelReport;

    /// `text` without the tables whose header line is one of `headers`
    /// (a table runs to the next header line).
    fn without_tables(text: &str, headers: &[&str]) -> String {
        let mut keep = true;
        let mut out = String::new();
        for line in text.lines() {
            if line.starts_with('[') {
                keep = !headers.contains(&line.trim());
            }
            if keep {
                out.push_str(line);
                out.push('\n');
            }
        }
        out
    }

    /// The round trip of the measured maps: `efcctl model --save-dir`
    /// writes the shipped bench's seeded maps; a configuration without the
    /// PSD maps that names those files as `phase_map` (rad at λ0) and
    /// `amplitude_map` gives the same bench: every SMF NI per wavelength
    /// equal to 1e-12 relative (the maps are read back bit for bit).
    #[test]
    fn the_saved_maps_read_back_as_file_maps_give_the_same_bench() {
        let dir = crate::scratch("maps-round-trip");
        let shipped = Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../config/hcst-t.toml"
        ));
        let cfg = Config::load(shipped).unwrap();
        let req = |config, save_dir| ModelRequest {
            config,
            phase: None,
            amplitude: None,
            bands: &[BandKind::Mono],
            save_dir,
        };
        let seeded = evaluate(&cfg, &req(shipped, Some(&dir))).unwrap();
        let text = std::fs::read_to_string(shipped).unwrap();
        let mut text = without_tables(
            &text,
            &[
                "[[optics.aberrations.surfaces]]",
                "[optics.aberrations.amplitude]",
            ],
        );
        text.push_str(
            "\n[optics.aberrations.phase_map]\nfile = \"aberration_phase.fits\"\nunit = \"rad\"\n\
             \n[optics.aberrations.amplitude_map]\nfile = \"aberration_amplitude.fits\"\n",
        );
        let path = dir.join("config.toml");
        std::fs::write(&path, text).unwrap();
        let files = Config::load(&path).unwrap();
        assert!(files.optics.aberrations.surfaces.is_empty());
        assert!(files.optics.aberrations.amplitude.is_none());
        let read = evaluate(&files, &req(&path, None)).unwrap();
        assert_eq!(
            read.aberrations,
            "from [optics.aberrations] with aberration_phase.fits, aberration_amplitude.fits"
        );
        let ni = |o: &ModelOutput| -> Vec<f64> {
            let r = &o.bands[0].report;
            r.channels
                .iter()
                .flat_map(|c| c.figures.smf_ni.clone())
                .chain(r.band.smf_ni.clone())
                .collect()
        };
        let (a, b) = (ni(&seeded), ni(&read));
        assert_eq!(a.len(), b.len());
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() <= 1e-12 * x.abs(), "{x} vs {y}");
        }
        let (fa, fb) = (&seeded.bands[0].report.band, &read.bands[0].report.band);
        assert!((fa.p0 - fb.p0).abs() <= 1e-12 * fa.p0);
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn both_bands_are_mono_then_broad() {
        assert_eq!(BandChoice::Both.kinds(), [BandKind::Mono, BandKind::Broad]);
        assert_eq!(BandChoice::Broad.kinds(), [BandKind::Broad]);
    }

    #[test]
    fn the_tables_have_a_row_per_wavelength_then_the_band() {
        let mut two_fibers = figures(1e-6);
        two_fibers.mean_disc_ni.push(1e-6);
        let out = ModelOutput {
            bench: "b".into(),
            config: "c.toml".into(),
            pupil_samples: 64,
            aberrations: "none".into(),
            bands: vec![BandOutput {
                name: BandKind::Mono,
                build_seconds: 1.0,
                evaluate_seconds: 0.5,
                report: ModelReport {
                    channels: vec![ChannelReport {
                        wavelength_nm: 650.0,
                        weight: 1.0,
                        figures: two_fibers.clone(),
                    }],
                    band: two_fibers,
                },
            }],
            total_seconds: 2.0,
        };
        let t = out.tables();
        let lines: Vec<&str> = t.lines().collect();
        assert_eq!(
            lines[0],
            "bench b (c.toml), 64 pupil samples, aberrations none"
        );
        assert_eq!(lines[1], "");
        assert_eq!(
            lines[2],
            "band Mono: model built in 1.000 s, evaluated in 0.500 s"
        );
        assert_eq!(
            lines[4],
            "    650.00   1.000     0.8000   5.0000e-1    1.000e-6      2.000e-6 4.000e-6,1.000e-6"
        );
        assert_eq!(
            lines[5],
            "      band             0.8000   5.0000e-1    1.000e-6      2.000e-6 4.000e-6,1.000e-6"
        );
        assert_eq!(lines[7], "total time 2.000 s");
        assert!(t.ends_with("s\n"));
        assert_eq!(out.text(false).unwrap(), t);
        let text = out.text(true).unwrap();
        assert!(text.ends_with("}\n"));
        let json: serde_json::Value = serde_json::from_str(&text).unwrap();
        assert_eq!(json["bands"][0]["name"], "mono");
        assert_eq!(json["bands"][0]["channels"][0]["smf_ni"][0], 1e-6);
    }
}
