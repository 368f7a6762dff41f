//! One typed configuration, validated at load.
//!
//! A session file (`config/session/*.toml`) names the robot, controller and limits files it
//! uses (paths relative to the session file) and holds the exercise and the virtual patient.
//! Every physical quantity carries its unit in the field name. [`SessionConfig::load`] parses
//! all files with unknown fields denied and then validates every rule; an error names the file,
//! the field and the rule broken, and nothing starts.

use std::fmt;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

pub mod driver;
pub mod plugin_sections;
pub mod ros2;

pub use plugin_sections::PluginSections;
pub use ros2::Ros2Config;

pub use driver::{
    AbortConnection, BusKind, Cia402Config, DriveSimulatorConfig, DriverConfig, DriverKind,
    JointDriveConfig,
};

use crate::control::registry::{self, PdSection};
use crate::exercise::Exercise;
use crate::robot::RobotModel;

// Each stage's parameters are declared and checked beside the stage; the config re-exports them.
pub use crate::control::admittance::{AdmittanceConfig, AdmittanceForm};
pub use crate::control::impedance::ImpedanceConfig;
pub use crate::control::pd::PdConfig;
pub use crate::control::rls::{RlsConfig, RlsProjection};
pub use crate::estimator::{EsoConfig, EsoForm};

/// A configuration error: which file, which field, which rule.
#[derive(Debug, Clone, PartialEq)]
pub struct ConfigError {
    /// The file that holds the mistake.
    pub file: PathBuf,
    /// The field, as written in the file (`(file)`, `(syntax)` when none applies).
    pub field: String,
    /// The rule it breaks, in words.
    pub rule: String,
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{}: field `{}`: {}",
            self.file.display(),
            self.field,
            self.rule
        )
    }
}

impl std::error::Error for ConfigError {}

/// Physical parameters of the two-link arm (PARAMETERS.md; eq. 10 with ERRATA's mass matrix).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotConfig {
    /// Link 1, shoulder to elbow, m.
    pub link1_length_m: f64,
    /// Link 2, elbow to the handle, m.
    pub link2_length_m: f64,
    /// I1: link 1 plus motor-1 rotor about joint 1.
    pub link1_inertia_kgm2: f64,
    /// m2: motor 2 at the elbow.
    pub elbow_mass_kg: f64,
    /// I2: link 2 plus motor-2 rotor about joint 2.
    pub link2_inertia_kgm2: f64,
    /// me: handle at the end point.
    pub handle_mass_kg: f64,
    /// RK4 sub-steps per control period (torque held constant over the period).
    pub integrator_substeps: u32,
}

impl RobotConfig {
    /// The same robot with every mass and inertia off by `error` (a fraction: 0.1 is 10 %
    /// heavier): a controller's or observer's imperfect model of the plant.
    pub fn with_mass_error(&self, error: f64) -> RobotConfig {
        let f = 1.0 + error;
        RobotConfig {
            link1_inertia_kgm2: self.link1_inertia_kgm2 * f,
            elbow_mass_kg: self.elbow_mass_kg * f,
            link2_inertia_kgm2: self.link2_inertia_kgm2 * f,
            handle_mass_kg: self.handle_mass_kg * f,
            ..self.clone()
        }
    }
}

/// The controllers' file: the stages both controllers share and HIPC's and HAIPC's own.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ControllersConfig {
    /// Posture at which ω_c and the lumped ESO's inertias are evaluated.
    pub nominal_posture_rad: [f64; 2],
    /// The PD stage.
    pub pd: PdConfig,
    /// The admittance stage.
    pub admittance: AdmittanceConfig,
    /// HIPC's fixed impedance.
    pub hipc_impedance: ImpedanceConfig,
    /// HAIPC's RLS.
    pub rls: RlsConfig,
    /// The assist-as-needed controllers' compliant PD (their fixed counterpart's only stage).
    pub assist_pd: PdConfig,
    /// Emken et al.'s error-based assistance (`control::error_based_assist`).
    pub error_based_assist: crate::control::error_based_assist::ErrorBasedAssistConfig,
    /// Wolbrecht et al.'s model-based assistance (`control::model_based_assist`).
    pub model_based_assist: crate::control::model_based_assist::ModelBasedAssistConfig,
    /// The ESO (the estimator process).
    pub eso: EsoConfig,
    /// A build's own controllers' sections, `[plugins.<id>]` (README, "Adding a controller").
    #[serde(default)]
    pub plugins: PluginSections,
}

impl ControllersConfig {
    /// The PD a controller runs: the GA's `[pd]` under the paper's two, the compliant
    /// `[assist_pd]` under the assist-as-needed ones (what `rehab tune` tunes for each).
    pub fn pd_of(&self, kind: ControllerKind) -> &PdConfig {
        match kind.entry().pd {
            PdSection::Paper => &self.pd,
            PdSection::Assist => &self.assist_pd,
        }
    }

    /// As [`ControllersConfig::pd_of`], to change it.
    pub fn pd_of_mut(&mut self, kind: ControllerKind) -> &mut PdConfig {
        match kind.entry().pd {
            PdSection::Paper => &mut self.pd,
            PdSection::Assist => &mut self.assist_pd,
        }
    }
}

/// Safety limits (not part of the paper's method; PARAMETERS.md).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LimitsConfig {
    /// The largest motor torque per joint, N·m.
    pub torque_limit_nm: [f64; 2],
    /// The largest change of the motor torque, N·m/s (shaped per tick).
    pub torque_rate_limit_nm_per_s: f64,
    /// The joint speed beyond which the plant stops, rad/s.
    pub joint_speed_limit_rad_s: f64,
    /// End point must stay inside this box (and the reachable annulus).
    pub workspace_x_m: [f64; 2],
    /// The end point's allowed y range, m.
    pub workspace_y_m: [f64; 2],
    /// Joint damping applied in protective stop (τ = −D θ̇).
    pub protective_stop_damping_nms_per_rad: f64,
    /// A missing command is replaced by the last one for at most this long.
    pub command_hold_time_s: f64,
}

/// The control law a session runs: an entry of the controllers' registry
/// ([`crate::control::registry`]), the one list the config, the CLI, the daemon's offer and the
/// reports read ([`ControllerKind::all`]). Written and read as its id (`"haipc"`).
#[derive(Clone, Copy, PartialEq, Eq, Hash)]
pub struct ControllerKind(u8);

impl ControllerKind {
    /// The paper's method: RLS-adaptive impedance (eqs. 33–36).
    pub const HAIPC: ControllerKind = ControllerKind(registry::index_of("haipc"));
    /// The paper's baseline: fixed impedance (eq. 30) with PD-based admittance.
    pub const HIPC: ControllerKind = ControllerKind(registry::index_of("hipc"));
    /// The compliant PD on the path: the assist-as-needed controllers' fixed counterpart.
    pub const COMPLIANT_PD: ControllerKind = ControllerKind(registry::index_of("compliant-pd"));
    /// Error-based assist-as-needed with forgetting (Emken et al. 2007).
    pub const AAN_EMKEN: ControllerKind = ControllerKind(registry::index_of("aan-emken"));
    /// Model-based assist-as-needed with force decay (Wolbrecht et al. 2008).
    pub const AAN_WOLBRECHT: ControllerKind = ControllerKind(registry::index_of("aan-wolbrecht"));

    /// Every registered controller, in the registry's order (tables and figures list them so):
    /// the shipped ones, then the build's own ([`registry::register_plugins`]).
    pub fn all() -> impl Iterator<Item = ControllerKind> + Clone {
        (0..registry::entries().count()).map(|i| ControllerKind(i as u8))
    }

    /// Its registry entry.
    pub fn entry(self) -> &'static registry::Entry {
        // An index is made only from an entry's position (the constants, `all`, `from_id`),
        // and the registry only grows, once, before anything reads it.
        registry::entry_at(self.0 as usize).expect("a ControllerKind is a registered position")
    }

    /// The controller's name in tables, reports and figures.
    pub fn name(self) -> &'static str {
        self.entry().name
    }

    /// The controller's id in the config, the CLI and commands (`controller = "haipc"`).
    pub fn id(self) -> &'static str {
        self.entry().id
    }

    /// What it is, in one line (the CLI's help, the dashboard's choices).
    pub fn summary(self) -> &'static str {
        self.entry().summary
    }

    /// The controller of an id, if there is one.
    pub fn from_id(id: &str) -> Option<ControllerKind> {
        ControllerKind::all().find(|k| k.id() == id)
    }

    /// The ids, for messages: `haipc, hipc, …`.
    pub fn ids() -> String {
        let ids: Vec<&str> = ControllerKind::all().map(ControllerKind::id).collect();
        ids.join(", ")
    }

    /// A list of controllers to compare (`--controllers`, a study's `controllers`): at least
    /// one, none twice; the error is the rule broken.
    pub fn check_list(list: &[ControllerKind]) -> Result<(), String> {
        if list.is_empty() {
            return Err(format!("name at least one of {}", ControllerKind::ids()));
        }
        match list
            .iter()
            .enumerate()
            .find(|(i, k)| list[..*i].contains(k))
        {
            Some((_, k)) => Err(format!("{} is named twice", k.id())),
            None => Ok(()),
        }
    }
}

impl fmt::Debug for ControllerKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.id())
    }
}

impl Serialize for ControllerKind {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(self.id())
    }
}

impl<'de> Deserialize<'de> for ControllerKind {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<ControllerKind, D::Error> {
        let id = String::deserialize(d)?;
        id.parse().map_err(serde::de::Error::custom)
    }
}

impl std::str::FromStr for ControllerKind {
    type Err = String;

    /// A controller by its id; the error lists every id.
    fn from_str(s: &str) -> Result<ControllerKind, String> {
        ControllerKind::from_id(s).ok_or_else(|| {
            format!(
                "controller must be one of {}, got {s:?}",
                ControllerKind::ids()
            )
        })
    }
}

/// The exercise path: an ellipse the hand follows (a posture when both semi-axes are zero).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExerciseConfig {
    /// The ellipse's centre in the robot's base frame, m.
    pub centre_m: [f64; 2],
    /// Semi-axes a (along x) and b (along y); zero holds a posture.
    pub semi_axes_m: [f64; 2],
    /// One lap, s.
    pub period_s: f64,
    /// Where on the ellipse the session starts, rad (0: +x of the centre).
    pub start_phase_rad: f64,
    /// The path must keep |θ2| ≤ 90° − margin (θ2 = ±90° is singular).
    pub singularity_margin_deg: f64,
}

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

/// How the plant paces the loop.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum LoopMode {
    /// A monotonic timer at the control rate; a late command is handled by the deadline policy.
    Realtime,
    /// Advance only when the command for the current tick has arrived (bit-identical to the
    /// in-process simulation).
    Lockstep,
}

/// Where the loop's processes run: CPU per stage and a real-time priority.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct PlacementConfig {
    /// CPU of the plant (absent: any).
    #[serde(default)]
    pub plant_cpu: Option<usize>,
    /// CPU of the estimator (absent: any).
    #[serde(default)]
    pub estimator_cpu: Option<usize>,
    /// CPU of the controller (absent: any).
    #[serde(default)]
    pub controller_cpu: Option<usize>,
    /// CPU for the supervisor and its telemetry threads: away from the loop's core. The kernel
    /// may be non-preemptive (PREEMPT_NONE): a real-time stage then waits for whatever kernel
    /// work another process is doing on its core.
    #[serde(default)]
    pub supervisor_cpu: Option<usize>,
    /// SCHED_FIFO priority 1–99 of the estimator and the controller; 0 keeps the default
    /// scheduler.
    pub rt_priority: u8,
    /// SCHED_FIFO priority of the plant, above every other stage's (ARCHITECTURE.md: a stage
    /// spinning at the plant's own priority on its core would never be preempted, and the
    /// deadline policy could never fire). 0 keeps the default scheduler.
    #[serde(default)]
    pub plant_rt_priority: u8,
    /// Fail the launch when the priority or affinity cannot be set (else: warn and go on).
    pub require_rt: bool,
}

/// The robot PC's process group (ARCHITECTURE.md).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotPcConfig {
    /// The robot's id (Zenoh key `rehab/<robot_id>/…`).
    pub robot_id: String,
    /// iceoryx2 prefix of this group's services; a launch may override it.
    pub service_prefix: String,
    /// Real time, or lockstep (bit-identical to the in-process simulation).
    pub mode: LoopMode,
    /// The supervisor flags a stage whose output is this late (and commands a protective stop).
    pub stage_timeout_s: f64,
    /// The supervisor's heartbeat to the plant.
    pub supervisor_heartbeat_s: f64,
    /// The plant stops on its own when the supervisor is silent this long.
    pub supervisor_timeout_s: f64,
    /// Every stage must report ready within this.
    pub startup_timeout_s: f64,
    /// After losing its supervisor the plant holds the protective stop this long, then exits.
    pub orphan_hold_s: f64,
    /// CPUs and priorities of the processes.
    pub placement: PlacementConfig,
    /// Zenoh configuration (JSON5) of the supervisor's telemetry, relative to this file;
    /// absent: no telemetry.
    #[serde(default)]
    pub zenoh_config_file: Option<PathBuf>,
    /// Items the telemetry queue holds before the loop drops (and counts) them.
    pub telemetry_queue: usize,
    /// Real time only: the plant sleeps until this long before each deadline, then spins to
    /// it (only once the tick's command is in). 0 (the default) sleeps to the deadline. A
    /// spin trades CPU (this fraction of every period) for a wake-up that does not depend on
    /// the timer's lateness.
    #[serde(default)]
    pub deadline_spin_s: f64,
    /// The driver behind the plant's enforcement layer (absent: the simulated arm).
    #[serde(default)]
    pub driver: DriverConfig,
    /// ROS 2 over rmw_zenoh, published beside the clinic's telemetry (absent: off).
    #[serde(default)]
    pub ros2: Option<Ros2Config>,
}

impl RobotPcConfig {
    /// Checks this file's rules against the session's period and hold time.
    pub fn validate(
        &self,
        file: &Path,
        control_period_s: f64,
        hold_time_s: f64,
    ) -> Result<(), ConfigError> {
        let c = Check { file };
        validate_identifier(&c, "robot_id", &self.robot_id)?;
        validate_identifier(&c, "service_prefix", &self.service_prefix)?;
        c.positive("stage_timeout_s", self.stage_timeout_s)?;
        c.positive("supervisor_heartbeat_s", self.supervisor_heartbeat_s)?;
        c.positive("supervisor_timeout_s", self.supervisor_timeout_s)?;
        c.positive("startup_timeout_s", self.startup_timeout_s)?;
        c.non_negative("orphan_hold_s", self.orphan_hold_s)?;
        for (name, v, max) in [
            ("stage_timeout_s", self.stage_timeout_s, 1.0),
            ("supervisor_heartbeat_s", self.supervisor_heartbeat_s, 0.1),
            ("supervisor_timeout_s", self.supervisor_timeout_s, 1.0),
            ("startup_timeout_s", self.startup_timeout_s, 120.0),
            ("orphan_hold_s", self.orphan_hold_s, 60.0),
        ] {
            if v > max {
                return Err(c.err(name, &format!("must be at most {max} s")));
            }
        }
        if self.supervisor_timeout_s <= 2.0 * self.supervisor_heartbeat_s {
            return Err(c.err(
                "supervisor_timeout_s",
                "must exceed twice supervisor_heartbeat_s, or one late heartbeat stops the robot",
            ));
        }
        if self.stage_timeout_s <= hold_time_s || self.stage_timeout_s < 5.0 * control_period_s {
            return Err(c.err(
                "stage_timeout_s",
                &format!(
                    "must exceed the command hold time ({hold_time_s} s) and five control periods"
                ),
            ));
        }
        if !(self.deadline_spin_s >= 0.0 && self.deadline_spin_s <= 0.5 * control_period_s) {
            return Err(c.err(
                "deadline_spin_s",
                &format!(
                    "must be between 0 and half the control period ({} s)",
                    0.5 * control_period_s
                ),
            ));
        }
        if self.telemetry_queue == 0 || self.telemetry_queue > 1_000_000 {
            return Err(c.err("telemetry_queue", "must be between 1 and 1,000,000 items"));
        }
        let p = &self.placement;
        for (name, prio) in [
            ("placement.rt_priority", p.rt_priority),
            ("placement.plant_rt_priority", p.plant_rt_priority),
        ] {
            if prio > 99 {
                return Err(c.err(
                    name,
                    "SCHED_FIFO priorities are 1–99 (0: default scheduler)",
                ));
            }
        }
        if p.rt_priority > 0 && p.plant_rt_priority <= p.rt_priority {
            return Err(c.err(
                "placement.plant_rt_priority",
                &format!(
                    "must be above rt_priority ({}): the plant must preempt any other stage that spins, or it cannot stop the robot",
                    p.rt_priority
                ),
            ));
        }
        self.driver.validate(file, control_period_s, hold_time_s)?;
        if let Some(ros2) = &self.ros2 {
            ros2.validate(file, control_period_s)?;
        }
        let cpus = std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1);
        for (name, cpu) in [
            ("placement.plant_cpu", self.placement.plant_cpu),
            ("placement.estimator_cpu", self.placement.estimator_cpu),
            ("placement.controller_cpu", self.placement.controller_cpu),
            ("placement.supervisor_cpu", self.placement.supervisor_cpu),
        ] {
            if let Some(cpu) = cpu {
                if cpu >= 1024 {
                    return Err(c.err(name, &format!("no CPU {cpu} (this machine has {cpus})")));
                }
            }
        }
        Ok(())
    }
}

/// Identifiers become file names (iceoryx2) and key-expression chunks (Zenoh).
pub fn validate_identifier_str(v: &str) -> Result<(), String> {
    if v.is_empty() || v.len() > 32 {
        return Err(format!("must be 1 to 32 characters, got {:?}", v));
    }
    if !v
        .chars()
        .all(|ch| ch.is_ascii_alphanumeric() || ch == '_' || ch == '-')
    {
        return Err(format!(
            "may hold only ASCII letters, digits, '_' and '-', got {v:?}"
        ));
    }
    Ok(())
}

fn validate_identifier(c: &Check, field: &str, v: &str) -> Result<(), ConfigError> {
    validate_identifier_str(v).map_err(|rule| c.err(field, &rule))
}

/// The session file as written.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct SessionFile {
    name: String,
    robot_file: PathBuf,
    controllers_file: PathBuf,
    limits_file: PathBuf,
    robot_pc_file: PathBuf,
    controller: ControllerKind,
    duration_s: f64,
    control_period_s: f64,
    exercise: ExerciseConfig,
    patient: PatientConfig,
}

/// Everything one session needs, loaded and validated.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SessionConfig {
    /// The session's name (1–64 characters), in reports and the record.
    pub name: String,
    /// The control law.
    pub controller: ControllerKind,
    /// The session's length, s.
    pub duration_s: f64,
    /// The control period Δt, s (at most 0.1).
    pub control_period_s: f64,
    /// The arm (`robot_file`).
    pub robot: RobotConfig,
    /// The controllers' parameters (`controllers_file`).
    pub controllers: ControllersConfig,
    /// The safety limits (`limits_file`).
    pub limits: LimitsConfig,
    /// The exercise path.
    pub exercise: ExerciseConfig,
    /// The virtual patient.
    pub patient: PatientConfig,
    /// The robot PC's process group (`robot_pc_file`).
    pub robot_pc: RobotPcConfig,
    /// Where each part came from, for error messages.
    pub sources: ConfigSources,
}

/// The files a session was loaded from.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct ConfigSources {
    /// The session file.
    pub session: PathBuf,
    /// The robot file it names.
    pub robot: PathBuf,
    /// The controllers file.
    pub controllers: PathBuf,
    /// The limits file.
    pub limits: PathBuf,
    /// The robot PC file.
    pub robot_pc: PathBuf,
}

fn read_toml<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T, ConfigError> {
    let text = std::fs::read_to_string(path).map_err(|e| ConfigError {
        file: path.to_path_buf(),
        field: "(file)".into(),
        rule: format!("cannot be read: {e}"),
    })?;
    parse_toml(path, &text)
}

fn parse_toml<T: for<'de> Deserialize<'de>>(path: &Path, text: &str) -> Result<T, ConfigError> {
    toml::from_str(text).map_err(|e| {
        let message = e.message().to_string();
        let location = e
            .span()
            .map(|span| {
                let line = text[..span.start.min(text.len())].matches('\n').count() + 1;
                format!(" (line {line})")
            })
            .unwrap_or_default();
        ConfigError {
            file: path.to_path_buf(),
            field: field_from_toml_message(&message),
            rule: format!("{message}{location}"),
        }
    })
}

/// toml's messages name the missing or unknown field in backticks; pull it out when present.
fn field_from_toml_message(message: &str) -> String {
    let mut parts = message.split('`');
    match (parts.next(), parts.next()) {
        (Some(_), Some(field)) if !field.is_empty() => field.to_string(),
        _ => "(syntax)".into(),
    }
}

impl SessionConfig {
    /// Loads a session file and the files it names, then validates everything.
    pub fn load(session_path: &Path) -> Result<SessionConfig, ConfigError> {
        let file: SessionFile = read_toml(session_path)?;
        let dir = session_path.parent().unwrap_or_else(|| Path::new("."));
        let sources = ConfigSources {
            session: session_path.to_path_buf(),
            robot: dir.join(&file.robot_file),
            controllers: dir.join(&file.controllers_file),
            limits: dir.join(&file.limits_file),
            robot_pc: dir.join(&file.robot_pc_file),
        };
        let config = SessionConfig {
            name: file.name,
            controller: file.controller,
            duration_s: file.duration_s,
            control_period_s: file.control_period_s,
            robot: read_toml(&sources.robot)?,
            controllers: read_toml(&sources.controllers)?,
            limits: read_toml(&sources.limits)?,
            robot_pc: read_toml(&sources.robot_pc)?,
            exercise: file.exercise,
            patient: file.patient,
            sources,
        };
        config.validate()?;
        Ok(config)
    }

    /// Replaces the controllers part with another file (for example the tuning's output)
    /// and validates again.
    pub fn with_controllers_file(mut self, path: &Path) -> Result<SessionConfig, ConfigError> {
        self.controllers = read_toml(path)?;
        self.sources.controllers = path.to_path_buf();
        self.validate()?;
        Ok(self)
    }

    /// Replaces the robot PC part with another file (`rehab launch --robot-pc`: the same
    /// session through another driver) and validates again.
    pub fn with_robot_pc_file(mut self, path: &Path) -> Result<SessionConfig, ConfigError> {
        self.robot_pc = read_toml(path)?;
        self.sources.robot_pc = path.to_path_buf();
        self.validate()?;
        Ok(self)
    }

    /// The controllers part as TOML text (what the tuning writes out).
    pub fn controllers_toml(&self) -> String {
        toml::to_string(&self.controllers).unwrap_or_default()
    }

    /// The telemetry's Zenoh configuration file, resolved against the robot_pc file.
    pub fn zenoh_config_path(&self) -> Option<PathBuf> {
        let dir = self
            .sources
            .robot_pc
            .parent()
            .unwrap_or_else(|| Path::new("."));
        self.robot_pc
            .zenoh_config_file
            .as_ref()
            .map(|f| dir.join(f))
    }

    /// Number of control ticks in the session.
    pub fn ticks(&self) -> u64 {
        (self.duration_s / self.control_period_s).round() as u64
    }

    /// Checks every rule; the first violation is returned.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.validate_timing()?;
        self.validate_robot()?;
        self.validate_controllers()?;
        self.validate_limits()?;
        self.robot_pc.validate(
            &self.sources.robot_pc,
            self.control_period_s,
            self.limits.command_hold_time_s,
        )?;
        self.validate_exercise()?;
        // The bins' rule needs the movement's length (checked just above).
        self.controllers.error_based_assist.validate(
            &Check {
                file: &self.sources.controllers,
            },
            self.exercise.period_s / self.control_period_s,
        )?;
        self.validate_patient()?;
        self.validate_path()
    }

    fn validate_timing(&self) -> Result<(), ConfigError> {
        let session = Check {
            file: &self.sources.session,
        };
        session.positive("duration_s", self.duration_s)?;
        session.positive("control_period_s", self.control_period_s)?;
        if self.control_period_s > 0.1 {
            return Err(session.err("control_period_s", "must be at most 0.1 s (a 10 Hz loop)"));
        }
        if self.duration_s / self.control_period_s > 1e8 {
            return Err(session.err("duration_s", "more than 1e8 ticks in one session"));
        }
        if self.name.is_empty() || self.name.len() > 64 {
            return Err(session.err("name", "must be 1 to 64 characters"));
        }
        Ok(())
    }

    fn validate_robot(&self) -> Result<(), ConfigError> {
        let r = &self.robot;
        let robot = Check {
            file: &self.sources.robot,
        };
        robot.positive("link1_length_m", r.link1_length_m)?;
        robot.positive("link2_length_m", r.link2_length_m)?;
        robot.positive("link1_inertia_kgm2", r.link1_inertia_kgm2)?;
        robot.non_negative("elbow_mass_kg", r.elbow_mass_kg)?;
        robot.positive("link2_inertia_kgm2", r.link2_inertia_kgm2)?;
        robot.non_negative("handle_mass_kg", r.handle_mass_kg)?;
        if r.integrator_substeps == 0 || r.integrator_substeps > 1000 {
            return Err(robot.err("integrator_substeps", "must be between 1 and 1000"));
        }
        Ok(())
    }

    fn validate_controllers(&self) -> Result<(), ConfigError> {
        let c = &self.controllers;
        let ctl = Check {
            file: &self.sources.controllers,
        };
        ctl.finite_pair("nominal_posture_rad", c.nominal_posture_rad)?;
        c.pd.validate(&ctl, "pd")?;
        c.admittance.validate(&ctl)?;
        c.hipc_impedance.validate(&ctl)?;
        c.rls.validate(&ctl)?;
        c.assist_pd.validate(&ctl, "assist_pd")?;
        c.model_based_assist.validate(&ctl)?;
        c.eso.validate(&ctl)?;
        validate_plugin_sections(c, &ctl)?;
        if let Some(wc) = c.eso.crossover_rad_s {
            ctl.positive("eso.crossover_rad_s[0]", wc[0])?;
            ctl.positive("eso.crossover_rad_s[1]", wc[1])?;
        } else if c.pd.kp_nm_per_rad.iter().any(|&kp| kp <= 0.0) {
            return Err(ctl.err(
                "eso.crossover_rad_s",
                "must be given when a joint's Kp is 0 (ω_c = √(Kp/M_ii) would be 0)",
            ));
        }
        Ok(())
    }

    fn validate_limits(&self) -> Result<(), ConfigError> {
        let l = &self.limits;
        let lim = Check {
            file: &self.sources.limits,
        };
        lim.positive("torque_limit_nm[0]", l.torque_limit_nm[0])?;
        lim.positive("torque_limit_nm[1]", l.torque_limit_nm[1])?;
        lim.positive("torque_rate_limit_nm_per_s", l.torque_rate_limit_nm_per_s)?;
        lim.positive("joint_speed_limit_rad_s", l.joint_speed_limit_rad_s)?;
        lim.ordered("workspace_x_m", l.workspace_x_m)?;
        lim.ordered("workspace_y_m", l.workspace_y_m)?;
        lim.non_negative(
            "protective_stop_damping_nms_per_rad",
            l.protective_stop_damping_nms_per_rad,
        )?;
        lim.non_negative("command_hold_time_s", l.command_hold_time_s)?;
        if l.command_hold_time_s > 0.1 {
            return Err(lim.err(
                "command_hold_time_s",
                "must be at most 0.1 s: longer, a dead controller's last torque stays on the handle too long",
            ));
        }
        for j in 0..2 {
            if l.torque_limit_nm[j] > 100.0 {
                return Err(lim.err(
                    &format!("torque_limit_nm[{j}]"),
                    "must be at most 100 N·m (a desktop rehabilitation robot)",
                ));
            }
        }
        Ok(())
    }

    fn validate_exercise(&self) -> Result<(), ConfigError> {
        let session = Check {
            file: &self.sources.session,
        };
        let e = &self.exercise;
        session.finite_pair("exercise.centre_m", e.centre_m)?;
        session.non_negative_pair("exercise.semi_axes_m", e.semi_axes_m)?;
        session.positive("exercise.period_s", e.period_s)?;
        session.finite("exercise.start_phase_rad", e.start_phase_rad)?;
        if !(e.singularity_margin_deg > 0.0 && e.singularity_margin_deg < 90.0) {
            return Err(session.err(
                "exercise.singularity_margin_deg",
                "must be in (0, 90) degrees",
            ));
        }
        Ok(())
    }

    fn validate_patient(&self) -> Result<(), ConfigError> {
        let session = Check {
            file: &self.sources.session,
        };
        let p = &self.patient;
        session.non_negative(
            "patient.contact_stiffness_nm_per_rad",
            p.contact_stiffness_nm_per_rad,
        )?;
        if p.model == PatientModelKind::StiffContact && p.contact_stiffness_nm_per_rad <= 0.0 {
            return Err(session.err(
                "patient.contact_stiffness_nm_per_rad",
                "must be positive for the stiff-contact patient (θ_e = θ(t_on) + A/K_e)",
            ));
        }
        session.non_negative(
            "patient.contact_damping_nms_per_rad",
            p.contact_damping_nms_per_rad,
        )?;
        session.non_negative("patient.edge_duration_s", p.edge_duration_s)?;
        self.validate_learning(&session)?;
        if p.window.len() > crate::patient::MAX_WINDOWS {
            return Err(session.err(
                "patient.window",
                &format!(
                    "at most {} active windows, got {}",
                    crate::patient::MAX_WINDOWS,
                    p.window.len()
                ),
            ));
        }
        for (i, w) in p.window.iter().enumerate() {
            let field = |name: &str| format!("patient.window[{i}].{name}");
            session.finite(&field("start_s"), w.start_s)?;
            session.finite(&field("end_s"), w.end_s)?;
            if w.start_s < 0.0 || w.end_s <= w.start_s {
                return Err(session.err(&field("end_s"), "a window needs 0 ≤ start_s < end_s"));
            }
            session.finite_pair(&field("amplitude_nm"), w.amplitude_nm)?;
            if i > 0 && w.start_s < p.window[i - 1].end_s {
                return Err(session.err(
                    &field("start_s"),
                    "windows must be in time order and must not overlap",
                ));
            }
            if p.model == PatientModelKind::TorqueSource
                && p.edge == EdgeShape::RaisedCosine
                && 2.0 * p.edge_duration_s > w.end_s - w.start_s
            {
                return Err(session.err(
                    "patient.edge_duration_s",
                    "two edges must fit inside every active window",
                ));
            }
        }
        Ok(())
    }

    fn validate_learning(&self, session: &Check) -> Result<(), ConfigError> {
        let p = &self.patient;
        let l = match (p.model, &p.learning) {
            (PatientModelKind::Learning, Some(l)) => l,
            (PatientModelKind::Learning, None) => {
                return Err(session.err(
                    "patient.learning",
                    "the learning patient needs its [patient.learning] table",
                ))
            }
            (_, Some(_)) => {
                return Err(session.err("patient.learning", "is for model = \"learning\" only"))
            }
            (_, None) => return Ok(()),
        };
        if !p.window.is_empty() {
            return Err(session.err(
                "patient.window",
                "the learning patient is active all session: it takes no windows",
            ));
        }
        let field = |name: &str| format!("patient.learning.{name}");
        session.non_negative_pair(
            &field("effort_stiffness_nm_per_rad"),
            l.effort_stiffness_nm_per_rad,
        )?;
        session.non_negative_pair(
            &field("effort_damping_nms_per_rad"),
            l.effort_damping_nms_per_rad,
        )?;
        session.non_negative_pair(&field("max_effort_nm"), l.max_effort_nm)?;
        session.non_negative_pair(
            &field("passive_damping_nms_per_rad"),
            l.passive_damping_nms_per_rad,
        )?;
        session.non_negative_pair(&field("tremor_amplitude_nm"), l.tremor_amplitude_nm)?;
        if !(0.0..=1.0).contains(&l.ability_start) {
            return Err(session.err(&field("ability_start"), "must be in [0, 1]"));
        }
        if !(-1.0..=1.0).contains(&l.ability_change_per_movement) {
            return Err(session.err(&field("ability_change_per_movement"), "must be in [−1, 1]"));
        }
        let nyquist = 0.5 / self.control_period_s;
        if !(l.tremor_frequency_hz > 0.0 && l.tremor_frequency_hz < nyquist) {
            return Err(session.err(
                &field("tremor_frequency_hz"),
                &format!("must be in (0, {nyquist}) Hz: above half the control rate the loop cannot see it"),
            ));
        }
        validate_learned_command(l, session)
    }

    /// The exercise path must be reachable, keep clear of the singularity, and stay inside the
    /// workspace box.
    fn validate_path(&self) -> Result<(), ConfigError> {
        let (s, e, l) = (&self.sources, &self.exercise, &self.limits);
        let session = Check { file: &s.session };
        let model = RobotModel::new(&self.robot);
        if let Err(e) = Exercise::new(&self.exercise, &model).check_path(self.duration_s) {
            return Err(session.err("exercise", &e.to_string()));
        }
        // ... and inside the workspace box.
        let exercise = Exercise::new(&self.exercise, &model);
        let samples = 2000usize;
        for i in 0..=samples {
            let t = self.duration_s.min(e.period_s) * i as f64 / samples as f64;
            let p = exercise.point(t);
            if p[0] < l.workspace_x_m[0]
                || p[0] > l.workspace_x_m[1]
                || p[1] < l.workspace_y_m[0]
                || p[1] > l.workspace_y_m[1]
            {
                return Err(session.err(
                    "exercise",
                    &format!(
                        "point ({:.4}, {:.4}) m at t = {t:.3} s lies outside the workspace box \
                         x ∈ [{}, {}] m, y ∈ [{}, {}] m of {}",
                        p[0],
                        p[1],
                        l.workspace_x_m[0],
                        l.workspace_x_m[1],
                        l.workspace_y_m[0],
                        l.workspace_y_m[1],
                        s.limits.display()
                    ),
                ));
            }
        }
        Ok(())
    }
}

/// The learning patient's own command (`trial_learning`): its gain, forgetting and bins.
fn validate_learned_command(l: &LearningPatientConfig, session: &Check) -> Result<(), ConfigError> {
    let field = |name: &str| format!("patient.learning.{name}");
    session.non_negative_pair(
        &field("command_learning_gain_nm_per_rad"),
        l.command_learning_gain_nm_per_rad,
    )?;
    if !(l.command_forgetting_factor > 0.0 && l.command_forgetting_factor <= 1.0) {
        return Err(session.err(
            &field("command_forgetting_factor"),
            "must be in (0, 1] (1: no forgetting)",
        ));
    }
    let bins = l.command_bins_per_movement;
    let max = crate::trial_learning::MAX_BINS;
    if bins == 0 || bins as usize > max {
        return Err(session.err(
            &field("command_bins_per_movement"),
            &format!("must be between 1 and {max}, got {bins}"),
        ));
    }
    Ok(())
}

/// `[plugins.<id>]`: a section for each of the build's controllers that takes one (checked by
/// its entry), and none for a controller this build does not run or that takes none.
fn validate_plugin_sections(c: &ControllersConfig, ctl: &Check) -> Result<(), ConfigError> {
    for id in c.plugins.ids() {
        let field = format!("plugins.{id}");
        match ControllerKind::from_id(id).map(|k| k.entry().check_section) {
            Some(Some(_)) => {}
            Some(None) => {
                return Err(ctl.err(&field, "this controller takes no section of its own"));
            }
            None => {
                let rule = format!(
                    "no controller of this build has this id (it runs {})",
                    ControllerKind::ids()
                );
                return Err(ctl.err(&field, &rule));
            }
        }
    }
    for kind in ControllerKind::all() {
        let Some(check) = kind.entry().check_section else {
            continue;
        };
        let field = format!("plugins.{}", kind.id());
        let section = c
            .plugins
            .get(kind.id())
            .ok_or_else(|| ctl.err(&field, "missing: the controller's parameters"))?;
        check(section).map_err(|e| match e.field.as_str() {
            "" => ctl.err(&field, &e.rule),
            f => ctl.err(&format!("{field}.{f}"), &e.rule),
        })?;
    }
    Ok(())
}

/// A file's rules, each error naming the file, the field and the rule (also used by the
/// controllers' own parameter sections, beside their laws).
pub(crate) struct Check<'a> {
    pub(crate) file: &'a Path,
}

impl Check<'_> {
    pub(crate) fn err(&self, field: &str, rule: &str) -> ConfigError {
        ConfigError {
            file: self.file.to_path_buf(),
            field: field.into(),
            rule: rule.into(),
        }
    }
    pub(crate) fn finite(&self, field: &str, v: f64) -> Result<(), ConfigError> {
        if v.is_finite() {
            Ok(())
        } else {
            Err(self.err(field, &format!("must be a finite number, got {v}")))
        }
    }
    pub(crate) fn positive(&self, field: &str, v: f64) -> Result<(), ConfigError> {
        if v.is_finite() && v > 0.0 {
            Ok(())
        } else {
            Err(self.err(field, &format!("must be positive, got {v}")))
        }
    }
    pub(crate) fn non_negative(&self, field: &str, v: f64) -> Result<(), ConfigError> {
        if v.is_finite() && v >= 0.0 {
            Ok(())
        } else {
            Err(self.err(field, &format!("must be zero or positive, got {v}")))
        }
    }
    pub(crate) fn finite_pair(&self, field: &str, v: [f64; 2]) -> Result<(), ConfigError> {
        self.finite(&format!("{field}[0]"), v[0])?;
        self.finite(&format!("{field}[1]"), v[1])
    }
    pub(crate) fn non_negative_pair(&self, field: &str, v: [f64; 2]) -> Result<(), ConfigError> {
        self.non_negative(&format!("{field}[0]"), v[0])?;
        self.non_negative(&format!("{field}[1]"), v[1])
    }
    pub(crate) fn ordered(&self, field: &str, v: [f64; 2]) -> Result<(), ConfigError> {
        self.finite_pair(field, v)?;
        if v[0] < v[1] {
            Ok(())
        } else {
            Err(self.err(
                field,
                &format!("must be [min, max] with min < max, got {v:?}"),
            ))
        }
    }
}
