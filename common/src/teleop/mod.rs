//! Unilateral teleoperation on the robot (TELEOP.md T1, T2): a remote operator moves the
//! **reference**, never the torque — the admittance, the impedance and the plant's limits stay
//! in the loop.
//!
//! ```text
//! decoded command ─► arbiter ─► stream state ─► shaper ─► θ_r ─► admittance ─► PD + impedance
//!   (lease, seq,     (checks,   (Active, Holding, (v, a, j,            ▲
//!    source)          counts)    Lost, hand-back)  workspace, κ)  exercise θ_r (replace:
//!                                                                 suspended; overlay: + offset)
//! ```
//!
//! - [`arbiter`]: every command applied or refused for one counted reason;
//! - [`shaper`]: bounded velocity, acceleration and jerk, never leaving its region;
//! - [`workspace`]: the limits box ∩ the reachable annulus, shrunk, κ(J) ≤ the hard stop;
//! - [`hand_back`]: the minimum-jerk blend back to the re-phased exercise;
//! - [`delay_line`]: a seeded network of delay and loss for lockstep tests.
//!
//! Staleness is judged by the gap between arrivals on the robot's own tick clock, never by a
//! sender's stamp, so a steady delay causes no false halt. Pure: no clock, no allocation, no
//! I/O; the same inputs at the same ticks give the same references, in process and across the
//! process group.

pub mod arbiter;
pub mod command;
pub mod config;
pub mod delay_line;
pub mod hand_back;
pub mod lease;
pub mod log;
pub mod sample;
pub mod shaper;
pub mod stage;
pub mod tally;
pub mod workspace;

pub use arbiter::{Grant, GuidanceMode};
pub use command::{Motion, Rejection, Source, TeleopCommand};
pub use config::{CommandInType, LostAction, TeleopConfig};
pub use stage::{Teleop, TeleopError, TeleopInput, TeleopOutput, TeleopState, Verdict};
