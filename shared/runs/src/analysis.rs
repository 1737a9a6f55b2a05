//! The analysis of a run's bus recording: where a fiber-EFC iteration's
//! time goes ([`breakdown`]: per iteration, the wall time, the plant's
//! optical computation, the photodiode's integration and sampling phase,
//! and the rest, the software overhead) and the hops of one DM state
//! through the processes ([`Trace::hops`], in [`crate::trace`]). Every header carries its
//! writer's `t_write_ns` (`CLOCK_MONOTONIC`, one clock for all processes).

use crate::RunsError;
use efc_bus::recording::RecordingReader;
use efc_bus::schema::{MeasureRole, PhotodiodeReading, SimStateHeader};
use efc_bus::topics::{PdReading, SimState, Topic};
use std::io::Read;

/// DM states of one fiber-EFC iteration of the shipped bench (2 probe
/// pairs): the 4 probes, then the probe's clear written together with the
/// control update (the state the next unprobed reading is of).
pub const STATES_PER_ITERATION: usize = 5;

pub use crate::trace::Trace;

/// The p10, p50, p90 and max of `v`, formatted `{:8.3}` each.
pub fn quantiles(mut v: Vec<f64>) -> String {
    v.sort_by(|a, b| a.total_cmp(b));
    let q = |p: f64| v[((p * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1];
    format!(
        "{:8.3} {:8.3} {:8.3} {:8.3}",
        q(0.1),
        q(0.5),
        q(0.9),
        q(1.0)
    )
}

/// Per iteration (from one unprobed reading to the next) of a recording,
/// each [ms].
#[derive(Debug, Default, Clone, PartialEq)]
pub struct Breakdown {
    /// Wall time [ms].
    pub wall_ms: Vec<f64>,
    /// The plant's optics (`sim/state` compute times) [ms].
    pub optics_ms: Vec<f64>,
    /// The photodiode's integration [ms].
    pub integration_ms: Vec<f64>,
    /// The ADC's wait for its first whole sample after a state took effect
    /// (a free-running clock's phase) [ms].
    pub phase_ms: Vec<f64>,
    /// The rest: bus hops, estimation, control, sequencing [ms].
    pub overhead_ms: Vec<f64>,
    /// The rest with the sampling phase [ms].
    pub overhead_with_phase_ms: Vec<f64>,
    /// Iterations whose DM states or readings are not one iteration's (a
    /// retry, two states the plant took as one): said, still counted.
    pub irregular: Vec<String>,
}

/// Reads the recording `reader` to its end: the per-iteration breakdown
/// and the trace of its messages.
pub fn breakdown<R: Read>(reader: RecordingReader<R>) -> Result<(Breakdown, Trace), RunsError> {
    let mut plant: Vec<(u64, f64)> = Vec::new();
    // Readings: (t_write, integration [s], DM state, first sample's start).
    let mut pd: Vec<(u64, f64, u64, u64)> = Vec::new();
    let mut tr = Trace::default();
    for rec in reader {
        let rec = rec?;
        tr.add(&rec);
        match rec.topic {
            id if id == SimState::ID => {
                let h: SimStateHeader = bytemuck::pod_read_unaligned(&rec.header);
                // Once per state: its first message (fiber powers alone).
                if h.width == 0 {
                    plant.push((h.t_write_ns, h.compute_s));
                }
            }
            id if id == PdReading::ID => {
                let r: PhotodiodeReading = bytemuck::pod_read_unaligned(&rec.header);
                pd.push((r.t_write_ns, integration_s(&r), r.dm_applied_seq, r.t0_ns));
            }
            _ => {}
        }
    }
    // An iteration: from one unprobed reading to the next. Everything of
    // the iteration starts after the first (its probe plan) and the next
    // one's integration ends before the second; the status the supervisor
    // publishes after the first probe can be late by a CPU's wait.
    let mut marks: Vec<u64> = tr
        .readings
        .values()
        .filter(|r| {
            r.flags == 0
                && tr
                    .requests
                    .get(&r.req_seq)
                    .is_some_and(|m| m.role == MeasureRole::Unprobed as u32)
        })
        .map(|r| r.t_write_ns)
        .collect();
    marks.sort_unstable();
    let (mut wall, mut optics, mut integ, mut phase) = (vec![], vec![], vec![], vec![]);
    let (mut over, mut with_phase) = (vec![], vec![]);
    // Windows whose DM states or readings are not one iteration's (a retry,
    // two states the plant took as one): listed, still counted.
    let mut irregular = Vec::new();
    for (k, w) in marks.windows(2).enumerate() {
        let within = |t: u64| t > w[0] && t <= w[1];
        let dt = (w[1] - w[0]) as f64 * 1e-9;
        let states: Vec<f64> = plant
            .iter()
            .filter(|(t, _)| within(*t))
            .map(|x| x.1)
            .collect();
        // (integration, the ADC's wait for its first whole sample after the
        // state's light took effect: a free-running clock's phase) [s].
        let reads: Vec<(f64, f64)> = pd
            .iter()
            .filter(|x| within(x.0))
            .map(|&(_, i, state, t0)| {
                let phase = tr
                    .sim_state
                    .get(&state)
                    .map_or(0.0, |&(t, _)| t0.saturating_sub(t) as f64 * 1e-9);
                (i, phase)
            })
            .collect();
        let p: f64 = states.iter().sum();
        let i: f64 = reads.iter().map(|x| x.0).sum();
        let f: f64 = reads.iter().map(|x| x.1).sum();
        wall.push(dt * 1e3);
        optics.push(p * 1e3);
        integ.push(i * 1e3);
        phase.push(f * 1e3);
        over.push((dt - p - i - f) * 1e3);
        with_phase.push((dt - p - i) * 1e3);
        if states.len() != STATES_PER_ITERATION || reads.len() != 5 || dt < p + i + f {
            irregular.push(format!(
                "iteration {k}: {} DM states, {} readings, wall {:.3} ms, optics {:.3} ms",
                states.len(),
                reads.len(),
                dt * 1e3,
                p * 1e3
            ));
        }
    }
    Ok((
        Breakdown {
            wall_ms: wall,
            optics_ms: optics,
            integration_ms: integ,
            phase_ms: phase,
            overhead_ms: over,
            overhead_with_phase_ms: with_phase,
            irregular,
        },
        tr,
    ))
}

/// A reading's integration time [s]: its n samples' span, n · dt.
pub fn integration_s(r: &PhotodiodeReading) -> f64 {
    let span = r.t1_ns.saturating_sub(r.t0_ns) as f64 * 1e-9;
    if r.n > 1 {
        span * r.n as f64 / (r.n - 1) as f64
    } else {
        span
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use efc_bus::recording::{RecordingHeader, RecordingWriter};

    #[test]
    fn quantiles_are_nearest_ranks() {
        let v: Vec<f64> = (1..=10).map(f64::from).collect();
        assert_eq!(quantiles(v), "   1.000    5.000    9.000   10.000");
        assert_eq!(quantiles(vec![2.0]), "   2.000    2.000    2.000    2.000");
    }

    #[test]
    fn an_integration_spans_n_sample_periods() {
        let r = PhotodiodeReading {
            n: 10,
            t0_ns: 0,
            t1_ns: 900_000,
            ..Default::default()
        };
        assert!((integration_s(&r) - 1e-3).abs() < 1e-12);
    }

    #[test]
    fn a_recording_without_readings_has_no_iterations() {
        let mut bytes = Vec::new();
        let header = RecordingHeader {
            schema_version: efc_bus::SCHEMA_VERSION,
            start_unix_ns: 0,
            instance: "t".into(),
            topics: vec![],
        };
        RecordingWriter::new(&mut bytes, &header)
            .unwrap()
            .into_inner()
            .unwrap();
        let reader = RecordingReader::new(&bytes[..]).unwrap();
        let (b, t) = breakdown(reader).unwrap();
        assert!(b.wall_ms.is_empty() && b.irregular.is_empty());
        assert!(t.hops().is_empty());
    }
}
