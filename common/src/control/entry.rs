//! How a law is built and listed: its registry [`Entry`] (id, name, colour, where θ_d comes
//! from, which PD, how to build it, how to check its section) and the [`LawContext`] that builds
//! it (the controllers file, the robot, the period, the exercise plan). Above the laws and their
//! parameters; the registry ([`super::registry`]) lists the entries.

use std::fmt;

use super::controllers_file::ControllersConfig;
pub use super::controllers_file::PdSection;
use super::law::{AccelerationFeedback, ControlLaw, DesiredMotionSource};
use crate::exercise::ExercisePlan;
use crate::robot::RobotConfig;

/// What builds a law: the controllers file (each law's own section), the robot (a law's nominal
/// model), the control period, the session's exercise plan, HIPC's acceleration feedback.
pub struct LawContext<'a> {
    /// The controllers file: the shipped laws' sections and `[plugins.<id>]`.
    pub controllers: &'a ControllersConfig,
    /// The robot's parameters (a law's nominal model).
    pub robot: &'a RobotConfig,
    /// The control period Δt, s.
    pub control_period_s: f64,
    /// The session's exercise, planned.
    pub plan: &'a ExercisePlan,
    /// Where HIPC takes θ̈ from (tests only change it).
    pub feedback: AccelerationFeedback,
}

impl LawContext<'_> {
    /// A build's own controller's section, `[plugins.<id>]`, checked at load by its entry's
    /// `check_section` (so a controller with one finds it).
    pub fn section(&self, id: &str) -> Option<&toml::Table> {
        self.controllers.plugins.get(id)
    }
}

/// One controller of the registry.
#[derive(Clone, Copy)]
pub struct Entry {
    /// Its id in the config, the CLI and commands (`controller = "haipc"`).
    pub id: &'static str,
    /// Its name in tables, reports and figures.
    pub name: &'static str,
    /// What it is, in one line (the CLI's help, the dashboard's choices).
    pub summary: &'static str,
    /// Its colour in every figure.
    pub color_rgb: [u8; 3],
    /// Where its θ_d comes from.
    pub desired: DesiredMotionSource,
    /// The PD it runs.
    pub pd: PdSection,
    /// What the command's `d_hat` and `k_hat` carry for it (its named states; `tau_i` is its
    /// own torque term).
    pub state_names: [&'static str; 2],
    /// Builds its law for a session.
    pub build: fn(&LawContext) -> Box<dyn ControlLaw>,
    /// A build's own controller with parameters: checks its section `[plugins.<id>]` of the
    /// controllers file at load (units, ranges), which its `build` then reads
    /// ([`LawContext::section`]). `None`: no section (the shipped controllers' parameters are
    /// typed fields of the controllers file).
    pub check_section: Option<SectionCheck>,
}

/// Checks a controller's section at load: its fields parsed, its rules held.
pub type SectionCheck = fn(&toml::Table) -> Result<(), SectionError>;

/// What is wrong with a controller's section: the field (empty: the section itself) and the
/// rule, in words. The config's error adds the file and `plugins.<id>.`.
#[derive(Debug, Clone, PartialEq)]
pub struct SectionError {
    /// The field within the section, as written.
    pub field: String,
    /// The rule it breaks.
    pub rule: String,
}

impl SectionError {
    /// The section read as its typed parameters; the error is the parser's, which names the
    /// field (missing, unknown, of the wrong type).
    pub fn parse<T: serde::de::DeserializeOwned>(section: &toml::Table) -> Result<T, SectionError> {
        T::deserialize(toml::Value::Table(section.clone())).map_err(|e| SectionError {
            field: String::new(),
            rule: e.message().trim().to_string(),
        })
    }
}

impl fmt::Debug for Entry {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.id)
    }
}
