//! efc-plant: one binary per daemon, its code in the library
//! ([`efc_daemon::plant`]), built once for all of them.

fn main() -> std::process::ExitCode {
    efc_daemon::plant::main()
}
