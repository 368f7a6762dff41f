//! The test build's drive simulator: the shipped one, after registering this build's controllers.

fn main() -> std::process::ExitCode {
    rehab_plugged::register();
    rehab_drive_sim::main()
}
