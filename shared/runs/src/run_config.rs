//! A run's record of the configuration the daemons run ([`record_config`]):
//! checked against the digests their heartbeats state (and the launcher's
//! copy fixed at `efcctl up`, [`efc_launch::instance`]), then kept in the
//! run directory (`config.toml`, `config.sha256`).

use crate::RunsError;
use efc_bus::roster::Daemon;
use efc_bus::{BusParams, Sizing};
use efc_launch::instance::{ConfigDigest, FixedConfig, check_config, fixed_config, state_dir};
use efc_launch::state::{Record, orphans, read_state, running_launcher};
use std::fs;
use std::path::Path;
use std::time::Duration;

/// How long the check listens for the daemons' heartbeats (and the
/// configuration digests they state) before the run starts, at most.
pub const CONFIG_LISTEN: Duration = Duration::from_secs(3);

/// The configuration a run recorded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Recorded {
    /// The SHA-256 of its bytes.
    pub digest: ConfigDigest,
    /// How many daemons were heard running it.
    pub heard: usize,
}

/// Checks that every daemon heard on the bus of `params` runs `config`
/// (the digests of their heartbeats equal the file's, and the launcher's
/// copy fixed at `up` is the same file), then writes the bytes checked to
/// `out/config.toml` and their SHA-256 to `out/config.sha256` (`sha256sum
/// -c` format). A mismatch, or a file that cannot be read, is a
/// [`RunsError::Input`]; a mismatch names each daemon's digest and the
/// launcher's copy.
pub fn record_config(
    params: &BusParams,
    sizing: Sizing,
    config: &Path,
    out: &Path,
) -> Result<Recorded, RunsError> {
    let bytes = fs::read(config).map_err(|e| {
        RunsError::Input(format!("--config {}: cannot read: {e}", config.display()))
    })?;
    let digest = ConfigDigest::of(&bytes);
    let dir = state_dir(params);
    let launcher = launcher_copy(&dir);
    let records = read_state(&dir);
    let expected = expected(&records);
    let (_bus, mut mon) = efc_launch::alive::monitor(
        params,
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
    check_config(config, digest, launcher.as_ref(), &heard).map_err(|e| RunsError::Input(e.0))?;
    keep(out, &bytes, digest)?;
    Ok(Recorded {
        digest,
        heard: heard.len(),
    })
}

/// The launcher's copy of the configuration in state directory `dir`, if
/// a launcher (or a daemon it left) runs the instance.
fn launcher_copy(dir: &Path) -> Option<FixedConfig> {
    let supervised = running_launcher(dir).is_some() || !orphans(dir).is_empty();
    supervised
        .then(|| fixed_config(dir))
        .flatten()
        .map(|(f, _)| f)
}

/// The daemons expected to state a digest: those the launcher runs (its
/// `records`), or all it would run without any.
pub fn expected(records: &[Record]) -> Vec<&'static str> {
    Daemon::launched()
        .map(Daemon::name)
        .filter(|d| records.is_empty() || records.iter().any(|r| r.name == *d))
        .collect()
}

/// Writes `bytes` to `out/config.toml` and `digest` to `out/config.sha256`
/// (what every run directory holds, the bus run's and `efcctl simulate`'s).
pub fn keep(out: &Path, bytes: &[u8], digest: ConfigDigest) -> Result<(), RunsError> {
    let path = out.join("config.toml");
    fs::write(&path, bytes).map_err(RunsError::io(format!("writing {}", path.display())))?;
    let sum = out.join("config.sha256");
    fs::write(&sum, format!("{}  config.toml\n", digest.hex()))
        .map_err(RunsError::io(format!("writing {}", sum.display())))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_expected_daemons_are_the_launchers_or_all() {
        let all: Vec<&str> = Daemon::launched().map(Daemon::name).collect();
        assert_eq!(expected(&[]), all);
        let dm = Record {
            name: "efc-dm".into(),
            pid: Some(1),
            restarts: 0,
            state: "running".into(),
        };
        let other = Record {
            name: "efc-nope".into(),
            ..dm.clone()
        };
        assert_eq!(expected(&[dm, other]), ["efc-dm"]);
    }

    #[test]
    fn the_configuration_is_kept_with_its_sha256() {
        let dir = std::env::temp_dir().join(format!("efc-keep-{}", std::process::id()));
        fs::create_dir_all(&dir).unwrap();
        keep(&dir, b"abc", ConfigDigest::of(b"abc")).unwrap();
        assert_eq!(fs::read(dir.join("config.toml")).unwrap(), b"abc");
        assert_eq!(
            fs::read_to_string(dir.join("config.sha256")).unwrap(),
            "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad  config.toml\n"
        );
        let e = keep(&dir.join("missing"), b"", ConfigDigest::default()).unwrap_err();
        assert!(e.to_string().starts_with("writing "), "{e}");
        fs::remove_dir_all(&dir).unwrap();
    }
}
