//! The CiA 402 drive profile (IEC 61800-7-201), bus-neutral: what a servo drive is whatever
//! carries its objects — CANopen (CiA 301) or EtherCAT's CoE.
//!
//! - [`state`]: the drive state machine (its states as the statusword shows them, the commands
//!   as the controlword carries them, the transition table) and the profile's objects;
//! - [`units`]: encoder counts, ‰ of rated torque and the joint's radians and N·m (the factor
//!   group, done on the master);
//! - [`emcy`]: the error codes (CiA 301 Table 21, 0x603F) and the emergency payload CANopen's
//!   EMCY and CoE's emergency share.
//!
//! No I/O and no bus: the CANopen master (`rehab-canopen`), the drive simulator and the
//! drivers build on it; an EtherCAT (CoE) driver would too.

// Others build on this crate: every public item says what it is.
#![deny(missing_docs)]

pub mod emcy;
pub mod state;
pub mod units;
