//! The bodies of the fuzz targets (`fuzz/cargo-fuzz`, run with `cargo +nightly fuzz run
//! --fuzz-dir fuzz/cargo-fuzz TARGET`), kept here so that the committed corpora
//! (`fuzz/corpus/<target>/`) replay as ordinary tests on stable (`tests/corpora.rs`). Each
//! takes any bytes and must return without panicking; what it checks beyond that is asserted
//! inside.

// Others build on this crate: every public item says what it is.
#![deny(missing_docs)]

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
    for kind in ControllerKind::all() {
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

/// A bus that hands the master the fuzzer's bytes as datagrams (16 bytes each), then
/// silence; what the master sends is dropped.
struct FuzzBus<'a> {
    chunks: std::slice::Chunks<'a, u8>,
    malformed: u64,
}

impl rehab_canopen::CanBus for FuzzBus<'_> {
    fn send(&mut self, _f: &rehab_canopen::CanFrame) -> Result<(), rehab_canopen::BusError> {
        Ok(())
    }
    fn recv(
        &mut self,
        _t: std::time::Duration,
    ) -> Result<Option<rehab_canopen::CanFrame>, rehab_canopen::BusError> {
        for c in self.chunks.by_ref() {
            match rehab_canopen::CanFrame::from_datagram(c) {
                Ok(f) => return Ok(Some(f)),
                Err(_) => self.malformed += 1,
            }
        }
        Ok(None)
    }
    fn malformed(&self) -> u64 {
        self.malformed
    }
}

/// Frames arriving at the CiA 402 master: the bytes as candump text line by line, then as
/// datagrams through the master's whole lifecycle (configure, activate, cycles). Nothing may
/// panic, and the master counts no more bad frames than it was given.
pub fn can_master(data: &[u8]) {
    use rehab_canopen::master::{AbortConnection, DriveSettings, Master, MasterSettings};
    use rehab_canopen::units::JointScaling;
    use std::time::Duration;
    if let Ok(text) = std::str::from_utf8(data) {
        for line in text.lines() {
            let _ = rehab_canopen::CanFrame::parse_candump_line(line);
        }
    }
    let ms = Duration::from_millis;
    let settings = MasterSettings {
        master_node: 127,
        period: ms(1),
        heartbeat_producer: ms(5),
        drive_watchdog: ms(15),
        drive_heartbeat: ms(10),
        drive_heartbeat_timeout: ms(50),
        rpdo_timeout: ms(18),
        abort_connection: AbortConnection::DisableVoltage,
        boot_timeout: ms(1),
        sdo_timeout: ms(1),
        state_timeout: ms(1),
        feedback_timeout: Duration::from_micros(100),
        max_lost_feedback: 5,
    };
    let drive = |node| DriveSettings {
        node,
        scaling: JointScaling {
            counts_per_rev: 16384,
            gear_ratio: 50.0,
            direction: 1,
            rated_torque_nm: 0.25,
            zero_offset_counts: 0,
        },
        max_torque_permille: 880,
        position_limits_counts: (-400_000, 400_000),
        device_type: None,
        vendor_id: None,
        product_code: None,
    };
    let bus = FuzzBus {
        chunks: data.chunks(16),
        malformed: 0,
    };
    let mut master = Master::new(bus, settings, vec![drive(1), drive(2)]);
    let _ = master.configure();
    let _ = master.activate();
    for _ in 0..(data.len() / 16 + 1).min(64) {
        let _ = master.exchange(&[100, -100], false);
    }
    let c = master.counts();
    assert!(c.malformed + c.unknown + c.late_feedback <= (data.len() / 16 + 1) as u64);
}
