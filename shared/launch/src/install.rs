//! The daemons as systemd services, installed into a root directory
//! (default `/`): the built binaries, one unit per daemon of the roster and
//! `efc.target` (the files of `systemd/`, built in, so no source tree is
//! needed), the sysusers and tmpfiles snippets and the bench configuration:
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

use crate::LaunchError;
use crate::systemd::INSTALLED_CONFIG;
use efc_bus::roster::Daemon;
use std::fs;
use std::io::Write;
use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};

/// The bus root of the installed configuration (created by the tmpfiles
/// snippet, writable by the units).
pub const BUS_ROOT: &str = "/run/efc/iceoryx2";

/// The binaries' prefix the units are written for.
pub const UNIT_PREFIX: &str = "/usr/local";

/// The shipped bench configuration installed as [`INSTALLED_CONFIG`].
pub const SHIPPED_CONFIG: &str = include_str!("../../../config/hcst-t.toml");

/// `efc.target`, which wants every unit.
const TARGET_UNIT: &str = include_str!("../../../systemd/efc.target");

/// The unit of daemon `d`, as shipped in `systemd/` (its `ExecStart=` names
/// the binary under [`UNIT_PREFIX`]).
pub fn unit_text(d: Daemon) -> &'static str {
    match d {
        Daemon::Plant => include_str!("../../../systemd/efc-plant.service"),
        Daemon::Dm => include_str!("../../../systemd/efc-dm.service"),
        Daemon::Photodiode => include_str!("../../../systemd/efc-photodiode.service"),
        Daemon::Camera => include_str!("../../../systemd/efc-camera.service"),
        Daemon::Estimator => include_str!("../../../systemd/efc-estimator.service"),
        Daemon::Controller => include_str!("../../../systemd/efc-controller.service"),
        Daemon::Recorder => include_str!("../../../systemd/efc-recorder.service"),
        Daemon::Supervisor => include_str!("../../../systemd/efc-supervisor.service"),
    }
}

/// One file installed under the root.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct File {
    /// Its path under the root (`etc/systemd/system/efc-dm.service`).
    pub path: String,
    /// Its contents as shipped.
    pub text: &'static str,
    /// A unit whose `ExecStart=` follows the prefix ([`adapt_unit`]).
    pub is_unit: bool,
}

/// Every file of `systemd/` installed: `efc.target`, the daemons' units
/// in start order, the drop-in of every efc unit, the sysusers and tmpfiles
/// snippets.
pub fn files() -> Vec<File> {
    let file = |path: &str, text, is_unit| File {
        path: path.to_string(),
        text,
        is_unit,
    };
    let mut v = vec![file("etc/systemd/system/efc.target", TARGET_UNIT, false)];
    v.extend(Daemon::ALL.map(|d| {
        file(
            &format!("etc/systemd/system/{}", d.unit()),
            unit_text(d),
            true,
        )
    }));
    v.extend([
        file(
            "etc/systemd/system/efc-.service.d/10-efc.conf",
            include_str!("../../../systemd/efc-.service.d/10-efc.conf"),
            false,
        ),
        file(
            "etc/sysusers.d/efc.conf",
            include_str!("../../../systemd/sysusers.d/efc.conf"),
            false,
        ),
        file(
            "etc/tmpfiles.d/efc.conf",
            include_str!("../../../systemd/tmpfiles.d/efc.conf"),
            false,
        ),
    ]);
    v
}

/// The binaries installed, efcctl first, then every daemon's.
pub fn binaries() -> Vec<&'static str> {
    std::iter::once("efcctl")
        .chain(Daemon::ALL.map(Daemon::name))
        .collect()
}

/// `path` (absolute) under `root`.
pub fn under(root: &Path, path: &Path) -> PathBuf {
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
pub fn with_bus_root(text: &str, root: &str, origin: &str) -> Result<String, LaunchError> {
    let line = format!(
        "root = \"{root}\"  # efcctl install: the bus root all systemd units share (their /tmp is private)"
    );
    let is_root_key = |t: &str| {
        t.split_once('=')
            .is_some_and(|(k, _)| k.trim().trim_matches('"') == "root")
    };
    let mut out: Vec<String> = text.lines().map(str::to_string).collect();
    match out.iter().position(|l| l.trim() == "[bus]") {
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
    let cfg =
        efc_config::Config::from_toml(&s, origin).map_err(|e| LaunchError::Input(e.to_string()))?;
    if cfg.bus.root.as_deref() != Some(Path::new(root)) {
        return Err(LaunchError::Failed(format!(
            "{origin}: could not set [bus] root (it reads {:?})",
            cfg.bus.root
        )));
    }
    Ok(s)
}

/// Writes `contents` to `path` through a temporary file renamed into place
/// (a running binary is replaced, not overwritten), with `mode`.
pub fn put(path: &Path, contents: &[u8], mode: u32) -> Result<(), LaunchError> {
    let what = || format!("writing {}", path.display());
    let dir = path
        .parent()
        .ok_or_else(|| LaunchError::Failed(format!("{} has no directory", path.display())))?;
    fs::create_dir_all(dir).map_err(LaunchError::io(format!("creating {}", dir.display())))?;
    let name = path
        .file_name()
        .ok_or_else(|| LaunchError::Failed(format!("{} has no file name", path.display())))?;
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
    result.map_err(LaunchError::io(what()))
}

/// What [`install`] wrote, as it writes it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Written {
    /// A binary or a file of `systemd/`.
    File(PathBuf),
    /// The configuration.
    Config(PathBuf),
    /// An existing, different configuration was kept; the new one is `new`.
    ConfigKept {
        /// The configuration kept.
        path: PathBuf,
        /// Where the new one was written.
        new: PathBuf,
    },
}

/// Installs into `root` the binaries found in `from` (under `prefix`/bin,
/// which the units' `ExecStart=` follow), the files of [`files`] and the
/// configuration `config` (already with its bus root), telling `written`
/// of each file as it is written. The binaries must be checked first
/// ([`missing_binaries`]).
pub fn install(
    root: &Path,
    prefix: &Path,
    from: &Path,
    config: &str,
    mut written: impl FnMut(Written),
) -> Result<(), LaunchError> {
    let bin = under(root, &prefix.join("bin"));
    for n in binaries() {
        let src = from.join(n);
        let bytes =
            fs::read(&src).map_err(LaunchError::io(format!("reading {}", src.display())))?;
        let dst = bin.join(n);
        put(&dst, &bytes, 0o755)?;
        written(Written::File(dst));
    }
    for f in files() {
        let dst = root.join(&f.path);
        let text = if f.is_unit {
            adapt_unit(f.text, prefix)
        } else {
            f.text.to_string()
        };
        put(&dst, text.as_bytes(), 0o644)?;
        written(Written::File(dst));
    }
    let cfg_path = under(root, Path::new(INSTALLED_CONFIG));
    let kept = fs::read_to_string(&cfg_path).is_ok_and(|old| old != config);
    if kept {
        let new = cfg_path.with_extension("toml.new");
        put(&new, config.as_bytes(), 0o644)?;
        written(Written::ConfigKept {
            path: cfg_path,
            new,
        });
    } else {
        put(&cfg_path, config.as_bytes(), 0o644)?;
        written(Written::Config(cfg_path));
    }
    Ok(())
}

/// The binaries of [`binaries`] not in directory `from`.
pub fn missing_binaries(from: &Path) -> Vec<&'static str> {
    binaries()
        .into_iter()
        .filter(|n| !from.join(n).is_file())
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_unit_is_installed_and_names_its_binary() {
        let all = files();
        for d in Daemon::ALL {
            let u = d.name();
            let path = format!("etc/systemd/system/{u}.service");
            let f = all
                .iter()
                .find(|f| f.path == path)
                .unwrap_or_else(|| panic!("{path} is not installed"));
            assert!(f.is_unit);
            assert!(
                f.text.contains(&format!(
                    "\nExecStart={UNIT_PREFIX}/bin/{u} --config {INSTALLED_CONFIG}"
                )),
                "{path}: ExecStart"
            );
            assert!(f.text.contains("\nType=notify\n"), "{path}: Type=notify");
            assert!(f.text.contains("\nPartOf=efc.target\n"), "{path}: PartOf");
            assert!(
                all[0].text.contains(&format!("{u}.service")),
                "efc.target does not want {u}"
            );
        }
        assert_eq!(binaries().len(), Daemon::ALL.len() + 1);
        assert_eq!(files().len(), Daemon::ALL.len() + 4);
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

    #[test]
    fn an_install_writes_every_file_and_keeps_a_different_configuration() {
        let base = std::env::temp_dir().join(format!("efc-install-{}", std::process::id()));
        let (from, root) = (base.join("bin"), base.join("root"));
        fs::create_dir_all(&from).unwrap();
        assert_eq!(missing_binaries(&from).len(), binaries().len());
        for b in binaries() {
            fs::write(from.join(b), b).unwrap();
        }
        assert!(missing_binaries(&from).is_empty());
        let mut seen = Vec::new();
        install(&root, Path::new("/opt/efc"), &from, "a\n", |w| seen.push(w)).unwrap();
        assert_eq!(seen.len(), binaries().len() + files().len() + 1);
        let dm = fs::read_to_string(root.join("etc/systemd/system/efc-dm.service")).unwrap();
        assert!(dm.contains("ExecStart=/opt/efc/bin/efc-dm"));
        assert_eq!(
            fs::read_to_string(root.join("opt/efc/bin/efc-dm")).unwrap(),
            "efc-dm"
        );
        let mut last = None;
        install(&root, Path::new("/opt/efc"), &from, "b\n", |w| {
            last = Some(w)
        })
        .unwrap();
        assert!(matches!(last, Some(Written::ConfigKept { .. })));
        assert_eq!(
            fs::read_to_string(root.join("etc/efc/efc.toml")).unwrap(),
            "a\n"
        );
        assert_eq!(
            fs::read_to_string(root.join("etc/efc/efc.toml.new")).unwrap(),
            "b\n"
        );
        let _ = fs::remove_dir_all(&base);
    }
}
