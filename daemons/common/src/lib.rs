//! What every efc daemon does the same way: its command line (`--config`
//! plus bus overrides), logging, the bus, the heartbeat, and shutdown on
//! SIGTERM/SIGINT. Daemons stay thin: parse config, open the bus, run the loop.

use anyhow::Context;
use efc_bus::{Bus, BusParams, HeartbeatSender, Sizing};
use efc_config::Config;
use std::path::PathBuf;
use std::time::Duration;

/// The command line of a daemon.
#[derive(clap::Parser, Debug, Clone)]
pub struct DaemonArgs {
    /// Bench configuration (TOML).
    #[arg(long)]
    pub config: PathBuf,
    /// Override `bus.instance`.
    #[arg(long)]
    pub instance: Option<String>,
    /// Override `bus.prefix`.
    #[arg(long)]
    pub prefix: Option<String>,
    /// Override `bus.root`.
    #[arg(long)]
    pub root: Option<PathBuf>,
    /// Seed of the simulated detectors' noise and the plant's gain errors.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Light the plant is evaluated in (efc-plant only).
    #[arg(long, default_value = "mono", value_parser = ["mono", "broad"])]
    pub band: String,
}

/// A configuration error: the daemon exits with code 2.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct ConfigInvalid(pub String);

/// Starts logging to stderr (`RUST_LOG`, default info).
pub fn init_logging() {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
}

/// The loaded configuration with the bus overrides applied.
pub struct Setup {
    /// The configuration.
    pub config: Config,
    /// The bus of the instance.
    pub bus_params: BusParams,
    /// Slice sizes of the bench.
    pub sizing: Sizing,
}

impl DaemonArgs {
    /// Loads and validates the configuration (errors are [`ConfigInvalid`]).
    pub fn setup(&self) -> anyhow::Result<Setup> {
        let config = Config::load(&self.config).map_err(|e| ConfigInvalid(e.to_string()))?;
        let mut bus_params = config.bus.clone();
        if let Some(i) = &self.instance {
            bus_params.instance = i.clone();
        }
        if let Some(p) = &self.prefix {
            bus_params.prefix = p.clone();
        }
        if let Some(r) = &self.root {
            bus_params.root = Some(r.clone());
        }
        bus_params
            .validate()
            .map_err(|e| ConfigInvalid(format!("{}: {e}", self.config.display())))?;
        let sizing = config.bus_sizing();
        Ok(Setup {
            config,
            bus_params,
            sizing,
        })
    }
}

impl Setup {
    /// Opens the bus as node `name` with a heartbeat of `period`.
    pub fn open(&self, name: &str, period: Duration) -> anyhow::Result<(Bus, HeartbeatSender)> {
        let bus = Bus::open(&self.bus_params, name, self.sizing)
            .with_context(|| format!("opening the bus of instance {}", self.bus_params.instance))?;
        let hb = HeartbeatSender::new(&bus, period)?;
        Ok((bus, hb))
    }
}

/// Resolves on SIGTERM or SIGINT.
pub async fn shutdown_signal() {
    let term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate());
    match term {
        Ok(mut t) => {
            tokio::select! {
                _ = t.recv() => {}
                _ = tokio::signal::ctrl_c() => {}
            }
        }
        Err(e) => {
            tracing::error!("cannot watch SIGTERM: {e}; stopping on SIGINT only");
            let _ = tokio::signal::ctrl_c().await;
        }
    }
}

/// A current-thread tokio runtime (the bus's ports are not `Send`).
pub fn runtime() -> anyhow::Result<tokio::runtime::Runtime> {
    Ok(tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?)
}

/// Runs a daemon's `main` body and maps errors to exit codes (2 for a bad
/// configuration, 1 otherwise), logging them.
pub fn exit(name: &str, result: anyhow::Result<()>) -> std::process::ExitCode {
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("{name}: {e:#}");
            eprintln!("{name}: error: {e:#}");
            if e.downcast_ref::<ConfigInvalid>().is_some() {
                std::process::ExitCode::from(2)
            } else {
                std::process::ExitCode::FAILURE
            }
        }
    }
}
