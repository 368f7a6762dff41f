//! Offline work on the control core, away from the robot PC's processes:
//!
//! - [`tuning`]: the GA that tunes the PD gains (paper eqs. 17–18), its candidates evaluated
//!   in parallel (rayon) through `rehab_common::sim`;
//! - [`report`]: the paper's Table 2 beside ours, and the per-tick CSV of a simulated session;
//! - [`sweep`]: where HAIPC pays — both controllers over grids of patient, task, observer,
//!   adaptive-law, noise and model-error values, in parallel;
//! - [`plots`]: figures 5–11, the tuning's fitness and the sweep's heat maps, as PNG.

// Others build on this crate: every public item says what it is.
#![deny(missing_docs)]

pub mod plots;
pub mod report;
pub mod session_report;
pub mod sweep;
pub mod tuning;
