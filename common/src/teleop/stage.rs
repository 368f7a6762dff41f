//! The teleop stage as the controller runs it: inputs (commands, lease events) received
//! between ticks, then one step per tick that turns the exercise's reference into the shaped
//! one. The stream's states (TELEOP.md T2):
//!
//! ```text
//! Idle ─grant─► Leased ─command─► Active ─gap ≥ T_stale | end─► Holding ─command─► Active
//!                  Leased | Active | Holding ─lease lost─► Lost ─► (at rest) hand-back ─► Idle
//! ```
//!
//! Holding: a jog decelerates at a_max to rest; a target is still approached (it is
//! idempotent: a lost packet only delays it); an overlay's offset fades with τ. Lost: the
//! reference comes to rest, then (per `lost_action`) waits for the session's resume or hands
//! back at once.

use crate::exercise::{joint_motion, ExercisePlan, JointReference};
use crate::robot::{RobotModel, Vec2};
use crate::safety::LimitsConfig;

use super::arbiter::{Arbiter, Grant, GuidanceMode};
use super::command::{Motion, Rejection, TeleopCommand};
use super::config::{CommandInType, LostAction, TeleopConfig};
use super::hand_back::{nearest_phase, Blend, PhaseRamp};
pub use super::shaper::cartesian;
use super::shaper::{clamp_norm, Goal, Kinematic, MotionLimits, Shaper};
use super::workspace::{Disk, ServoStatus, TeleopWorkspace, WorkspaceError};

/// Why a lease ended.
#[repr(u8)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LeaseEnd {
    /// Its holder released it: the reference hands back to the exercise.
    Released = 1,
    /// Not renewed within its time to live.
    Expired = 2,
    /// Taken over by a higher role, or revoked by the robot.
    Revoked = 3,
    /// The clinic (or the operator's connection) is gone.
    ClientLost = 4,
    /// A Stop or protective stop: the session is ending.
    Stopped = 5,
}

impl LeaseEnd {
    /// The end of a wire code, if any.
    pub fn from_code(c: u8) -> Option<LeaseEnd> {
        use LeaseEnd::*;
        [Released, Expired, Revoked, ClientLost, Stopped]
            .into_iter()
            .find(|e| *e as u8 == c)
    }
    /// Its name in events and reports.
    pub fn name(self) -> &'static str {
        match self {
            LeaseEnd::Released => "released",
            LeaseEnd::Expired => "expired",
            LeaseEnd::Revoked => "revoked",
            LeaseEnd::ClientLost => "client_lost",
            LeaseEnd::Stopped => "stopped",
        }
    }
}

/// What reaches the stage between two ticks.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum TeleopInput {
    /// An operator's command.
    Command(TeleopCommand),
    /// The supervisor granted a lease.
    Grant(Grant),
    /// The lease ended.
    LeaseEnded(LeaseEnd),
    /// The session resumed after a lost lease paused it: hand back to the exercise.
    HandBack,
}

/// The stream's state, as published (`teleop/state`) and recorded.
#[repr(u8)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum TeleopState {
    /// No lease: the exercise runs.
    #[default]
    Idle = 0,
    /// A lease, no command yet: the exercise still runs.
    Leased = 1,
    /// Commands arrive; the reference follows them.
    Active = 2,
    /// The stream went stale or ended: the reference holds (a target is still reached).
    Holding = 3,
    /// The lease is lost: the reference comes to rest, then hands back.
    Lost = 4,
    /// Blending back to the exercise.
    HandingBack = 5,
}

impl TeleopState {
    /// The state of a wire code, if any.
    pub fn from_code(c: u8) -> Option<TeleopState> {
        use TeleopState::*;
        [Idle, Leased, Active, Holding, Lost, HandingBack]
            .into_iter()
            .find(|s| *s as u8 == c)
    }
    /// Its name in events and reports.
    pub fn name(self) -> &'static str {
        match self {
            TeleopState::Idle => "idle",
            TeleopState::Leased => "leased",
            TeleopState::Active => "active",
            TeleopState::Holding => "holding",
            TeleopState::Lost => "lost",
            TeleopState::HandingBack => "handing_back",
        }
    }
}

/// Bits of [`TeleopOutput::flags`].
pub mod flags {
    /// A velocity above its bound was capped.
    pub const VELOCITY_CLAMPED: u8 = 1;
    /// A target outside the workspace was moved to its nearest point.
    pub const TARGET_CLAMPED: u8 = 2;
    /// The safety filter braked at the workspace's edge.
    pub const BRAKED: u8 = 4;
    /// A command carried components a planar arm ignores.
    pub const IGNORED_COMPONENTS: u8 = 8;
    /// An overlay's offset reached its bound.
    pub const OFFSET_CLAMPED: u8 = 16;
    /// The singularity scaling slowed the motion.
    pub const SINGULARITY_SCALED: u8 = 32;
}

/// What the stage gives the controller each tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TeleopOutput {
    /// The reference θ_r the controller tracks.
    pub reference: JointReference,
    /// The exercise's own clock (it stops while replaced; re-phased on hand-back).
    pub exercise_tick: u64,
    /// The stream's state.
    pub state: TeleopState,
    /// MoveIt Servo's status.
    pub status: ServoStatus,
    /// [`flags`] bits.
    pub flags: u8,
    /// The seq of the command this tick applied (0: none).
    pub applied_seq: u64,
}

/// What became of one input.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// A command, applied from the coming tick.
    Applied,
    /// A command refused.
    Rejected(Rejection),
    /// A lease event or a hand-back, taken.
    Noted,
}

/// The stage's counts, for the session summary.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct TeleopCounts {
    /// Streams gone stale (a gap of `incoming_command_timeout_s`).
    pub stale: u64,
    /// Streams ended explicitly.
    pub ended: u64,
    /// Leases lost (expired, revoked, client lost, stopped).
    pub lost: u64,
    /// Hand-backs begun.
    pub hand_backs: u64,
    /// Ticks the safety filter braked.
    pub braked_ticks: u64,
    /// Ticks a bound capped the command.
    pub clamped_ticks: u64,
}

/// The stage cannot be built for this exercise and config.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TeleopError {
    /// The `[teleop]` workspace is inconsistent with the arm or the limits.
    #[error("teleop workspace: {0}")]
    Workspace(#[from] WorkspaceError),
    /// The exercise moves faster than an operator's reference may (no smooth takeover).
    #[error("the exercise's peak speed {speed_m_per_s:.4} m/s exceeds teleop.linear_scale_m_per_s ({v_max} m/s): an operator could not take over from it within the bound")]
    ExerciseTooFast {
        /// The exercise's speed, m/s.
        speed_m_per_s: f64,
        /// The bound, m/s.
        v_max: f64,
    },
    /// The exercise leaves the teleop workspace (an operator could not take over safely).
    #[error("the exercise's point ({x:.4}, {y:.4}) m at tick {tick} of its lap lies outside the teleop workspace (by {outside_m:.4} m): shrink the exercise or teleop.workspace_shrink_m")]
    ExerciseOutside {
        /// The lap's tick.
        tick: u64,
        /// The point's x, m.
        x: f64,
        /// The point's y, m.
        y: f64,
        /// How far outside, m.
        outside_m: f64,
    },
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum StoredGoal {
    CartesianVelocity(Vec2),
    JointVelocity(Vec2),
    Target(Vec2),
}

/// The hand-back's two movements ([`super::hand_back`]).
#[derive(Debug, Clone, Copy, PartialEq)]
enum HandBack {
    /// To the exercise's nearest point, whose lap tick is the second field.
    Moving(Blend, u64),
    /// The exercise's clock ramping up.
    Ramping(PhaseRamp),
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct Geometry {
    workspace: TeleopWorkspace,
    overlay: Disk,
}

/// The teleop stage.
#[derive(Debug, Clone)]
pub struct Teleop {
    model: RobotModel,
    geometry: Option<Geometry>,
    limits: MotionLimits,
    stale_ticks: u64,
    command_in: CommandInType,
    joint_scale: f64,
    fade_tau_s: f64,
    lost_action: LostAction,
    hand_back_s: f64,
    hand_back_ramp_s: f64,
    dt: f64,
    arbiter: Arbiter,
    state: TeleopState,
    mode: GuidanceMode,
    goal: Option<StoredGoal>,
    last_arrival: u64,
    shaper: Shaper,
    exercise_offset: i64,
    frozen_exercise: Option<u64>,
    hand_back: Option<HandBack>,
    fade: Option<Blend>,
    takeover: bool,
    /// The last three references' end points (newest first) and how many there are.
    history: ([Vec2; 3], u8),
    hand_back_requested: bool,
    applied_seq: u64,
    pending_flags: u8,
    /// The counts so far.
    pub counts: TeleopCounts,
}

/// `bit` if `on`, else 0.
fn flag(on: bool, bit: u8) -> u8 {
    if on {
        bit
    } else {
        0
    }
}

impl Teleop {
    /// The stage of a robot's `[teleop]` table for this exercise. Where remote guidance is
    /// allowed, the workspace must be consistent and hold the whole exercise; where it is not,
    /// every command is refused and the stage passes the exercise through.
    pub fn new(
        cfg: &TeleopConfig,
        limits: &LimitsConfig,
        model: &RobotModel,
        plan: &ExercisePlan,
        dt: f64,
    ) -> Result<Teleop, TeleopError> {
        let geometry = match Teleop::geometry(cfg, limits, model, plan) {
            Ok(g) => Some(g),
            Err(e) if cfg.remote_guidance_allowed => return Err(e),
            Err(_) => None,
        };
        let limits = MotionLimits {
            v_max: cfg.linear_scale_m_per_s,
            a_max: cfg.max_acceleration_m_per_s2,
            j_max: cfg.max_jerk_m_per_s3,
        };
        Ok(Teleop {
            model: *model,
            geometry,
            limits,
            stale_ticks: (cfg.incoming_command_timeout_s / dt).round().max(1.0) as u64,
            command_in: cfg.command_in_type,
            joint_scale: cfg.joint_scale_rad_per_s,
            fade_tau_s: cfg.overlay_fade_tau_s,
            lost_action: cfg.lost_action,
            hand_back_s: cfg.hand_back_s,
            hand_back_ramp_s: cfg.hand_back_ramp_s,
            dt,
            arbiter: Arbiter::new(cfg.remote_guidance_allowed && geometry.is_some()),
            state: TeleopState::Idle,
            mode: GuidanceMode::Replace,
            goal: None,
            last_arrival: 0,
            shaper: Shaper::new(limits),
            exercise_offset: 0,
            frozen_exercise: None,
            hand_back: None,
            fade: None,
            takeover: false,
            history: ([Vec2::zeros(); 3], 0),
            hand_back_requested: false,
            applied_seq: 0,
            pending_flags: 0,
            counts: TeleopCounts::default(),
        })
    }

    fn geometry(
        cfg: &TeleopConfig,
        limits: &LimitsConfig,
        model: &RobotModel,
        plan: &ExercisePlan,
    ) -> Result<Geometry, TeleopError> {
        let workspace = TeleopWorkspace::new(cfg, limits, model)?;
        let mut room = f64::INFINITY;
        for k in 0..plan.lap_ticks() {
            let r = plan.at(k);
            let depth = workspace.depth(&r.endpoint);
            if depth <= 0.0 {
                return Err(TeleopError::ExerciseOutside {
                    tick: k,
                    x: r.endpoint[0],
                    y: r.endpoint[1],
                    outside_m: -depth,
                });
            }
            room = room.min(depth);
            let speed = cartesian(model, &r).v.norm();
            if speed > cfg.linear_scale_m_per_s {
                return Err(TeleopError::ExerciseTooFast {
                    speed_m_per_s: speed,
                    v_max: cfg.linear_scale_m_per_s,
                });
            }
        }
        Ok(Geometry {
            workspace,
            // The offset's disk fits inside the workspace all along the path.
            overlay: Disk {
                radius: cfg.overlay_offset_max_m.min(0.999 * room),
            },
        })
    }

    /// The stage's account in one line: commands applied and refused (by reason), streams
    /// stale and ended, leases lost, hand-backs.
    pub fn account(&self) -> String {
        let a = &self.arbiter;
        let refused: Vec<String> = Rejection::ALL
            .iter()
            .filter(|r| a.rejections.of(**r) > 0)
            .map(|r| format!("{} {}", a.rejections.of(*r), r.name()))
            .collect();
        format!(
            "teleop: {} commands applied, {} refused ({}); {} stale, {} ended, {} lost, {} hand-backs",
            a.accepted,
            a.rejections.total(),
            refused.join(", "),
            self.counts.stale,
            self.counts.ended,
            self.counts.lost,
            self.counts.hand_backs
        )
    }

    /// The stream's state.
    pub fn state(&self) -> TeleopState {
        self.state
    }

    /// The arbiter (its lease, its counts).
    pub fn arbiter(&self) -> &Arbiter {
        &self.arbiter
    }

    /// The teleop workspace, where remote guidance is possible.
    pub fn workspace(&self) -> Option<&TeleopWorkspace> {
        self.geometry.as_ref().map(|g| &g.workspace)
    }

    /// The shaper's bounds.
    pub fn motion_limits(&self) -> MotionLimits {
        self.limits
    }

    /// The overlay offset's largest magnitude here (the config's, or less where the exercise
    /// runs near the workspace's edge), m.
    pub fn overlay_radius(&self) -> f64 {
        self.geometry.map_or(0.0, |g| g.overlay.radius)
    }

    /// Takes one input that arrived before tick `tick` is stepped.
    pub fn receive(&mut self, input: &TeleopInput, tick: u64) -> Verdict {
        match *input {
            TeleopInput::Command(c) => self.command(&c, tick),
            TeleopInput::Grant(g) => {
                self.on_grant(g);
                Verdict::Noted
            }
            TeleopInput::LeaseEnded(end) => {
                self.on_lease_end(end);
                Verdict::Noted
            }
            TeleopInput::HandBack => {
                self.hand_back_requested = true;
                Verdict::Noted
            }
        }
    }

    fn command(&mut self, c: &TeleopCommand, tick: u64) -> Verdict {
        if let Err(r) = self.arbiter.judge(c, true) {
            return Verdict::Rejected(r);
        }
        self.applied_seq = c.seq;
        let unitless = self.command_in == CommandInType::Unitless;
        let (goal, clamped) = match c.motion {
            Motion::End => {
                self.on_end();
                return Verdict::Applied;
            }
            Motion::Target { point, z } => {
                self.pending_flags |= flag(z != 0.0, flags::IGNORED_COMPONENTS);
                (StoredGoal::Target(point), false)
            }
            Motion::Twist { linear, angular } => {
                let ignored = linear[2] != 0.0 || angular.iter().any(|v| *v != 0.0);
                self.pending_flags |= flag(ignored, flags::IGNORED_COMPONENTS);
                let raw = Vec2::new(linear[0], linear[1]);
                let v = if unitless {
                    raw.map(|x| x.clamp(-1.0, 1.0)) * self.limits.v_max
                } else {
                    raw
                };
                (
                    StoredGoal::CartesianVelocity(v),
                    unitless && raw.amax() > 1.0,
                )
            }
            Motion::JointJog {
                names,
                velocities,
                count,
                ..
            } => self.joint_goal(&names, &velocities, count, unitless),
            Motion::Malformed(_) => return Verdict::Rejected(Rejection::Malformed),
        };
        self.pending_flags |= flag(clamped, flags::VELOCITY_CLAMPED);
        // Zero velocity is the teleop_twist_joy way of ending a stream: hold at once.
        let zero = matches!(goal, StoredGoal::CartesianVelocity(v) | StoredGoal::JointVelocity(v) if v == Vec2::zeros());
        self.goal = Some(goal);
        self.last_arrival = tick;
        self.activate(tick);
        if zero {
            self.on_end();
        }
        Verdict::Applied
    }

    fn joint_goal(
        &self,
        names: &[super::command::JointName; 2],
        velocities: &[f64; 2],
        count: u8,
        unitless: bool,
    ) -> (StoredGoal, bool) {
        use super::command::JointName;
        let mut w = Vec2::zeros();
        let mut clamped = false;
        for i in 0..(count as usize).min(2) {
            let j = match names[i] {
                JointName::Shoulder => 0,
                JointName::Elbow => 1,
                JointName::None | JointName::Unknown => continue,
            };
            let raw = velocities[i];
            let scaled = if unitless {
                raw * self.joint_scale
            } else {
                raw
            };
            clamped |= scaled.abs() > self.joint_scale;
            w[j] = scaled.clamp(-self.joint_scale, self.joint_scale);
        }
        (StoredGoal::JointVelocity(w), clamped)
    }

    /// The motion the shaper takes over: the last references' own, by differences (the
    /// shaper's steps are p ← p + vΔt, so its first step continues them exactly), or the
    /// exercise's if there were fewer than three.
    fn taken_over(&self, ex: &JointReference) -> Kinematic {
        let ([p0, p1, p2], n) = self.history;
        if n < 3 {
            return cartesian(&self.model, ex);
        }
        let dt = self.dt;
        let (v0, v1) = ((p0 - p1) / dt, (p1 - p2) / dt);
        Kinematic {
            p: p0,
            v: v0,
            a: (v0 - v1) / dt,
        }
    }

    /// The exercise's own tick at tick `tick`.
    fn exercise_tick(&self, tick: u64) -> u64 {
        self.frozen_exercise
            .unwrap_or_else(|| tick.wrapping_add_signed(self.exercise_offset))
    }

    fn activate(&mut self, tick: u64) {
        match self.state {
            TeleopState::Leased => {
                match self.mode {
                    GuidanceMode::Replace => {
                        // The shaper starts from the reference as it is (set at the step).
                        self.takeover = true;
                        self.frozen_exercise = Some(self.exercise_tick(tick));
                    }
                    GuidanceMode::Overlay => self.shaper.reset(Kinematic::default()),
                }
                self.state = TeleopState::Active;
            }
            TeleopState::Holding => self.state = TeleopState::Active,
            TeleopState::Idle
            | TeleopState::Active
            | TeleopState::Lost
            | TeleopState::HandingBack => {}
        }
    }

    fn on_end(&mut self) {
        if self.state == TeleopState::Active {
            self.state = TeleopState::Holding;
            self.counts.ended += 1;
        }
    }

    fn on_grant(&mut self, g: Grant) {
        self.arbiter.on_grant(g);
        self.goal = None;
        self.hand_back_requested = false;
        match self.state {
            TeleopState::Idle | TeleopState::Leased => {
                self.mode = g.mode;
                self.state = TeleopState::Leased;
            }
            // Taken again before the hand-back finished: the operator continues from the
            // reference as it is, in the mode it is in (an overlay's fading offset, or the
            // replaced exercise's held point).
            TeleopState::Active
            | TeleopState::Holding
            | TeleopState::Lost
            | TeleopState::HandingBack => {
                if self.hand_back.take().is_some() && self.mode == GuidanceMode::Replace {
                    self.takeover = true;
                    self.frozen_exercise = Some(self.exercise_tick(self.last_arrival));
                }
                self.state = TeleopState::Holding;
            }
        }
    }

    fn on_lease_end(&mut self, end: LeaseEnd) {
        self.arbiter.on_revoke();
        self.goal = None;
        match self.state {
            TeleopState::Idle | TeleopState::Lost | TeleopState::HandingBack => {}
            TeleopState::Leased => self.state = TeleopState::Idle,
            TeleopState::Active | TeleopState::Holding => {
                self.state = TeleopState::Lost;
                self.counts.lost += (end != LeaseEnd::Released) as u64;
                // A release is the operator's own: the exercise takes over again at once.
                self.hand_back_requested = end == LeaseEnd::Released;
            }
        }
    }

    /// The reference of tick `tick` (steps are one tick apart; the exercise's clock starts at
    /// the first).
    pub fn step(&mut self, plan: &ExercisePlan, tick: u64, dt: f64) -> TeleopOutput {
        let k = self.exercise_tick(tick);
        let ex = plan.at(k);
        if std::mem::take(&mut self.takeover) {
            let from = self.taken_over(&ex);
            self.shaper.reset(from);
        }
        if self.state == TeleopState::Active
            && tick.saturating_sub(self.last_arrival) >= self.stale_ticks
        {
            self.state = TeleopState::Holding;
            self.counts.stale += 1;
        }
        // The state this tick is computed in (a change the step makes shows from the next).
        let state = self.state;
        let (reference, status, step_flags) = match (self.geometry, self.state) {
            (None, _) | (_, TeleopState::Idle | TeleopState::Leased) => {
                (ex, ServoStatus::NoWarning, 0)
            }
            (Some(_), TeleopState::HandingBack) => self.blend_step(plan, tick, dt),
            (Some(g), _) => match self.mode {
                GuidanceMode::Replace => self.replace_step(&g, ex, dt),
                GuidanceMode::Overlay => self.overlay_step(&g, ex, dt),
            },
        };
        let (h, n) = &mut self.history;
        *h = [reference.endpoint, h[0], h[1]];
        *n = (*n + 1).min(3);
        let flags = self.pending_flags | step_flags;
        self.pending_flags = 0;
        self.counts.braked_ticks += (flags & flags::BRAKED != 0) as u64;
        self.counts.clamped_ticks +=
            (flags & (flags::VELOCITY_CLAMPED | flags::TARGET_CLAMPED) != 0) as u64;
        TeleopOutput {
            reference,
            exercise_tick: self.exercise_tick(tick),
            state,
            status,
            flags,
            applied_seq: std::mem::take(&mut self.applied_seq),
        }
    }

    /// The velocity goal of the state now, in the shaper's space (absolute or offset), and
    /// whether a target had to be clamped.
    fn desired(&self, g: &Geometry, ex: &Kinematic, dt: f64) -> (Vec2, u8) {
        let overlay = self.mode == GuidanceMode::Overlay;
        let goal = match (self.state, self.goal) {
            (TeleopState::Active, goal) => goal,
            // A target is idempotent: a held replace stream still reaches it.
            (TeleopState::Holding, Some(goal @ StoredGoal::Target(_))) if !overlay => Some(goal),
            _ => None,
        };
        let Some(goal) = goal else {
            return if overlay {
                // The fade: the offset decays with τ, through the shaper's bounds.
                (-self.shaper.state().p / self.fade_tau_s, 0)
            } else {
                (Vec2::zeros(), 0)
            };
        };
        let here = if overlay {
            ex.p + self.shaper.state().p
        } else {
            self.shaper.state().p
        };
        match goal {
            StoredGoal::CartesianVelocity(v) => (v, 0),
            StoredGoal::JointVelocity(w) => {
                let j = self
                    .model
                    .inverse(&here)
                    .map(|theta| self.model.jacobian(&theta))
                    .unwrap_or_else(|_| crate::robot::Mat2::zeros());
                (j * w, 0)
            }
            StoredGoal::Target(point) => self.toward(g, &point, ex, overlay, dt),
        }
    }

    /// The velocity toward a target (clamped into the workspace; in overlay, to the offset
    /// it implies, clamped to the disk), with the flags of what was clamped.
    fn toward(
        &self,
        g: &Geometry,
        point: &Vec2,
        ex: &Kinematic,
        overlay: bool,
        dt: f64,
    ) -> (Vec2, u8) {
        let inside = g.workspace.project(point);
        let mut f = flag((inside - point).norm() > 1e-9, flags::TARGET_CLAMPED);
        let target = if overlay {
            let offset = inside - ex.p;
            let clamped = clamp_norm(offset, g.overlay.radius);
            f |= flag(clamped != offset, flags::OFFSET_CLAMPED);
            clamped
        } else {
            inside
        };
        (self.shaper.desired_velocity(Goal::Target(target), dt).0, f)
    }

    fn replace_step(
        &mut self,
        g: &Geometry,
        ex: JointReference,
        dt: f64,
    ) -> (JointReference, ServoStatus, u8) {
        let ex_c = cartesian(&self.model, &ex);
        let (v, mut f) = self.desired(g, &ex_c, dt);
        let (v_des, clamped) = self.shaper.desired_velocity(Goal::Velocity(v), dt);
        let p = self.shaper.state().p;
        let (scale, status) = g.workspace.singularity_scale(&p, &v_des);
        f |= flag(clamped, flags::VELOCITY_CLAMPED) | flag(scale < 1.0, flags::SINGULARITY_SCALED);
        let shaped = self.shaper.step(v_des * scale, &g.workspace, dt);
        f |= flag(shaped.braked, flags::BRAKED);
        let s = self.shaper.state();
        if self.state == TeleopState::Lost && s.v == Vec2::zeros() {
            self.maybe_begin_hand_back();
        }
        let status = if shaped.braked {
            ServoStatus::JointBound
        } else {
            status
        };
        (self.joint_reference(&s, &ex), status, f)
    }

    fn overlay_step(
        &mut self,
        g: &Geometry,
        ex: JointReference,
        dt: f64,
    ) -> (JointReference, ServoStatus, u8) {
        let ex_c = cartesian(&self.model, &ex);
        let mut f = 0;
        if self.state == TeleopState::Active {
            self.fade = None;
            let (v, goal_flags) = self.desired(g, &ex_c, dt);
            let (v_des, clamped) = self.shaper.desired_velocity(Goal::Velocity(v), dt);
            let shaped = self.shaper.step(v_des, &g.overlay, dt);
            f = goal_flags
                | flag(clamped, flags::VELOCITY_CLAMPED)
                | flag(shaped.braked, flags::OFFSET_CLAMPED);
        } else {
            self.fade_step(&g.overlay, dt);
        }
        let o = self.shaper.state();
        if o == Kinematic::default() {
            // Nothing on the exercise: it runs as it is, bit for bit.
            if self.state == TeleopState::Lost {
                self.state = TeleopState::Idle;
            }
            return (ex, ServoStatus::NoWarning, f);
        }
        let sum = Kinematic {
            p: ex_c.p + o.p,
            v: ex_c.v + o.v,
            a: ex_c.a + o.a,
        };
        (self.joint_reference(&sum, &ex), ServoStatus::NoWarning, f)
    }

    /// The overlay's fade once the stream stops: the offset's velocity brakes to rest, then
    /// the offset blends to zero (minimum jerk over 2.5τ: ≤ 5 % of it is left at 3τ).
    fn fade_step(&mut self, disk: &Disk, dt: f64) {
        let o = self.shaper.state();
        if self.fade.is_none() {
            if o.v != Vec2::zeros() {
                self.shaper.step(Vec2::zeros(), disk, dt);
                return;
            }
            if o.p == Vec2::zeros() {
                self.shaper.reset(Kinematic::default());
                return;
            }
            self.fade = Some(Blend::new(
                o.p,
                Vec2::zeros(),
                2.5 * self.fade_tau_s,
                &self.limits,
                dt,
            ));
        }
        match self.fade.as_mut().and_then(|b| b.step(dt)) {
            // Kept by differences, as the shaper's own steps are, so that a command during the
            // fade continues it without a step in the acceleration.
            Some(k) => {
                let v = (k.p - o.p) / dt;
                self.shaper.reset(Kinematic {
                    p: k.p,
                    v,
                    a: (v - o.v) / dt,
                })
            }
            None => {
                self.fade = None;
                self.shaper.reset(Kinematic::default());
            }
        }
    }

    fn maybe_begin_hand_back(&mut self) {
        if !(self.hand_back_requested || self.lost_action == LostAction::HandBack) {
            return;
        }
        self.hand_back_requested = false;
        self.state = TeleopState::HandingBack;
        self.counts.hand_backs += 1;
        // Re-phased on the next step: the move is planned there.
        self.hand_back = None;
    }

    fn blend_step(
        &mut self,
        plan: &ExercisePlan,
        tick: u64,
        dt: f64,
    ) -> (JointReference, ServoStatus, u8) {
        let hb = match self.hand_back {
            Some(hb) => hb,
            None => {
                let hold = self.shaper.state().p;
                let k = nearest_phase(plan.lap_ticks(), |k| plan.at(k).endpoint, &hold);
                let to = plan.at(k).endpoint;
                HandBack::Moving(Blend::new(hold, to, self.hand_back_s, &self.limits, dt), k)
            }
        };
        let (next, motion) = match hb {
            HandBack::Moving(mut b, k) => match b.step(dt) {
                Some(m) => (Some(HandBack::Moving(b, k)), Some(m)),
                None => {
                    let mut r = PhaseRamp::new(k, self.hand_back_ramp_s, dt);
                    let m = r.step(plan.exercise(), &self.model, dt);
                    (Some(HandBack::Ramping(r)), m)
                }
            },
            HandBack::Ramping(mut r) => {
                let m = r.step(plan.exercise(), &self.model, dt);
                (Some(HandBack::Ramping(r)), m)
            }
        };
        self.hand_back = next;
        match (motion, next) {
            (Some(m), _) => {
                let fallback = plan.at(self.exercise_tick(tick));
                (
                    self.joint_reference(&m, &fallback),
                    ServoStatus::NoWarning,
                    0,
                )
            }
            (None, Some(HandBack::Ramping(r))) => {
                // The clock runs at its pace again: the exercise's own reference from here on.
                self.hand_back = None;
                self.frozen_exercise = None;
                self.exercise_offset = r.end_tick() as i64 + 1 - tick as i64;
                self.state = TeleopState::Idle;
                let ex = plan.at(self.exercise_tick(tick));
                (ex, ServoStatus::NoWarning, 0)
            }
            (None, _) => (plan.at(self.exercise_tick(tick)), ServoStatus::NoWarning, 0),
        }
    }

    /// The joint reference of an end-point motion (the exercise's if IK fails, which a point
    /// of the workspace cannot).
    fn joint_reference(&self, k: &Kinematic, fallback: &JointReference) -> JointReference {
        match self.model.inverse_trig(&k.p) {
            Ok((theta, trig)) => joint_motion(&self.model, k.p, theta, &trig, &k.v, &k.a),
            Err(_) => *fallback,
        }
    }
}
