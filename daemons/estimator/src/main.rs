//! efc-estimator: one binary per daemon, its code in the library
//! ([`efc_daemon::estimator`]), built once for all of them.

fn main() -> std::process::ExitCode {
    efc_daemon::estimator::main()
}
