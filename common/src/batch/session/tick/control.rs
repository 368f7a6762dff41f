//! The controller lane-wise ([`crate::control::Controller::step_sample`]): the exercise's
//! reference, the admittance (eq. 19), the PD (eq. 17), HIPC's fixed impedance (eq. 30) or
//! HAIPC's RLS-adaptive one (eqs. 33–36), and the limits' checks.

use super::{lanes_of, pair, pair_of, solve2, Estimator, Mass, TorqueLimits, P};
use crate::batch::lanes::{F4, LANES, M4};
use crate::batch::LaneLaw;
use crate::control::admittance::AdmittanceForm;
use crate::control::rls::RlsProjection;
use crate::exercise::ExercisePlan;
use crate::robot::Vec2;
use crate::sim::Simulation;

/// The law's lanes.
enum Law {
    Fixed {
        mass: Mass,
        m_i: F4,
        d_i: F4,
        k_i: F4,
    },
    Adaptive {
        /// σ = (D̂, K̂) per joint.
        sigma: [P; 2],
        /// β per joint, row-major.
        beta: [[F4; 4]; 2],
        lambda: [F4; 2],
        non_negative: [M4; 2],
    },
}

/// What the controller commands at tick k (the command's value fields).
pub(in crate::batch) struct Command {
    pub(super) tau: P,
    /// Lanes whose τ the controller's limits shaped (a limit flag set).
    pub(super) shaped: M4,
    pub(super) theta_r: P,
    pub(super) endpoint_r: P,
    pub(super) theta_d: P,
    pub(super) theta_d_dot: P,
    pub(super) tau_pd: P,
    pub(super) tau_i: P,
    pub(super) d_hat: P,
    pub(super) k_hat: P,
}

pub(super) struct Control {
    form: AdmittanceForm,
    m_a: F4,
    d_a: F4,
    k_a: F4,
    /// The admittance's state (x, v), once started.
    state: Option<(P, P)>,
    kp: P,
    kd: P,
    law: Law,
    limits: TorqueLimits,
    prev_tau: P,
}

fn law_of(sims: &[&Simulation]) -> Law {
    let forms: Vec<LaneLaw> = sims
        .iter()
        .map(|s| crate::batch::lane_form(&*s.controller.law).expect("the key holds a lane form"))
        .collect();
    let fixed = |l: usize| match forms[l] {
        LaneLaw::Fixed(f) => Some(f),
        LaneLaw::Adaptive(_) => None,
    };
    if let Some(f0) = fixed(0) {
        let f = |l: usize| fixed(l).unwrap_or(f0);
        return Law::Fixed {
            mass: Mass::of(|l| f(l).model),
            m_i: F4::from_fn(|l| f(l).m_i),
            d_i: F4::from_fn(|l| f(l).d_i),
            k_i: F4::from_fn(|l| f(l).k_i),
        };
    }
    let rls = |l: usize, j: usize| match forms[l] {
        LaneLaw::Adaptive(a) => a.rls[j],
        LaneLaw::Fixed(_) => unreachable!("one key, one law"),
    };
    Law::Adaptive {
        sigma: [0, 1].map(|j| [0, 1].map(|i| F4::from_fn(|l| rls(l, j).sigma[i]))),
        beta: [0, 1].map(|j| {
            [(0, 0), (0, 1), (1, 0), (1, 1)].map(|(r, c)| F4::from_fn(|l| rls(l, j).beta[(r, c)]))
        }),
        lambda: [0, 1].map(|j| F4::from_fn(|l| rls(l, j).lambda)),
        non_negative: [0, 1]
            .map(|j| std::array::from_fn(|l| rls(l, j).projection == RlsProjection::NonNegative)),
    }
}

/// What the law gives: τ, τ_i, D̂, K̂.
type LawOutput = (P, P, P, P);

/// The inputs of the impedance ([`crate::control::impedance::ImpedanceInput`]).
struct LawInput<'a> {
    e: P,
    e_dot: P,
    theta_d_ddot: P,
    theta_dot: &'a P,
    tau_h_hat: &'a P,
    tau_pd: P,
    /// sin/cos of the measured θ2.
    sc2: (F4, F4),
}

impl Law {
    #[inline(always)]
    fn step(&mut self, x: &LawInput) -> LawOutput {
        match self {
            Law::Fixed {
                mass,
                m_i,
                d_i,
                k_i,
            } => {
                let (m11, m12, m22) = mass.matrix(x.sc2.0);
                let bias = mass.bias(x.sc2.1, x.theta_dot);
                let b: P = pair(|j| {
                    let spring_damper = x.e_dot[j] * *d_i + x.e[j] * *k_i;
                    (x.tau_pd[j] + x.theta_d_ddot[j] * *m_i) + spring_damper
                });
                let mb = [m11 * b[0] + m12 * b[1], m12 * b[0] + m22 * b[1]];
                let rhs = pair(|j| mb[j] - (x.tau_h_hat[j] - bias[j]) * *m_i);
                let one = 1.0 * *m_i;
                let zero = 0.0 * *m_i;
                let tau = solve2(m11 + one, m12 + zero, m12 + zero, m22 + one, &rhs);
                let tau_i = [tau[0] - x.tau_pd[0], tau[1] - x.tau_pd[1]];
                (tau, tau_i, [*d_i; 2], [*k_i; 2])
            }
            Law::Adaptive {
                sigma,
                beta,
                lambda,
                non_negative,
            } => {
                for j in 0..2 {
                    let phi = [x.e_dot[j], x.e[j]];
                    rls_update(&mut sigma[j], &mut beta[j], lambda[j], &phi, x.tau_h_hat[j]);
                    for s in sigma[j].iter_mut() {
                        *s = F4::select(non_negative[j], s.max(F4::splat(0.0)), *s);
                    }
                }
                let (d_hat, k_hat) = ([sigma[0][0], sigma[1][0]], [sigma[0][1], sigma[1][1]]);
                let tau_i: P = pair(|j| d_hat[j] * x.e_dot[j] + k_hat[j] * x.e[j]);
                let tau = [x.tau_pd[0] + tau_i[0], x.tau_pd[1] + tau_i[1]];
                (tau, tau_i, d_hat, k_hat)
            }
        }
    }
}

/// [`crate::control::rls::Rls2::update`] before the projection.
#[inline(always)]
fn rls_update(sigma: &mut P, beta: &mut [F4; 4], lambda: F4, phi: &P, y: F4) {
    let [b00, b01, b10, b11] = *beta;
    let bp = [b00 * phi[0] + b01 * phi[1], b10 * phi[0] + b11 * phi[1]];
    let denom = lambda + ((0.0 + phi[0] * bp[0]) + phi[1] * bp[1]);
    let gain = [bp[0] / denom, bp[1] / denom];
    let residual = y - ((0.0 + phi[0] * sigma[0]) + phi[1] * sigma[1]);
    let s = [sigma[0] + gain[0] * residual, sigma[1] + gain[1] * residual];
    let mut nb = [
        b00 - gain[0] * bp[0],
        b01 - gain[0] * bp[1],
        b10 - gain[1] * bp[0],
        b11 - gain[1] * bp[1],
    ];
    // x / 1 is x to the bit (NaN stays NaN): without forgetting, the division is skipped.
    let l = lambda.0;
    if (l[0] != 1.0) | (l[1] != 1.0) | (l[2] != 1.0) | (l[3] != 1.0) {
        for b in nb.iter_mut() {
            *b = *b / lambda;
        }
    }
    // Rls2 keeps σ and β unless all six are finite: x − x is 0 exactly when x is finite.
    let residue = s[0].residue()
        + s[1].residue()
        + nb[0].residue()
        + nb[1].residue()
        + nb[2].residue()
        + nb[3].residue();
    let ok: M4 = residue.eq(0.0);
    for (old, new) in sigma.iter_mut().zip(s) {
        *old = F4::select(ok, new, *old);
    }
    let sym = [
        (nb[0] + nb[0]) * 0.5,
        (nb[1] + nb[2]) * 0.5,
        (nb[2] + nb[1]) * 0.5,
        (nb[3] + nb[3]) * 0.5,
    ];
    for i in 0..4 {
        beta[i] = F4::select(ok, sym[i], beta[i]);
    }
}

/// The four lanes' [`ExercisePlan::at`]: one lookup when they share a planned lap (a study's
/// sessions do), else one each.
#[inline(always)]
fn references(plans: &[&ExercisePlan; LANES], tick: u64) -> [P; 4] {
    let parts = |r: &crate::exercise::JointReference| {
        [r.endpoint, r.theta_r, r.theta_r_dot, r.theta_r_ddot]
    };
    if plans[1..].iter().all(|p| p.shares_lap_with(plans[0])) {
        let r = parts(&plans[0].at(tick));
        let splat = |v: &Vec2| [F4::splat(v[0]), F4::splat(v[1])];
        return [splat(&r[0]), splat(&r[1]), splat(&r[2]), splat(&r[3])];
    }
    let mut reference = [[F4::default(); 2]; 4];
    for (l, plan) in plans.iter().enumerate() {
        for (k, v) in parts(&plan.at(tick)).iter().enumerate() {
            (reference[k][0].0[l], reference[k][1].0[l]) = (v[0], v[1]);
        }
    }
    reference
}

impl Control {
    pub(super) fn new(sims: &[&Simulation], dt: f64) -> Control {
        let adm = |s: &Simulation| s.controller.admittance;
        Control {
            form: sims[0].controller.admittance.form,
            m_a: lanes_of(sims, |s| adm(s).m_a),
            d_a: lanes_of(sims, |s| adm(s).d_a),
            k_a: lanes_of(sims, |s| adm(s).k_a),
            state: None,
            kp: pair_of(sims, |s| s.controller.pd.kp),
            kd: pair_of(sims, |s| s.controller.pd.kd),
            law: law_of(sims),
            limits: TorqueLimits::of(sims, |s| &s.controller.limits, dt),
            prev_tau: [F4::default(); 2],
        }
    }

    /// The admittance's desired motion (θ_d, θ̇_d, θ̈_d) from the reference and τ̂_h.
    #[inline(always)]
    fn admittance(&mut self, r: &[P; 3], tau_h_hat: &P, dt: f64) -> [P; 3] {
        let [theta_r, theta_r_dot, theta_r_ddot] = r;
        let (x, v) = *self.state.get_or_insert(match self.form {
            AdmittanceForm::Printed => (*theta_r, [F4::splat(0.0); 2]),
            AdmittanceForm::Error => ([F4::splat(0.0); 2], [-theta_r_dot[0], -theta_r_dot[1]]),
        });
        let printed = self.form == AdmittanceForm::Printed;
        let a: P = pair(|j| {
            let spring = if printed { x[j] - theta_r[j] } else { x[j] };
            ((tau_h_hat[j] - v[j] * self.d_a) - spring * self.k_a) / self.m_a
        });
        let next_x = pair(|j| x[j] + (v[j] + a[j] * dt) * dt);
        let next_v = pair(|j| v[j] + a[j] * dt);
        self.state = Some((next_x, next_v));
        if printed {
            [x, v, a]
        } else {
            let sum = |base: &P, add: &P| [base[0] + add[0], base[1] + add[1]];
            [
                sum(theta_r, &x),
                sum(theta_r_dot, &v),
                sum(theta_r_ddot, &a),
            ]
        }
    }

    /// The command of tick k, flagging the lanes a check fails in.
    #[inline(always)]
    pub(super) fn step(
        &mut self,
        off: &mut M4,
        tick: u64,
        plans: &[&ExercisePlan; LANES],
        theta: &P,
        est: &Estimator,
        dt: f64,
    ) -> Command {
        let reference = references(plans, tick);
        let [endpoint_r, theta_r, theta_r_dot, theta_r_ddot] = reference;
        let [theta_d, theta_d_dot, theta_d_ddot] =
            self.admittance(&[theta_r, theta_r_dot, theta_r_ddot], &est.tau_h_hat, dt);
        let e: P = [theta_d[0] - theta[0], theta_d[1] - theta[1]];
        let e_dot: P = pair(|j| theta_d_dot[j] - est.theta_hat_dot[j]);
        let tau_pd: P = pair(|j| self.kp[j] * e[j] + self.kd[j] * e_dot[j]);
        let input = LawInput {
            e,
            e_dot,
            theta_d_ddot,
            theta_dot: &est.theta_hat_dot,
            tau_h_hat: &est.tau_h_hat,
            tau_pd,
            sc2: est.sc2,
        };
        let (tau, tau_i, d_hat, k_hat) = self.law.step(&input);
        for t in &tau {
            *off = crate::batch::lanes::any_of(*off, t.non_finite());
        }
        let (tau, shaped) = self.limits.shape(&tau, &self.prev_tau);
        self.prev_tau = tau;
        Command {
            tau,
            shaped,
            theta_r,
            endpoint_r,
            theta_d,
            theta_d_dot,
            tau_pd,
            tau_i,
            d_hat,
            k_hat,
        }
    }
}
