//! The controllers file (`config/controllers.toml`): the parameters of the stages the
//! controllers share (PD, admittance, the ESO) and of each shipped law, and a build's own laws'
//! sections (`[plugins.<id>]`). Each stage declares and checks its own section beside itself;
//! the whole file is checked by the session's config.

use serde::{Deserialize, Serialize};

use super::admittance::AdmittanceConfig;
use super::error_based_assist::ErrorBasedAssistConfig;
use super::impedance::ImpedanceConfig;
use super::model_based_assist::ModelBasedAssistConfig;
use super::pd::PdConfig;
use super::plugin_sections::PluginSections;
use super::rls::RlsConfig;
use crate::estimator::EsoConfig;

/// Which PD section of the controllers file a controller runs (and `rehab tune` tunes).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PdSection {
    /// `[pd]`: the paper's GA gains.
    Paper,
    /// `[assist_pd]`: the compliant PD of the assist-as-needed controllers.
    Assist,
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
    pub error_based_assist: ErrorBasedAssistConfig,
    /// Wolbrecht et al.'s model-based assistance (`control::model_based_assist`).
    pub model_based_assist: ModelBasedAssistConfig,
    /// The ESO (the estimator process).
    pub eso: EsoConfig,
    /// A build's own controllers' sections, `[plugins.<id>]` (README, "Adding a controller").
    #[serde(default)]
    pub plugins: PluginSections,
}

impl ControllersConfig {
    /// The PD of a section: the GA's `[pd]` or the compliant `[assist_pd]`.
    pub fn pd(&self, section: PdSection) -> &PdConfig {
        match section {
            PdSection::Paper => &self.pd,
            PdSection::Assist => &self.assist_pd,
        }
    }

    /// As [`ControllersConfig::pd`], to change it.
    pub fn pd_mut(&mut self, section: PdSection) -> &mut PdConfig {
        match section {
            PdSection::Paper => &mut self.pd,
            PdSection::Assist => &mut self.assist_pd,
        }
    }
}
