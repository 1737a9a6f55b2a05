//! What `efcctl status` shows of an instance, as data: the launcher and
//! the configuration it fixed ([`launcher_view`]), then the daemons heard
//! on the bus with the launcher's records of them ([`crate::status_table`]), the loop's latest
//! status and the iceoryx2 files of the prefix ([`bus_view`]). Each part
//! displays as the lines `efcctl status` prints.

use crate::LaunchError;
use crate::instance::{FixedConfig, fixed_config};
use crate::state::{self, Record, launcher_gone, orphans, running_launcher};
use crate::status_table::{Row, rows, table};
use efc_bus::topics::{LoopSpectrum, Status};
use efc_bus::{Bus, BusParams, Monitor, Sizing};
use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// The launcher of an instance.
#[derive(Debug, Clone, PartialEq)]
pub enum Launcher {
    /// It runs, as process `pid`.
    Running(u32),
    /// Neither it nor a daemon of it runs.
    NotRunning,
    /// It is gone while its daemons run.
    Gone {
        /// What to say of it ([`launcher_gone`]).
        message: String,
        /// Its daemons still running: (name, pid), in stop order.
        daemons: Vec<(String, u32)>,
    },
}

/// The launcher of an instance and the configuration it fixed; displayed
/// as the first lines of `efcctl status`.
#[derive(Debug, Clone, PartialEq)]
pub struct LauncherView {
    /// The instance.
    pub instance: String,
    /// Its state directory.
    pub dir: PathBuf,
    /// The launcher.
    pub launcher: Launcher,
    /// The configuration fixed at `efcctl up` and the file it was copied
    /// from, while the launcher or its daemons run.
    pub config: Option<(FixedConfig, Option<PathBuf>)>,
}

/// The launcher of `instance` (state in `dir`).
pub fn launcher_view(instance: &str, dir: &Path) -> LauncherView {
    let launcher = match running_launcher(dir) {
        Some(pid) => Launcher::Running(pid),
        None => match orphans(dir) {
            left if left.is_empty() => Launcher::NotRunning,
            daemons => Launcher::Gone {
                message: launcher_gone(instance, dir),
                daemons,
            },
        },
    };
    let config = fixed_config(dir).filter(|_| launcher != Launcher::NotRunning);
    LauncherView {
        instance: instance.to_string(),
        dir: dir.to_path_buf(),
        launcher,
        config,
    }
}

impl fmt::Display for LauncherView {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let i = &self.instance;
        match &self.launcher {
            Launcher::Running(pid) => writeln!(
                f,
                "launcher: running (pid {pid}), instance {i}, logs in {}",
                self.dir.display()
            )?,
            Launcher::NotRunning => writeln!(f, "launcher: not running (instance {i})")?,
            Launcher::Gone { message, daemons } => {
                let list: Vec<String> = daemons
                    .iter()
                    .map(|(n, p)| format!("{n} (pid {p})"))
                    .collect();
                writeln!(f, "{message}\n  its daemons still run: {}", list.join(", "))?;
            }
        }
        if let Some((fixed, origin)) = &self.config {
            let origin = origin
                .as_ref()
                .map_or(String::new(), |o| format!(", a copy of {}", o.display()));
            let (path, digest) = (fixed.path.display(), fixed.digest);
            writeln!(
                f,
                "config: {path} (sha256 {digest}{origin}), fixed at `efcctl up`"
            )?;
        }
        Ok(())
    }
}

/// What `efcctl status` shows of an instance's bus; displayed as its last
/// lines.
#[derive(Debug, Clone, PartialEq)]
pub struct BusView {
    /// The iceoryx2 file prefix.
    pub prefix: String,
    /// The iceoryx2 root directory.
    pub root_dir: PathBuf,
    /// The daemons heard, then those only in the launcher's records;
    /// `None` when the bus was not opened (no file of the prefix).
    pub daemons: Option<Vec<Row>>,
    /// The loop's latest status: iteration, SMF normalized intensity.
    pub loop_status: Option<(u64, f64)>,
    /// Behind several channels (a spectrometer, several fibers), each
    /// channel's SMF NI of that status's iteration (`loop/spectrum`):
    /// centre wavelength [m], fiber, NI; empty otherwise.
    pub channels: Vec<ChannelNi>,
    /// The prefix's files in `/dev/shm`.
    pub shm_files: usize,
    /// The prefix's files under the iceoryx2 root directory.
    pub root_files: usize,
}

/// One channel's SMF NI of the loop's latest status (`loop/spectrum`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ChannelNi {
    /// The channel's centre wavelength [m].
    pub wavelength_m: f64,
    /// The fiber (index in `[[optics.fibers]]`).
    pub fiber: usize,
    /// Its SMF normalized intensity.
    pub smf_ni: f64,
}

/// The channels of a `loop/spectrum` payload (`LOOP_SPECTRUM_FIELDS` a
/// channel: centre wavelength [m], fiber, NI); None if it is not whole.
pub fn channels_of(payload: &[f64]) -> Option<Vec<ChannelNi>> {
    use efc_bus::schema::LOOP_SPECTRUM_FIELDS;
    if !payload.len().is_multiple_of(LOOP_SPECTRUM_FIELDS) {
        return None;
    }
    payload
        .chunks_exact(LOOP_SPECTRUM_FIELDS)
        .map(|c| {
            let fiber = c[1];
            (fiber >= 0.0 && fiber.fract() == 0.0 && fiber < 1e6).then_some(ChannelNi {
                wavelength_m: c[0],
                fiber: fiber as usize,
                smf_ni: c[2],
            })
        })
        .collect()
}

/// Listens for `listen` to the bus of `params` and reads the launcher's
/// records in `records` (its state directory, if it runs) after, so that
/// they are at least as new as the heartbeats. The bus is opened only
/// when `running` or the prefix has files (opening it would leave files).
pub fn bus_view(
    params: &BusParams,
    sizing: Sizing,
    listen: Duration,
    records: Option<&Path>,
    running: bool,
) -> Result<BusView, LaunchError> {
    // Counted before this process opens its own node.
    let (shm, tree): (Vec<PathBuf>, Vec<PathBuf>) = params
        .files()
        .into_iter()
        .partition(|f| f.starts_with("/dev/shm"));
    let mut view = BusView {
        prefix: params.prefix.clone(),
        root_dir: params.root_dir(),
        daemons: None,
        loop_status: None,
        channels: Vec::new(),
        shm_files: shm.len(),
        root_files: tree.len(),
    };
    if view.shm_files + view.root_files == 0 && !running {
        return Ok(view);
    }
    let name = format!("efcctl-status-{}", std::process::id());
    let bus = Bus::open(params, &name, sizing)?;
    let mut mon = Monitor::new(&bus)?;
    let loop_status = bus.msg_subscriber::<Status>()?;
    let spectra = bus.subscriber::<LoopSpectrum>()?;
    let end = Instant::now() + listen;
    let mut report = mon.poll()?;
    while Instant::now() < end {
        mon.wait(end.saturating_duration_since(Instant::now()))?;
        report = mon.poll()?;
    }
    let records: BTreeMap<String, Record> = records
        .map(state::read_state)
        .unwrap_or_default()
        .into_iter()
        .map(|r| (r.name.clone(), r))
        .collect();
    view.daemons = Some(rows(&report, &records));
    while let Some(s) = loop_status.receive()? {
        view.loop_status = Some((s.iteration, s.ni_smf));
    }
    // The channels of that status's iteration (a spectrum of an older one
    // is not it; the status after a run's end repeats its last iteration).
    while let Some(s) = spectra.receive()? {
        if view.loop_status.map(|l| l.0) == Some(s.header().iteration)
            && let Some(c) = channels_of(s.payload())
        {
            view.channels = c;
        }
    }
    Ok(view)
}

impl fmt::Display for BusView {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match &self.daemons {
            None => writeln!(f, "daemons: none (no iceoryx2 file of the prefix)")?,
            Some(rows) => {
                write!(f, "{}", table(rows))?;
                match self.loop_status {
                    Some((it, ni)) => {
                        write!(f, "loop: iteration {it}, SMF NI {ni:.3e}")?;
                        if !self.channels.is_empty() {
                            let each: Vec<String> = (self.channels.iter())
                                .map(|c| {
                                    format!(
                                        "{:.1} nm fiber {}: {:.3e}",
                                        c.wavelength_m * 1e9,
                                        c.fiber,
                                        c.smf_ni
                                    )
                                })
                                .collect();
                            write!(f, " (channels: {})", each.join(", "))?;
                        }
                        writeln!(f)?;
                    }
                    None => writeln!(f, "loop: no status message")?,
                }
            }
        }
        let (shm, tree) = (self.shm_files, self.root_files);
        let nothing = if shm + tree == 0 {
            " (nothing left)"
        } else {
            ""
        };
        writeln!(
            f,
            "iceoryx2 files of prefix {:?}: {shm} in /dev/shm, {tree} under {}{nothing}",
            self.prefix,
            self.root_dir.display()
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A spectrum's channels are read 3 values each; a ragged payload or
    /// a fiber that is not an index is refused whole.
    #[test]
    fn loop_spectrum_channels_are_read_or_refused_whole() {
        let c = channels_of(&[6.0e-7, 0.0, 1e-7, 6.5e-7, 1.0, 2e-7]).unwrap();
        assert_eq!(c.len(), 2);
        assert_eq!((c[1].fiber, c[1].smf_ni), (1, 2e-7));
        assert!(channels_of(&[6.0e-7, 0.0]).is_none());
        assert!(channels_of(&[6.0e-7, 0.5, 1e-7]).is_none());
        assert!(channels_of(&[6.0e-7, f64::NAN, 1e-7]).is_none());
    }

    #[test]
    fn an_instance_without_a_launcher_or_files_has_nothing_to_show() {
        let dir = crate::test_dir("status");
        let v = launcher_view("i1", &dir);
        assert_eq!(v.to_string(), "launcher: not running (instance i1)\n");
        assert_eq!((v.launcher, v.config), (Launcher::NotRunning, None));
        let params = BusParams {
            instance: "status-test".into(),
            prefix: format!("st{}_", std::process::id()),
            root: Some(dir.join("iceoryx2")),
        };
        let v = bus_view(&params, Sizing::default(), Duration::ZERO, None, false).unwrap();
        let text = v.to_string();
        assert!(
            text.starts_with("daemons: none (no iceoryx2 file"),
            "{text}"
        );
        assert!(text.ends_with("/iceoryx2 (nothing left)\n"), "{text}");
        assert_eq!((v.daemons, v.shm_files + v.root_files), (None, 0));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
