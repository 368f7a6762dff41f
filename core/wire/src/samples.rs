//! The samples that travel between the stages of one control tick (ARCHITECTURE.md,
//! "One control tick"). Fixed layout (`#[repr(C)]`, arrays and integers only) so that the same
//! structs cross shared memory unchanged (`rehab-ipc` marks them zero-copy for iceoryx2, with
//! stable type names; this crate knows no transport); every sample carries its tick and a
//! monotonic timestamp (0 in the in-process simulation, which has no clock).

pub use crate::codes::Stage;
use crate::codes::{ControlledStopCause, ControllerFault, LimitFlags, PlantMode, StopReason};
pub use crate::math::{a, v};

/// Plant mode as carried on the wire.
pub const PLANT_RUNNING: u8 = 0;
/// A protective stop: the torque is off (stop code, detail and word: the [`StopReason`]).
pub const PLANT_PROTECTIVE_STOP: u8 = 1;
/// A controlled stop ramping the torque down (detail: the cause code).
pub const PLANT_CONTROLLED_STOP: u8 = 2;
/// A controlled stop done: the drive holds (detail: the cause code).
pub const PLANT_HOLDING: u8 = 3;

/// Beyond this magnitude no quantity of this arm in SI units is physical (angles, speeds,
/// torques, accelerations, gains): a sample field past it is corrupt, like a NaN.
pub const PLAUSIBLE_MAGNITUDE: f64 = 1e9;

/// Whether a sample value is finite and within [`PLAUSIBLE_MAGNITUDE`].
#[inline]
pub fn is_plausible(x: f64) -> bool {
    x.is_finite() && x.abs() <= PLAUSIBLE_MAGNITUDE
}

/// Step 1: the plant's reading at tick k.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct JointState {
    /// The control tick k (t_k = k·Δt), counted from 0 at the session's start.
    pub tick: u64,
    /// When the plant read the sensors, CLOCK_MONOTONIC ns (0 in the in-process simulation).
    pub timestamp_ns: u64,
    /// Measured joint angles θ_k (encoders).
    pub theta: [f64; 2],
    /// Joint velocity as the driver knows it (simulation: exact; for the record only —
    /// the controllers use the ESO's θ̂̇).
    pub theta_dot: [f64; 2],
    /// Torque applied over [t_{k−1}, t_k], after the plant's limits.
    pub tau_applied_prev: [f64; 2],
    /// End point p(θ_k), m (the plant computes it for its workspace check).
    pub endpoint: [f64; 2],
    /// The patient's true torque at t_k where the driver knows it (simulation), else 0.
    pub tau_h_true: [f64; 2],
    /// 1 when `tau_h_true` is meaningful.
    pub truth_valid: u8,
    /// [`PLANT_RUNNING`], [`PLANT_PROTECTIVE_STOP`], [`PLANT_CONTROLLED_STOP`] or
    /// [`PLANT_HOLDING`].
    pub plant_mode: u8,
    /// In protective stop: the [`StopReason`]'s code, else 0.
    pub stop_code: u8,
    /// In protective stop: the reason's detail byte; in a controlled stop: the
    /// [`ControlledStopCause`] code.
    pub stop_detail: u8,
    /// Limits the plant applied to the previous command.
    pub limit_flags: u8,
    /// 1 when the previous tick's torque was a held (late) command.
    pub held_command: u8,
    /// The stop's 16-bit word: a drive's error code or statusword ([`StopReason::encode`]).
    pub stop_word: u16,
    /// Sensor-to-command latency of the previous tick: from publishing its JointState to
    /// receiving its TorqueCommand, ns (0 when the command was missed or in simulation).
    pub command_latency_ns: u64,
    /// Commands the plant received for a tick already past (late, or a controller repeating
    /// itself), since the start.
    pub stale_commands: u32,
    /// Second commands for the current tick (the first one counts), since the start.
    pub duplicate_commands: u32,
    /// Commands for a tick not yet published, since the start.
    pub future_commands: u32,
    /// Periods the plant's own loop lost since the start (it woke a whole period or more
    /// late): its tick clock re-anchored instead of publishing the overdue ticks in a burst.
    pub overrun_ticks: u32,
    /// The driver's feedback frames that did not come in their period (the last reading was
    /// held), since the start.
    pub lost_feedback: u32,
    /// Frames the driver received malformed, unknown or too late (counted, never trusted).
    pub bad_frames: u32,
}

impl JointState {
    /// The protective stop this sample reports, if the plant is in one.
    #[inline]
    pub fn stop_reason(&self) -> Option<StopReason> {
        if self.plant_mode == PLANT_PROTECTIVE_STOP {
            StopReason::decode(self.stop_code, self.stop_detail, self.stop_word)
        } else {
            None
        }
    }

    /// The plant's mode as carried on the wire (`None`: an unknown code).
    #[inline]
    pub fn mode(&self) -> Option<PlantMode> {
        let cause = || ControlledStopCause::from_code(self.stop_detail);
        Some(match self.plant_mode {
            PLANT_RUNNING => PlantMode::Running,
            PLANT_PROTECTIVE_STOP => PlantMode::ProtectiveStop(self.stop_reason()?),
            PLANT_CONTROLLED_STOP => PlantMode::ControlledStop {
                cause: cause()?,
                settled: false,
            },
            PLANT_HOLDING => PlantMode::ControlledStop {
                cause: cause()?,
                settled: true,
            },
            _ => return None,
        })
    }
}

/// Step 2: the estimator's output at tick k (the measured angle travels along).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Estimate {
    /// The tick k of the joint state this estimate answers.
    pub tick: u64,
    /// When the estimator published it, CLOCK_MONOTONIC ns (0 in simulation).
    pub timestamp_ns: u64,
    /// The measured joint angles θ_k the estimate used, rad.
    pub theta: [f64; 2],
    /// The ESO's joint-angle estimate θ̂ (eq. 25), rad.
    pub theta_hat: [f64; 2],
    /// The ESO's joint-velocity estimate θ̂̇ (eq. 26), rad/s.
    pub theta_hat_dot: [f64; 2],
    /// The ESO's lumped-disturbance estimate (eq. 27, its extended state), rad/s².
    pub disturbance_accel: [f64; 2],
    /// The patient's torque estimated from the disturbance (eq. 28), N·m.
    pub tau_h_hat: [f64; 2],
    /// 0, or an [`crate::codes::EstimatorFault`] code: the controller faults, the plant stops.
    pub fault: u8,
    /// Zero padding to the 8-byte layout.
    pub _reserved: [u8; 7],
}

/// Step 3: the controller's command for tick k, plus for the record what it computed.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TorqueCommand {
    /// The tick k the command is for.
    pub tick: u64,
    /// When the controller published it, CLOCK_MONOTONIC ns (0 in simulation).
    pub timestamp_ns: u64,
    /// Motor torque to apply over [t_k, t_{k+1}], already shaped by the limits.
    pub tau: [f64; 2],
    /// The exercise's joint reference θ_r at t_k, rad.
    pub theta_r: [f64; 2],
    /// The exercise's end point p(θ_r), m.
    pub endpoint_r: [f64; 2],
    /// The admittance's desired trajectory θ_d (eq. 19), rad.
    pub theta_d: [f64; 2],
    /// Its velocity θ̇_d, rad/s.
    pub theta_d_dot: [f64; 2],
    /// The PD term τ_PD (eq. 17), N·m.
    pub tau_pd: [f64; 2],
    /// The impedance term τ_i (eq. 30 for HIPC, eq. 33 for HAIPC), or an assist-as-needed
    /// controller's learned assistance, N·m.
    pub tau_i: [f64; 2],
    /// The impedance's damping: HAIPC's adapted D̂ (eqs. 34–36), HIPC's fixed D_i, the AAN
    /// controllers' (and the compliant PD's) K_d, N·m·s/rad.
    pub d_hat: [f64; 2],
    /// The impedance's stiffness: HAIPC's adapted K̂ (eqs. 34–36), HIPC's fixed K_i, the AAN
    /// controllers' (and the compliant PD's) K_p, N·m/rad.
    pub k_hat: [f64; 2],
    /// [`LimitFlags`] bits the controller's shaping applied.
    pub limit_flags: u8,
    /// 0, or a [`crate::codes::ControllerFault`] code: the plant must stop.
    pub fault: u8,
    /// Remote guidance's state (`rehab_common::teleop::TeleopState` code; 0: idle, the
    /// exercise's reference).
    pub teleop_state: u8,
    /// MoveIt Servo's status code of the teleop shaper (0: no warning).
    pub teleop_status: i8,
    /// What shaped the operator's reference this tick (`rehab_common::teleop::stage::flags`).
    pub teleop_flags: u8,
    /// Zero padding to the 8-byte layout.
    pub _reserved: [u8; 3],
}

impl TorqueCommand {
    /// The limit flags the controller's shaping applied.
    #[inline]
    pub fn limits(&self) -> LimitFlags {
        LimitFlags(self.limit_flags)
    }
}

/// iceoryx2 service names of the process group (below each group's prefix). Every
/// publish–subscribe service has an event service of the same name.
pub mod services {
    /// The plant's [`JointState`] each tick.
    pub const JOINT_STATE: &str = "rehab/joint_state";
    /// The estimator's [`Estimate`] each tick.
    pub const ESTIMATE: &str = "rehab/estimate";
    /// The controller's [`TorqueCommand`] each tick.
    pub const TORQUE_COMMAND: &str = "rehab/torque_command";
    /// The supervisor's [`SupervisorCommand`]s (orders and heartbeat).
    pub const SUPERVISOR: &str = "rehab/supervisor";
    /// Every stage's [`StageStatus`] reports.
    pub const STATUS: &str = "rehab/status";
    /// Remote guidance, supervisor → controller ([`crate::teleop::TeleopSample`]).
    pub const TELEOP: &str = "rehab/teleop";
    /// The teleop stage's verdict on each input, controller → supervisor
    /// ([`crate::teleop::TeleopVerdict`]).
    pub const TELEOP_VERDICT: &str = "rehab/teleop_verdict";
}

/// Everything one tick produced, as the supervisor and the in-process simulation record it.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TickRecord {
    /// The plant's reading of the tick.
    pub joint_state: JointState,
    /// The estimator's answer to it.
    pub estimate: Estimate,
    /// The controller's command for it.
    pub command: TorqueCommand,
}

/// What the supervisor tells the plant (and, for shutdown, every stage). Sent at least every
/// heartbeat period, so its arrival is also the supervisor's heartbeat.
#[repr(u8)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SupervisorOrder {
    /// The supervisor is alive; nothing changes.
    Heartbeat = 0,
    /// Begin the session: the stages leave Ready and the plant starts ticking.
    Start = 1,
    /// Take the torque off now (a protective stop).
    ProtectiveStop = 2,
    /// Stop the session's clock: no ticks, no command deadline (a driver holds the posture);
    /// the supervisor's heartbeat is still watched.
    Pause = 3,
    /// Continue after a pause.
    Resume = 4,
    /// End of session: every stage exits cleanly.
    Shutdown = 5,
    /// A controlled stop, commanded (a clinician's Stop): ramp the torque to zero, then hold.
    ControlledStop = 6,
    /// A controlled stop because the supervisor was interrupted (Ctrl-C, SIGTERM, SIGHUP).
    InterruptedStop = 7,
}

impl SupervisorOrder {
    /// The order with this wire code, if any.
    pub fn from_code(c: u8) -> Option<SupervisorOrder> {
        use SupervisorOrder::*;
        [
            Heartbeat,
            Start,
            ProtectiveStop,
            Pause,
            Resume,
            Shutdown,
            ControlledStop,
            InterruptedStop,
        ]
        .into_iter()
        .find(|o| *o as u8 == c)
    }
}

/// The supervisor's order to the plant, and its heartbeat ([`services::SUPERVISOR`]).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct SupervisorCommand {
    /// Increases by one with every command the supervisor sends.
    pub seq: u64,
    /// When the supervisor sent it, CLOCK_MONOTONIC ns.
    pub timestamp_ns: u64,
    /// A [`SupervisorOrder`] code.
    pub order: u8,
    /// Zero padding to the 8-byte layout.
    pub _reserved: [u8; 7],
}

/// A stage's lifecycle as it reports it.
#[repr(u8)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StageState {
    /// Ports open, waiting for Start.
    Ready = 1,
    /// The plant finished the session's last tick.
    Finished = 2,
    /// Exiting cleanly.
    Exiting = 3,
    /// The plant entered protective stop (detail: the stop code).
    ProtectiveStop = 4,
}

impl StageState {
    /// The state with this wire code, if any.
    pub fn from_code(c: u8) -> Option<StageState> {
        use StageState::*;
        [Ready, Finished, Exiting, ProtectiveStop]
            .into_iter()
            .find(|s| *s as u8 == c)
    }
}

/// A stage's report of its lifecycle ([`services::STATUS`]).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct StageStatus {
    /// When the stage sent it, CLOCK_MONOTONIC ns.
    pub timestamp_ns: u64,
    /// The stage's last tick when it sent it.
    pub tick: u64,
    /// The stage's process id.
    pub pid: u32,
    /// A [`Stage`] code.
    pub stage: u8,
    /// A [`StageState`] code.
    pub state: u8,
    /// A code qualifying the state (a protective stop's [`crate::codes::StopReason`] code).
    pub detail_code: u8,
    /// The detail byte that goes with it.
    pub detail: u8,
    /// A stop's 16-bit word ([`crate::codes::StopReason::encode`]).
    pub detail_word: u16,
    /// Zero padding to the 8-byte layout.
    pub _reserved: [u8; 6],
}

/// One tick of the record as a flat row (`ticks.csv`): every field of the three samples,
/// named, plus `parts` (which samples of the tick arrived: 1 joint state, 2 estimate,
/// 4 command). Serialised through serde (the `csv` crate writes floats in their shortest
/// round-trip form), so a record file can prove bit-identity.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct TickRow {
    /// Which samples of the tick arrived: 1 joint state, 2 estimate, 4 command (or-ed).
    pub parts: u8,
    /// The tick k.
    pub tick: u64,
    /// [`JointState::timestamp_ns`].
    pub js_timestamp_ns: u64,
    /// [`JointState::theta`] of joint 1, rad.
    pub theta1: f64,
    /// [`JointState::theta`] of joint 2, rad.
    pub theta2: f64,
    /// [`JointState::theta_dot`] of joint 1, rad/s.
    pub theta_dot1: f64,
    /// [`JointState::theta_dot`] of joint 2, rad/s.
    pub theta_dot2: f64,
    /// [`JointState::endpoint`], x, m.
    pub endpoint_x: f64,
    /// [`JointState::endpoint`], y, m.
    pub endpoint_y: f64,
    /// [`JointState::tau_applied_prev`] of joint 1, N·m.
    pub tau_applied_prev1: f64,
    /// [`JointState::tau_applied_prev`] of joint 2, N·m.
    pub tau_applied_prev2: f64,
    /// [`JointState::tau_h_true`] of joint 1, N·m.
    pub tau_h_true1: f64,
    /// [`JointState::tau_h_true`] of joint 2, N·m.
    pub tau_h_true2: f64,
    /// [`JointState::truth_valid`].
    pub truth_valid: u8,
    /// [`JointState::plant_mode`].
    pub plant_mode: u8,
    /// [`JointState::stop_code`].
    pub stop_code: u8,
    /// [`JointState::stop_detail`].
    pub stop_detail: u8,
    /// [`JointState::stop_word`].
    pub stop_word: u16,
    /// [`JointState::limit_flags`].
    pub js_limit_flags: u8,
    /// [`JointState::held_command`].
    pub held_command: u8,
    /// [`JointState::command_latency_ns`].
    pub command_latency_ns: u64,
    /// [`JointState::stale_commands`].
    pub stale_commands: u32,
    /// [`JointState::duplicate_commands`].
    pub duplicate_commands: u32,
    /// [`JointState::future_commands`].
    pub future_commands: u32,
    /// [`JointState::overrun_ticks`].
    pub overrun_ticks: u32,
    /// [`JointState::lost_feedback`].
    pub lost_feedback: u32,
    /// [`JointState::bad_frames`].
    pub bad_frames: u32,
    /// [`Estimate::timestamp_ns`].
    pub est_timestamp_ns: u64,
    /// [`Estimate::theta`] of joint 1, rad.
    pub est_theta1: f64,
    /// [`Estimate::theta`] of joint 2, rad.
    pub est_theta2: f64,
    /// [`Estimate::theta_hat`] of joint 1, rad.
    pub theta_hat1: f64,
    /// [`Estimate::theta_hat`] of joint 2, rad.
    pub theta_hat2: f64,
    /// [`Estimate::theta_hat_dot`] of joint 1, rad/s.
    pub theta_hat_dot1: f64,
    /// [`Estimate::theta_hat_dot`] of joint 2, rad/s.
    pub theta_hat_dot2: f64,
    /// [`Estimate::disturbance_accel`] of joint 1, rad/s².
    pub disturbance1: f64,
    /// [`Estimate::disturbance_accel`] of joint 2, rad/s².
    pub disturbance2: f64,
    /// [`Estimate::tau_h_hat`] of joint 1, N·m.
    pub tau_h_hat1: f64,
    /// [`Estimate::tau_h_hat`] of joint 2, N·m.
    pub tau_h_hat2: f64,
    /// [`Estimate::fault`].
    pub est_fault: u8,
    /// [`TorqueCommand::timestamp_ns`].
    pub cmd_timestamp_ns: u64,
    /// [`TorqueCommand::tau`] of joint 1, N·m.
    pub tau1: f64,
    /// [`TorqueCommand::tau`] of joint 2, N·m.
    pub tau2: f64,
    /// [`TorqueCommand::theta_r`] of joint 1, rad.
    pub theta_r1: f64,
    /// [`TorqueCommand::theta_r`] of joint 2, rad.
    pub theta_r2: f64,
    /// [`TorqueCommand::endpoint_r`], x, m.
    pub endpoint_r_x: f64,
    /// [`TorqueCommand::endpoint_r`], y, m.
    pub endpoint_r_y: f64,
    /// [`TorqueCommand::theta_d`] of joint 1, rad.
    pub theta_d1: f64,
    /// [`TorqueCommand::theta_d`] of joint 2, rad.
    pub theta_d2: f64,
    /// [`TorqueCommand::theta_d_dot`] of joint 1, rad/s.
    pub theta_d_dot1: f64,
    /// [`TorqueCommand::theta_d_dot`] of joint 2, rad/s.
    pub theta_d_dot2: f64,
    /// [`TorqueCommand::tau_pd`] of joint 1, N·m.
    pub tau_pd1: f64,
    /// [`TorqueCommand::tau_pd`] of joint 2, N·m.
    pub tau_pd2: f64,
    /// [`TorqueCommand::tau_i`] of joint 1, N·m.
    pub tau_i1: f64,
    /// [`TorqueCommand::tau_i`] of joint 2, N·m.
    pub tau_i2: f64,
    /// [`TorqueCommand::d_hat`] of joint 1, N·m·s/rad.
    pub d_hat1: f64,
    /// [`TorqueCommand::d_hat`] of joint 2, N·m·s/rad.
    pub d_hat2: f64,
    /// [`TorqueCommand::k_hat`] of joint 1, N·m/rad.
    pub k_hat1: f64,
    /// [`TorqueCommand::k_hat`] of joint 2, N·m/rad.
    pub k_hat2: f64,
    /// [`TorqueCommand::limit_flags`].
    pub cmd_limit_flags: u8,
    /// [`TorqueCommand::fault`].
    pub fault: u8,
    /// [`TorqueCommand::teleop_state`].
    pub teleop_state: u8,
    /// [`TorqueCommand::teleop_status`].
    pub teleop_status: i8,
    /// [`TorqueCommand::teleop_flags`].
    pub teleop_flags: u8,
}

impl TickRow {
    /// The row for one tick's record; `parts` says which of its samples arrived.
    pub fn new(parts: u8, r: &TickRecord) -> TickRow {
        let (j, e, c) = (&r.joint_state, &r.estimate, &r.command);
        TickRow {
            parts,
            tick: j.tick.max(e.tick).max(c.tick),
            js_timestamp_ns: j.timestamp_ns,
            theta1: j.theta[0],
            theta2: j.theta[1],
            theta_dot1: j.theta_dot[0],
            theta_dot2: j.theta_dot[1],
            endpoint_x: j.endpoint[0],
            endpoint_y: j.endpoint[1],
            tau_applied_prev1: j.tau_applied_prev[0],
            tau_applied_prev2: j.tau_applied_prev[1],
            tau_h_true1: j.tau_h_true[0],
            tau_h_true2: j.tau_h_true[1],
            truth_valid: j.truth_valid,
            plant_mode: j.plant_mode,
            stop_code: j.stop_code,
            stop_detail: j.stop_detail,
            stop_word: j.stop_word,
            js_limit_flags: j.limit_flags,
            held_command: j.held_command,
            command_latency_ns: j.command_latency_ns,
            stale_commands: j.stale_commands,
            duplicate_commands: j.duplicate_commands,
            future_commands: j.future_commands,
            overrun_ticks: j.overrun_ticks,
            lost_feedback: j.lost_feedback,
            bad_frames: j.bad_frames,
            est_timestamp_ns: e.timestamp_ns,
            est_theta1: e.theta[0],
            est_theta2: e.theta[1],
            theta_hat1: e.theta_hat[0],
            theta_hat2: e.theta_hat[1],
            theta_hat_dot1: e.theta_hat_dot[0],
            theta_hat_dot2: e.theta_hat_dot[1],
            disturbance1: e.disturbance_accel[0],
            disturbance2: e.disturbance_accel[1],
            tau_h_hat1: e.tau_h_hat[0],
            tau_h_hat2: e.tau_h_hat[1],
            est_fault: e.fault,
            cmd_timestamp_ns: c.timestamp_ns,
            tau1: c.tau[0],
            tau2: c.tau[1],
            theta_r1: c.theta_r[0],
            theta_r2: c.theta_r[1],
            endpoint_r_x: c.endpoint_r[0],
            endpoint_r_y: c.endpoint_r[1],
            theta_d1: c.theta_d[0],
            theta_d2: c.theta_d[1],
            theta_d_dot1: c.theta_d_dot[0],
            theta_d_dot2: c.theta_d_dot[1],
            tau_pd1: c.tau_pd[0],
            tau_pd2: c.tau_pd[1],
            tau_i1: c.tau_i[0],
            tau_i2: c.tau_i[1],
            d_hat1: c.d_hat[0],
            d_hat2: c.d_hat[1],
            k_hat1: c.k_hat[0],
            k_hat2: c.k_hat[1],
            cmd_limit_flags: c.limit_flags,
            fault: c.fault,
            teleop_state: c.teleop_state,
            teleop_status: c.teleop_status,
            teleop_flags: c.teleop_flags,
        }
    }

    /// Whether a column is wall-clock timing (differs run to run by nature).
    pub fn is_timing_field(name: &str) -> bool {
        name.contains("timestamp") || name.contains("latency")
    }
}

/// What every sample of the loop carries: its tick, a monotonic timestamp, and named
/// two-joint value fields (what the checks and the fault injection address).
pub trait Sample: Copy {
    /// The names of the value fields, in layout order.
    const FIELDS: &'static [&'static str];
    /// The tick of the sample.
    fn tick(&self) -> u64;
    /// Sets the tick of the sample.
    fn set_tick(&mut self, tick: u64);
    /// Sets the sample's monotonic timestamp, ns.
    fn set_timestamp_ns(&mut self, ns: u64);
    /// The value field `i` (in [`Sample::FIELDS`] order), if there is one.
    fn field(&self, i: usize) -> Option<[f64; 2]>;
    /// The value field `i`, to change it (fault injection).
    fn field_mut(&mut self, i: usize) -> Option<&mut [f64; 2]>;

    /// The first value field with a component non-finite or beyond [`PLAUSIBLE_MAGNITUDE`].
    /// One pass over the fields in place, without a branch per value (every command and
    /// sample of every tick goes through it).
    fn first_corrupt_field(&self) -> Option<usize>;
}

/// Whether both components are plausible, without a branch: `|x| ≤ M` is false for NaN and
/// for ±∞, so it is [`is_plausible`] in one comparison.
#[inline(always)]
fn pair_plausible(f: &[f64; 2]) -> bool {
    (f[0].abs() <= PLAUSIBLE_MAGNITUDE) & (f[1].abs() <= PLAUSIBLE_MAGNITUDE)
}

/// The index of the first field that is not [`pair_plausible`]: a bit per field, then the
/// lowest set bit.
#[inline(always)]
fn first_implausible(fields: &[&[f64; 2]]) -> Option<usize> {
    let mut bad = 0u32;
    for (i, f) in fields.iter().enumerate() {
        bad |= (!pair_plausible(f) as u32) << i;
    }
    (bad != 0).then(|| bad.trailing_zeros() as usize)
}

macro_rules! impl_sample {
    ($t:ty, [$($f:ident),*]) => {
        impl Sample for $t {
            const FIELDS: &'static [&'static str] = &[$(stringify!($f)),*];
            #[inline]
            fn tick(&self) -> u64 {
                self.tick
            }
            #[inline]
            fn set_tick(&mut self, tick: u64) {
                self.tick = tick;
            }
            #[inline]
            fn set_timestamp_ns(&mut self, ns: u64) {
                self.timestamp_ns = ns;
            }
            #[inline]
            fn field(&self, i: usize) -> Option<[f64; 2]> {
                [$(self.$f),*].get(i).copied()
            }
            #[inline]
            fn field_mut(&mut self, i: usize) -> Option<&mut [f64; 2]> {
                [$(&mut self.$f),*].into_iter().nth(i)
            }
            #[inline]
            fn first_corrupt_field(&self) -> Option<usize> {
                first_implausible(&[$(&self.$f),*])
            }
        }
    };
}

impl_sample!(
    JointState,
    [theta, theta_dot, tau_applied_prev, endpoint, tau_h_true]
);
impl_sample!(
    Estimate,
    [
        theta,
        theta_hat,
        theta_hat_dot,
        disturbance_accel,
        tau_h_hat
    ]
);
impl_sample!(
    TorqueCommand,
    [
        tau,
        theta_r,
        endpoint_r,
        theta_d,
        theta_d_dot,
        tau_pd,
        tau_i,
        d_hat,
        k_hat
    ]
);

/// A stage's output that can carry a fault code (the estimator's and the controller's): a
/// stage that finds its input bad publishes a fault sample for the tick it expected, so the
/// plant stops at that tick.
pub trait StageOutput: Sample + Default {
    /// The stage's fault code (0: none).
    fn fault(&self) -> u8;
    /// Sets the stage's fault code.
    fn set_fault(&mut self, code: u8);
    /// The stage's code for "fault code (injected)", for the fault tests.
    fn injected_fault_code() -> u8;
}

impl StageOutput for Estimate {
    #[inline]
    fn fault(&self) -> u8 {
        self.fault
    }
    fn injected_fault_code() -> u8 {
        crate::codes::EstimatorFault::Injected.code()
    }
    #[inline]
    fn set_fault(&mut self, code: u8) {
        self.fault = code;
    }
}

impl StageOutput for TorqueCommand {
    #[inline]
    fn fault(&self) -> u8 {
        self.fault
    }
    fn injected_fault_code() -> u8 {
        crate::codes::ControllerFault::Injected.code()
    }
    #[inline]
    fn set_fault(&mut self, code: u8) {
        self.fault = code;
    }
}

// A stop's words name the command's fields ([`Sample::FIELDS`]), so they live beside the
// samples rather than with the codes (which name no sample).
impl std::fmt::Display for StopReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            StopReason::CommandTimeout => write!(f, "no torque command within the hold time"),
            StopReason::NonFiniteCommand { joint } => {
                write!(f, "non-finite torque command for joint {}", joint + 1)
            }
            StopReason::ControllerFault { fault } => match ControllerFault::from_code(*fault) {
                Some(c) => write!(f, "controller fault: {c}"),
                None => write!(f, "controller fault code {fault}"),
            },
            StopReason::NonFiniteState => write!(f, "non-finite joint state"),
            StopReason::JointSpeedLimit { joint } => {
                write!(f, "joint {} exceeded the speed limit", joint + 1)
            }
            StopReason::WorkspaceLimit => write!(f, "end point left the workspace"),
            StopReason::Commanded => write!(f, "protective stop commanded"),
            StopReason::StageFailure => write!(f, "a stage of the control loop failed"),
            StopReason::HardwareEstop => write!(f, "hardware emergency stop open"),
            StopReason::SupervisorLost => write!(f, "supervisor heartbeat lost"),
            StopReason::Terminated => write!(f, "plant process terminated"),
            StopReason::CommandOutOfRange { joint } => write!(
                f,
                "torque command for joint {} beyond the torque limit",
                joint + 1
            ),
            StopReason::CorruptCommand { field } => {
                let name = <TorqueCommand as Sample>::FIELDS
                    .get(*field as usize)
                    .unwrap_or(&"?");
                write!(
                    f,
                    "torque command with a corrupt `{name}` (non-finite or implausible)"
                )
            }
            StopReason::CommandSequence { fault } => {
                write!(f, "torque command out of sequence: {fault}")
            }
            StopReason::Driver(e) => write!(f, "{e}"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The definition the one-pass check must equal: the first field with a component that is
    /// not [`is_plausible`].
    fn naive<S: Sample>(s: &S) -> Option<usize> {
        (0..S::FIELDS.len()).find(|&i| {
            s.field(i)
                .is_some_and(|f| !f.iter().all(|&x| is_plausible(x)))
        })
    }

    fn agrees_on_every_corruption<S: Sample + Default>() {
        let values = [
            f64::NAN,
            f64::INFINITY,
            f64::NEG_INFINITY,
            PLAUSIBLE_MAGNITUDE * (1.0 + f64::EPSILON),
            -PLAUSIBLE_MAGNITUDE * 2.0,
            PLAUSIBLE_MAGNITUDE,
            -PLAUSIBLE_MAGNITUDE,
            0.0,
            1.5,
        ];
        let n = S::FIELDS.len();
        let mut corrupt_seen = 0;
        for first in 0..n {
            for second in first..n {
                for (&x, &y) in values.iter().zip(values.iter().rev()) {
                    for component in 0..2 {
                        let mut s = S::default();
                        s.field_mut(first).unwrap()[component] = x;
                        s.field_mut(second).unwrap()[1 - component] = y;
                        assert_eq!(
                            s.first_corrupt_field(),
                            naive(&s),
                            "fields {first},{second}: {x}, {y}"
                        );
                        corrupt_seen += s.first_corrupt_field().is_some() as u32;
                    }
                }
            }
        }
        // Both answers occur: the sweep is not all-clean or all-corrupt.
        assert!(corrupt_seen > 0 && S::default().first_corrupt_field().is_none());
    }

    #[test]
    fn the_one_pass_check_equals_the_definition_for_every_sample() {
        agrees_on_every_corruption::<JointState>();
        agrees_on_every_corruption::<Estimate>();
        agrees_on_every_corruption::<TorqueCommand>();
        let mut c = TorqueCommand::default();
        c.k_hat[1] = f64::NAN;
        c.theta_r[0] = f64::INFINITY;
        assert_eq!(c.first_corrupt_field(), Some(1), "the lowest index wins");
        assert_eq!(
            PLAUSIBLE_MAGNITUDE.abs() <= PLAUSIBLE_MAGNITUDE,
            is_plausible(PLAUSIBLE_MAGNITUDE)
        );
    }
}
