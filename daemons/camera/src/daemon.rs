//! efc-camera: exposes the science camera on `measure/request`, tags each
//! frame with the DM state it was taken under, and discards (and retakes)
//! frames whose exposure spans a DM change. An armed request is exposed
//! once `dm/applied` shows its DM state. The camera of `[camera] backend`
//! runs on a thread of its own (efc-hw's `threaded`): the loop awaits each
//! frame without blocking.

use crate::DaemonArgs;
use efc_bus::clock::now_ns;
use efc_bus::schema::{DEVICE_CAMERA, FrameHeader, MeasureRequest, NO_SEQ};
use efc_bus::topics::{DmApplied, Frame, Measure};
use efc_bus::{HeartbeatSender, MsgSubscriber, SlicePublisher, SliceSubscriber};
use efc_hw::detectors::CameraModel;
use efc_hw::devices::CameraParams;
use efc_hw::devices::HwError;
use efc_hw::threaded::{BenchLink, CameraThread};
use efc_hw::trigger::Trigger;
use efc_runtime::{Daemon, Node, Startup, serve};

const NAME: &str = "efc-camera";

/// The daemon's entry point: its binary's `main` (the process's exit code).
pub fn main() -> std::process::ExitCode {
    serve(NAME, Camera::build)
}

/// The camera daemon: the device, its requests and its frames.
struct Camera {
    cam: CameraParams,
    device: CameraThread,
    requests: MsgSubscriber<Measure>,
    applied: SliceSubscriber<DmApplied>,
    frames: SlicePublisher<Frame>,
    frame_seq: u64,
    /// Armed requests, waiting for their DM state on `dm/applied`.
    trigger: Trigger,
}

impl Camera {
    fn build(s: &Startup<'_, DaemonArgs>) -> anyhow::Result<(Camera, Node)> {
        let setup = s.setup;
        let cam = setup.config.camera.clone();
        let size = setup.config.optics.camera.n_pixels;
        let node = s.node(efc_bus::health::periods::CAMERA)?;
        let model = CameraModel::new(setup.config.plant.camera.as_ref(), cam.exposure_s);
        let link = BenchLink {
            params: setup.bus_params.clone(),
            sizing: setup.sizing,
            daemon: NAME.into(),
        };
        let device = CameraThread::open(&cam, size, model, s.args.seed.wrapping_add(2), link)?;
        let c = Camera {
            cam,
            device,
            requests: node.bus.msg_subscriber::<Measure>()?,
            applied: node.bus.subscriber::<DmApplied>()?,
            frames: node.bus.publisher::<Frame>()?,
            frame_seq: 0,
            trigger: Trigger::new(),
        };
        Ok((c, node))
    }

    /// Exposes request `req` and publishes its frame.
    async fn expose(&mut self, req: &MeasureRequest) -> anyhow::Result<()> {
        let exposure = if req.exposure_s > 0.0 {
            req.exposure_s
        } else {
            self.cam.exposure_s
        };
        let frame = self
            .device
            .expose_for(req.dm_applied_seq, exposure, self.cam.retries)
            .await;
        match frame {
            Ok(f) => {
                let h = FrameHeader {
                    frame_seq: self.frame_seq,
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
                self.frames.send_with(&h, f.pixels_adu.len(), |h, out| {
                    out.copy_from_slice(&f.pixels_adu);
                    h.t_write_ns = now_ns();
                })?;
                self.frame_seq += 1;
            }
            // A driver fault: the daemon ends (and is restarted).
            Err(e @ HwError::ThreadGone { .. }) => return Err(e.into()),
            Err(e) => tracing::error!(req = req.req_seq, "no frame: {e}"),
        }
        Ok(())
    }
}

impl Daemon for Camera {
    type Wake = ();

    async fn ready(&mut self) -> anyhow::Result<()> {
        // Woken by `dm/applied` only while a request waits for its state.
        let waiting = self.trigger.is_waiting();
        tokio::select! {
            r = self.requests.ready() => r?,
            r = self.applied.ready(), if waiting => r?,
        }
        Ok(())
    }

    async fn on_ready(&mut self, (): (), hb: &mut HeartbeatSender) -> anyhow::Result<()> {
        let mut due = Vec::new();
        while let Some(req) = self.requests.receive()? {
            if req.devices & DEVICE_CAMERA == 0 {
                continue;
            }
            let fired = self.trigger.request(req, now_ns());
            due.extend(fired.bound);
            for r in fired.dropped {
                tracing::error!(req = r.req_seq, "no frame: too many armed requests");
            }
        }
        while let Some(s) = self.applied.receive()? {
            due.extend(self.trigger.applied(s.header()));
        }
        for req in due {
            hb.beat(0)?;
            self.expose(&req).await?;
        }
        Ok(())
    }

    async fn on_tick(&mut self, _: &mut HeartbeatSender) -> anyhow::Result<()> {
        for r in self.trigger.expire(now_ns()) {
            tracing::error!(
                req = r.req_seq,
                "no frame: no DM state with the request's commands in time"
            );
        }
        Ok(())
    }
}
