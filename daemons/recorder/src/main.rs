//! efc-recorder: one binary per daemon, its code in the library
//! ([`efc_daemon::recorder`]), built once for all of them.

fn main() -> std::process::ExitCode {
    efc_daemon::recorder::main()
}
