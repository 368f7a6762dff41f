//! The supervisor of the robot PC's process group (ARCHITECTURE.md): it launches plant,
//! estimator and controller, owns the session state, watches every stage, records every tick,
//! answers clinician commands and ends with the same metrics as the in-process simulation.
//!
//! - [`plan`]: the launch options and the session plan (what is decided before anything
//!   starts), and the supervisor's side of the group; [`session`]: one session as named phases
//!   (prepare → telemetry → group → spawn → watch → teardown → report);
//! - [`watch`]: the watch loop's passes; [`recorder`]: the record of every tick, with the
//!   overdue and lag detection; [`tracker`]: the session's state and outcome;
//! - [`child`]: the stage processes (their command line, reaping with CPU time);
//! - [`commands`]: answering a clinician's command, for the supervisor and the daemon;
//! - [`publish`]: what goes to the clinic; [`report`]: what a launch reports and writes;
//! - [`daemon`]: `rehab serve`, the robot's session daemon.

// Others build on this crate: every public item says what it is.
#![deny(missing_docs)]

pub mod child;
pub mod commands;
pub mod daemon;
pub mod diagnosis;
pub mod drive_bench;
pub mod guidance;
pub mod plan;
pub mod publish;
pub mod record;
pub mod recorder;
pub mod report;
pub mod session;
pub mod stall_probe;
pub mod tracker;
pub mod verdicts;
pub mod watch;

pub use plan::{DaemonState, LaunchOptions};
pub use report::{launch_summary, LaunchReport, Outcome, Percentiles};
pub use session::{launch, run_session};
