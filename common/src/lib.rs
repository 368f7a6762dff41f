//! The control library of the rehab robot and the types its processes share.
//!
//! The module tree follows the paper's block diagram — plant → estimator → controller → plant,
//! with the supervisor watching — in layers, each naming only those below it (no module cycle:
//! `scripts/module-cycles`, run by `scripts/lint`):
//!
//! - **leaves**: [`math`] (two-joint vectors, 2×2 solves, sin/cos), [`check`] (the config's
//!   rules and errors), [`codes`] (stop reasons, fault codes, plant modes: the wire codes);
//! - **wire and interfaces**: [`samples`] (what crosses process boundaries), [`driver`] (the
//!   driver lifecycle), [`session`] (the session state machine), [`faults`] (the fault tests'
//!   injection plans, off unless a test asks);
//! - **the model**: [`robot`] (kinematics, eq. 6; dynamics, eq. 10/13/15 corrected; RK4),
//!   [`exercise`] (the end-point ellipse as θ_r), [`patient`] (stiff contact, eq. 32; a torque
//!   source; a patient who learns, and slacks), [`trial_learning`] (Emken 2007's trial-to-trial
//!   learning, shared by AAN-E and the learning patient), [`sensor`] (encoder noise);
//! - **control**: [`safety`] (limits, the command watchdog, the plant's deadline), [`estimator`]
//!   (the ESO, eqs. 25–28 corrected), [`control`] (admittance, eq. 19; PD, eq. 17; impedance,
//!   eq. 30 / eqs. 33–36; the law interface apart from the list of laws), [`plant`] (the
//!   simulated arm and the enforcement layer around any driver);
//! - **the session**: [`config`] (the typed configuration, each stage's section declared beside
//!   its stage), [`assembly`] (the stages of a session built from its config), [`metrics`],
//!   [`outcomes`] (SPARC, LDLJ, range of motion, workspace, assistance), [`commands`] (the
//!   clinician-command table), [`sim`] (the in-process closed loop), [`stages`] (the estimator
//!   and controller as their processes run them, and replay), [`batch`] (four sessions in SIMD
//!   lanes, for the studies).
//!
//! Every stage is a plain struct with a `step(&mut self, input, dt) -> output`: no clock, no
//! allocation, no I/O. The services only wire stages to transports.

// Others build on this crate: every public item says what it is.
#![deny(missing_docs)]

// The bottom layer, its own crate (Cargo refuses an arrow back up); re-exported under the
// paths its users know.
pub use rehab_wire::{check, codes, driver, faults, math, samples, session};

pub mod assembly;
pub mod batch;
pub mod commands;
pub mod config;
pub mod control;
pub mod estimator;
pub mod exercise;
pub mod metrics;
pub mod outcomes;
pub mod patient;
pub mod plant;
pub mod robot;
pub mod safety;
pub mod sensor;
pub mod sim;
pub mod stages;
pub mod teleop;
pub mod trial_learning;
