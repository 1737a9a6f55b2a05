//! The messages of a run's recording keyed for following one DM state
//! through the processes ([`Trace`]), and the hops it took.

use crate::analysis::integration_s;
use efc_bus::recording::Record;
use efc_bus::schema::{
    DmAppliedHeader, DmChannelHeader, EstimateHeader, MeasureRequest, MeasureRole, NO_SEQ,
    PhotodiodeReading, SimDmHeader, SimStateHeader,
};
use efc_bus::topics::{
    DmApplied, DmControl, DmProbe, Estimate, Measure, PdReading, SimDm, SimState, Topic,
};
use std::collections::BTreeMap;

/// The messages of a run, keyed for following one DM state through the
/// processes: every header carries its writer's `t_write_ns`
/// (`CLOCK_MONOTONIC`, one clock for all processes).
#[derive(Debug, Default)]
pub struct Trace {
    /// Probe and control commands by (channel role, seq): t_write.
    pub(crate) commands: BTreeMap<(u8, u64), u64>,
    /// Probes held by the DM writer until a reading: seq -> the request.
    pub(crate) held: BTreeMap<u64, u64>,
    /// Settled `dm/applied` by applied_seq.
    pub(crate) applied: BTreeMap<u64, DmAppliedHeader>,
    /// `sim/dm` t_write by applied_seq (first send).
    pub(crate) sim_dm: BTreeMap<u64, u64>,
    /// `sim/state` (t_write, compute) by dm_applied_seq (first).
    pub(crate) sim_state: BTreeMap<u64, (u64, f64)>,
    /// Requests by req_seq.
    pub(crate) requests: BTreeMap<u64, MeasureRequest>,
    /// Readings by req_seq.
    pub(crate) readings: BTreeMap<u64, PhotodiodeReading>,
    /// Estimates in order.
    pub(crate) estimates: Vec<EstimateHeader>,
    /// Control commands in order (by cause).
    pub(crate) controls: Vec<DmChannelHeader>,
}

impl Trace {
    /// Takes in one record.
    pub fn add(&mut self, rec: &Record) {
        let h = &rec.header;
        match rec.topic {
            id if id == DmProbe::ID => {
                let c: DmChannelHeader = bytemuck::pod_read_unaligned(h);
                self.commands.insert((2, c.seq), c.t_write_ns);
                if c.cause_seq != NO_SEQ {
                    self.held.insert(c.seq, c.cause_seq);
                }
            }
            id if id == DmControl::ID => {
                let c: DmChannelHeader = bytemuck::pod_read_unaligned(h);
                self.commands.insert((1, c.seq), c.t_write_ns);
                self.controls.push(c);
            }
            id if id == DmApplied::ID => {
                let a: DmAppliedHeader = bytemuck::pod_read_unaligned(h);
                self.applied.entry(a.applied_seq).or_insert(a);
            }
            id if id == SimDm::ID => {
                let d: SimDmHeader = bytemuck::pod_read_unaligned(h);
                self.sim_dm.entry(d.applied_seq).or_insert(d.t_write_ns);
            }
            id if id == SimState::ID => {
                let d: SimStateHeader = bytemuck::pod_read_unaligned(h);
                self.sim_state
                    .entry(d.dm_applied_seq)
                    .or_insert((d.t_write_ns, d.compute_s));
            }
            id if id == Measure::ID => {
                let m: MeasureRequest = bytemuck::pod_read_unaligned(h);
                self.requests.insert(m.req_seq, m);
            }
            id if id == PdReading::ID => {
                let r: PhotodiodeReading = bytemuck::pod_read_unaligned(h);
                self.readings.insert(r.req_seq, r);
            }
            id if id == Estimate::ID => self.estimates.push(bytemuck::pod_read_unaligned(h)),
            _ => {}
        }
    }

    /// The hops of the DM states and of the iterations' ends [µs], each
    /// with its label, in the order of the hop's number, then its letter
    /// (1, 1c, 1h, 2, …, 7a, 7b, 8).
    pub fn hops(&self) -> Vec<(&'static str, Vec<f64>)> {
        let us = |a: u64, b: u64| (b as f64 - a as f64) * 1e-3;
        let mut hops: BTreeMap<&str, Vec<f64>> = BTreeMap::new();
        let mut push = |k: &'static str, v: f64| hops.entry(k).or_default().push(v);
        // Which DM state each request measured, and the command that made it.
        for a in self.applied.values() {
            let (Some(&t_dm), Some(&(t_state, compute))) = (
                self.sim_dm.get(&a.applied_seq),
                self.sim_state.get(&a.applied_seq),
            ) else {
                continue;
            };
            // The newest command included triggered this state; a held
            // probe was triggered by the reading that released it.
            let released = |k: &(u8, u64)| {
                let after = (k.0 == 2).then(|| self.held.get(&k.1)).flatten()?;
                self.readings.get(after).map(|r| r.t_write_ns)
            };
            let trig = [(1u8, a.channel_seq[1]), (2u8, a.channel_seq[2])]
                .iter()
                .filter_map(|k| match released(k) {
                    Some(t) => Some((t, 0)),
                    None => self.commands.get(k).map(|t| (*t, k.0)),
                })
                .filter(|(t, _)| *t <= a.t_acq_ns)
                .max();
            match trig {
                Some((t, 0)) => push(
                    "1h reading -> DM writer (held probe released)",
                    us(t, a.t_acq_ns),
                ),
                Some((t, 2)) => push("1 probe command -> DM writer received", us(t, a.t_acq_ns)),
                // The control update, with the probe's clear held for it
                // (one DM state): on the iteration's critical path.
                Some((t, _)) => push(
                    "1c control command -> DM writer received",
                    us(t, a.t_acq_ns),
                ),
                None => {}
            }
            push("2 DM writer: guard + sim/dm sent", us(a.t_acq_ns, t_dm));
            push(
                "3 sim/dm -> plant start (hop)",
                us(t_dm, t_state) - compute * 1e6,
            );
            push("4 plant optics", compute * 1e6);
            push("5 sim/state -> dm/applied sent", us(t_state, a.t_write_ns));
        }
        for m in self.requests.values() {
            let Some(r) = self.readings.get(&m.req_seq) else {
                continue;
            };
            if m.is_armed() {
                // Armed with its command: the photodiode binds it to the
                // state on `dm/applied`; samples count from the state's
                // taking effect (the plant's light).
                if let Some(&(t_state, _)) = self.sim_state.get(&r.dm_applied_seq) {
                    push(
                        "7a state in effect -> first sample (sampling phase)",
                        us(t_state, r.t0_ns),
                    );
                }
            } else if let Some(a) = self.applied.get(&m.dm_applied_seq) {
                push(
                    "6 dm/applied -> measure/request (supervisor)",
                    us(a.t_write_ns, m.t_write_ns),
                );
                push(
                    "7 request -> reading (photodiode, incl. integration)",
                    us(m.t_write_ns, r.t_write_ns),
                );
            }
            let end = r.t0_ns as f64 + integration_s(r) * 1e9;
            push(
                "7b integration end -> reading sent (photodiode)",
                (r.t_write_ns as f64 - end) * 1e-3,
            );
        }
        // Reading -> next probe command (supervisor), where the probe after
        // the reading is sent for at once: after the unprobed reading (the
        // probe plan), and after every probe in pixel mode. Probes held by
        // the DM writer (fiber mode) are sent ahead of the reading.
        let mut probe_cmds: Vec<(u64, bool)> = self
            .commands
            .iter()
            .filter(|(k, _)| k.0 == 2)
            .map(|(k, t)| (*t, self.held.contains_key(&k.1)))
            .collect();
        probe_cmds.sort();
        for r in self.readings.values() {
            let unprobed = self
                .requests
                .get(&r.req_seq)
                .is_some_and(|m| m.role == MeasureRole::Unprobed as u32);
            let next = probe_cmds.iter().find(|(t, _)| *t > r.t_write_ns);
            if let Some((t, false)) = next
                && (unprobed || self.held.is_empty())
            {
                let gap = us(r.t_write_ns, *t);
                if gap < 1e5 {
                    push("8 reading -> next probe command (supervisor)", gap);
                }
            }
        }
        for e in &self.estimates {
            if let Some(r) = self.readings.get(&e.last_req_seq) {
                push(
                    "9 last reading -> estimate (estimator)",
                    us(r.t_write_ns, e.t_write_ns),
                );
            }
            if let Some(c) = self.controls.iter().find(|c| c.cause_seq == e.seq) {
                push(
                    "10 estimate -> control command (controller)",
                    us(e.t_write_ns, c.t_write_ns),
                );
            }
        }
        let mut keys: Vec<_> = hops.keys().copied().collect();
        // By the hop's number, then its letter: 1, 1c, 1h, 2, …, 7a, 7b, 8.
        keys.sort_by_key(|k| {
            let tag = k.split(' ').next().unwrap_or("");
            let digits = tag.chars().take_while(char::is_ascii_digit).count();
            (
                tag[..digits].parse::<u32>().unwrap_or(u32::MAX),
                tag[digits..].to_string(),
            )
        });
        keys.into_iter()
            .map(|k| (k, hops.get(k).cloned().unwrap_or_default()))
            .collect()
    }
}
