//! The bodies of the fuzz targets (`fuzz/cargo-fuzz`, run with `cargo +nightly fuzz run
//! --fuzz-dir fuzz/cargo-fuzz TARGET`), kept here so that the committed corpora
//! (`fuzz/corpus/<target>/`) replay as ordinary tests on stable (`tests/corpora.rs`). Each
//! takes any bytes and must return without panicking; what it checks beyond that is asserted
//! inside.

use rehab_clinic::dashboard::ClinicState;
use rehab_common::commands::{decide, ClinicianCommand, CommandContext};
use rehab_common::config::{ControllerKind, SessionConfig};
use rehab_common::session::SessionState;
use rehab_telemetry::wire::Frame;

/// A clinician command's payload: parsed, then decided in every robot state (daemon or not),
/// the reply serialised.
pub fn command(data: &[u8]) {
    let Ok(cmd) = ClinicianCommand::parse(data) else {
        return;
    };
    let offered = ["case1".to_string(), "case2".to_string()];
    let states = [
        None,
        Some(("case1", SessionState::Idle)),
        Some(("case1", SessionState::Ready)),
        Some(("case1", SessionState::Active)),
        Some(("case1", SessionState::Paused)),
        Some(("case1", SessionState::Stopping)),
        Some(("case1", SessionState::Finished)),
        Some(("case1", SessionState::ProtectiveStop)),
        Some(("case1", SessionState::Fault)),
    ];
    for running in states {
        for daemon in [false, true] {
            let ctx = CommandContext {
                running,
                offered: &offered,
                daemon,
            };
            let d = decide(&cmd, &ctx);
            assert_eq!(d.accepted(), d.effect.is_some());
            let _ = serde_json_reply(&d.reply(running.map_or(SessionState::Idle, |r| r.1)));
        }
    }
}

fn serde_json_reply(r: &rehab_common::commands::CommandReply) -> usize {
    format!("{r:?}").len()
}

/// A telemetry frame's bytes: decoded, then taken into the clinic's state, live and as
/// history, with its sequence numbers checked by the gap detector.
pub fn frame(data: &[u8]) {
    let Ok(f) = Frame::decode(data) else { return };
    let mut state = ClinicState::default();
    let mut second = f.clone();
    second.seq = f.seq.wrapping_add(3);
    state.take_frame(f.clone(), false, 1);
    state.take_frame(second, false, 2);
    state.take_frame(f, true, 3);
    assert!(state.robots.len() <= 1);
}

/// Session TOML text: deserialised as a whole session config, validated, and when valid run
/// for up to 1,000 ticks with each controller; every tick's torque must be finite.
pub fn session(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let Ok(mut cfg) = toml::from_str::<SessionConfig>(text) else {
        return;
    };
    if cfg.validate().is_err() {
        return;
    }
    cfg.duration_s = cfg.duration_s.min(1000.0 * cfg.control_period_s);
    for kind in [ControllerKind::Hipc, ControllerKind::Haipc] {
        let Ok(mut sim) = rehab_common::sim::Simulation::new(&cfg, kind) else {
            continue;
        };
        sim.run(|r| {
            assert!(
                r.command.tau.iter().all(|t| t.is_finite()),
                "a non-finite torque at tick {}",
                r.joint_state.tick
            );
        });
    }
}
