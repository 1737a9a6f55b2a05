//! `efcctl run`'s record of the configuration the daemons run: checked
//! against the digests their heartbeats state, then kept in the run
//! directory (`config.toml`, `config.sha256`).

use crate::InputError;
use crate::bus::BusOpts;
use crate::launch::state_dir;
use anyhow::Context;
use efc_bus::roster::Daemon;
use efc_daemon::instance::ConfigDigest;
use efc_launch::state::{orphans, read_state, running_launcher};
use std::fs;
use std::path::Path;
use std::time::Duration;

/// How long `efcctl run` listens for the daemons' heartbeats (and the
/// configuration digests they state) before it starts, at most.
pub const CONFIG_LISTEN: Duration = Duration::from_secs(3);

/// `efcctl run`'s record of the configuration: checks that every daemon
/// heard runs `config` (the digests of their heartbeats equal the file's,
/// and the launcher's copy fixed at `up` is the same file), then writes
/// the bytes checked to `out/config.toml` and their SHA-256 to
/// `out/config.sha256` (`sha256sum -c` format). A mismatch is an
/// [`InputError`] naming each daemon's digest and the launcher's copy.
pub fn record_config(opts: &BusOpts, config: &Path, out: &Path) -> anyhow::Result<()> {
    let (params, sizing) = opts.resolve()?;
    let bytes = fs::read(config)
        .map_err(|e| InputError(format!("--config {}: cannot read: {e}", config.display())))?;
    let digest = ConfigDigest::of(&bytes);
    let dir = state_dir(&params);
    let supervised = running_launcher(&dir).is_some() || !orphans(&dir).is_empty();
    let launcher = supervised
        .then(|| efc_daemon::instance::fixed_config(&dir))
        .flatten()
        .map(|(f, _)| f);
    // Expected: the daemons the launcher runs, or all of them.
    let records = read_state(&dir);
    let expected: Vec<&str> = Daemon::launched()
        .map(Daemon::name)
        .filter(|d| records.is_empty() || records.iter().any(|r| r.name == *d))
        .collect();
    let (_bus, mut mon) = efc_launch::alive::monitor(
        &params,
        sizing,
        "efcctl-config",
        &expected,
        Duration::from_secs(2),
    )?;
    let heard: Vec<(String, ConfigDigest)> =
        efc_launch::alive::heard_digests(&mut mon, &expected, CONFIG_LISTEN)?
            .into_iter()
            .map(|(n, d)| (n, ConfigDigest(d)))
            .collect();
    efc_daemon::instance::check_config(config, digest, launcher.as_ref(), &heard)
        .map_err(|e| InputError(e.0))?;
    let path = out.join("config.toml");
    fs::write(&path, &bytes).with_context(|| format!("writing {}", path.display()))?;
    let sum = out.join("config.sha256");
    fs::write(&sum, format!("{}  config.toml\n", digest.hex()))
        .with_context(|| format!("writing {}", sum.display()))?;
    println!(
        "configuration {} (sha256 {digest}): the one {} daemons heard run with",
        config.display(),
        heard.len()
    );
    Ok(())
}
