//! efc-dm: one binary per daemon, its code in the library
//! ([`efc_daemon::dm`]), built once for all of them.

fn main() -> std::process::ExitCode {
    efc_daemon::dm::main()
}
