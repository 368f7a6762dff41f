//! The test build's plant process: the shipped one, after registering this build's controllers.

fn main() -> std::process::ExitCode {
    rehab_plugged::register();
    rehab_plant::main()
}
