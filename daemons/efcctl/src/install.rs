//! `efcctl install`: the daemons as systemd services (the plan, the files
//! and their writing are [`efc_launch::install_plan`] and
//! [`efc_launch::install`]).

use efc_launch::install::UNIT_PREFIX;
use efc_launch::install_plan::plan;
use std::path::PathBuf;

/// Arguments of `efcctl install`.
#[derive(clap::Args, Debug)]
pub struct InstallArgs {
    /// Install under this directory instead of the running system's `/`
    /// (a staging directory or an image).
    #[arg(long, default_value = "/")]
    root: PathBuf,
    /// Where the binaries go (PREFIX/bin); the units' ExecStart= follow it.
    #[arg(long, default_value = UNIT_PREFIX)]
    prefix: PathBuf,
    /// The bench configuration to install (default: the shipped
    /// config/hcst-t.toml, built into efcctl).
    #[arg(long)]
    config: Option<PathBuf>,
}

/// Run `efcctl install`: everything is checked before anything is written.
pub fn run(a: &InstallArgs) -> anyhow::Result<()> {
    let (_, from) = efc_launch::select::efcctl_exe()?;
    let p = plan(&a.root, &a.prefix, a.config.as_deref(), &from)?;
    let (root, prefix) = (p.root.display(), a.prefix.display());
    println!("installing efc into {root} (binaries in {prefix}/bin)");
    p.install(|w| println!("  {}", p.describe(&w)))?;
    println!("{}", p.next_steps());
    Ok(())
}
