//! Real time at 1 kHz through the process group (optimised binaries; scripts/test builds in
//! release). The tests of this binary take a lock so that two real-time runs never compete
//! for the two cores.

use rehab_common::config::{ControllerKind, SessionConfig};
use rehab_common::sim::Simulation;
use rehab_tests::*;

#[test]
fn ten_seconds_at_1khz_with_default_placement() {
    let _one_at_a_time = realtime_lock();
    // Let the machine settle: pending disk writeback (after a cold build) stalls a VM's vCPUs.
    // SAFETY: sync(2) takes no arguments.
    unsafe { libc::sync() };
    std::thread::sleep(std::time::Duration::from_millis(500));
    let prefix = Prefix::new("rt");
    // This VM stalls a vCPU for over 20 ms now and then (BENCHMARKS.md): a session that meets
    // such a stall ends in a protective stop or misses more, and in the evening a bare timer
    // loop alone measured 2.6 % of 1 kHz wake-ups over 500 µs late. Up to three attempts: all
    // must fail for the test to fail, and every attempt is printed.
    let mut attempts = Vec::new();
    let (_out, report, s) = loop {
        let out = OutDir::new(&format!("rt{}", attempts.len()));
        let o = run(launch_cmd(
            &session("case1"),
            &prefix,
            &out,
            &["--mode", "realtime", "--seconds", "10"],
        ));
        let report = stdout(&o);
        println!("attempt {}:\n{report}", attempts.len() + 1);
        let s = if o.status.success() {
            Some(out.summary())
        } else {
            None
        };
        let good = s.as_ref().is_some_and(|s| {
            s["outcome"] == "finished"
                && s["metrics"]["protective_stop"].is_null()
                && s["timing"]["missed_fraction"]
                    .as_f64()
                    .is_some_and(|m| m <= 0.02)
        });
        attempts.push(format!(
            "{}: {}",
            o.status,
            s.as_ref()
                .map_or("no summary".into(), |s| s["timing"]["missed_fraction"]
                    .to_string())
        ));
        if good || attempts.len() == 3 {
            assert!(
                o.status.success(),
                "attempts {attempts:?}\n{report}\n{}",
                stderr(&o)
            );
            break (out, report, s.unwrap());
        }
    };
    assert_eq!(s["outcome"], "finished", "attempts {attempts:?}");
    assert!(
        s["metrics"]["protective_stop"].is_null(),
        "{}",
        s["metrics"]["protective_stop"]
    );
    let missed = s["timing"]["missed_fraction"].as_f64().unwrap();
    let ticks = s["timing"]["ticks"].as_u64().unwrap();
    assert_eq!(ticks, 10_000);
    // ≤ 2 %: a bare three-hop chain misses 0.2–1.8 % on this 2-vCPU VM (hypervisor stalls).
    assert!(
        missed <= 0.02,
        "missed {:.2} % of ticks (attempts {attempts:?})",
        100.0 * missed
    );
    assert!(report.contains("missed ticks"), "the count must be printed");
    assert_eq!(s["timing"]["unrecorded_ticks"], 0);

    // Against the in-process simulation of the same 10 s. A miss repeats the previous tick's
    // torque for one more millisecond; with ≤ 2 % misses spread over the session, integrated
    // quantities move by well under 1 %, and the small tracking and estimation errors (a few
    // mm, a fraction of N·m) by a few per cent. The bounds leave room for that, no more.
    let mut cfg = SessionConfig::load(&session("case1")).unwrap();
    cfg.duration_s = 10.0;
    cfg.validate().unwrap();
    let sim = Simulation::new(&cfg, ControllerKind::Haipc)
        .unwrap()
        .run(|_| {});
    let m = &s["metrics"];
    let rel =
        |key: &str, expected: f64| (m[key]["sae"].as_f64().unwrap() - expected).abs() / expected;
    let checks = [
        ("control_torque", sim.control_torque.sae, 0.01),
        ("contact_torque_error", sim.contact_torque_error.sae, 0.05),
        (
            "endpoint_error_desired",
            sim.endpoint_error_desired.sae,
            0.05,
        ),
        (
            "endpoint_error_reference",
            sim.endpoint_error_reference.sae,
            0.01,
        ),
    ];
    for (key, expected, tol) in checks {
        let r = rel(key, expected);
        println!(
            "{key}: group {} vs simulation {expected} ({:.3} %)",
            m[key]["sae"],
            100.0 * r
        );
        assert!(
            r <= tol,
            "{key}: {} vs {expected}: {:.2} % off (tolerance {:.0} %)",
            m[key]["sae"],
            100.0 * r,
            100.0 * tol
        );
    }
    // Timing was measured.
    assert!(s["timing"]["latency"]["count"].as_u64().unwrap() > 9_000);
}
