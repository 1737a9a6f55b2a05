//! `efcctl install`: the daemons as systemd services.
//!
//! Copies the built binaries (from the directory of the running efcctl), the
//! units of `systemd/` (built into efcctl, so no source tree is needed), the
//! sysusers and tmpfiles snippets and the bench configuration into a root
//! directory (default `/`):
//!
//! ```text
//! PREFIX/bin/efcctl, efc-plant, efc-dm, …          the binaries (PREFIX default /usr/local)
//! /etc/systemd/system/efc-<daemon>.service          one unit per daemon, efc.target
//! /etc/systemd/system/efc-.service.d/10-efc.conf    user and sandbox of every efc unit
//! /etc/sysusers.d/efc.conf, /etc/tmpfiles.d/efc.conf
//! /etc/efc/efc.toml                                 config/hcst-t.toml with [bus] root set
//! ```
//!
//! The installed configuration is the shipped one with `[bus] root` set to
//! [`BUS_ROOT`]: the units run with a private /tmp, so iceoryx2's default
//! root (/tmp/iceoryx2) would differ per daemon. An existing, different
//! `/etc/efc/efc.toml` is kept (the new one is written next to it as
//! `efc.toml.new`); binaries and units are replaced.

use crate::InputError;
use crate::systemd::{INSTALLED_CONFIG, UNITS};
use anyhow::Context;
use std::fs;
use std::io::Write;
use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};

/// The bus root of the installed configuration (created by the tmpfiles
/// snippet, writable by the units).
pub const BUS_ROOT: &str = "/run/efc/iceoryx2";

/// The binaries' prefix the units are written for.
const UNIT_PREFIX: &str = "/usr/local";

/// The shipped bench configuration installed as [`INSTALLED_CONFIG`].
const SHIPPED_CONFIG: &str = include_str!("../../../config/hcst-t.toml");

/// The files of `systemd/`: (path under the root, contents, is a unit with
/// `ExecStart=` to adapt to the prefix).
const FILES: [(&str, &str, bool); 12] = [
    (
        "etc/systemd/system/efc.target",
        include_str!("../../../systemd/efc.target"),
        false,
    ),
    (
        "etc/systemd/system/efc-plant.service",
        include_str!("../../../systemd/efc-plant.service"),
        true,
    ),
    (
        "etc/systemd/system/efc-dm.service",
        include_str!("../../../systemd/efc-dm.service"),
        true,
    ),
    (
        "etc/systemd/system/efc-photodiode.service",
        include_str!("../../../systemd/efc-photodiode.service"),
        true,
    ),
    (
        "etc/systemd/system/efc-camera.service",
        include_str!("../../../systemd/efc-camera.service"),
        true,
    ),
    (
        "etc/systemd/system/efc-estimator.service",
        include_str!("../../../systemd/efc-estimator.service"),
        true,
    ),
    (
        "etc/systemd/system/efc-controller.service",
        include_str!("../../../systemd/efc-controller.service"),
        true,
    ),
    (
        "etc/systemd/system/efc-recorder.service",
        include_str!("../../../systemd/efc-recorder.service"),
        true,
    ),
    (
        "etc/systemd/system/efc-supervisor.service",
        include_str!("../../../systemd/efc-supervisor.service"),
        true,
    ),
    (
        "etc/systemd/system/efc-.service.d/10-efc.conf",
        include_str!("../../../systemd/efc-.service.d/10-efc.conf"),
        false,
    ),
    (
        "etc/sysusers.d/efc.conf",
        include_str!("../../../systemd/sysusers.d/efc.conf"),
        false,
    ),
    (
        "etc/tmpfiles.d/efc.conf",
        include_str!("../../../systemd/tmpfiles.d/efc.conf"),
        false,
    ),
];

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

/// The binaries installed, efcctl first.
pub fn binaries() -> Vec<&'static str> {
    std::iter::once("efcctl").chain(UNITS).collect()
}

/// `path` (absolute) under `root`.
fn under(root: &Path, path: &Path) -> PathBuf {
    root.join(path.strip_prefix("/").unwrap_or(path))
}

/// A unit's text with its `ExecStart=` binaries under `prefix`.
pub fn adapt_unit(text: &str, prefix: &Path) -> String {
    let from = format!("ExecStart={UNIT_PREFIX}/bin/");
    let to = format!("ExecStart={}/bin/", prefix.display());
    text.replace(&from, &to)
}

/// The configuration `text` with `[bus] root = "<root>"`: an existing
/// `root` key of the section is replaced, otherwise one is added after the
/// section's header (or a `[bus]` section at the end). Checked by parsing
/// the result; `origin` names the text in errors.
pub fn with_bus_root(text: &str, root: &str, origin: &str) -> anyhow::Result<String> {
    let line = format!(
        "root = \"{root}\"  # efcctl install: the bus root all systemd units share (their /tmp is private)"
    );
    let is_root_key = |t: &str| {
        t.split_once('=')
            .is_some_and(|(k, _)| k.trim().trim_matches('"') == "root")
    };
    let mut out: Vec<String> = text.lines().map(str::to_string).collect();
    let header = out.iter().position(|l| l.trim() == "[bus]");
    match header {
        Some(h) => {
            let end = out[h + 1..]
                .iter()
                .position(|l| l.trim_start().starts_with('['))
                .map_or(out.len(), |i| h + 1 + i);
            match (h + 1..end).find(|&i| is_root_key(out[i].trim())) {
                Some(i) => out[i] = line,
                None => out.insert(h + 1, line),
            }
        }
        None => {
            out.push(String::new());
            out.push("[bus]".into());
            out.push(line);
        }
    }
    let mut s = out.join("\n");
    s.push('\n');
    let cfg = efc_config::Config::from_toml(&s, origin).map_err(|e| InputError(e.to_string()))?;
    anyhow::ensure!(
        cfg.bus.root.as_deref() == Some(Path::new(root)),
        "{origin}: could not set [bus] root (it reads {:?})",
        cfg.bus.root
    );
    Ok(s)
}

/// Writes `contents` to `path` through a temporary file renamed into place
/// (a running binary is replaced, not overwritten), with `mode`.
fn put(path: &Path, contents: &[u8], mode: u32) -> anyhow::Result<()> {
    let dir = path
        .parent()
        .with_context(|| format!("{} has no directory", path.display()))?;
    fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let name = path
        .file_name()
        .with_context(|| format!("{} has no file name", path.display()))?;
    let tmp = dir.join(format!(
        ".{}.efcctl-install-{}",
        name.to_string_lossy(),
        std::process::id()
    ));
    let result = (|| -> std::io::Result<()> {
        let mut f = fs::File::create(&tmp)?;
        f.write_all(contents)?;
        f.set_permissions(fs::Permissions::from_mode(mode))?;
        f.sync_all()?;
        fs::rename(&tmp, path)
    })();
    if result.is_err() {
        let _ = fs::remove_file(&tmp);
    }
    result.with_context(|| format!("writing {}", path.display()))
}

/// Run `efcctl install`.
pub fn run(a: &InstallArgs) -> anyhow::Result<()> {
    if !a.root.is_absolute() {
        let cwd = std::env::current_dir()?;
        return run(&InstallArgs {
            root: cwd.join(&a.root),
            prefix: a.prefix.clone(),
            config: a.config.clone(),
        });
    }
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
    let names = binaries();
    let missing: Vec<&str> = names
        .iter()
        .copied()
        .filter(|n| !from.join(n).is_file())
        .collect();
    if !missing.is_empty() {
        return Err(InputError(format!(
            "refusing to install: not built next to efcctl (in {}): {}; \
             `cargo build --release` builds every daemon",
            from.display(),
            missing.join(", ")
        ))
        .into());
    }
    let (config_text, config_origin) = match &a.config {
        Some(p) => (
            fs::read_to_string(p)
                .map_err(|e| InputError(format!("configuration {}: {e}", p.display())))?,
            p.display().to_string(),
        ),
        None => (SHIPPED_CONFIG.to_string(), "config/hcst-t.toml".to_string()),
    };
    let config = with_bus_root(&config_text, BUS_ROOT, &config_origin)?;

    let root = &a.root;
    println!(
        "installing efc into {} (binaries in {}/bin)",
        root.display(),
        a.prefix.display()
    );
    let bin = under(root, &a.prefix.join("bin"));
    for n in &names {
        let src = from.join(n);
        let bytes = fs::read(&src).with_context(|| format!("reading {}", src.display()))?;
        let dst = bin.join(n);
        put(&dst, &bytes, 0o755)?;
        println!("  {}", dst.display());
    }
    for (path, text, is_unit) in FILES {
        let dst = root.join(path);
        let text = if is_unit {
            adapt_unit(text, &a.prefix)
        } else {
            text.to_string()
        };
        put(&dst, text.as_bytes(), 0o644)?;
        println!("  {}", dst.display());
    }
    let cfg_path = under(root, Path::new(INSTALLED_CONFIG));
    let kept = match fs::read_to_string(&cfg_path) {
        Ok(old) if old != config => true,
        Ok(_) | Err(_) => false,
    };
    if kept {
        let new = cfg_path.with_extension("toml.new");
        put(&new, config.as_bytes(), 0o644)?;
        println!(
            "  {} (kept: it differs from {config_origin}; the new one is {})",
            cfg_path.display(),
            new.display()
        );
    } else {
        put(&cfg_path, config.as_bytes(), 0o644)?;
        println!(
            "  {} ({config_origin} with [bus] root = \"{BUS_ROOT}\")",
            cfg_path.display()
        );
    }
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_unit_is_installed_and_names_its_binary() {
        for u in UNITS {
            let path = format!("etc/systemd/system/{u}.service");
            let (_, text, is_unit) = FILES
                .iter()
                .find(|(p, _, _)| *p == path)
                .unwrap_or_else(|| panic!("{path} is not installed"));
            assert!(is_unit);
            assert!(
                text.contains(&format!(
                    "\nExecStart={UNIT_PREFIX}/bin/{u} --config {INSTALLED_CONFIG}"
                )),
                "{path}: ExecStart"
            );
            assert!(text.contains("\nType=notify\n"), "{path}: Type=notify");
            assert!(text.contains("\nPartOf=efc.target\n"), "{path}: PartOf");
            assert!(
                FILES[0].1.contains(&format!("{u}.service")),
                "efc.target does not want {u}"
            );
        }
        assert_eq!(binaries().len(), UNITS.len() + 1);
    }

    #[test]
    fn units_follow_the_prefix() {
        let t = "[Service]\nExecStart=/usr/local/bin/efc-dm --config /etc/efc/efc.toml\n";
        assert_eq!(
            adapt_unit(t, Path::new("/opt/efc")),
            "[Service]\nExecStart=/opt/efc/bin/efc-dm --config /etc/efc/efc.toml\n"
        );
        assert_eq!(adapt_unit(t, Path::new("/usr/local")), t);
    }

    #[test]
    fn the_installed_configuration_has_the_bus_root() {
        let s = with_bus_root(SHIPPED_CONFIG, BUS_ROOT, "hcst-t").unwrap();
        let cfg = efc_config::Config::from_toml(&s, "x").unwrap();
        assert_eq!(cfg.bus.root, Some(PathBuf::from(BUS_ROOT)));
        let shipped = efc_config::Config::from_toml(SHIPPED_CONFIG, "x").unwrap();
        assert_eq!(cfg.bus.instance, shipped.bus.instance);
        assert_eq!(cfg.bus.prefix, shipped.bus.prefix);
        // Idempotent, and an existing root is replaced, not doubled.
        assert_eq!(with_bus_root(&s, BUS_ROOT, "again").unwrap(), s);
        let other = with_bus_root(&s, "/srv/bus", "other").unwrap();
        assert_eq!(other.matches("\nroot = ").count(), 1);
        assert!(other.contains("root = \"/srv/bus\""));
    }
}
