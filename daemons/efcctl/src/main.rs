//! `efcctl`: the operator's command-line tool for an efc bench.
//!
//! `model` evaluates the optical model of a bench configuration, `simulate`
//! runs the wavefront-control loop in one process against a simulated truth,
//! `up`/`run`/`down` operate the daemons. The logic is in the library crates
//! (efc-launch: processes and systemd; efc-runs: run directories, products
//! and recordings); efcctl parses the arguments, calls them and prints.
//! Exit codes: 0 on success, 2 for a bad configuration, map or usage, 1 for
//! other failures.

mod align;
mod bench_bus;
mod bench_loop;
mod bus;
mod calibrate;
mod control;
mod demo;
mod dm_trip;
mod dmtools;
mod down;
mod flags;
mod install;
mod launch;
mod launcher;
mod model;
mod record;
mod run;
mod simulate;
mod status;
mod up_systemd;

use clap::{Parser, Subcommand};
use std::process::ExitCode;

/// efcctl: operate an efc wavefront-control bench.
#[derive(Parser, Debug)]
#[command(name = "efcctl", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Evaluate the optical model of a bench: fiber coupling, P0, SMF NI,
    /// pixel-aperture NI and disc NI at the fiber, per wavelength and band.
    Model(model::ModelArgs),
    /// Run the closed loop in one process (truth bench measured, model bench
    /// controlling), or a study (`efcctl simulate tiptilt ...`).
    Simulate(Box<simulate::SimulateArgs>),
    /// Tools on an instance's bus: topics, test traffic, heartbeats, health.
    Bus(bus::BusArgs),
    /// Record every topic of an instance into a file.
    Record(record::RecordArgs),
    /// Replay a recording into a live instance.
    Replay(record::ReplayArgs),
    /// Benchmarks of the running system.
    #[command(subcommand)]
    Bench(BenchCommand),
    /// Start an instance's daemons (a detached launcher supervises them)
    /// and wait until every heartbeat is alive.
    Up(launch::UpArgs),
    /// Stop an instance's launcher and its daemons.
    Down(down::DownArgs),
    /// The launcher, daemons, loop status and iceoryx2 files of an instance.
    Status(status::StatusArgs),
    /// Install the daemons as systemd services: binaries, units, sysusers and
    /// tmpfiles snippets, the configuration (then the commands to run).
    Install(install::InstallArgs),
    /// Write the model Jacobian as a file for the controller (`[control] jacobian_file`).
    Calibrate(calibrate::CalibrateArgs),
    /// Put a poke or a sinusoid on the DM's user channel (or clear it).
    Poke(dmtools::PokeArgs),
    /// Set the DM's flat channel (from a FITS file, or zero).
    Flat(dmtools::FlatArgs),
    /// The DM writer's trip: `efcctl dm reset` closes the loop again,
    /// `efcctl dm status` says whether it is tripped open.
    Dm(dm_trip::DmArgs),
    /// Ask the supervisor for a closed-loop run; show progress; write the run directory.
    Run(run::RunArgs),
    /// Pause the running loop after its current step.
    Pause(control::ControlArgs),
    /// Resume a paused loop.
    Resume(control::ControlArgs),
    /// Stop the running loop (the DM keeps its last control command).
    Stop(control::ControlArgs),
    /// Change the loop's parameters from the next iteration on (gain,
    /// regularisation, probe amplitude bounds, pause), validated as the
    /// configuration is: an invalid value is refused with the reason and
    /// changes nothing.
    Set(control::SetArgs),
    /// Find a fiber's position on the bench by a DM sine scan (the loop
    /// idle): its offset from the model [λ0/D].
    Align(align::AlignArgs),
    /// The main job: `up`, `run`, `down` on the simulated HCST-T bench.
    Demo(demo::DemoArgs),
    /// The supervisor of the daemons' processes (started by `efcctl up`).
    #[command(hide = true)]
    Launcher(launcher::LauncherArgs),
}

#[derive(Subcommand, Debug)]
enum BenchCommand {
    /// Latency of the bus between two processes (round trip and one-way).
    Bus(bench_bus::BenchBusArgs),
    /// Where a loop iteration's time goes, and the idle daemons' CPU.
    Loop(bench_loop::BenchLoopArgs),
    /// The echo side of `bench bus` (started by it).
    #[command(hide = true)]
    BusEcho(bench_bus::EchoArgs),
}

/// An error that is the user's input's fault (exit code 2).
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct InputError(pub String);

fn main() -> ExitCode {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn"));
    let max = filter.max_level_hint();
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .init();
    // iceoryx2's messages through the same filter.
    efc_bus::logging::follow_tracing_level(max);
    let cli = Cli::parse();
    quiet_on_closed_stdout();
    let result = match std::panic::catch_unwind(|| dispatch(cli)) {
        Ok(r) => r,
        // The reader of stdout went away (`efcctl bus topics | head`): stop
        // as a pipeline's writer does, after unwinding ran every cleanup.
        Err(p) if is_closed_stdout(&*p) => return ExitCode::from(141),
        Err(p) => std::panic::resume_unwind(p),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("efcctl: error: {e:#}");
            if let Some(x) = e.downcast_ref::<run::Exit>() {
                ExitCode::from(x.code)
            } else if is_input(&e) {
                ExitCode::from(2)
            } else {
                ExitCode::FAILURE
            }
        }
    }
}

/// Whether `e` is the user's input's fault (exit code 2): an
/// [`InputError`], or a library's error that says so.
fn is_input(e: &anyhow::Error) -> bool {
    e.downcast_ref::<InputError>().is_some()
        || e.downcast_ref::<efc_launch::LaunchError>()
            .is_some_and(efc_launch::LaunchError::is_input)
        || e.downcast_ref::<efc_runs::RunsError>()
            .is_some_and(efc_runs::RunsError::is_input)
}

/// `println!`'s panic when stdout is a closed pipe.
fn is_closed_stdout(payload: &(dyn std::any::Any + Send)) -> bool {
    let msg = payload
        .downcast_ref::<String>()
        .map(String::as_str)
        .or_else(|| payload.downcast_ref::<&str>().copied())
        .unwrap_or("");
    msg.starts_with("failed printing to stdout") && msg.contains("Broken pipe")
}

/// Silences the panic message of a write to a closed stdout (every other
/// panic is reported as before).
fn quiet_on_closed_stdout() {
    let default = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        if !is_closed_stdout(info.payload()) {
            default(info);
        }
    }));
}

/// Runs one subcommand.
fn dispatch(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Model(args) => model::run(&args),
        Command::Simulate(args) => simulate::run(&args),
        Command::Bus(args) => bus::run(&args),
        Command::Record(args) => record::record(&args),
        Command::Replay(args) => record::replay(&args),
        Command::Bench(BenchCommand::Bus(args)) => bench_bus::run(&args),
        Command::Bench(BenchCommand::BusEcho(args)) => bench_bus::echo(&args),
        Command::Bench(BenchCommand::Loop(args)) => bench_loop::bench(&args),
        Command::Calibrate(args) => calibrate::run(&args),
        Command::Poke(args) => dmtools::poke(&args),
        Command::Flat(args) => dmtools::flat(&args),
        Command::Dm(args) => dm_trip::dm(&args),
        Command::Run(args) => run::run(&args).map(|_| ()),
        Command::Demo(args) => demo::demo(&args),
        Command::Pause(args) => control::control_cmd(&args, efc_bus::schema::ControlCommand::Pause),
        Command::Resume(args) => {
            control::control_cmd(&args, efc_bus::schema::ControlCommand::Resume)
        }
        Command::Stop(args) => control::control_cmd(&args, efc_bus::schema::ControlCommand::Stop),
        Command::Set(args) => control::set_cmd(&args),
        Command::Align(args) => align::align(&args),
        Command::Up(args) => launch::up(&args),
        Command::Down(args) => down::down(&args),
        Command::Status(args) => status::status(&args),
        Command::Install(args) => install::run(&args),
        Command::Launcher(args) => launcher::launcher(&args),
    }
}
