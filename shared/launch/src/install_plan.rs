//! `efcctl install`'s plan: everything checked before anything is written
//! (the root, the prefix the units name the binaries by, the binaries built
//! next to efcctl, the configuration with its bus root), then the install
//! ([`crate::install`]) and what to run after it.

use crate::LaunchError;
use crate::install::{self, BUS_ROOT, SHIPPED_CONFIG, Written};
use std::fs;
use std::path::{Path, PathBuf};

/// An install, checked.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Plan {
    /// The root installed into, absolute (`/`, or a staging directory).
    pub root: PathBuf,
    /// Where the binaries go (`prefix`/bin), absolute.
    pub prefix: PathBuf,
    /// The directory the binaries are copied from (efcctl's).
    pub from: PathBuf,
    /// The configuration installed, with its bus root.
    pub config: String,
    /// What the configuration is a copy of (a file, or the shipped one).
    pub origin: String,
}

/// Checks an install into `root` (relative: to the current directory) of
/// the binaries in `from` under `prefix`, with configuration `config` (the
/// shipped one when `None`). An error of the operator's input is
/// [`LaunchError::Input`].
pub fn plan(
    root: &Path,
    prefix: &Path,
    config: Option<&Path>,
    from: &Path,
) -> Result<Plan, LaunchError> {
    let root = if root.is_absolute() {
        root.to_path_buf()
    } else {
        std::env::current_dir()
            .map_err(LaunchError::io("reading the current directory"))?
            .join(root)
    };
    if !prefix.is_absolute() {
        return Err(LaunchError::Input(format!(
            "--prefix {} must be an absolute path (the units name the binaries by it)",
            prefix.display()
        )));
    }
    if prefix.to_string_lossy().contains(char::is_whitespace) {
        return Err(LaunchError::Input(format!(
            "--prefix {prefix:?} must not contain white space (ExecStart= would split it)"
        )));
    }
    let missing = install::missing_binaries(from);
    if !missing.is_empty() {
        return Err(LaunchError::Input(format!(
            "refusing to install: not built next to efcctl (in {}): {}; \
             `cargo build --release` builds every daemon",
            from.display(),
            missing.join(", ")
        )));
    }
    let (text, origin) = match config {
        Some(p) => (
            fs::read_to_string(p)
                .map_err(|e| LaunchError::Input(format!("configuration {}: {e}", p.display())))?,
            p.display().to_string(),
        ),
        None => (SHIPPED_CONFIG.to_string(), "config/hcst-t.toml".to_string()),
    };
    let config = install::with_bus_root(&text, BUS_ROOT, &origin)?;
    Ok(Plan {
        root,
        prefix: prefix.to_path_buf(),
        from: from.to_path_buf(),
        config,
        origin,
    })
}

impl Plan {
    /// Installs ([`install::install`]), telling `written` of each file.
    pub fn install(&self, written: impl FnMut(Written)) -> Result<(), LaunchError> {
        install::install(&self.root, &self.prefix, &self.from, &self.config, written)
    }

    /// What `efcctl install` says of a file written.
    pub fn describe(&self, w: &Written) -> String {
        let origin = &self.origin;
        match w {
            Written::File(p) => p.display().to_string(),
            Written::Config(p) => format!(
                "{} ({origin} with [bus] root = \"{BUS_ROOT}\")",
                p.display()
            ),
            Written::ConfigKept { path, new } => format!(
                "{} (kept: it differs from {origin}; the new one is {})",
                path.display(),
                new.display()
            ),
        }
    }

    /// The commands to run as root after the install.
    pub fn next_steps(&self) -> String {
        let on = if self.root == Path::new("/") {
            String::new()
        } else {
            format!(" (on the system that runs from {})", self.root.display())
        };
        format!(
            "next, as root{on}:\n  \
             systemd-sysusers /etc/sysusers.d/efc.conf          # the user efc\n  \
             systemd-tmpfiles --create /etc/tmpfiles.d/efc.conf # /run/efc/iceoryx2, /var/lib/efc/records\n  \
             systemctl daemon-reload\n  \
             systemctl start efc.target                         # or: efcctl up --systemd\n  \
             systemctl enable efc.target                        # and at every boot"
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_plan_refuses_a_bad_prefix_missing_binaries_or_configuration() {
        let from = crate::test_dir("plan");
        let root = Path::new("/");
        let plan_with =
            |prefix: &str, config: Option<&Path>| plan(root, Path::new(prefix), config, &from);
        let e = plan_with("usr", None).unwrap_err();
        assert!(e.is_input() && e.to_string().contains("absolute"), "{e}");
        assert!(
            plan_with("/my dir", None)
                .unwrap_err()
                .to_string()
                .contains("white space")
        );
        let e = plan_with("/usr", None).unwrap_err();
        assert!(
            e.is_input() && e.to_string().contains("efcctl, efc-plant"),
            "{e}"
        );
        for b in install::binaries() {
            fs::write(from.join(b), b).unwrap();
        }
        let missing = Path::new("/nonexistent.toml");
        assert!(plan_with("/usr", Some(missing)).unwrap_err().is_input());
        let p = plan_with("/opt/efc", None).unwrap();
        assert_eq!(p.origin, "config/hcst-t.toml");
        assert!(p.config.contains(BUS_ROOT));
        assert!(p.next_steps().starts_with("next, as root:\n"));
        let kept = Written::ConfigKept {
            path: "/etc/efc/efc.toml".into(),
            new: "/etc/efc/efc.toml.new".into(),
        };
        assert_eq!(
            p.describe(&kept),
            "/etc/efc/efc.toml (kept: it differs from config/hcst-t.toml; the new one is \
             /etc/efc/efc.toml.new)"
        );
        assert!(
            p.describe(&Written::Config("/c".into()))
                .ends_with("root = \"/run/efc/iceoryx2\")")
        );
        let staged = plan(Path::new("img"), Path::new("/usr"), None, &from).unwrap();
        assert!(staged.root.is_absolute() && staged.root.ends_with("img"));
        assert!(
            staged
                .next_steps()
                .contains("(on the system that runs from /")
        );
        fs::remove_dir_all(&from).unwrap();
    }
}
