//! The estimator and the controller as their processes run them, sample in and sample out:
//! the process relays wire these to shared memory (`rehab_ipc::stage::relay`), and replay
//! (`rehab_recording::replay`) feeds them a recording's inputs — one definition, so that a
//! replay reproduces exactly what ran. `null` stages do no work (the transport's floor).

use crate::config::{ControllerKind, SessionConfig};
use crate::control::Controller;
use crate::estimator::Eso;
use crate::safety::{ControllerFault, EstimatorFault, SequenceFault};
use crate::teleop::sample::TeleopSample;
use crate::teleop::Verdict;
use rehab_wire::samples::{Estimate, JointState, TorqueCommand};

/// JointState k in, Estimate k out (the ESO, eqs. 25–28 corrected).
pub struct EstimatorStage {
    eso: Eso,
    dt: f64,
    null: bool,
}

impl EstimatorStage {
    /// The ESO of the session (`null`: a stage that does no work).
    pub fn new(cfg: &SessionConfig, null: bool) -> EstimatorStage {
        EstimatorStage {
            eso: crate::assembly::eso(cfg),
            dt: cfg.control_period_s,
            null,
        }
    }

    /// Estimate k for JointState k.
    pub fn step(&mut self, js: &JointState) -> Estimate {
        if self.null {
            return Estimate {
                tick: js.tick,
                theta: js.theta,
                ..Estimate::default()
            };
        }
        self.eso.step_sample(js, self.dt)
    }

    /// The fault estimate for the tick expected when the input broke sequence.
    pub fn out_of_sequence(&mut self, tick: u64, fault: SequenceFault) -> Estimate {
        Estimate {
            tick,
            fault: EstimatorFault::JointStateOutOfSequence(fault).code(),
            ..Estimate::default()
        }
    }
}

/// Estimate k in, TorqueCommand k out (HAIPC or HIPC).
pub struct ControllerStage {
    controller: Controller,
    dt: f64,
    null: bool,
}

impl ControllerStage {
    /// The session's controller of this kind, open to remote guidance where the robot allows
    /// it (`null`: a stage that does no work).
    pub fn new(cfg: &SessionConfig, kind: ControllerKind, null: bool) -> ControllerStage {
        ControllerStage {
            controller: crate::assembly::guided_controller(cfg, kind),
            dt: cfg.control_period_s,
            null,
        }
    }

    /// TorqueCommand k for Estimate k.
    pub fn step(&mut self, est: &Estimate) -> TorqueCommand {
        if self.null {
            return TorqueCommand {
                tick: est.tick,
                ..TorqueCommand::default()
            };
        }
        self.controller.step_sample(est, self.dt)
    }

    /// An operator's input (from the supervisor) before tick `tick` is stepped.
    pub fn receive_teleop(&mut self, sample: &TeleopSample, tick: u64) -> Verdict {
        self.controller
            .receive_teleop(&crate::teleop::sample::from_sample(sample), tick)
    }

    /// The teleop stage's counts and arbiter, where it has one.
    pub fn teleop(&self) -> Option<&crate::teleop::Teleop> {
        self.controller.teleop()
    }

    /// The fault command for the tick expected when the input broke sequence.
    pub fn out_of_sequence(&mut self, tick: u64, fault: SequenceFault) -> TorqueCommand {
        self.controller
            .fault_command(tick, ControllerFault::EstimateOutOfSequence(fault))
    }
}
