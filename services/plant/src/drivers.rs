//! The drivers the plant process runs behind `rehab_common::plant::Driver`: the simulated robot
//! (the embedded default) and the transport's floor for `rehab bench loop`. A hardware driver
//! would be a third, bringing only its I/O.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use rehab_common::plant::{Driver, PlantMode, SimulatedPlant};
use rehab_common::safety::StopReason;
use rehab_common::samples::{JointState, TorqueCommand, PLANT_PROTECTIVE_STOP};

/// The transport's floor for `rehab bench loop`: ticks, no physics.
#[derive(Debug)]
pub struct NullDriver {
    tick: u64,
    mode: PlantMode,
    held: bool,
}

impl NullDriver {
    pub fn new() -> NullDriver {
        NullDriver {
            tick: 0,
            mode: PlantMode::Running,
            held: false,
        }
    }
}

impl Driver for NullDriver {
    fn sample(&self) -> JointState {
        let (plant_mode, (stop_code, stop_detail)) = match self.mode {
            PlantMode::Running => (0, (0, 0)),
            PlantMode::ProtectiveStop(r) => (PLANT_PROTECTIVE_STOP, r.encode()),
        };
        JointState {
            tick: self.tick,
            plant_mode,
            stop_code,
            stop_detail,
            held_command: self.held as u8,
            ..JointState::default()
        }
    }
    fn advance(&mut self, command: Option<&TorqueCommand>) -> JointState {
        self.held = command.is_none();
        self.tick += 1;
        self.sample()
    }
    fn protective_stop(&mut self, reason: StopReason) {
        if self.mode == PlantMode::Running {
            self.mode = PlantMode::ProtectiveStop(reason);
        }
    }
    fn mode(&self) -> PlantMode {
        self.mode
    }
    fn estop_open(&self) -> Option<bool> {
        None
    }
}

/// The simulated robot with an emergency-stop circuit: SIGUSR1 to this process opens it (a
/// trainer's e-stop button, latched like a real one: the arm stays stopped until the process
/// ends). The plant checks it every pass, as it would read a hardware circuit.
pub struct SimulatedRobot {
    pub plant: SimulatedPlant,
    pub estop_open: Arc<AtomicBool>,
}

impl Driver for SimulatedRobot {
    fn sample(&self) -> JointState {
        self.plant.sample()
    }
    fn advance(&mut self, command: Option<&TorqueCommand>) -> JointState {
        self.plant.advance(command)
    }
    fn protective_stop(&mut self, reason: StopReason) {
        self.plant.protective_stop(reason)
    }
    fn mode(&self) -> PlantMode {
        self.plant.mode()
    }
    fn estop_open(&self) -> Option<bool> {
        Some(self.estop_open.load(Ordering::Relaxed))
    }
}
