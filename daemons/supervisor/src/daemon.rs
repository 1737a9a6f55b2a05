//! efc-supervisor: sequences the EFC loop, in fiber or pixel mode (the
//! mode travels with the start request). The run logic is efc-sequencer's
//! sans-IO state machine (the step plans, the fiber send-ahead rule, the
//! pixel retake, faults, retries, the run state machine); this daemon is
//! its bus adapter ([`bus`]) over the loop's model kits ([`model`]).
//!
//! It answers `control/request` (start, stop, pause, resume, status),
//! pauses the loop while a daemon it needs is unhealthy, and watches the
//! run's observer, the `efcctl run` that asked for it (its node
//! `efcctl-run-<start request seq>`, [`crate::observer::name`]): gone
//! without a word, the run ends; overdue, the loop waits for it. Every
//! loop/status states the DM RMS and P-V of a state `dm/applied` held: an
//! iteration's, that of the state its unprobed reading was taken of.
//!
//! Fiber mode measures with the photodiode (plus PSF frames at 1 % of the
//! configured exposure before and after). Pixel mode measures the
//! photodiode *and* a camera frame every time: the dark-hole intensities of
//! the unprobed frame schedule the probes, the photodiode keeps reporting
//! the SMF NI. Dark-hole frames use the configured exposure unless the
//! brightest dark-hole pixel (measured, or predicted from the probe plan)
//! would fill more than half the full well; a frame whose dark-hole pixels
//! saturate anyway is retaken at a tenth of the exposure, and the run
//! fails if they still saturate at the shortest exposure.

mod bus;
mod model;

use crate::DaemonArgs;
use efc_bus::Monitor;
use efc_bus::health::periods::{SUPERVISOR, SUPERVISOR_DEADLINE};
use efc_bus::roster::Daemon;
use efc_runtime::{Node, Startup, serve};
use efc_sequencer::health::Needs;
use efc_sequencer::{Params, Sequencer};
use std::time::Duration;

const NAME: &str = Daemon::Supervisor.name();

/// The roster's daemons that `keep` takes, by name.
fn names(keep: impl Fn(Daemon) -> bool) -> Vec<String> {
    let kept = Daemon::ALL.into_iter().filter(|&d| keep(d));
    kept.map(|d| d.name().to_string()).collect()
}

/// The daemon's entry point: its binary's `main` (the process's exit code).
pub fn main() -> std::process::ExitCode {
    serve(NAME, build)
}

fn build(s: &Startup<'_, DaemonArgs>) -> anyhow::Result<(bus::Supervisor, Node)> {
    let config = &s.setup.config;
    let kits = crate::kits(config)?;
    let node = s.node(SUPERVISOR)?;
    // What a run needs, from the roster: the daemons of the loop (the
    // camera in pixel mode only), and which of them hold its state.
    let needs = Needs {
        always: names(Daemon::needed_by_loop),
        pixel: names(Daemon::needed_in_pixel_mode_only),
        stateful: names(Daemon::stateful),
    };
    let mut monitor = Monitor::new(&node.bus)?;
    for n in &needs.always {
        monitor.watch(n, SUPERVISOR_DEADLINE);
    }
    // The camera beats between exposures (each possibly retried).
    let cam = &config.camera;
    let exposures = cam.exposure_s * f64::from(cam.retries + 1);
    let camera_deadline = SUPERVISOR_DEADLINE + Duration::from_secs_f64(exposures);
    for n in &needs.pixel {
        monitor.watch(n, camera_deadline);
    }
    let samples = config.photodiode.samples_per_reading as u32;
    // PSF exposures short enough that the speckle field (1e-4 of the peak)
    // stays far below the full well.
    // The loop's parameters at start are the configuration's (`set`
    // changes them), announced at once on `control/params`.
    let start = efc_wfsc::settings::LoopSettings::of(&config.control);
    let params = Params::new(needs, samples, cam.exposure_s * 1e-2).with_settings(start);
    let ekf = config.estimator.kind == efc_wfsc::sim::EstimatorKind::Ekf;
    let spectra = model::Spectra::default();
    let channels = kits.fiber().channels.clone();
    let seq = Sequencer::new(model::KitModel::new(kits, ekf, spectra.clone()), params);
    let latency = config.supervisor.cpu_wakeup_latency_us;
    let mut io = bus::BusIo::open(&node.bus, monitor, samples, latency, (spectra, channels))?;
    io.publish_params(efc_sequencer::settings::Settings::initial(start).wire())?;
    Ok((bus::Supervisor::new(io, seq), node))
}
