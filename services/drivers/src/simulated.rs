//! The simulated robot and the transport's floor.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use rehab_common::plant::{Driver, DriverError, Reading, SimulatedArm};
use rehab_common::robot::Vec2;

/// The transport's floor for `rehab bench loop`: a still arm at one posture, no physics.
#[derive(Debug)]
pub struct NullDriver {
    theta: Vec2,
}

impl NullDriver {
    /// A driver that holds the arm at `theta` and applies nothing.
    pub fn new(theta: Vec2) -> NullDriver {
        NullDriver { theta }
    }
}

impl Driver for NullDriver {
    fn read(&mut self) -> Result<Reading, DriverError> {
        Ok(Reading {
            theta: self.theta,
            theta_dot: Vec2::zeros(),
            tau_h_true: None,
            trig: None,
        })
    }
    fn apply(&mut self, _tau: &Vec2) -> Result<(), DriverError> {
        Ok(())
    }
    fn estop_open(&self) -> Option<bool> {
        None
    }
}

/// The simulated robot with an emergency-stop circuit: SIGUSR1 to the plant process opens it
/// (a trainer's e-stop button, latched like a real one: the arm stays stopped until the
/// process ends). The plant checks it every pass, as it would read a hardware circuit.
pub struct SimulatedRobot {
    /// The simulated arm and its virtual patient.
    pub arm: SimulatedArm,
    /// The e-stop circuit: set (latched) when it opens.
    pub estop_open: Arc<AtomicBool>,
}

impl Driver for SimulatedRobot {
    fn read(&mut self) -> Result<Reading, DriverError> {
        Ok(self.arm.reading())
    }
    fn apply(&mut self, tau: &Vec2) -> Result<(), DriverError> {
        self.arm.step(tau);
        Ok(())
    }
    fn estop_open(&self) -> Option<bool> {
        Some(self.estop_open.load(Ordering::Relaxed))
    }
}
