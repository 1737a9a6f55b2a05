//! The configuration of `efcctl bench loop`: a bench configuration made
//! fast where the bench itself is slow (DM settle 0, photodiode readings of
//! 10 samples at 10 kHz), on a private instance, with the placements and
//! priorities the benchmark asks for.

use crate::BenchError;
use efc_bus::roster::Daemon;

/// What `efcctl bench loop` changes in the bench configuration and how it
/// runs the loop: the flags of `efcctl bench loop` (their docs are its help)
/// and the private instance they run on.
#[derive(clap::Args, Debug, Clone, Default, PartialEq, Eq)]
pub struct LoopBench {
    /// The private instance.
    #[arg(skip)]
    pub instance: String,
    /// The private iceoryx2 prefix.
    #[arg(skip)]
    pub prefix: String,
    /// Pupil samples (overrides the config; smaller = faster plant).
    #[arg(long, allow_negative_numbers = true, value_parser = clap::value_parser!(u16).range(16..=2048))]
    pub pupil_samples: Option<u16>,
    /// Place the processes on the CPUs as the two-CPU `[cpus]` layout that
    /// `config/hcst-t.toml` ships (for a base configuration without it): the
    /// DM writer and the plant (the simulated DM's device side) on CPU 1,
    /// every other daemon and this `efcctl run` on CPU 0.
    #[arg(long)]
    pub pin: bool,
    /// Run the loop's daemons as SCHED_FIFO (`chrt`): the DM writer at this
    /// priority, the supervisor 1 below, the photodiode 2, the controller 3
    /// and the estimator 4 below (the order a probe step needs them in), as
    /// `CPUSchedulingPolicy=fifo` would on the testbed: they run before any
    /// ordinary process woken with them. The simulated bench (plant) stays
    /// an ordinary process: a FIFO plant computing for milliseconds would
    /// hold off every FIFO daemon woken on its CPU. Needs CAP_SYS_NICE.
    #[arg(long, value_parser = clap::value_parser!(u8).range(1..=99))]
    pub rt_priority: Option<u8>,
    /// Sets `supervisor.cpu_wakeup_latency_us`: the supervisor holds this
    /// PM QoS bound on the CPUs' wake-up latency [µs] during the run
    /// (`/dev/cpu_dma_latency`; 0 keeps idle CPUs polling instead of
    /// halting). Needs write access to the device.
    #[arg(long, conflicts_with = "no_cpu_latency")]
    pub cpu_latency_us: Option<u32>,
    /// Removes `supervisor.cpu_wakeup_latency_us` from the configuration:
    /// idle CPUs halt during the run (the kernel's default).
    #[arg(long)]
    pub no_cpu_latency: bool,
    /// Sets `photodiode.sampling = "dm-triggered"`: the photodiode's ADC
    /// clock restarts when a DM state takes effect (a DAQ start trigger on
    /// the DM driver's settled signal), so a reading has no sampling phase.
    #[arg(long)]
    pub triggered_photodiode: bool,
}

/// The CPU of each process on a two-CPU machine (`[cpus]` keys): the
/// device side of the simulated DM (the DM writer and the plant) on CPU 1,
/// every other daemon and `efcctl run` on CPU 0.
pub fn two_cpu_placement() -> impl Iterator<Item = (&'static str, u8)> {
    Daemon::ALL
        .into_iter()
        .map(|d| (d.key(), u8::from(d.device_side())))
        .chain([("efcctl", 0)])
}

/// The loop's daemons made SCHED_FIFO by `--rt-priority`, by their
/// priority below the given one: the DM writer first (a probe step starts
/// with it), then the supervisor and the photodiode, then the estimator and
/// the controller, whose work at a reading can wait for the supervisor's
/// next probe. The plant (a FIFO plant computing for milliseconds would hold
/// off every FIFO daemon on its CPU), the camera and the recorder are not.
pub fn chain_rt(d: Daemon) -> Option<u8> {
    match d {
        Daemon::Dm => Some(0),
        Daemon::Supervisor => Some(1),
        Daemon::Photodiode => Some(2),
        Daemon::Controller => Some(3),
        Daemon::Estimator => Some(4),
        Daemon::Plant | Daemon::Camera | Daemon::Recorder => None,
    }
}

/// The bench configuration `text` (TOML) with the changes of `b`.
pub fn loop_config(text: &str, b: &LoopBench) -> Result<toml::Table, BenchError> {
    let mut t: toml::Table = toml::from_str(text).map_err(|e| BenchError::Config(e.to_string()))?;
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
    set(&mut t, "bus", "instance", b.instance.clone().into());
    set(&mut t, "bus", "prefix", b.prefix.clone().into());
    if let Some(us) = b.cpu_latency_us {
        set(
            &mut t,
            "supervisor",
            "cpu_wakeup_latency_us",
            i64::from(us).into(),
        );
    }
    if b.no_cpu_latency
        && let Some(s) = t.get_mut("supervisor").and_then(|s| s.as_table_mut())
    {
        s.remove("cpu_wakeup_latency_us");
    }
    if b.pin {
        for (key, cpu) in two_cpu_placement() {
            set(&mut t, "cpus", key, vec![i64::from(cpu)].into());
        }
    }
    if let Some(n) = b.pupil_samples {
        set(&mut t, "optics", "pupil_samples", i64::from(n).into());
    }
    if b.triggered_photodiode {
        set(&mut t, "photodiode", "sampling", "dm-triggered".into());
    }
    Ok(t)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_bench_is_made_fast_private_and_placed() {
        let b = LoopBench {
            instance: "bl1".into(),
            prefix: "efcbl1_".into(),
            pin: true,
            no_cpu_latency: true,
            pupil_samples: Some(64),
            ..Default::default()
        };
        let text = "[supervisor]\ncpu_wakeup_latency_us = 0\n[dm]\nsettle_ms = 5.0\n";
        let t = loop_config(text, &b).unwrap();
        assert_eq!(t["dm"]["settle_ms"].as_float(), Some(0.0));
        assert_eq!(t["bus"]["instance"].as_str(), Some("bl1"));
        assert!(t["supervisor"].get("cpu_wakeup_latency_us").is_none());
        assert_eq!(t["optics"]["pupil_samples"].as_integer(), Some(64));
        assert_eq!(t["cpus"]["dm"][0].as_integer(), Some(1));
        assert_eq!(t["cpus"]["estimator"][0].as_integer(), Some(0));
        assert_eq!(t["cpus"]["efcctl"][0].as_integer(), Some(0));
        assert!(loop_config("not toml [", &b).is_err());
        assert_eq!(chain_rt(Daemon::Dm), Some(0));
        assert_eq!(chain_rt(Daemon::Plant), None);
    }
}
