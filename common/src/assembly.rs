//! A session's stages built from its config, in one place on top of them: the exercise plan,
//! the ESO, the controller, the simulated arm and the enforcement layer around any driver. Each
//! stage's own constructor takes only its parts (its section, the robot, the period); this
//! module reads them from a [`SessionConfig`], as every process, the simulation and the studies
//! build them.

use crate::config::{ControllerKind, SessionConfig};
use crate::control::entry::LawContext;
use crate::control::law::AccelerationFeedback;
use crate::control::Controller;
use crate::estimator::Eso;
use crate::exercise::{Exercise, ExercisePlan};
use crate::patient::TooManyWindows;
use crate::plant::{Enforced, SimulatedArm, SimulatedPlant};
use crate::robot::RobotModel;
use crate::teleop::Teleop;
use rehab_wire::driver::Driver;

/// The plan of a session: its exercise on its arm at its control period.
pub fn exercise_plan(cfg: &SessionConfig) -> ExercisePlan {
    let model = RobotModel::new(&cfg.robot);
    ExercisePlan::new(Exercise::new(&cfg.exercise, &model), cfg.control_period_s)
}

/// The session's ESO (the estimator process's stage).
pub fn eso(cfg: &SessionConfig) -> Eso {
    let c = &cfg.controllers;
    Eso::of_config(
        &c.eso,
        &cfg.robot,
        c.pd.kp_nm_per_rad,
        c.nominal_posture_rad,
    )
}

/// The session's controller of this kind.
pub fn controller(cfg: &SessionConfig, kind: ControllerKind) -> Controller {
    controller_with_feedback(cfg, kind, AccelerationFeedback::NominalModel)
}

/// As [`controller`], choosing HIPC's acceleration feedback (tests only need this).
pub fn controller_with_feedback(
    cfg: &SessionConfig,
    kind: ControllerKind,
    feedback: AccelerationFeedback,
) -> Controller {
    controller_with_plan(cfg, kind, feedback, exercise_plan(cfg))
}

/// As [`controller_with_feedback`] with an exercise plan already built (shared by clones).
pub fn controller_with_plan(
    cfg: &SessionConfig,
    kind: ControllerKind,
    feedback: AccelerationFeedback,
    plan: ExercisePlan,
) -> Controller {
    let ctx = LawContext {
        controllers: &cfg.controllers,
        robot: &cfg.robot,
        control_period_s: cfg.control_period_s,
        plan: &plan,
        feedback,
    };
    Controller::build(kind, &ctx, &cfg.limits)
}

/// The session's teleop stage, where its robot allows remote guidance (the config's load
/// checked that the stage builds).
pub fn teleop(cfg: &SessionConfig, plan: &ExercisePlan) -> Option<Teleop> {
    let t = &cfg.robot_pc.teleop;
    if !t.remote_guidance_allowed {
        return None;
    }
    let model = RobotModel::new(&cfg.robot);
    Teleop::new(t, &cfg.limits, &model, plan, cfg.control_period_s).ok()
}

/// The controller process's controller: the session's, its reference open to remote guidance
/// where the robot allows it.
pub fn guided_controller(cfg: &SessionConfig, kind: ControllerKind) -> Controller {
    let plan = exercise_plan(cfg);
    let guidance = teleop(cfg, &plan);
    let c = controller_with_plan(cfg, kind, AccelerationFeedback::NominalModel, plan);
    match guidance {
        Some(t) => c.with_teleop(t),
        None => c,
    }
}

/// The session's simulated arm and virtual patient, at rest at θ_r(0).
pub fn simulated_arm(cfg: &SessionConfig) -> Result<SimulatedArm, TooManyWindows> {
    SimulatedArm::new(
        &cfg.robot,
        &cfg.exercise,
        &cfg.patient,
        cfg.control_period_s,
    )
}

/// A (configured) driver behind the enforcement layer, with the session's limits and hold time.
pub fn enforced<D: Driver>(driver: D, cfg: &SessionConfig) -> Enforced<D> {
    Enforced::wrap(driver, &cfg.robot, &cfg.limits, cfg.control_period_s)
}

/// The session's simulated robot behind the enforcement layer, as every tool runs it.
pub fn simulated_plant(cfg: &SessionConfig) -> Result<SimulatedPlant, TooManyWindows> {
    Ok(enforced(simulated_arm(cfg)?, cfg))
}
