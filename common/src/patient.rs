//! The virtual patient: the torque τ_h the patient's arm applies to the robot.
//!
//! Three models (PARAMETERS.md):
//! - **Stiff contact**, paper eq. 32 (τ_ext = K_e(θ_d − θ_e)) read as a patient who pushes
//!   toward an intended posture through a stiff spring-damper: in an active window
//!   `τ_h = K_e(θ_e − θ) − D_e θ̇` with `θ_e = θ(t_on) + A/K_e` fixed for the window, so the
//!   torque at onset is exactly A and falls as the robot yields. The default.
//! - **Torque source**: τ_h(t) = A·w(t) prescribed, rectangular or with raised-cosine edges.
//!   Against it every controller must, at equilibrium, push back with the full torque.
//! - **Learning**, for assist-as-needed control to respond to: the patient tracks the exercise
//!   path with its own effort against its arm's tone,
//!   `τ_h = a_m·clamp(u_p(φ) + K(θ_r − θ) + D(θ̇_r − θ̇), ±τ_max) − Bθ̇ + tremor`, its ability
//!   a_m in movement m (one lap) growing toward 1 (learning) or fading (fatigue) by a fixed
//!   fraction per movement, a sinusoidal tremor of seeded phase on top. u_p(φ) is the
//!   patient's own command along the movement, learned from movement to movement from its
//!   error with forgetting, Emken et al.'s (2007) model of human motor adaptation
//!   ([`crate::trial_learning`]): where the robot leaves no error, the patient's command
//!   fades (slacking). θ_r is the exercise's reference, sampled at each tick boundary (the
//!   patient's intent is refreshed at the control rate, far above a person's own). Its values:
//!   `config/session/learning.toml`.
//!
//! Windows switch on at tick boundaries for the stiff contact (θ(t_on) is the sampled state of
//! the first tick at or after the window's start); the torque itself is evaluated inside the
//! integrator, since it is a physical spring acting on the arm.

use rand::{Rng, SeedableRng};

use crate::exercise::Exercise;
use crate::robot::{ArmState, Vec2};
use crate::trial_learning::TrialLearner;
use serde::{Deserialize, Serialize};

/// How the virtual patient produces its torque.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PatientModelKind {
    /// Eq. 32: a stiff spring-damper toward an intended posture (default).
    StiffContact,
    /// τ_h(t) prescribed.
    TorqueSource,
    /// A patient who tracks the exercise path with its own effort, its ability changing from
    /// movement to movement (`[patient.learning]`; `patient::LearningEffort`).
    Learning,
}

impl PatientModelKind {
    /// The model's name in reports.
    pub fn name(self) -> &'static str {
        match self {
            PatientModelKind::StiffContact => "stiff contact (eq. 32)",
            PatientModelKind::TorqueSource => "torque source",
            PatientModelKind::Learning => "learning patient (tracks the path)",
        }
    }
}

/// How a torque-source window switches on and off.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EdgeShape {
    /// Full amplitude at once.
    Rectangular,
    /// A raised-cosine ramp of `edge_duration_s` at each end.
    RaisedCosine,
}

/// One active window; outside every window the patient is passive (τ_h = 0).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActiveWindow {
    /// Start of the window, s from the session's start.
    pub start_s: f64,
    /// End of the window, s.
    pub end_s: f64,
    /// Per joint; 0 keeps that joint passive in this window.
    pub amplitude_nm: [f64; 2],
}

/// The virtual patient.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PatientConfig {
    /// Stiff contact (eq. 32) or a torque source.
    pub model: PatientModelKind,
    /// Stiff contact: the stiffness toward the intended posture, N·m/rad.
    pub contact_stiffness_nm_per_rad: f64,
    /// Stiff contact: the damping, N·m·s/rad.
    pub contact_damping_nms_per_rad: f64,
    /// Torque source only.
    pub edge: EdgeShape,
    /// Torque source with raised-cosine edges only.
    pub edge_duration_s: f64,
    /// The windows in which the patient is active (none: passive all session). Not for the
    /// learning patient, who is active all session.
    #[serde(default)]
    pub window: Vec<ActiveWindow>,
    /// The learning patient's effort and ability (model = "learning" only).
    #[serde(default)]
    pub learning: Option<LearningPatientConfig>,
}

/// The learning patient (`model = "learning"`): its own effort toward the exercise path against
/// its arm's own tone, τ_h = a_m·clamp(u_p(φ) + K(θ_r − θ) + D(θ̇_r − θ̇), ±τ_max) − B θ̇ +
/// tremor, with the ability a_m of movement m (one lap of the exercise) changing by a fixed
/// fraction per movement, and u_p the patient's own command, learned from movement to movement
/// from its error, with forgetting (`trial_learning`: a patient who slacks when the robot
/// leaves no error).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LearningPatientConfig {
    /// K: the effort's stiffness toward θ_r at full ability, N·m/rad per joint.
    pub effort_stiffness_nm_per_rad: [f64; 2],
    /// D: the effort's damping toward θ̇_r at full ability, N·m·s/rad per joint.
    pub effort_damping_nms_per_rad: [f64; 2],
    /// τ_max: the most torque the arm gives at full ability, N·m per joint.
    pub max_effort_nm: [f64; 2],
    /// B: the arm's passive tone, a viscous resistance to any motion, N·m·s/rad per joint
    /// (what the robot or the patient's effort must overcome; the arm on the handle is not a
    /// free mass).
    pub passive_damping_nms_per_rad: [f64; 2],
    /// a_0, the ability in the first movement: 0 (none) to 1 (full).
    pub ability_start: f64,
    /// r in [−1, 1]: r > 0 closes that fraction of the gap to full ability each movement
    /// (learning, a_{m+1} = a_m + r(1 − a_m)); r < 0 loses that fraction (fatigue, a_{m+1} =
    /// (1 + r)a_m); 0 keeps it.
    pub ability_change_per_movement: f64,
    /// A tremor's amplitude per joint, N·m (0: none), independent of the ability.
    #[serde(default)]
    pub tremor_amplitude_nm: [f64; 2],
    /// The tremor's frequency, Hz (physiological and pathological tremor: 4–12 Hz).
    #[serde(default = "default_tremor_frequency_hz")]
    pub tremor_frequency_hz: f64,
    /// Seed of the tremor's phase per joint (the session replays to the bit).
    #[serde(default)]
    pub seed: u64,
    /// g_p: the patient's own command u_p learned per rad of a phase bin's mean error, per
    /// movement, N·m/rad (0, the default: no learned command, the effort is feedback alone).
    #[serde(default)]
    pub command_learning_gain_nm_per_rad: [f64; 2],
    /// f_p in (0, 1]: the share of u_p the next movement keeps (1, the default: no forgetting;
    /// below 1 the patient slacks where the error is small).
    #[serde(default = "no_forgetting")]
    pub command_forgetting_factor: f64,
    /// Phase bins of u_p per movement (`trial_learning`), 1 to 200.
    #[serde(default = "default_command_bins")]
    pub command_bins_per_movement: u32,
}

/// 1: nothing forgotten.
fn no_forgetting() -> f64 {
    1.0
}

/// 100 bins: 0.1 s each over the 10 s exercise, finer than the path's bends.
fn default_command_bins() -> u32 {
    100
}

/// 6 Hz: mid-band of the tremors of stroke and Parkinson's disease (4–12 Hz).
fn default_tremor_frequency_hz() -> f64 {
    6.0
}

/// At most this many active windows per session (fixed storage: no allocation at run time).
pub const MAX_WINDOWS: usize = 16;

#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Window {
    pub(crate) start_s: f64,
    pub(crate) end_s: f64,
    pub(crate) amplitude_nm: Vec2,
}

/// The virtual patient of the simulation: a stiff contact (eq. 32) or a torque source, active
/// in its windows.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VirtualPatient {
    pub(crate) kind: PatientModelKind,
    pub(crate) k_e: f64,
    pub(crate) d_e: f64,
    pub(crate) edge: EdgeShape,
    pub(crate) edge_s: f64,
    pub(crate) windows: [Window; MAX_WINDOWS],
    pub(crate) n_windows: usize,
    /// Stiff contact: the engaged window and the intended posture θ_e.
    pub(crate) engaged: Option<(usize, Vec2)>,
    /// The learning patient's effort (model = learning only).
    pub(crate) learning: Option<LearningEffort>,
}

/// The learning patient's effort (module doc): its gains, its ability per movement, and the
/// exercise's reference for the current tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LearningEffort {
    k: Vec2,
    d: Vec2,
    max_nm: Vec2,
    tone: Vec2,
    ability_start: f64,
    change: f64,
    tremor_nm: Vec2,
    tremor_rad_s: f64,
    tremor_phase: Vec2,
    exercise: Exercise,
    lap_s: f64,
    /// θ_r and θ̇_r at the current tick.
    target: (Vec2, Vec2),
    /// a_m of the current tick's movement.
    ability: f64,
    /// u_p: the patient's own learned command along the movement.
    command: TrialLearner,
    /// u_p at the current tick.
    command_now: Vec2,
}

impl LearningEffort {
    /// The effort of a config on an exercise whose lap (one movement) lasts `lap_s`.
    pub fn new(c: &LearningPatientConfig, exercise: Exercise, lap_s: f64) -> LearningEffort {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(c.seed);
        let tau = std::f64::consts::TAU;
        let phase = Vec2::new(rng.gen_range(0.0..tau), rng.gen_range(0.0..tau));
        let pair = |p: [f64; 2]| Vec2::new(p[0], p[1]);
        let reference = exercise.reference(0.0);
        LearningEffort {
            k: pair(c.effort_stiffness_nm_per_rad),
            d: pair(c.effort_damping_nms_per_rad),
            max_nm: pair(c.max_effort_nm),
            tone: pair(c.passive_damping_nms_per_rad),
            ability_start: c.ability_start,
            change: c.ability_change_per_movement,
            tremor_nm: pair(c.tremor_amplitude_nm),
            tremor_rad_s: tau * c.tremor_frequency_hz,
            tremor_phase: phase,
            exercise,
            lap_s,
            target: (reference.theta_r, reference.theta_r_dot),
            ability: c.ability_start,
            command: TrialLearner::new(
                c.command_forgetting_factor,
                pair(c.command_learning_gain_nm_per_rad),
                c.command_bins_per_movement,
            ),
            command_now: Vec2::zeros(),
        }
    }

    /// a_m, the ability in movement m (0-based): a_0 moved by r per movement, in closed form.
    pub fn ability_of_movement(&self, m: u32) -> f64 {
        let (a0, r) = (self.ability_start, self.change);
        let m = m.min(i32::MAX as u32) as i32;
        if m == 0 || r == 0.0 {
            // Exactly a_0 (the closed form below would round it).
            a0
        } else if r > 0.0 {
            1.0 - (1.0 - a0) * (1.0 - r).powi(m)
        } else {
            a0 * (1.0 + r).powi(m)
        }
    }

    /// The ability now.
    pub fn ability(&self) -> f64 {
        self.ability
    }

    /// The patient's own learned command u_p now.
    pub fn command(&self) -> Vec2 {
        self.command_now
    }

    fn begin_tick(&mut self, t: f64, state: &ArmState) {
        let r = self.exercise.reference(t);
        self.target = (r.theta_r, r.theta_r_dot);
        let movements = if self.lap_s > 0.0 {
            t / self.lap_s
        } else {
            0.0
        };
        let movement = movements.floor();
        self.ability = self.ability_of_movement(movement.clamp(0.0, u32::MAX as f64) as u32);
        self.command_now = self.command.step(movements, &(r.theta_r - state.theta));
    }

    fn torque(&self, t: f64, s: &ArmState) -> Vec2 {
        let (theta_r, theta_r_dot) = self.target;
        let effort = self.command_now
            + (theta_r - s.theta).component_mul(&self.k)
            + (theta_r_dot - s.theta_dot).component_mul(&self.d);
        let clamped = effort.zip_map(&self.max_nm, |e, m| e.clamp(-m, m));
        let tremor = self
            .tremor_phase
            .map(|phase| (self.tremor_rad_s * t + phase).sin())
            .component_mul(&self.tremor_nm);
        clamped * self.ability - s.theta_dot.component_mul(&self.tone) + tremor
    }
}

/// More active windows than the patient holds ([`MAX_WINDOWS`]).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("patient.window: at most {MAX_WINDOWS} active windows are supported, got {0}")]
pub struct TooManyWindows(pub usize);

impl VirtualPatient {
    /// The patient of the config (at most [`MAX_WINDOWS`] windows), on the session's exercise
    /// (the learning patient tracks it; one lap of `lap_s` is one movement).
    pub fn new(
        c: &PatientConfig,
        exercise: &Exercise,
        lap_s: f64,
    ) -> Result<VirtualPatient, TooManyWindows> {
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
            learning: match (c.model, &c.learning) {
                (PatientModelKind::Learning, Some(l)) => {
                    Some(LearningEffort::new(l, *exercise, lap_s))
                }
                _ => None,
            },
        })
    }

    /// Which model it is.
    pub fn kind(&self) -> PatientModelKind {
        self.kind
    }

    /// The learning patient's effort (`None` for the other models).
    pub fn learning(&self) -> Option<&LearningEffort> {
        self.learning.as_ref()
    }

    fn window_at(&self, t: f64) -> Option<usize> {
        self.windows[..self.n_windows]
            .iter()
            .position(|w| t >= w.start_s && t < w.end_s)
    }

    /// The first start or end of a window later than `t` (∞ if none): until then
    /// [`VirtualPatient::begin_tick`] of a stiff contact, called at `t`, changes nothing.
    pub(crate) fn next_window_boundary_s(&self, t: f64) -> f64 {
        self.windows[..self.n_windows]
            .iter()
            .flat_map(|w| [w.start_s, w.end_s])
            .filter(|&b| b > t)
            .fold(f64::INFINITY, f64::min)
    }

    /// Called by the plant at each tick boundary with the sampled state: engages or releases
    /// the stiff contact.
    pub fn begin_tick(&mut self, t: f64, state: &ArmState) {
        if let Some(l) = self.learning.as_mut() {
            l.begin_tick(t, state);
        }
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
            PatientModelKind::Learning => match &self.learning {
                Some(l) => l.torque(t, state),
                // Validation requires the table: without it, a passive patient.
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

    fn session() -> crate::config::SessionConfig {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../config/session/case1.toml");
        crate::config::SessionConfig::load(std::path::Path::new(path)).unwrap()
    }

    fn exercise() -> Exercise {
        let cfg = session();
        Exercise::new(&cfg.exercise, &crate::robot::RobotModel::new(&cfg.robot))
    }

    fn config(model: PatientModelKind, edge: EdgeShape) -> PatientConfig {
        PatientConfig {
            learning: None,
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
        let mut p = VirtualPatient::new(
            &config(PatientModelKind::StiffContact, EdgeShape::Rectangular),
            &exercise(),
            10.0,
        )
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
        let p = VirtualPatient::new(
            &config(PatientModelKind::TorqueSource, EdgeShape::RaisedCosine),
            &exercise(),
            10.0,
        )
        .unwrap();
        let s = ArmState {
            theta: Vec2::zeros(),
            theta_dot: Vec2::zeros(),
        };
        assert!(p.torque(6.0, &s).norm() < 1e-12);
        assert!((p.torque(6.025, &s) - Vec2::new(2.5, 1.5)).norm() < 1e-9);
        assert!((p.torque(6.5, &s) - Vec2::new(5.0, 3.0)).norm() < 1e-12);
        let r = VirtualPatient::new(
            &config(PatientModelKind::TorqueSource, EdgeShape::Rectangular),
            &exercise(),
            10.0,
        )
        .unwrap();
        assert_eq!(r.torque(6.0, &s), Vec2::new(5.0, 3.0));
        assert_eq!(r.torque(7.0, &s), Vec2::zeros());
    }

    fn learning_config(change: f64, tremor: f64) -> PatientConfig {
        learning_config_with_command(change, tremor, 0.0, 1.0)
    }

    fn learning_config_with_command(change: f64, tremor: f64, g: f64, f: f64) -> PatientConfig {
        PatientConfig {
            model: PatientModelKind::Learning,
            window: vec![],
            learning: Some(LearningPatientConfig {
                effort_stiffness_nm_per_rad: [30.0, 20.0],
                effort_damping_nms_per_rad: [1.0, 0.5],
                max_effort_nm: [0.6, 0.4],
                passive_damping_nms_per_rad: [1.5, 1.0],
                ability_start: 0.2,
                ability_change_per_movement: change,
                tremor_amplitude_nm: [tremor, tremor],
                tremor_frequency_hz: 6.0,
                seed: 3,
                command_learning_gain_nm_per_rad: [g, g],
                command_forgetting_factor: f,
                command_bins_per_movement: 10,
            }),
            ..config(PatientModelKind::StiffContact, EdgeShape::Rectangular)
        }
    }

    #[test]
    fn the_learning_patients_ability_grows_or_fades_by_its_fraction_per_movement() {
        let learn = VirtualPatient::new(&learning_config(0.5, 0.0), &exercise(), 10.0).unwrap();
        let l = learn.learning().unwrap();
        // a_{m+1} = a_m + r(1 − a_m): 0.2, 0.6, 0.8, 0.9.
        for (m, a) in [(0, 0.2), (1, 0.6), (2, 0.8), (3, 0.9)] {
            assert!((l.ability_of_movement(m) - a).abs() < 1e-12, "m = {m}");
        }
        let fade = VirtualPatient::new(&learning_config(-0.5, 0.0), &exercise(), 10.0).unwrap();
        // a_{m+1} = (1 + r)a_m: 0.2, 0.1, 0.05.
        for (m, a) in [(0, 0.2), (1, 0.1), (2, 0.05)] {
            assert!((fade.learning().unwrap().ability_of_movement(m) - a).abs() < 1e-12);
        }
        let same = VirtualPatient::new(&learning_config(0.0, 0.0), &exercise(), 10.0).unwrap();
        assert_eq!(same.learning().unwrap().ability_of_movement(1000), 0.2);
        // The movement is the lap the tick falls in.
        let mut p = learn;
        let s = ArmState {
            theta: Vec2::zeros(),
            theta_dot: Vec2::zeros(),
        };
        p.begin_tick(25.0, &s);
        assert!((p.learning().unwrap().ability() - 0.8).abs() < 1e-12);
    }

    #[test]
    fn the_learning_patients_torque_is_its_clamped_effort_scaled_by_ability_against_its_tone() {
        let ex = exercise();
        let mut p = VirtualPatient::new(&learning_config(0.5, 0.0), &ex, 10.0).unwrap();
        let r = ex.reference(3.0);
        let on_path = ArmState {
            theta: r.theta_r,
            theta_dot: r.theta_r_dot,
        };
        p.begin_tick(3.0, &on_path);
        // On the path at its speed: no effort, only the tone against the motion.
        let tone = -r.theta_r_dot.component_mul(&Vec2::new(1.5, 1.0));
        assert!((p.torque(3.0, &on_path) - tone).norm() < 1e-12);
        // Behind the path at rest: K·e, clamped to τ_max, times a = 0.2.
        let behind = ArmState {
            theta: r.theta_r - Vec2::new(0.01, 0.05),
            theta_dot: r.theta_r_dot,
        };
        let want = Vec2::new(0.2 * 30.0 * 0.01, 0.2 * 0.4) + tone;
        assert!(
            (p.torque(3.0, &behind) - want).norm() < 1e-12,
            "{}",
            p.torque(3.0, &behind)
        );
        // A tremor of 0.05 N·m stays within its amplitude and is not zero.
        let mut t = VirtualPatient::new(&learning_config(0.5, 0.05), &ex, 10.0).unwrap();
        t.begin_tick(3.0, &on_path);
        let tremor: Vec<f64> = (0..200)
            .map(|i| (t.torque(3.0 + i as f64 * 1e-3, &on_path) - tone)[0])
            .collect();
        assert!(tremor.iter().all(|x| x.abs() <= 0.05 + 1e-12));
        assert!(tremor.iter().any(|x| x.abs() > 0.04));
    }

    #[test]
    fn the_learning_patient_learns_its_command_from_its_error_and_slacks_without_one() {
        let ex = exercise();
        let mut p =
            VirtualPatient::new(&learning_config_with_command(0.0, 0.0, 2.0, 0.5), &ex, 10.0)
                .unwrap();
        let at = |t: f64, lag: f64| {
            let r = ex.reference(t);
            ArmState {
                theta: r.theta_r - Vec2::repeat(lag),
                theta_dot: r.theta_r_dot,
            }
        };
        // Movement 0, 0.01 rad behind the path all along: nothing learned yet.
        for k in 0..1000 {
            let t = f64::from(k) * 0.01;
            p.begin_tick(t, &at(t, 0.01));
            assert_eq!(p.learning().unwrap().command(), Vec2::zeros());
        }
        // Movement 1 on the path: the command is g·ē = 0.02 N·m everywhere...
        p.begin_tick(15.0, &at(15.0, 0.0));
        let learned = p.learning().unwrap().command();
        assert!((learned - Vec2::repeat(0.02)).norm() < 1e-12, "{learned}");
        // ... and its effort is in the torque: a·(u_p + K·0) against the tone.
        let tone = -ex
            .reference(15.0)
            .theta_r_dot
            .component_mul(&Vec2::new(1.5, 1.0));
        let want = learned * 0.2 + tone;
        assert!((p.torque(15.0, &at(15.0, 0.0)) - want).norm() < 1e-12);
        for k in 1001..2000 {
            let t = f64::from(k) * 0.01;
            p.begin_tick(t, &at(t, 0.0));
        }
        // Movement 2, after a movement without error: half of it forgotten (f = 0.5).
        p.begin_tick(25.0, &at(25.0, 0.0));
        let left = p.learning().unwrap().command();
        assert!((left - Vec2::repeat(0.01)).norm() < 1e-12, "{left}");
    }
}
