//! The multi-process integration tests, one binary (`cargo test -p rehab-tests --test
//! integration`), a module per area: `cargo test --release -p rehab-tests --test integration
//! cia402::` runs one. Tests of different modules run in parallel as those of one file did;
//! every one that launches a group takes [`rehab_tests::realtime_lock`].

mod cia402;
mod cli;
mod clinic;
mod faults;
mod history;
mod layers;
mod plugins;
mod postgres;
mod process_group;
mod realtime;
mod recording;
mod security;
mod telemetry;
