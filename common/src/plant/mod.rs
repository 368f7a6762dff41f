//! The plant side of the loop (ARCHITECTURE.md: the plant owns the safe state), in two layers:
//!
//! - a [`Driver`] brings only I/O: read the sensors, apply a torque for one period, report the
//!   e-stop circuit, hold the posture. [`simulated::SimulatedArm`] is one (the two-link arm of
//!   eq. 10/13/15 with its virtual patient, integrated by RK4); a hardware driver is another.
//! - [`enforcement::Enforced`] wraps any driver with everything safety needs, once: the
//!   command checks (fault code, finite and plausible fields, torque within the limit), the
//!   hold-time watchdog (deadline policy), the torque and rate limits, the state limits (finite
//!   state, joint speed, workspace), the e-stop, and the stops — latched.
//!
//! Stops are named as IEC 60204-1 names them:
//! - a **protective stop** (a fault; category 0 in effect on the motor torque): zero motor
//!   torque plus joint damping at once, latched until the process ends;
//! - a **controlled stop** (category 2: the drive stays powered): a clinician's Stop, the end
//!   of a session, an interrupt. The torque ramps to zero within the rate limit, then the
//!   drive holds (joint damping, still rate-limited). A fault during the ramp is a protective
//!   stop.
//! - **pause** is the driver's hold with the tick clock standing still ([`Driver::hold`]).
//!
//! Tick semantics: [`Enforced::sample`] is step 1 of tick k (θ_k and the torque applied over
//! the previous period); [`Enforced::advance`] is step 4 — it applies the command of tick k
//! over [t_k, t_{k+1}] and returns the sample of tick k+1.

pub mod enforcement;
pub mod simulated;

// The codes and the driver interface, below the plant; re-exported where the plant's users look.
pub use enforcement::Enforced;
pub use rehab_wire::codes::{ControlledStopCause, PlantMode};
pub use rehab_wire::driver::{Driver, DriverCounts, DriverError, Reading, SetupError};
pub use simulated::SimulatedArm;

/// The simulated robot behind the enforcement layer, as every tool runs it.
pub type SimulatedPlant = Enforced<SimulatedArm>;
