//! The errors of efc-launch: the operator's input at fault (an exit code 2
//! at the command line), a named I/O failure, or another failure.

use crate::instance::FixError;

/// An error of starting, watching, stopping or installing the daemons.
#[derive(Debug, thiserror::Error)]
pub enum LaunchError {
    /// The operator's input is at fault (a usage error, exit code 2).
    #[error("{0}")]
    Input(String),
    /// An I/O operation failed: what was being done, naming its file
    /// (`creating /tmp/x`), and why.
    #[error("{0}: {1}")]
    Io(String, std::io::Error),
    /// The bus failed.
    #[error(transparent)]
    Bus(#[from] efc_bus::BusError),
    /// The launcher's copy of the configuration could not be written.
    #[error(transparent)]
    Fix(#[from] FixError),
    /// Any other failure, said in full.
    #[error("{0}")]
    Failed(String),
}

impl LaunchError {
    /// Whether the operator's input is at fault.
    pub fn is_input(&self) -> bool {
        matches!(self, Self::Input(_))
    }

    /// A mapper of an I/O error to [`LaunchError::Io`] saying `what`.
    pub fn io(what: impl Into<String>) -> impl FnOnce(std::io::Error) -> Self {
        let what = what.into();
        move |err| Self::Io(what, err)
    }
}
