//! A daemon's command line, its configuration and the bus node it opens.

use crate::cpus;
use anyhow::Context;
use efc_bus::{Bus, BusParams, HeartbeatSender, Sizing};
use efc_config::{BandKind, Config};
use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};
use std::time::Duration;

/// The command line of a daemon.
#[derive(clap::Parser, Debug, Clone)]
pub struct DaemonArgs {
    /// Bench configuration (TOML).
    #[arg(long)]
    pub config: PathBuf,
    /// Directory that the configuration's relative paths (`dm.flat_file`,
    /// `control.jacobian_file`, the aberration maps' `file`) are relative to (default: the
    /// configuration's own). The launcher hands its daemons a copy of the
    /// configuration and the original's directory here.
    #[arg(long)]
    pub config_dir: Option<PathBuf>,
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
    /// Light the plant is evaluated in (efc-plant and the photodiode;
    /// default: the configuration's `[bands] light`).
    #[arg(long, value_enum)]
    pub band: Option<BandKind>,
}

impl AsRef<DaemonArgs> for DaemonArgs {
    fn as_ref(&self) -> &DaemonArgs {
        self
    }
}

/// A configuration error: the daemon exits with code 2.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct ConfigInvalid(pub String);

/// The SHA-256 of a configuration file's bytes; all zero means "not stated"
/// (a heartbeat of a stand-in, or of a build before bus schema v3).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct ConfigDigest(pub [u8; 32]);

impl ConfigDigest {
    /// The digest of `bytes`.
    pub fn of(bytes: &[u8]) -> ConfigDigest {
        ConfigDigest(Sha256::digest(bytes).into())
    }

    /// The digest of the file at `path`.
    pub fn of_file(path: &Path) -> std::io::Result<ConfigDigest> {
        Ok(Self::of(&std::fs::read(path)?))
    }

    /// Whether a digest is stated (not all zero).
    pub fn is_stated(&self) -> bool {
        self.0 != [0; 32]
    }

    /// The 64 hexadecimal digits (as `sha256sum` prints them).
    pub fn hex(&self) -> String {
        self.0.iter().map(|b| format!("{b:02x}")).collect()
    }
}

impl std::fmt::Display for ConfigDigest {
    /// The first 16 hexadecimal digits, or `none` when not stated.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        if self.is_stated() {
            f.write_str(&self.hex()[..16])
        } else {
            f.write_str("none")
        }
    }
}

/// The loaded configuration with the bus overrides applied.
pub struct Setup {
    /// The configuration.
    pub config: Config,
    /// The bus of the instance.
    pub bus_params: BusParams,
    /// Slice sizes of the bench.
    pub sizing: Sizing,
    /// The digest of the configuration file's bytes, stated in every
    /// heartbeat.
    pub config_digest: ConfigDigest,
}

impl DaemonArgs {
    /// Where the configuration's relative paths start: `--config-dir`, or
    /// the configuration file's directory.
    pub fn config_dir(&self) -> PathBuf {
        self.config_dir.clone().unwrap_or_else(|| {
            self.config
                .parent()
                .unwrap_or(std::path::Path::new("."))
                .to_path_buf()
        })
    }

    /// Loads and validates the configuration (errors are [`ConfigInvalid`]);
    /// its bytes are read once, and their digest is the one the heartbeat
    /// states.
    pub fn setup(&self) -> anyhow::Result<Setup> {
        let origin = self.config.display().to_string();
        let bytes = std::fs::read(&self.config).map_err(|source| {
            ConfigInvalid(
                efc_config::ConfigError::Io {
                    path: origin.clone(),
                    source,
                }
                .to_string(),
            )
        })?;
        let config_digest = ConfigDigest::of(&bytes);
        let text = String::from_utf8(bytes).map_err(|_| {
            ConfigInvalid(format!(
                "{origin}: cannot read: stream did not contain valid UTF-8"
            ))
        })?;
        let config = Config::from_toml_in(&text, &origin, &self.config_dir())
            .map_err(|e| ConfigInvalid(e.to_string()))?;
        let bus_params = config.bus.clone().overridden(
            self.instance.as_deref(),
            self.prefix.as_deref(),
            self.root.as_deref(),
        );
        bus_params
            .validate()
            .map_err(|e| ConfigInvalid(format!("{}: {e}", self.config.display())))?;
        let sizing = config.bus_sizing();
        Ok(Setup {
            config,
            bus_params,
            sizing,
            config_digest,
        })
    }
}

/// A daemon's bus node and its heartbeat (which tells systemd `READY=1`,
/// `WATCHDOG=1` and `STOPPING=1`, see efc-bus's `notify`).
pub struct Node {
    /// The bus, opened as the daemon's node.
    pub bus: Bus,
    /// The daemon's heartbeat on the bus.
    pub heartbeat: HeartbeatSender,
}

impl Setup {
    /// Opens the bus as node `name` with a heartbeat of `period` that
    /// states the configuration's digest, after confining the process to its
    /// `[cpus]` entry, if it has one.
    pub fn open(&self, name: &str, period: Duration) -> anyhow::Result<(Bus, HeartbeatSender)> {
        cpus::place(name, &self.config.cpus);
        let bus = Bus::open(&self.bus_params, name, self.sizing)
            .with_context(|| format!("opening the bus of instance {}", self.bus_params.instance))?;
        let hb = HeartbeatSender::new(&bus, period)?.with_config_sha256(self.config_digest.0);
        Ok((bus, hb))
    }

    /// [`Setup::open`] as a [`Node`].
    pub fn node(&self, name: &str, period: Duration) -> anyhow::Result<Node> {
        let (bus, heartbeat) = self.open(name, period)?;
        Ok(Node { bus, heartbeat })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    /// A daemon reads the configuration's map files relative to
    /// `--config-dir` (the launcher's copy runs beside the original's
    /// files), else relative to the configuration's own directory.
    #[test]
    fn the_maps_are_read_relative_to_the_config_dir() {
        let root = std::env::temp_dir().join(format!("efc-runtime-maps-{}", std::process::id()));
        let (copy, orig) = (root.join("state"), root.join("orig"));
        for d in [&copy, &orig] {
            std::fs::create_dir_all(d).unwrap();
        }
        let img = efc_io::Image {
            width: 128,
            height: 128,
            data: vec![0.0; 128 * 128],
        };
        efc_io::fits::write(&orig.join("m.fits"), &img, efc_io::fits::Bitpix::F64, &[]).unwrap();
        let shipped = std::fs::read_to_string(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../config/hcst-t.toml"
        ))
        .unwrap();
        let config = copy.join("config.toml");
        std::fs::write(
            &config,
            format!(
                "{shipped}\n[optics.aberrations.phase_map]\nfile = \"m.fits\"\nunit = \"rad\"\n"
            ),
        )
        .unwrap();
        let args = |dir: Option<&Path>| {
            let mut v = vec!["efc-x".into(), "--config".into(), config.clone()];
            if let Some(d) = dir {
                v.extend(["--config-dir".into(), d.to_path_buf()]);
            }
            DaemonArgs::parse_from(v)
        };
        let s = args(Some(&orig)).setup().unwrap();
        let map = s
            .config
            .optics
            .aberrations
            .phase_map
            .unwrap()
            .loaded
            .unwrap();
        assert_eq!(map.path, orig.join("m.fits"));
        let e = args(None).setup().err().unwrap().to_string();
        let beside = copy.join("m.fits").display().to_string();
        assert!(
            e.contains("optics.aberrations.phase_map.file") && e.contains(&beside),
            "{e}"
        );
        let _ = std::fs::remove_dir_all(&root);
    }
}
