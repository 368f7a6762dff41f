//! The drivers the plant runs behind [`rehab_common::plant::Driver`] — I/O only; the
//! enforcement layer (`rehab_common::plant::Enforced`) wraps each, chosen by the `[driver]`
//! table of `robot_pc.toml` ([`rehab_common::config::DriverConfig`]):
//!
//! - [`simulated::SimulatedRobot`]: the simulated arm with an e-stop circuit (the embedded
//!   default), and [`simulated::NullDriver`], the transport's floor for `rehab bench loop`;
//! - [`cia402::Cia402Driver`]: two CiA 402 servo drives over CANopen ([`rehab_canopen`]).

// Others build on this crate: every public item says what it is.
#![deny(missing_docs)]

pub mod cia402;
pub mod simulated;

pub use cia402::Cia402Driver;
pub use simulated::{NullDriver, SimulatedRobot};
