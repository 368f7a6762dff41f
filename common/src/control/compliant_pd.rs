//! The compliant PD on the exercise's path, `τ = K_p e + K_d ė` with e = θ_r − θ and the gains
//! of `[assist_pd]`: no admittance, no impedance, no learning. It is the fixed counterpart of
//! the assist-as-needed controllers, which add their learned assistance to this same PD.

use super::impedance::{ImpedanceInput, ImpedanceOutput};
use super::pd::Pd;
use super::registry::{ControlLaw, DesiredMotionSource, Entry, PdSection};
use crate::robot::Vec2;

/// The registry's entry.
pub const ENTRY: Entry = Entry {
    id: "compliant-pd",
    name: "PD",
    summary: "a compliant PD on the path (the AAN controllers' fixed counterpart)",
    color_rgb: [127, 127, 127],
    desired: DesiredMotionSource::Reference,
    pd: PdSection::Assist,
    state_names: ["K_d", "K_p"],
    build: |_| Box::new(NoAssistance),
    check_section: None,
};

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
