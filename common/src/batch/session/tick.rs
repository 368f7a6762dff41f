//! The lanes' stages and their tick, in [`crate::sim::Simulation::run_observed`]'s order:
//! estimator (after the encoders' noise), controller, metrics, plant.

use super::{
    implausible, lanes_of, pair, pair_at, pair_of, sin_cos_offset, solve2, Mass, Trig4, P,
};
use crate::batch::lanes::{any_of, sin_cos4, F4, LANES, M4};
use crate::batch::Outcome;
use crate::exercise::ExercisePlan;
use crate::patient::VirtualPatient;
use crate::plant::enforcement::TORQUE_LIMIT_SLACK;
use crate::robot::{ArmState, Vec2};
use crate::safety::Limits;
use crate::sensor::AngleNoise;
use crate::sim::Simulation;

/// The torque limits of one stage ([`Limits::shape`]): the controller shapes its command
/// with them; the plant tests the command against its own.
struct TorqueLimits {
    torque_nm: P,
    max_step: F4,
}

impl TorqueLimits {
    fn of(sims: &[&Simulation], limits: impl Fn(&Simulation) -> &Limits, dt: f64) -> Self {
        TorqueLimits {
            torque_nm: pair_of(sims, |s| limits(s).torque_nm),
            max_step: lanes_of(sims, |s| limits(s).torque_rate_nm_per_s * dt),
        }
    }

    /// The lanes where the shaping would change a finite `tau`: beyond the rate limit from
    /// `prev`, or beyond the torque limit.
    #[inline(always)]
    fn acts(&self, tau: &P, prev: &P) -> M4 {
        let mut hit = [false; LANES];
        for j in 0..2 {
            let (lo, hi) = (prev[j] - self.max_step, prev[j] + self.max_step);
            let rate = any_of(lt(tau[j], lo), lt(hi, tau[j]));
            hit = any_of(hit, any_of(rate, lt(self.torque_nm[j], tau[j].abs())));
        }
        hit
    }

    /// [`Limits::shape`] of a finite `tau` against `prev`: the rate limit, then the torque
    /// limit, each a clamp; and per lane whether any shaped it (the command's limit flags).
    /// Most ticks no limit acts: then only the comparisons are made.
    #[inline(always)]
    fn shape(&self, tau: &P, prev: &P) -> (P, M4) {
        let hit = self.acts(tau, prev);
        if hit[0] | hit[1] | hit[2] | hit[3] {
            self.clamp(tau, prev)
        } else {
            (*tau, hit)
        }
    }

    /// The clamps of [`Limits::shape`] (`f64::clamp`: below the bound, the bound; above it,
    /// the other), where a limit acts in some lane.
    #[cold]
    #[inline(never)]
    fn clamp(&self, tau: &P, prev: &P) -> (P, M4) {
        let mut out = *tau;
        let mut shaped = [false; LANES];
        for j in 0..2 {
            let (lo, hi) = (prev[j] - self.max_step, prev[j] + self.max_step);
            let lim = self.torque_nm[j];
            let (below, above) = (lt(tau[j], lo), lt(hi, tau[j]));
            let rated = F4::select(below, lo, F4::select(above, hi, tau[j]));
            let (under, over) = (lt(rated, -lim), lt(lim, rated));
            out[j] = F4::select(under, -lim, F4::select(over, lim, rated));
            shaped = any_of(shaped, any_of(any_of(below, above), any_of(under, over)));
        }
        (out, shaped)
    }
}

/// `a < b` lane-wise.
#[inline(always)]
fn lt(a: F4, b: F4) -> M4 {
    let (a, b) = (a.0, b.0);
    [a[0] < b[0], a[1] < b[1], a[2] < b[2], a[3] < b[3]]
}

/// The simulated arm behind the enforcement layer.
struct Plant {
    mass: Mass,
    l1: F4,
    l2: F4,
    k_e: F4,
    d_e: F4,
    limits: TorqueLimits,
    command_limit: P,
    speed: F4,
    workspace: [[F4; 2]; 2],
    patients: [VirtualPatient; LANES],
    stiff: bool,
    /// Per lane, the first window start or end after the last `begin_tick`'s time.
    next_boundary_s: [f64; LANES],
    /// The engaged lanes, their θ_e and the windows' joint masks (stiff contact).
    engaged: (M4, P, P),
    substeps: u32,
    dt: f64,
    tick: u64,
    theta: P,
    theta_dot: P,
    trig: Trig4,
    applied: P,
    endpoint: P,
    tau_h_true: P,
}

impl Plant {
    fn new(sims: &[&Simulation]) -> Plant {
        let arm = |s: &Simulation| s.plant.driver;
        let dt = sims[0].dt;
        let lim = |s: &Simulation| s.plant.limits;
        let mut plant = Plant {
            mass: Mass::of(|l| sims[l].plant.driver.model),
            l1: lanes_of(sims, |s| s.plant.model.l1),
            l2: lanes_of(sims, |s| s.plant.model.l2),
            k_e: lanes_of(sims, |s| arm(s).patient.k_e),
            d_e: lanes_of(sims, |s| arm(s).patient.d_e),
            limits: TorqueLimits::of(sims, |s| &s.plant.limits, dt),
            command_limit: pair_of(sims, |s| lim(s).torque_nm * (1.0 + TORQUE_LIMIT_SLACK)),
            speed: lanes_of(sims, |s| lim(s).joint_speed_rad_s),
            workspace: [
                [0, 1].map(|i| lanes_of(sims, |s| lim(s).workspace_x_m[i])),
                [0, 1].map(|i| lanes_of(sims, |s| lim(s).workspace_y_m[i])),
            ],
            patients: std::array::from_fn(|l| arm(sims[l]).patient),
            next_boundary_s: std::array::from_fn(|l| {
                arm(sims[l]).patient.next_window_boundary_s(0.0)
            }),
            stiff: sims.iter().all(|s| {
                s.plant.driver.patient.kind == crate::config::PatientModelKind::StiffContact
            }),
            engaged: ([false; LANES], [F4::default(); 2], [F4::default(); 2]),
            substeps: sims[0].plant.driver.substeps,
            dt,
            tick: 0,
            theta: pair_of(sims, |s| arm(s).state.theta),
            theta_dot: pair_of(sims, |s| arm(s).state.theta_dot),
            trig: Trig4::new(&pair_of(sims, |s| arm(s).state.theta)),
            applied: [F4::default(); 2],
            endpoint: pair_of(sims, |s| s.plant.endpoint),
            tau_h_true: pair_of(sims, |s| s.plant.reading.tau_h_true.unwrap_or_default()),
        };
        plant.engage();
        plant
    }

    /// The stiff contact's engagement after the patients' `begin_tick`.
    #[inline(always)]
    fn engage(&mut self) {
        for l in 0..LANES {
            let p = &self.patients[l];
            let (on, theta_e, mask) = match p.engaged {
                Some((i, theta_e)) => {
                    let mask = p.windows[i]
                        .amplitude_nm
                        .map(|a| if a != 0.0 { 1.0 } else { 0.0 });
                    (true, theta_e, mask)
                }
                None => (false, Vec2::zeros(), Vec2::zeros()),
            };
            self.engaged.0[l] = on;
            for j in 0..2 {
                self.engaged.1[j].0[l] = theta_e[j];
                self.engaged.2[j].0[l] = mask[j];
            }
        }
    }

    /// τ_h at time t for the state (θ, θ̇) ([`VirtualPatient::torque`]).
    #[inline(always)]
    fn patient_torque(&self, t: f64, theta: &P, theta_dot: &P) -> P {
        if self.stiff {
            let (on, theta_e, mask) = &self.engaged;
            return pair(|j| {
                let spring = (theta_e[j] - theta[j]) * self.k_e - theta_dot[j] * self.d_e;
                F4::select(*on, spring * mask[j], F4::splat(0.0))
            });
        }
        let mut tau = [F4::default(); 2];
        for l in 0..LANES {
            let s = ArmState {
                theta: pair_at(theta, l),
                theta_dot: pair_at(theta_dot, l),
            };
            let t_l = self.patients[l].torque(t, &s);
            (tau[0].0[l], tau[1].0[l]) = (t_l[0], t_l[1]);
        }
        tau
    }

    /// θ̈ = M⁻¹(τ_total − Cθ̇) at a stage of RK4, θ2's sin/cos from the step's start.
    #[inline(always)]
    fn accel(&self, t: f64, theta: &P, theta_dot: &P, tau: &P, start: (&P, F4, F4)) -> P {
        let ext = self.patient_torque(t, theta, theta_dot);
        let total = [tau[0] + ext[0], tau[1] + ext[1]];
        let (theta0, s2, c2) = start;
        let (s2s, c2s) = sin_cos_offset(s2, c2, theta0[1], theta[1] - theta0[1]);
        let (m11, m12, m22) = self.mass.matrix(s2s);
        let bias = self.mass.bias(c2s, theta_dot);
        solve2(
            m11,
            m12,
            m12,
            m22,
            &[total[0] - bias[0], total[1] - bias[1]],
        )
    }

    /// One RK4 step ([`crate::robot::rk4_step`]) from (θ, θ̇) with sin/cos θ2 = (s2, c2).
    #[inline(always)]
    fn rk4(&mut self, t: f64, h: f64, tau: &P, s2: F4, c2: F4) {
        let (th, w) = (self.theta, self.theta_dot);
        let start = (&th, s2, c2);
        let add = |d: &(P, P), k: f64| -> (P, P) {
            (
                [th[0] + d.0[0] * k, th[1] + d.0[1] * k],
                [w[0] + d.1[0] * k, w[1] + d.1[1] * k],
            )
        };
        let k1 = (w, self.accel(t, &th, &w, tau, start));
        let s = add(&k1, 0.5 * h);
        let k2 = (s.1, self.accel(t + 0.5 * h, &s.0, &s.1, tau, start));
        let s = add(&k2, 0.5 * h);
        let k3 = (s.1, self.accel(t + 0.5 * h, &s.0, &s.1, tau, start));
        let s = add(&k3, h);
        let k4 = (s.1, self.accel(t + h, &s.0, &s.1, tau, start));
        let comb = |a: F4, b: F4, c: F4, d: F4| ((a + 2.0 * b) + 2.0 * c) + d;
        for j in 0..2 {
            self.theta[j] = th[j] + comb(k1.0[j], k2.0[j], k3.0[j], k4.0[j]) * (h / 6.0);
            self.theta_dot[j] = w[j] + comb(k1.1[j], k2.1[j], k3.1[j], k4.1[j]) * (h / 6.0);
        }
    }

    /// [`crate::plant::Enforced::advance`] on the normal path: the command's checks, the
    /// shaping's, the driver's step, the reading's and the state limits'.
    #[inline(always)]
    fn advance(&mut self, off: &mut M4, cmd: &Command) {
        let tau = cmd.tau;
        for (t, limit) in tau.iter().zip(&self.command_limit) {
            *off = any_of(*off, lt(*limit, t.abs()));
        }
        *off = any_of(*off, self.limits.acts(&tau, &self.applied));
        self.applied = tau;
        let t0 = self.tick as f64 * self.dt;
        let h = self.dt / self.substeps as f64;
        for i in 0..self.substeps {
            let (s2, c2) = if i == 0 {
                (self.trig.s2, self.trig.c2)
            } else {
                sin_cos4(self.theta[1])
            };
            self.rk4(t0 + i as f64 * h, h, &tau, s2, c2);
        }
        self.tick += 1;
        self.trig = Trig4::new(&self.theta);
        let t = self.tick as f64 * self.dt;
        let mut changed = false;
        for l in 0..LANES {
            if self.stiff && t < self.next_boundary_s[l] {
                // No window starts or ends before the next boundary: begin_tick would keep
                // the engagement as it is.
                continue;
            }
            let s = ArmState {
                theta: pair_at(&self.theta, l),
                theta_dot: pair_at(&self.theta_dot, l),
            };
            let before = self.patients[l].engaged;
            self.patients[l].begin_tick(t, &s);
            self.next_boundary_s[l] = self.patients[l].next_window_boundary_s(t);
            changed |= self.patients[l].engaged != before;
        }
        if changed {
            self.engage();
        }
        self.tau_h_true = self.patient_torque(t, &self.theta, &self.theta_dot);
        self.read(off);
    }

    /// The reading's checks: finite, the joint speed, the workspace.
    #[inline(always)]
    fn read(&mut self, off: &mut M4) {
        // x − x is 0 for a finite x and NaN otherwise: one sum tells whether all are finite.
        let finite_part = |p: &P| p[0].residue() + p[1].residue();
        let residue =
            finite_part(&self.theta) + finite_part(&self.theta_dot) + finite_part(&self.tau_h_true);
        let r = residue.0;
        let non_finite = [
            !(r[0] == 0.0),
            !(r[1] == 0.0),
            !(r[2] == 0.0),
            !(r[3] == 0.0),
        ];
        self.endpoint = self.trig.forward(self.l1, self.l2);
        let (p, ws) = (&self.endpoint, &self.workspace);
        let (w0, w1, speed) = (
            self.theta_dot[0].abs().0,
            self.theta_dot[1].abs().0,
            self.speed.0,
        );
        let (x, y) = (p[0].0, p[1].0);
        let (x_lo, x_hi, y_lo, y_hi) = (ws[0][0].0, ws[0][1].0, ws[1][0].0, ws[1][1].0);
        let bad = |l: usize| {
            let inside =
                (x[l] >= x_lo[l]) & (x[l] <= x_hi[l]) & (y[l] >= y_lo[l]) & (y[l] <= y_hi[l]);
            non_finite[l] | (w0[l] > speed[l]) | (w1[l] > speed[l]) | !inside
        };
        *off = any_of(*off, [bad(0), bad(1), bad(2), bad(3)]);
    }
}

/// The ESO (model-assisted form) and what it publishes.
struct Estimator {
    mass: Mass,
    lc: [[F4; 3]; 2],
    started: bool,
    theta_hat: P,
    theta_hat_dot: P,
    dist: P,
    tau_h_hat: P,
    /// sin/cos of the measured θ2: this tick's for HIPC's model and τ̂_h, the next tick's
    /// M̂(θ_{k−1}) and Ĉ.
    sc2: (F4, F4),
}

impl Estimator {
    fn new(sims: &[&Simulation], dt: f64) -> Estimator {
        let lc = |j: usize, i: usize| lanes_of(sims, |s| s.estimator.gains.discrete(j, dt)[i]);
        Estimator {
            mass: Mass::of(|l| sims[l].estimator.model),
            lc: [0, 1].map(|j| [0, 1, 2].map(|i| lc(j, i))),
            started: false,
            theta_hat: [F4::default(); 2],
            theta_hat_dot: [F4::default(); 2],
            dist: [F4::default(); 2],
            tau_h_hat: [F4::default(); 2],
            sc2: (F4::splat(0.0), F4::splat(1.0)),
        }
    }

    /// [`crate::estimator::Eso::step`] with θ measured and τ applied over the last period.
    #[inline(always)]
    fn step(&mut self, theta: &P, applied: &P, sc2: Option<(F4, F4)>, dt: f64) {
        if !self.started {
            self.started = true;
            self.theta_hat = *theta;
            self.theta_hat_dot = [F4::splat(0.0); 2];
            self.dist = [F4::splat(0.0); 2];
        } else {
            let (s2, c2) = self.sc2;
            let (m11, m12, m22) = self.mass.matrix(s2);
            let bias = self.mass.bias(c2, &self.theta_hat_dot);
            let rhs = [applied[0] - bias[0], applied[1] - bias[1]];
            let rho_u = solve2(m11, m12, m12, m22, &rhs);
            for j in 0..2 {
                let lc = self.lc[j];
                let pos = self.theta_hat[j] + dt * self.theta_hat_dot[j];
                let vel = self.theta_hat_dot[j] + dt * (self.dist[j] + rho_u[j]);
                let dist = self.dist[j];
                let innovation = theta[j] - pos;
                self.theta_hat[j] = pos + lc[0] * innovation;
                self.theta_hat_dot[j] = vel + lc[1] * innovation;
                self.dist[j] = dist + lc[2] * innovation;
            }
        }
        self.sc2 = sc2.unwrap_or_else(|| sin_cos4(theta[1]));
        self.tau_h_hat = self.mass.times(self.sc2.0, &self.dist);
    }
}

mod control;

use control::{Command, Control};

mod metrics;

use metrics::Metrics;

/// The encoders' noise per lane ([`AngleNoise::step`]: θ + σz, joint 0 first).
#[inline(always)]
fn measured(noise: &mut [Option<AngleNoise>; LANES], theta: &P) -> P {
    let mut m = *theta;
    for (l, n) in noise.iter_mut().enumerate() {
        if let Some(n) = n {
            let js = rehab_wire::samples::JointState {
                theta: [theta[0].0[l], theta[1].0[l]],
                ..Default::default()
            };
            let noisy = n.step(&js).theta;
            (m[0].0[l], m[1].0[l]) = (noisy[0], noisy[1]);
        }
    }
    m
}

/// Runs four sessions of one [`super::Key`] in lanes to the end: each lane's outcome, or
/// `None` where its session left the normal path. With AVX2 the lanes are one vector
/// register; the operations, and so the bits, are the same either way.
pub(in crate::batch) fn run_lanes(sims: &[&Simulation]) -> [Option<Outcome>; LANES] {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2, checked just above.
        return unsafe { run_lanes_avx2(sims) };
    }
    run_lanes_here(sims)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn run_lanes_avx2(sims: &[&Simulation]) -> [Option<Outcome>; LANES] {
    run_lanes_here(sims)
}

#[inline(always)]
fn run_lanes_here(sims: &[&Simulation]) -> [Option<Outcome>; LANES] {
    let dt = sims[0].dt;
    let mut plant = Plant::new(sims);
    let mut estimator = Estimator::new(sims, dt);
    let mut control = Control::new(sims, dt);
    let mut metrics = Metrics::new(sims);
    let mut noise: [Option<AngleNoise>; LANES] = std::array::from_fn(|l| sims[l].noise.clone());
    let plans: [&ExercisePlan; LANES] = std::array::from_fn(|l| &sims[l].controller.plan);
    let noiseless = noise.iter().all(Option::is_none);
    let mut off: M4 = [false; LANES];
    for _ in 0..sims[0].ticks {
        let theta = measured(&mut noise, &plant.theta);
        // Without noise θ measured is the plant's θ, whose θ2 sin/cos the plant has.
        let sc2 = noiseless.then_some((plant.trig.s2, plant.trig.c2));
        estimator.step(&theta, &plant.applied, sc2, dt);
        let e = &estimator;
        let cmd = control.step(&mut off, plant.tick, &plans, &theta, e, dt);
        // The three samples' plausibility (the estimator's of the joint state, the
        // controller's of the estimate, the plant's of the command), in one pass: a lane
        // failing any of them is run alone, whichever it failed first.
        let (p, c) = (&plant, &cmd);
        let fields: [&P; 18] = [
            &theta,
            &p.theta_dot,
            &p.applied,
            &p.endpoint,
            &p.tau_h_true, // joint state
            &e.theta_hat,
            &e.theta_hat_dot,
            &e.dist,
            &e.tau_h_hat, // estimate
            &c.tau,
            &c.theta_r,
            &c.endpoint_r,
            &c.theta_d,
            &c.theta_d_dot, // command
            &c.tau_pd,
            &c.tau_i,
            &c.d_hat,
            &c.k_hat,
        ];
        implausible(&mut off, &fields);
        metrics.step(&plant, e, &cmd);
        plant.advance(&mut off, &cmd);
        if off.iter().all(|&o| o) {
            break;
        }
    }
    std::array::from_fn(|l| (!off[l]).then(|| metrics.outcome(sims[l], l)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{ControllerKind, SessionConfig};

    /// The lanes compiled for the baseline CPU give what the AVX2 build gives, to the bit
    /// (a robot PC without AVX2 runs the former).
    #[test]
    fn the_portable_lanes_equal_the_avx2_lanes() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../config/session/case1.toml");
        let cfg = SessionConfig::load(std::path::Path::new(path)).unwrap();
        for kind in [ControllerKind::HIPC, ControllerKind::HAIPC] {
            let sims: Vec<Simulation> = (0..LANES)
                .map(|k| {
                    let mut c = cfg.clone();
                    c.controllers.pd_of_mut(kind).kp_nm_per_rad[1] += 3.0 * k as f64;
                    Simulation::new(&c, kind).unwrap()
                })
                .collect();
            let refs: Vec<&Simulation> = sims.iter().collect();
            let portable = run_lanes_here(&refs);
            assert!(
                portable.iter().all(Option::is_some),
                "every lane ran to the end"
            );
            // Debug prints every f64 in its shortest round-trip form: equal text, equal bits.
            assert_eq!(format!("{portable:?}"), format!("{:?}", run_lanes(&refs)));
        }
    }
}
