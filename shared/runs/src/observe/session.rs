//! The observer of a run while it follows it ([`Observer`]): its node and
//! heartbeat (named after the start request, [`efc_sequencer::observer`]),
//! its files (`iterations.csv`, `bus.efcrec`), the topics it reads, and the
//! start of the run ([`Observer::start`]).

use super::outside::Say;
use super::{SUPERVISOR, supervisor_lost};
use crate::RunsError;
use crate::bus_run::{Csv, Follow, Row};
use crate::control::NO_ANSWER;
use crate::record_file::RecordFile;
use efc_bus::clock::now_ns;
use efc_bus::schema::{ControlCommand, ControlRequest, LoopStatus};
use efc_bus::tap::Recorder;
use efc_bus::topics::{ControlIn, ControlOut, DmApplied, Frame, Measure, Status};
use efc_bus::{Bus, BusParams, HeartbeatSender, Monitor, MsgSubscriber, Sizing, SliceSubscriber};
use efc_sequencer::{mode_to_wire, observer};
use efc_wfsc::sim::Mode;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::AtomicI32;
use std::time::{Duration, Instant};

/// How long [`Observer::start`] waits for the supervisor to take the run.
pub const START_TIMEOUT: Duration = Duration::from_secs(10);

/// The run asked for.
#[derive(Debug, Clone, Copy)]
pub struct Plan<'a> {
    /// The configuration the daemons run.
    pub cfg: &'a efc_config::Config,
    /// What is sensed and nulled.
    pub mode: Mode,
    /// The control iterations asked for.
    pub iterations: u64,
    /// How long the loop may make no progress [s].
    pub stall_s: f64,
}

/// `efcctl run` while it follows its run: its bus endpoints, its files and
/// what it took in.
pub struct Observer<'a> {
    /// Its heartbeat (the supervisor watches it).
    pub hb: HeartbeatSender,
    /// `iterations.csv`.
    pub csv: Csv,
    /// The recording, until it fails or is finished.
    pub recorder: Option<Recorder<RecordFile>>,
    /// The recording's file (`bus.efcrec`).
    pub rec_path: PathBuf,
    /// `loop/status`.
    pub status: MsgSubscriber<Status>,
    /// `camera/frame`.
    pub frames: SliceSubscriber<Frame>,
    /// `measure/request`.
    pub measure: MsgSubscriber<Measure>,
    /// `dm/applied`.
    pub applied: SliceSubscriber<DmApplied>,
    /// `photodiode/spectrum` (a detector of several channels).
    pub spectra: SliceSubscriber<efc_bus::topics::PdSpectrum>,
    /// The channels' `iterations.csv` columns (none behind one photodiode).
    pub columns: Vec<String>,
    /// Watches the supervisor (its death or restart loses the run).
    pub supervisor: Monitor,
    /// stdout.
    pub say: Say,
    /// The first signal received ([`super::outside::watch_signals`]).
    pub signals: Arc<AtomicI32>,
    /// The run directory.
    pub dir: PathBuf,
    /// The configuration the daemons run.
    pub cfg: &'a efc_config::Config,
    /// `fiber` or `pixel`.
    pub mode: &'static str,
    /// The iterations asked for.
    pub iterations: u64,
    /// How long the loop may make no progress [s].
    pub stall_s: f64,
    /// When the supervisor was asked for the run.
    pub t0: Instant,
    /// What was taken in: the PSF before is the last unprobed frame of
    /// iteration 0 (a saturated one is retaken), after the last unprobed
    /// frame; frames are matched to their requests, and without the
    /// request are the first and the last frame.
    pub f: Follow,
    /// The observer's node (last: dropped after its endpoints).
    pub bus: Bus,
}

impl<'a> Observer<'a> {
    /// Opens the observer's node on the bus of `params`, beats, creates
    /// `iterations.csv` and `bus.efcrec` in `dir`, and asks the supervisor
    /// for the run `plan`: an error if it refuses, or does not answer
    /// within [`START_TIMEOUT`].
    pub fn start(
        params: &BusParams,
        sizing: Sizing,
        dir: PathBuf,
        plan: Plan<'a>,
        say: Say,
        signals: Arc<AtomicI32>,
    ) -> Result<Observer<'a>, RunsError> {
        let seq = now_ns();
        let bus = Bus::open(params, &observer::name(seq), sizing)?;
        let mut hb = HeartbeatSender::new(&bus, observer::PERIOD)?;
        hb.beat(0)?;
        let report = crate::spectral::ChannelReport::of(plan.cfg);
        let columns = report.as_ref().map_or_else(Vec::new, |r| r.columns());
        let csv = Csv::create(dir.join("iterations.csv"), &columns)?;
        let rec_path = dir.join(crate::bus_run::RECORDING);
        let file = RecordFile::create(&rec_path)
            .map_err(RunsError::io(format!("creating {}", rec_path.display())))?;
        let recorder = Recorder::new(&bus, file)
            .map_err(|e| RunsError::Failed(format!("{}: {e}", rec_path.display())))?;
        let status = bus.msg_subscriber::<Status>()?;
        let frames = bus.subscriber::<Frame>()?;
        let measure = bus.msg_subscriber::<Measure>()?;
        let applied = bus.subscriber::<DmApplied>()?;
        let spectra = bus.subscriber::<efc_bus::topics::PdSpectrum>()?;
        let t0 = ask_run(&bus, &mut hb, &status, seq, &plan)?;
        // The supervisor holds the run: if it dies or restarts, the run is lost.
        let mut supervisor = Monitor::new(&bus)?;
        supervisor.watch(SUPERVISOR, Duration::from_secs(1));
        Ok(Observer {
            hb,
            csv,
            recorder: Some(recorder),
            rec_path,
            status,
            frames,
            measure,
            applied,
            spectra,
            columns,
            supervisor,
            say,
            signals,
            dir,
            cfg: plan.cfg,
            mode: plan.mode.name(),
            iterations: plan.iterations,
            stall_s: plan.stall_s,
            t0,
            f: Follow {
                spectral: report.map(|r| (r, Default::default())),
                ..Follow::default()
            },
            bus,
        })
    }

    /// The recording: polled and flushed (at a record boundary) together; a
    /// failure ends it, named.
    pub fn record(&mut self) -> Result<(), String> {
        let Some(r) = self.recorder.as_mut() else {
            return Ok(());
        };
        match r.poll().and_then(|_| r.flush()) {
            Ok(()) => Ok(()),
            Err(e) => {
                self.recorder = None;
                Err(format!("{}: {e}", self.rec_path.display()))
            }
        }
    }

    /// Takes in the bus's requests, frames and DM states.
    pub fn take(&mut self) -> Result<(), RunsError> {
        self.f.take(&self.measure, &self.frames, &self.applied)?;
        Ok(self.f.take_spectra(&self.spectra)?)
    }

    /// Takes in a status row: into `iterations.csv` (the error said), and
    /// into the telemetry.
    pub fn row(&mut self, s: &LoopStatus) -> Result<(), String> {
        // The spectra of the iteration's readings came before its status.
        if let Err(e) = self.take() {
            tracing::warn!("spectra not taken in: {e}");
        }
        let mut row = Row::of(s, self.t0.elapsed().as_secs_f64());
        if let Some((report, by_it)) = &self.f.spectral {
            let ni = by_it.of(s.iteration);
            row.channels = if ni.len() == report.len() {
                ni
            } else {
                vec![f64::NAN; report.len()]
            };
        }
        let r = self.csv.append(&row);
        self.f.rows.push(row);
        r
    }

    /// "restarted" or "died" if the supervisor did since the run started.
    pub fn supervisor_lost(&mut self) -> Result<Option<&'static str>, RunsError> {
        Ok(supervisor_lost(&self.supervisor.poll()?))
    }
}

/// Sends the start request `seq` of `plan` (the statuses before it
/// dropped), beating `hb` until the supervisor answers; when it was sent.
fn ask_run(
    bus: &Bus,
    hb: &mut HeartbeatSender,
    status: &MsgSubscriber<Status>,
    seq: u64,
    plan: &Plan,
) -> Result<Instant, RunsError> {
    let requests = bus.msg_publisher::<ControlIn>()?;
    let responses = bus.msg_subscriber::<ControlOut>()?;
    while status.receive()?.is_some() {}
    requests.send(&ControlRequest {
        seq,
        iterations: plan.iterations,
        mode: mode_to_wire(plan.mode),
        ..ControlRequest::of(ControlCommand::Start)
    })?;
    let t0 = Instant::now();
    loop {
        hb.beat_if_due(0)?;
        if let Some(r) = responses.receive()? {
            if r.request_seq == seq {
                if r.code != 0 {
                    let msg = r.message_str();
                    return Err(RunsError::Failed(format!(
                        "the supervisor refused the run: {msg}"
                    )));
                }
                return Ok(t0);
            }
            continue;
        }
        if t0.elapsed() > START_TIMEOUT {
            return Err(RunsError::Failed(NO_ANSWER.into()));
        }
        responses.wait(Duration::from_millis(50))?;
    }
}
