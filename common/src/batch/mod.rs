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

use crate::control::impedance::{AdaptiveImpedance, FixedImpedance};
use crate::metrics::SessionMetrics;
use crate::plant::PlantMode;
use crate::samples::v;
use crate::sim::Simulation;
use lanes::LANES;

/// A control law's lane-wise form ([`crate::control::registry::ControlLaw::lane_form`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum LaneLaw {
    /// HIPC with the nominal-model acceleration feedback.
    Fixed(FixedImpedance),
    /// HAIPC.
    Adaptive(AdaptiveImpedance),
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
    let mut pending: Vec<(usize, Simulation)> = Vec::new();
    for (i, sim) in sims.into_iter().enumerate() {
        match session::key(&sim) {
            None => out[i] = Some(run_scalar(sim)),
            Some(key) => {
                pending.push((i, sim));
                let same: Vec<usize> = (0..pending.len())
                    .filter(|&j| session::key(&pending[j].1) == Some(key))
                    .collect();
                if same.len() == LANES {
                    let group: Vec<(usize, Simulation)> =
                        take(&mut pending, &same).into_iter().collect();
                    run_group(group, &mut out);
                }
            }
        }
    }
    // What is left forms partial groups (their idle lanes repeat a session).
    while let Some((_, first)) = pending.first() {
        let key = session::key(first);
        let same: Vec<usize> = (0..pending.len())
            .filter(|&j| session::key(&pending[j].1) == key)
            .take(LANES)
            .collect();
        let group = take(&mut pending, &same);
        run_group(group, &mut out);
    }
    out.into_iter()
        .map(|o| o.expect("every session ran"))
        .collect()
}

/// Removes the entries at `indices` (ascending) from `from`, in order.
fn take<T>(from: &mut Vec<T>, indices: &[usize]) -> Vec<T> {
    let mut taken = Vec::with_capacity(indices.len());
    for (removed, &i) in indices.iter().enumerate() {
        taken.push(from.remove(i - removed));
    }
    taken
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
