//! The products of a run over the bus (`efcctl run`): the telemetry of
//! `loop/status` ([`Row`], written to `iterations.csv` row by row, [`Csv`]),
//! the PSF before and after (the unprobed camera frames of the first and
//! the last iteration, [`Follow`]), the last DM state, and the products
//! written from them at the end ([`write_products`]).

use crate::RunsError;
use crate::cubes;
use crate::fits_meta::{FitsMeta, camera_wcs};
use crate::products;
use efc_bus::schema::{FrameHeader, LoopStatus, MeasureRole};
use efc_bus::topics::{DmApplied, Frame, Measure};
use efc_bus::{BusError, MsgSubscriber, SliceSubscriber};
use efc_io::plot::{PALETTE, Series};
use efc_wfsc::jacobian::pixels_in_disc;
use nalgebra::{DMatrix, DVector};
use std::io::Write as _;
use std::path::{Path, PathBuf};

/// One line of telemetry (one `loop/status` of an iteration).
#[derive(Debug, Clone, PartialEq)]
pub struct Row {
    /// Iteration.
    pub iteration: u64,
    /// SMF NI measured (NaN: no valid value).
    pub ni_smf: f64,
    /// Mean camera NI over the dark-hole pixels (NaN without a frame).
    pub ni_camera: f64,
    /// DM RMS [m].
    pub dm_rms_m: f64,
    /// DM P-V [m].
    pub dm_pv_m: f64,
    /// Time since the start of the run [s].
    pub t_s: f64,
    /// DM states measured in the run up to this iteration's report.
    pub dm_states: u64,
    /// Behind a detector of several channels, each channel's SMF NI (NaN:
    /// no spectrum seen), in the order of [`Csv`]'s channel columns; empty
    /// behind a photodiode of one fiber.
    pub channels: Vec<f64>,
}

impl Row {
    /// The row of iteration status `s`, `t_s` [s] after the run's start (a
    /// negative NI, no result, is NaN).
    pub fn of(s: &LoopStatus, t_s: f64) -> Row {
        let valid = |ni: f64| efc_wfsc::metrics::reportable_ni(ni).unwrap_or(f64::NAN);
        Row {
            iteration: s.iteration,
            ni_smf: valid(s.ni_smf),
            ni_camera: valid(s.ni_camera),
            dm_rms_m: s.dm_rms_m,
            dm_pv_m: s.dm_pv_m,
            t_s,
            dm_states: u64::from(s.dm_states),
            channels: Vec::new(),
        }
    }

    /// Its line of `iterations.csv` (heights in nm), with its newline.
    pub fn csv_line(&self) -> String {
        let mut line = format!(
            "{},{:e},{:e},{},{},{},{}",
            self.iteration,
            self.ni_smf,
            self.ni_camera,
            self.dm_rms_m * 1e9,
            self.dm_pv_m * 1e9,
            self.t_s,
            self.dm_states
        );
        for v in &self.channels {
            line.push_str(&format!(",{v:e}"));
        }
        line.push('\n');
        line
    }

    /// Its JSON object (`efcctl run --json`): the columns of
    /// `iterations.csv` by name, heights in nm, a NaN (no value) as
    /// `null`; the channels' under their column names `columns` (those of
    /// [`crate::spectral::ChannelReport::columns`]); no newline.
    pub fn json_line(&self, columns: &[String]) -> String {
        // serde_json writes a non-finite number as `null`.
        let mut j = serde_json::json!({
            "iteration": self.iteration,
            "smf_ni": self.ni_smf,
            "camera_ni": self.ni_camera,
            "dm_rms_nm": self.dm_rms_m * 1e9,
            "dm_pv_nm": self.dm_pv_m * 1e9,
            "t_s": self.t_s,
            "dm_states": self.dm_states,
        });
        for (name, v) in columns.iter().zip(&self.channels) {
            j[name] = serde_json::json!(v);
        }
        j.to_string()
    }
}

/// The progress line of iteration status `s`, `t_s` [s] after the start
/// (a negative NI printed as invalid, saying why).
pub fn progress_line(s: &LoopStatus, t_s: f64) -> String {
    use efc_wfsc::metrics::{InvalidNi, reportable_ni};
    let camera = match reportable_ni(s.ni_camera) {
        Ok(ni) => format!("  camera NI {ni:.3e}"),
        Err(InvalidNi::NonFinite(_)) => String::new(),
        Err(e) => format!("  camera NI invalid, {e}"),
    };
    let smf = match reportable_ni(s.ni_smf) {
        Ok(ni) => format!("{ni:.3e}"),
        Err(e) => format!("invalid, {e}"),
    };
    format!(
        "it {:3}  SMF NI {smf}{camera}  DM rms {:6.2} nm  t {:7.2} s",
        s.iteration,
        s.dm_rms_m * 1e9,
        t_s
    )
}

/// The first line of `iterations.csv`.
pub const CSV_HEADER: &str = "iteration,smf_ni,camera_ni,dm_rms_nm,dm_pv_nm,t_s,dm_states\n";

/// `iterations.csv`, a row appended as each iteration is reported; a row
/// that cannot be written whole is cut off again.
#[derive(Debug)]
pub struct Csv {
    file: std::fs::File,
    path: PathBuf,
    len: u64,
}

impl Csv {
    /// Creates the file at `path` with its header: [`CSV_HEADER`]'s
    /// columns, then `channels` (one per channel of a detector of several).
    pub fn create(path: PathBuf, channels: &[String]) -> Result<Csv, RunsError> {
        let mut file = std::fs::File::create(&path)
            .map_err(RunsError::io(format!("creating {}", path.display())))?;
        let mut header = CSV_HEADER.trim_end().to_string();
        for c in channels {
            header.push(',');
            header.push_str(c);
        }
        header.push('\n');
        file.write_all(header.as_bytes())
            .map_err(RunsError::io(format!("writing {}", path.display())))?;
        Ok(Csv {
            file,
            path,
            len: header.len() as u64,
        })
    }

    /// Appends row `r`; on a failure the file ends with the row before, and
    /// the message names the file.
    pub fn append(&mut self, r: &Row) -> Result<(), String> {
        let line = r.csv_line();
        match self.file.write_all(line.as_bytes()) {
            Ok(()) => {
                self.len += line.len() as u64;
                Ok(())
            }
            Err(e) => {
                let _ = self.file.set_len(self.len);
                Err(format!(
                    "{}: {e} (it ends with the row of the iteration before)",
                    self.path.display()
                ))
            }
        }
    }
}

/// Iteration and role of each measurement request, by `req_seq`.
pub type Roles = std::collections::BTreeMap<u64, (u64, Option<MeasureRole>)>;
/// A frame's header and pixels [ADU].
pub type FrameData = (FrameHeader, Vec<f32>);

/// What a run's observer takes in from the bus while it follows the run.
#[derive(Debug, Default)]
pub struct Follow {
    /// The measurement requests seen.
    pub roles: Roles,
    /// The PSF before: the last unprobed frame of iteration 0.
    pub first_frame: Option<FrameData>,
    /// The PSF after: the last unprobed frame of a later iteration.
    pub last_frame: Option<FrameData>,
    /// The last DM state applied [m per actuator].
    pub last_dm: Option<Vec<f64>>,
    /// The telemetry so far.
    pub rows: Vec<Row>,
    /// Behind a detector of several channels: the channels, and each
    /// iteration's SMF NI per channel.
    pub spectral: Option<(
        crate::spectral::ChannelReport,
        crate::spectral::SpectraByIteration,
    )>,
}

impl Follow {
    /// Takes in measurement requests, frames and DM states.
    pub fn take(
        &mut self,
        measure: &MsgSubscriber<Measure>,
        frames: &SliceSubscriber<Frame>,
        applied: &SliceSubscriber<DmApplied>,
    ) -> Result<(), BusError> {
        while let Some(r) = measure.receive()? {
            self.roles
                .insert(r.req_seq, (r.iteration, MeasureRole::from_u32(r.role)));
        }
        while let Some(f) = frames.receive()? {
            self.keep_frame((*f.header(), f.payload().to_vec()));
        }
        while let Some(s) = applied.receive()? {
            self.last_dm = Some(s.payload().to_vec());
        }
        Ok(())
    }

    /// Takes in the spectra of a detector of several channels (after the
    /// requests they answer, [`Self::take`]).
    pub fn take_spectra(
        &mut self,
        spectra: &SliceSubscriber<efc_bus::topics::PdSpectrum>,
    ) -> Result<(), BusError> {
        while let Some(s) = spectra.receive()? {
            let Some((report, by_it)) = self.spectral.as_mut() else {
                continue;
            };
            let h = *s.header();
            if let Some(&(it, role)) = self.roles.get(&h.req_seq) {
                by_it.take(report, it, role, &h, s.payload());
            }
        }
        Ok(())
    }

    /// Keeps `frame` as the PSF before (an unprobed frame of iteration 0)
    /// or after (a later unprobed frame); by arrival when its request is
    /// unknown.
    pub fn keep_frame(&mut self, frame: FrameData) {
        match self.roles.get(&frame.0.req_seq) {
            Some((0, Some(MeasureRole::Unprobed))) => self.first_frame = Some(frame),
            Some((_, Some(MeasureRole::Unprobed))) => self.last_frame = Some(frame),
            Some(_) => {}
            None if self.first_frame.is_none() => self.first_frame = Some(frame),
            None => self.last_frame = Some(frame),
        }
    }

    /// The last iteration reported (0 before any).
    pub fn done(&self) -> u64 {
        self.rows.last().map_or(0, |r| r.iteration)
    }
}

/// Writes the products other than `iterations.csv` (written row by row)
/// and the recording into `dir` from what `f` took in, each where
/// possible; returns what failed, each naming its file.
pub fn write_products(dir: &Path, cfg: &efc_config::Config, mode: &str, f: Follow) -> Vec<String> {
    let mut problems = Vec::new();
    let band = efc_optics::Band::mono(cfg.optics.lambda0_nm);
    let bench = match efc_optics::Bench::new(&cfg.optics, &band) {
        Ok(b) => Some(b),
        Err(e) => {
            problems.push(format!("the bench model for dm.fits and the PSFs: {e}"));
            None
        }
    };
    let mut attempt = |what: &str, r: Result<(), RunsError>| {
        if let Err(e) = r {
            let (path, e) = (dir.join(what).display().to_string(), crate::chain(&e));
            // Named once: some writers name their file themselves.
            problems.push(if e.contains(&path) {
                e
            } else {
                format!("{path}: {e}")
            });
        }
    };
    let rows = &f.rows;
    if !rows.is_empty() {
        let mut series = vec![Series {
            label: if f.spectral.is_some() {
                "SMF NI (band, fiber 0)".into()
            } else {
                "SMF NI (photodiode)".into()
            },
            x: rows.iter().map(|r| r.iteration as f64).collect(),
            y: rows.iter().map(|r| r.ni_smf.max(1e-30)).collect(),
            color: PALETTE[0],
            marker: true,
        }];
        let cam: Vec<&Row> = rows.iter().filter(|r| r.ni_camera.is_finite()).collect();
        if !cam.is_empty() {
            series.push(Series {
                label: "camera NI (dark-hole mean)".into(),
                x: cam.iter().map(|r| r.iteration as f64).collect(),
                y: cam.iter().map(|r| r.ni_camera.max(1e-30)).collect(),
                color: PALETTE[1],
                marker: true,
            });
        }
        let title = format!(
            "{}: {mode} EFC over the bus, {} estimator",
            cfg.bench.name, cfg.estimator.kind
        );
        let mut with_channels = series.clone();
        if let Some((report, _)) = &f.spectral {
            with_channels.extend(crate::spectral::channel_series(report, rows));
            attempt(
                crate::spectral::SPECTRUM_PLOT,
                crate::spectral::spectrum_plot(dir, &title, report, rows),
            );
        }
        attempt(
            products::NI_PLOT,
            products::ni_plot(dir, &title, &with_channels),
        );
        // The same NI against what it cost: DM states measured, and time.
        let smf = |x: Vec<f64>| Series {
            x,
            ..series[0].clone()
        };
        let by_states = [smf(rows.iter().map(|r| r.dm_states as f64).collect())];
        attempt(
            products::NI_STATES_PLOT,
            products::ni_against(
                dir,
                products::NI_STATES_PLOT,
                &title,
                "DM states measured",
                &by_states,
            ),
        );
        let by_time = [smf(rows.iter().map(|r| r.t_s).collect())];
        attempt(
            products::NI_TIME_PLOT,
            products::ni_against(
                dir,
                products::NI_TIME_PLOT,
                &title,
                "time since the run's start [s]",
                &by_time,
            ),
        );
    }
    let Some(bench) = bench else {
        return problems;
    };
    if let Some(u) = f.last_dm {
        let surface = bench.dm().surface(&DVector::from_column_slice(&u));
        let nm = surface.map(|v| v * 1e9);
        let last = rows.last().map(|r| r.iteration);
        let meta = FitsMeta {
            iteration: last,
            ..products::meta(dir, &bench)
        };
        attempt(products::DM_FITS, products::dm_fits(dir, &nm, &meta));
        attempt(
            products::DM_COMMAND_FITS,
            products::dm_command_fits(dir, &u, bench.dm().params().n_act, &meta),
        );
        attempt(
            products::DM_PNG,
            products::dm_png(dir, &nm, bench.dm().grid()),
        );
    }
    let cubes_failed = write_cubes(dir, cfg, mode, &bench);
    let cam = efc_hw::detectors::CameraModel::new(cfg.plant.camera.as_ref(), cfg.camera.exposure_s);
    for (name, frame) in [("psf_before", f.first_frame), ("psf_after", f.last_frame)] {
        let Some((h, px)) = frame else { continue };
        let n = h.width as usize;
        let e_peak = cam.electrons_at_peak(h.exposure_s);
        let off = cam.offset_adu();
        let img = DMatrix::from_fn(n, n, |i, j| (px[i * n + j] as f64 - off) / e_peak);
        let meta = FitsMeta {
            date_obs: Some(wall_time(h.t_acq_ns)),
            iteration: f.roles.get(&h.req_seq).map(|r| r.0),
            exptime_s: Some(h.exposure_s),
            ..products::meta(dir, &bench)
        };
        attempt(
            &format!("{name}.fits"),
            products::psf(dir, name, &bench, &img, &meta),
        );
    }
    problems.extend(cubes_failed);
    problems
}

/// The run's recording's file in its directory.
pub const RECORDING: &str = "bus.efcrec";

/// Writes the per-iteration products ([`crate::cubes`]) of the run in
/// `dir` of `cfg` in loop mode `mode` (`fiber`, `pixel`) on its model
/// `bench` from its recording (none without one); returns what failed.
pub fn write_cubes(
    dir: &Path,
    cfg: &efc_config::Config,
    mode: &str,
    bench: &efc_optics::Bench,
) -> Vec<String> {
    let path = dir.join(RECORDING);
    if !path.exists() {
        return Vec::new();
    }
    let t = match crate::traffic::read(&path) {
        Ok(t) => t,
        Err(e) => return vec![crate::chain(&e)],
    };
    let meta = products::meta(dir, bench);
    let (dm, ppl) = (bench.dm().params(), bench.params().camera.pixels_per_lam0_d);
    let act = cubes::actuator_wcs(dm.n_act, dm.act_across_pupil);
    let n_cam = bench.params().camera.n_pixels;
    let dark_hole = (mode == "pixel").then(|| cubes::DarkHolePixels {
        n: n_cam,
        pixels: bench
            .params()
            .fibers
            .iter()
            .flat_map(|f| {
                pixels_in_disc(
                    bench,
                    f.position_lam0_d,
                    cfg.control.dark_hole_radius_lam0_d,
                )
            })
            .collect(),
        wcs: camera_wcs(n_cam, ppl),
    });
    let frame_n = t.frames.first().map_or(n_cam, |f| f.header.width as usize);
    let results = [
        (
            cubes::DM_COMMANDS_FITS,
            cubes::dm_commands_fits(dir, dm.n_act, &t.dm_planes, act, &meta),
        ),
        (
            cubes::ESTIMATES_FITS,
            cubes::estimates_fits(dir, &t.estimates, dark_hole.as_ref(), &meta),
        ),
        (
            cubes::FRAMES_FITS,
            cubes::frames_fits(dir, &t.frames, camera_wcs(frame_n, ppl), &meta),
        ),
    ];
    results
        .into_iter()
        .filter_map(|(file, r)| {
            r.err()
                .map(|e| format!("{}: {}", dir.join(file).display(), crate::chain(&e)))
        })
        .collect()
}

/// The wall-clock time of `t_ns`, a time of the bus's monotonic clock [ns]
/// in the past of this boot.
fn wall_time(t_ns: u64) -> std::time::SystemTime {
    let ago = std::time::Duration::from_nanos(efc_bus::clock::now_ns().saturating_sub(t_ns));
    let now = std::time::SystemTime::now();
    now.checked_sub(ago).unwrap_or(now)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(req_seq: u64) -> FrameData {
        let h = FrameHeader {
            req_seq,
            ..Default::default()
        };
        (h, vec![req_seq as f32])
    }

    #[test]
    fn the_psfs_are_the_unprobed_frames_of_the_first_and_the_last_iteration() {
        let mut f = Follow::default();
        f.roles.insert(1, (0, Some(MeasureRole::Unprobed)));
        f.roles.insert(2, (0, Some(MeasureRole::Probe)));
        f.roles.insert(3, (1, Some(MeasureRole::Unprobed)));
        f.roles.insert(4, (2, Some(MeasureRole::Unprobed)));
        for s in [1, 2, 3, 4] {
            f.keep_frame(frame(s));
        }
        assert_eq!(f.first_frame.as_ref().unwrap().0.req_seq, 1);
        assert_eq!(f.last_frame.as_ref().unwrap().0.req_seq, 4);
        // Unknown requests: by arrival.
        let mut g = Follow::default();
        g.keep_frame(frame(9));
        g.keep_frame(frame(8));
        assert_eq!(g.first_frame.unwrap().0.req_seq, 9);
        assert_eq!(g.last_frame.unwrap().0.req_seq, 8);
    }

    #[test]
    fn a_row_is_one_csv_line_in_nm_and_a_negative_ni_is_nan() {
        let s = LoopStatus {
            iteration: 3,
            ni_smf: -1e-9,
            ni_camera: 2e-8,
            dm_rms_m: 1.5e-9,
            dm_pv_m: 4e-9,
            dm_states: 17,
            ..Default::default()
        };
        let r = Row::of(&s, 0.5);
        assert!(r.ni_smf.is_nan());
        assert_eq!(r.csv_line(), "3,NaN,2e-8,1.5,4,0.5,17\n");
        assert!(progress_line(&s, 0.5).contains("SMF NI invalid"));
        let dir = std::env::temp_dir().join(format!("efc-csv-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut csv = Csv::create(dir.join("iterations.csv"), &[]).unwrap();
        csv.append(&r).unwrap();
        let text = std::fs::read_to_string(dir.join("iterations.csv")).unwrap();
        assert_eq!(text, format!("{CSV_HEADER}3,NaN,2e-8,1.5,4,0.5,17\n"));
        // A detector of several channels: a column each, in the JSON by name.
        let cols = ["smf_ni_600.0nm".to_string(), "smf_ni_650.0nm".to_string()];
        let mut csv = Csv::create(dir.join("iterations.csv"), &cols).unwrap();
        let two = Row {
            channels: vec![1e-9, f64::NAN],
            ..r
        };
        csv.append(&two).unwrap();
        let text = std::fs::read_to_string(dir.join("iterations.csv")).unwrap();
        let header = CSV_HEADER.trim_end();
        assert_eq!(
            text,
            format!("{header},smf_ni_600.0nm,smf_ni_650.0nm\n3,NaN,2e-8,1.5,4,0.5,17,1e-9,NaN\n")
        );
        let j: serde_json::Value = serde_json::from_str(&two.json_line(&cols)).unwrap();
        assert_eq!(
            (j["smf_ni_600.0nm"].as_f64(), j["smf_ni_650.0nm"].is_null()),
            (Some(1e-9), true)
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}
