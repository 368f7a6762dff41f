//! Shared plumbing of the `rehab` binaries: iceoryx2 transport and stage set-up, the
//! supervisor, the printed tables, CSV and plots. No control logic lives here; it all comes
//! from `rehab_common`.

pub mod clinic;
pub mod daemon;
pub mod ipc;
pub mod plots;
pub mod report;
pub mod stage;
pub mod supervisor;
pub mod telemetry;
