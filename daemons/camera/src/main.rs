//! efc-camera: one binary per daemon, its code in the library
//! ([`efc_daemon::camera`]), built once for all of them.

fn main() -> std::process::ExitCode {
    efc_daemon::camera::main()
}
