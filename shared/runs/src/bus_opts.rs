//! Which bus a command-line tool talks on ([`BusOpts`]): the configuration's
//! `[bus]` section, overridden by `--instance`, `--prefix` and `--root`.

use crate::RunsError;
use efc_bus::{Bus, BusParams, Sizing};
use std::path::PathBuf;

/// Which bus: the config's `[bus]` section, overridden by the flags.
#[derive(clap::Args, Debug, Clone, Default)]
pub struct BusOpts {
    /// Bench configuration: its `[bus]` section and the bench's slice sizes.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Instance name (services are efc/<instance>/<topic>).
    #[arg(long)]
    pub instance: Option<String>,
    /// iceoryx2 file prefix.
    #[arg(long)]
    pub prefix: Option<String>,
    /// iceoryx2 root directory (absolute).
    #[arg(long)]
    pub root: Option<PathBuf>,
}

impl BusOpts {
    /// The bus parameters and slice sizes; a configuration that cannot be
    /// loaded, or names that are not valid, are the operator's input at
    /// fault ([`RunsError::Input`]).
    pub fn resolve(&self) -> Result<(BusParams, Sizing), RunsError> {
        let (params, sizing) = match &self.config {
            Some(path) => {
                let cfg =
                    efc_config::Config::load(path).map_err(|e| RunsError::Input(e.to_string()))?;
                let sizing = cfg.bus_sizing();
                (cfg.bus, sizing)
            }
            None => (BusParams::default(), Sizing::default()),
        };
        let params = params.overridden(
            self.instance.as_deref(),
            self.prefix.as_deref(),
            self.root.as_deref(),
        );
        params
            .validate()
            .map_err(|e| RunsError::Input(e.to_string()))?;
        Ok((params, sizing))
    }

    /// Opens the bus as node `name`.
    pub fn open(&self, name: &str) -> Result<Bus, RunsError> {
        let (params, sizing) = self.resolve()?;
        Ok(Bus::open(&params, name, sizing)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flags_override_the_defaults_and_bad_names_are_input_errors() {
        let opts = BusOpts {
            instance: Some("t1".into()),
            prefix: Some("p_".into()),
            ..BusOpts::default()
        };
        let (params, _) = opts.resolve().unwrap();
        assert_eq!(
            (params.instance.as_str(), params.prefix.as_str()),
            ("t1", "p_")
        );
        let bad = BusOpts {
            instance: Some("a/b".into()),
            ..BusOpts::default()
        };
        assert!(bad.resolve().unwrap_err().is_input());
        let missing = BusOpts {
            config: Some("/nonexistent/efc.toml".into()),
            ..BusOpts::default()
        };
        assert!(missing.resolve().unwrap_err().is_input());
    }
}
