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
    // This VM's timer alone misses 1 kHz deadlines at a rate that changes by the hour
    // (BENCHMARKS.md: a bare null-stage chain missed 0.2–1.8 % one day and 1.6–41 % on
    // another morning), and it stalls a vCPU for over 20 ms now and then. So each attempt
    // first measures the floor: the same 10 s with stages that do no work, in the same
    // placement. The product passes at ≤ 2 % missed, or, on a noisier platform, at no more
    // than twice the floor it just measured. An attempt that fails is retried (up to three,
    // each printed with both) only when the product itself diagnosed the machine: a stall,
    // or the hypervisor taking at least 1 % of the loop's CPU (the report's steal time).
    let mut attempts = Vec::new();
    let (_out, report, s) = loop {
        let floor_out = OutDir::new(&format!("rtf{}", attempts.len()));
        let floor = run(launch_cmd(
            &session("case1"),
            &prefix,
            &floor_out,
            &["--mode", "realtime", "--seconds", "10", "--null-stages"],
        ));
        let floor_missed = (floor.status.success())
            .then(|| floor_out.summary()["timing"]["missed_fraction"].as_f64())
            .flatten();
        let bound = floor_missed.map_or(0.02, |f| (2.0 * f).max(0.02));
        let out = OutDir::new(&format!("rt{}", attempts.len()));
        let o = run(launch_cmd(
            &session("case1"),
            &prefix,
            &out,
            &["--mode", "realtime", "--seconds", "10"],
        ));
        let report = stdout(&o);
        println!(
            "attempt {}: floor (null stages) missed {floor_missed:?}, bound {bound}\n{report}",
            attempts.len() + 1
        );
        // The summary is written whatever the outcome (a protective stop too).
        let s = std::fs::read_to_string(out.0.join("summary.json"))
            .ok()
            .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok());
        let missed = s
            .as_ref()
            .and_then(|s| s["timing"]["missed_fraction"].as_f64());
        let good = s.as_ref().is_some_and(|s| {
            s["outcome"] == "finished" && s["metrics"]["protective_stop"].is_null()
        }) && missed.is_some_and(|m| m <= bound);
        // A retry only where the product itself names the machine: the supervisor diagnosed
        // a stall, or the report says the hypervisor took the loop's CPU (steal time).
        let diagnosed = s.as_ref().is_some_and(machine_blamed);
        let steal = s
            .as_ref()
            .and_then(|s| s["timing"]["loop_cpu_steal_fraction"].as_f64());
        attempts.push(format!(
            "{}: missed {missed:?} against bound {bound} (floor {floor_missed:?}); the hypervisor took {steal:?} of the loop's CPU",
            o.status
        ));
        if good || !diagnosed || attempts.len() == 3 {
            assert!(
                o.status.success(),
                "attempts {attempts:?}\n{report}\n{}",
                stderr(&o)
            );
            break (out, report, (s.unwrap(), bound));
        }
        note_retry(
            "ten_seconds_at_1khz_with_default_placement",
            attempts.last().map_or("", |a| a.as_str()),
        );
    };
    let (s, bound) = s;
    assert_eq!(s["outcome"], "finished", "attempts {attempts:?}");
    assert!(
        s["metrics"]["protective_stop"].is_null(),
        "{}",
        s["metrics"]["protective_stop"]
    );
    let missed = s["timing"]["missed_fraction"].as_f64().unwrap();
    let ticks = s["timing"]["ticks"].as_u64().unwrap();
    assert_eq!(ticks, 10_000);
    // ≤ 2 %, or twice the floor of the same attempt (above).
    assert!(
        missed <= bound,
        "missed {:.2} % of ticks, bound {:.2} % (attempts {attempts:?})",
        100.0 * missed,
        100.0 * bound
    );
    assert!(report.contains("missed ticks"), "the count must be printed");
    assert_eq!(s["timing"]["unrecorded_ticks"], 0);

    // Against the in-process simulation of the same 10 s. A miss repeats the previous tick's
    // torque for one more millisecond; with a few % misses spread over the session, integrated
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
    // Timing was measured: every tick after the first whose command came in time has its
    // latency.
    let count = s["timing"]["latency"]["count"].as_u64().unwrap();
    let missed_ticks = s["timing"]["missed_ticks"].as_u64().unwrap();
    assert!(
        count > 0 && count + missed_ticks + 1 >= ticks,
        "{count} latencies, {missed_ticks} missed of {ticks}"
    );
}
