//! `efcctl install`: the daemons as systemd services (the files and their
//! writing are [`efc_launch::install`]).

use crate::InputError;
use anyhow::Context;
use efc_launch::install::{self, BUS_ROOT, SHIPPED_CONFIG, UNIT_PREFIX, Written};
use std::fs;
use std::path::{Path, PathBuf};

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

/// Run `efcctl install`.
pub fn run(a: &InstallArgs) -> anyhow::Result<()> {
    let root = if a.root.is_absolute() {
        a.root.clone()
    } else {
        std::env::current_dir()?.join(&a.root)
    };
    if !a.prefix.is_absolute() {
        return Err(InputError(format!(
            "--prefix {} must be an absolute path (the units name the binaries by it)",
            a.prefix.display()
        ))
        .into());
    }
    if a.prefix.to_string_lossy().contains(char::is_whitespace) {
        return Err(InputError(format!(
            "--prefix {:?} must not contain white space (ExecStart= would split it)",
            a.prefix
        ))
        .into());
    }
    // Everything is checked before anything is written.
    let exe = std::env::current_exe().context("locating the efcctl executable")?;
    let from = exe
        .parent()
        .context("the efcctl executable has no directory")?;
    let missing = install::missing_binaries(from);
    if !missing.is_empty() {
        return Err(InputError(format!(
            "refusing to install: not built next to efcctl (in {}): {}; \
             `cargo build --release` builds every daemon",
            from.display(),
            missing.join(", ")
        ))
        .into());
    }
    let (config_text, origin) = match &a.config {
        Some(p) => (
            fs::read_to_string(p)
                .map_err(|e| InputError(format!("configuration {}: {e}", p.display())))?,
            p.display().to_string(),
        ),
        None => (SHIPPED_CONFIG.to_string(), "config/hcst-t.toml".to_string()),
    };
    let config = install::with_bus_root(&config_text, BUS_ROOT, &origin)?;
    println!(
        "installing efc into {} (binaries in {}/bin)",
        root.display(),
        a.prefix.display()
    );
    install::install(&root, &a.prefix, from, &config, |w| match w {
        Written::File(p) => println!("  {}", p.display()),
        Written::Config(p) => println!(
            "  {} ({origin} with [bus] root = \"{BUS_ROOT}\")",
            p.display()
        ),
        Written::ConfigKept { path, new } => println!(
            "  {} (kept: it differs from {origin}; the new one is {})",
            path.display(),
            new.display()
        ),
    })?;
    let on = if root == Path::new("/") {
        String::new()
    } else {
        format!(" (on the system that runs from {})", root.display())
    };
    println!(
        "next, as root{on}:\n  \
         systemd-sysusers /etc/sysusers.d/efc.conf          # the user efc\n  \
         systemd-tmpfiles --create /etc/tmpfiles.d/efc.conf # /run/efc/iceoryx2, /var/lib/efc/records\n  \
         systemctl daemon-reload\n  \
         systemctl start efc.target                         # or: efcctl up --systemd\n  \
         systemctl enable efc.target                        # and at every boot"
    );
    Ok(())
}
