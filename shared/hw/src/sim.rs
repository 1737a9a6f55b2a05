//! The simulated backends of the devices: they talk to efc-plant over the
//! bus (`sim/dm`, `sim/ttm` out; `sim/state`, the plant's light, in) and
//! make the detectors' data from that light with [`crate::detectors`].
//!
//! The simulated DM's `write` returns once the plant has computed the light
//! of the new surface (its acknowledgement is the `sim/state` of that
//! applied sequence), so "settled" on the bus means the light has changed.
//! The plant propagates a camera image only when asked: the simulated
//! camera asks on `sim/expose` for the image of the state it exposes.

use crate::detectors::{CameraModel, PhotodiodeModel};
use crate::devices::*;
use efc_bus::clock::now_ns;
use efc_bus::schema::{NO_SEQ, SimDmHeader, SimExpose, SimStateHeader, SimTtm};
use efc_bus::topics::{SimDm, SimExposeTopic, SimState, SimTtmTopic};
use efc_bus::{Bus, MsgPublisher, SlicePublisher, SliceSubscriber};
use efc_optics::rng::SeededRng;
use std::collections::VecDeque;
use std::time::{Duration, Instant};

/// The latest light of the plant, as a detector holds it.
#[derive(Debug, Clone, PartialEq)]
pub struct StateView {
    /// The plant's header.
    pub header: SimStateHeader,
    /// Fiber powers relative to P0 (band-weighted).
    pub fiber_power: Vec<f64>,
    /// Fiber powers per wavelength of the band, wavelength-major, each
    /// relative to its wavelength's P0.
    pub per_wavelength: Vec<f64>,
    /// Camera irradiance relative to the peak (row-major).
    pub camera: Vec<f64>,
}

fn view(h: &SimStateHeader, payload: &[f64]) -> StateView {
    let n = payload.len();
    let nf = (h.n_fibers as usize).min(n);
    let pw = h.per_wavelength_range();
    let (a, b) = (pw.start.min(n), pw.end.min(n));
    StateView {
        header: *h,
        fiber_power: payload[..nf].to_vec(),
        per_wavelength: payload[a..b].to_vec(),
        camera: payload[h.camera_offset().min(n)..].to_vec(),
    }
}

/// Waits until the plant published a state that `take` accepts (it reads
/// the header and the payload in place, in shared memory); returns what
/// `take` made of it.
fn wait_state<R>(
    sub: &SliceSubscriber<SimState>,
    timeout: Duration,
    device: &'static str,
    mut take: impl FnMut(&SimStateHeader, &[f64]) -> Option<R>,
) -> Result<R, HwError> {
    let end = Instant::now() + timeout;
    loop {
        while let Some(s) = sub.receive()? {
            if let Some(r) = take(s.header(), s.payload()) {
                return Ok(r);
            }
        }
        let left = end.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return Err(HwError::Timeout { device, timeout });
        }
        sub.wait(left)?;
    }
}

/// How often a simulated device re-sends a command the plant has not answered.
const RESEND: Duration = Duration::from_millis(250);

/// Sends to the plant with `send` and waits for a state that `take`
/// accepts, sending again every [`RESEND`] (a plant that starts late or
/// restarts still answers); a timeout after `timeout` in all.
fn ask_plant<R, S, E>(
    sub: &SliceSubscriber<SimState>,
    timeout: Duration,
    device: &'static str,
    mut send: impl FnMut() -> Result<S, E>,
    mut take: impl FnMut(&SimStateHeader, &[f64]) -> Option<R>,
) -> Result<R, HwError>
where
    HwError: From<E>,
{
    let end = Instant::now() + timeout;
    loop {
        send()?;
        let wait = end.saturating_duration_since(Instant::now()).min(RESEND);
        match wait_state(sub, wait, device, &mut take) {
            Err(HwError::Timeout { .. }) if Instant::now() < end => continue,
            Err(HwError::Timeout { .. }) => return Err(HwError::Timeout { device, timeout }),
            r => return r,
        }
    }
}

/// The simulated DM.
pub struct SimDeformableMirror {
    publisher: SlicePublisher<SimDm>,
    state: SliceSubscriber<SimState>,
    actuators: usize,
    settle: Duration,
    ack_timeout: Duration,
}

impl SimDeformableMirror {
    /// A DM of `actuators` on `bus`, settling in `settle`; a write fails if
    /// the plant has not answered within `ack_timeout`.
    pub fn new(
        bus: &Bus,
        actuators: usize,
        settle: Duration,
        ack_timeout: Duration,
    ) -> Result<Self, HwError> {
        Ok(SimDeformableMirror {
            publisher: bus.publisher::<SimDm>()?,
            state: bus.subscriber::<SimState>()?,
            actuators,
            settle,
            ack_timeout,
        })
    }
}

impl SimDeformableMirror {
    /// The `sim/dm` header of `heights_m` [m] as state `applied_seq`, once
    /// they pass the checks a vendor driver makes.
    fn header(&self, heights_m: &[f64], applied_seq: u64) -> Result<SimDmHeader, HwError> {
        if heights_m.len() != self.actuators {
            return Err(HwError::Invalid {
                device: "dm",
                reason: format!(
                    "{} heights for {} actuators",
                    heights_m.len(),
                    self.actuators
                ),
            });
        }
        // As a vendor driver would: a height beyond the physical stroke is
        // refused, not sent (the DM guard never lets one through).
        if let Some((k, h)) = self.physical_limits().outside(heights_m) {
            return Err(HwError::Invalid {
                device: "dm",
                reason: format!(
                    "actuator {k}: height {h:e} m beyond the stroke of the {}",
                    self.physical_limits().device
                ),
            });
        }
        let h = SimDmHeader {
            applied_seq,
            t_write_ns: now_ns(),
            n: heights_m.len() as u32,
            reserved: 0,
        };
        Ok(h)
    }

    /// [`DeformableMirror::write`] awaited on the caller's (tokio) event
    /// loop: the same checks, the same re-sends every [`RESEND`], the same
    /// timeout, the plant's answer awaited without blocking the thread.
    pub async fn write_async(
        &mut self,
        heights_m: &[f64],
        applied_seq: u64,
    ) -> Result<(), HwError> {
        let h = self.header(heights_m, applied_seq)?;
        let end = Instant::now() + self.ack_timeout;
        loop {
            self.publisher.send(&h, heights_m)?;
            let resend = (Instant::now() + RESEND).min(end);
            loop {
                while let Some(s) = self.state.receive()? {
                    if s.header().dm_applied_seq == applied_seq {
                        return Ok(());
                    }
                }
                let left = resend.saturating_duration_since(Instant::now());
                if left.is_zero() {
                    break;
                }
                tokio::select! {
                    r = self.state.ready() => r?,
                    _ = tokio::time::sleep(left) => {}
                }
            }
            if Instant::now() >= end {
                return Err(HwError::Timeout {
                    device: "dm (plant)",
                    timeout: self.ack_timeout,
                });
            }
        }
    }
}

impl DeformableMirror for SimDeformableMirror {
    fn capabilities(&self) -> DmCapabilities {
        DmCapabilities {
            actuators: self.actuators,
            settle: self.settle,
        }
    }

    fn physical_limits(&self) -> DmPhysicalLimits {
        DmPhysicalLimits::BMC_MULTI_3_5
    }

    fn write(&mut self, heights_m: &[f64], applied_seq: u64) -> Result<(), HwError> {
        let h = self.header(heights_m, applied_seq)?;
        // Re-sent until the plant answers: a plant that starts after the DM
        // writer (or restarts) still gets the surface. The acknowledgement
        // is the header: the light is not copied.
        let publisher = &self.publisher;
        ask_plant(
            &self.state,
            self.ack_timeout,
            "dm (plant)",
            || publisher.send(&h, heights_m),
            |s, _| (s.dm_applied_seq == applied_seq).then_some(()),
        )
    }

    fn close(&mut self) -> Result<(), HwError> {
        Ok(())
    }
}

/// The simulated tip-tilt mirror.
pub struct SimTipTilt {
    publisher: MsgPublisher<SimTtmTopic>,
    state: SliceSubscriber<SimState>,
    range: f64,
    ack_timeout: Duration,
}

impl SimTipTilt {
    /// A TTM of ±`range` λ0/D on `bus`.
    pub fn new(bus: &Bus, range: f64, ack_timeout: Duration) -> Result<Self, HwError> {
        Ok(SimTipTilt {
            publisher: bus.msg_publisher::<SimTtmTopic>()?,
            state: bus.subscriber::<SimState>()?,
            range,
            ack_timeout,
        })
    }
}

impl TipTiltMirror for SimTipTilt {
    fn range_lam0_d(&self) -> f64 {
        self.range
    }

    fn write(&mut self, tip: f64, tilt: f64, applied_seq: u64) -> Result<(), HwError> {
        if !(tip.is_finite()
            && tilt.is_finite()
            && tip.abs() <= self.range
            && tilt.abs() <= self.range)
        {
            return Err(HwError::Invalid {
                device: "ttm",
                reason: format!("({tip}, {tilt}) outside ±{} λ0/D", self.range),
            });
        }
        let publisher = &self.publisher;
        let send = || {
            publisher.send(&SimTtm {
                applied_seq,
                t_write_ns: now_ns(),
                tip,
                tilt,
            })
        };
        ask_plant(
            &self.state,
            self.ack_timeout,
            "ttm (plant)",
            send,
            |s, _| (s.ttm_applied_seq == applied_seq).then_some(()),
        )
    }
}

/// The simulated camera.
pub struct SimCamera {
    state: SliceSubscriber<SimState>,
    /// Asks the plant for the image of a state (it propagates none unasked).
    ask: MsgPublisher<SimExposeTopic>,
    /// The light with the camera image of the newest state that had one.
    latest: Option<StateView>,
    /// The newest state the plant published (its camera image may not
    /// have come yet).
    newest: LightKey,
    model: CameraModel,
    rng: SeededRng,
    size: usize,
}

impl SimCamera {
    /// A `size`² camera with `model` on `bus`; `seed` seeds its noise.
    pub fn new(bus: &Bus, size: usize, model: CameraModel, seed: u64) -> Result<Self, HwError> {
        Ok(SimCamera {
            state: bus.subscriber::<SimState>()?,
            ask: bus.msg_publisher::<SimExposeTopic>()?,
            latest: None,
            newest: LightKey::NONE,
            model,
            rng: SeededRng::new(seed),
            size,
        })
    }

    fn refresh(&mut self) -> Result<(), HwError> {
        while let Some(s) = self.state.receive()? {
            absorb(&mut self.newest, &mut self.latest, s.header(), s.payload());
        }
        Ok(())
    }

    /// Waits (up to `timeout`) until the camera image of the newest state
    /// has come, asking the plant for it (again every [`RESEND`]: a plant
    /// that starts late or restarts still answers).
    fn current_image(&mut self, timeout: Duration) -> Result<(), HwError> {
        self.refresh()?;
        if image_of(self.newest, &self.latest) {
            return Ok(());
        }
        let newest = std::cell::Cell::new(self.newest);
        let mut latest = self.latest.take();
        let ask = &self.ask;
        let send = || {
            ask.send(&SimExpose {
                dm_applied_seq: newest.get().dm,
                t_write_ns: now_ns(),
            })
        };
        let got = ask_plant(&self.state, timeout, "camera (plant)", send, |h, p| {
            let mut n = newest.get();
            absorb(&mut n, &mut latest, h, p);
            newest.set(n);
            image_of(n, &latest).then_some(())
        });
        (self.newest, self.latest) = (newest.get(), latest);
        got
    }
}

/// What sets the light the plant publishes: the DM state, the TTM state
/// and the drift's steps (a drifting bench changes its light under a DM
/// and TTM at rest).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct LightKey {
    dm: u64,
    ttm: u64,
    drift_steps: u32,
}

impl LightKey {
    /// No state heard yet.
    const NONE: LightKey = LightKey {
        dm: NO_SEQ,
        ttm: NO_SEQ,
        drift_steps: u32::MAX,
    };

    fn of(h: &SimStateHeader) -> LightKey {
        LightKey {
            dm: h.dm_applied_seq,
            ttm: h.ttm_applied_seq,
            drift_steps: h.drift_steps,
        }
    }
}

/// Takes one `sim/state` message into the camera's newest state and its
/// latest image (a state's first message carries no image).
fn absorb(newest: &mut LightKey, latest: &mut Option<StateView>, h: &SimStateHeader, p: &[f64]) {
    *newest = LightKey::of(h);
    if h.width > 0 {
        *latest = Some(view(h, p));
    }
}

/// Whether `latest` is the image of state `newest` (the same DM, TTM and
/// drift: an image from before a TTM move or a drift step is not).
fn image_of(newest: LightKey, latest: &Option<StateView>) -> bool {
    latest
        .as_ref()
        .is_some_and(|v| LightKey::of(&v.header) == newest)
}

impl Camera for SimCamera {
    fn size(&self) -> usize {
        self.size
    }

    fn expose(&mut self, exposure_s: f64) -> Result<RawFrame, HwError> {
        if !(exposure_s.is_finite() && exposure_s > 0.0 && exposure_s <= 60.0) {
            return Err(HwError::Invalid {
                device: "camera",
                reason: format!("exposure {exposure_s} s outside (0, 60]"),
            });
        }
        self.current_image(Duration::from_secs(10))?;
        let t_start_ns = now_ns();
        // A DM change during the exposure spoils it; a drift step or a TTM
        // move does not (the light changes under an exposure on a bench too).
        let before = self.newest.dm;
        std::thread::sleep(Duration::from_secs_f64(exposure_s));
        self.refresh()?;
        let after = self.newest.dm;
        if after != before {
            return Err(HwError::StateChanged { before, after });
        }
        let Some(v) = &self.latest else {
            return Err(HwError::Timeout {
                device: "camera (plant)",
                timeout: Duration::from_secs(10),
            });
        };
        if v.camera.len() != self.size * self.size {
            return Err(HwError::Invalid {
                device: "camera",
                reason: format!(
                    "the plant's image has {} pixels, the camera {}²",
                    v.camera.len(),
                    self.size
                ),
            });
        }
        let (pixels_adu, saturated) = self.model.expose(&mut self.rng, &v.camera, exposure_s);
        Ok(RawFrame {
            pixels_adu,
            size: self.size,
            saturated,
            t_start_ns,
            dm_state: Some(after),
        })
    }
}

/// The light at one fiber over time, as the plant published it, and the
/// photodiode's sample clock running over it.
#[derive(Debug)]
struct SampleClock {
    /// Light states by the time they took effect: (t [ns], dm seq, power).
    timeline: VecDeque<(u64, u64, f64)>,
    /// Start of the next sample [ns].
    next_t_ns: u64,
    /// Sample period [ns].
    dt_ns: u64,
    sampling: Sampling,
    /// How long after the plant's light a state takes effect at the
    /// detector: the DM's settle time [ns].
    settle_ns: u64,
}

impl SampleClock {
    fn new(start_ns: u64, dt_ns: u64, sampling: Sampling) -> Self {
        SampleClock {
            timeline: VecDeque::new(),
            next_t_ns: start_ns,
            dt_ns: dt_ns.max(1),
            sampling,
            settle_ns: 0,
        }
    }

    /// The plant's light `power` for DM state `seq`, published at `t_ns`:
    /// in effect once the DM has settled, `settle_ns` later.
    fn push(&mut self, t_ns: u64, seq: u64, power: f64) {
        let t_ns = t_ns.saturating_add(self.settle_ns);
        // A state's second message (with the camera image) changes
        // nothing at the fiber.
        if self
            .timeline
            .back()
            .is_some_and(|&(_, s, q)| s == seq && q == power)
        {
            return;
        }
        self.timeline.push_back((t_ns, seq, power));
    }

    /// The samples complete by `now_ns` (at most `max`), each drawn by
    /// `sample` from the power in effect when it started, in blocks that
    /// never span a state change.
    fn take(
        &mut self,
        now_ns: u64,
        max: usize,
        mut sample: impl FnMut(f64) -> f64,
    ) -> Vec<SampleBlock> {
        let dt = self.dt_ns;
        let mut blocks: Vec<SampleBlock> = Vec::new();
        let mut count = 0;
        while self.next_t_ns + dt <= now_ns && count < max {
            let t = self.next_t_ns;
            // The state in effect at t: the last one that started at or before t.
            while self.timeline.len() > 1 && self.timeline[1].0 <= t {
                self.timeline.pop_front();
            }
            // A triggered clock restarts when the next state takes effect
            // during this sample: the sample is discarded.
            if self.sampling == Sampling::DmTriggered
                && let Some(&(t_next, _, _)) = self.timeline.get(1)
                && t_next < t + dt
            {
                self.next_t_ns = t_next;
                continue;
            }
            let (seq, p) = match self.timeline.front() {
                Some(&(t0, seq, p)) if t0 <= t => (seq, p),
                _ => (NO_SEQ, 0.0),
            };
            let v = sample(p);
            match blocks.last_mut() {
                Some(b) if b.dm_state == Some(seq) => b.samples_adu.push(v),
                _ => blocks.push(SampleBlock {
                    t0_ns: t,
                    dt_ns: dt,
                    samples_adu: vec![v],
                    dm_state: Some(seq),
                    channel: 0,
                }),
            }
            self.next_t_ns += dt;
            count += 1;
        }
        // Do not fall behind by more than a second after a stall.
        if now_ns.saturating_sub(self.next_t_ns) > 1_000_000_000 {
            self.next_t_ns = now_ns;
        }
        blocks
    }
}

/// The simulated photodiode behind fiber `fiber`, sampled in real time;
/// or, with several [`PdChannel`]s, the detector of several channels read
/// at once on one sample clock (photodiodes behind several fibers, a
/// spectrometer's channels), each with its own noise. A DM state's light
/// reaches it once the DM has settled, `settle` after the plant published
/// it: as on a bench, the samples taken while the DM settles belong to the
/// state before.
pub struct SimPhotodiode {
    state: SliceSubscriber<SimState>,
    channels: Vec<SimChannel>,
    rate_hz: f64,
    /// Behind a filter: the channel it is moving to (or at) and when it
    /// is there [ns]; its move time [ns]. Only that channel's samples are
    /// kept, from its arrival on.
    filter: Option<SimFilter>,
}

/// The simulated filter in front of a [`SimPhotodiode`].
#[derive(Debug, Clone, Copy)]
struct SimFilter {
    move_ns: u64,
    target: Option<usize>,
    arrive_ns: u64,
}

/// One channel of a [`SimPhotodiode`]: what it senses, its clock (every
/// channel's runs from the same start on the same period) and its noise.
struct SimChannel {
    spec: PdChannel,
    clock: SampleClock,
    rng: SeededRng,
}

impl SimPhotodiode {
    /// A photodiode at `rate_hz` on `bus` behind `fiber` with `model`;
    /// `seed` seeds its noise. Its ADC runs free ([`Sampling::FreeRunning`]).
    pub fn new(
        bus: &Bus,
        fiber: usize,
        rate_hz: f64,
        model: PhotodiodeModel,
        seed: u64,
    ) -> Result<Self, HwError> {
        let one = PdChannel {
            fiber,
            wavelength: None,
            model,
        };
        Self::of_channels(bus, vec![one], rate_hz, seed)
    }

    /// A detector of `channels` read at once at `rate_hz` on `bus`; channel
    /// k's noise is seeded by `seed` + k (channel 0's as [`Self::new`]'s).
    pub fn of_channels(
        bus: &Bus,
        channels: Vec<PdChannel>,
        rate_hz: f64,
        seed: u64,
    ) -> Result<Self, HwError> {
        let dt = (1e9 / rate_hz).round().max(1.0) as u64;
        let start = now_ns();
        Ok(SimPhotodiode {
            state: bus.subscriber::<SimState>()?,
            channels: (channels.into_iter().enumerate())
                .map(|(k, spec)| SimChannel {
                    spec,
                    clock: SampleClock::new(start, dt, Sampling::FreeRunning),
                    rng: SeededRng::new(seed.wrapping_add(k as u64)),
                })
                .collect(),
            rate_hz,
            filter: None,
        })
    }

    /// The same detector behind a filter that takes `move_time` to reach a
    /// channel ([`Photodiode::select`]): only the channel it is at is
    /// sampled, from its arrival on.
    pub fn with_filter(mut self, move_time: Duration) -> Self {
        self.filter = Some(SimFilter {
            move_ns: u64::try_from(move_time.as_nanos()).unwrap_or(u64::MAX),
            target: None,
            arrive_ns: 0,
        });
        self
    }

    /// The same photodiode behind a DM that settles in `settle` after each
    /// write (`[dm] settle_ms`; none by default).
    pub fn with_settle(mut self, settle: Duration) -> Self {
        for c in &mut self.channels {
            c.clock.settle_ns = u64::try_from(settle.as_nanos()).unwrap_or(u64::MAX);
        }
        self
    }

    /// The same photodiode with its ADC clocked by `sampling`.
    pub fn with_sampling(mut self, sampling: Sampling) -> Self {
        for c in &mut self.channels {
            c.clock.sampling = sampling;
        }
        self
    }

    /// The detector model (of channel 0).
    pub fn model(&self) -> &PhotodiodeModel {
        &self.channels[0].spec.model
    }
}

/// Channel `spec`'s light in a `sim/state` payload `p` of header `h`
/// [relative to P0], or why the plant's light has none for it.
fn channel_power(spec: &PdChannel, h: &SimStateHeader, p: &[f64]) -> Result<f64, String> {
    let nf = h.n_fibers as usize;
    if spec.fiber >= nf.max(1) {
        return Err(format!(
            "the plant's light has {nf} fibers, this detector reads fiber {}",
            spec.fiber
        ));
    }
    let at = match spec.wavelength {
        None => spec.fiber,
        Some(w) if w < h.n_wavelengths as usize => {
            h.per_wavelength_range().start + w * nf + spec.fiber
        }
        Some(w) => {
            return Err(format!(
                "the plant's light has {} wavelengths, this spectrometer's channel reads \
                 wavelength {w} (run the plant in the spectrometer's band, `--band broad`)",
                h.n_wavelengths
            ));
        }
    };
    Ok(p.get(at).copied().unwrap_or(0.0))
}

impl Photodiode for SimPhotodiode {
    fn rate_hz(&self) -> f64 {
        self.rate_hz
    }

    fn channels(&self) -> usize {
        self.channels.len()
    }

    fn select(&mut self, k: usize) -> Result<(), HwError> {
        let Some(f) = self.filter.as_mut() else {
            return Ok(());
        };
        if k >= self.channels.len() {
            return Err(HwError::Invalid {
                device: "photodiode",
                reason: format!("no filter position {k} of {}", self.channels.len()),
            });
        }
        if f.target != Some(k) {
            f.target = Some(k);
            f.arrive_ns = now_ns().saturating_add(f.move_ns);
        }
        Ok(())
    }

    fn in_position(&self) -> Option<usize> {
        let f = self.filter.as_ref()?;
        f.target.filter(|_| now_ns() >= f.arrive_ns)
    }

    fn read_block(&mut self, max: usize) -> Result<Vec<SampleBlock>, HwError> {
        while let Some(s) = self.state.receive()? {
            let h = s.header();
            for c in &mut self.channels {
                let p =
                    channel_power(&c.spec, h, s.payload()).map_err(|reason| HwError::Invalid {
                        device: "photodiode",
                        reason,
                    })?;
                c.clock.push(h.t_write_ns, h.dm_applied_seq, p);
            }
        }
        let now = now_ns();
        let mut out = Vec::new();
        let filter = self.filter;
        for (k, c) in self.channels.iter_mut().enumerate() {
            let (model, rng) = (&c.spec.model, &mut c.rng);
            let blocks = c.clock.take(now, max, |p| {
                let mut saturated = false;
                model.sample(rng, p, &mut saturated)
            });
            for b in blocks {
                match filter {
                    None => out.push(SampleBlock { channel: k, ..b }),
                    Some(f) if f.target == Some(k) => {
                        // The samples begun once the filter was there.
                        let skip = f.arrive_ns.saturating_sub(b.t0_ns).div_ceil(b.dt_ns.max(1));
                        let skip = usize::try_from(skip).unwrap_or(usize::MAX);
                        if skip < b.samples_adu.len() {
                            out.push(SampleBlock {
                                t0_ns: b.t0_ns + skip as u64 * b.dt_ns,
                                samples_adu: b.samples_adu[skip..].to_vec(),
                                channel: k,
                                ..b
                            });
                        }
                    }
                    Some(_) => {} // the filter is elsewhere: no light of this band
                }
            }
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Sample start times and states of `blocks`.
    fn starts(blocks: &[SampleBlock]) -> Vec<(u64, u64)> {
        blocks
            .iter()
            .flat_map(|b| {
                (0..b.samples_adu.len() as u64)
                    .map(move |i| (b.t0_ns + i * b.dt_ns, b.dm_state.unwrap_or(NO_SEQ)))
            })
            .collect()
    }

    /// States 1 from t = 0 and 2 from t = 250 (mid-sample) on a 100 ns
    /// clock, sampled until 600, with the power as the sample value.
    fn run(sampling: Sampling) -> Vec<SampleBlock> {
        let mut c = SampleClock::new(0, 100, sampling);
        c.push(0, 1, 10.0);
        c.push(0, 1, 10.0); // the same state's camera message
        c.push(250, 2, 20.0);
        c.take(600, 100, |p| p)
    }

    #[test]
    fn a_free_running_clock_starts_a_new_state_on_its_next_tick() {
        let b = run(Sampling::FreeRunning);
        // The sample straddling the change at 250 is the old state's (its
        // start's); the new state's first whole sample starts at 300.
        assert_eq!(
            starts(&b),
            vec![(0, 1), (100, 1), (200, 1), (300, 2), (400, 2), (500, 2)]
        );
        assert_eq!(b[0].samples_adu, vec![10.0; 3]);
        assert_eq!(b[1].samples_adu, vec![20.0; 3]);
    }

    #[test]
    fn a_triggered_clock_restarts_when_a_state_takes_effect() {
        let b = run(Sampling::DmTriggered);
        // The sample from 200 is interrupted at 250 and discarded; the
        // clock restarts at 250: the new state's samples start there.
        assert_eq!(
            starts(&b),
            vec![(0, 1), (100, 1), (250, 2), (350, 2), (450, 2)]
        );
        assert_eq!(b[1].samples_adu, vec![20.0; 3]);
        // A state change on a tick interrupts nothing.
        let mut c = SampleClock::new(0, 100, Sampling::DmTriggered);
        c.push(0, 1, 1.0);
        c.push(200, 2, 2.0);
        assert_eq!(
            starts(&c.take(400, 100, |p| p)),
            vec![(0, 1), (100, 1), (200, 2), (300, 2)]
        );
    }

    /// Behind a DM that settles in 150 ns, state 2 (light at 250) takes
    /// effect at 400: the samples from 300 are still state 1's.
    #[test]
    fn a_state_takes_effect_once_the_dm_has_settled() {
        let mut c = SampleClock::new(0, 100, Sampling::FreeRunning);
        c.settle_ns = 150;
        c.push(0, 1, 10.0);
        c.push(250, 2, 20.0);
        let b = c.take(600, 100, |p| p);
        assert_eq!(
            starts(&b),
            vec![
                (0, NO_SEQ),
                (100, NO_SEQ),
                (200, 1),
                (300, 1),
                (400, 2),
                (500, 2)
            ]
        );
        assert_eq!(b.last().unwrap().samples_adu, vec![20.0; 2]);
    }
}
