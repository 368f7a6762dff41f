//! The robot PC's shared-memory side (ARCHITECTURE.md, "The picture"): what the loop's
//! processes share besides the control core.
//!
//! - [`shm`]: the samples of `rehab_common::samples` as iceoryx2 zero-copy payloads, with
//!   stable type names;
//! - [`transport`]: nodes isolated by a service prefix, the services (created once by the
//!   supervisor with explicit QoS), topics and inboxes, waiting with a nanosecond timeout,
//!   stale-node cleanup, termination signals;
//! - [`placement`]: CPU affinity and SCHED_FIFO for the loop's processes;
//! - [`stage`]: what every stage process shares: its arguments, config, ports, status reports,
//!   and the relay loop of the estimator and the controller.

// Others build on this crate: every public item says what it is.
#![deny(missing_docs)]

pub mod placement;
pub mod shm;
pub mod stage;
pub mod transport;

pub use transport::*;
