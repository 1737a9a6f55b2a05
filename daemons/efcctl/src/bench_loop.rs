//! `efcctl bench loop`: where a fiber-EFC iteration's time goes when the
//! bench itself is fast (DM settle 0, photodiode readings of 10 samples at
//! 10 kHz). From the run's bus recording, per iteration: wall time, the
//! plant's optical computation (`sim/state` compute times), the photodiode
//! integration (`photodiode/reading` spans), and the rest — bus hops,
//! estimation, control, sequencing: the software overhead. Then the CPU the
//! idle daemons use (from /proc), which must be ~0 (no busy-wait).
//! The set-up, the measurement and the report are [`efc_bench::loop_run`]'s.

use crate::bus::BusOpts;
use crate::run::{RunArgs, run};
use efc_bench::loop_config::LoopBench;
use efc_bench::loop_run::LoopSetup;
use std::path::PathBuf;
use std::time::Duration;

/// Arguments of `efcctl bench loop` (the bench's changes are [`LoopBench`]).
#[derive(clap::Args, Debug)]
pub struct BenchLoopArgs {
    /// Base configuration (its optics, control and plant).
    #[arg(long, default_value = "config/hcst-t.toml")]
    config: PathBuf,
    /// Iterations.
    #[arg(long, default_value_t = 30, allow_negative_numbers = true, value_parser = crate::flags::count_in(1..=crate::flags::MAX_ITERATIONS))]
    iterations: u64,
    #[command(flatten)]
    bench: LoopBench,
}

/// Run `efcctl bench loop`.
pub fn bench(a: &BenchLoopArgs) -> anyhow::Result<()> {
    let bench = a.bench.clone().private(std::process::id());
    let setup = LoopSetup::up(&std::env::current_exe()?, &a.config, &bench)?;
    for failed in setup.make_fifo(bench.rt_priority) {
        eprintln!("{failed}");
    }
    let result = run(&RunArgs {
        opts: BusOpts {
            config: Some(setup.cfg.clone()),
            ..BusOpts::default()
        },
        iterations: a.iterations,
        mode: efc_wfsc::sim::Mode::Fiber,
        out: Some(setup.dir.join("run")),
        force: true,
        stall_s: 60.0,
        json: false,
    });
    // Idle: the loop is done, the daemons wait for events.
    let idle = setup.idle_cpu(Duration::from_secs(3));
    setup.down();
    result?;
    print!("{}", setup.report(&idle)?);
    Ok(())
}
