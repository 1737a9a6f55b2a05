//! `efcctl bench loop` around its run: the private instance started on the
//! benchmark's configuration ([`LoopSetup::up`]), its daemons made
//! SCHED_FIFO, the idle daemons' CPU after the run, the instance stopped, and
//! the report of where an iteration's time went ([`report`]).

use crate::BenchError;
use crate::loop_config::{LoopBench, chain_rt, loop_config};
use efc_bus::recording::RecordingReader;
use efc_bus::roster::Daemon;
use efc_launch::procs::{cpu_seconds, daemons_with_arg};
use efc_runs::analysis::{STATES_PER_ITERATION, breakdown, quantiles};
use std::fmt::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

impl LoopBench {
    /// These changes on the private instance and prefix of process `pid`.
    pub fn private(self, pid: u32) -> LoopBench {
        LoopBench {
            instance: format!("benchloop{pid}"),
            prefix: format!("efcbl{pid}_"),
            ..self
        }
    }
}

/// A benchmark's instance, up.
#[derive(Debug)]
pub struct LoopSetup {
    /// The benchmark's directory (its configuration, the run).
    pub dir: PathBuf,
    /// The benchmark's configuration file.
    pub cfg: PathBuf,
    /// The benchmark's configuration.
    pub table: toml::Table,
    exe: PathBuf,
    prefix: String,
}

impl LoopSetup {
    /// Makes the configuration of `bench` from the file `config`, refuses a
    /// wake-up latency bound that cannot be held, writes it into a directory
    /// of this process and runs `<exe> up` on it (`<exe> down` if that failed).
    pub fn up(exe: &Path, config: &Path, bench: &LoopBench) -> Result<LoopSetup, BenchError> {
        let text = std::fs::read_to_string(config)
            .map_err(|e| BenchError::Failed(format!("reading {}: {e}", config.display())))?;
        let table = loop_config(&text, bench)?;
        // Refused here, not only logged by the supervisor: a bench that
        // asked for it must not silently measure without it.
        drop(crate::bus_bench::hold_cpu_latency(bench.cpu_latency_us)?);
        let dir = std::env::temp_dir().join(format!("efc-bench-loop-{}", std::process::id()));
        std::fs::create_dir_all(&dir)?;
        let cfg = dir.join("bench.toml");
        let toml = toml::to_string(&table).map_err(|e| BenchError::Config(e.to_string()))?;
        std::fs::write(&cfg, toml)?;
        let setup = LoopSetup {
            dir,
            cfg,
            table,
            exe: exe.to_path_buf(),
            prefix: bench.prefix.clone(),
        };
        if !setup.efcctl("up").status()?.success() {
            setup.down();
            return Err(BenchError::Failed("efcctl up failed".into()));
        }
        Ok(setup)
    }

    /// `<exe> <cmd> --config <cfg>`.
    fn efcctl(&self, cmd: &str) -> Command {
        let mut c = Command::new(&self.exe);
        c.args([cmd, "--config", &self.cfg.display().to_string()]);
        c
    }

    /// Stops the instance (`<exe> down`).
    pub fn down(&self) {
        let _ = self.efcctl("down").status();
    }

    /// Makes the loop's daemons SCHED_FIFO (`chrt`) at `prio` and the
    /// priorities [`chain_rt`] puts below it (at least 1); returns a line for
    /// each daemon that could not be (none for no `prio`).
    pub fn make_fifo(&self, prio: Option<u8>) -> Vec<String> {
        let mut failed = Vec::new();
        let Some(prio) = prio else {
            return failed;
        };
        for (pid, name) in daemons_with_arg(&self.prefix) {
            let Some(below) = Daemon::from_name(&name).and_then(chain_rt) else {
                continue;
            };
            let prio = prio.saturating_sub(below).max(1);
            let ok = Command::new("chrt")
                .args(["-a", "-f", "-p", &prio.to_string(), &pid.to_string()])
                .stdout(Stdio::null())
                .status()
                .is_ok_and(|s| s.success());
            if !ok {
                failed.push(format!(
                    "could not make {name} (pid {pid}) SCHED_FIFO {prio}"
                ));
            }
        }
        failed
    }

    /// The CPU each daemon of the instance uses over `span` [% of one core].
    pub fn idle_cpu(&self, span: Duration) -> Vec<(String, f64)> {
        let procs = daemons_with_arg(&self.prefix);
        let before: Vec<Option<f64>> = procs.iter().map(|(p, _)| cpu_seconds(*p)).collect();
        std::thread::sleep(span);
        let s = span.as_secs_f64().max(1e-9);
        procs
            .iter()
            .zip(&before)
            .filter_map(|((p, n), b)| Some((n.clone(), (cpu_seconds(*p)? - (*b)?) / s * 100.0)))
            .collect()
    }

    /// The report of the run in `<dir>/run` and of `idle` ([`report`]);
    /// the directory is removed after it was read.
    pub fn report(&self, idle: &[(String, f64)]) -> Result<String, BenchError> {
        let file = std::fs::File::open(self.dir.join("run/bus.efcrec"))?;
        let reader = RecordingReader::new(std::io::BufReader::new(file))
            .map_err(efc_runs::RunsError::from)?;
        let samples = self
            .table
            .get("optics")
            .and_then(|o| o.get("pupil_samples"))
            .map_or("?".to_string(), ToString::to_string);
        let text = report(reader, &samples, idle)?;
        let _ = std::fs::remove_dir_all(&self.dir);
        Ok(text)
    }
}

/// The median probe-step rate of iterations with `overhead_ms` of software
/// time each, [`STATES_PER_ITERATION`] DM states per iteration [Hz] (NaN
/// for none).
fn step_rate(overhead_ms: &[f64]) -> f64 {
    let mut s: Vec<f64> = overhead_ms
        .iter()
        .map(|o| STATES_PER_ITERATION as f64 / (o * 1e-3))
        .collect();
    s.sort_by(|a, b| a.total_cmp(b));
    s.get(s.len() / 2).copied().unwrap_or(f64::NAN)
}

/// Where the iterations of the recording `reader` spent their time [ms],
/// the hops of a DM state and of an iteration's end [µs], and the idle
/// daemons' CPU `idle` [% of one core]; `samples` is the pupil's.
pub fn report<R: std::io::Read>(
    reader: RecordingReader<R>,
    samples: &str,
    idle: &[(String, f64)],
) -> Result<String, BenchError> {
    let (b, tr) = breakdown(reader)?;
    if b.wall_ms.is_empty() {
        return Err(BenchError::Failed("no iterations recorded".into()));
    }
    let mut s = format!(
        "\n{} iterations (N = {samples}), per iteration [ms]:      p10      p50      p90      max\n",
        b.wall_ms.len()
    );
    for (label, v) in [
        ("wall time                               ", &b.wall_ms),
        ("plant optics (sim/state compute)        ", &b.optics_ms),
        (
            "photodiode integration (5 × 10 samples) ",
            &b.integration_ms,
        ),
        ("photodiode sampling phase (ADC clock)   ", &b.phase_ms),
        ("software overhead (the rest)            ", &b.overhead_ms),
        (
            "  the same, with the sampling phase     ",
            &b.overhead_with_phase_ms,
        ),
    ] {
        let _ = writeln!(s, "{label}  {}", quantiles(v.clone()));
    }
    if !b.irregular.is_empty() {
        s += "irregular iterations (counted above):\n";
        for l in &b.irregular {
            let _ = writeln!(s, "  {l}");
        }
    }
    let _ = writeln!(
        s,
        "probe-step rate without optics/integration [Hz] ({STATES_PER_ITERATION} DM states per iteration): median {:.0}",
        step_rate(&b.overhead_ms)
    );
    s += "\nhops of one DM state and of an iteration's end [µs]:      n      p10      p50      p90      max\n";
    for (k, v) in tr.hops() {
        let _ = writeln!(s, "  {k:<58} {:5} {}", v.len(), quantiles(v));
    }
    s += "\nidle CPU over 3 s after the run [% of one core]:\n";
    for (n, c) in idle {
        let _ = writeln!(s, "  {n:<16} {c:6.2}");
    }
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_step_rate_is_the_median_and_none_is_nan() {
        // 5 DM states in the median overhead of 2 ms.
        assert_eq!(step_rate(&[2.0, 1.0, 4.0]), 2500.0);
        assert!(step_rate(&[]).is_nan());
    }

    #[test]
    fn a_private_bench_is_named_by_its_process() {
        let b = LoopBench {
            pin: true,
            ..LoopBench::default()
        }
        .private(42);
        assert_eq!(
            (b.instance.as_str(), b.prefix.as_str()),
            ("benchloop42", "efcbl42_")
        );
        assert!(b.pin && b.cpu_latency_us.is_none());
    }
}
