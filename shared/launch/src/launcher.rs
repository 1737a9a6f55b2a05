//! The hidden `efcctl launcher` (started by [`crate::up`]): it takes the
//! instance's pid file, fixes the configuration (the copy every start and
//! restart uses, [`crate::instance::fix_config`]), starts, supervises and
//! stops the daemons ([`crate::supervise`]), and at the end removes the
//! instance's iceoryx2 files and its state.

use crate::LaunchError;
use crate::instance::{FixError, fix_config, state_dir};
use crate::select;
use crate::state::{self, PidFile, orphan_error, orphans};
use crate::supervise::Launcher;
use efc_bus::BusParams;
use std::ffi::OsString;
use std::fs;
use std::path::{Path, PathBuf};

/// Runs the launcher of instance `params`: daemons `only` (all when empty)
/// from directory `bin`, with configuration `config`, until SIGTERM or
/// SIGINT stops them.
pub fn run(
    params: &BusParams,
    config: &Path,
    only: &[String],
    bin: &Path,
) -> Result<(), LaunchError> {
    let names = select::selection(only)?;
    let exes = select::binaries(bin, &names)?;
    let dir = state_dir(params);
    fs::create_dir_all(&dir).map_err(LaunchError::io(format!("creating {}", dir.display())))?;
    let pid_file = PidFile::acquire(&dir)?;
    let left = orphans(&dir);
    if !left.is_empty() {
        return Err(orphan_error(&params.instance, &left));
    }
    // The configuration is fixed now: every start and restart uses this copy
    // (relative paths in it stay relative to the original's directory).
    let fixed = fix_config(&dir, config).map_err(|e| match e {
        FixError::Read { .. } => LaunchError::Input(e.to_string()),
        other => other.into(),
    })?;
    tracing::info!(
        "configuration fixed: {} is the copy of {} (sha256 {})",
        fixed.path.display(),
        config.display(),
        fixed.digest.hex()
    );
    let args = daemon_args(params, &fixed.path, config);
    let mut l = Launcher::new(dir.clone(), args, &names, exes);
    tracing::info!(
        instance = %params.instance,
        prefix = %params.prefix,
        "launcher (pid {}) starting {}",
        std::process::id(),
        names.join(", ")
    );
    l.run()?;
    drop(l);
    let n = params.remove_files();
    tracing::info!("removed {n} iceoryx2 files of prefix {:?}", params.prefix);
    let _ = fs::remove_file(dir.join(state::STATE_FILE));
    drop(pid_file);
    tracing::info!("launcher stopped");
    Ok(())
}

/// The arguments every daemon of instance `params` runs with: the fixed
/// copy `fixed` of configuration `config`, whose directory the relative
/// paths in it stay relative to, and the bus.
pub fn daemon_args(params: &BusParams, fixed: &Path, config: &Path) -> Vec<OsString> {
    let config_dir = config
        .parent()
        .map_or_else(|| PathBuf::from("."), Path::to_path_buf);
    let mut args: Vec<OsString> = vec![
        "--config".into(),
        fixed.into(),
        "--config-dir".into(),
        config_dir.into(),
        "--instance".into(),
        params.instance.clone().into(),
        "--prefix".into(),
        params.prefix.clone().into(),
    ];
    if let Some(r) = &params.root {
        args.extend(["--root".into(), r.clone().into()]);
    }
    args
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_daemons_run_the_copy_relative_to_the_original() {
        let mut p = BusParams {
            instance: "i1".into(),
            prefix: "p_".into(),
            root: None,
        };
        let args = |p: &BusParams| -> String {
            let v = daemon_args(p, Path::new("/tmp/s/config.toml"), Path::new("/etc/b.toml"));
            let v: Vec<String> = v.iter().map(|a| a.to_string_lossy().into_owned()).collect();
            v.join(" ")
        };
        let plain = "--config /tmp/s/config.toml --config-dir /etc --instance i1 --prefix p_";
        assert_eq!(args(&p), plain);
        p.root = Some("/r".into());
        assert_eq!(args(&p), format!("{plain} --root /r"));
    }

    #[test]
    fn an_unreadable_configuration_is_the_input() {
        let p = BusParams {
            instance: format!("launcher-test-{}", std::process::id()),
            prefix: "lt_".into(),
            root: None,
        };
        let bin = crate::test_dir("launcher-bin");
        fs::write(bin.join("efc-plant"), "").unwrap();
        let only = ["efc-plant".to_string()];
        let e = run(&p, Path::new("/nonexistent.toml"), &only, &bin).unwrap_err();
        assert!(e.is_input(), "{e}");
        assert!(
            e.to_string().starts_with("/nonexistent.toml: cannot read"),
            "{e}"
        );
        let e = run(&p, Path::new("/x.toml"), &["efc-nope".to_string()], &bin).unwrap_err();
        assert!(e.is_input());
        let _ = fs::remove_dir_all(state_dir(&p));
        let _ = fs::remove_dir_all(&bin);
    }
}
