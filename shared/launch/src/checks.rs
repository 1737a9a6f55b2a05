//! The checks of the arguments of `efcctl up`, with and without systemd:
//! the configuration file and the timeout.

use crate::LaunchError;
use std::fs;
use std::path::{Path, PathBuf};

/// The configuration file `given`, or `default` without one; it must exist.
/// `what` says what the default is when it is missing (`the default,
/// relative to the current directory`).
pub fn config_file(
    given: Option<&Path>,
    default: &str,
    what: &str,
) -> Result<PathBuf, LaunchError> {
    let path = given.map_or_else(|| PathBuf::from(default), Path::to_path_buf);
    if path.is_file() {
        return Ok(path);
    }
    Err(LaunchError::Input(format!(
        "configuration {} not found{}",
        path.display(),
        if given.is_none() {
            format!(" ({what}); give --config FILE")
        } else {
            String::new()
        }
    )))
}

/// [`config_file`], made absolute (the launcher runs it from elsewhere).
pub fn absolute_config(
    given: Option<&Path>,
    default: &str,
    what: &str,
) -> Result<PathBuf, LaunchError> {
    let config = config_file(given, default, what)?;
    fs::canonicalize(&config).map_err(LaunchError::io(format!("resolving {}", config.display())))
}

/// `timeout_s` [s], checked to be a duration (finite, not negative).
pub fn check_timeout(timeout_s: f64) -> Result<f64, LaunchError> {
    if timeout_s.is_finite() && timeout_s >= 0.0 {
        Ok(timeout_s)
    } else {
        Err(LaunchError::Input(format!(
            "--timeout-s {timeout_s} is not a duration"
        )))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_missing_configuration_is_the_input_and_a_missing_default_says_so() {
        let e = config_file(None, "/nonexistent/x.toml", "the default").unwrap_err();
        assert!(e.is_input());
        assert_eq!(
            e.to_string(),
            "configuration /nonexistent/x.toml not found (the default); give --config FILE"
        );
        let given = Path::new("/nonexistent/y.toml");
        let e = config_file(Some(given), "x", "the default").unwrap_err();
        assert_eq!(e.to_string(), "configuration /nonexistent/y.toml not found");
        let here = std::env::current_exe().unwrap();
        assert_eq!(config_file(Some(&here), "x", "-").unwrap(), here);
        assert!(check_timeout(f64::NAN).unwrap_err().is_input());
        assert!(check_timeout(-1.0).is_err());
        assert_eq!(check_timeout(2.5).unwrap(), 2.5);
        assert!(absolute_config(Some(Path::new(".")), "x", "-").is_err());
    }
}
