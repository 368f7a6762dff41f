//! Four sessions' stages lane-wise: the tick of [`crate::sim::Simulation::run_observed`] with
//! every stage's arithmetic written out in the scalar code's order (the module doc of
//! [`super`] says why that is its bits). A lane flags itself `off` wherever a scalar check
//! would leave the normal path; it is then run again by the scalar loop.

use super::lanes::{any_of, sin_cos4, F4, LANES, M4};
use crate::config::{ControllerKind, PatientModelKind};
use crate::control::admittance::AdmittanceForm;
use crate::control::registry::DesiredMotionSource;
use crate::estimator::EsoForm;
use crate::plant::PlantMode;
use crate::robot::{sin_cos, MassCoefficients, RobotModel, Vec2};
use crate::sim::Simulation;
use rehab_wire::samples::PLAUSIBLE_MAGNITUDE;

/// A pair of lanes, joint 0 then joint 1 (or x then y).
type P = [F4; 2];

/// What sessions must share to share lanes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct Key {
    kind: ControllerKind,
    ticks: u64,
    dt: f64,
    substeps: u32,
    admittance: AdmittanceForm,
    stiff_contact: bool,
}

/// The group a session can run in, or `None`: the lanes do not cover it.
pub(super) fn key(sim: &Simulation) -> Option<Key> {
    let c = &sim.controller;
    let fresh = sim.plant.tick == 0
        && sim.plant.mode == PlantMode::Running
        && sim.plant.applied == Vec2::zeros()
        && !sim.estimator.started
        && c.admittance.state.is_none()
        && c.prev_tau == Vec2::zeros()
        && sim.metrics.ticks == 0;
    let covered = fresh
        && sim.estimator.form == EsoForm::ModelAssisted
        && c.kind.entry().desired == DesiredMotionSource::Admittance
        && super::lane_form(&*c.law).is_some()
        && sim.plant.dt == sim.dt
        && sim.plant.driver.dt == sim.dt;
    covered.then(|| Key {
        kind: c.kind,
        ticks: sim.ticks,
        dt: sim.dt,
        substeps: sim.plant.driver.substeps,
        admittance: c.admittance.form,
        stiff_contact: sim.plant.driver.patient.kind == PatientModelKind::StiffContact,
    })
}

/// A pair from a function of the joint (or axis) index.
#[inline(always)]
fn pair(f: impl Fn(usize) -> F4) -> P {
    [f(0), f(1)]
}

#[inline(always)]
fn lanes_of(sims: &[&Simulation], f: impl Fn(&Simulation) -> f64) -> F4 {
    F4::from_fn(|l| f(sims[l]))
}

#[inline(always)]
fn pair_of(sims: &[&Simulation], f: impl Fn(&Simulation) -> Vec2) -> P {
    [lanes_of(sims, |s| f(s)[0]), lanes_of(sims, |s| f(s)[1])]
}

#[inline(always)]
fn pair_at(p: &P, l: usize) -> Vec2 {
    Vec2::new(p[0].0[l], p[1].0[l])
}

/// Flags the lanes where a component of a field is beyond the samples' plausible magnitude
/// ([`rehab_wire::samples::Sample::first_corrupt_field`]). First one sum of every |x| a lane has:
/// a sum of non-negative doubles is at least each of its terms, and NaN or ∞ carries
/// through, so a plausible sum clears the lane exactly; only a lane whose sum is not looks
/// at its fields one by one.
#[inline(always)]
fn implausible<const N: usize>(off: &mut M4, fields: &[&P; N]) {
    let mut sum = F4::splat(0.0);
    for f in fields {
        sum = sum + f[0].abs() + f[1].abs();
    }
    let suspect = sum.beyond(PLAUSIBLE_MAGNITUDE);
    if suspect[0] | suspect[1] | suspect[2] | suspect[3] {
        one_by_one(off, fields);
    }
}

#[cold]
#[inline(never)]
fn one_by_one(off: &mut M4, fields: &[&P]) {
    for f in fields {
        let bad = any_of(
            f[0].beyond(PLAUSIBLE_MAGNITUDE),
            f[1].beyond(PLAUSIBLE_MAGNITUDE),
        );
        *off = any_of(*off, bad);
    }
}

/// M(θ) and C(θ, θ̇)'s constants lane-wise ([`MassCoefficients`]).
#[derive(Clone, Copy)]
struct Mass {
    a: F4,
    two_b: F4,
    b: F4,
    g: F4,
    m22: F4,
}

impl Mass {
    fn of(model: impl Fn(usize) -> RobotModel) -> Mass {
        let c =
            |f: fn(&MassCoefficients) -> f64| F4::from_fn(|l| f(&MassCoefficients::of(&model(l))));
        Mass {
            a: c(|m| m.a),
            two_b: c(|m| m.two_b),
            b: c(|m| m.b),
            g: c(|m| m.g),
            m22: c(|m| m.m22),
        }
    }

    /// M(s2) as (m11, m12 = m21, m22).
    #[inline(always)]
    fn matrix(&self, s2: F4) -> (F4, F4, F4) {
        (self.a - self.two_b * s2, self.g - self.b * s2, self.m22)
    }

    /// C(c2, w)·w, C = c·[[−w2, −(w1+w2)], [w1, 0]], c = b c2.
    #[inline(always)]
    fn bias(&self, c2: F4, w: &P) -> P {
        let c = self.b * c2;
        [
            (-c * w[1]) * w[0] + (-c * (w[0] + w[1])) * w[1],
            (c * w[0]) * w[0] + 0.0 * w[1],
        ]
    }

    /// M(s2)·x.
    #[inline(always)]
    fn times(&self, s2: F4, x: &P) -> P {
        let (m11, m12, m22) = self.matrix(s2);
        [m11 * x[0] + m12 * x[1], m12 * x[0] + m22 * x[1]]
    }
}

/// [`crate::robot::solve2`] of [[a, b], [c, d]]·x = r.
#[inline(always)]
fn solve2(a: F4, b: F4, c: F4, d: F4, r: &P) -> P {
    let inv_det = 1.0 / (a * d - b * c);
    [
        (r[0] * d - b * r[1]) * inv_det,
        (a * r[1] - c * r[0]) * inv_det,
    ]
}

/// sin/cos of θ1, θ2 and θ1+θ2 ([`crate::robot::Trig`]).
#[derive(Clone, Copy)]
struct Trig4 {
    s1: F4,
    c1: F4,
    s2: F4,
    c2: F4,
    s12: F4,
    c12: F4,
}

impl Trig4 {
    #[inline(always)]
    fn new(theta: &P) -> Trig4 {
        let (s1, c1) = sin_cos4(theta[0]);
        let (s2, c2) = sin_cos4(theta[1]);
        Trig4 {
            s1,
            c1,
            s2,
            c2,
            s12: s1 * c2 + c1 * s2,
            c12: c1 * c2 - s1 * s2,
        }
    }

    /// Eq. 6's end point.
    #[inline(always)]
    fn forward(&self, l1: F4, l2: F4) -> P {
        [l1 * self.s1 + l2 * self.c12, l1 * self.c1 - l2 * self.s12]
    }
}

/// [`crate::robot::sin_cos_offset`] lane-wise.
#[inline(always)]
fn sin_cos_offset(s: F4, c: F4, theta: F4, delta: F4) -> (F4, F4) {
    const S3: f64 = 1.0 / 6.0;
    const S5: f64 = 1.0 / 120.0;
    const S7: f64 = 1.0 / 5040.0;
    const C2: f64 = 1.0 / 2.0;
    const C4: f64 = 1.0 / 24.0;
    const C6: f64 = 1.0 / 720.0;
    const C8: f64 = 1.0 / 40320.0;
    let d2 = delta * delta;
    let sd = delta * (1.0 - d2 * (S3 - d2 * (S5 - d2 * S7)));
    let cd = 1.0 - d2 * (C2 - d2 * (C4 - d2 * (C6 - d2 * C8)));
    let (sin, cos) = (s * cd + c * sd, c * cd - s * sd);
    let d = delta.abs().0;
    let big = [d[0] > 1e-2, d[1] > 1e-2, d[2] > 1e-2, d[3] > 1e-2];
    if big[0] | big[1] | big[2] | big[3] {
        libm_where(big, theta, delta, sin, cos)
    } else {
        (sin, cos)
    }
}

/// The lanes whose offset is beyond the series' bound, by the scalar function (kept out of
/// line so the common path stays vector).
#[cold]
#[inline(never)]
fn libm_where(big: M4, theta: F4, delta: F4, mut sin: F4, mut cos: F4) -> (F4, F4) {
    for l in (0..LANES).filter(|&l| big[l]) {
        (sin.0[l], cos.0[l]) = sin_cos(theta.0[l] + delta.0[l]);
    }
    (sin, cos)
}

mod tick;

pub(super) use tick::run_lanes;
