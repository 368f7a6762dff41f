//! The session's recording (ARCHITECTURE.md, "Recording"): one MCAP file per session.
//!
//! - **Channels** (`schema`): `/joint_state`, `/estimate`, `/torque_command` — every sample
//!   the stages exchanged, whole; `/session/event`; `/loop_timing` (once a second); `/tf`, the
//!   arm as `foxglove_msgs/msg/FrameTransforms` for Foxglove's 3D panel. Log times are the
//!   plant's tick timestamps.
//! - **Encoding** (`cdr`): ros2msg schemas, CDR messages. Foxglove and Lichtblick decode them
//!   field by field; PlotJuggler opens them from files and, unlike JSON or protobuf channels,
//!   also from a live Foxglove WebSocket; floats are their 8 bytes, so replay compares bits.
//! - **Writing** (`writer`): a thread of its own behind a bounded queue — the loop never
//!   waits for the disk; chunks closed and their writeback started every 0.5 s (the finished file fsynced); `NAME.mcap.part`
//!   renamed to `NAME.mcap` when finished; the session config attached, the summary as
//!   metadata.
//! - **Recovery** (`recover`), **reading** (`read`), **ticks and `ticks.csv`** (`export`);
//!   **replay** is the crate above this one (`rehab-replay`), which runs the stages.

// Others build on this crate: every public item says what it is.
#![deny(missing_docs)]

pub mod cdr;
pub mod export;
pub mod read;
pub mod recover;
pub mod schema;
pub mod writer;

pub use read::{Recorded, RecordingFile};
pub use writer::{part_path, RecordOutcome, Recording, RecordingStart};

/// The attachment that carries the session config (postcard: every float exact), written by
/// the supervisor, read by replay.
pub const CONFIG_ATTACHMENT: &str = "session_config.postcard";
