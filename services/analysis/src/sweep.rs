//! `rehab sweep`: where HAIPC pays. A study file names grids of axes (the patient, the task,
//! the observer, the adaptive law, noise, model error); at every point of every grid both
//! controllers run the same session in-process ([`Simulation::perturbed`]), in parallel
//! (rayon), and one row records what each did. Deterministic for a given file and seed: each
//! point's noise is seeded from the study's seed and the point's index, and the rows come out
//! in grid order whatever the thread count.
//!
//! The study file (TOML):
//!
//! ```toml
//! session = "../session/case1.toml"   # relative to this file
//! seed = 7
//! threads = 0                          # 0: every core
//! duration_s = 30.0                    # optional: each session's length
//!
//! [[grid]]
//! name = "contact"
//! axes = [
//!   { axis = "contact_stiffness_nm_per_rad", from = 1.0, to = 1000.0, steps = 10, scale = "log" },
//!   { axis = "patient_amplitude_nm", values = [1.0, 3.0, 5.0] },
//!   { axis = "patient_model", values = ["stiff_contact", "torque_source"] },
//! ]
//! ```
//!
//! Every other axis stays at the session's value. Bad axis names, empty ranges and values out
//! of range are rejected before any session runs, naming the file and the field.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

use rayon::prelude::*;
use rehab_common::batch;
use rehab_common::config::{
    ConfigError, ControllerKind, EdgeShape, ExerciseConfig, PatientModelKind, RlsProjection,
    SessionConfig,
};
use rehab_common::exercise::ExercisePlan;
use rehab_common::metrics::{reduction, SessionMetrics};
use rehab_common::sim::{Perturbation, Simulation};
use serde::{Deserialize, Serialize};

use crate::report::raise_limits_for_torque_source;

/// What can be varied. Numeric axes take numbers, the others their names.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Axis {
    /// K_e of the stiff-contact patient (eq. 32), N·m/rad.
    ContactStiffnessNmPerRad,
    /// D_e of the stiff-contact patient, N·m·s/rad.
    ContactDampingNmsPerRad,
    /// The largest patient amplitude over the windows and joints, N·m (every amplitude scaled).
    PatientAmplitudeNm,
    /// The length of every active window, s (each keeps its start).
    WindowLengthS,
    /// The edges of the torque source's windows: `rectangular` or `raised_cosine`.
    WindowEdge,
    /// `stiff_contact` or `torque_source`.
    PatientModel,
    /// The ESO's bandwidth, as a multiple of the PD loop's crossover.
    EsoBandwidthFactor,
    /// The RLS forgetting factor λ ∈ (0, 1].
    RlsForgettingFactor,
    /// The RLS projection: `none` or `non_negative` (D̂, K̂ ≥ 0).
    RlsProjection,
    /// Standard deviation of the noise on the measured joint angles, rad.
    AngleNoiseRad,
    /// Fractional error of the masses and inertias in the controller's and observer's model.
    ModelError,
}

impl Axis {
    /// Every axis, in the CSV's order.
    pub const ALL: [Axis; 11] = [
        Axis::ContactStiffnessNmPerRad,
        Axis::ContactDampingNmsPerRad,
        Axis::PatientAmplitudeNm,
        Axis::WindowLengthS,
        Axis::WindowEdge,
        Axis::PatientModel,
        Axis::EsoBandwidthFactor,
        Axis::RlsForgettingFactor,
        Axis::RlsProjection,
        Axis::AngleNoiseRad,
        Axis::ModelError,
    ];

    /// The axis's name in the study file and the CSV.
    pub fn name(self) -> &'static str {
        match self {
            Axis::ContactStiffnessNmPerRad => "contact_stiffness_nm_per_rad",
            Axis::ContactDampingNmsPerRad => "contact_damping_nms_per_rad",
            Axis::PatientAmplitudeNm => "patient_amplitude_nm",
            Axis::WindowLengthS => "window_length_s",
            Axis::WindowEdge => "window_edge",
            Axis::PatientModel => "patient_model",
            Axis::EsoBandwidthFactor => "eso_bandwidth_factor",
            Axis::RlsForgettingFactor => "rls_forgetting_factor",
            Axis::RlsProjection => "rls_projection",
            Axis::AngleNoiseRad => "angle_noise_rad",
            Axis::ModelError => "model_error",
        }
    }

    fn from_name(name: &str) -> Option<Axis> {
        Axis::ALL.into_iter().find(|a| a.name() == name)
    }

    /// The allowed range of a numeric axis (inclusive ends as the words say), or the names of a
    /// categorical one.
    fn domain(self) -> Domain {
        match self {
            Axis::ContactStiffnessNmPerRad => Domain::Number(1e-3, 1e6, "in (0, 1e6] N·m/rad"),
            Axis::ContactDampingNmsPerRad => Domain::Number(0.0, 1e4, "in [0, 1e4] N·m·s/rad"),
            Axis::PatientAmplitudeNm => Domain::Number(0.0, 50.0, "in [0, 50] N·m"),
            Axis::WindowLengthS => Domain::Number(0.01, 1e4, "in [0.01, 1e4] s"),
            Axis::EsoBandwidthFactor => Domain::Number(0.1, 100.0, "in [0.1, 100]"),
            Axis::RlsForgettingFactor => Domain::Number(0.5, 1.0, "in [0.5, 1]"),
            Axis::AngleNoiseRad => Domain::Number(0.0, 0.1, "in [0, 0.1] rad"),
            Axis::ModelError => Domain::Number(-0.9, 2.0, "in [−0.9, 2] (a fraction)"),
            Axis::WindowEdge => Domain::Names(&["rectangular", "raised_cosine"]),
            Axis::PatientModel => Domain::Names(&["stiff_contact", "torque_source"]),
            Axis::RlsProjection => Domain::Names(&["none", "non_negative"]),
        }
    }
}

enum Domain {
    /// Lowest, highest, the rule in words.
    Number(f64, f64, &'static str),
    Names(&'static [&'static str]),
}

/// One value of an axis.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Value {
    /// A numeric axis's value.
    Number(f64),
    /// A categorical axis's value, by name.
    Name(String),
}

impl std::fmt::Display for Value {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Value::Number(x) => write!(f, "{x}"),
            Value::Name(s) => f.write_str(s),
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
enum Scale {
    Linear,
    Log,
}

/// An axis as the file gives it: a list of values, or a range.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct AxisSpec {
    axis: String,
    values: Option<Vec<Value>>,
    from: Option<f64>,
    to: Option<f64>,
    steps: Option<usize>,
    scale: Option<Scale>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct GridSpec {
    name: String,
    axes: Vec<AxisSpec>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct StudyFile {
    session: PathBuf,
    /// The controllers each point runs, in the CSV's order (default: HIPC, then HAIPC).
    #[serde(default = "paper_pair")]
    controllers: Vec<ControllerKind>,
    #[serde(default)]
    seed: u64,
    #[serde(default)]
    threads: usize,
    duration_s: Option<f64>,
    grid: Vec<GridSpec>,
}

/// The paper's two controllers, baseline first (the default study's columns).
fn paper_pair() -> Vec<ControllerKind> {
    vec![ControllerKind::HIPC, ControllerKind::HAIPC]
}

/// One grid of the study: its axes and their values, the cartesian product its points.
#[derive(Debug, Clone)]
pub struct Grid {
    /// The grid's name (its CSV rows and figures are named after it).
    pub name: String,
    /// Its axes, each with its values.
    pub axes: Vec<(Axis, Vec<Value>)>,
}

impl Grid {
    /// Every point: one value per axis, the last axis varying fastest.
    pub fn points(&self) -> Vec<Vec<(Axis, Value)>> {
        self.axes
            .iter()
            .fold(vec![Vec::new()], |acc, (axis, values)| {
                acc.iter()
                    .flat_map(|p| {
                        values.iter().map(move |v| {
                            let mut q = p.clone();
                            q.push((*axis, v.clone()));
                            q
                        })
                    })
                    .collect()
            })
    }
}

/// A study, loaded and checked: the base session and the grids.
#[derive(Debug, Clone)]
pub struct Study {
    /// The study file.
    pub file: PathBuf,
    /// The base session, loaded and validated.
    pub session: SessionConfig,
    /// The controllers each point runs (at least one, none twice), in the CSV's order.
    pub controllers: Vec<ControllerKind>,
    /// Seed of the study's noise (a study replays to the bit).
    pub seed: u64,
    /// Worker threads; 0 uses every core.
    pub threads: usize,
    /// The grids, in the file's order.
    pub grids: Vec<Grid>,
}

impl Study {
    /// Loads and checks the study: every axis name, range and value, and every point's session
    /// config, before anything runs.
    pub fn load(path: &Path) -> Result<Study, ConfigError> {
        let err = |field: &str, rule: String| ConfigError {
            file: path.to_path_buf(),
            field: field.into(),
            rule,
        };
        let text =
            std::fs::read_to_string(path).map_err(|e| err("", format!("cannot read: {e}")))?;
        let file: StudyFile = toml::from_str(&text).map_err(|e| err("", e.to_string()))?;
        let base = path.parent().unwrap_or_else(|| Path::new("."));
        let mut session = SessionConfig::load(&base.join(&file.session))?;
        if let Some(d) = file.duration_s {
            if !(d.is_finite() && d > 0.0 && d <= 3600.0) {
                return Err(err("duration_s", "must be in (0, 3600] s".into()));
            }
            session.duration_s = d;
            session.validate()?;
        }
        if file.threads > 1024 {
            return Err(err(
                "threads",
                "must be at most 1024 (0: every core)".into(),
            ));
        }
        if file.grid.is_empty() {
            return Err(err("grid", "the study needs at least one [[grid]]".into()));
        }
        ControllerKind::check_list(&file.controllers).map_err(|rule| err("controllers", rule))?;
        let grids = file
            .grid
            .iter()
            .enumerate()
            .map(|(g, spec)| {
                grid(spec, &|field, rule| {
                    err(&format!("grid[{g}].{field}"), rule)
                })
            })
            .collect::<Result<Vec<_>, _>>()?;
        let study = Study {
            file: path.to_path_buf(),
            session,
            controllers: file.controllers,
            seed: file.seed,
            threads: file.threads,
            grids,
        };
        for (g, grid) in study.grids.iter().enumerate() {
            for point in grid.points() {
                let (cfg, _) = study.point_config(&point);
                cfg.validate().map_err(|e| {
                    err(
                        &format!("grid[{g}] ({}) at {}", grid.name, describe(&point)),
                        format!("the session it makes is invalid: {e}"),
                    )
                })?;
            }
        }
        Ok(study)
    }

    /// Runs `controllers` instead of the file's (`rehab sweep --controllers`).
    pub fn with_controllers(mut self, controllers: Vec<ControllerKind>) -> Result<Study, String> {
        ControllerKind::check_list(&controllers)?;
        self.controllers = controllers;
        Ok(self)
    }

    /// Every point of every grid, in order: (grid index, point).
    pub fn points(&self) -> Vec<(usize, Vec<(Axis, Value)>)> {
        self.grids
            .iter()
            .enumerate()
            .flat_map(|(g, grid)| grid.points().into_iter().map(move |p| (g, p)))
            .collect()
    }

    /// The session of a point, and its perturbation (noise seeded later, per point).
    pub fn point_config(&self, point: &[(Axis, Value)]) -> (SessionConfig, Perturbation) {
        let mut cfg = self.session.clone();
        let mut p = Perturbation::default();
        for (axis, value) in point {
            apply(&mut cfg, &mut p, *axis, value);
        }
        (cfg, p)
    }
}

/// The checked axes of one grid.
fn grid(spec: &GridSpec, err: &dyn Fn(&str, String) -> ConfigError) -> Result<Grid, ConfigError> {
    if spec.axes.is_empty() {
        return Err(err("axes", "a grid needs at least one axis".into()));
    }
    let mut axes: Vec<(Axis, Vec<Value>)> = Vec::new();
    for (i, a) in spec.axes.iter().enumerate() {
        let field = |f: &str| format!("axes[{i}].{f}");
        let axis = Axis::from_name(&a.axis).ok_or_else(|| {
            let known: Vec<&str> = Axis::ALL.iter().map(|a| a.name()).collect();
            err(
                &field("axis"),
                format!(
                    "unknown axis `{}`; the axes are: {}",
                    a.axis,
                    known.join(", ")
                ),
            )
        })?;
        if axes.iter().any(|(x, _)| *x == axis) {
            return Err(err(
                &field("axis"),
                format!("`{}` appears twice in this grid", a.axis),
            ));
        }
        let values = axis_values(a).map_err(|(f, rule)| err(&field(f), rule))?;
        check_domain(axis, &values).map_err(|rule| err(&field("values"), rule))?;
        axes.push((axis, values));
    }
    Ok(Grid {
        name: spec.name.clone(),
        axes,
    })
}

/// The values an axis spec lists or spans; an error names the spec's field.
fn axis_values(a: &AxisSpec) -> Result<Vec<Value>, (&'static str, String)> {
    match (&a.values, a.from, a.to, a.steps) {
        (Some(v), None, None, None) if v.is_empty() => Err(("values", "is empty".into())),
        (Some(v), None, None, None) => Ok(v.clone()),
        (None, Some(from), Some(to), Some(steps)) => {
            if steps == 0 || steps > 10_000 {
                return Err(("steps", format!("must be 1 to 10,000, got {steps}")));
            }
            if !(from.is_finite() && to.is_finite()) {
                return Err(("from", "from and to must be finite".into()));
            }
            let log = a.scale == Some(Scale::Log);
            if log && !(from > 0.0 && to > 0.0) {
                return Err(("from", "a log range needs from > 0 and to > 0".into()));
            }
            Ok((0..steps)
                .map(|i| {
                    let u = if steps == 1 {
                        0.0
                    } else {
                        i as f64 / (steps - 1) as f64
                    };
                    let x = if log {
                        from * (to / from).powf(u)
                    } else {
                        from + u * (to - from)
                    };
                    // Ten significant digits: 10, not 10.000000000000002.
                    Value::Number(format!("{x:.9e}").parse().unwrap_or(x))
                })
                .collect())
        }
        _ => Err((
            "values",
            "give either `values = [...]` or `from`, `to` and `steps` (with `scale`)".into(),
        )),
    }
}

fn check_domain(axis: Axis, values: &[Value]) -> Result<(), String> {
    for v in values {
        match (axis.domain(), v) {
            (Domain::Number(lo, hi, rule), Value::Number(x)) => {
                if !(x.is_finite() && *x >= lo && *x <= hi) {
                    return Err(format!(
                        "{} = {x} is out of range: must be {rule}",
                        axis.name()
                    ));
                }
            }
            (Domain::Names(names), Value::Name(s)) => {
                if !names.contains(&s.as_str()) {
                    return Err(format!(
                        "{} = `{s}` is not one of: {}",
                        axis.name(),
                        names.join(", ")
                    ));
                }
            }
            (Domain::Number(..), Value::Name(s)) => {
                return Err(format!("{} takes numbers, got `{s}`", axis.name()))
            }
            (Domain::Names(names), Value::Number(x)) => {
                return Err(format!(
                    "{} takes one of {}, got {x}",
                    axis.name(),
                    names.join(", ")
                ))
            }
        }
    }
    Ok(())
}

/// Sets one axis's value in the session (or the perturbation). The values were checked at
/// load; a value of the wrong kind leaves the session as it is.
fn apply(cfg: &mut SessionConfig, p: &mut Perturbation, axis: Axis, value: &Value) {
    let x = match value {
        Value::Number(x) => *x,
        Value::Name(_) => f64::NAN,
    };
    let name = match value {
        Value::Name(s) => s.as_str(),
        Value::Number(_) => "",
    };
    let patient = &mut cfg.patient;
    match axis {
        Axis::ContactStiffnessNmPerRad => patient.contact_stiffness_nm_per_rad = x,
        Axis::ContactDampingNmsPerRad => patient.contact_damping_nms_per_rad = x,
        Axis::PatientAmplitudeNm => {
            let amp = patient
                .window
                .iter()
                .flat_map(|w| w.amplitude_nm)
                .fold(0.0, |m: f64, a| m.max(a.abs()));
            if amp > 0.0 {
                for w in patient.window.iter_mut() {
                    w.amplitude_nm = w.amplitude_nm.map(|a| a * x / amp);
                }
            }
        }
        Axis::WindowLengthS => {
            for w in patient.window.iter_mut() {
                w.end_s = w.start_s + x;
            }
        }
        Axis::WindowEdge => match name {
            "rectangular" => patient.edge = EdgeShape::Rectangular,
            "raised_cosine" => patient.edge = EdgeShape::RaisedCosine,
            _ => {}
        },
        Axis::PatientModel => match name {
            "stiff_contact" => patient.model = PatientModelKind::StiffContact,
            "torque_source" => patient.model = PatientModelKind::TorqueSource,
            _ => {}
        },
        Axis::EsoBandwidthFactor => cfg.controllers.eso.bandwidth_multiplier = x,
        Axis::RlsForgettingFactor => cfg.controllers.rls.forgetting_factor = x,
        Axis::RlsProjection => match name {
            "none" => cfg.controllers.rls.projection = RlsProjection::None,
            "non_negative" => cfg.controllers.rls.projection = RlsProjection::NonNegative,
            _ => {}
        },
        Axis::AngleNoiseRad => p.angle_noise_rad = x,
        Axis::ModelError => p.model_error = x,
    }
}

/// `axis=value, …` of a point.
pub fn describe(point: &[(Axis, Value)]) -> String {
    point
        .iter()
        .map(|(a, v)| format!("{}={v}", a.name()))
        .collect::<Vec<_>>()
        .join(", ")
}

/// What one controller did at one point.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ControllerResult {
    /// The control torque's SAE, N·m·s.
    pub control_tau_sae: f64,
    /// The contact-torque error's SAE, N·m·s.
    pub contact_tau_error_sae: f64,
    /// The end-point error's SAE against p(θ_d), m·s.
    pub endpoint_error_desired_sae: f64,
    /// The end-point error's SAE against p(θ_r), m·s.
    pub endpoint_error_reference_sae: f64,
    /// The largest |τ| of either joint, N·m.
    pub peak_tau_nm: f64,
    /// Whether any limit shaped a command, or the plant stopped.
    pub limits_reached: bool,
    /// The first protective stop in words, if any.
    pub protective_stop: Option<String>,
    /// Ticks with a non-finite value.
    pub non_finite_ticks: u64,
}

impl ControllerResult {
    fn of(m: &SessionMetrics) -> ControllerResult {
        ControllerResult {
            control_tau_sae: m.control_torque.sae,
            contact_tau_error_sae: m.contact_torque_error.sae,
            endpoint_error_desired_sae: m.endpoint_error_desired.sae,
            endpoint_error_reference_sae: m.endpoint_error_reference.sae,
            peak_tau_nm: m.peak_torque_nm[0].max(m.peak_torque_nm[1]),
            limits_reached: m.any_limit_reached(),
            protective_stop: m
                .protective_stop
                .map(|(tick, reason)| format!("tick {tick}: {reason}")),
            non_finite_ticks: m.non_finite_ticks,
        }
    }

    /// Whether the run went wrong: a protective stop or non-finite ticks.
    pub fn unstable(&self) -> bool {
        self.protective_stop.is_some() || self.non_finite_ticks > 0
    }
}

/// One point of the study: where it is, what each controller did, and HAIPC's gains.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Row {
    /// The grid's name.
    pub grid: String,
    /// The point's index within the grid.
    pub index: usize,
    /// The grid's axes at this point.
    pub point: Vec<(Axis, Value)>,
    /// Every axis's value at this point (varied or the session's own).
    pub values: Vec<(Axis, Value)>,
    /// Each controller's result, in the study's order.
    pub results: Vec<(ControllerKind, ControllerResult)>,
    /// (HIPC − HAIPC) / HIPC of the control-torque SAE, % (when the study runs both).
    pub control_tau_reduction_pct: Option<f64>,
    /// HAIPC's D̂ over the session, per joint: [min, max] (when the study runs HAIPC).
    pub d_hat_range: Option<[[f64; 2]; 2]>,
    /// HAIPC's K̂ over the session, per joint: [min, max] (when the study runs HAIPC).
    pub k_hat_range: Option<[[f64; 2]; 2]>,
    /// A note on what the point changed beyond its axes (a raised torque limit).
    pub note: String,
}

impl Row {
    /// A controller's result at this point, if the study ran it.
    pub fn result(&self, kind: ControllerKind) -> Option<&ControllerResult> {
        self.results
            .iter()
            .find(|(k, _)| *k == kind)
            .map(|(_, r)| r)
    }

    /// Whether any controller went wrong here.
    pub fn unstable(&self) -> bool {
        self.results.iter().any(|(_, r)| r.unstable())
    }
}

/// The session's own value of every axis (the defaults of a row).
pub fn session_values(cfg: &SessionConfig) -> Vec<(Axis, Value)> {
    let p = &cfg.patient;
    let amp = p
        .window
        .iter()
        .flat_map(|w| w.amplitude_nm)
        .fold(0.0, |m: f64, a| m.max(a.abs()));
    let len = p.window.first().map_or(0.0, |w| w.end_s - w.start_s);
    let name = |s: &str| Value::Name(s.into());
    Axis::ALL
        .into_iter()
        .map(|a| {
            let v = match a {
                Axis::ContactStiffnessNmPerRad => Value::Number(p.contact_stiffness_nm_per_rad),
                Axis::ContactDampingNmsPerRad => Value::Number(p.contact_damping_nms_per_rad),
                Axis::PatientAmplitudeNm => Value::Number(amp),
                Axis::WindowLengthS => Value::Number(len),
                Axis::WindowEdge => name(match p.edge {
                    EdgeShape::Rectangular => "rectangular",
                    EdgeShape::RaisedCosine => "raised_cosine",
                }),
                Axis::PatientModel => name(match p.model {
                    PatientModelKind::StiffContact => "stiff_contact",
                    PatientModelKind::TorqueSource => "torque_source",
                    PatientModelKind::Learning => "learning",
                }),
                Axis::EsoBandwidthFactor => Value::Number(cfg.controllers.eso.bandwidth_multiplier),
                Axis::RlsForgettingFactor => Value::Number(cfg.controllers.rls.forgetting_factor),
                Axis::RlsProjection => name(match cfg.controllers.rls.projection {
                    RlsProjection::None => "none",
                    RlsProjection::NonNegative => "non_negative",
                }),
                Axis::AngleNoiseRad | Axis::ModelError => Value::Number(0.0),
            };
            (a, v)
        })
        .collect()
}

/// The exercise plan a point can share with the study's session: built once per study, used by
/// every point whose exercise, link lengths and period are the session's (what the references
/// depend on; most axes change the patient or the controllers).
pub struct SharedPlan {
    key: PlanKey,
    plan: ExercisePlan,
}

type PlanKey = (ExerciseConfig, [f64; 2], f64);

fn plan_key(cfg: &SessionConfig) -> PlanKey {
    (
        cfg.exercise.clone(),
        [cfg.robot.link1_length_m, cfg.robot.link2_length_m],
        cfg.control_period_s,
    )
}

impl SharedPlan {
    /// The plan of the study's own session.
    pub fn of(study: &Study) -> SharedPlan {
        SharedPlan {
            key: plan_key(&study.session),
            plan: rehab_common::assembly::exercise_plan(&study.session),
        }
    }

    /// The plan for a point's session: the shared one if it fits, else its own.
    pub fn for_session(&self, cfg: &SessionConfig) -> ExercisePlan {
        if plan_key(cfg) == self.key {
            self.plan.clone()
        } else {
            rehab_common::assembly::exercise_plan(cfg)
        }
    }
}

/// Runs one point: each of the study's controllers on the same session (and the same noise).
pub fn run_point(study: &Study, index: usize, grid: usize, point: &[(Axis, Value)]) -> Row {
    run_point_with(study, &SharedPlan::of(study), index, grid, point)
}

/// As [`run_point`], with the study's shared plan.
pub fn run_point_with(
    study: &Study,
    shared: &SharedPlan,
    index: usize,
    grid: usize,
    point: &[(Axis, Value)],
) -> Row {
    run_points(study, shared, &[(index, grid, point)]).remove(0)
}

/// As [`run_point_with`], every session run alone by the scalar loop: the reference the
/// batch's rows equal (the tests compare the two).
pub fn run_point_alone(
    study: &Study,
    shared: &SharedPlan,
    index: usize,
    grid: usize,
    point: &[(Axis, Value)],
) -> Row {
    let mut s = point_sessions(study, shared, index, point);
    let metrics = study
        .controllers
        .iter()
        .zip(s.sims.iter_mut())
        .map(|(&k, sim)| {
            let m = sim.take().map(|sim| batch::run_scalar(sim).metrics);
            (k, m.unwrap_or_else(|| empty(&s.cfg)))
        })
        .collect();
    row(study, index, grid, point, &s, metrics)
}

/// A point with its index in the study and its grid's: `(index, grid, point)`.
pub type IndexedPoint<'a> = (usize, usize, &'a [(Axis, Value)]);

/// A point's sessions, one per controller of the study, before they run.
struct PointSessions {
    cfg: SessionConfig,
    note: String,
    /// One per controller, in the study's order (`None`: it did not build).
    sims: Vec<Option<Simulation>>,
}

fn point_sessions(
    study: &Study,
    shared: &SharedPlan,
    index: usize,
    point: &[(Axis, Value)],
) -> PointSessions {
    let (mut cfg, mut p) = study.point_config(point);
    p.seed = study
        .seed
        .wrapping_mul(1_000_003)
        .wrapping_add(index as u64);
    let note = raise_limits_for_torque_source(&mut cfg).join("; ");
    let plan = shared.for_session(&cfg);
    let sims = study
        .controllers
        .iter()
        .map(|&k| Simulation::perturbed_with_plan(&cfg, k, &p, plan.clone()).ok())
        .collect();
    PointSessions { cfg, note, sims }
}

/// Runs several points: their sessions together through the batch (four at a time in SIMD
/// lanes where it covers them; each result is the session's run alone), then a row each, in
/// the points' order.
pub fn run_points(study: &Study, shared: &SharedPlan, points: &[IndexedPoint<'_>]) -> Vec<Row> {
    let mut sessions: Vec<PointSessions> = points
        .iter()
        .map(|&(index, _, point)| point_sessions(study, shared, index, point))
        .collect();
    let built: Vec<Vec<bool>> = sessions
        .iter()
        .map(|s| s.sims.iter().map(Option::is_some).collect())
        .collect();
    let all: Vec<Simulation> = sessions
        .iter_mut()
        .flat_map(|s| s.sims.iter_mut().filter_map(Option::take))
        .collect();
    let mut outcomes = batch::run(all).into_iter();
    points
        .iter()
        .zip(sessions)
        .zip(built)
        .map(|((&(index, grid, point), s), built)| {
            // The windows were checked at load: a session always builds.
            let metrics: Vec<(ControllerKind, SessionMetrics)> = study
                .controllers
                .iter()
                .zip(built)
                .map(|(&k, built)| {
                    let m = if built {
                        outcomes.next().map(|o| o.metrics)
                    } else {
                        None
                    };
                    (k, m.unwrap_or_else(|| empty(&s.cfg)))
                })
                .collect();
            row(study, index, grid, point, &s, metrics)
        })
        .collect()
}

fn row(
    study: &Study,
    index: usize,
    grid: usize,
    point: &[(Axis, Value)],
    s: &PointSessions,
    metrics: Vec<(ControllerKind, SessionMetrics)>,
) -> Row {
    let of = |kind| metrics.iter().find(|(k, _)| *k == kind).map(|(_, m)| m);
    let mut values = session_values(&s.cfg);
    for (axis, v) in point {
        if let Some(slot) = values.iter_mut().find(|(a, _)| a == axis) {
            slot.1 = v.clone();
        }
    }
    let haipc = of(ControllerKind::HAIPC);
    Row {
        grid: study.grids[grid].name.clone(),
        index,
        point: point.to_vec(),
        values,
        control_tau_reduction_pct: of(ControllerKind::HIPC)
            .zip(haipc)
            .map(|(h, a)| 100.0 * reduction(h.control_torque.sae, a.control_torque.sae)),
        d_hat_range: haipc.map(|m| m.d_hat_range),
        k_hat_range: haipc.map(|m| m.k_hat_range),
        results: metrics
            .iter()
            .map(|(k, m)| (*k, ControllerResult::of(m)))
            .collect(),
        note: s.note.clone(),
    }
}

fn empty(cfg: &SessionConfig) -> SessionMetrics {
    rehab_common::metrics::MetricsAccumulator::new(
        rehab_common::robot::RobotModel::new(&cfg.robot),
        cfg.control_period_s,
    )
    .summary()
}

/// Points run together by one task of [`run`]: four points give each controller four
/// sessions, one batch of lanes.
const POINTS_PER_TASK: usize = 4;

/// Runs every point on the current rayon pool, calling `progress` with the number done.
pub fn run(study: &Study, progress: &(dyn Fn(usize) + Sync)) -> Vec<Row> {
    let points = study.points();
    let done = AtomicUsize::new(0);
    let shared = SharedPlan::of(study);
    let indexed: Vec<IndexedPoint<'_>> = points
        .iter()
        .enumerate()
        .map(|(i, (g, point))| (i, *g, point.as_slice()))
        .collect();
    indexed
        .par_chunks(POINTS_PER_TASK)
        .flat_map_iter(|chunk| {
            let rows = run_points(study, &shared, chunk);
            progress(done.fetch_add(chunk.len(), Ordering::Relaxed) + chunk.len());
            rows
        })
        .collect()
}

/// A row as a flat CSV record: every axis, then both controllers' figures.
pub fn csv_record(row: &Row) -> Vec<(String, String)> {
    let mut f: Vec<(String, String)> = vec![
        ("grid".into(), row.grid.clone()),
        ("index".into(), row.index.to_string()),
    ];
    for (a, v) in &row.values {
        f.push((a.name().into(), v.to_string()));
    }
    for (kind, r) in &row.results {
        let name = kind.id().replace('-', "_");
        let mut put = |k: &str, v: String| f.push((format!("{name}_{k}"), v));
        put("control_tau_sae", r.control_tau_sae.to_string());
        put("contact_tau_error_sae", r.contact_tau_error_sae.to_string());
        put(
            "endpoint_error_desired_sae",
            r.endpoint_error_desired_sae.to_string(),
        );
        put(
            "endpoint_error_reference_sae",
            r.endpoint_error_reference_sae.to_string(),
        );
        put("peak_tau_nm", r.peak_tau_nm.to_string());
        put("limits_reached", r.limits_reached.to_string());
        put(
            "protective_stop",
            r.protective_stop.clone().unwrap_or_default(),
        );
        put("non_finite_ticks", r.non_finite_ticks.to_string());
    }
    if let Some(pct) = row.control_tau_reduction_pct {
        f.push(("control_tau_reduction_pct".into(), pct.to_string()));
    }
    for (name, range) in [("d_hat", &row.d_hat_range), ("k_hat", &row.k_hat_range)] {
        for (j, [lo, hi]) in range.iter().flatten().enumerate() {
            f.push((format!("{name}{}_min", j + 1), lo.to_string()));
            f.push((format!("{name}{}_max", j + 1), hi.to_string()));
        }
    }
    f.push(("note".into(), row.note.clone()));
    f
}

/// Writes `sweep.csv` (one record per row, through the `csv` crate) and `sweep.json`.
pub fn write(rows: &[Row], study: &Study, dir: &Path) -> anyhow::Result<()> {
    let mut w = csv::Writer::from_path(dir.join("sweep.csv"))?;
    if let Some(first) = rows.first() {
        w.write_record(csv_record(first).iter().map(|(k, _)| k))?;
    }
    for r in rows {
        w.write_record(csv_record(r).iter().map(|(_, v)| v))?;
    }
    w.flush()?;
    let json = serde_json::json!({
        "study": study.file,
        "session": study.session.name,
        "seed": study.seed,
        "rows": rows,
    });
    std::fs::write(dir.join("sweep.json"), serde_json::to_string_pretty(&json)?)?;
    Ok(())
}

/// The cell of `value` on an axis's values: exact, or the nearest number in range.
fn cell_of(values: &[Value], value: &Value) -> Option<usize> {
    if let Some(i) = values.iter().position(|v| v == value) {
        return Some(i);
    }
    let Value::Number(x) = value else { return None };
    let nums: Vec<f64> = values
        .iter()
        .filter_map(|v| match v {
            Value::Number(n) => Some(*n),
            Value::Name(_) => None,
        })
        .collect();
    let (lo, hi) = nums
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &n| {
            (a.min(n), b.max(n))
        });
    if nums.len() != values.len() || *x < lo || *x > hi {
        return None;
    }
    (0..nums.len()).min_by(|&a, &b| (nums[a] - x).abs().total_cmp(&(nums[b] - x).abs()))
}

/// A heat map of the control-torque reduction for every grid of two axes, with the paper's
/// cases I (the session) and II (the same at 3 N·m) marked where they fall on the grid.
/// Unstable points (a protective stop or non-finite ticks in either run) are crossed. None
/// unless the study runs both HIPC and HAIPC.
pub fn heat_maps(study: &Study, rows: &[Row], dir: &Path) -> anyhow::Result<Vec<PathBuf>> {
    let runs = |k| study.controllers.contains(&k);
    if !(runs(ControllerKind::HIPC) && runs(ControllerKind::HAIPC)) {
        return Ok(Vec::new());
    }
    let case1 = session_values(&study.session);
    let mut case2 = case1.clone();
    for (a, v) in case2.iter_mut() {
        if *a == Axis::PatientAmplitudeNm {
            *v = Value::Number(3.0);
        }
    }
    let mut written = Vec::new();
    for (g, grid) in study.grids.iter().enumerate() {
        // The two axes that vary (the others hold one value each).
        let varying: Vec<&(Axis, Vec<Value>)> =
            grid.axes.iter().filter(|(_, v)| v.len() > 1).collect();
        let [(xa, xs), (ya, ys)] = varying[..] else {
            continue;
        };
        let rows: Vec<&Row> = rows.iter().filter(|r| r.grid == grid.name).collect();
        let mut z = vec![vec![None; xs.len()]; ys.len()];
        for r in rows {
            let at = |a: Axis, vs: &[Value]| {
                r.point
                    .iter()
                    .find(|(x, _)| *x == a)
                    .and_then(|(_, v)| vs.iter().position(|w| w == v))
            };
            if let (Some(ix), Some(iy)) = (at(*xa, xs), at(*ya, ys)) {
                if !r.unstable() {
                    z[iy][ix] = r.control_tau_reduction_pct;
                }
            }
        }
        let value = |case: &[(Axis, Value)], a: Axis| {
            case.iter().find(|(x, _)| *x == a).map(|(_, v)| v.clone())
        };
        let mut marks: Vec<(usize, usize, String)> = Vec::new();
        for (case, label) in [(&case1, "case I"), (&case2, "case II")] {
            let (Some(vx), Some(vy)) = (value(case, *xa), value(case, *ya)) else {
                continue;
            };
            if let (Some(i), Some(j)) = (cell_of(xs, &vx), cell_of(ys, &vy)) {
                match marks.iter_mut().find(|(a, b, _)| (*a, *b) == (i, j)) {
                    Some(m) => m.2 = "cases I, II".into(),
                    None => marks.push((i, j, label.into())),
                }
            }
        }
        let path = dir.join(format!(
            "heatmap_{g}_{}.png",
            grid.name.replace(['/', ' '], "_")
        ));
        crate::plots::draw_heat_map(
            &path,
            &crate::plots::HeatMap {
                title: format!(
                    "{}: control-torque reduction (HIPC − HAIPC)/HIPC, % (× unstable)",
                    grid.name
                ),
                x_label: xa.name().into(),
                y_label: ya.name().into(),
                x_ticks: xs.iter().map(short).collect(),
                y_ticks: ys.iter().map(short).collect(),
                z,
                marks,
            },
        )?;
        written.push(path);
    }
    Ok(written)
}

fn short(v: &Value) -> String {
    match v {
        Value::Number(x) if x.abs() >= 100.0 || *x == x.round() => format!("{x:.0}"),
        Value::Number(x) if x.abs() >= 0.01 => format!("{x:.3}").trim_end_matches('0').into(),
        Value::Number(x) => format!("{x:.1e}"),
        Value::Name(s) => s.clone(),
    }
}
