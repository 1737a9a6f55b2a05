//! efc-controller: one binary per daemon, its code in the library
//! ([`efc_daemon::controller`]), built once for all of them.

fn main() -> std::process::ExitCode {
    efc_daemon::controller::main()
}
