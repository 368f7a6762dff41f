//! The control library of the rehab robot and the types its processes share.
//!
//! The module tree follows the paper's block diagram — plant → estimator → controller → plant,
//! with the supervisor watching:
//!
//! - [`robot`]: kinematics (eq. 6) and dynamics (eq. 10/13/15, corrected), RK4 integration;
//! - [`exercise`]: the end-point ellipse as the joint reference θ_r;
//! - [`patient`]: the virtual patient (stiff contact, eq. 32; a torque source; or a patient who
//!   learns, and slacks, from movement to movement);
//! - [`plant`]: the simulated arm plus patient, with the plant-side safety enforcement;
//! - [`estimator`]: the ESO (eqs. 25–28, corrected) estimating τ̂_h;
//! - [`control`]: admittance (eq. 19), PD (eq. 17), impedance (eq. 30 / eqs. 33–36), HIPC, HAIPC;
//!   beside them the assist-as-needed baselines (Emken 2007, Wolbrecht 2008) and their fixed
//!   counterpart, the compliant PD;
//! - [`trial_learning`]: the trial-to-trial learning of a command along a repeated movement
//!   (Emken 2007), which AAN-E and the learning patient share;
//! - [`safety`]: limits, the command watchdog, the plant's deadline decision, stop reasons;
//! - [`session`]: the session state machine; [`commands`]: the clinician-command decision table;
//! - [`metrics`], [`sim`]: the session's figures and the in-process closed loop;
//! - [`outcomes`]: the measures therapists report per movement (SPARC, LDLJ, range of motion,
//!   workspace area, assistance);
//! - [`stages`]: the estimator and controller as their processes run them (and replay);
//! - [`samples`], [`config`]: what crosses process boundaries, and the typed configuration;
//! - [`sensor`]: optional encoder noise, for robustness studies; [`faults`]: the fault tests'
//!   injection plans (off unless a test asks).
//!
//! Every stage is a plain struct with a `step(&mut self, input, dt) -> output`: no clock, no
//! allocation, no I/O. The services only wire stages to transports.

// Others build on this crate: every public item says what it is.
#![deny(missing_docs)]

pub mod batch;
pub mod commands;
pub mod config;
pub mod control;
pub mod estimator;
pub mod exercise;
pub mod faults;
pub mod metrics;
pub mod outcomes;
pub mod patient;
pub mod plant;
pub mod robot;
pub mod safety;
pub mod samples;
pub mod sensor;
pub mod session;
pub mod sim;
pub mod stages;
pub mod trial_learning;
