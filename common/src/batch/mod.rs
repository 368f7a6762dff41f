//! Batched simulation: four sessions stepped at once, one per lane of [`lanes::F4`], each to
//! the bit of [`crate::sim::Simulation::run_observed`] (the studies' speed, issue #23).
//!
//! A lane runs the same stages in the same order as the scalar loop — plant (RK4 + patient,
//! behind the enforcement layer's checks), ESO, controller (admittance → PD + impedance →
//! the limits' shaping), metrics — on the path where the session runs on: every field of
//! every sample plausible, the command within what the plant accepts unshaped, no state
//! limit reached. Every check is made, per lane, per tick. A lane whose session leaves that
//! path (a stop, a corrupt value, a command the plant would clamp) is set aside and its
//! session run again from its start by the scalar loop, which then takes the stop exactly as
//! a session alone would. Sessions the lanes do not cover (other laws, the lumped ESO,
//! HIPC's delayed feedback, sessions already started) run scalar from the start. So the
//! outcome of every session is the scalar loop's, whichever path ran it, and tests hold
//! both paths to it.

pub mod lanes;
mod session;

use std::any::Any;

use crate::control::impedance::{AdaptiveImpedance, FixedImpedance};
use crate::control::law::{AccelerationFeedback, ControlLaw};
use crate::metrics::SessionMetrics;
use crate::plant::PlantMode;
use crate::sim::Simulation;
use lanes::LANES;
use rehab_wire::samples::v;

/// A control law's lane-wise form ([`lane_form`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum LaneLaw {
    /// HIPC with the nominal-model acceleration feedback.
    Fixed(FixedImpedance),
    /// HAIPC.
    Adaptive(AdaptiveImpedance),
}

/// The law's parameters and state for the lanes, if the lanes have its form: found by the
/// law's type, so the laws know nothing of the batch. `None` runs its sessions one by one.
pub fn lane_form(law: &dyn ControlLaw) -> Option<LaneLaw> {
    let law: &dyn Any = law;
    if let Some(f) = law.downcast_ref::<FixedImpedance>() {
        return (f.feedback == AccelerationFeedback::NominalModel).then_some(LaneLaw::Fixed(*f));
    }
    law.downcast_ref::<AdaptiveImpedance>()
        .map(|a| LaneLaw::Adaptive(*a))
}

/// What a session of a batch gives: its metrics, eq. 18's IAE against both references, and
/// how it ended.
#[derive(Debug, Clone, PartialEq)]
pub struct Outcome {
    /// The session's metrics.
    pub metrics: SessionMetrics,
    /// Σ(|e_x| + |e_y|)·Δt with e = p(θ_d) − p(θ) (the GA's default fitness).
    pub iae_desired: f64,
    /// The same against p(θ_r).
    pub iae_reference: f64,
    /// Whether the plant ended in protective stop.
    pub protective_stop: bool,
    /// Whether the lanes ran it to the end (false: the scalar loop did).
    pub batched: bool,
}

/// Runs one session alone, as [`Simulation::run_observed`] with the IAE beside it: the
/// reference every lane equals.
pub fn run_scalar(mut sim: Simulation) -> Outcome {
    let dt = sim.dt;
    let (mut iae_desired, mut iae_reference) = (0.0, 0.0);
    let metrics = sim.run_observed(|r, m| {
        let p = v(r.joint_state.endpoint);
        let e = m.endpoint_desired() - p;
        iae_desired += (e[0].abs() + e[1].abs()) * dt;
        let e = v(r.command.endpoint_r) - p;
        iae_reference += (e[0].abs() + e[1].abs()) * dt;
    });
    Outcome {
        metrics,
        iae_desired,
        iae_reference,
        protective_stop: matches!(sim.plant.mode(), PlantMode::ProtectiveStop(_)),
        batched: false,
    }
}

/// Runs every session, four at a time where the lanes cover them, on the calling thread.
/// The outcomes are in the sessions' order and each is [`run_scalar`]'s.
pub fn run(sims: Vec<Simulation>) -> Vec<Outcome> {
    let mut out: Vec<Option<Outcome>> = vec![None; sims.len()];
    // Sessions waiting for a full group, by what they must share.
    let mut groups: Vec<(session::Key, Vec<(usize, Simulation)>)> = Vec::new();
    for (i, sim) in sims.into_iter().enumerate() {
        let Some(key) = session::key(&sim) else {
            out[i] = Some(run_scalar(sim));
            continue;
        };
        let g = match groups.iter().position(|(k, _)| *k == key) {
            Some(g) => g,
            None => {
                groups.push((key, Vec::with_capacity(LANES)));
                groups.len() - 1
            }
        };
        groups[g].1.push((i, sim));
        if groups[g].1.len() == LANES {
            run_group(std::mem::take(&mut groups[g].1), &mut out);
        }
    }
    // What is left forms partial groups (their idle lanes repeat a session).
    for (_, group) in groups {
        if !group.is_empty() {
            run_group(group, &mut out);
        }
    }
    out.into_iter()
        .map(|o| o.expect("every session ran"))
        .collect()
}

fn run_group(group: Vec<(usize, Simulation)>, out: &mut [Option<Outcome>]) {
    let n = group.len();
    let sims: Vec<&Simulation> = (0..LANES).map(|l| &group[l.min(n - 1)].1).collect();
    let lanes = session::run_lanes(&sims);
    for (l, (i, sim)) in group.into_iter().enumerate() {
        out[i] = Some(match &lanes[l] {
            Some(done) => done.clone(),
            None => run_scalar(sim),
        });
    }
}

#[cfg(test)]
mod tests;
