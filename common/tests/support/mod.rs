//! Helpers shared by the integration tests of `rehab-common`.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

use rehab_common::config::{ActiveWindow, EdgeShape, PatientModelKind, SessionConfig};

pub fn config_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../config")
}

pub fn load(case: &str) -> SessionConfig {
    SessionConfig::load(&config_dir().join(format!("session/{case}.toml"))).expect("session config")
}

/// The default robot holding one posture (the exercise centre) against a constant torque source.
pub fn holding_against_torque_source(
    start_s: f64,
    end_s: f64,
    amplitude_nm: [f64; 2],
    duration_s: f64,
) -> SessionConfig {
    let mut cfg = load("case1");
    cfg.exercise.semi_axes_m = [0.0, 0.0];
    cfg.duration_s = duration_s;
    cfg.patient.model = PatientModelKind::TorqueSource;
    cfg.patient.edge = EdgeShape::Rectangular;
    cfg.patient.window = vec![ActiveWindow {
        start_s,
        end_s,
        amplitude_nm,
    }];
    cfg.validate().expect("valid");
    cfg
}

/// A scratch copy of `config/` that a test may edit.
pub struct ScratchConfig {
    pub dir: PathBuf,
}

impl ScratchConfig {
    pub fn new(tag: &str) -> ScratchConfig {
        let dir = std::env::temp_dir().join(format!("rehab-cfg-{}-{tag}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(dir.join("session")).unwrap();
        for f in [
            "robot.toml",
            "controllers.toml",
            "limits.toml",
            "robot_pc.toml",
            "session/case1.toml",
            "session/learning.toml",
        ] {
            std::fs::copy(config_dir().join(f), dir.join(f)).unwrap();
        }
        ScratchConfig { dir }
    }

    /// Replaces the first line starting with `key` in `file`.
    pub fn set(&self, file: &str, key: &str, line: &str) -> &Self {
        let path = self.dir.join(file);
        let text = std::fs::read_to_string(&path).unwrap();
        let mut done = false;
        let out: Vec<String> = text
            .lines()
            .map(|l| {
                if !done && l.trim_start().starts_with(key) {
                    done = true;
                    line.to_string()
                } else {
                    l.to_string()
                }
            })
            .collect();
        assert!(done, "{key} not found in {file}");
        std::fs::write(&path, out.join("\n")).unwrap();
        self
    }

    pub fn session(&self) -> PathBuf {
        self.dir.join("session/case1.toml")
    }
}

impl Drop for ScratchConfig {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}
