//! efc-estimator: pairwise-probe estimation of the fibxel. It follows the
//! supervisor's measurement requests and the photodiode's readings, feeds
//! efc-wfsc's estimator one measurement at a time (so a recursive Kalman
//! estimator can replace it), and publishes `estimate/field` when an
//! iteration's probes are complete.

use clap::Parser;
use efc_bus::clock::now_ns;
use efc_bus::schema::{EstimateHeader, MeasureRequest, MeasureRole};
use efc_bus::topics::{DmControl, Estimate, Measure, PdReading};
use efc_daemon::{DaemonArgs, LoopKit, exit, init_logging, runtime, shutdown_signal};
use efc_wfsc::estimator::{Estimator, Measurement, PairwiseEstimator, Sign, Step};
use nalgebra::DVector;
use std::collections::BTreeMap;
use std::time::Duration;

const NAME: &str = "efc-estimator";

fn main() -> std::process::ExitCode {
    init_logging();
    exit(NAME, run(&DaemonArgs::parse()))
}

fn run(args: &DaemonArgs) -> anyhow::Result<()> {
    let setup = args.setup()?;
    let kit = LoopKit::new(&setup.config)?;
    let (bus, mut hb) = setup.open(NAME, Duration::from_millis(50))?;
    let mut requests = bus.msg_subscriber::<Measure>()?;
    let mut readings = bus.msg_subscriber::<PdReading>()?;
    let control = bus.subscriber::<DmControl>()?;
    let out = bus.publisher::<Estimate>()?;
    let mut command = DVector::zeros(kit.n_actuators());
    let mut lin = None;
    let mut asked: BTreeMap<u64, MeasureRequest> = BTreeMap::new();
    let mut current: Option<(u64, PairwiseEstimator, u64)> = None; // (iteration, estimator, first req)
    let mut seq = 0u64;
    let pairs = kit.engine.pairs();
    let rt = runtime()?;
    rt.block_on(async {
        let mut beat = tokio::time::interval(hb.period());
        let stop = shutdown_signal();
        tokio::pin!(stop);
        loop {
            tokio::select! {
                r = requests.ready() => r?,
                r = readings.ready() => r?,
                _ = beat.tick() => { hb.beat(0)?; continue; }
                _ = &mut stop => break,
            }
            while let Some(c) = control.receive()? {
                if c.payload().len() == command.len() {
                    command.copy_from_slice(c.payload());
                }
            }
            while let Some(r) = requests.receive()? {
                asked.insert(r.req_seq, r);
            }
            while let Some(reading) = readings.receive()? {
                let Some(req) = asked.remove(&reading.req_seq) else {
                    continue;
                };
                let value = kit.model_power(reading.mean);
                match MeasureRole::from_u32(req.role) {
                    Some(MeasureRole::Unprobed) => {
                        if kit.relinearize(req.iteration, lin.is_some()) {
                            lin = Some(kit.engine.linearize(&command)?);
                        }
                        let Some(l) = &lin else { continue };
                        let plan = kit.engine.probe_plan(&l.blocks[0], &[value]);
                        let mut est = PairwiseEstimator::new(1, pairs);
                        est.begin(plan.responses.clone());
                        est.update(&Measurement::Intensity {
                            step: Step::Unprobed,
                            values: vec![value],
                        })?;
                        current = Some((req.iteration, est, req.req_seq));
                    }
                    Some(MeasureRole::Probe) => {
                        let Some((it, est, first)) = current.as_mut() else {
                            continue;
                        };
                        if *it != req.iteration || req.probe_index < 0 {
                            continue;
                        }
                        let sign = if req.probe_sign > 0 {
                            Sign::Plus
                        } else {
                            Sign::Minus
                        };
                        est.update(&Measurement::Intensity {
                            step: Step::Probe {
                                k: req.probe_index as usize,
                                sign,
                            },
                            values: vec![value],
                        })?;
                        if req.probe_index as usize == pairs - 1 && sign == Sign::Minus {
                            let e = est.estimate()?;
                            let q = e.quality.first().copied();
                            let h = EstimateHeader {
                                seq,
                                iteration: *it,
                                t_write_ns: now_ns(),
                                first_req_seq: *first,
                                last_req_seq: req.req_seq,
                                dm_applied_seq: req.dm_applied_seq,
                                condition: q.map_or(f64::NAN, |q| q.condition),
                                residual: q.map_or(f64::NAN, |q| q.residual),
                                kind: 0,
                                n: e.field.len() as u32,
                                n_wavelengths: 1,
                                has_covariance: 0,
                            };
                            let data: Vec<f64> =
                                e.field.iter().flat_map(|z| [z.re, z.im]).collect();
                            out.send(&h, &data)?;
                            seq += 1;
                            current = None;
                        }
                    }
                    _ => {}
                }
            }
        }
        anyhow::Ok(())
    })
}
