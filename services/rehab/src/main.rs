//! `rehab`, the shipped build's command line (the dispatcher itself: the `rehab` library).

fn main() {
    rehab::main()
}
