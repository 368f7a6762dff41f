//! A build of the product with one controller of its own: the proof that adding a controller
//! is one module and one registry line, with no edit elsewhere (README, "Adding a controller").
//!
//! [`TEST_ONLY`] is registered here and nowhere else. The build's binaries are the shipped
//! ones' mains after [`register`]: `rehab-plugged` (the whole command line: `sim`, `compare`,
//! `launch`, `serve`, …) and the three stages it starts, `rehab-plugged-plant`,
//! `rehab-plugged-estimator` and `rehab-plugged-controller`. The shipped `rehab` does not know
//! the controller; a shipped clinic commands it by the id the robot offers.

use rehab_common::control::impedance::{ImpedanceInput, ImpedanceOutput};
use rehab_common::control::pd::Pd;
use rehab_common::control::registry::{
    register_plugins, ControlLaw, DesiredMotionSource, Entry, PdSection,
};

/// The test-only controller: half the compliant PD on the path (τ_i = −½·τ_PD), whose two
/// named states are the tick's errors, so a recording shows that this law ran, where.
pub const TEST_ONLY: Entry = Entry {
    id: "test-only-pd",
    name: "TEST",
    summary: "a test-only controller: half the compliant PD, its errors as its states",
    color_rgb: [23, 190, 207],
    desired: DesiredMotionSource::Reference,
    pd: PdSection::Assist,
    state_names: ["e_rad", "e_dot_rad_per_s"],
    build: |_| Box::new(HalfPd),
};

/// The law: half the PD's torque; the errors e and ė as its states.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HalfPd;

impl ControlLaw for HalfPd {
    fn step(&mut self, x: &ImpedanceInput, _pd: &Pd, _dt: f64) -> ImpedanceOutput {
        let tau_i = -0.5 * x.tau_pd;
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

    fn case1() -> SessionConfig {
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../config/session/case1.toml"
        );
        let mut cfg = SessionConfig::load(std::path::Path::new(path)).unwrap();
        cfg.duration_s = 2.0;
        cfg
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
