//! Shared plumbing of the `rehab` binaries: the printed tables, CSV and plots. No control
//! logic lives here; it all comes from `rehab_common`.

pub mod plots;
pub mod report;
