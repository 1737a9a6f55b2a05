//! efc-photodiode: samples the photodiode behind the fiber continuously,
//! publishes the sample blocks tagged with the DM state they were taken
//! under, and answers `measure/request`s with readings integrated only over
//! samples of the requested (applied and settled) DM state.

use clap::Parser;
use efc_bus::clock::now_ns;
use efc_bus::schema::{DEVICE_PHOTODIODE, NO_SEQ, PhotodiodeBlockHeader};
use efc_bus::topics::{DmApplied, Measure, PdReading, PdSamples};
use efc_daemon::timer::PreciseTimer;
use efc_daemon::{DaemonArgs, exit, init_logging, runtime, shutdown_signal};
use efc_hw::detectors::PhotodiodeModel;
use efc_hw::devices::Photodiode;
use efc_hw::integrator::Integrator;
use efc_hw::sim::SimPhotodiode;
use std::time::Duration;

const NAME: &str = "efc-photodiode";

fn main() -> std::process::ExitCode {
    init_logging();
    exit(NAME, run(&DaemonArgs::parse()))
}

fn run(args: &DaemonArgs) -> anyhow::Result<()> {
    let setup = args.setup()?;
    let p = setup.config.photodiode.clone();
    let (bus, mut hb) = setup.open(NAME, Duration::from_millis(50))?;
    let model = PhotodiodeModel::new(
        setup.config.plant.photodiode.as_ref(),
        p.samples_per_reading,
    );
    let full_scale_adu = model.full_scale_e / model.electrons_per_adu();
    let mut device = SimPhotodiode::new(&bus, 0, p.rate_hz, model, args.seed.wrapping_add(1))?;
    let mut requests = bus.msg_subscriber::<Measure>()?;
    let applied = bus.subscriber::<DmApplied>()?;
    let samples_pub = bus.publisher::<PdSamples>()?;
    let readings = bus.msg_publisher::<PdReading>()?;
    let mut integ = Integrator::new(
        0,
        p.samples_per_reading as u32,
        (p.request_timeout_ms * 1e6) as u64,
    );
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
        let dt = Duration::from_secs_f64(1.0 / p.rate_hz);
        let mut next = now_ns() + block_period.as_nanos() as u64;
        loop {
            tokio::select! {
                r = timer.sleep_until(next) => r?,
                r = requests.ready() => r?,
                _ = beat.tick() => { hb.beat(0)?; continue; }
                _ = &mut stop => break,
            }
            while let Some(s) = applied.receive()? {
                if s.header().flags & efc_bus::schema::APPLIED_SETTLED != 0 {
                    settled_state = s.header().applied_seq;
                }
            }
            let now = now_ns();
            while let Some(req) = requests.receive()? {
                if req.devices & DEVICE_PHOTODIODE != 0 {
                    integ.request(req, now);
                }
            }
            for block in device.read_block(p.block * 4)? {
                let state = block.dm_state.unwrap_or(settled_state);
                for chunk in block.samples_adu.chunks(p.block) {
                    let h = PhotodiodeBlockHeader {
                        first_seq: next_sample_seq,
                        t0_ns: block.t0_ns,
                        dt_ns: block.dt_ns,
                        dm_applied_seq: state,
                        t_write_ns: now_ns(),
                        n: chunk.len() as u32,
                        fiber: 0,
                    };
                    samples_pub.send(&h, chunk)?;
                    next_sample_seq += chunk.len() as u64;
                }
                for mut r in integ.samples(
                    state,
                    block.t0_ns,
                    block.dt_ns,
                    &block.samples_adu,
                    full_scale_adu,
                ) {
                    // The integrator stamps its last sample's time; the
                    // header's t_write_ns is when the reading is published.
                    r.t_write_ns = now_ns();
                    readings.send(&r)?;
                }
            }
            // Wake at the next block, or as soon as the pending reading can be
            // complete (not a whole block later).
            let missing = integ.head_missing();
            next = now_ns()
                + if missing > 0 {
                    (dt * missing).min(block_period) + Duration::from_micros(5)
                } else {
                    block_period
                }
                .as_nanos() as u64;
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
        }
        anyhow::Ok(())
    })
}
