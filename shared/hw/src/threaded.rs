//! The devices of the device daemons, each on a thread of its own
//! ([`crate::device_thread`]) and built by the factory
//! ([`crate::backend`]) from its section: the DM and the tip-tilt mirror
//! (efc-dm), the camera (efc-camera). Their calls are `async`: the daemon's
//! event loop awaits the device's answer without blocking its thread.
//!
//! A device thread opens its own node on the instance's bus, named
//! `<daemon>-<device>` (`efc-dm-dm`): the simulated backends talk to
//! efc-plant through it, and iceoryx2's ports belong to the thread that
//! made them. Two devices need no thread: the simulated DM ([`DmDevice`]
//! awaits efc-plant's answer on the event loop, on its node of the same
//! name) and the photodiode ([`Photodiode::read_block`] returns what the
//! ADC's buffer holds, without waiting).

use crate::backend;
use crate::detectors::CameraModel;
use crate::device_thread::DeviceThread;
use crate::devices::*;
use crate::exposure::expose_for;
use crate::sim::SimDeformableMirror;
use efc_bus::{Bus, BusParams, Sizing};

/// Commands that may wait for a device thread (each daemon awaits every
/// answer before it sends the next command: one would do).
pub const QUEUE: usize = 4;

/// Where a device thread opens its node: the instance's bus, and the
/// daemon the device belongs to.
#[derive(Debug, Clone)]
pub struct BenchLink {
    /// The instance's bus.
    pub params: BusParams,
    /// Its slice sizes.
    pub sizing: Sizing,
    /// The daemon's name (`efc-dm`); the node is `<daemon>-<device>`.
    pub daemon: String,
}

/// A device on its thread, with the node it was opened on (dropped after
/// the device: fields drop in order).
struct Opened<T: ?Sized> {
    device: Box<T>,
    _bus: Bus,
}

impl BenchLink {
    /// Opens node `<daemon>-<device>` and `device` on it with `open`.
    fn open<T: ?Sized>(
        &self,
        device: &str,
        open: impl FnOnce(&Bus) -> Result<Box<T>, HwError>,
    ) -> Result<Opened<T>, HwError> {
        let bus = Bus::open(
            &self.params,
            &format!("{}-{device}", self.daemon),
            self.sizing,
        )?;
        Ok(Opened {
            device: open(&bus)?,
            _bus: bus,
        })
    }
}

enum DmCommand {
    Write { heights_m: Vec<f64>, seq: u64 },
    Close,
}

/// The DM of `[dm] backend`: a vendor driver on a thread of its own; the
/// simulated DM inline, on the caller's event loop.
///
/// The simulated DM's write is a bus message to efc-plant and a wait for
/// its answer, which the event loop can await like any other message (it
/// never blocks the thread). On its own thread each DM state cost two
/// thread hand-offs more (the command to the device thread, its answer
/// back) on the loop's critical path (BENCHMARKS.md, "The closed loop over
/// the bus").
pub struct DmDevice {
    imp: DmImpl,
    capabilities: DmCapabilities,
    limits: DmPhysicalLimits,
}

enum DmImpl {
    Thread(DeviceThread<DmCommand, Result<(), HwError>>),
    /// The simulated DM and the node it was opened on (dropped after it).
    Inline {
        dm: Box<SimDeformableMirror>,
        _bus: Bus,
    },
}

impl DmDevice {
    /// Opens the DM of `p` (`actuators` = n²): the simulated one on node
    /// `<daemon>-dm` of this thread, any other on a thread of its own.
    pub fn open(p: &DmWriterParams, actuators: usize, link: BenchLink) -> Result<Self, HwError> {
        if p.backend == SIM_BACKEND {
            let bus = Bus::open(&link.params, &format!("{}-dm", link.daemon), link.sizing)?;
            let dm = backend::open_sim_dm(p, actuators, &bus)?;
            return Ok(DmDevice {
                capabilities: dm.capabilities(),
                limits: dm.physical_limits(),
                imp: DmImpl::Inline {
                    dm: Box::new(dm),
                    _bus: bus,
                },
            });
        }
        let p = p.clone();
        let (thread, (capabilities, limits)) = DeviceThread::spawn(
            "dm",
            QUEUE,
            move || {
                let dm = link.open("dm", |bus| backend::open_dm(&p, actuators, bus))?;
                let info = (dm.device.capabilities(), dm.device.physical_limits());
                Ok((dm, info))
            },
            |dm: &mut Opened<dyn DeformableMirror>, cmd: DmCommand| match cmd {
                DmCommand::Write { heights_m, seq } => dm.device.write(&heights_m, seq),
                DmCommand::Close => dm.device.close(),
            },
        )?;
        Ok(DmDevice {
            imp: DmImpl::Thread(thread),
            capabilities,
            limits,
        })
    }

    /// The device's capabilities.
    pub fn capabilities(&self) -> &DmCapabilities {
        &self.capabilities
    }

    /// The device's physical limits (what `[dm]` may only narrow).
    pub fn physical_limits(&self) -> DmPhysicalLimits {
        self.limits
    }

    /// [`DeformableMirror::write`]: heights [m] as state `applied_seq`;
    /// returns once the device has taken them.
    pub async fn write(&mut self, heights_m: &[f64], applied_seq: u64) -> Result<(), HwError> {
        match &mut self.imp {
            DmImpl::Thread(t) => {
                let cmd = DmCommand::Write {
                    heights_m: heights_m.to_vec(),
                    seq: applied_seq,
                };
                t.call(cmd).await?
            }
            DmImpl::Inline { dm, .. } => dm.write_async(heights_m, applied_seq).await,
        }
    }

    /// [`DeformableMirror::close`] (after the safe state was written).
    pub async fn close(&mut self) -> Result<(), HwError> {
        match &mut self.imp {
            DmImpl::Thread(t) => t.call(DmCommand::Close).await?,
            DmImpl::Inline { dm, .. } => dm.close(),
        }
    }

    /// Ends the device's thread and joins it ([`HwError::ThreadGone`] if it
    /// had panicked); the inline simulated DM just closes its node.
    pub fn shutdown(self) -> Result<(), HwError> {
        match self.imp {
            DmImpl::Thread(t) => t.shutdown(),
            DmImpl::Inline { .. } => Ok(()),
        }
    }
}

/// The tip-tilt mirror of `[dm] ttm_backend` on its thread.
pub struct TtmThread {
    thread: DeviceThread<(f64, f64, u64), Result<(), HwError>>,
    range_lam0_d: f64,
}

impl TtmThread {
    /// Opens the tip-tilt mirror of `p` on its thread.
    pub fn open(p: &DmWriterParams, link: BenchLink) -> Result<Self, HwError> {
        let p = p.clone();
        let (thread, range_lam0_d) = DeviceThread::spawn(
            "ttm",
            QUEUE,
            move || {
                let ttm = link.open("ttm", |bus| backend::open_ttm(&p, bus))?;
                let range = ttm.device.range_lam0_d();
                Ok((ttm, range))
            },
            |ttm: &mut Opened<dyn TipTiltMirror>, (tip, tilt, seq): (f64, f64, u64)| {
                ttm.device.write(tip, tilt, seq)
            },
        )?;
        Ok(TtmThread {
            thread,
            range_lam0_d,
        })
    }

    /// Range of each axis [λ0/D] (symmetric).
    pub fn range_lam0_d(&self) -> f64 {
        self.range_lam0_d
    }

    /// [`TipTiltMirror::write`]: moves to (tip, tilt) [λ0/D] as state
    /// `applied_seq`.
    pub async fn write(&self, tip: f64, tilt: f64, applied_seq: u64) -> Result<(), HwError> {
        self.thread.call((tip, tilt, applied_seq)).await?
    }
}

/// One frame to take: of DM state `dm_state` or a later one, exposed for
/// `exposure_s` [s], at most `retries` more times.
struct Exposure {
    dm_state: u64,
    exposure_s: f64,
    retries: u32,
}

/// The camera of `[camera] backend` on its thread.
pub struct CameraThread {
    thread: DeviceThread<Exposure, Result<RawFrame, HwError>>,
    size: usize,
}

impl CameraThread {
    /// Opens the camera of `p` (`size`² pixels; the simulated one with
    /// `model` and noise seed `seed`) on its thread.
    pub fn open(
        p: &CameraParams,
        size: usize,
        model: CameraModel,
        seed: u64,
        link: BenchLink,
    ) -> Result<Self, HwError> {
        let p = p.clone();
        let (thread, size) = DeviceThread::spawn(
            "camera",
            QUEUE,
            move || {
                let cam = link.open("camera", |bus| {
                    backend::open_camera(&p, size, model, seed, bus)
                })?;
                let size = cam.device.size();
                Ok((cam, size))
            },
            |cam: &mut Opened<dyn Camera>, e: Exposure| {
                expose_for(cam.device.as_mut(), e.dm_state, e.exposure_s, e.retries)
            },
        )?;
        Ok(CameraThread { thread, size })
    }

    /// Width = height [px].
    pub fn size(&self) -> usize {
        self.size
    }

    /// A frame taken entirely under DM state `dm_state` or a later one
    /// (any, for `NO_SEQ`), exposed `exposure_s` [s], retried up to
    /// `retries` times ([`expose_for`], on the camera's thread).
    pub async fn expose_for(
        &self,
        dm_state: u64,
        exposure_s: f64,
        retries: u32,
    ) -> Result<RawFrame, HwError> {
        let e = Exposure {
            dm_state,
            exposure_s,
            retries,
        };
        self.thread.call(e).await?
    }
}
