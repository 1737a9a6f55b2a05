//! efc-camera: exposes the science camera on `measure/request`, tags each
//! frame with the DM state it was taken under, and discards (and retakes)
//! frames whose exposure spans a DM change. An armed request is exposed
//! once `dm/applied` shows its DM state. The camera of `[camera] backend`
//! runs on a thread of its own (efc-hw's `threaded`): the loop awaits each
//! frame without blocking.

use clap::Parser;
use efc_bus::clock::now_ns;
use efc_bus::schema::{DEVICE_CAMERA, FrameHeader, NO_SEQ};
use efc_bus::topics::{DmApplied, Frame, Measure};
use efc_daemon::{DaemonArgs, exit, init_logging, runtime, shutdown_signal};
use efc_hw::detectors::CameraModel;
use efc_hw::devices::HwError;
use efc_hw::threaded::{BenchLink, CameraThread};
use efc_hw::trigger::Trigger;

const NAME: &str = "efc-camera";

fn main() -> std::process::ExitCode {
    init_logging();
    exit(NAME, run(&DaemonArgs::parse()))
}

fn run(args: &DaemonArgs) -> anyhow::Result<()> {
    let setup = args.setup()?;
    let cam = setup.config.camera.clone();
    let size = setup.config.optics.camera.n_pixels;
    let (bus, mut hb) = setup.open(NAME, efc_bus::health::periods::CAMERA)?;
    let model = CameraModel::new(setup.config.plant.camera.as_ref(), cam.exposure_s);
    let link = BenchLink {
        params: setup.bus_params.clone(),
        sizing: setup.sizing,
        daemon: NAME.into(),
    };
    let device = CameraThread::open(&cam, size, model, args.seed.wrapping_add(2), link)?;
    let mut requests = bus.msg_subscriber::<Measure>()?;
    let mut applied = bus.subscriber::<DmApplied>()?;
    let frames = bus.publisher::<Frame>()?;
    let mut frame_seq = 0u64;
    // Armed requests, waiting for their DM state on `dm/applied`.
    let mut trigger = Trigger::new();
    let rt = runtime()?;
    rt.block_on(async {
        let mut beat = tokio::time::interval(hb.period());
        let stop = shutdown_signal();
        tokio::pin!(stop);
        loop {
            // Woken by `dm/applied` only while a request waits for its state.
            let waiting = trigger.is_waiting();
            tokio::select! {
                r = requests.ready() => r?,
                r = applied.ready(), if waiting => r?,
                _ = beat.tick() => {
                    hb.beat(0)?;
                    for r in trigger.expire(now_ns()) {
                        tracing::error!(req = r.req_seq, "no frame: no DM state with the request's commands in time");
                    }
                    continue;
                }
                _ = &mut stop => break,
            }
            let mut due = Vec::new();
            while let Some(req) = requests.receive()? {
                if req.devices & DEVICE_CAMERA == 0 {
                    continue;
                }
                let fired = trigger.request(req, now_ns());
                due.extend(fired.bound);
                for r in fired.dropped {
                    tracing::error!(req = r.req_seq, "no frame: too many armed requests");
                }
            }
            while let Some(s) = applied.receive()? {
                due.extend(trigger.applied(s.header()));
            }
            for req in due {
                hb.beat(0)?;
                let exposure = if req.exposure_s > 0.0 {
                    req.exposure_s
                } else {
                    cam.exposure_s
                };
                let frame = device
                    .expose_for(req.dm_applied_seq, exposure, cam.retries)
                    .await;
                match frame {
                    Ok(f) => {
                        let h = FrameHeader {
                            frame_seq,
                            req_seq: req.req_seq,
                            dm_applied_seq: f.dm_state.unwrap_or(NO_SEQ),
                            t_acq_ns: f.t_start_ns,
                            t_write_ns: 0,
                            exposure_s: exposure,
                            width: f.size as u32,
                            height: f.size as u32,
                            saturated: f.saturated,
                            reserved: 0,
                        };
                        frames.send_with(&h, f.pixels_adu.len(), |h, out| {
                            out.copy_from_slice(&f.pixels_adu);
                            h.t_write_ns = now_ns();
                        })?;
                        frame_seq += 1;
                    }
                    // A driver fault: the daemon ends (and is restarted).
                    Err(e @ HwError::ThreadGone { .. }) => return Err(e.into()),
                    Err(e) => tracing::error!(req = req.req_seq, "no frame: {e}"),
                }
            }
        }
        anyhow::Ok(())
    })
}
