//! The plant side of the loop: the simulated arm with its virtual patient, and the safety
//! enforcement every driver applies (the plant owns the safe state, ARCHITECTURE.md).
//!
//! Tick semantics: [`SimulatedPlant::sample`] is step 1 of tick k (θ_k and the torque applied
//! over the previous period); [`SimulatedPlant::advance`] is step 4 — it applies the command
//! of tick k over [t_k, t_{k+1}] (RK4, torque held) and returns the sample of tick k+1.
//!
//! Enforcement: the torque is clamped to the torque and rate limits again (counted in the
//! sample's flags); a non-finite command, a controller fault, a joint over the speed limit, the
//! end point outside the workspace or a command missing beyond the hold time enter a
//! **protective stop** — zero motor torque plus joint damping — which is latched.

use crate::config::SessionConfig;
use crate::patient::{TooManyWindows, VirtualPatient};
use crate::robot::{rk4_step, ArmState, RobotModel, Trig, Vec2};
use crate::safety::{CommandWatchdog, Limits, StopReason, WatchdogVerdict};
use crate::samples::{a, v, JointState, TorqueCommand, PLANT_PROTECTIVE_STOP, PLANT_RUNNING};

/// What the plant process needs from the robot: the simulated arm, or real hardware behind
/// the same contract (read encoders, write motor torques, report the e-stop circuit). The
/// service owns the timing; the driver owns the safe state.
pub trait Driver {
    /// Step 1 of the current tick: the reading (encoders) and the torque applied since.
    fn sample(&self) -> JointState;
    /// Step 4: applies the command of the current tick (`None`: it did not arrive in time —
    /// the deadline policy decides), and returns the next tick's sample.
    fn advance(&mut self, command: Option<&TorqueCommand>) -> JointState;
    /// Enters protective stop (latched).
    fn protective_stop(&mut self, reason: StopReason);
    fn mode(&self) -> PlantMode;
    /// The hardware emergency-stop circuit: `Some(true)` when open, `None` when the hardware
    /// has none (the simulation).
    fn estop_open(&self) -> Option<bool>;
}

impl Driver for SimulatedPlant {
    fn sample(&self) -> JointState {
        SimulatedPlant::sample(self)
    }
    fn advance(&mut self, command: Option<&TorqueCommand>) -> JointState {
        SimulatedPlant::advance(self, command)
    }
    fn protective_stop(&mut self, reason: StopReason) {
        SimulatedPlant::protective_stop(self, reason)
    }
    fn mode(&self) -> PlantMode {
        SimulatedPlant::mode(self)
    }
    fn estop_open(&self) -> Option<bool> {
        None
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PlantMode {
    Running,
    ProtectiveStop(StopReason),
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimulatedPlant {
    model: RobotModel,
    patient: VirtualPatient,
    limits: Limits,
    state: ArmState,
    /// sin/cos of θ2 of `state`, from the end-point computation, for the next step.
    sc2: (f64, f64),
    endpoint: Vec2,
    tick: u64,
    dt: f64,
    substeps: u32,
    applied: Vec2,
    limit_flags: u8,
    held: bool,
    mode: PlantMode,
    watchdog: CommandWatchdog,
}

impl SimulatedPlant {
    /// The arm at rest at θ(0) = θ_r(0) (PARAMETERS.md).
    pub fn new(cfg: &SessionConfig) -> Result<SimulatedPlant, TooManyWindows> {
        let model = RobotModel::new(&cfg.robot);
        let exercise = crate::exercise::Exercise::new(&cfg.exercise, &model);
        let theta0 = exercise.reference(0.0).theta_r;
        let mut plant = SimulatedPlant {
            model,
            patient: VirtualPatient::new(&cfg.patient)?,
            limits: Limits::new(&cfg.limits),
            state: ArmState {
                theta: theta0,
                theta_dot: Vec2::zeros(),
            },
            sc2: theta0[1].sin_cos(),
            endpoint: model.forward(&theta0),
            tick: 0,
            dt: cfg.control_period_s,
            substeps: cfg.robot.integrator_substeps,
            applied: Vec2::zeros(),
            limit_flags: 0,
            held: false,
            mode: PlantMode::Running,
            watchdog: CommandWatchdog::new(cfg.limits.command_hold_time_s, cfg.control_period_s),
        };
        plant.patient.begin_tick(0.0, &plant.state);
        Ok(plant)
    }

    pub fn mode(&self) -> PlantMode {
        self.mode
    }

    pub fn state(&self) -> ArmState {
        self.state
    }

    pub fn tick(&self) -> u64 {
        self.tick
    }

    pub fn watchdog(&self) -> &CommandWatchdog {
        &self.watchdog
    }

    /// Enters protective stop (latched: the first reason stays).
    pub fn protective_stop(&mut self, reason: StopReason) {
        if self.mode == PlantMode::Running {
            self.mode = PlantMode::ProtectiveStop(reason);
        }
    }

    /// Step 1 of the current tick.
    pub fn sample(&self) -> JointState {
        let t = self.tick as f64 * self.dt;
        let tau_h = self.patient.torque(t, &self.state);
        let (plant_mode, (stop_code, stop_detail)) = match self.mode {
            PlantMode::Running => (PLANT_RUNNING, (0, 0)),
            PlantMode::ProtectiveStop(r) => (PLANT_PROTECTIVE_STOP, r.encode()),
        };
        JointState {
            tick: self.tick,
            timestamp_ns: 0,
            theta: a(&self.state.theta),
            theta_dot: a(&self.state.theta_dot),
            tau_applied_prev: a(&self.applied),
            endpoint: a(&self.endpoint),
            tau_h_true: a(&tau_h),
            truth_valid: 1,
            plant_mode,
            stop_code,
            stop_detail,
            limit_flags: self.limit_flags,
            held_command: self.held as u8,
            _reserved: [0; 2],
            command_latency_ns: 0,
        }
    }

    /// Step 4: applies the command for the current tick (or `None`: it did not arrive in time),
    /// integrates one period and returns the next tick's sample.
    pub fn advance(&mut self, command: Option<&TorqueCommand>) -> JointState {
        let verdict = self.watchdog.on_tick(command.map(|c| v(c.tau)));
        self.held = matches!(verdict, WatchdogVerdict::Held(_));
        if let Some(c) = command {
            if c.fault != 0 {
                self.protective_stop(StopReason::ControllerFault { fault: c.fault });
            }
        }
        let wanted = match verdict {
            WatchdogVerdict::Fresh(tau) | WatchdogVerdict::Held(tau) => {
                match (0..2).find(|&j| !tau[j].is_finite()) {
                    Some(j) => {
                        self.protective_stop(StopReason::NonFiniteCommand { joint: j as u8 });
                        Vec2::zeros()
                    }
                    None => tau,
                }
            }
            WatchdogVerdict::Expired => {
                self.protective_stop(StopReason::CommandTimeout);
                Vec2::zeros()
            }
        };
        let (tau, flags) = match self.mode {
            PlantMode::Running => self.limits.shape(&wanted, &self.applied, self.dt),
            PlantMode::ProtectiveStop(_) => (
                self.limits.stop_torque(&self.state.theta_dot),
                Default::default(),
            ),
        };
        self.limit_flags = flags.0;
        self.applied = tau;

        let t0 = self.tick as f64 * self.dt;
        let h = self.dt / self.substeps as f64;
        let before = self.state;
        let patient = &self.patient;
        for i in 0..self.substeps {
            let sc2 = if i == 0 {
                self.sc2
            } else {
                self.state.theta[1].sin_cos()
            };
            self.state = rk4_step(
                &self.model,
                &self.state,
                sc2,
                t0 + i as f64 * h,
                h,
                &tau,
                |t, s| patient.torque(t, s),
            );
        }
        self.tick += 1;
        let trig = Trig::new(&self.state.theta);
        self.sc2 = (trig.s2, trig.c2);
        self.endpoint = self.model.forward_trig(&trig);
        if let Some(reason) =
            self.limits
                .check_state(&self.endpoint, &self.state.theta, &self.state.theta_dot)
        {
            self.protective_stop(reason);
            if reason == StopReason::NonFiniteState {
                // Never publish NaN: report the arm where it last was finite.
                self.state = ArmState {
                    theta: before.theta,
                    theta_dot: Vec2::zeros(),
                };
                self.endpoint = self.model.forward(&before.theta);
                self.sc2 = before.theta[1].sin_cos();
            }
        }
        self.patient
            .begin_tick(self.tick as f64 * self.dt, &self.state);
        self.sample()
    }
}
