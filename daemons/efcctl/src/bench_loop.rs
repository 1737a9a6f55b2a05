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
use efc_bench::loop_config::{LoopBench, chain_rt, loop_config};
use efc_bus::recording::RecordingReader;
use efc_bus::roster::Daemon;
use efc_launch::procs::{cpu_seconds, daemons_with_arg};
use efc_runs::analysis::{breakdown, quantiles};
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

/// Run `efcctl bench loop`.
pub fn bench(a: &BenchLoopArgs) -> anyhow::Result<()> {
    let pid = std::process::id();
    let (instance, prefix) = (format!("benchloop{pid}"), format!("efcbl{pid}_"));
    let text = std::fs::read_to_string(&a.config)
        .with_context(|| format!("reading {}", a.config.display()))?;
    let bench = LoopBench {
        instance,
        prefix: prefix.clone(),
        cpu_latency_us: a.cpu_latency_us,
        no_cpu_latency: a.no_cpu_latency,
        pin: a.pin,
        pupil_samples: a.pupil_samples,
        triggered_photodiode: a.triggered_photodiode,
    };
    let t = loop_config(&text, &bench)?;
    if let Some(us) = a.cpu_latency_us {
        // Refused here, not only logged by the supervisor: a bench that
        // asked for it must not silently measure without it.
        efc_daemon::cpu_latency::CpuLatencyRequest::new(us).with_context(|| {
            format!("--cpu-latency-us {us}: {}", efc_daemon::cpu_latency::DEVICE)
        })?;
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
        for (pid, name) in daemons_with_arg(&prefix) {
            let Some(below) = Daemon::from_name(&name).and_then(chain_rt) else {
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
        mode: efc_wfsc::sim::Mode::Fiber,
        out: Some(dir.join("run")),
        force: true,
        stall_s: 60.0,
    });
    // Idle: the loop is done, the daemons wait for events.
    let procs = daemons_with_arg(&prefix);
    let before: Vec<Option<f64>> = procs.iter().map(|(p, _)| cpu_seconds(*p)).collect();
    std::thread::sleep(Duration::from_secs(3));
    let idle: Vec<(String, f64)> = procs
        .iter()
        .zip(&before)
        .filter_map(|((p, n), b)| Some((n.clone(), (cpu_seconds(*p)? - (*b)?) / 3.0 * 100.0)))
        .collect();
    let _ = Command::new(&exe)
        .args(["down", "--config", &cfg_s])
        .status();
    result?;

    // Per-iteration breakdown from the recording.
    let reader = RecordingReader::new(std::io::BufReader::new(std::fs::File::open(
        dir.join("run/bus.efcrec"),
    )?))?;
    let (b, tr) = breakdown(reader)?;
    if b.wall_ms.is_empty() {
        anyhow::bail!("no iterations recorded");
    }
    println!(
        "\n{} iterations (N = {}), per iteration [ms]:      p10      p50      p90      max",
        b.wall_ms.len(),
        t["optics"]["pupil_samples"]
    );
    println!(
        "wall time                                 {}",
        quantiles(b.wall_ms.clone())
    );
    println!(
        "plant optics (sim/state compute)          {}",
        quantiles(b.optics_ms)
    );
    println!(
        "photodiode integration (5 × 10 samples)   {}",
        quantiles(b.integration_ms)
    );
    println!(
        "photodiode sampling phase (ADC clock)     {}",
        quantiles(b.phase_ms)
    );
    println!(
        "software overhead (the rest)              {}",
        quantiles(b.overhead_ms.clone())
    );
    println!(
        "  the same, with the sampling phase       {}",
        quantiles(b.overhead_with_phase_ms)
    );
    if !b.irregular.is_empty() {
        println!("irregular iterations (counted above):");
        for l in &b.irregular {
            println!("  {l}");
        }
    }
    let steps: Vec<f64> = b.overhead_ms.iter().map(|o| 6.0 / (o * 1e-3)).collect();
    println!(
        "probe-step rate without optics/integration [Hz] (6 DM states per iteration): median {:.0}",
        {
            let mut s = steps;
            s.sort_by(|a, b| a.total_cmp(b));
            s[s.len() / 2]
        }
    );
    println!(
        "\nhops of one DM state and of an iteration's end [µs]:      n      p10      p50      p90      max"
    );
    for (k, v) in tr.hops() {
        println!("  {k:<58} {:5} {}", v.len(), quantiles(v));
    }
    println!("\nidle CPU b.overhead_ms 3 s after the run [% of one core]:");
    for (n, c) in idle {
        println!("  {n:<16} {c:6.2}");
    }
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}
