//! One typed configuration, validated at load.
//!
//! A session file (`config/session/*.toml`) names the robot, controller and limits files it
//! uses (paths relative to the session file) and holds the exercise and the virtual patient.
//! Every physical quantity carries its unit in the field name. [`SessionConfig::load`] parses
//! all files with unknown fields denied and then validates every rule; an error names the file,
//! the field and the rule broken, and nothing starts.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

pub mod driver;

pub use rehab_wire::ros2::Ros2Config;

pub use driver::{
    AbortConnection, BusKind, Cia402Config, DriveSimulatorConfig, DriverConfig, DriverKind,
    JointDriveConfig,
};

use crate::exercise::Exercise;
use crate::robot::RobotModel;
pub(crate) use rehab_wire::check::Check;
pub use rehab_wire::check::{validate_identifier_str, ConfigError};

// Each stage's parameters are declared and checked beside the stage; the config re-exports them.
pub use crate::control::admittance::{AdmittanceConfig, AdmittanceForm};
pub use crate::control::controllers_file::ControllersConfig;
pub use crate::control::impedance::ImpedanceConfig;
pub use crate::control::pd::PdConfig;
pub use crate::control::plugin_sections::PluginSections;
pub use crate::control::registry::ControllerKind;
pub use crate::control::rls::{RlsConfig, RlsProjection};
pub use crate::estimator::{EsoConfig, EsoForm};
pub use crate::exercise::ExerciseConfig;
pub use crate::patient::{
    ActiveWindow, EdgeShape, LearningPatientConfig, PatientConfig, PatientModelKind,
};
pub use crate::robot::RobotConfig;
pub use crate::safety::deadline::LoopMode;
pub use crate::safety::LimitsConfig;
pub use crate::teleop::TeleopConfig;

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
    /// Remote guidance's bounds (absent: TELEOP.md's defaults, remote guidance off).
    #[serde(default)]
    pub teleop: TeleopConfig,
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
        self.teleop.validate(file, control_period_s)?;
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
        self.validate_path()?;
        self.validate_teleop()
    }

    /// Where remote guidance is allowed, its workspace must fit the arm, the limits and the
    /// whole exercise (the stage checks it as it is built).
    fn validate_teleop(&self) -> Result<(), ConfigError> {
        if !self.robot_pc.teleop.remote_guidance_allowed {
            return Ok(());
        }
        let model = RobotModel::new(&self.robot);
        let plan = crate::exercise::ExercisePlan::new(
            Exercise::new(&self.exercise, &model),
            self.control_period_s,
        );
        crate::teleop::Teleop::new(
            &self.robot_pc.teleop,
            &self.limits,
            &model,
            &plan,
            self.control_period_s,
        )
        .map(|_| ())
        .map_err(|e| {
            Check {
                file: &self.sources.robot_pc,
            }
            .err("teleop", &e.to_string())
        })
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
