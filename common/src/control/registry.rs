//! The controllers' registry: the one list that the config, the CLI, the studies, the robot's
//! offer, the dashboard and the reports read. A controller is a module with a [`ControlLaw`]
//! and an [`Entry`], and one line in [`BUILT_IN`] (README, "Adding a controller").
//!
//! A law sits in the impedance's place of the block diagram: it reads the tick's errors (θ_d
//! from the admittance, or θ_r itself: [`DesiredMotionSource`]) and the PD's term, and returns
//! τ before the safety shaping. The controller around it ([`super::Controller`]) owns the
//! exercise, the admittance, the PD and the limits.

use std::fmt;

use crate::config::SessionConfig;
use crate::exercise::ExercisePlan;

use super::impedance::{AccelerationFeedback, ImpedanceInput, ImpedanceOutput};
use super::pd::Pd;

/// A control law: a pure stage, `step` once per tick (no clock, no allocation, no I/O).
pub trait ControlLaw: fmt::Debug + Send {
    /// τ (before the safety shaping) for tick k, its own term and its two named states.
    fn step(&mut self, x: &ImpedanceInput, pd: &Pd, dt: f64) -> ImpedanceOutput;

    /// A copy, with its state (a study clones a session's controller).
    fn clone_box(&self) -> Box<dyn ControlLaw>;

    /// The law's parameters and state for the batched simulation, if it has a lane-wise
    /// form there ([`crate::batch`]); `None` (the default) runs its sessions one by one.
    fn lane_form(&self) -> Option<crate::batch::LaneLaw> {
        None
    }
}

impl Clone for Box<dyn ControlLaw> {
    fn clone(&self) -> Self {
        self.clone_box()
    }
}

/// Where a controller's desired motion θ_d comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DesiredMotionSource {
    /// The admittance (eq. 19), driven by the ESO's τ̂_h: the paper's controllers.
    Admittance,
    /// The exercise's θ_r itself: the assist-as-needed controllers.
    Reference,
}

/// Which PD section of the controllers file a controller runs (and `rehab tune` tunes).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PdSection {
    /// `[pd]`: the paper's GA gains.
    Paper,
    /// `[assist_pd]`: the compliant PD of the assist-as-needed controllers.
    Assist,
}

/// What builds a law: the session, its exercise plan, HIPC's acceleration feedback.
pub struct LawContext<'a> {
    /// The session (its controllers file holds the law's section).
    pub cfg: &'a SessionConfig,
    /// The session's exercise, planned.
    pub plan: &'a ExercisePlan,
    /// Where HIPC takes θ̈ from (tests only change it).
    pub feedback: AccelerationFeedback,
}

impl LawContext<'_> {
    /// A build's own controller's section, `[plugins.<id>]`, checked at load by its entry's
    /// `check_section` (so a controller with one finds it).
    pub fn section(&self, id: &str) -> Option<&toml::Table> {
        self.cfg.controllers.plugins.get(id)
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

/// The shipped controllers, in the order tables and figures list them.
/// [`crate::config::ControllerKind`]'s constants find theirs by id at compile time
/// (`index_of`), so the order is free.
pub const BUILT_IN: [Entry; 5] = [
    super::impedance::HAIPC,
    super::impedance::HIPC,
    super::compliant_pd::ENTRY,
    super::error_based_assist::ENTRY,
    super::model_based_assist::ENTRY,
];

/// Controllers registered by a build of the product beyond [`BUILT_IN`] (a lab's own crate,
/// or the test build `rehab-plugged`): set once, at the start of `main`, by
/// [`register_plugins`].
static PLUGINS: std::sync::OnceLock<&'static [Entry]> = std::sync::OnceLock::new();

/// The most controllers one build can hold (an index is a `u8`).
pub const MAX_CONTROLLERS: usize = u8::MAX as usize;

/// Registers a build's own controllers after the shipped ones: once, before anything reads the
/// registry (at the start of `main`, in every binary of that build, the stages included). The
/// first read seals it, so no part of a process can have seen a shorter list. The error names
/// the rule broken: an id taken, twice in the list or malformed, a second call or one after a
/// read, too many controllers.
pub fn register_plugins(entries: &'static [Entry]) -> Result<(), String> {
    if BUILT_IN.len() + entries.len() > MAX_CONTROLLERS {
        return Err(format!(
            "at most {MAX_CONTROLLERS} controllers in one build"
        ));
    }
    for (i, e) in entries.iter().enumerate() {
        crate::config::validate_identifier_str(e.id)
            .map_err(|why| format!("controller id `{}` {why}", e.id))?;
        let taken = BUILT_IN.iter().chain(&entries[..i]).any(|b| b.id == e.id);
        if taken {
            return Err(format!("controller id `{}` is registered twice", e.id));
        }
    }
    PLUGINS.set(entries).map_err(|_| {
        "the build's controllers are registered once, before the registry is read \
             (first thing in main)"
            .to_string()
    })
}

/// Every registered controller: the shipped ones, then the build's own.
pub fn entries() -> impl Iterator<Item = &'static Entry> + Clone {
    BUILT_IN.iter().chain(plugins().iter())
}

/// The entry at an index of [`entries`] (the registry's order).
pub(crate) fn entry_at(index: usize) -> Option<&'static Entry> {
    BUILT_IN
        .get(index)
        .or_else(|| plugins().get(index.checked_sub(BUILT_IN.len())?))
}

/// The build's own controllers; the first read seals the registry (none, if none came first).
fn plugins() -> &'static [Entry] {
    PLUGINS.get_or_init(|| &[])
}

/// Whether two ids are the same (a `const fn`, for the checks below).
const fn same(a: &str, b: &str) -> bool {
    let (a, b) = (a.as_bytes(), b.as_bytes());
    if a.len() != b.len() {
        return false;
    }
    let mut i = 0;
    while i < a.len() {
        if a[i] != b[i] {
            return false;
        }
        i += 1;
    }
    true
}

/// The index of a shipped controller's id (at compile time; a missing id does not compile).
pub(crate) const fn index_of(id: &str) -> u8 {
    let mut i = 0;
    while i < BUILT_IN.len() {
        if same(BUILT_IN[i].id, id) {
            return i as u8;
        }
        i += 1;
    }
    panic!("no such controller in the registry")
}

// No id twice: a second entry under an id would never be found.
const _: () = {
    let mut i = 0;
    while i < BUILT_IN.len() {
        let mut j = i + 1;
        while j < BUILT_IN.len() {
            assert!(
                !same(BUILT_IN[i].id, BUILT_IN[j].id),
                "an id is registered twice"
            );
            j += 1;
        }
        i += 1;
    }
};

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::ControllerKind;

    const fn like(id: &'static str) -> Entry {
        Entry {
            id,
            ..super::super::compliant_pd::ENTRY
        }
    }

    /// A build's controllers are refused, naming the rule, before any is registered: an id
    /// the shipped ones have, one twice, a malformed one. (The test build `rehab-plugged`
    /// registers one and runs it: `tests/plugged`.)
    #[test]
    fn plugins_that_would_shadow_or_repeat_an_id_are_refused() {
        static TAKEN: [Entry; 1] = [like("hipc")];
        static TWICE: [Entry; 2] = [like("mine"), like("mine")];
        static MALFORMED: [Entry; 1] = [like("no spaces")];
        for (entries, why) in [
            (&TAKEN[..], "controller id `hipc` is registered twice"),
            (&TWICE[..], "controller id `mine` is registered twice"),
            (&MALFORMED[..], "controller id `no spaces`"),
        ] {
            let err = register_plugins(entries).unwrap_err();
            assert!(err.starts_with(why), "{err}");
        }
        // Nothing was registered by the refusals; the first read sealed the registry.
        assert_eq!(entries().count(), BUILT_IN.len());
        assert!(ControllerKind::from_id("mine").is_none());
        assert!(entry_at(BUILT_IN.len()).is_none());
        static LATE: [Entry; 1] = [like("late")];
        let err = register_plugins(&LATE).unwrap_err();
        assert!(err.contains("before the registry is read"), "{err}");
        assert_eq!(entries().count(), BUILT_IN.len());
    }

    #[test]
    fn the_constants_name_their_entries() {
        for (kind, id) in [
            (ControllerKind::HAIPC, "haipc"),
            (ControllerKind::HIPC, "hipc"),
            (ControllerKind::COMPLIANT_PD, "compliant-pd"),
            (ControllerKind::AAN_EMKEN, "aan-emken"),
            (ControllerKind::AAN_WOLBRECHT, "aan-wolbrecht"),
        ] {
            assert_eq!(kind.id(), id);
        }
    }
}
