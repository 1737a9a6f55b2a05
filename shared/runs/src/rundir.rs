//! The run directory of `efcctl run` and `efcctl demo`: one run's products
//! only. An existing non-empty directory is refused unless `--force`, which
//! removes the products of the earlier run (the files a run writes,
//! [`PRODUCTS`]; anything else in it is kept); without `--out`, a run gets
//! a new directory `runs/YYYYMMDD-HHMMSS` (UTC, the start time), with
//! `-1`, `-2`, … when that name is taken.

use crate::RunsError;
use std::path::{Path, PathBuf};

/// The files a run writes into its directory (a run without camera
/// frames or estimates writes no `frames.fits` or `estimates.fits`).
pub const PRODUCTS: &[&str] = &[
    "config.toml",
    "config.sha256",
    "iterations.csv",
    "ni.png",
    "ni_states.png",
    "ni_time.png",
    "dm.fits",
    "dm.png",
    "dm_command.fits",
    "dm_commands.fits",
    "estimates.fits",
    "frames.fits",
    "psf_before.fits",
    "psf_before.png",
    "psf_after.fits",
    "psf_after.png",
    "bus.efcrec",
];

/// Prepares the run directory: `out` (refused when non-empty unless
/// `force`, see the module doc), or a new dated directory under `base`
/// named from `unix_s` [s since the Unix epoch]. Returns its path.
pub fn prepare(
    out: Option<&Path>,
    force: bool,
    base: &Path,
    unix_s: u64,
) -> Result<PathBuf, RunsError> {
    let Some(out) = out else {
        return new_dated(base, unix_s);
    };
    match std::fs::metadata(out) {
        Ok(m) if !m.is_dir() => Err(RunsError::Input(format!(
            "--out {}: exists and is not a directory",
            out.display()
        ))),
        Ok(_) => {
            let entries: Vec<String> = std::fs::read_dir(out)
                .map_err(RunsError::io(format!("reading {}", out.display())))?
                .flatten()
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .collect();
            if entries.is_empty() {
                return Ok(out.to_path_buf());
            }
            if !force {
                let mut shown = entries.clone();
                shown.sort();
                shown.truncate(3);
                return Err(RunsError::Input(format!(
                    "--out {}: the directory is not empty ({} entries: {}{}); a run never mixes \
                     its files with another's: give a new or empty directory, none (a new dated \
                     one under runs/), or --force to replace the earlier run's products",
                    out.display(),
                    entries.len(),
                    shown.join(", "),
                    if entries.len() > 3 { ", …" } else { "" }
                )));
            }
            for name in PRODUCTS {
                let p = out.join(name);
                match std::fs::remove_file(&p) {
                    Ok(()) => {}
                    Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                    Err(e) => {
                        return Err(RunsError::io(format!("--force: removing {}", p.display()))(
                            e,
                        ));
                    }
                }
            }
            Ok(out.to_path_buf())
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            std::fs::create_dir_all(out)
                .map_err(RunsError::io(format!("creating {}", out.display())))?;
            Ok(out.to_path_buf())
        }
        Err(e) => Err(RunsError::io(format!("--out {}", out.display()))(e)),
    }
}

/// Creates `base/YYYYMMDD-HHMMSS[-n]` (the first free name) and returns it.
fn new_dated(base: &Path, unix_s: u64) -> Result<PathBuf, RunsError> {
    std::fs::create_dir_all(base).map_err(RunsError::io(format!("creating {}", base.display())))?;
    let stamp = dated_name(unix_s);
    for n in 0..1000 {
        let name = if n == 0 {
            stamp.clone()
        } else {
            format!("{stamp}-{n}")
        };
        let dir = base.join(name);
        match std::fs::create_dir(&dir) {
            Ok(()) => return Ok(dir),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
            Err(e) => return Err(RunsError::io(format!("creating {}", dir.display()))(e)),
        }
    }
    Err(RunsError::Failed(format!(
        "{}: 1000 runs named {stamp}-n already",
        base.display()
    )))
}

/// `YYYYMMDD-HHMMSS` of `unix_s` [s since the Unix epoch], UTC.
pub fn dated_name(unix_s: u64) -> String {
    let days = unix_s / 86_400;
    let secs = unix_s % 86_400;
    let (y, m, d) = efc_io::fits_checksum::civil_from_days(days);
    format!(
        "{y:04}{m:02}{d:02}-{:02}{:02}{:02}",
        secs / 3600,
        secs / 60 % 60,
        secs % 60
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dated_names_are_utc_calendar_times() {
        assert_eq!(dated_name(0), "19700101-000000");
        // 2000-02-29 23:59:59 (a leap day of a century leap year).
        assert_eq!(dated_name(951_868_799), "20000229-235959");
        // 2026-12-16 17:30:05.
        assert_eq!(dated_name(1_797_442_205), "20261216-173005");
        assert_eq!(dated_name(4_102_444_800), "21000101-000000");
    }

    #[test]
    fn out_is_refused_when_not_empty_unless_forced_and_force_removes_only_products() {
        let base = std::env::temp_dir().join(format!("efc-rundir-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&base);
        let out = base.join("out");
        // New and empty directories are taken.
        assert_eq!(prepare(Some(&out), false, &base, 0).unwrap(), out);
        assert_eq!(prepare(Some(&out), false, &base, 0).unwrap(), out);
        std::fs::write(out.join("iterations.csv"), "old").unwrap();
        std::fs::write(out.join("notes.txt"), "mine").unwrap();
        // A cube the next run may not write (a run without frames) goes too.
        std::fs::write(out.join("frames.fits"), "old").unwrap();
        let e = prepare(Some(&out), false, &base, 0).unwrap_err();
        assert!(e.is_input(), "{e}");
        let text = e.to_string();
        assert!(text.contains("--out") && text.contains("--force") && text.contains("3 entries"));
        assert!(out.join("iterations.csv").exists());
        prepare(Some(&out), true, &base, 0).unwrap();
        assert!(!out.join("iterations.csv").exists() && !out.join("frames.fits").exists());
        assert!(out.join("notes.txt").exists());
        // A file is not a directory.
        let e = prepare(Some(&out.join("notes.txt")), true, &base, 0).unwrap_err();
        assert!(e.to_string().contains("not a directory"), "{e}");
        // Dated directories: a new one per run, even within one second.
        let runs = base.join("runs");
        let a = prepare(None, false, &runs, 951_868_799).unwrap();
        let b = prepare(None, false, &runs, 951_868_799).unwrap();
        assert_eq!(a, runs.join("20000229-235959"));
        assert_eq!(b, runs.join("20000229-235959-1"));
        let _ = std::fs::remove_dir_all(&base);
    }
}
