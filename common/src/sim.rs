//! The in-process closed-loop simulation of one session, tick by tick, with exactly the tick
//! semantics of ARCHITECTURE.md ("One control tick"):
//!
//! 1. plant: `JointState { k, θ_k, τ_applied(k−1) }`
//! 2. estimator (ESO): `Estimate { k, θ_k, θ̂, θ̂̇, τ̂_h }`
//! 3. controller (HIPC | HAIPC): `TorqueCommand { k, τ_k, … }`
//! 4. plant: applies τ_k over [t_k, t_{k+1}] after its limits.
//!
//! The process group runs the same stages in separate processes; in lockstep mode its samples
//! are bit-identical to these.

use crate::config::{ControllerKind, SessionConfig};
use crate::control::impedance::AccelerationFeedback;
use crate::control::Controller;
use crate::estimator::Eso;
use crate::exercise::ExercisePlan;
use crate::metrics::{MetricsAccumulator, SessionMetrics};
use crate::patient::TooManyWindows;
use crate::plant::{PlantMode, SimulatedPlant};
use crate::robot::RobotModel;
use crate::sensor::AngleNoise;
use crate::teleop::log::TeleopLog;
use rehab_wire::samples::TickRecord;

/// How a study departs from the ideal session: noise on the measured angles, and the
/// controller's and observer's model of the masses off from the plant's.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Perturbation {
    /// Standard deviation of the encoder noise, rad (0: exact).
    pub angle_noise_rad: f64,
    /// Fractional error of every mass and inertia in the controller's and observer's model.
    pub model_error: f64,
    /// Seed of the noise.
    pub seed: u64,
}

/// The in-process simulation: plant, ESO and controller stepped in one loop, the metrics
/// beside them (the reference the process group is bit-identical to in lockstep).
#[derive(Debug, Clone)]
pub struct Simulation {
    /// The simulated arm with its virtual patient.
    pub plant: SimulatedPlant,
    /// The ESO.
    pub estimator: Eso,
    /// The controller.
    pub controller: Controller,
    /// The encoders' noise, if any (between the plant and the estimator).
    pub noise: Option<AngleNoise>,
    pub(crate) metrics: MetricsAccumulator,
    pub(crate) dt: f64,
    pub(crate) ticks: u64,
    /// End the run at the first protective stop (tuning uses this to save time).
    pub stop_at_protective_stop: bool,
    /// A remote operator's command log, fed to the controller tick by tick, and how far.
    pub(crate) teleop_log: Option<(TeleopLog, usize)>,
}

impl Simulation {
    /// A simulation of the session with this controller.
    pub fn new(cfg: &SessionConfig, kind: ControllerKind) -> Result<Simulation, TooManyWindows> {
        Simulation::with_feedback(cfg, kind, AccelerationFeedback::NominalModel)
    }

    /// As [`Simulation::new`], choosing HIPC's acceleration feedback (tests only need this).
    pub fn with_feedback(
        cfg: &SessionConfig,
        kind: ControllerKind,
        feedback: AccelerationFeedback,
    ) -> Result<Simulation, TooManyWindows> {
        let plan = crate::assembly::exercise_plan(cfg);
        Simulation::with_plan(cfg, kind, feedback, plan)
    }

    /// As [`Simulation::with_feedback`] with an exercise plan already built (tuning shares one
    /// across all candidates).
    pub fn with_plan(
        cfg: &SessionConfig,
        kind: ControllerKind,
        feedback: AccelerationFeedback,
        plan: ExercisePlan,
    ) -> Result<Simulation, TooManyWindows> {
        Ok(Simulation {
            plant: crate::assembly::simulated_plant(cfg)?,
            estimator: crate::assembly::eso(cfg),
            controller: crate::assembly::controller_with_plan(cfg, kind, feedback, plan),
            noise: None,
            metrics: MetricsAccumulator::new(RobotModel::new(&cfg.robot), cfg.control_period_s),
            dt: cfg.control_period_s,
            ticks: cfg.ticks(),
            stop_at_protective_stop: false,
            teleop_log: None,
        })
    }

    /// The session guided by a remote operator's command log (the controller as its process
    /// runs it: open to remote guidance where the robot allows it), each input taken before
    /// the tick it names, as the controller process takes it in lockstep.
    pub fn with_teleop_log(
        cfg: &SessionConfig,
        kind: ControllerKind,
        log: TeleopLog,
    ) -> Result<Simulation, TooManyWindows> {
        let mut sim = Simulation::new(cfg, kind)?;
        sim.controller = crate::assembly::guided_controller(cfg, kind);
        sim.teleop_log = Some((log, 0));
        Ok(sim)
    }

    /// The controller (its teleop stage's counts, after a run).
    pub fn controller(&self) -> &Controller {
        &self.controller
    }

    /// Feeds the log's inputs due before tick `tick`.
    fn feed_teleop(&mut self, tick: u64) {
        let Some((log, next)) = self.teleop_log.as_mut() else {
            return;
        };
        while let Some((t, input)) = log.entries.get(*next) {
            if *t > tick {
                break;
            }
            self.controller.receive_teleop(input, tick);
            *next += 1;
        }
    }

    /// The session with a [`Perturbation`]: the plant is `cfg`'s robot; the estimator and the
    /// controller model it with the mass error, and see its angles through the noise. With no
    /// perturbation this is [`Simulation::new`], bit for bit.
    pub fn perturbed(
        cfg: &SessionConfig,
        kind: ControllerKind,
        p: &Perturbation,
    ) -> Result<Simulation, TooManyWindows> {
        let plan = crate::assembly::exercise_plan(cfg);
        Simulation::perturbed_with_plan(cfg, kind, p, plan)
    }

    /// As [`Simulation::perturbed`] with the exercise plan already built (a study shares one
    /// across its points). The plan must be of `cfg`'s exercise, link lengths and period: the
    /// references depend on nothing else (not on the masses a model error changes), so the
    /// result is [`Simulation::perturbed`]'s, bit for bit.
    pub fn perturbed_with_plan(
        cfg: &SessionConfig,
        kind: ControllerKind,
        p: &Perturbation,
        plan: ExercisePlan,
    ) -> Result<Simulation, TooManyWindows> {
        let mut model_cfg = cfg.clone();
        model_cfg.robot = cfg.robot.with_mass_error(p.model_error);
        let mut sim =
            Simulation::with_plan(&model_cfg, kind, AccelerationFeedback::NominalModel, plan)?;
        sim.plant = crate::assembly::simulated_plant(cfg)?;
        sim.metrics = MetricsAccumulator::new(RobotModel::new(&cfg.robot), cfg.control_period_s);
        sim.noise = AngleNoise::new(p.angle_noise_rad, p.seed);
        Ok(sim)
    }

    /// Ticks run so far.
    pub fn ticks(&self) -> u64 {
        self.ticks
    }

    /// Runs the whole session, calling `on_tick` with every tick's samples. No allocation,
    /// no clock and no I/O happen in here beyond what `on_tick` does.
    pub fn run(&mut self, mut on_tick: impl FnMut(&TickRecord)) -> SessionMetrics {
        self.run_observed(|record, _| on_tick(record))
    }

    /// As [`Simulation::run`], `on_tick` also seeing the metrics with the tick added (what
    /// they computed for it, e.g. [`MetricsAccumulator::endpoint_desired`], need not be
    /// computed again).
    pub fn run_observed(
        &mut self,
        mut on_tick: impl FnMut(&TickRecord, &MetricsAccumulator),
    ) -> SessionMetrics {
        let dt = self.dt;
        // One record, its samples written in place tick after tick.
        let mut record = TickRecord {
            joint_state: self.plant.sample(),
            ..TickRecord::default()
        };
        for _ in 0..self.ticks {
            record.estimate = match self.noise.as_mut() {
                Some(noise) => self
                    .estimator
                    .step_sample(&noise.step(&record.joint_state), dt),
                None => self.estimator.step_sample(&record.joint_state, dt),
            };
            if self.teleop_log.is_some() {
                self.feed_teleop(record.estimate.tick);
            }
            record.command = self.controller.step_sample(&record.estimate, dt);
            self.metrics.step(&record);
            on_tick(&record, &self.metrics);
            record.joint_state = self.plant.advance(Some(&record.command));
            if self.stop_at_protective_stop
                && matches!(self.plant.mode(), PlantMode::ProtectiveStop(_))
            {
                self.metrics.step(&record);
                break;
            }
        }
        self.metrics.summary()
    }
}
