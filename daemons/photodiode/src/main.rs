//! efc-photodiode: samples the photodiode behind the fiber continuously,
//! publishes the sample blocks tagged with the DM state they were taken
//! under, and answers `measure/request`s with readings integrated only over
//! samples of the requested (applied and settled) DM state. An armed
//! request waits for its state on `dm/applied` here, not in the supervisor.

use clap::Parser;
use efc_bus::clock::now_ns;
use efc_bus::schema::{DEVICE_PHOTODIODE, NO_SEQ, PhotodiodeBlockHeader, READING_TIMEOUT};
use efc_bus::topics::{DmApplied, Measure, PdReading, PdSamples};
use efc_daemon::timer::PreciseTimer;
use efc_daemon::{DaemonArgs, exit, init_logging, runtime, shutdown_signal};
use efc_hw::backend::open_photodiode;
use efc_hw::detectors::PhotodiodeModel;
use efc_hw::integrator::Integrator;
use efc_hw::trigger::Trigger;
use std::time::Duration;

const NAME: &str = "efc-photodiode";

fn main() -> std::process::ExitCode {
    init_logging();
    exit(NAME, run(&DaemonArgs::parse()))
}

fn run(args: &DaemonArgs) -> anyhow::Result<()> {
    let setup = args.setup()?;
    let p = setup.config.photodiode.clone();
    let (bus, mut hb) = setup.open(NAME, efc_bus::health::periods::PHOTODIODE)?;
    let model = PhotodiodeModel::new(
        setup.config.plant.photodiode.as_ref(),
        p.samples_per_reading,
    );
    let full_scale_adu = model.full_scale_e / model.electrons_per_adu();
    // The photodiode of `[photodiode] backend`, read on this loop's thread:
    // `read_block` returns what the ADC's buffer holds without waiting, so
    // a device thread would only add its two wake-ups to every reading.
    let mut device = open_photodiode(&p, 0, model, args.seed.wrapping_add(1), &bus)?;
    let mut requests = bus.msg_subscriber::<Measure>()?;
    let mut applied = bus.subscriber::<DmApplied>()?;
    let samples_pub = bus.publisher::<PdSamples>()?;
    let readings = bus.msg_publisher::<PdReading>()?;
    let mut integ = Integrator::new(
        0,
        p.samples_per_reading as u32,
        (p.request_timeout_ms * 1e6) as u64,
    )
    .keeping(4 * (p.samples_per_reading + p.block));
    // Armed requests, waiting for their DM state on `dm/applied`.
    let mut trigger = Trigger::new();
    // For a device that does not know the DM state: the latest settled one.
    let mut settled_state = NO_SEQ;
    let mut next_sample_seq = 0u64;
    let block_period =
        Duration::from_secs_f64(p.block as f64 / p.rate_hz).max(Duration::from_millis(1));
    let rt = runtime()?;
    rt.block_on(async {
        let mut timer = PreciseTimer::new()?;
        let mut beat = tokio::time::interval(hb.period());
        let stop = shutdown_signal();
        tokio::pin!(stop);
        let dt_ns = (1e9 / p.rate_hz).round().max(1.0) as u64;
        // Start of the next sample not read yet [ns], once one was read.
        let mut sample_end: Option<u64> = None;
        let mut next = now_ns() + block_period.as_nanos() as u64;
        // Woken this long ahead of a pending reading's due time [ns].
        let mut ahead = 0u64;
        let wake_ahead_ns = (p.wake_ahead_us * 1e3) as u64;
        loop {
            // Woken by `dm/applied` only while a request waits for its state.
            let waiting = trigger.is_waiting();
            tokio::select! {
                r = timer.sleep_until_ahead(next, ahead) => r?,
                r = requests.ready() => r?,
                r = applied.ready(), if waiting => r?,
                _ = beat.tick() => { hb.beat(0)?; continue; }
                _ = &mut stop => break,
            }
            let now = now_ns();
            let mut done = Vec::new();
            while let Some(req) = requests.receive()? {
                if req.devices & DEVICE_PHOTODIODE == 0 {
                    continue;
                }
                let fired = trigger.request(req, now);
                for r in fired.bound {
                    done.extend(integ.request(r, now));
                }
                for r in fired.dropped {
                    tracing::warn!(req = r.req_seq, "too many armed requests: dropped");
                    done.push(integ.unanswered(r, READING_TIMEOUT, now));
                }
            }
            while let Some(s) = applied.receive()? {
                let h = *s.header();
                if h.flags & efc_bus::schema::APPLIED_SETTLED != 0 {
                    settled_state = h.applied_seq;
                }
                for r in trigger.applied(&h) {
                    done.extend(integ.request(r, now));
                }
            }
            let blocks = device.read_block(p.block * 4)?;
            for block in &blocks {
                let state = block.dm_state.unwrap_or(settled_state);
                done.extend(integ.samples(
                    state,
                    block.t0_ns,
                    block.dt_ns,
                    &block.samples_adu,
                    full_scale_adu,
                ));
                sample_end = Some(block.t0_ns + block.samples_adu.len() as u64 * block.dt_ns);
            }
            // Readings first: the loop waits for them, not for the blocks.
            for mut r in done {
                // The integrator stamps its last sample's time; the
                // header's t_write_ns is when the reading is published.
                r.t_write_ns = now_ns();
                readings.send(&r)?;
            }
            for block in &blocks {
                let state = block.dm_state.unwrap_or(settled_state);
                for (i, chunk) in block.samples_adu.chunks(p.block).enumerate() {
                    let h = PhotodiodeBlockHeader {
                        first_seq: next_sample_seq,
                        t0_ns: block.t0_ns + (i * p.block) as u64 * block.dt_ns,
                        dt_ns: block.dt_ns,
                        dm_applied_seq: state,
                        t_write_ns: now_ns(),
                        n: chunk.len() as u32,
                        fiber: 0,
                    };
                    samples_pub.send(&h, chunk)?;
                    next_sample_seq += chunk.len() as u64;
                }
            }
            // Wake at the next block, or as soon as the pending reading can be
            // complete: when its last missing sample is over, on the
            // sampling grid (not a whole block, nor a sample period, later).
            let missing = integ.head_missing() as u64;
            let now = now_ns();
            let block_end = now + block_period.as_nanos() as u64;
            next = if missing == 0 {
                block_end
            } else {
                match sample_end {
                    Some(t) => t + missing * dt_ns + 1_000,
                    None => now + missing * dt_ns + 5_000,
                }
                .clamp(now, block_end)
            };
            // Waking ahead pays only for a reading's end, not for a block's.
            ahead = if next < block_end { wake_ahead_ns } else { 0 };
            for mut r in integ.expire(now_ns()) {
                r.t_write_ns = now_ns();
                tracing::warn!(
                    req = r.req_seq,
                    n = r.n,
                    "request timed out waiting for DM state {}",
                    r.dm_applied_seq
                );
                readings.send(&r)?;
            }
            for r in trigger.expire(now_ns()) {
                tracing::warn!(
                    req = r.req_seq,
                    "armed request timed out: no DM state with its commands"
                );
                let mut r = integ.unanswered(r, READING_TIMEOUT, now_ns());
                r.t_write_ns = now_ns();
                readings.send(&r)?;
            }
        }
        anyhow::Ok(())
    })
}
