//! The law interface: what a control law is ([`ControlLaw`], a pure stage in the impedance's
//! place of the block diagram) and what it sees and computes at a tick ([`ImpedanceInput`],
//! [`ImpedanceOutput`]). A law's module names this and what it computes with; how a law is
//! built and listed is [`super::entry`], the list itself [`super::registry`].

use std::any::Any;
use std::fmt;

use super::pd::Pd;
use rehab_wire::math::Vec2;

/// A control law: a pure stage, `step` once per tick (no clock, no allocation, no I/O).
///
/// `Any` lets the batched simulation find the laws it has a lane-wise form of by their type
/// (`crate::batch`); every other law runs its sessions one by one.
pub trait ControlLaw: fmt::Debug + Send + Any {
    /// τ (before the safety shaping) for tick k, its own term and its two named states.
    fn step(&mut self, x: &ImpedanceInput, pd: &Pd, dt: f64) -> ImpedanceOutput;

    /// A copy, with its state (a study clones a session's controller).
    fn clone_box(&self) -> Box<dyn ControlLaw>;
}

impl Clone for Box<dyn ControlLaw> {
    fn clone(&self) -> Self {
        self.clone_box()
    }
}

/// Where a controller's desired motion θ_d comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DesiredMotionSource {
    /// The admittance (eq. 19), driven by the ESO's τ̂_h: the paper's controllers.
    Admittance,
    /// The exercise's θ_r itself: the assist-as-needed controllers.
    Reference,
}

/// Where the fixed impedance takes θ̈ from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AccelerationFeedback {
    /// Resolve the algebraic loop with the nominal model (ERRATA; the only stable choice).
    NominalModel,
    /// Use the nominal-model acceleration of the previous tick: unstable, kept only so that a
    /// test can show it diverges. Not selectable from the configuration.
    OneStepDelayed,
}

/// What an impedance law sees at one tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImpedanceInput {
    /// The tick k (t_k = k·Δt).
    pub tick: u64,
    /// e = θ_d − θ (measured θ).
    pub e: Vec2,
    /// ė = θ̇_d − θ̂̇ (ESO velocity).
    pub e_dot: Vec2,
    /// θ̈_d, the admittance's desired acceleration, rad/s².
    pub theta_d_ddot: Vec2,
    /// The measured joint angles θ, rad.
    pub theta: Vec2,
    /// The ESO's joint velocities θ̂̇, rad/s (for the nominal model's Ĉθ̇).
    pub theta_dot: Vec2,
    /// The ESO's patient torque τ̂_h, N·m.
    pub tau_h_hat: Vec2,
    /// The PD term τ_PD this tick, N·m.
    pub tau_pd: Vec2,
}

/// What an impedance law computes at one tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImpedanceOutput {
    /// τ = τ_PD + τ_i, before the safety shaping.
    pub tau: Vec2,
    /// The impedance term τ_i, N·m.
    pub tau_i: Vec2,
    /// The impedance's current damping (fixed: D_i; adaptive: D̂; assist-as-needed: the PD's K_d).
    pub d_hat: Vec2,
    /// The impedance's current stiffness (fixed: K_i; adaptive: K̂; assist-as-needed: K_p).
    pub k_hat: Vec2,
}

impl ImpedanceOutput {
    /// An assist-as-needed law's output: τ = τ_PD + its assistance, the PD's gains as its states.
    pub fn assisted(x: &ImpedanceInput, pd: &Pd, tau_i: Vec2) -> ImpedanceOutput {
        ImpedanceOutput {
            tau: x.tau_pd + tau_i,
            tau_i,
            d_hat: pd.kd,
            k_hat: pd.kp,
        }
    }
}
