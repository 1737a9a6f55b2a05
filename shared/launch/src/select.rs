//! Which daemons the launcher runs (`--only`), and their executables
//! (next to efcctl's, [`efcctl_exe`]).

use crate::LaunchError;
use efc_bus::roster::Daemon;
use std::path::{Path, PathBuf};

/// The daemons `only` selects (names, e.g. `efc-dm`), in start order; all
/// the launcher runs when `only` is empty.
pub fn selection(only: &[String]) -> Result<Vec<&'static str>, LaunchError> {
    let all: Vec<&'static str> = Daemon::launched().map(Daemon::name).collect();
    if let Some(bad) = only.iter().find(|n| !all.contains(&n.as_str())) {
        return Err(LaunchError::Input(format!(
            "unknown daemon {bad:?} in --only; the daemons are {}",
            all.join(", ")
        )));
    }
    let names: Vec<_> = all
        .into_iter()
        .filter(|d| only.is_empty() || only.iter().any(|n| n == d))
        .collect();
    if names.is_empty() {
        return Err(LaunchError::Input("--only selects no daemon".into()));
    }
    Ok(names)
}

/// The executables of daemons `names` in directory `dir` (next to efcctl);
/// a [`LaunchError::Input`] names the missing ones.
pub fn binaries(dir: &Path, names: &[&str]) -> Result<Vec<PathBuf>, LaunchError> {
    let paths: Vec<PathBuf> = names.iter().map(|n| dir.join(n)).collect();
    let missing: Vec<&str> = names
        .iter()
        .zip(&paths)
        .filter(|(_, p)| !p.is_file())
        .map(|(n, _)| *n)
        .collect();
    if !missing.is_empty() {
        return Err(LaunchError::Input(format!(
            "not built next to efcctl (in {}): {}; build them or choose the daemons with --only",
            dir.display(),
            missing.join(", ")
        )));
    }
    Ok(paths)
}

/// The running efcctl's executable and its directory, where the daemons
/// are built.
pub fn efcctl_exe() -> Result<(PathBuf, PathBuf), LaunchError> {
    let exe = std::env::current_exe().map_err(LaunchError::io("locating the efcctl executable"))?;
    let dir = exe
        .parent()
        .ok_or_else(|| LaunchError::Failed("the efcctl executable has no directory".into()))?
        .to_path_buf();
    Ok((exe, dir))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_keeps_the_start_order_and_refuses_unknown_names() {
        let s = |v: &[&str]| v.iter().map(|x| x.to_string()).collect::<Vec<_>>();
        assert_eq!(
            selection(&[]).unwrap(),
            [
                "efc-plant",
                "efc-dm",
                "efc-photodiode",
                "efc-camera",
                "efc-estimator",
                "efc-controller",
                "efc-supervisor"
            ]
        );
        assert_eq!(
            selection(&s(&["efc-camera", "efc-plant", "efc-dm"])).unwrap(),
            vec!["efc-plant", "efc-dm", "efc-camera"]
        );
        assert!(selection(&s(&["efc-nope"])).is_err());
        assert!(selection(&s(&["efc-recorder"])).is_err());
    }

    #[test]
    fn missing_binaries_are_named() {
        let e = binaries(Path::new("/nonexistent"), &["efc-dm", "efc-plant"]).unwrap_err();
        assert!(e.is_input());
        assert!(e.to_string().contains("efc-dm, efc-plant"), "{e}");
    }

    #[test]
    fn the_daemons_are_looked_for_beside_the_program() {
        let (exe, dir) = efcctl_exe().unwrap();
        assert_eq!(exe.parent(), Some(dir.as_path()));
    }
}
