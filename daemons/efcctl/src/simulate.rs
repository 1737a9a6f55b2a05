//! `efcctl simulate`: the in-process closed loop of efc-wfsc on a bench
//! configuration, and the tip-tilt sensitivity study.

use crate::InputError;
use crate::maps::{card, to_image, write_fits};
use anyhow::Context;
use efc_config::{BandKind, Config};
use efc_io::fits::CardValue;
use efc_io::plot::{PALETTE, PlotOptions, Series, write_line_plot};
use efc_io::render::{Colormap, Marker, Scale, write_png};
use efc_optics::{Band, Bench};
use efc_wfsc::sim::{EstimatorKind, IterationRecord, Mode, PlantParams, SimSettings, Simulation};
use nalgebra::DMatrix;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Arguments shared by the closed loop and the studies.
#[derive(clap::Args, Debug, Clone)]
pub struct LoopArgs {
    /// Bench configuration file (TOML).
    #[arg(long)]
    config: PathBuf,
    /// Sense and null the fibxels (fiber) or camera pixels in a dark hole (pixel).
    #[arg(long, default_value = "fiber", value_parser = ["fiber", "pixel"])]
    mode: String,
    /// Field estimator.
    #[arg(long, default_value = "pairwise", value_parser = ["perfect", "pairwise"])]
    estimator: String,
    /// Number of control iterations.
    #[arg(long, default_value_t = 10)]
    iterations: usize,
    /// Light the truth is evaluated in.
    #[arg(long, default_value = "mono", value_parser = ["mono", "broad"])]
    band: String,
    /// Wavelengths the Jacobian spans (and the estimator's spectral channels).
    #[arg(long, default_value = "mono", value_parser = ["mono", "broad"])]
    control_band: String,
    /// Seed of the noise and of the actuator gain errors.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Ignore [plant]: truth = model, noiseless.
    #[arg(long)]
    ideal_plant: bool,
    /// Output directory (created).
    #[arg(long)]
    out: PathBuf,
}

/// Arguments of `efcctl simulate`.
#[derive(clap::Args, Debug)]
#[command(args_conflicts_with_subcommands = true)]
pub struct SimulateArgs {
    #[command(subcommand)]
    study: Option<Study>,
    #[command(flatten)]
    run: Option<LoopArgs>,
}

#[derive(clap::Subcommand, Debug)]
enum Study {
    /// The paper's Fig. 5: after a fiber-EFC null, displace the fiber in 8
    /// directions by 0 to 1 % λ0/D and record the SMF NI at λ0 and the band edges.
    Tiptilt(LoopArgs),
}

struct Prepared {
    cfg: Config,
    text: String,
    eval: Band,
    control: Band,
    settings: SimSettings,
}

fn prepare(a: &LoopArgs) -> anyhow::Result<Prepared> {
    let cfg = Config::load(&a.config).map_err(|e| InputError(e.to_string()))?;
    let text = std::fs::read_to_string(&a.config)?;
    let kind = |s: &str| {
        if s == "broad" {
            BandKind::Broad
        } else {
            BandKind::Mono
        }
    };
    let band = |k| {
        cfg.band(k)
            .map_err(|e| InputError(format!("{}: {e}", a.config.display())))
    };
    let eval = band(kind(&a.band))?;
    let control = band(kind(&a.control_band))?;
    let settings = SimSettings {
        mode: if a.mode == "pixel" {
            Mode::Pixel
        } else {
            Mode::Fiber
        },
        estimator: if a.estimator == "perfect" {
            EstimatorKind::Perfect
        } else {
            EstimatorKind::Pairwise
        },
        iterations: a.iterations,
        control: cfg.control.clone(),
        plant: if a.ideal_plant {
            PlantParams::default()
        } else {
            cfg.plant.clone()
        },
        seed: a.seed,
    };
    if !a.ideal_plant && (cfg.plant.vortex_leakage > 0.0 || cfg.plant.opposite_polarization > 0.0) {
        eprintln!(
            "note: efcctl simulate does not model [plant] vortex_leakage and opposite_polarization \
             (the daemons' efc-plant does); they are ignored here"
        );
    }
    Ok(Prepared {
        cfg,
        text,
        eval,
        control,
        settings,
    })
}

/// Run `efcctl simulate`.
pub fn run(args: &SimulateArgs) -> anyhow::Result<()> {
    match (&args.study, &args.run) {
        (Some(Study::Tiptilt(a)), _) => tiptilt(a),
        (None, Some(a)) => closed_loop(a).map(|_| ()),
        (None, None) => Err(InputError(
            "simulate needs --config and --out (see efcctl simulate --help)".into(),
        )
        .into()),
    }
}

fn build(a: &LoopArgs, p: &Prepared) -> anyhow::Result<Simulation> {
    Simulation::new(&p.cfg.optics, &p.eval, &p.control, p.settings.clone())
        .map_err(|e| InputError(format!("{}: {e}", a.config.display())).into())
}

fn line(r: &IterationRecord) -> String {
    format!(
        "it {:3}  SMF NI {:.3e}  pix-ap NI {:.3e}  mean NI {:.3e}  DM rms {:6.2} nm  est err {:.2e}  log10reg {:5.1}  clipped {}",
        r.iteration,
        r.band.smf_ni[0],
        r.band.pixel_aperture_ni[0],
        r.band.mean_disc_ni[0],
        r.dm.rms_m * 1e9,
        r.estimate_error,
        r.log10reg,
        r.clipped
    )
}

fn closed_loop(a: &LoopArgs) -> anyhow::Result<(Simulation, Vec<IterationRecord>)> {
    let t0 = Instant::now();
    let p = prepare(a)?;
    std::fs::create_dir_all(&a.out)
        .with_context(|| format!("cannot create {}", a.out.display()))?;
    std::fs::write(a.out.join("config.toml"), &p.text)?;
    std::fs::write(
        a.out.join("run.txt"),
        format!(
            "mode {}\nestimator {}\niterations {}\nband {}\ncontrol_band {}\nseed {}\nideal_plant {}\n",
            a.mode, a.estimator, a.iterations, a.band, a.control_band, a.seed, a.ideal_plant
        ),
    )?;
    let mut sim = build(a, &p)?;
    println!(
        "{} {} EFC, {} estimator, truth in {} light ({} λ), control over {} λ, {} actuators controlled (setup {:.2} s)",
        p.cfg.bench.name,
        a.mode,
        a.estimator,
        a.band,
        p.eval.wavelengths_m.len(),
        p.control.wavelengths_m.len(),
        sim.controlled().len(),
        t0.elapsed().as_secs_f64()
    );
    let before = camera_ni(sim.truth(), &sim.true_surface(&sim.command));
    let recs = sim
        .run(|r| println!("{}", line(r)))
        .map_err(|e| anyhow::anyhow!("simulation failed: {e}"))?;
    let after = camera_ni(sim.truth(), &sim.true_surface(&sim.command));
    write_csv(&a.out.join("iterations.csv"), &recs)?;
    plot_ni(
        &a.out.join("ni.png"),
        &recs,
        &format!("{} {} EFC, {} light", p.cfg.bench.name, a.mode, a.band),
    )?;
    let surface = sim.true_surface(&sim.command);
    let nm = surface.map(|v| v * 1e9);
    let unit = card("BUNIT", CardValue::Str("nm".into()), "DM surface");
    write_fits(&a.out.join("dm.fits"), &nm, &[unit])?;
    let max_abs = nm.amax().max(1e-3);
    write_png(
        &a.out.join("dm.png"),
        &to_image(&nm),
        Scale::SymmetricLinear { max_abs },
        Colormap::Diverging,
        &[],
        4,
    )?;
    save_psf(&a.out, "psf_before", sim.truth(), &before)?;
    save_psf(&a.out, "psf_after", sim.truth(), &after)?;
    println!(
        "wrote {} ({:.2} s)",
        a.out.display(),
        t0.elapsed().as_secs_f64()
    );
    Ok((sim, recs))
}

/// Band-averaged camera image in normalized intensity for DM surface `s`.
fn camera_ni(bench: &Bench, s: &DMatrix<f64>) -> DMatrix<f64> {
    let n = bench.params().camera.n_pixels;
    let mut img = DMatrix::zeros(n, n);
    for (c, ch) in bench.channels().iter().enumerate() {
        let out = bench.propagate(c, s);
        img += bench.camera_field(c, &out.lyot).intensity() * (ch.weight / ch.peak);
    }
    img
}

pub(crate) fn save_psf(
    dir: &Path,
    name: &str,
    bench: &Bench,
    img: &DMatrix<f64>,
) -> anyhow::Result<()> {
    let ppl = bench.params().camera.pixels_per_lam0_d;
    let n = bench.params().camera.n_pixels;
    let cards = [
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
        card(
            "CRPIX1",
            CardValue::Int((n / 2 + 1) as i64),
            "optical axis (1-based)",
        ),
        card(
            "CRPIX2",
            CardValue::Int((n / 2 + 1) as i64),
            "optical axis (1-based)",
        ),
    ];
    write_fits(&dir.join(format!("{name}.fits")), img, &cards)?;
    let markers: Vec<Marker> = bench
        .params()
        .fibers
        .iter()
        .map(|f| Marker {
            x: (n / 2) as f64 + f.position_lam0_d[0] * ppl,
            y: (n / 2) as f64 + f.position_lam0_d[1] * ppl,
            radius: bench.params().metrics.aperture_radius_lam0_d * ppl,
        })
        .collect();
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

fn write_csv(path: &Path, recs: &[IterationRecord]) -> anyhow::Result<()> {
    let mut s = String::new();
    let nf = recs[0].band.smf_ni.len();
    let mut header = vec!["iteration".to_string()];
    for f in 0..nf {
        header.extend([
            format!("smf_ni_f{f}"),
            format!("pixel_aperture_ni_f{f}"),
            format!("mean_ni_f{f}"),
        ]);
    }
    for (wl, _) in &recs[0].per_wavelength {
        for f in 0..nf {
            header.extend([
                format!("smf_ni_f{f}_{wl:.1}nm"),
                format!("pixel_aperture_ni_f{f}_{wl:.1}nm"),
                format!("mean_ni_f{f}_{wl:.1}nm"),
            ]);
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
    writeln!(s, "{}", header.join(","))?;
    for r in recs {
        let mut row = vec![r.iteration.to_string()];
        let push = |row: &mut Vec<String>, fig: &efc_optics::report::Figures| {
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
        writeln!(s, "{}", row.join(","))?;
    }
    std::fs::write(path, s).with_context(|| format!("cannot write {}", path.display()))?;
    Ok(())
}

fn plot_ni(path: &Path, recs: &[IterationRecord], title: &str) -> anyhow::Result<()> {
    let x: Vec<f64> = recs.iter().map(|r| r.iteration as f64).collect();
    let series = vec![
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
    let opts = PlotOptions {
        width: 800,
        height: 560,
        title: title.into(),
        x_label: "iteration".into(),
        y_label: "normalized intensity".into(),
        log_y: true,
    };
    write_line_plot(path, &series, &opts)?;
    Ok(())
}

/// The tip-tilt study (paper §5.1, Fig. 5).
fn tiptilt(a: &LoopArgs) -> anyhow::Result<()> {
    if a.mode != "fiber" {
        return Err(InputError(
            "the tip-tilt study runs after a fiber-EFC null: use --mode fiber".into(),
        )
        .into());
    }
    let (sim, _) = closed_loop(a)?;
    let p = prepare(a)?;
    // λ0 and the band edges.
    let band = p
        .cfg
        .band(BandKind::Broad)
        .map_err(|e| InputError(e.to_string()))?;
    let lam0 = p.cfg.optics.lambda0_nm * 1e-9;
    let wls = [
        band.wavelengths_m[0],
        lam0,
        band.wavelengths_m[band.wavelengths_m.len() - 1],
    ];
    let study_band = Band {
        wavelengths_m: wls.to_vec(),
        weights: vec![1.0 / 3.0; 3],
    };
    let mut study = Simulation::new(&p.cfg.optics, &study_band, &p.control, p.settings.clone())
        .map_err(|e| InputError(e.to_string()))?;
    study.command = sim.command.clone();
    let offsets: Vec<f64> = (0..=10).map(|i| i as f64 * 0.001).collect();
    let mut csv = String::from("direction_deg,offset_lam0_d");
    for wl in wls {
        write!(csv, ",smf_ni_{:.1}nm", wl * 1e9)?;
    }
    csv.push('\n');
    let mut series = Vec::new();
    for d in 0..8 {
        let th = d as f64 * std::f64::consts::FRAC_PI_4;
        let mut at_lam0 = Vec::new();
        for &r in &offsets {
            let ni = study.displaced_smf_ni([r * th.cos(), r * th.sin()]);
            write!(csv, "{},{r}", d * 45)?;
            for v in &ni {
                write!(csv, ",{v:e}")?;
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
    std::fs::write(a.out.join("tiptilt.csv"), csv)?;
    let opts = PlotOptions {
        width: 800,
        height: 560,
        title: format!("SMF NI at {:.0} nm vs fiber displacement", lam0 * 1e9),
        x_label: "displacement [% lambda0/D]".into(),
        y_label: "SMF NI".into(),
        log_y: true,
    };
    write_line_plot(&a.out.join("tiptilt.png"), &series, &opts)?;
    println!("wrote {}/tiptilt.csv and tiptilt.png", a.out.display());
    Ok(())
}
