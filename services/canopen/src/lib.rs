//! A CANopen master for CiA 402 servo drives, and the bus it talks over.
//!
//! - [`frame`]: the classic CAN frame, its wire time, its candump line;
//! - [`cob`]: CiA 301's predefined connection set and NMT;
//! - [`sdo`]: SDO client and server, expedited and segmented, abort codes by name;
//! - [`pdo`]: the CST process data as mapped, and its payloads;
//! - [`cia402`], [`emcy`], [`units`]: the CiA 402 profile (the drive state machine and its
//!   objects, the error codes, the unit conversions), from `rehab-cia402`, which is
//!   bus-neutral;
//! - [`master`]: configure → activate → exchange per period → deactivate, with the drive's
//!   watchdog armed;
//! - [`bus`]: the bus trait, SocketCAN and the user-space emulation's client;
//!   [`medium`]: the emulated wire (bit times, arbitration, faults);
//! - [`candump`]: the bus log.

// Others build on this crate: every public item says what it is.
#![deny(missing_docs)]

pub mod bus;
pub mod candump;
pub mod cob;
pub mod frame;
pub mod master;
pub mod medium;
pub mod pdo;
pub mod sdo;

// The CiA 402 profile is bus-neutral, its own crate; re-exported under the paths its users know.
pub use rehab_cia402::state as cia402;
pub use rehab_cia402::{emcy, units};

pub use bus::{BusError, CanBus, EmulatedBus, SocketCanBus};
pub use frame::CanFrame;
pub use master::{CycleError, CycleFault, DriveSettings, Master, MasterSettings, SetupError};
