//! A build of the product with one controller of its own: the proof that adding a controller
//! is one module and one registry line, with no edit elsewhere (README, "Adding a controller").
//!
//! [`TEST_ONLY`] is registered here and nowhere else. The build's binaries are the shipped
//! ones' mains after [`register`]: `rehab-plugged` (the whole command line: `sim`, `compare`,
//! `launch`, `serve`, …) and the three stages it starts, `rehab-plugged-plant`,
//! `rehab-plugged-estimator` and `rehab-plugged-controller`. The shipped `rehab` does not know
//! the controller; a shipped clinic commands it by the id the robot offers.

// Others build on this crate: every public item says what it is.
#![deny(missing_docs)]

use rehab_common::control::impedance::{ImpedanceInput, ImpedanceOutput};
use rehab_common::control::pd::Pd;
use rehab_common::control::registry::{
    register_plugins, ControlLaw, DesiredMotionSource, Entry, PdSection, SectionError,
};

/// The controller's id.
pub const ID: &str = "test-only-pd";

/// The test-only controller: a share of the compliant PD on the path (τ_i = −(1 − s)·τ_PD),
/// whose two named states are the tick's errors, so a recording shows that this law ran.
/// Its one parameter is its section of the controllers file, `[plugins.test-only-pd]`.
pub const TEST_ONLY: Entry = Entry {
    id: ID,
    name: "TEST",
    summary: "a test-only controller: a share of the compliant PD, its errors as its states",
    color_rgb: [23, 190, 207],
    desired: DesiredMotionSource::Reference,
    pd: PdSection::Assist,
    state_names: ["e_rad", "e_dot_rad_per_s"],
    build: |c| {
        let section = c
            .section(ID)
            .expect("[plugins.test-only-pd] is checked at load");
        let p = SectionError::parse::<SharedPdConfig>(section).expect("checked at load");
        Box::new(SharedPd {
            share: p.torque_share,
        })
    },
    check_section: Some(|section| SectionError::parse::<SharedPdConfig>(section)?.check()),
};

/// `[plugins.test-only-pd]`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SharedPdConfig {
    /// The share s of the PD's torque the controller commands: 0 < s ≤ 1 (1: the compliant PD).
    pub torque_share: f64,
}

impl SharedPdConfig {
    fn check(&self) -> Result<(), SectionError> {
        let s = self.torque_share;
        if s.is_finite() && s > 0.0 && s <= 1.0 {
            return Ok(());
        }
        Err(SectionError {
            field: "torque_share".into(),
            rule: format!("must be above 0 and at most 1, got {s}"),
        })
    }
}

/// The law: a share of the PD's torque; the errors e and ė as its states.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SharedPd {
    /// s, checked at load.
    pub share: f64,
}

impl ControlLaw for SharedPd {
    fn step(&mut self, x: &ImpedanceInput, _pd: &Pd, _dt: f64) -> ImpedanceOutput {
        let tau_i = -(1.0 - self.share) * x.tau_pd;
        ImpedanceOutput {
            tau: x.tau_pd + tau_i,
            tau_i,
            d_hat: x.e,
            k_hat: x.e_dot,
        }
    }

    fn clone_box(&self) -> Box<dyn ControlLaw> {
        Box::new(*self)
    }
}

/// This build's controllers, after the shipped ones.
static OWN: [Entry; 1] = [TEST_ONLY];

/// Registers this build's controllers: the first thing each of its binaries does (and its
/// tests; a second call is nothing).
pub fn register() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        if let Err(e) = register_plugins(&OWN) {
            eprintln!("error: {e}");
            std::process::exit(2);
        }
    });
}

#[cfg(test)]
mod tests {
    use super::*;
    use rehab_common::config::{ControllerKind, SessionConfig};

    /// case1 with the controllers file and this controller's section (`torque_share = 0.5`),
    /// from a directory of its own.
    fn case1() -> SessionConfig {
        static CALL: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
        let n = CALL.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let config = std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../../config"));
        let dir = std::env::temp_dir().join(format!("rehab-plugged-{}-{n}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let controllers = std::fs::read_to_string(config.join("controllers.toml")).unwrap();
        let section = "\n[plugins.test-only-pd]\ntorque_share = 0.5\n";
        std::fs::write(dir.join("controllers.toml"), controllers + section).unwrap();
        let session = std::fs::read_to_string(config.join("session/case1.toml")).unwrap();
        let session = session
            .replace("\"../controllers.toml\"", "\"controllers.toml\"")
            .replace("\"../", &format!("\"{}/", config.display()));
        std::fs::write(dir.join("case1.toml"), session).unwrap();
        let mut cfg = SessionConfig::load(&dir.join("case1.toml")).unwrap();
        std::fs::remove_dir_all(&dir).unwrap();
        cfg.duration_s = 2.0;
        cfg
    }

    fn section(text: &str) -> toml::Table {
        text.parse().unwrap()
    }

    /// The section is checked at load like a shipped controller's: missing, out of range,
    /// unknown, or one for a controller this build does not run, each named with its file.
    #[test]
    fn its_section_is_checked_at_load_naming_file_field_and_rule() {
        register();
        let mut cfg = case1();
        cfg.validate().expect("the section of case1()");
        let err = |cfg: &SessionConfig| cfg.validate().unwrap_err().to_string();
        cfg.controllers.plugins = Default::default();
        let e = err(&cfg);
        assert!(
            e.contains("controllers.toml")
                && e.contains("plugins.test-only-pd")
                && e.contains("missing"),
            "{e}"
        );
        for (text, field, rule) in [
            (
                "torque_share = 1.5",
                "plugins.test-only-pd.torque_share",
                "at most 1, got 1.5",
            ),
            (
                "torque_share = 0.0",
                "plugins.test-only-pd.torque_share",
                "above 0",
            ),
            (
                "torque_share = 0.5\nextra = 1",
                "plugins.test-only-pd",
                "unknown field `extra`",
            ),
            ("share = 0.5", "plugins.test-only-pd", "torque_share"),
        ] {
            cfg.controllers.plugins.insert(ID, section(text));
            let e = err(&cfg);
            assert!(e.contains(field) && e.contains(rule), "{text}: {e}");
        }
        cfg.controllers
            .plugins
            .insert(ID, section("torque_share = 0.5"));
        cfg.validate().expect("a good section");
        cfg.controllers.plugins.insert("nope", section("x = 1"));
        let e = err(&cfg);
        assert!(
            e.contains("plugins.nope") && e.contains("no controller of this build"),
            "{e}"
        );
        let mut cfg = case1();
        cfg.controllers.plugins.insert("hipc", section("x = 1"));
        cfg.controllers
            .plugins
            .insert(ID, section("torque_share = 0.5"));
        assert!(err(&cfg).contains("takes no section"), "{}", err(&cfg));
    }

    /// Registered once, the controller is in the one list after the shipped ones, its id is
    /// a config's accepted value, the error for an unknown id lists it, and a session runs it.
    #[test]
    fn the_controller_registered_here_is_in_every_list_and_runs() {
        register();
        let kind = ControllerKind::from_id("test-only-pd").expect("registered");
        let all: Vec<ControllerKind> = ControllerKind::all().collect();
        assert_eq!(all.last(), Some(&kind));
        assert_eq!(
            all.len(),
            rehab_common::control::registry::BUILT_IN.len() + 1
        );
        assert_eq!(kind.name(), "TEST");
        assert!(ControllerKind::ids().ends_with(", test-only-pd"));
        let err = "pid".parse::<ControllerKind>().unwrap_err();
        assert!(err.contains("test-only-pd"), "{err}");
        #[derive(serde::Deserialize)]
        struct Line {
            controller: ControllerKind,
        }
        let line: Line = toml::from_str("controller = \"test-only-pd\"").expect("accepted");
        assert_eq!(line.controller, kind);
        let mut cfg = case1();
        cfg.controller = kind;
        cfg.controllers
            .plugins
            .insert(ID, section("torque_share = 0.5"));
        cfg.validate().expect("a session of it is valid");
        // It runs: its command is half the compliant PD's, its states the errors.
        let mut records = Vec::new();
        rehab_common::sim::Simulation::new(&cfg, kind)
            .unwrap()
            .run(|r| records.push(*r));
        assert_eq!(records.len(), 2000);
        let moved = records
            .iter()
            .filter(|r| r.command.d_hat != [0.0; 2])
            .count();
        assert!(moved > 1000, "the error was zero on {} ticks", 2000 - moved);
        for r in &records {
            let e = [
                r.command.theta_d[0] - r.joint_state.theta[0],
                r.command.theta_d[1] - r.joint_state.theta[1],
            ];
            assert_eq!(r.command.d_hat, e, "tick {}", r.command.tick);
            let half = r.command.tau_pd.map(|t| -0.5 * t);
            assert_eq!(r.command.tau_i, half, "tick {}", r.command.tick);
        }
    }

    /// A second registration is refused by the registry (the build's `register` makes it once).
    #[test]
    fn the_registry_takes_one_registration() {
        register();
        let err = register_plugins(&OWN).unwrap_err();
        assert!(err.contains("once"), "{err}");
        register();
    }
}
