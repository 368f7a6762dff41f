//! The enforcement layer every driver runs behind (ARCHITECTURE.md, "Safety"; STYLE.md: the
//! libfranka contract). Per tick, in order:
//!
//! 1. the e-stop circuit: open → protective stop;
//! 2. the command, while running: a fault code, a non-finite torque, a torque beyond the limit
//!    (the controller shapes within it, so more is a broken controller, never saturation), or
//!    any other field non-finite or implausible ([`rehab_wire::samples::Sample::first_corrupt_field`])
//!    → protective stop; a missing command is held for the hold time, then expires → stop;
//! 3. the torque: running — the torque and rate limits against the last applied torque;
//!    controlled stop — a ramp to zero within the rate limit, then the damped hold (still
//!    rate-limited); protective stop — joint damping at once;
//! 4. the driver applies it; the new reading is checked (finite, joint speed, workspace), and a
//!    non-finite reading is never published: the last finite one stands, at rest.
//!
//! A protective stop is latched (the first reason stays) and overrides a controlled stop; a
//! controlled stop never returns to running.

use super::{ControlledStopCause, Driver, DriverCounts, PlantMode, Reading, SetupError};
use crate::robot::RobotConfig;
use crate::robot::{RobotModel, Vec2};
use crate::safety::LimitsConfig;
use crate::safety::{CommandWatchdog, Limits, StopReason, WatchdogVerdict};
use rehab_wire::samples::{
    a, v, JointState, Sample, TorqueCommand, PLANT_CONTROLLED_STOP, PLANT_HOLDING,
    PLANT_PROTECTIVE_STOP, PLANT_RUNNING,
};

/// Relative slack on the torque-limit check of a command: the controller's shaping and the
/// plant's compare the same f64 limit, so only rounding can differ.
pub(crate) const TORQUE_LIMIT_SLACK: f64 = 1e-9;

/// p(θ) of a reading: from the driver's sines and cosines of θ where it gave them.
fn endpoint(model: &RobotModel, r: &Reading) -> Vec2 {
    match &r.trig {
        Some(t) => model.forward_trig(t),
        None => model.forward(&r.theta),
    }
}

/// A driver behind the enforcement layer: the plant every driver is (the module doc has the
/// checks, in order).
#[derive(Debug, Clone)]
pub struct Enforced<D> {
    pub(crate) driver: D,
    pub(crate) model: RobotModel,
    pub(crate) limits: Limits,
    pub(crate) watchdog: CommandWatchdog,
    pub(crate) dt: f64,
    pub(crate) tick: u64,
    /// The reading published for the current tick (always finite).
    pub(crate) reading: Reading,
    pub(crate) endpoint: Vec2,
    pub(crate) applied: Vec2,
    pub(crate) limit_flags: u8,
    pub(crate) held: bool,
    pub(crate) mode: PlantMode,
}

impl<D: Driver> Enforced<D> {
    /// Wraps a (configured) driver with the limits and their hold time, at the control period
    /// `dt` (`crate::assembly::enforced` takes them from a session). A driver that cannot give
    /// its first reading starts in protective stop, at rest at zero.
    pub fn wrap(mut driver: D, robot: &RobotConfig, limits: &LimitsConfig, dt: f64) -> Enforced<D> {
        let model = RobotModel::new(robot);
        let first = driver.read();
        let reading = first.unwrap_or(Reading {
            theta: Vec2::zeros(),
            theta_dot: Vec2::zeros(),
            tau_h_true: None,
            trig: None,
        });
        let mut plant = Enforced {
            endpoint: endpoint(&model, &reading),
            reading,
            driver,
            model,
            limits: Limits::new(limits),
            watchdog: CommandWatchdog::new(limits.command_hold_time_s, dt),
            dt,
            tick: 0,
            applied: Vec2::zeros(),
            limit_flags: 0,
            held: false,
            mode: PlantMode::Running,
        };
        if let Err(e) = first {
            plant.protective_stop(e.stop_reason());
        }
        plant
    }

    /// The driver inside.
    pub fn driver(&self) -> &D {
        &self.driver
    }

    /// What the driver counted going wrong without a stop.
    pub fn driver_counts(&self) -> DriverCounts {
        self.driver.counts()
    }

    /// Before the start: the driver arms its drives' watchdog and enables them.
    pub fn activate(&mut self) -> Result<(), SetupError> {
        self.driver.activate()
    }

    /// The end of the session: the driver disables its drives.
    pub fn deactivate(&mut self) -> Result<(), SetupError> {
        self.driver.deactivate()
    }

    /// What the plant is doing with the commands.
    pub fn mode(&self) -> PlantMode {
        self.mode
    }

    /// The current tick k.
    pub fn tick(&self) -> u64 {
        self.tick
    }

    /// The reading published for the current tick (always finite).
    pub fn reading(&self) -> Reading {
        self.reading
    }

    /// The torque applied over the last period.
    pub fn applied(&self) -> Vec2 {
        self.applied
    }

    /// The command watchdog (the deadline policy's hold).
    pub fn watchdog(&self) -> &CommandWatchdog {
        &self.watchdog
    }

    /// Enters protective stop (latched: the first reason stays; it overrides a controlled stop).
    pub fn protective_stop(&mut self, reason: StopReason) {
        if self.mode.protective_stop().is_none() {
            self.mode = PlantMode::ProtectiveStop(reason);
        }
    }

    /// Begins a controlled stop (nothing changes if the plant is already stopping or stopped).
    pub fn controlled_stop(&mut self, cause: ControlledStopCause) {
        if self.mode.is_running() {
            self.mode = PlantMode::ControlledStop {
                cause,
                settled: false,
            };
        }
    }

    /// Reads the e-stop circuit: open → protective stop. Returns whether the plant is in
    /// protective stop. The plant process calls it in every phase.
    pub fn poll_estop(&mut self) -> bool {
        if self.driver.estop_open() == Some(true) {
            self.protective_stop(StopReason::HardwareEstop);
        }
        self.mode.protective_stop().is_some()
    }

    /// Pause, or before the start: the driver holds; the tick clock stands still. Called once
    /// a period (a hardware driver feeds its drives' watchdogs); a driver error is a
    /// protective stop.
    pub fn hold(&mut self) {
        if let Err(e) = self.driver.hold() {
            self.protective_stop(e.stop_reason());
        }
    }

    /// While a tick waits for its command: the driver keeps its drives' watchdogs fed; a
    /// driver error is a protective stop.
    pub fn keep_alive(&mut self) {
        if let Err(e) = self.driver.keep_alive() {
            self.protective_stop(e.stop_reason());
        }
    }

    /// Step 1 of the current tick.
    pub fn sample(&self) -> JointState {
        let (plant_mode, (stop_code, stop_detail, stop_word)) = match self.mode {
            PlantMode::Running => (PLANT_RUNNING, (0, 0, 0)),
            PlantMode::ControlledStop { cause, settled } => {
                let mode = if settled {
                    PLANT_HOLDING
                } else {
                    PLANT_CONTROLLED_STOP
                };
                (mode, (0, cause.code(), 0))
            }
            PlantMode::ProtectiveStop(r) => (PLANT_PROTECTIVE_STOP, r.encode()),
        };
        let r = &self.reading;
        let counts = self.driver.counts();
        JointState {
            tick: self.tick,
            lost_feedback: counts.lost_feedback,
            bad_frames: counts.bad_frames,
            theta: a(&r.theta),
            theta_dot: a(&r.theta_dot),
            tau_applied_prev: a(&self.applied),
            endpoint: a(&self.endpoint),
            tau_h_true: a(&r.tau_h_true.unwrap_or_else(Vec2::zeros)),
            truth_valid: r.tau_h_true.is_some() as u8,
            plant_mode,
            stop_code,
            stop_detail,
            stop_word,
            limit_flags: self.limit_flags,
            held_command: self.held as u8,
            ..JointState::default()
        }
    }

    /// The command's checks: its torque, or the protective stop it calls for. The plant
    /// process also checks every command it receives, late ones included: a corrupt command
    /// says the controller is broken, whenever it comes.
    pub fn check(&self, c: &TorqueCommand) -> Result<Vec2, StopReason> {
        if c.fault != 0 {
            return Err(StopReason::ControllerFault { fault: c.fault });
        }
        for j in 0..2 {
            if !c.tau[j].is_finite() {
                return Err(StopReason::NonFiniteCommand { joint: j as u8 });
            }
        }
        for j in 0..2 {
            if c.tau[j].abs() > self.limits.torque_nm[j] * (1.0 + TORQUE_LIMIT_SLACK) {
                return Err(StopReason::CommandOutOfRange { joint: j as u8 });
            }
        }
        match c.first_corrupt_field() {
            Some(field) => Err(StopReason::CorruptCommand { field: field as u8 }),
            None => Ok(v(c.tau)),
        }
    }

    /// The torque wished for this tick while running: the checked command, or the held one.
    fn wanted(&mut self, command: Option<&TorqueCommand>) -> Vec2 {
        let checked = match command.map(|c| self.check(c)) {
            Some(Err(reason)) => {
                self.protective_stop(reason);
                return Vec2::zeros();
            }
            Some(Ok(tau)) => Some(tau),
            None => None,
        };
        match self.watchdog.on_tick(checked) {
            WatchdogVerdict::Fresh(tau) => tau,
            WatchdogVerdict::Held(tau) => {
                self.held = true;
                tau
            }
            WatchdogVerdict::Expired => {
                self.protective_stop(StopReason::CommandTimeout);
                Vec2::zeros()
            }
        }
    }

    /// The torque of this tick under the mode.
    fn torque(&mut self, wanted: Vec2) -> Vec2 {
        let speed = self.reading.theta_dot;
        let (tau, flags) = match &mut self.mode {
            PlantMode::Running => self.limits.shape(&wanted, &self.applied, self.dt),
            PlantMode::ControlledStop { settled, .. } => {
                let target = if *settled {
                    self.limits.stop_torque(&speed)
                } else {
                    Vec2::zeros()
                };
                let shaped = self.limits.shape(&target, &self.applied, self.dt);
                if shaped.0 == Vec2::zeros() {
                    *settled = true;
                }
                shaped
            }
            PlantMode::ProtectiveStop(_) => (self.limits.stop_torque(&speed), Default::default()),
        };
        self.limit_flags = flags.0;
        tau
    }

    /// Step 4: applies the command for the current tick (or `None`: it did not arrive in time),
    /// through the driver, and returns the next tick's sample.
    pub fn advance(&mut self, command: Option<&TorqueCommand>) -> JointState {
        self.poll_estop();
        self.held = false;
        let wanted = match self.mode {
            PlantMode::Running => self.wanted(command),
            PlantMode::ControlledStop { .. } | PlantMode::ProtectiveStop(_) => Vec2::zeros(),
        };
        let tau = self.torque(wanted);
        self.applied = tau;
        if let Err(e) = self.driver.apply(&tau) {
            self.protective_stop(e.stop_reason());
        }
        self.tick += 1;
        let reading = match self.driver.read() {
            Ok(r) => r,
            Err(e) => {
                // The last reading stands.
                self.protective_stop(e.stop_reason());
                self.reading
            }
        };
        let finite = reading
            .theta
            .iter()
            .chain(reading.theta_dot.iter())
            .chain(reading.tau_h_true.iter().flatten())
            .all(|x| x.is_finite());
        if finite {
            self.reading = reading;
            self.endpoint = endpoint(&self.model, &reading);
            if let Some(reason) =
                self.limits
                    .check_state(&self.endpoint, &reading.theta, &reading.theta_dot)
            {
                self.protective_stop(reason);
            }
        } else {
            // Never publish NaN: the arm where it last was finite, at rest.
            self.protective_stop(StopReason::NonFiniteState);
            self.reading.theta_dot = Vec2::zeros();
        }
        self.sample()
    }
}
