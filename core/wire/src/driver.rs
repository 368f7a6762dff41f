//! The driver interface (ros2_control's hardware interface, in this project's terms): what a
//! driver reads at a tick boundary ([`Reading`]), how its period or its setup fails
//! ([`DriverError`], [`SetupError`]), what it counts, and the [`Driver`] lifecycle itself. The
//! simulated arm and the CiA 402 drives implement it; the plant's enforcement layer
//! (`plant::Enforced`) wraps any of them with the safety, once.

pub use crate::codes::DriverError;
use crate::math::{Trig, Vec2};

/// What a driver reads at a tick boundary.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reading {
    /// Joint angles θ_k (encoders), rad.
    pub theta: Vec2,
    /// Joint velocity as the driver knows it, rad/s.
    pub theta_dot: Vec2,
    /// The patient's true torque where the driver knows it (the simulation), N·m.
    pub tau_h_true: Option<Vec2>,
    /// The sines and cosines of `theta`, where the driver computed them anyway (the simulated
    /// arm, for its integrator's next step); the enforcement layer then takes the end point
    /// from them instead of computing them again. `None` from hardware.
    pub trig: Option<Trig>,
}

/// Why a driver could not bring its hardware up or down (configure, activate, deactivate):
/// nothing was enabled. The message names the node, the object and what was found.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SetupError(pub String);

impl std::fmt::Display for SetupError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for SetupError {}

/// What a driver saw go wrong without stopping, since the start.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DriverCounts {
    /// Feedback frames that did not come in their period: the last reading was held.
    pub lost_feedback: u32,
    /// Frames received malformed, unknown or too late: counted, never trusted.
    pub bad_frames: u32,
}

/// The robot's I/O, and nothing else: `rehab_common::plant::Enforced` does the safety for every driver.
///
/// A lifecycle, as ros2_control's hardware interfaces have: [`Driver::configure`] (is the
/// hardware the one configured?), [`Driver::activate`] (arm the drive's own watchdog,
/// enable), then per period [`Driver::apply`] and [`Driver::read`], [`Driver::hold`] while the
/// tick clock stands still, and [`Driver::deactivate`] (the controlled stop's end: disable).
///
/// **The contract of a hardware driver.** `activate` arms the drive's own command watchdog
/// with a timeout no longer than the session's hold time (`command_hold_time_s`), and every
/// `apply` and `hold` feeds it; a drive whose watchdog expires removes motor torque on its
/// own. So a plant process that dies, is stopped or is starved of CPU means no torque within
/// the watchdog's time, whatever the software does (the CiA 402 driver: the heartbeat
/// consumer 0x1016 and 0x6007; proven by the tests that kill the plant). The simulated arm has
/// no drive to arm.
pub trait Driver {
    /// Checks the hardware is the one configured and brings it to a known, disabled state.
    fn configure(&mut self) -> Result<(), SetupError> {
        Ok(())
    }
    /// Arms the drive's watchdog and enables it: commands flow only after this.
    fn activate(&mut self) -> Result<(), SetupError> {
        Ok(())
    }
    /// The sensors at the current tick boundary.
    fn read(&mut self) -> Result<Reading, DriverError>;
    /// Applies `tau` (already checked and limited) over the next period: hardware writes the
    /// motor torques; the simulation integrates one period.
    fn apply(&mut self, tau: &Vec2) -> Result<(), DriverError>;
    /// The emergency-stop circuit: `Some(true)` when open, `None` when there is none.
    fn estop_open(&self) -> Option<bool>;
    /// Holds the posture while the tick clock stands still (before the start, paused): called
    /// once a period; hardware keeps its drives' watchdogs fed with the halt bit set; the
    /// simulation's time simply stands still.
    fn hold(&mut self) -> Result<(), DriverError> {
        Ok(())
    }
    /// Called on every pass while a tick waits for its command (lockstep waits up to the
    /// hold time): keeps the drives' watchdogs fed without advancing the tick — a hardware
    /// driver sends its heartbeat and, after a few silent periods, a halted cycle.
    fn keep_alive(&mut self) -> Result<(), DriverError> {
        Ok(())
    }
    /// Disables the drives (after the controlled stop, or at exit).
    fn deactivate(&mut self) -> Result<(), SetupError> {
        Ok(())
    }
    /// What the driver saw go wrong without stopping, since the start.
    fn counts(&self) -> DriverCounts {
        DriverCounts::default()
    }
}

impl<D: Driver + ?Sized> Driver for Box<D> {
    fn configure(&mut self) -> Result<(), SetupError> {
        (**self).configure()
    }
    fn activate(&mut self) -> Result<(), SetupError> {
        (**self).activate()
    }
    fn read(&mut self) -> Result<Reading, DriverError> {
        (**self).read()
    }
    fn apply(&mut self, tau: &Vec2) -> Result<(), DriverError> {
        (**self).apply(tau)
    }
    fn estop_open(&self) -> Option<bool> {
        (**self).estop_open()
    }
    fn hold(&mut self) -> Result<(), DriverError> {
        (**self).hold()
    }
    fn keep_alive(&mut self) -> Result<(), DriverError> {
        (**self).keep_alive()
    }
    fn deactivate(&mut self) -> Result<(), SetupError> {
        (**self).deactivate()
    }
    fn counts(&self) -> DriverCounts {
        (**self).counts()
    }
}
