//! The estimator process of the shipped build (the process itself: `rehab_estimator`).

fn main() -> std::process::ExitCode {
    rehab_estimator::main()
}
