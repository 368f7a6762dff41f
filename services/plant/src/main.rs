//! The plant process of the shipped build (the process itself: `rehab_plant`).

fn main() -> std::process::ExitCode {
    rehab_plant::main()
}
