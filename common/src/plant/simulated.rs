//! The simulated arm: the two-link dynamics (eq. 10/13/15, corrected per ERRATA) with the
//! virtual patient (eq. 32 or a torque source), integrated by RK4 with the torque held over the
//! period. A [`Driver`]: it reads and applies, and knows nothing of limits or stops.

use super::{Driver, Reading};
use crate::exercise::{Exercise, ExerciseConfig};
use crate::patient::PatientConfig;
use crate::patient::{TooManyWindows, VirtualPatient};
use crate::robot::RobotConfig;
use crate::robot::{rk4_step, sin_cos, ArmState, RobotModel, Trig, Vec2};

/// The simulated arm and its virtual patient (RK4 over each period, the torque held): the
/// embedded default driver.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimulatedArm {
    pub(crate) model: RobotModel,
    pub(crate) patient: VirtualPatient,
    pub(crate) state: ArmState,
    /// sin/cos of the angles of `state`: θ2's for the next step, both for the reading's end
    /// point.
    pub(crate) trig: Trig,
    pub(crate) tick: u64,
    pub(crate) dt: f64,
    pub(crate) substeps: u32,
}

impl SimulatedArm {
    /// The arm at rest at θ(0) = θ_r(0) (PARAMETERS.md), its patient on the exercise, at the
    /// control period `dt` (`crate::assembly::simulated_arm` takes them from a session).
    pub fn new(
        robot: &RobotConfig,
        exercise: &ExerciseConfig,
        patient: &PatientConfig,
        dt: f64,
    ) -> Result<SimulatedArm, TooManyWindows> {
        let model = RobotModel::new(robot);
        let path = Exercise::new(exercise, &model);
        let theta0 = path.reference(0.0).theta_r;
        let state = ArmState {
            theta: theta0,
            theta_dot: Vec2::zeros(),
        };
        let mut patient = VirtualPatient::new(patient, &path, exercise.period_s)?;
        patient.begin_tick(0.0, &state);
        Ok(SimulatedArm {
            model,
            patient,
            state,
            trig: Trig::new(&theta0),
            tick: 0,
            dt,
            substeps: robot.integrator_substeps,
        })
    }

    /// The arm's state now.
    pub fn state(&self) -> ArmState {
        self.state
    }
}

impl SimulatedArm {
    /// The sensors now (the simulation cannot fail to read).
    pub fn reading(&self) -> Reading {
        let t = self.tick as f64 * self.dt;
        Reading {
            theta: self.state.theta,
            theta_dot: self.state.theta_dot,
            tau_h_true: Some(self.patient.torque(t, &self.state)),
            trig: Some(self.trig),
        }
    }

    /// Integrates one period under `tau`.
    pub fn step(&mut self, tau: &Vec2) {
        let t0 = self.tick as f64 * self.dt;
        let h = self.dt / self.substeps as f64;
        let patient = &self.patient;
        for i in 0..self.substeps {
            let sc2 = if i == 0 {
                (self.trig.s2, self.trig.c2)
            } else {
                sin_cos(self.state.theta[1])
            };
            self.state = rk4_step(
                &self.model,
                &self.state,
                sc2,
                t0 + i as f64 * h,
                h,
                tau,
                |t, s| patient.torque(t, s),
            );
        }
        self.tick += 1;
        self.trig = Trig::new(&self.state.theta);
        self.patient
            .begin_tick(self.tick as f64 * self.dt, &self.state);
    }
}

/// The simulated arm is one driver among the others: it never fails and has no e-stop.
impl Driver for SimulatedArm {
    fn read(&mut self) -> Result<Reading, super::DriverError> {
        Ok(self.reading())
    }

    fn apply(&mut self, tau: &Vec2) -> Result<(), super::DriverError> {
        self.step(tau);
        Ok(())
    }

    fn estop_open(&self) -> Option<bool> {
        None
    }
}

impl super::Enforced<SimulatedArm> {
    /// The simulated arm's true state.
    pub fn state(&self) -> ArmState {
        self.driver().state()
    }
}
