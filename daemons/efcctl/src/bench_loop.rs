//! `efcctl bench loop`: where a fiber-EFC iteration's time goes when the
//! bench itself is fast (DM settle 0, photodiode readings of 10 samples at
//! 10 kHz). From the run's bus recording, per iteration: wall time, the
//! plant's optical computation (`sim/state` compute times), the photodiode
//! integration (`photodiode/reading` spans), and the rest — bus hops,
//! estimation, control, sequencing: the software overhead. Then the CPU the
//! idle daemons use (from /proc), which must be ~0 (no busy-wait).

use crate::bus::BusOpts;
use crate::run::{RunArgs, run};
use anyhow::Context;
use efc_bus::recording::RecordingReader;
use efc_bus::schema::{
    DmAppliedHeader, DmChannelHeader, EstimateHeader, MeasureRequest, MeasureRole, NO_SEQ,
    PhotodiodeReading, SimDmHeader, SimStateHeader,
};
use efc_bus::topics::{
    DmApplied, DmControl, DmProbe, Estimate, Measure, PdReading, SimDm, SimState, Topic,
};
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::Command;
use std::time::Duration;

/// Arguments of `efcctl bench loop`.
#[derive(clap::Args, Debug)]
pub struct BenchLoopArgs {
    /// Base configuration (its optics, control and plant).
    #[arg(long, default_value = "config/hcst-t.toml")]
    config: PathBuf,
    /// Iterations.
    #[arg(long, default_value_t = 30, allow_negative_numbers = true, value_parser = crate::flags::count_in(1..=crate::flags::MAX_ITERATIONS))]
    iterations: u64,
    /// Pupil samples (overrides the config; smaller = faster plant).
    #[arg(long, allow_negative_numbers = true, value_parser = clap::value_parser!(u16).range(16..=2048))]
    pupil_samples: Option<u16>,
    /// Place the processes on the CPUs as the two-CPU `[cpus]` example of
    /// `config/hcst-t.toml` does: the DM writer and the plant (the
    /// simulated DM's device side) on CPU 1, every other daemon and this
    /// `efcctl run` on CPU 0.
    #[arg(long)]
    pin: bool,
    /// Run the loop's daemons as SCHED_FIFO (`chrt`): the DM writer at this
    /// priority, the supervisor 1 below, the photodiode 2, the controller 3
    /// and the estimator 4 below (the order a probe step needs them in), as
    /// `CPUSchedulingPolicy=fifo` would on the testbed: they run before any
    /// ordinary process woken with them. The simulated bench (plant) stays
    /// an ordinary process: a FIFO plant computing for milliseconds would
    /// hold off every FIFO daemon woken on its CPU. Needs CAP_SYS_NICE.
    #[arg(long, value_parser = clap::value_parser!(u8).range(1..=99))]
    rt_priority: Option<u8>,
    /// Sets `supervisor.cpu_wakeup_latency_us`: the supervisor holds this
    /// PM QoS bound on the CPUs' wake-up latency [µs] during the run
    /// (`/dev/cpu_dma_latency`; 0 keeps idle CPUs polling instead of
    /// halting). Needs write access to the device.
    #[arg(long, conflicts_with = "no_cpu_latency")]
    cpu_latency_us: Option<u32>,
    /// Removes `supervisor.cpu_wakeup_latency_us` from the configuration:
    /// idle CPUs halt during the run (the kernel's default).
    #[arg(long)]
    no_cpu_latency: bool,
    /// Sets `photodiode.sampling = "dm-triggered"`: the photodiode's ADC
    /// clock restarts when a DM state takes effect (a DAQ start trigger on
    /// the DM driver's settled signal), so a reading has no sampling phase.
    #[arg(long)]
    triggered_photodiode: bool,
}

/// The loop's daemons (`--rt-priority`), by their priority below the
/// given one: the DM writer first (a probe step starts with it), then the
/// supervisor and the photodiode, then the estimator and the controller,
/// whose work at a reading can wait for the supervisor's next probe.
/// `--pin`: the CPU of each process on a two-CPU machine (`[cpus]`).
const TWO_CPU_PLACEMENT: &[(&str, u8)] = &[
    ("dm", 1),
    ("plant", 1),
    ("photodiode", 0),
    ("camera", 0),
    ("estimator", 0),
    ("controller", 0),
    ("supervisor", 0),
    ("recorder", 0),
    ("efcctl", 0),
];

const CHAIN_RT: [(&str, u8); 5] = [
    ("efc-dm", 0),
    ("efc-supervisor", 1),
    ("efc-photodiode", 2),
    ("efc-controller", 3),
    ("efc-estimator", 4),
];

fn quantiles(mut v: Vec<f64>) -> String {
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

/// CPU seconds (user + system) of `pid` from /proc.
fn cpu_s(pid: u32) -> Option<f64> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let rest = s.rsplit(')').next()?;
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks: f64 = f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?;
    Some(ticks / 100.0)
}

/// Daemons whose command line carries `prefix`.
fn daemons(prefix: &str) -> Vec<(u32, String)> {
    let mut out = Vec::new();
    if let Ok(rd) = std::fs::read_dir("/proc") {
        for e in rd.flatten() {
            let Ok(pid) = e.file_name().to_string_lossy().parse::<u32>() else {
                continue;
            };
            let Ok(cmd) = std::fs::read(format!("/proc/{pid}/cmdline")) else {
                continue;
            };
            let args: Vec<String> = cmd
                .split(|&b| b == 0)
                .map(|a| String::from_utf8_lossy(a).into_owned())
                .collect();
            if args.iter().any(|a| a == prefix) && args.first().is_some_and(|a| a.contains("efc-"))
            {
                let name = args[0].rsplit('/').next().unwrap_or("").to_string();
                out.push((pid, name));
            }
        }
    }
    out
}

/// Run `efcctl bench loop`.
pub fn bench(a: &BenchLoopArgs) -> anyhow::Result<()> {
    let pid = std::process::id();
    let (instance, prefix) = (format!("benchloop{pid}"), format!("efcbl{pid}_"));
    let text = std::fs::read_to_string(&a.config)
        .with_context(|| format!("reading {}", a.config.display()))?;
    let mut t: toml::Table = toml::from_str(&text)?;
    let set = |t: &mut toml::Table, sec: &str, key: &str, v: toml::Value| {
        let s = t
            .entry(sec)
            .or_insert(toml::Value::Table(Default::default()));
        if let Some(s) = s.as_table_mut() {
            s.insert(key.into(), v);
        }
    };
    set(&mut t, "dm", "settle_ms", 0.0.into());
    set(&mut t, "photodiode", "rate_hz", 10_000.0.into());
    set(&mut t, "photodiode", "block", 10.into());
    set(&mut t, "photodiode", "samples_per_reading", 10.into());
    set(&mut t, "bus", "instance", instance.clone().into());
    set(&mut t, "bus", "prefix", prefix.clone().into());
    if let Some(us) = a.cpu_latency_us {
        // Refused here, not only logged by the supervisor: a bench that
        // asked for it must not silently measure without it.
        efc_daemon::cpu_latency::CpuLatencyRequest::new(us).with_context(|| {
            format!("--cpu-latency-us {us}: {}", efc_daemon::cpu_latency::DEVICE)
        })?;
        set(
            &mut t,
            "supervisor",
            "cpu_wakeup_latency_us",
            i64::from(us).into(),
        );
    }
    if a.no_cpu_latency
        && let Some(s) = t.get_mut("supervisor").and_then(|s| s.as_table_mut())
    {
        s.remove("cpu_wakeup_latency_us");
    }
    if a.pin {
        for (key, cpu) in TWO_CPU_PLACEMENT {
            set(&mut t, "cpus", key, vec![i64::from(*cpu)].into());
        }
    }
    if let Some(n) = a.pupil_samples {
        set(&mut t, "optics", "pupil_samples", i64::from(n).into());
    }
    if a.triggered_photodiode {
        set(&mut t, "photodiode", "sampling", "dm-triggered".into());
    }
    let dir = std::env::temp_dir().join(format!("efc-bench-loop-{pid}"));
    std::fs::create_dir_all(&dir)?;
    let cfg = dir.join("bench.toml");
    std::fs::write(&cfg, toml::to_string(&t)?)?;
    let exe = std::env::current_exe()?;
    let cfg_s = cfg.display().to_string();
    if !Command::new(&exe)
        .args(["up", "--config", &cfg_s])
        .status()?
        .success()
    {
        let _ = Command::new(&exe)
            .args(["down", "--config", &cfg_s])
            .status();
        anyhow::bail!("efcctl up failed");
    }
    if let Some(prio) = a.rt_priority {
        for (pid, name) in daemons(&prefix) {
            let Some(&(_, below)) = CHAIN_RT.iter().find(|(n, _)| *n == name) else {
                continue;
            };
            let prio = prio.saturating_sub(below).max(1);
            let ok = Command::new("chrt")
                .args(["-a", "-f", "-p", &prio.to_string(), &pid.to_string()])
                .stdout(std::process::Stdio::null())
                .status()
                .is_ok_and(|s| s.success());
            if !ok {
                eprintln!("could not make {name} (pid {pid}) SCHED_FIFO {prio}");
            }
        }
    }
    let result = run(&RunArgs {
        opts: BusOpts {
            config: Some(cfg.clone()),
            ..BusOpts::default()
        },
        iterations: a.iterations,
        mode: "fiber".into(),
        out: Some(dir.join("run")),
        force: true,
        stall_s: 60.0,
    });
    // Idle: the loop is done, the daemons wait for events.
    let procs = daemons(&prefix);
    let before: Vec<Option<f64>> = procs.iter().map(|(p, _)| cpu_s(*p)).collect();
    std::thread::sleep(Duration::from_secs(3));
    let idle: Vec<(String, f64)> = procs
        .iter()
        .zip(&before)
        .filter_map(|((p, n), b)| Some((n.clone(), (cpu_s(*p)? - (*b)?) / 3.0 * 100.0)))
        .collect();
    let _ = Command::new(&exe)
        .args(["down", "--config", &cfg_s])
        .status();
    result?;

    // Per-iteration breakdown from the recording.
    let reader = RecordingReader::new(std::io::BufReader::new(std::fs::File::open(
        dir.join("run/bus.efcrec"),
    )?))?;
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
        if states.len() != 6 || reads.len() != 5 || dt < p + i + f {
            irregular.push(format!(
                "iteration {k}: {} DM states, {} readings, wall {:.3} ms, optics {:.3} ms",
                states.len(),
                reads.len(),
                dt * 1e3,
                p * 1e3
            ));
        }
    }
    if wall.is_empty() {
        anyhow::bail!("no iterations recorded");
    }
    println!(
        "\n{} iterations (N = {}), per iteration [ms]:      p10      p50      p90      max",
        wall.len(),
        t["optics"]["pupil_samples"]
    );
    println!(
        "wall time                                 {}",
        quantiles(wall.clone())
    );
    println!(
        "plant optics (sim/state compute)          {}",
        quantiles(optics)
    );
    println!(
        "photodiode integration (5 × 10 samples)   {}",
        quantiles(integ)
    );
    println!(
        "photodiode sampling phase (ADC clock)     {}",
        quantiles(phase)
    );
    println!(
        "software overhead (the rest)              {}",
        quantiles(over.clone())
    );
    println!(
        "  the same, with the sampling phase       {}",
        quantiles(with_phase)
    );
    if !irregular.is_empty() {
        println!("irregular iterations (counted above):");
        for l in &irregular {
            println!("  {l}");
        }
    }
    let steps: Vec<f64> = over.iter().map(|o| 6.0 / (o * 1e-3)).collect();
    println!(
        "probe-step rate without optics/integration [Hz] (6 DM states per iteration): median {:.0}",
        {
            let mut s = steps;
            s.sort_by(|a, b| a.total_cmp(b));
            s[s.len() / 2]
        }
    );
    tr.print();
    println!("\nidle CPU over 3 s after the run [% of one core]:");
    for (n, c) in idle {
        println!("  {n:<16} {c:6.2}");
    }
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}

/// A reading's integration time [s]: its n samples' span, n · dt.
fn integration_s(r: &PhotodiodeReading) -> f64 {
    let span = r.t1_ns.saturating_sub(r.t0_ns) as f64 * 1e-9;
    if r.n > 1 {
        span * r.n as f64 / (r.n - 1) as f64
    } else {
        span
    }
}

/// The messages of a run, keyed for following one DM state through the
/// processes: every header carries its writer's `t_write_ns`
/// (`CLOCK_MONOTONIC`, one clock for all processes).
#[derive(Default)]
struct Trace {
    /// Probe and control commands by (channel role, seq): t_write.
    commands: BTreeMap<(u8, u64), u64>,
    /// Probes held by the DM writer until a reading: seq -> the request.
    held: BTreeMap<u64, u64>,
    /// Settled `dm/applied` by applied_seq.
    applied: BTreeMap<u64, DmAppliedHeader>,
    /// `sim/dm` t_write by applied_seq (first send).
    sim_dm: BTreeMap<u64, u64>,
    /// `sim/state` (t_write, compute) by dm_applied_seq (first).
    sim_state: BTreeMap<u64, (u64, f64)>,
    /// Requests by req_seq.
    requests: BTreeMap<u64, MeasureRequest>,
    /// Readings by req_seq.
    readings: BTreeMap<u64, PhotodiodeReading>,
    /// Estimates in order.
    estimates: Vec<EstimateHeader>,
    /// Control commands in order (by cause).
    controls: Vec<DmChannelHeader>,
}

impl Trace {
    fn add(&mut self, rec: &efc_bus::recording::Record) {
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

    /// One DM state's hops [µs] and the next command's cause.
    fn print(&self) {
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
                // Sent while the DM writer applies the clear (the plant's
                // optics): its wait adds nothing to the wall time.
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
        println!(
            "\nhops of one DM state and of an iteration's end [µs]:      n      p10      p50      p90      max"
        );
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
        for k in keys {
            let v = hops[k].clone();
            println!("  {k:<58} {:5} {}", v.len(), quantiles(v));
        }
    }
}
