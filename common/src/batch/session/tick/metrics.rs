//! The metrics lane-wise ([`crate::metrics::MetricsAccumulator::step`] on a tick whose every
//! value is finite and no limit acted: the lanes' normal path), and eq. 18's IAE beside them.

use super::{lanes_of, pair, Command, Estimator, Plant, Trig4, P};
use crate::batch::lanes::{F4, LANES};
use crate::batch::Outcome;
use crate::metrics::{AbsIntegral, MetricsAccumulator};
use crate::sim::Simulation;

pub(super) struct Metrics {
    l1: F4,
    l2: F4,
    dt: f64,
    ticks: u64,
    control_torque: F4,
    control_torque_joint: P,
    contact_error: F4,
    contact_error_joint: P,
    endpoint_desired: F4,
    endpoint_reference: F4,
    work: F4,
    torque_squared: F4,
    peak_torque: P,
    peak_impedance_torque: P,
    /// [lo, hi] of D̂ and K̂ per joint.
    d_hat_range: [P; 2],
    k_hat_range: [P; 2],
    iae_desired: F4,
    iae_reference: F4,
    /// Per lane, the ticks whose command the controller's limits shaped.
    controller_limited_ticks: [u64; LANES],
}

#[inline(always)]
fn norm(x: &P) -> F4 {
    (x[0] * x[0] + x[1] * x[1]).sqrt()
}

impl Metrics {
    pub(super) fn new(sims: &[&Simulation]) -> Metrics {
        let zero = F4::splat(0.0);
        let range = [F4::splat(f64::INFINITY), F4::splat(f64::NEG_INFINITY)];
        Metrics {
            l1: lanes_of(sims, |s| s.metrics.model.l1),
            l2: lanes_of(sims, |s| s.metrics.model.l2),
            dt: sims[0].metrics.dt,
            ticks: 0,
            control_torque: zero,
            control_torque_joint: [zero; 2],
            contact_error: zero,
            contact_error_joint: [zero; 2],
            endpoint_desired: zero,
            endpoint_reference: zero,
            work: zero,
            torque_squared: zero,
            peak_torque: [zero; 2],
            peak_impedance_torque: [zero; 2],
            d_hat_range: [range; 2],
            k_hat_range: [range; 2],
            iae_desired: zero,
            iae_reference: zero,
            controller_limited_ticks: [0; LANES],
        }
    }

    #[inline(always)]
    pub(super) fn step(&mut self, plant: &Plant, est: &Estimator, cmd: &Command) {
        let dt = self.dt;
        self.ticks += 1;
        for (count, &shaped) in self.controller_limited_ticks.iter_mut().zip(&cmd.shaped) {
            *count += shaped as u64;
        }
        let tau = &cmd.tau;
        self.control_torque = self.control_torque + (tau[0].abs() + tau[1].abs());
        let err: P = pair(|j| plant.tau_h_true[j] - est.tau_h_hat[j]);
        self.contact_error = self.contact_error + (err[0].abs() + err[1].abs());
        for j in 0..2 {
            self.control_torque_joint[j] = self.control_torque_joint[j] + tau[j].abs();
            self.contact_error_joint[j] = self.contact_error_joint[j] + err[j].abs();
            self.peak_torque[j] = self.peak_torque[j].max(tau[j].abs());
            self.peak_impedance_torque[j] = self.peak_impedance_torque[j].max(cmd.tau_i[j].abs());
            let d = &mut self.d_hat_range[j];
            *d = [d[0].min(cmd.d_hat[j]), d[1].max(cmd.d_hat[j])];
            let k = &mut self.k_hat_range[j];
            *k = [k[0].min(cmd.k_hat[j]), k[1].max(cmd.k_hat[j])];
        }
        let p = &plant.endpoint;
        let desired = Trig4::new(&cmd.theta_d).forward(self.l1, self.l2);
        let to_desired: P = [desired[0] - p[0], desired[1] - p[1]];
        let to_reference: P = [cmd.endpoint_r[0] - p[0], cmd.endpoint_r[1] - p[1]];
        self.endpoint_desired = self.endpoint_desired + norm(&to_desired);
        self.endpoint_reference = self.endpoint_reference + norm(&to_reference);
        let w = &plant.theta_dot;
        let power = (0.0 + tau[0] * w[0]) + tau[1] * w[1];
        self.work = self.work + power.abs() * dt;
        self.torque_squared = self.torque_squared + (tau[0] * tau[0] + tau[1] * tau[1]) * dt;
        let iae = |e: &P| (e[0].abs() + e[1].abs()) * dt;
        self.iae_desired = self.iae_desired + iae(&to_desired);
        self.iae_reference = self.iae_reference + iae(&to_reference);
    }

    /// Lane `l`'s outcome: the session's accumulator with the lane's sums, summarised.
    pub(super) fn outcome(&self, sim: &Simulation, l: usize) -> Outcome {
        let abs = |sum: &F4| AbsIntegral {
            sum: sum.0[l],
            n: self.ticks,
        };
        let at = |p: &P| crate::robot::Vec2::new(p[0].0[l], p[1].0[l]);
        let range = |r: &[P; 2]| [0, 1].map(|j| [r[j][0].0[l], r[j][1].0[l]]);
        let m = MetricsAccumulator {
            ticks: self.ticks,
            control_torque: abs(&self.control_torque),
            control_torque_joint: [0, 1].map(|j| abs(&self.control_torque_joint[j])),
            contact_error: abs(&self.contact_error),
            contact_error_joint: [0, 1].map(|j| abs(&self.contact_error_joint[j])),
            endpoint_desired: abs(&self.endpoint_desired),
            endpoint_reference: abs(&self.endpoint_reference),
            work: self.work.0[l],
            torque_squared: self.torque_squared.0[l],
            peak_torque: at(&self.peak_torque),
            peak_impedance_torque: at(&self.peak_impedance_torque),
            d_hat_range: range(&self.d_hat_range),
            k_hat_range: range(&self.k_hat_range),
            controller_limited_ticks: self.controller_limited_ticks[l],
            ..sim.metrics
        };
        Outcome {
            metrics: m.summary(),
            iae_desired: self.iae_desired.0[l],
            iae_reference: self.iae_reference.0[l],
            protective_stop: false,
            batched: true,
        }
    }
}
