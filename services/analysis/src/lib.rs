//! Offline work on the control core, away from the robot PC's processes:
//!
//! - [`tuning`]: the GA that tunes the PD gains (paper eqs. 17–18), its candidates evaluated
//!   in parallel (rayon) through `rehab_common::sim`;
//! - [`report`]: the paper's Table 2 beside ours, and the per-tick CSV of a simulated session;
//! - [`plots`]: figures 5–11 and the tuning's fitness, as PNG.

pub mod plots;
pub mod report;
pub mod tuning;
