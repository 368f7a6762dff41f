//! The virtual patient: the torque τ_h the patient's arm applies to the robot.
//!
//! Two models (PARAMETERS.md):
//! - **Stiff contact**, paper eq. 32 (τ_ext = K_e(θ_d − θ_e)) read as a patient who pushes
//!   toward an intended posture through a stiff spring-damper: in an active window
//!   `τ_h = K_e(θ_e − θ) − D_e θ̇` with `θ_e = θ(t_on) + A/K_e` fixed for the window, so the
//!   torque at onset is exactly A and falls as the robot yields. The default.
//! - **Torque source**: τ_h(t) = A·w(t) prescribed, rectangular or with raised-cosine edges.
//!   Against it every controller must, at equilibrium, push back with the full torque.
//!
//! Windows switch on at tick boundaries for the stiff contact (θ(t_on) is the sampled state of
//! the first tick at or after the window's start); the torque itself is evaluated inside the
//! integrator, since it is a physical spring acting on the arm.

use crate::config::{ActiveWindow, EdgeShape, PatientConfig, PatientModelKind};
use crate::robot::{ArmState, Vec2};

/// At most this many active windows per session (fixed storage: no allocation at run time).
pub const MAX_WINDOWS: usize = 16;

#[derive(Debug, Clone, Copy, PartialEq)]
struct Window {
    start_s: f64,
    end_s: f64,
    amplitude_nm: Vec2,
}

/// The virtual patient of the simulation: a stiff contact (eq. 32) or a torque source, active
/// in its windows.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VirtualPatient {
    kind: PatientModelKind,
    k_e: f64,
    d_e: f64,
    edge: EdgeShape,
    edge_s: f64,
    windows: [Window; MAX_WINDOWS],
    n_windows: usize,
    /// Stiff contact: the engaged window and the intended posture θ_e.
    engaged: Option<(usize, Vec2)>,
}

/// More active windows than the patient holds ([`MAX_WINDOWS`]).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("patient.window: at most {MAX_WINDOWS} active windows are supported, got {0}")]
pub struct TooManyWindows(pub usize);

impl VirtualPatient {
    /// The patient of the config (at most [`MAX_WINDOWS`] windows).
    pub fn new(c: &PatientConfig) -> Result<VirtualPatient, TooManyWindows> {
        if c.window.len() > MAX_WINDOWS {
            return Err(TooManyWindows(c.window.len()));
        }
        let empty = Window {
            start_s: 0.0,
            end_s: 0.0,
            amplitude_nm: Vec2::zeros(),
        };
        let mut windows = [empty; MAX_WINDOWS];
        for (slot, w) in windows.iter_mut().zip(c.window.iter()) {
            let ActiveWindow {
                start_s,
                end_s,
                amplitude_nm,
            } = w;
            *slot = Window {
                start_s: *start_s,
                end_s: *end_s,
                amplitude_nm: Vec2::new(amplitude_nm[0], amplitude_nm[1]),
            };
        }
        Ok(VirtualPatient {
            kind: c.model,
            k_e: c.contact_stiffness_nm_per_rad,
            d_e: c.contact_damping_nms_per_rad,
            edge: c.edge,
            edge_s: c.edge_duration_s,
            windows,
            n_windows: c.window.len(),
            engaged: None,
        })
    }

    /// Which model it is.
    pub fn kind(&self) -> PatientModelKind {
        self.kind
    }

    fn window_at(&self, t: f64) -> Option<usize> {
        self.windows[..self.n_windows]
            .iter()
            .position(|w| t >= w.start_s && t < w.end_s)
    }

    /// Called by the plant at each tick boundary with the sampled state: engages or releases
    /// the stiff contact.
    pub fn begin_tick(&mut self, t: f64, state: &ArmState) {
        if self.kind != PatientModelKind::StiffContact {
            return;
        }
        match (self.window_at(t), self.engaged) {
            (Some(i), Some((j, _))) if i == j => {}
            (Some(i), _) => {
                let theta_e = state.theta + self.windows[i].amplitude_nm / self.k_e;
                self.engaged = Some((i, theta_e));
            }
            (None, _) => self.engaged = None,
        }
    }

    /// τ_h at time t (within the current tick) for the arm state.
    pub fn torque(&self, t: f64, state: &ArmState) -> Vec2 {
        match self.kind {
            PatientModelKind::StiffContact => match self.engaged {
                Some((i, theta_e)) => {
                    let mask = self.windows[i]
                        .amplitude_nm
                        .map(|a| if a != 0.0 { 1.0 } else { 0.0 });
                    let spring = (theta_e - state.theta) * self.k_e - state.theta_dot * self.d_e;
                    spring.component_mul(&mask)
                }
                None => Vec2::zeros(),
            },
            PatientModelKind::TorqueSource => match self.window_at(t) {
                Some(i) => {
                    let w = &self.windows[i];
                    w.amplitude_nm * self.envelope(t, w)
                }
                None => Vec2::zeros(),
            },
        }
    }

    fn envelope(&self, t: f64, w: &Window) -> f64 {
        match self.edge {
            EdgeShape::Rectangular => 1.0,
            EdgeShape::RaisedCosine => {
                if self.edge_s <= 0.0 {
                    return 1.0;
                }
                let rise = (t - w.start_s) / self.edge_s;
                let fall = (w.end_s - t) / self.edge_s;
                let x = rise.min(fall).clamp(0.0, 1.0);
                0.5 - 0.5 * (std::f64::consts::PI * x).cos()
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config(model: PatientModelKind, edge: EdgeShape) -> PatientConfig {
        PatientConfig {
            model,
            contact_stiffness_nm_per_rad: 100.0,
            contact_damping_nms_per_rad: 2.0,
            edge,
            edge_duration_s: 0.05,
            window: vec![ActiveWindow {
                start_s: 6.0,
                end_s: 7.0,
                amplitude_nm: [5.0, 3.0],
            }],
        }
    }

    #[test]
    fn stiff_contact_starts_at_amplitude_and_falls_as_the_robot_yields() {
        let mut p = VirtualPatient::new(&config(
            PatientModelKind::StiffContact,
            EdgeShape::Rectangular,
        ))
        .unwrap();
        let s0 = ArmState {
            theta: Vec2::new(0.1, -0.2),
            theta_dot: Vec2::zeros(),
        };
        p.begin_tick(5.999, &s0);
        assert_eq!(p.torque(5.999, &s0), Vec2::zeros());
        p.begin_tick(6.0, &s0);
        assert!((p.torque(6.0, &s0) - Vec2::new(5.0, 3.0)).norm() < 1e-12);
        let yielded = ArmState {
            theta: s0.theta + Vec2::new(0.02, 0.01),
            theta_dot: Vec2::zeros(),
        };
        p.begin_tick(6.1, &yielded); // same window: θ_e stays
        assert!((p.torque(6.1, &yielded) - Vec2::new(3.0, 2.0)).norm() < 1e-12);
        p.begin_tick(7.0, &yielded);
        assert_eq!(p.torque(7.0, &yielded), Vec2::zeros());
    }

    #[test]
    fn torque_source_edges() {
        let p = VirtualPatient::new(&config(
            PatientModelKind::TorqueSource,
            EdgeShape::RaisedCosine,
        ))
        .unwrap();
        let s = ArmState {
            theta: Vec2::zeros(),
            theta_dot: Vec2::zeros(),
        };
        assert!(p.torque(6.0, &s).norm() < 1e-12);
        assert!((p.torque(6.025, &s) - Vec2::new(2.5, 1.5)).norm() < 1e-9);
        assert!((p.torque(6.5, &s) - Vec2::new(5.0, 3.0)).norm() < 1e-12);
        let r = VirtualPatient::new(&config(
            PatientModelKind::TorqueSource,
            EdgeShape::Rectangular,
        ))
        .unwrap();
        assert_eq!(r.torque(6.0, &s), Vec2::new(5.0, 3.0));
        assert_eq!(r.torque(7.0, &s), Vec2::zeros());
    }
}
