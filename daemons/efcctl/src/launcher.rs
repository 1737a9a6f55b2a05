//! The hidden `efcctl launcher` (started by `efcctl up`): fixes the
//! configuration, then starts, supervises and stops the daemons
//! ([`efc_launch::supervise`]); at the end it removes the instance's
//! iceoryx2 files and its state.

use crate::InputError;
use crate::bus::BusOpts;
use crate::launch::{exe_dir, state_dir};
use anyhow::Context;
use efc_launch::select;
use efc_launch::state::{self, orphan_error, orphans};
use std::ffi::OsString;
use std::fs;
use std::path::{Path, PathBuf};

/// Arguments of the hidden `efcctl launcher` (started by `efcctl up`).
#[derive(clap::Args, Debug)]
pub struct LauncherArgs {
    #[command(flatten)]
    opts: BusOpts,
    /// Only these daemons (comma-separated), started in the usual order.
    #[arg(long, value_delimiter = ',')]
    only: Vec<String>,
}

/// Run the hidden `efcctl launcher`: start, supervise and stop the daemons.
pub fn launcher(a: &LauncherArgs) -> anyhow::Result<()> {
    let config = a
        .opts
        .config
        .clone()
        .ok_or_else(|| InputError("the launcher needs --config FILE".into()))?;
    let (params, _) = a.opts.resolve()?;
    let names = select::selection(&a.only)?;
    let exes = select::binaries(&exe_dir()?, &names)?;
    let dir = state_dir(&params);
    fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let pid_file = state::PidFile::acquire(&dir)?;
    let left = orphans(&dir);
    if !left.is_empty() {
        return Err(orphan_error(&params.instance, &left).into());
    }
    // The configuration is fixed now: every start and restart uses this copy
    // (relative paths in it stay relative to the original's directory).
    let fixed = efc_daemon::instance::fix_config(&dir, &config).map_err(|e| match e {
        efc_daemon::instance::FixError::Read { .. } => {
            anyhow::Error::new(InputError(e.to_string()))
        }
        other => anyhow::Error::new(other),
    })?;
    tracing::info!(
        "configuration fixed: {} is the copy of {} (sha256 {})",
        fixed.path.display(),
        config.display(),
        fixed.digest.hex()
    );
    let config_dir = config
        .parent()
        .map_or_else(|| PathBuf::from("."), Path::to_path_buf);
    let mut args: Vec<OsString> = vec![
        "--config".into(),
        fixed.path.clone().into(),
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
    let mut l = efc_launch::supervise::Launcher::new(dir.clone(), args, &names, exes);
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
