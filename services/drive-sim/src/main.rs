//! `rehab-drive-sim` of the shipped build (the process itself: `rehab_drive_sim`).

fn main() -> std::process::ExitCode {
    rehab_drive_sim::main()
}
