//! The recording written, read back, cut short and recovered — through the real writer
//! thread, on a real file.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Duration;

use rehab_recording::recover::recover;
use rehab_recording::{part_path, Recorded, Recording, RecordingFile, RecordingStart};
use rehab_wire::samples::{Estimate, JointState, TorqueCommand};

fn dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("rehab-rec-{}-{tag}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn start(path: PathBuf, flush_ms: u64) -> RecordingStart {
    RecordingStart {
        path,
        attachments: vec![("note.txt".into(), "text/plain".into(), b"hello".to_vec())],
        metadata: BTreeMap::from([("robot".to_string(), "r1".to_string())]),
        link_lengths_m: [0.3, 0.25],
        tf_every_ticks: 20,
        queue_len: 1 << 16,
        flush_every: Duration::from_millis(flush_ms),
    }
}

fn tick(rec: &Recording, k: u64) {
    let t = 1_000_000_000 + k * 1_000_000;
    rec.joint_state(&JointState {
        tick: k,
        timestamp_ns: t,
        theta: [k as f64 * 1e-3, 0.1 + 0.2],
        ..JointState::default()
    });
    rec.estimate(&Estimate {
        tick: k,
        timestamp_ns: t + 10_000,
        tau_h_hat: [f64::NAN, -0.0],
        ..Estimate::default()
    });
    rec.command(&TorqueCommand {
        tick: k,
        timestamp_ns: t + 20_000,
        tau: [1.0 / 3.0, k as f64],
        ..TorqueCommand::default()
    });
}

#[test]
fn a_finished_recording_reads_back_bit_for_bit_with_its_summary_and_indexes() {
    let d = dir("fin");
    let path = d.join("s.mcap");
    let rec = Recording::create(start(path.clone(), 1000)).unwrap();
    for k in 0..2000 {
        tick(&rec, k);
    }
    let out = rec.finish(BTreeMap::from([(
        "outcome".to_string(),
        "finished".to_string(),
    )]));
    assert!(out.complete, "{out:?}");
    assert_eq!(out.path, path);
    assert!(!part_path(&path).exists());
    // 3 samples a tick, frames every 20th.
    assert_eq!(out.messages_written, 2000 * 3 + 100);
    let bytes = std::fs::read(&path).unwrap();
    // The mcap crate's summary: statistics and the chunk indexes are there.
    let summary = mcap::Summary::read(&bytes)
        .unwrap()
        .expect("a summary section");
    let stats = summary.stats.expect("statistics");
    assert_eq!(stats.message_count, 6100);
    assert!(!summary.chunk_indexes.is_empty());
    let f = RecordingFile::open(&path).unwrap();
    let mut ticks = Vec::new();
    let mut est_times = Vec::new();
    let contents = f
        .walk(|m, log_time, raw| {
            match m {
                Recorded::JointState(js) => ticks.push((js.tick, js.theta, log_time)),
                Recorded::Estimate(e) => {
                    assert!(
                        e.tau_h_hat[0].is_nan() && e.tau_h_hat[1].to_bits() == (-0.0f64).to_bits()
                    );
                    est_times.push(log_time);
                }
                Recorded::Command(c) => assert_eq!(c.tau[0].to_bits(), (1.0f64 / 3.0).to_bits()),
                _ => {}
            }
            assert_eq!(raw.channel.message_encoding, "cdr");
            assert_eq!(raw.channel.schema_encoding, "ros2msg");
            Ok(())
        })
        .unwrap();
    assert!(contents.finished && contents.cut.is_none());
    assert_eq!(ticks.len(), 2000);
    assert!(ticks.iter().enumerate().all(|(i, t)| t.0 == i as u64));
    assert_eq!(ticks[7].1[1].to_bits(), (0.1f64 + 0.2).to_bits());
    // An estimate is logged at its tick's plant timestamp.
    assert_eq!(est_times[5], ticks[5].2);
    assert_eq!(contents.metadata["summary"]["outcome"], "finished");
    assert_eq!(contents.metadata["session"]["robot"], "r1");
    assert_eq!(f.attachment("note.txt").unwrap(), b"hello");
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn a_recording_cut_by_a_crash_recovers_everything_up_to_its_last_flush() {
    let d = dir("crash");
    let path = d.join("s.mcap");
    let rec = Recording::create(start(path.clone(), 100)).unwrap();
    for k in 0..500 {
        tick(&rec, k);
    }
    // More than one flush period: ticks 0..500 are on disk.
    std::thread::sleep(Duration::from_millis(400));
    // A live recording is not a crash's: recovery refuses it, naming why.
    let e = recover(&part_path(&path)).unwrap_err().to_string();
    assert!(e.contains("running session"), "{e}");
    for k in 500..600 {
        tick(&rec, k);
    }
    // What a SIGKILL now would leave: the .part as it is on disk.
    let crashed = d.join("crashed.mcap.part");
    std::fs::copy(part_path(&path), &crashed).unwrap();
    let done = rec.finish(BTreeMap::new());
    assert!(done.complete);
    let r = recover(&crashed).unwrap();
    assert_eq!(r.to, d.join("crashed.mcap"));
    assert!(!crashed.exists());
    let last = r.last_tick.expect("ticks recovered");
    assert!(last >= 499, "recovered up to tick {last}");
    let f = RecordingFile::open(&r.to).unwrap();
    let mut n = 0u64;
    let c = f
        .walk(|m, _, _| {
            if let Recorded::JointState(js) = m {
                assert_eq!(js.tick, n);
                n += 1;
            }
            Ok(())
        })
        .unwrap();
    assert_eq!(n, last + 1);
    assert!(c.finished && c.cut.is_none(), "{c:?}");
    assert!(c.metadata.contains_key("recovery"));
    assert_eq!(f.attachment("note.txt").unwrap(), b"hello");
    // A file cut in the middle of a chunk: recovery stops at the cut, naming it.
    let bytes = std::fs::read(d.join("s.mcap")).unwrap();
    let cut = d.join("cut.mcap.part");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let r = recover(&cut).unwrap();
    assert!(r.messages > 0 && r.messages < 1800, "{r:?}");
    // Refuses to overwrite, and says so.
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let e = recover(&cut).unwrap_err().to_string();
    assert!(e.contains("already exists"), "{e}");
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn not_an_mcap_file_is_refused_naming_it() {
    let d = dir("bad");
    let p = d.join("x.mcap");
    std::fs::write(&p, b"not a recording at all").unwrap();
    let e = RecordingFile::open(&p).err().expect("refused").to_string();
    assert!(
        e.contains("not an MCAP file") && e.contains("x.mcap"),
        "{e}"
    );
    let _ = std::fs::remove_dir_all(&d);
}
