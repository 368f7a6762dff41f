//! What crosses the robot's boundaries, and the interfaces its parts are written against: the
//! bottom layer of the control core, with no algorithm in it.
//!
//! - [`math`]: two-joint vectors, 2×2 matrices and their closed-form solves, the sines and
//!   cosines every stage computes with (the same bits in every process);
//! - [`check`]: the configuration's rules and errors (file, field, rule), used by every
//!   stage's own config type;
//! - [`codes`]: why the plant stopped, what a stage found wrong, which limits shaped a command,
//!   what the plant is doing — each with its wire code;
//! - [`samples`]: the samples of one control tick, in the fixed layout shared memory carries;
//! - [`driver`]: the driver lifecycle every driver implements (ros2_control's hardware
//!   interface);
//! - [`session`]: the session state machine the supervisor runs and the clinic follows;
//! - [`commands`]: a clinician's command, the therapy plan it carries, the robot's answer;
//! - [`report`]: the figures a session reports (its metrics, each movement's measures);
//! - [`ros2`]: robot_pc's `[ros2]` section (how the session is published to ROS 2);
//! - [`teleop`]: a remote operator's input as the supervisor hands it to the controller;
//! - [`faults`]: the fault tests' injection plans (off unless a test asks).
//!
//! Cargo keeps it at the bottom: it depends on no crate of the workspace.

// Others build on this crate: every public item says what it is.
#![deny(missing_docs)]

pub mod check;
pub mod codes;
pub mod commands;
pub mod driver;
pub mod faults;
pub mod math;
pub mod report;
pub mod ros2;
pub mod samples;
pub mod session;
pub mod teleop;
