//! Writes the seed inputs of the fuzz corpora (`cargo run -p rehab-fuzz --example seeds`,
//! from the repository root): commands as clinicians send them, frames as robots publish
//! them, and the committed sessions as whole-config TOML. cargo-fuzz grows the corpora from
//! these; the grown inputs are committed too.

use std::path::Path;

use rehab_common::config::SessionConfig;
use rehab_telemetry::wire::{Frame, TelemetrySample, FRAME_SCHEMA_VERSION};

fn write(target: &str, name: &str, data: &[u8]) {
    let dir = Path::new("fuzz/corpus").join(target);
    std::fs::create_dir_all(&dir).expect("corpus dir");
    std::fs::write(dir.join(name), data).expect("seed");
}

fn main() {
    for (k, c) in [
        r#"{"command":"pause"}"#,
        r#"{"command":"resume"}"#,
        r#"{"command":"stop"}"#,
        r#"{"command":"protective_stop"}"#,
        r#"{"command":"select_controller","controller":"hipc"}"#,
        r#"{"command":"start","session":"case1"}"#,
        r#"{"command":"start","session":"case2","patient_id":"P-0042","controller":"haipc","duration_s":600}"#,
    ]
    .iter()
    .enumerate()
    {
        write("command", &format!("seed-{k}"), c.as_bytes());
    }
    for (k, seq) in [0u64, 7, u64::MAX - 1].into_iter().enumerate() {
        let samples = (0..5)
            .map(|t| TelemetrySample {
                tick: seq.wrapping_mul(5).wrapping_add(t),
                theta_r: [0.1, 0.2],
                theta_d: [0.1, 0.2],
                theta: [0.1, 0.2],
                theta_dot: [0.0; 2],
                endpoint: [0.25, 0.3],
                endpoint_r: [0.25, 0.3],
                tau: [0.5, -0.5],
                tau_applied: [0.0; 2],
                tau_h: [1.0, 1.0],
                tau_h_hat: [0.9, 1.1],
                d_hat: [1.0, 1.0],
                k_hat: [2.0, 2.0],
                tau_i: [0.0, 0.0],
                plant_mode: 0,
                held_command: 0,
                teleop_state: 2,
                teleop_status: -1,
                teleop_flags: 1,
                supervisor_ns: 1,
            })
            .collect();
        let f = Frame {
            schema_version: FRAME_SCHEMA_VERSION,
            robot_id: "robot1".into(),
            session_id: "case1-1".into(),
            seq,
            period_s: 0.001,
            samples,
        };
        write("frame", &format!("seed-{k}"), &f.encode());
    }
    // CAN traffic as the drives answer the master: boot-ups, SDO answers (an expedited
    // upload, a download ack, an abort), statuswords, positions, an EMCY, a heartbeat; then the
    // same with one datagram corrupted, and as candump text.
    let frames: Vec<rehab_canopen::CanFrame> = [
        (0x701, &[0x00][..]),
        (0x702, &[0x00]),
        (0x581, &[0x43, 0x00, 0x10, 0x00, 0x92, 0x01, 0x02, 0x00]),
        (0x581, &[0x60, 0x00, 0x14, 0x01, 0, 0, 0, 0]),
        (0x582, &[0x80, 0x60, 0x60, 0x00, 0x30, 0x00, 0x09, 0x06]),
        (0x281, &[0x37, 0x02, 0x00, 0x00]),
        (0x181, &[0x10, 0x27, 0, 0, 0xF4, 0x01, 0, 0]),
        (0x182, &[0x20, 0x4E, 0, 0, 0x0C, 0xFE, 0xFF, 0xFF]),
        (0x082, &[0x10, 0x23, 0x11, 0, 0, 0, 0, 0]),
        (0x701, &[0x05]),
        (0x1F0, &[0x00, 0x11]),
    ]
    .iter()
    .map(|(id, d)| rehab_canopen::CanFrame::new(*id, d).expect("a valid frame"))
    .collect();
    let datagrams: Vec<u8> = frames.iter().flat_map(|f| f.to_datagram()).collect();
    write("can_master", "seed-0", &datagrams);
    let mut corrupted = datagrams.clone();
    corrupted[6 * 16 + 9] ^= 0x40;
    write("can_master", "seed-1", &corrupted);
    let text: String = frames
        .iter()
        .enumerate()
        .map(|(k, f)| f.candump_line(1_700_000_000_000_000_000 + k as u64 * 1000, "can0") + "\n")
        .collect();
    write("can_master", "seed-2", text.as_bytes());
    for name in ["case1", "case2", "passive", "learning"] {
        let cfg = SessionConfig::load(Path::new(&format!("config/session/{name}.toml")))
            .expect("a committed session");
        let text = toml::to_string(&cfg).expect("the config as TOML");
        write("session", &format!("seed-{name}"), text.as_bytes());
    }
}
