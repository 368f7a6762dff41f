//! The test build's controller process: the shipped one, after registering this build's controllers.

fn main() -> std::process::ExitCode {
    rehab_plugged::register();
    rehab_controller::main()
}
