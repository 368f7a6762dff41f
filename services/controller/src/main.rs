//! The controller process of the shipped build (the process itself: `rehab_controller`).

fn main() -> std::process::ExitCode {
    rehab_controller::main()
}
