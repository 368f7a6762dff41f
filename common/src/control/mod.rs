//! The controllers, composed from the stages of the paper's block diagrams (figs. 2 and 3):
//!
//! ```text
//! θ_r ─► admittance (eq. 19) ─θ_d─► PD (eq. 17) ─┐
//!          ▲ τ̂_h                                  + ─► τ = τ_PD + τ_i ─► limits ─► plant
//!          │               impedance (eq. 30 | 33) ┘
//!          └─────────── ESO (eqs. 25–28) ◄──────────────── θ
//! ```
//!
//! - **HIPC** (baseline): fixed impedance, eq. 30, with the algebraic loop resolved.
//! - **HAIPC** (proposed): adaptive impedance τ_i = D̂ė + K̂e with RLS, eqs. 33–36.
//!
//! Beside them, the assist-as-needed baselines of the rehabilitation literature. They track θ_r
//! itself (no admittance: θ_d = θ_r) with the compliant PD of `[assist_pd]`, and add a learned
//! assistance in the impedance's place:
//!
//! - **compliant PD**: no assistance, the fixed counterpart of the two below;
//! - **AAN-E**: error-based, learned per movement with forgetting (Emken et al. 2007,
//!   [`error_based_assist`]);
//! - **AAN-W**: model-based, adaptive basis functions with force decay (Wolbrecht et al. 2008,
//!   [`model_based_assist`]).
//!
//! Each is a [`registry::ControlLaw`] with an entry in [`registry::BUILT_IN`], the one list of
//! controllers.
//!
//! Total torque τ = τ_PD + τ_i (not written in the paper; read from its block diagrams). The
//! controller uses the measured θ for position errors and the ESO's θ̂̇ for velocities.

pub mod admittance;
pub mod compliant_pd;
pub mod controllers_file;
pub mod entry;
pub mod error_based_assist;
pub mod impedance;
pub mod law;
pub mod model_based_assist;
pub mod pd;
pub mod plugin_sections;
pub mod registry;
pub mod rls;

use crate::exercise::{ExercisePlan, JointReference};
use crate::robot::Vec2;
use crate::safety::{ControllerFault, EstimatorFault, LimitFlags, Limits, LimitsConfig};
use crate::teleop::{Teleop, TeleopInput, TeleopOutput, Verdict};
use admittance::{Admittance, AdmittanceInput, DesiredMotion};
use entry::LawContext;
use law::{ControlLaw, DesiredMotionSource};
use law::{ImpedanceInput, ImpedanceOutput};
use pd::Pd;
use registry::ControllerKind;
use rehab_wire::samples::{a, v, Estimate, Sample, TorqueCommand};

/// What the controller reads at tick k.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ControllerInput {
    /// The tick k (t_k = k·Δt).
    pub tick: u64,
    /// The measured joint angles θ, rad.
    pub theta: Vec2,
    /// The ESO's joint velocities θ̂̇, rad/s.
    pub theta_hat_dot: Vec2,
    /// The ESO's patient torque τ̂_h, N·m.
    pub tau_h_hat: Vec2,
}

/// What the controller computes at tick k, for the command and the record.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ControllerOutput {
    /// The exercise's reference θ_r at t_k.
    pub reference: JointReference,
    /// The admittance's desired motion θ_d.
    pub desired: DesiredMotion,
    /// The command after the safety shaping.
    pub tau: Vec2,
    /// The PD term τ_PD, N·m.
    pub tau_pd: Vec2,
    /// The impedance term and its current parameters.
    pub impedance: ImpedanceOutput,
    /// Which limits shaped `tau`.
    pub limits: LimitFlags,
    /// What was wrong with the input or the output (the plant then stops).
    pub fault: Option<ControllerFault>,
    /// What remote guidance did to the reference, where the controller has a teleop stage.
    pub teleop: Option<TeleopOutput>,
}

/// A controller (HIPC or HAIPC): admittance → PD + impedance → the safety shaping.
#[derive(Debug, Clone)]
pub struct Controller {
    pub(crate) kind: ControllerKind,
    pub(crate) plan: ExercisePlan,
    pub(crate) admittance: Admittance,
    pub(crate) pd: Pd,
    pub(crate) law: Box<dyn ControlLaw>,
    pub(crate) limits: Limits,
    pub(crate) prev_tau: Vec2,
    /// Remote guidance of the reference (the controller process's; none in studies).
    pub(crate) teleop: Option<Box<Teleop>>,
}

impl Controller {
    /// The controller of this kind, its law built from `ctx` (the controllers file, the robot,
    /// the period, the exercise plan, which it keeps), shaping within `limits`. A session's is
    /// built by `crate::assembly::controller`.
    pub fn build(kind: ControllerKind, ctx: &LawContext, limits: &LimitsConfig) -> Controller {
        let c = ctx.controllers;
        Controller {
            kind,
            plan: ctx.plan.clone(),
            admittance: Admittance::new(&c.admittance),
            pd: Pd::new(c.pd_of(kind)),
            law: (kind.entry().build)(ctx),
            limits: Limits::new(limits),
            prev_tau: Vec2::zeros(),
            teleop: None,
        }
    }

    /// The same controller with remote guidance of its reference (TELEOP.md T1): the stage's
    /// reference replaces the exercise's, or offsets it.
    pub fn with_teleop(mut self, teleop: Teleop) -> Controller {
        self.teleop = Some(Box::new(teleop));
        self
    }

    /// The teleop stage, if it has one.
    pub fn teleop(&self) -> Option<&Teleop> {
        self.teleop.as_deref()
    }

    /// Takes an operator's input before tick `tick` is stepped; without a teleop stage every
    /// command is refused as not allowed.
    pub fn receive_teleop(&mut self, input: &TeleopInput, tick: u64) -> Verdict {
        match (self.teleop.as_mut(), input) {
            (Some(t), _) => t.receive(input, tick),
            (None, TeleopInput::Command(_)) => {
                Verdict::Rejected(crate::teleop::Rejection::RemoteGuidanceNotAllowed)
            }
            (None, _) => Verdict::Noted,
        }
    }

    /// The reference of tick k: the exercise's, or the teleop stage's.
    fn reference(&mut self, tick: u64, dt: f64) -> (JointReference, Option<TeleopOutput>) {
        match self.teleop.as_mut() {
            None => (self.plan.at(tick), None),
            Some(t) => {
                let out = t.step(&self.plan, tick, dt);
                (out.reference, Some(out))
            }
        }
    }

    /// Which controller it is.
    pub fn kind(&self) -> ControllerKind {
        self.kind
    }

    /// τ for tick k (non-finite inputs give a zero torque and a fault).
    pub fn step(&mut self, x: &ControllerInput, dt: f64) -> ControllerOutput {
        let fault = if !x.theta.iter().all(|v| v.is_finite()) {
            Some(ControllerFault::NonFiniteJointAngle)
        } else if !x.theta_hat_dot.iter().all(|v| v.is_finite()) {
            Some(ControllerFault::NonFiniteVelocityEstimate)
        } else if !x.tau_h_hat.iter().all(|v| v.is_finite()) {
            Some(ControllerFault::NonFiniteTorqueEstimate)
        } else {
            None
        };
        let (reference, teleop) = self.reference(x.tick, dt);
        if let Some(fault) = fault {
            // Do not feed NaN into the stages' memory; command zero and let the plant stop.
            return ControllerOutput {
                teleop,
                ..self.faulted(reference, fault)
            };
        }
        let desired = match self.kind.entry().desired {
            DesiredMotionSource::Admittance => self.admittance.step(
                &AdmittanceInput {
                    reference,
                    tau_h_hat: x.tau_h_hat,
                },
                dt,
            ),
            DesiredMotionSource::Reference => DesiredMotion {
                theta_d: reference.theta_r,
                theta_d_dot: reference.theta_r_dot,
                theta_d_ddot: reference.theta_r_ddot,
            },
        };
        let e = desired.theta_d - x.theta;
        let e_dot = desired.theta_d_dot - x.theta_hat_dot;
        let tau_pd = self.pd.step(&e, &e_dot);
        let input = ImpedanceInput {
            tick: x.tick,
            e,
            e_dot,
            theta_d_ddot: desired.theta_d_ddot,
            theta: x.theta,
            theta_dot: x.theta_hat_dot,
            tau_h_hat: x.tau_h_hat,
            tau_pd,
        };
        let impedance = self.law.step(&input, &self.pd, dt);
        if !impedance.tau.iter().all(|v| v.is_finite()) {
            return self.faulted(reference, ControllerFault::NonFiniteTorque);
        }
        let (tau, limits) = self.limits.shape(&impedance.tau, &self.prev_tau, dt);
        self.prev_tau = tau;
        ControllerOutput {
            reference,
            desired,
            tau,
            tau_pd,
            impedance,
            limits,
            fault: None,
            teleop,
        }
    }

    fn faulted(&mut self, reference: JointReference, fault: ControllerFault) -> ControllerOutput {
        let zero = Vec2::zeros();
        self.prev_tau = zero;
        ControllerOutput {
            reference,
            desired: DesiredMotion {
                theta_d: reference.theta_r,
                theta_d_dot: zero,
                theta_d_ddot: zero,
            },
            tau: zero,
            tau_pd: zero,
            impedance: ImpedanceOutput {
                tau: zero,
                tau_i: zero,
                d_hat: zero,
                k_hat: zero,
            },
            limits: LimitFlags::default(),
            fault: Some(fault),
            teleop: None,
        }
    }

    /// The controller process's stage: Estimate of tick k in, TorqueCommand of tick k out.
    /// An estimate that carries a fault code, or any corrupt field (checked whole, not only
    /// the fields the law reads), is a fault command: zero torque, and the plant stops.
    pub fn step_sample(&mut self, est: &Estimate, dt: f64) -> TorqueCommand {
        let input_fault = match (EstimatorFault::from_code(est.fault), est.fault) {
            (_, 0) => est
                .first_corrupt_field()
                .map(|_| ControllerFault::CorruptEstimate),
            (Some(e), _) => Some(ControllerFault::Estimator(e)),
            (None, _) => Some(ControllerFault::CorruptEstimate),
        };
        let out = match input_fault {
            Some(fault) => self.faulted(self.plan.at(est.tick), fault),
            None => self.step(
                &ControllerInput {
                    tick: est.tick,
                    theta: v(est.theta),
                    theta_hat_dot: v(est.theta_hat_dot),
                    tau_h_hat: v(est.tau_h_hat),
                },
                dt,
            ),
        };
        self.command(est.tick, &out)
    }

    /// The fault command for tick `tick`: zero torque with the fault code (a stage relay sends
    /// it when its input broke sequence).
    pub fn fault_command(&mut self, tick: u64, fault: ControllerFault) -> TorqueCommand {
        let out = self.faulted(self.plan.at(tick), fault);
        self.command(tick, &out)
    }

    fn command(&self, tick: u64, out: &ControllerOutput) -> TorqueCommand {
        TorqueCommand {
            tick,
            timestamp_ns: 0,
            tau: a(&out.tau),
            theta_r: a(&out.reference.theta_r),
            endpoint_r: a(&out.reference.endpoint),
            theta_d: a(&out.desired.theta_d),
            theta_d_dot: a(&out.desired.theta_d_dot),
            tau_pd: a(&out.tau_pd),
            tau_i: a(&out.impedance.tau_i),
            d_hat: a(&out.impedance.d_hat),
            k_hat: a(&out.impedance.k_hat),
            limit_flags: out.limits.0,
            fault: out.fault.map_or(0, ControllerFault::code),
            teleop_state: out.teleop.map_or(0, |t| t.state as u8),
            teleop_status: out.teleop.map_or(0, |t| t.status as i8),
            teleop_flags: out.teleop.map_or(0, |t| t.flags),
            _reserved: [0; 3],
        }
    }
}
