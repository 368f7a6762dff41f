//! The test build's command line: the shipped one, after registering this build's controllers.

fn main() {
    rehab_plugged::register();
    rehab::main()
}
