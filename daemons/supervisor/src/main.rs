//! efc-supervisor: one binary per daemon, its code in the library
//! ([`efc_daemon::supervisor`]), built once for all of them.

fn main() -> std::process::ExitCode {
    efc_daemon::supervisor::main()
}
