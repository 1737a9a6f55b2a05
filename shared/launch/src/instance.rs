//! What ties the processes of one instance together outside the bus: the
//! launcher's state directory ([`state_dir`]), and the configuration fixed at
//! `efcctl up` ([`fix_config`]) whose digest ([`ConfigDigest`]) every daemon
//! states in its heartbeat, so that `efcctl run` can check that the daemons
//! run on one configuration, the one it was given ([`check_config`]).

use efc_bus::BusParams;
use std::io::Write;
use std::path::{Path, PathBuf};

/// The name of the launcher's copy of the configuration in its state directory.
pub const FIXED_CONFIG: &str = "config.toml";

/// The file of the state directory that names the file the copy was made from.
pub const CONFIG_ORIGIN: &str = "config.origin";

/// The launcher's state directory of instance `p`:
/// `/tmp/efc-<instance>-<prefix>`, with each `-` of the prefix written
/// `%2D`.
///
/// Neither name may contain `%` ([`BusParams::validate`]: `[A-Za-z0-9_.-]`)
/// and the written prefix holds no `-`, so the last `-` of the name separates
/// the two: two instances share a directory only if both names are equal
/// (`--instance relD --prefix x-p_` is `efc-relD-x%2Dp_`, `--instance relD-x
/// --prefix p_` is `efc-relD-x-p_`). A prefix without `-` (the shipped
/// `efc_`) keeps its plain name. The iceoryx2 root is not part of the name:
/// iceoryx2's shared memory in `/dev/shm` is named by the prefix alone, so the
/// prefix, not the root, separates buses.
pub fn state_dir(p: &BusParams) -> PathBuf {
    PathBuf::from(format!(
        "/tmp/efc-{}-{}",
        p.instance,
        p.prefix.replace('-', "%2D")
    ))
}

pub use efc_runtime::ConfigDigest;

/// The configuration an instance's launcher hands its daemons.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FixedConfig {
    /// The launcher's copy (`<state dir>/config.toml`), read-only.
    pub path: PathBuf,
    /// The digest of its bytes.
    pub digest: ConfigDigest,
}

/// Errors of fixing or reading the launcher's copy of the configuration.
#[derive(Debug, thiserror::Error)]
pub enum FixError {
    /// The source could not be read.
    #[error("{path}: cannot read: {source}")]
    Read {
        /// The file.
        path: String,
        /// Why.
        source: std::io::Error,
    },
    /// The copy could not be written.
    #[error("cannot write the launcher's copy of the configuration {path}: {source}")]
    Write {
        /// The file.
        path: String,
        /// Why.
        source: std::io::Error,
    },
}

/// Copies the configuration `source` into `dir` as [`FIXED_CONFIG`]
/// (complete or absent: written aside and renamed; read-only) and notes its
/// origin in [`CONFIG_ORIGIN`]; returns the copy and its digest. The bytes
/// are read once, so the copy is what was read, whatever happens to
/// `source` later.
pub fn fix_config(dir: &Path, source: &Path) -> Result<FixedConfig, FixError> {
    let bytes = std::fs::read(source).map_err(|e| FixError::Read {
        path: source.display().to_string(),
        source: e,
    })?;
    let path = dir.join(FIXED_CONFIG);
    let write = |p: &Path, bytes: &[u8]| -> std::io::Result<()> {
        let tmp = PathBuf::from(format!("{}.tmp{}", p.display(), std::process::id()));
        let _ = std::fs::remove_file(&tmp);
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        let mut perm = f.metadata()?.permissions();
        perm.set_readonly(true);
        std::fs::set_permissions(&tmp, perm)?;
        std::fs::rename(&tmp, p)
    };
    let err = |p: &Path| {
        let p = p.display().to_string();
        move |e: std::io::Error| FixError::Write { path: p, source: e }
    };
    write(&path, &bytes).map_err(err(&path))?;
    let origin = dir.join(CONFIG_ORIGIN);
    let text = format!("{}\n", source.display());
    write(&origin, text.as_bytes()).map_err(err(&origin))?;
    Ok(FixedConfig {
        path,
        digest: ConfigDigest::of(&bytes),
    })
}

/// The launcher's copy in `dir`, if there is one, with the file it was
/// copied from (when noted).
pub fn fixed_config(dir: &Path) -> Option<(FixedConfig, Option<PathBuf>)> {
    let path = dir.join(FIXED_CONFIG);
    let digest = ConfigDigest::of_file(&path).ok()?;
    let origin = std::fs::read_to_string(dir.join(CONFIG_ORIGIN))
        .ok()
        .map(|s| PathBuf::from(s.trim_end_matches('\n')));
    Some((FixedConfig { path, digest }, origin))
}

/// Why a run may not start: the daemons do not all run the configuration
/// it was given. The message names every daemon with its digest.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct ConfigMismatch(pub String);

/// Checks that every daemon of `daemons` (name, the digest its heartbeat
/// states) runs the configuration `file` (digest `file_digest`), and that
/// the launcher's copy `launcher`, if the instance has one, is that
/// configuration too. The error says which daemon runs which digest and
/// where the configuration of `efcctl up` is.
pub fn check_config(
    file: &Path,
    file_digest: ConfigDigest,
    launcher: Option<&FixedConfig>,
    daemons: &[(String, ConfigDigest)],
) -> Result<(), ConfigMismatch> {
    let daemons_ok = daemons.iter().all(|(_, d)| *d == file_digest);
    let launcher_ok = launcher.is_none_or(|l| l.digest == file_digest);
    if daemons_ok && launcher_ok {
        return Ok(());
    }
    let mut groups: Vec<(ConfigDigest, Vec<&str>)> = Vec::new();
    for (name, d) in daemons {
        match groups.iter_mut().find(|(g, _)| g == d) {
            Some((_, names)) => names.push(name.as_str()),
            None => groups.push((*d, vec![name.as_str()])),
        }
    }
    let who: Vec<String> = groups
        .iter()
        .map(|(d, names)| {
            let what = if !d.is_stated() {
                "state no configuration digest (another build?)".to_string()
            } else if *d == file_digest {
                format!("run sha256 {d} (this file)")
            } else if launcher.is_some_and(|l| l.digest == *d) {
                format!("run sha256 {d} (the launcher's copy)")
            } else {
                format!("run sha256 {d}")
            };
            format!("{} {what}", names.join(", "))
        })
        .collect();
    let mut msg = format!(
        "--config {} (sha256 {file_digest}) is not the configuration the daemons run: {}",
        file.display(),
        if who.is_empty() {
            "no daemon heard".to_string()
        } else {
            who.join("; ")
        }
    );
    match launcher {
        Some(l) => msg.push_str(&format!(
            "; the configuration fixed at `efcctl up` is {} (sha256 {}): run with --config {} \
             or restart the instance (`efcctl down`, `efcctl up`) to use the edited file",
            l.path.display(),
            l.digest,
            l.path.display()
        )),
        None => msg.push_str(
            "; restart the daemons on one configuration (`efcctl down`, `efcctl up`) and run \
             with that file",
        ),
    }
    Err(ConfigMismatch(msg))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params(instance: &str, prefix: &str) -> BusParams {
        BusParams {
            instance: instance.into(),
            prefix: prefix.into(),
            root: None,
        }
    }

    #[test]
    fn state_dirs_of_different_instances_differ() {
        // The collision of issue 14: both were /tmp/efc-relD-x-p_.
        let a = state_dir(&params("relD", "x-p_"));
        let b = state_dir(&params("relD-x", "p_"));
        assert_ne!(a, b);
        assert_eq!(b, PathBuf::from("/tmp/efc-relD-x-p_"));
        assert_eq!(a, PathBuf::from("/tmp/efc-relD-x%2Dp_"));
        // Every split of a name into valid (instance, prefix) pairs gives
        // its own directory.
        let names = [
            "a", "a-", "-a", "a-b", "a--b", "b", "-", "--", "a.b-", "_-_",
        ];
        let mut seen = std::collections::BTreeMap::new();
        for i in names {
            for p in names {
                let d = state_dir(&params(i, p));
                if let Some(prev) = seen.insert(d.clone(), (i, p)) {
                    panic!("{prev:?} and {:?} share {}", (i, p), d.display());
                }
            }
        }
        // The escape character cannot be in a valid name.
        assert!(params("a%2D", "p_").validate().is_err());
        assert!(params("a", "p%2D_").validate().is_err());
    }

    #[test]
    fn the_digest_is_sha256_of_the_bytes() {
        // sha256("abc"), FIPS 180-2 appendix B.1.
        let d = ConfigDigest::of(b"abc");
        assert_eq!(
            d.hex(),
            "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
        );
        assert_eq!(d.to_string(), "ba7816bf8f01cfea");
        assert!(d.is_stated());
        assert_eq!(ConfigDigest::default().to_string(), "none");
    }

    #[test]
    fn the_copy_is_the_bytes_read_and_survives_an_edit() {
        let dir = std::env::temp_dir().join(format!("efc-fix-unit-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let src = dir.join("edited.toml");
        std::fs::write(&src, "a = 1\n").unwrap();
        let fixed = fix_config(&dir, &src).unwrap();
        assert_eq!(fixed.digest, ConfigDigest::of(b"a = 1\n"));
        std::fs::write(&src, "a = 2\n").unwrap();
        let (again, origin) = fixed_config(&dir).unwrap();
        assert_eq!(again, fixed);
        assert_eq!(origin.as_deref(), Some(src.as_path()));
        assert_eq!(std::fs::read(&fixed.path).unwrap(), b"a = 1\n");
        assert!(
            std::fs::metadata(&fixed.path)
                .unwrap()
                .permissions()
                .readonly()
        );
        // A second `up` replaces the read-only copy.
        let fixed2 = fix_config(&dir, &src).unwrap();
        assert_eq!(fixed2.digest, ConfigDigest::of(b"a = 2\n"));
        let missing = fix_config(&dir, &dir.join("missing.toml")).unwrap_err();
        assert!(missing.to_string().contains("missing.toml: cannot read"));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_run_is_refused_unless_every_daemon_runs_its_file() {
        let f = Path::new("/c/edited.toml");
        let up = ConfigDigest::of(b"up");
        let edited = ConfigDigest::of(b"edited");
        let copy = FixedConfig {
            path: PathBuf::from("/tmp/efc-i-p_/config.toml"),
            digest: up,
        };
        let d = |v: &[(&str, ConfigDigest)]| -> Vec<(String, ConfigDigest)> {
            v.iter().map(|(n, d)| (n.to_string(), *d)).collect()
        };
        // All on the file given: fine, with or without a launcher.
        assert!(check_config(f, up, Some(&copy), &d(&[("efc-dm", up), ("efc-plant", up)])).is_ok());
        assert!(check_config(f, up, None, &d(&[("efc-dm", up)])).is_ok());
        // The file was edited after `up`: every daemon named, the copy shown.
        let e = check_config(
            f,
            edited,
            Some(&copy),
            &d(&[("efc-dm", up), ("efc-plant", up)]),
        )
        .unwrap_err()
        .0;
        assert!(e.contains("--config /c/edited.toml"), "{e}");
        assert!(
            e.contains(&format!(
                "efc-dm, efc-plant run sha256 {up} (the launcher's copy)"
            )),
            "{e}"
        );
        assert!(e.contains("--config /tmp/efc-i-p_/config.toml"), "{e}");
        // Mixed daemons (one restarted on an edited file), no launcher.
        let e = check_config(
            f,
            edited,
            None,
            &d(&[("efc-dm", edited), ("efc-plant", up)]),
        )
        .unwrap_err()
        .0;
        assert!(
            e.contains(&format!("efc-dm run sha256 {edited} (this file)")),
            "{e}"
        );
        assert!(e.contains(&format!("efc-plant run sha256 {up}")), "{e}");
        // A daemon that states nothing is not taken to agree.
        let e = check_config(f, up, None, &d(&[("efc-dm", ConfigDigest::default())]))
            .unwrap_err()
            .0;
        assert!(e.contains("efc-dm state no configuration digest"), "{e}");
        // The launcher's copy differs although the daemons agree.
        let e = check_config(f, edited, Some(&copy), &d(&[("efc-dm", edited)]))
            .unwrap_err()
            .0;
        assert!(e.contains("fixed at `efcctl up`"), "{e}");
    }
}
