//! The compliant PD on the exercise's path, `τ = K_p e + K_d ė` with e = θ_r − θ and the gains
//! of `[assist_pd]`: no admittance, no impedance, no learning. It is the fixed counterpart of
//! the assist-as-needed controllers, which add their learned assistance to this same PD.

use super::law::ControlLaw;
use super::law::{ImpedanceInput, ImpedanceOutput};
use super::pd::Pd;
use crate::robot::Vec2;

/// The law: nothing beyond the PD.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NoAssistance;

impl ControlLaw for NoAssistance {
    fn step(&mut self, x: &ImpedanceInput, pd: &Pd, _dt: f64) -> ImpedanceOutput {
        ImpedanceOutput::assisted(x, pd, Vec2::zeros())
    }

    fn clone_box(&self) -> Box<dyn ControlLaw> {
        Box::new(*self)
    }
}
