//! The controllers' registry: the one list that the config, the CLI, the studies, the robot's
//! offer, the dashboard and the reports read. A controller is a module with a [`ControlLaw`]
//! and an [`Entry`], and one line in [`BUILT_IN`] (README, "Adding a controller").
//!
//! A law sits in the impedance's place of the block diagram: it reads the tick's errors (θ_d
//! from the admittance, or θ_r itself: [`DesiredMotionSource`]) and the PD's term, and returns
//! τ before the safety shaping. The controller around it ([`super::Controller`]) owns the
//! exercise, the admittance, the PD and the limits.

use std::fmt;

use serde::{Deserialize, Serialize};

use super::controllers_file::ControllersConfig;
use super::pd::PdConfig;
use rehab_wire::commands::ControllerId;
// The law interface, re-exported where a law's author looks first.
pub use super::entry::{Entry, LawContext, PdSection, SectionCheck, SectionError};
pub use super::law::{
    AccelerationFeedback, ControlLaw, DesiredMotionSource, ImpedanceInput, ImpedanceOutput,
};
use super::{compliant_pd, error_based_assist, impedance, model_based_assist};
use crate::robot::RobotModel;

/// The registry's entry of HIPC ([`super::impedance::FixedImpedance`]).
pub const HIPC: Entry = Entry {
    id: "hipc",
    name: "HIPC",
    summary: "fixed impedance and admittance in series (the paper's baseline)",
    color_rgb: [214, 39, 40],
    desired: DesiredMotionSource::Admittance,
    pd: PdSection::Paper,
    state_names: ["D_i", "K_i"],
    build: |c| {
        Box::new(impedance::FixedImpedance::new(
            &c.controllers.hipc_impedance,
            RobotModel::new(c.robot),
            c.feedback,
        ))
    },
    check_section: None,
};

/// The registry's entry of HAIPC ([`super::impedance::AdaptiveImpedance`]).
pub const HAIPC: Entry = Entry {
    id: "haipc",
    name: "HAIPC",
    summary: "RLS-adaptive impedance and admittance in series (the paper's method)",
    color_rgb: [31, 119, 180],
    desired: DesiredMotionSource::Admittance,
    pd: PdSection::Paper,
    state_names: ["D̂", "K̂"],
    build: |c| Box::new(impedance::AdaptiveImpedance::new(&c.controllers.rls)),
    check_section: None,
};

/// The registry's entry of the compliant PD ([`super::compliant_pd`]).
pub const COMPLIANT_PD: Entry = Entry {
    id: "compliant-pd",
    name: "PD",
    summary: "a compliant PD on the path (the AAN controllers' fixed counterpart)",
    color_rgb: [127, 127, 127],
    desired: DesiredMotionSource::Reference,
    pd: PdSection::Assist,
    state_names: ["K_d", "K_p"],
    build: |_| Box::new(compliant_pd::NoAssistance),
    check_section: None,
};

/// The registry's entry of AAN-E ([`super::error_based_assist`]).
pub const AAN_EMKEN: Entry = Entry {
    id: "aan-emken",
    name: "AAN-E",
    summary: "assist-as-needed learned per movement, with forgetting (Emken 2007)",
    color_rgb: [148, 103, 189],
    desired: DesiredMotionSource::Reference,
    pd: PdSection::Assist,
    state_names: ["K_d", "K_p"],
    build: |c| {
        Box::new(error_based_assist::ErrorBasedAssist::new(
            &c.controllers.error_based_assist,
            c.plan.exercise().lap_s(),
            c.control_period_s,
        ))
    },
    check_section: None,
};

/// The registry's entry of AAN-W ([`super::model_based_assist`]).
pub const AAN_WOLBRECHT: Entry = Entry {
    id: "aan-wolbrecht",
    name: "AAN-W",
    summary: "assist-as-needed by adaptive basis functions, with force decay (Wolbrecht 2008)",
    color_rgb: [140, 86, 75],
    desired: DesiredMotionSource::Reference,
    pd: PdSection::Assist,
    state_names: ["K_d", "K_p"],
    build: |c| {
        Box::new(model_based_assist::ModelBasedAssist::new(
            &c.controllers.model_based_assist,
            c.plan.exercise(),
        ))
    },
    check_section: None,
};

/// The shipped controllers, in the order tables and figures list them.
/// [`ControllerKind`]'s constants (below) find theirs by id at compile time
/// (`index_of`), so the order is free.
pub const BUILT_IN: [Entry; 5] = [HAIPC, HIPC, COMPLIANT_PD, AAN_EMKEN, AAN_WOLBRECHT];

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
        rehab_wire::check::validate_identifier_str(e.id)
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

/// The control law a session runs: an entry of the controllers' registry
/// (this module), the one list the config, the CLI, the daemon's offer and the
/// reports read ([`ControllerKind::all`]). Written and read as its id (`"haipc"`).
#[derive(Clone, Copy, PartialEq, Eq, Hash)]
pub struct ControllerKind(u8);

impl ControllerKind {
    /// The paper's method: RLS-adaptive impedance (eqs. 33–36).
    pub const HAIPC: ControllerKind = ControllerKind(index_of("haipc"));
    /// The paper's baseline: fixed impedance (eq. 30) with PD-based admittance.
    pub const HIPC: ControllerKind = ControllerKind(index_of("hipc"));
    /// The compliant PD on the path: the assist-as-needed controllers' fixed counterpart.
    pub const COMPLIANT_PD: ControllerKind = ControllerKind(index_of("compliant-pd"));
    /// Error-based assist-as-needed with forgetting (Emken et al. 2007).
    pub const AAN_EMKEN: ControllerKind = ControllerKind(index_of("aan-emken"));
    /// Model-based assist-as-needed with force decay (Wolbrecht et al. 2008).
    pub const AAN_WOLBRECHT: ControllerKind = ControllerKind(index_of("aan-wolbrecht"));

    /// Every registered controller, in the registry's order (tables and figures list them so):
    /// the shipped ones, then the build's own ([`register_plugins`]).
    pub fn all() -> impl Iterator<Item = ControllerKind> + Clone {
        (0..entries().count()).map(|i| ControllerKind(i as u8))
    }

    /// Its registry entry.
    pub fn entry(self) -> &'static Entry {
        // An index is made only from an entry's position (the constants, `all`, `from_id`),
        // and the registry only grows, once, before anything reads it.
        entry_at(self.0 as usize).expect("a ControllerKind is a registered position")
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

impl ControllersConfig {
    /// The PD a controller runs: the GA's `[pd]` under the paper's two, the compliant
    /// `[assist_pd]` under the assist-as-needed ones (what `rehab tune` tunes for each).
    pub fn pd_of(&self, kind: ControllerKind) -> &PdConfig {
        self.pd(kind.entry().pd)
    }

    /// As [`ControllersConfig::pd_of`], to change it.
    pub fn pd_of_mut(&mut self, kind: ControllerKind) -> &mut PdConfig {
        self.pd_mut(kind.entry().pd)
    }
}

/// A controller named on the wire by its id ([`ControllerId`]).
impl From<ControllerKind> for ControllerId {
    fn from(k: ControllerKind) -> ControllerId {
        ControllerId(k.id().to_string())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::ControllerKind;

    const fn like(id: &'static str) -> Entry {
        Entry { id, ..COMPLIANT_PD }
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
