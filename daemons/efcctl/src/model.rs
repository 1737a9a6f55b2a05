//! `efcctl model`: evaluate the optical model of a bench configuration.

use crate::InputError;
use anyhow::Context;
use efc_config::{BandKind, Config};
use efc_io::fits::CardValue;
use efc_io::render::{Colormap, Scale, write_png};
use efc_optics::report::Figures;
use efc_optics::{Aberrations, Bench, ModelReport, report};
use efc_runs::maps::{card, read_pupil_map, write_fits};
use nalgebra::DMatrix;
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Which band(s) `efcctl model` evaluates.
#[derive(Clone, Copy, Debug, clap::ValueEnum)]
enum BandChoice {
    /// `[bands.mono]`.
    Mono,
    /// `[bands.broad]`.
    Broad,
    /// Both, monochromatic first.
    Both,
}

/// Arguments of `efcctl model`.
#[derive(clap::Args, Debug)]
pub struct ModelArgs {
    /// Bench configuration file (TOML).
    #[arg(long)]
    config: PathBuf,
    /// Pupil phase map [rad at λ0] replacing the configured aberrations: a
    /// FITS image of pupil_samples × pupil_samples, cell-centred samples
    /// spanning exactly D, first row at y = −D/2, first column at x = −D/2.
    #[arg(long)]
    aberrations: Option<PathBuf>,
    /// Pupil fractional amplitude map (field × (1 + a)), same grid as the
    /// phase map; only with --aberrations.
    #[arg(long, requires = "aberrations")]
    amplitude: Option<PathBuf>,
    /// Which band(s) to evaluate.
    #[arg(long, value_enum, default_value_t = BandChoice::Both)]
    band: BandChoice,
    /// Print one JSON object instead of tables.
    #[arg(long)]
    json: bool,
    /// Write PSFs (coronagraphic and not) and the aberration maps as FITS and PNG here.
    #[arg(long)]
    save_dir: Option<PathBuf>,
}

#[derive(Serialize)]
struct BandOutput {
    /// Which band of the config.
    name: BandKind,
    /// Seconds to build the model (all wavelengths).
    build_seconds: f64,
    /// Seconds to evaluate the figures (all wavelengths).
    evaluate_seconds: f64,
    #[serde(flatten)]
    report: ModelReport,
}

#[derive(Serialize)]
struct Output {
    bench: String,
    config: String,
    pupil_samples: usize,
    aberrations: String,
    bands: Vec<BandOutput>,
    total_seconds: f64,
}

/// Run `efcctl model`.
pub fn run(args: &ModelArgs) -> anyhow::Result<()> {
    let t0 = Instant::now();
    let cfg = Config::load(&args.config).map_err(|e| InputError(e.to_string()))?;
    let n = cfg.optics.pupil_samples;
    let (ab, ab_desc) = match &args.aberrations {
        Some(p) => {
            let phase = read_pupil_map(p, "phase", n)?;
            let amplitude = match &args.amplitude {
                Some(a) => read_pupil_map(a, "amplitude", n)?,
                None => DMatrix::zeros(n, n),
            };
            (
                Aberrations {
                    phase_rad: phase,
                    amplitude,
                },
                format!("FITS {}", p.display()),
            )
        }
        None => (
            Aberrations::generate(&cfg.optics),
            "generated from [optics.aberrations]".into(),
        ),
    };
    let kinds: Vec<BandKind> = match args.band {
        BandChoice::Mono => vec![BandKind::Mono],
        BandChoice::Broad => vec![BandKind::Broad],
        BandChoice::Both => vec![BandKind::Mono, BandKind::Broad],
    };
    let flat = DMatrix::zeros(n, n);
    let mut bands = Vec::new();
    for kind in kinds {
        let band = cfg
            .band(kind)
            .map_err(|e| InputError(format!("{}: {e}", args.config.display())))?;
        let tb = Instant::now();
        let bench = Bench::with_aberrations(&cfg.optics, &band, &ab)
            .map_err(|e| InputError(format!("{}: {e}", args.config.display())))?;
        let build_seconds = tb.elapsed().as_secs_f64();
        let te = Instant::now();
        let rep = report(&bench, &flat);
        let evaluate_seconds = te.elapsed().as_secs_f64();
        if let Some(dir) = &args.save_dir {
            save_products(dir, &bench, kind, &flat)?;
        }
        bands.push(BandOutput {
            name: kind,
            build_seconds,
            evaluate_seconds,
            report: rep,
        });
    }
    if let Some(dir) = &args.save_dir {
        let lam0 = card(
            "LAMBDA0",
            CardValue::Float(cfg.optics.lambda0_nm),
            "reference wavelength [nm]",
        );
        let unit = card("BUNIT", CardValue::Str("rad".into()), "phase at LAMBDA0");
        write_fits(
            &dir.join("aberration_phase.fits"),
            &ab.phase_rad,
            &[lam0.clone(), unit],
        )?;
        let unit = card(
            "BUNIT",
            CardValue::Str("fraction".into()),
            "field = A (1 + a)",
        );
        write_fits(
            &dir.join("aberration_amplitude.fits"),
            &ab.amplitude,
            &[lam0, unit],
        )?;
    }
    let out = Output {
        bench: cfg.bench.name.clone(),
        config: args.config.display().to_string(),
        pupil_samples: n,
        aberrations: ab_desc,
        bands,
        total_seconds: t0.elapsed().as_secs_f64(),
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        print_tables(&out);
    }
    Ok(())
}

fn fmt_list(v: &[f64]) -> String {
    v.iter()
        .map(|x| format!("{x:.3e}"))
        .collect::<Vec<_>>()
        .join(",")
}

fn print_tables(out: &Output) {
    println!(
        "bench {} ({}), {} pupil samples, aberrations {}",
        out.bench, out.config, out.pupil_samples, out.aberrations
    );
    for b in &out.bands {
        println!();
        println!(
            "band {:?}: model built in {:.3} s, evaluated in {:.3} s",
            b.name, b.build_seconds, b.evaluate_seconds
        );
        println!(
            "{:>10} {:>7} {:>10} {:>11} {:>11} {:>13} {:>11}",
            "λ [nm]", "weight", "coupling", "P0", "SMF NI", "pix-ap NI", "disc NI"
        );
        for c in &b.report.channels {
            print_row(
                &format!("{:.2}", c.wavelength_nm),
                &format!("{:.3}", c.weight),
                &c.figures,
            );
        }
        print_row("band", "", &b.report.band);
    }
    println!();
    println!("total time {:.3} s", out.total_seconds);
}

fn print_row(label: &str, weight: &str, f: &Figures) {
    println!(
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

/// Band-averaged camera images in normalized intensity (coronagraphic and
/// non-coronagraphic), as FITS and PNG with the fibers marked.
fn save_products(
    dir: &Path,
    bench: &Bench,
    kind: BandKind,
    surface: &DMatrix<f64>,
) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let npix = bench.params().camera.n_pixels;
    let coro = efc_runs::sim_run::camera_ni(bench, surface);
    let mut noncoro = DMatrix::<f64>::zeros(npix, npix);
    for (c, ch) in bench.channels().iter().enumerate() {
        let e = bench.pupil_field(c, surface);
        noncoro += bench
            .camera_field(c, &bench.noncoronagraphic(&e))
            .intensity()
            * (ch.weight / ch.peak);
    }
    let markers = efc_runs::products::fiber_markers(bench);
    let tag = match kind {
        BandKind::Mono => "mono",
        BandKind::Broad => "broad",
    };
    let cards = efc_runs::products::psf_cards(bench);
    for (name, img) in [
        ("psf_coronagraphic", &coro),
        ("psf_noncoronagraphic", &noncoro),
    ] {
        write_fits(&dir.join(format!("{name}_{tag}.fits")), img, &cards)?;
        let png = dir.join(format!("{name}_{tag}.png"));
        write_png(
            &png,
            &efc_runs::maps::to_image(img),
            Scale::Log10 {
                min: -8.0,
                max: 0.0,
            },
            Colormap::Inferno,
            &markers,
            4,
        )
        .with_context(|| format!("cannot write {}", png.display()))?;
    }
    Ok(())
}
