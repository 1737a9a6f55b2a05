//! efc-photodiode: one binary per daemon, its code in the library
//! ([`efc_daemon::photodiode`]), built once for all of them.

fn main() -> std::process::ExitCode {
    efc_daemon::photodiode::main()
}
