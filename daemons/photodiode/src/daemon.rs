//! efc-photodiode: samples the photodiode behind the fiber continuously,
//! publishes the sample blocks tagged with the DM state they were taken
//! under, and answers `measure/request`s with readings integrated only over
//! samples of the requested (applied and settled) DM state. An armed
//! request waits for its state on `dm/applied` here, not in the supervisor.
//! A detector of several channels (photodiodes behind several fibers, or a
//! spectrometer: `[photodiode] backend = "sim-spectrometer"`) integrates
//! each channel on its own and answers a request with the whole set: the
//! channels on `photodiode/spectrum`, then their summary (the band's SMF NI
//! of fiber 0) on `photodiode/reading`. Behind a filter (`"sim-filter"`)
//! the channels are read one after another: for each request the filter
//! steps through the bands and each channel's integrator takes the request
//! once the filter is there (efc-kit's `FilterSteps`); a band not reached
//! within `filter_timeout_ms` answers the request timed out. A request of
//! one band (`MeasureRequest::band`, a per-band probe plan) moves the
//! filter through that band's channels only, and its other channels are
//! answered not read (`READING_NOT_READ`).

use crate::DaemonArgs;
use crate::timer::PreciseTimer;
use efc_bus::clock::now_ns;
use efc_bus::schema::{
    DEVICE_PHOTODIODE, MeasureRequest, NO_SEQ, PhotodiodeBlockHeader, PhotodiodeReading,
    READING_NOT_READ, READING_TIMEOUT,
};
use efc_bus::topics::{DmApplied, Measure, PdReading, PdSamples, PdSpectrum};
use efc_bus::{HeartbeatSender, MsgPublisher, MsgSubscriber, SlicePublisher, SliceSubscriber};
use efc_hw::backend::open_photodiode;
use efc_hw::devices::{Photodiode, PhotodiodeParams, SampleBlock};
use efc_hw::integrator::Integrator;
use efc_hw::trigger::Trigger;
use efc_kit::channels::{Channels, Gather};
use efc_kit::stepper::{FilterSteps, Step};
use efc_runtime::{Daemon, Node, Startup, serve};
use std::time::Duration;

const NAME: &str = "efc-photodiode";

/// The daemon's entry point: its binary's `main` (the process's exit code).
pub fn main() -> std::process::ExitCode {
    serve(NAME, Sampler::build)
}

/// The photodiode daemon: the device, the integrators of readings (one per
/// channel), and when the loop wakes next.
struct Sampler {
    p: PhotodiodeParams,
    /// The channels read, their calibrations and bands.
    channels: Channels,
    /// Each channel's ADC full scale [ADU].
    full_scale_adu: Vec<f64>,
    device: Box<dyn Photodiode>,
    requests: MsgSubscriber<Measure>,
    applied: SliceSubscriber<DmApplied>,
    samples_pub: SlicePublisher<PdSamples>,
    readings: MsgPublisher<PdReading>,
    spectra: SlicePublisher<PdSpectrum>,
    /// One integrator per channel.
    integ: Vec<Integrator>,
    /// The channels' readings of each request, until all are in.
    gather: Gather,
    /// Behind a filter: the requests it steps through.
    steps: Option<FilterSteps>,
    /// Armed requests, waiting for their DM state on `dm/applied`.
    trigger: Trigger,
    /// For a device that does not know the DM state: the latest settled one.
    settled_state: u64,
    /// Each channel's next sample number (`photodiode/samples` numbers
    /// every channel's samples from 0).
    next_sample_seq: Vec<u64>,
    block_period: Duration,
    timer: PreciseTimer,
    /// The sample period [ns].
    dt_ns: u64,
    /// Start of the next sample not read yet [ns], once one was read.
    sample_end: Option<u64>,
    /// When the loop wakes next (`CLOCK_MONOTONIC` [ns]).
    next: u64,
    /// Woken this long ahead of a pending reading's due time [ns].
    ahead: u64,
    wake_ahead_ns: u64,
}

impl Sampler {
    fn build(s: &Startup<'_, DaemonArgs>) -> anyhow::Result<(Sampler, Node)> {
        let setup = s.setup;
        let p = setup.config.photodiode.clone();
        let node = s.node(efc_bus::health::periods::PHOTODIODE)?;
        let cfg = &setup.config;
        let light = s.args.band.unwrap_or(cfg.bands.light);
        if efc_hw::devices::is_spectrometer(&p.backend) && light != efc_config::BandKind::Broad {
            // The simulated bench shines one band; these channels are the
            // broad band's wavelengths (the plant's light has no others).
            return Err(crate::ConfigInvalid(format!(
                "bands.light: photodiode.backend `{}` reads the wavelengths of [bands.broad]; \
                 the simulated bench must shine them: set light = \"broad\"",
                p.backend
            ))
            .into());
        }
        // The channels the estimator and the supervisor expect (their kits'):
        // one construction, so a spectrum's bands match theirs.
        let channels = crate::kit_params(cfg)?.channels;
        let full_scale_adu = (channels.specs.iter())
            .map(|c| c.model.full_scale_e / c.model.electrons_per_adu())
            .collect();
        // The photodiode of `[photodiode] backend`, read on this loop's
        // thread: `read_block` returns what the ADC's buffer holds without
        // waiting, so a device thread would only add its two wake-ups to
        // every reading.
        let settle = std::time::Duration::from_secs_f64(cfg.dm.settle_ms * 1e-3);
        let seed = s.args.seed.wrapping_add(1);
        let device = open_photodiode(&p, channels.specs.clone(), seed, settle, &node.bus)?;
        let integ = (channels.specs.iter())
            .map(|c| {
                Integrator::new(
                    c.fiber as u32,
                    p.samples_per_reading as u32,
                    (p.request_timeout_ms * 1e6) as u64,
                )
                .keeping(4 * (p.samples_per_reading + p.block))
            })
            .collect();
        if !channels.is_single() {
            tracing::info!(
                channels = channels.len(),
                fibers = channels.n_fibers,
                wavelengths = channels.n_wavelengths,
                "reading several channels at once"
            );
        }
        let block_period =
            Duration::from_secs_f64(p.block as f64 / p.rate_hz).max(Duration::from_millis(1));
        let n_channels = channels.len();
        let d = Sampler {
            full_scale_adu,
            device,
            requests: node.bus.msg_subscriber::<Measure>()?,
            applied: node.bus.subscriber::<DmApplied>()?,
            samples_pub: node.bus.publisher::<PdSamples>()?,
            readings: node.bus.msg_publisher::<PdReading>()?,
            spectra: node.bus.publisher::<PdSpectrum>()?,
            integ,
            gather: Gather::new(n_channels),
            steps: efc_hw::devices::is_sequential(&p.backend).then(|| {
                let timeout_ns = (p.filter_timeout_ms * 1e6) as u64;
                FilterSteps::new(channels.len(), channels.n_fibers, timeout_ns)
            }),
            channels,
            trigger: Trigger::new(),
            settled_state: NO_SEQ,
            next_sample_seq: vec![0; n_channels],
            block_period,
            timer: PreciseTimer::new()?,
            dt_ns: (1e9 / p.rate_hz).round().max(1.0) as u64,
            sample_end: None,
            next: now_ns() + block_period.as_nanos() as u64,
            ahead: 0,
            wake_ahead_ns: (p.wake_ahead_us * 1e3) as u64,
            p,
        };
        Ok((d, node))
    }

    /// Takes in the new requests and DM states at `now` [ns]: the channels'
    /// readings they complete (or refuse) go to `done`, with their channel.
    fn take_requests(
        &mut self,
        now: u64,
        done: &mut Vec<(usize, PhotodiodeReading)>,
    ) -> anyhow::Result<()> {
        while let Some(req) = self.requests.receive()? {
            if req.devices & DEVICE_PHOTODIODE == 0 {
                continue;
            }
            let fired = self.trigger.request(req, now);
            for r in fired.bound {
                self.bind(r, now, done);
            }
            for r in fired.dropped {
                tracing::warn!(req = r.req_seq, "too many armed requests: dropped");
                self.unanswered(r, now, done);
            }
        }
        while let Some(s) = self.applied.receive()? {
            let h = *s.header();
            if h.flags & efc_bus::schema::APPLIED_SETTLED != 0 {
                self.settled_state = h.applied_seq;
            }
            for r in self.trigger.applied(&h) {
                self.bind(r, now, done);
            }
        }
        Ok(())
    }

    /// Request `r`, its DM state known, to every channel's integrator (or,
    /// behind a filter, to the filter's queue).
    fn bind(&mut self, r: MeasureRequest, now: u64, done: &mut Vec<(usize, PhotodiodeReading)>) {
        if let Some(steps) = self.steps.as_mut() {
            steps.request(r);
            return;
        }
        for (k, integ) in self.integ.iter_mut().enumerate() {
            done.extend(integ.request(r, now).into_iter().map(|x| (k, x)));
        }
    }

    /// Behind a filter: tells it the channels' readings in `done` from
    /// `from` on, and carries out its steps (moves, a channel's request, a
    /// band not reached) until it waits.
    fn step_filter(
        &mut self,
        now: u64,
        done: &mut Vec<(usize, PhotodiodeReading)>,
    ) -> anyhow::Result<()> {
        let Some(steps) = self.steps.as_mut() else {
            return Ok(());
        };
        let mut told = 0;
        loop {
            for (k, r) in &done[told..] {
                steps.done(*k, r.req_seq);
            }
            told = done.len();
            let actions = steps.poll(now, self.device.in_position());
            if actions.is_empty() {
                return Ok(());
            }
            for a in actions {
                match a {
                    Step::Select(k) => self.device.select(k)?,
                    Step::Bind(r, k) => {
                        done.extend((self.integ[k].request(r, now).into_iter()).map(|x| (k, x)))
                    }
                    Step::Skip(r, k) => {
                        let mut x = self.integ[k].unanswered(r, READING_NOT_READ, now);
                        (x.mean, x.variance) = (f64::NAN, f64::NAN);
                        done.push((k, x));
                    }
                    Step::GiveUp(r, k, end) => {
                        tracing::warn!(
                            req = r.req_seq,
                            band = k,
                            "the filter did not reach band {k} within {} ms: reading timed out",
                            self.p.filter_timeout_ms
                        );
                        for j in k..end.min(self.integ.len()) {
                            done.push((j, self.integ[j].unanswered(r, READING_TIMEOUT, now)));
                        }
                    }
                }
            }
        }
    }

    /// Request `r` answered unmeasured ([`READING_TIMEOUT`]) by every channel.
    fn unanswered(
        &mut self,
        r: MeasureRequest,
        now: u64,
        done: &mut Vec<(usize, PhotodiodeReading)>,
    ) {
        for (k, integ) in self.integ.iter_mut().enumerate() {
            done.push((k, integ.unanswered(r, READING_TIMEOUT, now)));
        }
    }

    /// Publishes the channels' readings `done` of the requests they make
    /// whole: with several channels, each request's spectrum, then (with
    /// one, alone) its reading.
    fn answer(&mut self, done: Vec<(usize, PhotodiodeReading)>) -> anyhow::Result<()> {
        for (k, r) in done {
            let Some(set) = self.gather.add(k, r) else {
                continue;
            };
            if !self.channels.is_single() {
                let (h, payload) = self.channels.spectrum(&set);
                self.spectra
                    .send_parts(&h, &[&payload], |h| h.t_write_ns = now_ns())?;
            }
            let mut r = self.channels.summary(&set);
            // The integrator stamps its last sample's time; the header's
            // t_write_ns is when the reading is published.
            r.t_write_ns = now_ns();
            self.readings.send(&r)?;
        }
        Ok(())
    }

    /// Publishes the sample blocks `blocks`, `[photodiode] block` samples
    /// a message.
    fn publish_blocks(&mut self, blocks: &[SampleBlock]) -> anyhow::Result<()> {
        let n = self.p.block;
        let n_channels = self.channels.len() as u32;
        for block in blocks {
            let state = block.dm_state.unwrap_or(self.settled_state);
            let fiber = self
                .channels
                .specs
                .get(block.channel)
                .map_or(0, |c| c.fiber) as u32;
            for (i, chunk) in block.samples_adu.chunks(n).enumerate() {
                let h = PhotodiodeBlockHeader {
                    first_seq: self
                        .next_sample_seq
                        .get(block.channel)
                        .copied()
                        .unwrap_or(0),
                    t0_ns: block.t0_ns + (i * n) as u64 * block.dt_ns,
                    dt_ns: block.dt_ns,
                    dm_applied_seq: state,
                    t_write_ns: now_ns(),
                    n: chunk.len() as u32,
                    fiber,
                    channel: block.channel as u32,
                    n_channels,
                };
                self.samples_pub.send(&h, chunk)?;
                if let Some(s) = self.next_sample_seq.get_mut(block.channel) {
                    *s += chunk.len() as u64;
                }
            }
        }
        Ok(())
    }

    /// Sets the next wake-up: at the next block, or as soon as the pending
    /// reading can be complete: when its last missing sample is over, on
    /// the sampling grid (not a whole block, nor a sample period, later).
    fn schedule(&mut self) {
        let missing = self
            .integ
            .iter()
            .map(|i| i.head_missing())
            .max()
            .unwrap_or(0) as u64;
        let now = now_ns();
        let block_end = now + self.block_period.as_nanos() as u64;
        self.next = if missing == 0 {
            block_end
        } else {
            match self.sample_end {
                Some(t) => t + missing * self.dt_ns + 1_000,
                None => now + missing * self.dt_ns + 5_000,
            }
            .clamp(now, block_end)
        };
        // A filter stepping: looked at every millisecond (its arrival).
        if self.steps.as_ref().is_some_and(|s| s.pending() > 0) {
            self.next = self.next.min(now + 1_000_000);
        }
        // Waking ahead pays only for a reading's end, not for a block's.
        self.ahead = if self.next < block_end {
            self.wake_ahead_ns
        } else {
            0
        };
    }

    /// Answers the requests that timed out.
    fn expire(&mut self) -> anyhow::Result<()> {
        let now = now_ns();
        let mut done = Vec::new();
        for (k, integ) in self.integ.iter_mut().enumerate() {
            for r in integ.expire(now) {
                if k == 0 {
                    tracing::warn!(
                        req = r.req_seq,
                        n = r.n,
                        "request timed out waiting for DM state {}",
                        r.dm_applied_seq
                    );
                }
                done.push((k, r));
            }
        }
        for r in self.trigger.expire(now) {
            tracing::warn!(
                req = r.req_seq,
                "armed request timed out: no DM state with its commands"
            );
            self.unanswered(r, now, &mut done);
        }
        self.step_filter(now, &mut done)?;
        self.answer(done)
    }
}

impl Daemon for Sampler {
    type Wake = ();

    async fn ready(&mut self) -> anyhow::Result<()> {
        // Woken by `dm/applied` only while a request waits for its state.
        let waiting = self.trigger.is_waiting();
        tokio::select! {
            r = self.timer.sleep_until_ahead(self.next, self.ahead) => r?,
            r = self.requests.ready() => r?,
            r = self.applied.ready(), if waiting => r?,
        }
        Ok(())
    }

    async fn on_ready(&mut self, (): (), _: &mut HeartbeatSender) -> anyhow::Result<()> {
        let mut done = Vec::new();
        self.take_requests(now_ns(), &mut done)?;
        let blocks = self.device.read_block(self.p.block * 4)?;
        for block in &blocks {
            let state = block.dm_state.unwrap_or(self.settled_state);
            let (Some(integ), Some(&full_scale)) = (
                self.integ.get_mut(block.channel),
                self.full_scale_adu.get(block.channel),
            ) else {
                continue;
            };
            let k = block.channel;
            done.extend(
                integ
                    .samples(
                        state,
                        block.t0_ns,
                        block.dt_ns,
                        &block.samples_adu,
                        full_scale,
                    )
                    .into_iter()
                    .map(|r| (k, r)),
            );
            if k == 0 {
                self.sample_end = Some(block.t0_ns + block.samples_adu.len() as u64 * block.dt_ns);
            }
        }
        self.step_filter(now_ns(), &mut done)?;
        // Readings first: the loop waits for them, not for the blocks.
        self.answer(done)?;
        self.publish_blocks(&blocks)?;
        self.schedule();
        self.expire()
    }
}
