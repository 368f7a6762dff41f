//! The hardware path on the shipped bench-top configuration (`config/robot_pc.cia402-sim.toml`):
//! the plant's CANopen master drives two CiA 402 drives of the drive simulator over the
//! emulated bus. A session end to end against the simulated driver; lockstep bit-identity;
//! **the drives' own watchdog proven by killing, stopping and starving the plant**; drive
//! faults, drives that cannot be brought up, and bus faults; the candump log replayed through
//! the master's decoder. Every session here takes the real-time lock: the drives' watchdog
//! (15 ms) is a timing guarantee, and two sessions at once on two cores are not the shipped
//! machine.

use std::path::PathBuf;
use std::process::Output;
use std::time::Duration;

use rehab_canopen::candump::read_log;
use rehab_canopen::{BusError, CanBus, CanFrame, Master};
use rehab_common::config::SessionConfig;
use rehab_tests::*;

/// The drives' heartbeat-consumer time and the control period of the shipped config.
const DRIVE_WATCHDOG_NS: u64 = 15_000_000;
const PERIOD_NS: u64 = 1_000_000;
/// The drive simulator's CPU in the shipped config (`[driver.cia402.simulator] cpu`).
const BENCH_CPU: u64 = 0;
/// Attempts of a cell that may retry, each for the machine caught in the window that failed.
/// Five: on 2026-12-17 this VM stalled both CPUs for 1–16 ms several times a second for
/// an hour, and three attempts of one cell were all caught.
const MAX_ATTEMPTS: usize = 5;
/// Missed ticks of a clean real-time session through the bus: at most a quarter, whatever
/// the steal (twice the worst measured on this VM).
const MISSED_CEILING: f64 = 0.25;

fn robot_pc() -> PathBuf {
    config_dir().join("robot_pc.cia402-sim.toml")
}

fn cia402_cmd(prefix: &Prefix, out: &OutDir, args: &[&str]) -> std::process::Command {
    let robot_pc = robot_pc();
    let mut all = vec!["--robot-pc", robot_pc.to_str().unwrap(), "--no-telemetry"];
    all.extend_from_slice(args);
    launch_cmd(&session("case1"), prefix, out, &all)
}

/// The drive simulator's events (`drive-events.jsonl`).
fn drive_events(out: &OutDir) -> Vec<serde_json::Value> {
    let text =
        std::fs::read_to_string(out.0.join("drive-sim/drive-events.jsonl")).unwrap_or_default();
    text.lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect()
}

fn torque_offs(out: &OutDir) -> Vec<serde_json::Value> {
    drive_events(out)
        .into_iter()
        .filter(|e| e["event"] == "torque_off")
        .collect()
}

/// The drive simulator's wake-ups at least its threshold (300 µs) late within `[from, to]`
/// (monotonic ns): (when, how late in µs). The bench runs at SCHED_FIFO 95 on a CPU of its
/// own and never sleeps longer than 500 µs, so a stall of the machine over the window shows
/// here, and nothing of the product's makes one.
fn bench_late_within(summary: &serde_json::Value, from: u64, to: u64) -> Vec<(u64, f64)> {
    summary["drive_bus"]["late_wakes"]
        .as_array()
        .map(|a| {
            a.iter()
                .filter_map(|w| Some((w[0].as_u64()?, w[1].as_f64()?)))
                .filter(|(t, _)| (from..=to).contains(t))
                .collect()
        })
        .unwrap_or_default()
}

/// When the plant first reported a protective stop (its JointState's time), from the samples.
fn stop_time(out: &OutDir) -> Option<u64> {
    let t = out.ticks();
    (0..t.rows.len())
        .filter(|&r| t.u64(r, "parts") & 1 != 0)
        .find(|&r| t.u64(r, "stop_code") != 0)
        .map(|r| t.u64(r, "js_timestamp_ns"))
}

/// What the machine did over `[from, to]`, when it did something: the grounds of a retry.
/// Only what runs above every stage counts: the session's probes (SCHED_FIFO 99 on each CPU)
/// and the drive simulator (95, on its own CPU); a plant that overran is not evidence, since a
/// slow plant is exactly what a regression would look like.
fn machine_within(s: &serde_json::Value, from: u64, to: u64) -> Option<String> {
    let bench = bench_late_within(s, from, to);
    let probes = machine_stalls_within(s, from, to);
    (!bench.is_empty() || !probes.is_empty()).then(|| {
        let worst = bench.iter().map(|l| l.1).fold(0.0, f64::max);
        format!(
            "over the {:.1} ms that failed, the drive simulator woke >= 300 µs late {} time(s) (worst {worst:.0} µs), the probes saw the machine stall {probes:?} (cpu, at, µs)",
            (to - from) as f64 / 1e6,
            bench.len()
        )
    })
}

/// The drives' side caught late over `[from, to]`: the drive simulator's own late wake-ups,
/// or the probe on its CPU. (The probe on the plant's CPU is not asked: where the plant was
/// stopped, killed or starved, that is the fault.)
fn bench_side_late(s: &serde_json::Value, from: u64, to: u64) -> Option<String> {
    let bench = bench_late_within(s, from, to);
    let cpu: Vec<_> = machine_stalls_within(s, from, to)
        .into_iter()
        .filter(|st| st.0 == BENCH_CPU)
        .collect();
    (!(bench.is_empty() && cpu.is_empty())).then(|| {
        format!(
            "between the fault and the bound the drive simulator woke >= 300 µs late {} time(s): {bench:?}; its CPU stalled: {cpu:?}",
            bench.len()
        )
    })
}

/// A stop this long after the machine stalled may be the stall's: the drives' watchdog (15 ms)
/// and two periods; a run of lost feedback (5 periods) is within it.
const STOP_WINDOW_NS: u64 = DRIVE_WATCHDOG_NS + 2 * PERIOD_NS;

/// How long a lockstep master waits for a drive's feedback (the shipped master heartbeat).
const LOCKSTEP_FEEDBACK_WAIT_NS: u64 = 5_000_000;

/// The exchange in which a lockstep run first lost a drive's feedback: from the JointState
/// before it to the one it fed (their timestamps).
fn first_lost_feedback(out: &OutDir) -> Option<(u64, u64)> {
    let t = out.ticks();
    let rows: Vec<usize> = (0..t.rows.len())
        .filter(|&r| t.u64(r, "parts") & 1 != 0)
        .collect();
    rows.windows(2)
        .find(|w| t.u64(w[1], "lost_feedback") > t.u64(w[0], "lost_feedback"))
        .map(|w| {
            (
                t.u64(w[0], "js_timestamp_ns"),
                t.u64(w[1], "js_timestamp_ns"),
            )
        })
}

/// A lockstep run that lost a drive's feedback, excused only when the drives' side (the drive
/// simulator, or the probe on its CPU) was caught stalling in that exchange for most of the
/// wait: a drive that answers late on a calm machine is a regression, not noise.
fn lockstep_feedback_lost_to_the_machine(s: &serde_json::Value, out: &OutDir) -> Option<String> {
    let (from, to) = first_lost_feedback(out)?;
    let enough_us = (LOCKSTEP_FEEDBACK_WAIT_NS - PERIOD_NS) as f64 / 1e3;
    let reach = LOCKSTEP_FEEDBACK_WAIT_NS * 4;
    let overlaps =
        |at: u64, late_us: f64| late_us >= enough_us && at + (late_us * 1e3) as u64 >= from;
    let bench: Vec<_> = bench_late_within(s, from.saturating_sub(reach), to)
        .into_iter()
        .filter(|&(at, l)| overlaps(at, l))
        .collect();
    let cpu: Vec<_> = machine_stalls_within(s, from, to)
        .into_iter()
        .filter(|&(c, at, l)| c == BENCH_CPU && overlaps(at, l))
        .collect();
    (!(bench.is_empty() && cpu.is_empty())).then(|| {
        format!(
            "a drive's feedback was lost in the exchange over [{from}, {to}] ns, while the drive simulator woke late by >= {enough_us:.0} µs {bench:?} or its CPU stalled {cpu:?}"
        )
    })
}

/// Runs a session through the drives until it does not end `unexpected`ly, retrying only
/// where the machine was caught stalling in the window before the plant's stop (at most
/// [`MAX_ATTEMPTS`], each printed). The last attempt's result is returned as it is.
fn run_judged(
    tag: &str,
    args: &[&str],
    unexpected: impl Fn(&Output, &serde_json::Value, &OutDir) -> bool,
) -> (Output, OutDir, Prefix) {
    run_judged_or(tag, args, unexpected, |_, _| None)
}

/// [`run_judged`], with one more excuse the caller measures (`also`: `Some(why)` to retry).
fn run_judged_or(
    tag: &str,
    args: &[&str],
    unexpected: impl Fn(&Output, &serde_json::Value, &OutDir) -> bool,
    also: impl Fn(&serde_json::Value, &OutDir) -> Option<String>,
) -> (Output, OutDir, Prefix) {
    let mut attempt = 0;
    loop {
        let prefix = Prefix::new(&format!("{tag}{attempt}"));
        let out = OutDir::new(&format!("{tag}{attempt}"));
        let o = run(cia402_cmd(&prefix, &out, args));
        let s = out.summary();
        let excuse = match (unexpected(&o, &s, &out), stop_time(&out)) {
            (true, Some(t)) => machine_within(&s, t.saturating_sub(STOP_WINDOW_NS), t)
                .or_else(|| lockstep_stage_starved(&s)),
            (true, None) => None,
            (false, _) => also(&s, &out),
        };
        match excuse {
            Some(why) if attempt + 1 < MAX_ATTEMPTS => {
                note_retry(&format!("cia402 {tag}"), &why);
                attempt += 1;
            }
            _ => return (o, out, prefix),
        }
    }
}

fn nothing_left(prefix: &Prefix, out: &OutDir, ctx: &str) {
    assert_eq!(
        pids_with(&[&prefix.0]),
        Vec::<i32>::new(),
        "stage processes left: {ctx}"
    );
    let bench = out.0.join("drive-sim");
    assert_eq!(
        pids_with(&["rehab-drive-sim", bench.to_str().unwrap()]),
        Vec::<i32>::new(),
        "drive simulator left: {ctx}"
    );
    assert_eq!(
        prefix.shm_files(),
        Vec::<String>::new(),
        "shared memory left: {ctx}"
    );
}

fn last(t: &Csv, col: &str) -> u64 {
    (0..t.rows.len())
        .rev()
        .find(|&r| t.u64(r, "parts") & 1 != 0)
        .map_or(0, |r| t.u64(r, col))
}

/// A real-time session through the CiA 402 path and the same on the simulated driver, in the
/// same run: both finish within the platform's noise; the drives boot, enable and end
/// disabled; the metrics agree within the stated tolerance (the drives' quantization and the
/// bus's latency are what they cost, printed).
#[test]
fn a_session_through_cia402_runs_end_to_end_and_tracks_the_simulated_driver() {
    let _one_at_a_time = realtime_lock();
    // Finished, but past the ceiling on missed ticks: retried only when the machine's stalls,
    // as the probes caught them on the loop's CPU, explain all but 2 % of the periods.
    let machine_missed = |s: &serde_json::Value, out: &OutDir| {
        let m = MissedTicks::of(out, s);
        (m.fraction() > MISSED_CEILING && m.own_fraction() <= 0.02)
            .then(|| format!("the misses above the ceiling are the machine's: {m:?}"))
    };
    let (o, out, prefix) = run_judged_or(
        "c4e",
        &["--seconds", "5"],
        |o, _, _| !o.status.success(),
        machine_missed,
    );
    assert!(o.status.success(), "{}\n{}", stdout(&o), stderr(&o));
    nothing_left(&prefix, &out, "after a clean session");
    let base = OutDir::new("c4b");
    let b = run(launch_cmd(
        &session("case1"),
        &Prefix::new("c4b"),
        &base,
        &["--seconds", "5", "--no-telemetry"],
    ));
    println!("cia402\n{}\nsimulated\n{}", stdout(&o), stdout(&b));
    assert!(b.status.success(), "{}", stderr(&b));
    let (s, b) = (out.summary(), base.summary());
    // The lifecycle, from the drives' side: boot-up, walked to operation enabled, disabled at
    // the end; no torque off on their own.
    let ev = drive_events(&out);
    for node in [1, 2] {
        let states: Vec<&str> = ev
            .iter()
            .filter(|e| e["node"] == node && e["event"] == "state")
            .filter_map(|e| e["to"].as_str())
            .collect();
        assert!(
            ev.iter().any(|e| e["node"] == node && e["event"] == "boot"),
            "node {node} booted: {ev:?}"
        );
        let enabled = states
            .iter()
            .position(|s| *s == "operation enabled")
            .unwrap_or_else(|| panic!("node {node} enabled: {states:?}"));
        assert_eq!(
            &states[enabled - 2..enabled],
            ["ready to switch on", "switched on"],
            "node {node}: the walk up"
        );
        assert_eq!(
            states.last(),
            Some(&"switch on disabled"),
            "node {node} disabled at the end: {states:?}"
        );
    }
    assert!(
        torque_offs(&out).is_empty(),
        "no watchdog fired in a clean session: {ev:?}"
    );
    // The bus: SYNC at 1 kHz for 5 s, its load in the cycle as the wire model counts it (the
    // bits per SYNC at the rate: the bring-up and the stalls do not dilute it).
    let bus = &s["drive_bus"];
    let bits_per_sync = bus["bits"].as_f64().unwrap() / bus["syncs"].as_f64().unwrap();
    let load = bits_per_sync * 1e9 / PERIOD_NS as f64 / bus["bitrate_bps"].as_f64().unwrap();
    assert!((0.45..0.65).contains(&load), "bus load {load}: {bus}");
    assert!(bus["syncs"].as_u64().unwrap() >= 5000, "{bus}");
    // Missed ticks under a fixed ceiling, whatever the machine did: the exchange on the bus
    // takes half of each period, so a stolen slice of the CPU costs more ticks here than with
    // the simulated driver (4.9–12.3 % on this VM at 3–12 % steal, measured 2026-12-17); a
    // regression of the exchange (every cycle waiting out its timeout) misses most of them.
    let missed = s["timing"]["missed_fraction"].as_f64().unwrap();
    assert!(
        missed <= MISSED_CEILING,
        "missed {:.2} % of ticks (ceiling {:.0} %)",
        100.0 * missed,
        100.0 * MISSED_CEILING
    );
    // The tracking: the same session within the tolerance the README states. (The control
    // torque's SAE is not compared in real time: the drives' torque step, 0.0125 N·m, is of
    // the size of this session's torques, and every held tick adds to it; the lockstep test
    // compares the motion tick by tick.)
    let m = |r: &serde_json::Value, k: &str| r["metrics"][k]["sae"].as_f64().unwrap_or(f64::NAN);
    let (c, d) = (
        m(&s, "endpoint_error_desired"),
        m(&b, "endpoint_error_desired"),
    );
    let rel = (c - d).abs() / d.abs().max(1e-12);
    println!(
        "end-point error: cia402 {c:.6}, simulated {d:.6}: {:.1} % apart (tolerance 25 %)",
        100.0 * rel
    );
    assert!(rel <= 0.25, "end-point error: cia402 {c} vs simulated {d}");
    // What the bus costs: the JointState goes out after the exchange (RPDOs, SYNC, TPDOs).
    let lag = |o: &OutDir| {
        let t = o.ticks();
        let ts: Vec<u64> = (0..t.rows.len())
            .filter(|&r| t.u64(r, "parts") & 1 != 0)
            .map(|r| t.u64(r, "js_timestamp_ns"))
            .collect();
        let mut phase: Vec<u64> = ts.iter().map(|x| (x - ts[0]) % PERIOD_NS).collect();
        phase.sort_unstable();
        phase[phase.len() / 2]
    };
    println!("the exchange on the bus delays each JointState by {:.0} µs (median phase; simulated driver: {:.0} µs)", lag(&out) as f64 / 1e3, lag(&base) as f64 / 1e3);
}

fn ticks_without_timing(out: &OutDir) -> Vec<Vec<String>> {
    let t = out.ticks();
    let keep: Vec<usize> = t
        .header
        .iter()
        .enumerate()
        .filter(|(_, h)| !rehab_common::samples::TickRow::is_timing_field(h))
        .map(|(i, _)| i)
        .collect();
    t.rows
        .iter()
        .map(|r| keep.iter().map(|&i| r[i].clone()).collect())
        .collect()
}

/// Two lockstep runs through the drives are bit-identical (every field but the clocks'), and
/// differ from the simulated driver only by the drives' quantization.
#[test]
fn two_lockstep_runs_through_cia402_are_bit_identical() {
    let _one_at_a_time = realtime_lock();
    let runs: Vec<OutDir> = (0..2)
        .map(|k| {
            // Bit-identity holds while no frame is lost: a drive's feedback later than the
            // lockstep wait is held, as in real time, and the run is retried only for the
            // drives' side caught stalling in that exchange.
            let (o, out, _) = run_judged_or(
                &format!("c4l{k}"),
                &["--mode", "lockstep", "--seconds", "3"],
                |o, _, _| !o.status.success(),
                lockstep_feedback_lost_to_the_machine,
            );
            assert!(o.status.success(), "{}\n{}", stdout(&o), stderr(&o));
            assert_eq!(
                last(&out.ticks(), "lost_feedback"),
                0,
                "a lockstep run through the drives lost feedback on a machine not caught stalling"
            );
            out
        })
        .collect();
    let (a, b) = (
        ticks_without_timing(&runs[0]),
        ticks_without_timing(&runs[1]),
    );
    assert_eq!(a.len(), b.len());
    assert!(a.len() >= 3000, "{} ticks", a.len());
    for (k, (x, y)) in a.iter().zip(&b).enumerate() {
        assert_eq!(x, y, "tick {k} differs between two lockstep runs");
    }
    // The simulated driver's run: once more (at most three) only for the machine caught in the
    // window before a stop, by the probes or by the kernel's account of a starved stage.
    let (o, sim, _prefix) = with_attempts(
        "cia402 lockstep on the simulated driver",
        3,
        |n| {
            let (prefix, sim) = (
                Prefix::new(&format!("c4ls{n}")),
                OutDir::new(&format!("c4ls{n}")),
            );
            let args = ["--mode", "lockstep", "--seconds", "3", "--no-telemetry"];
            (
                run(launch_cmd(&session("case1"), &prefix, &sim, &args)),
                sim,
                prefix,
            )
        },
        |(o, sim, _)| machine_stopped(o, sim),
    );
    assert!(o.status.success(), "{}\n{}", sim.summary(), stderr(&o));
    let (c, s) = (runs[0].ticks(), sim.ticks());
    let worst = (0..3000)
        .map(|r| {
            (c.f64(r, "theta1") - s.f64(r, "theta1"))
                .abs()
                .max((c.f64(r, "theta2") - s.f64(r, "theta2")).abs())
        })
        .fold(0.0, f64::max);
    let swing = (0..3000)
        .map(|r| (s.f64(r, "theta1") - s.f64(0, "theta1")).abs())
        .fold(0.0, f64::max);
    println!("lockstep: the drives' quantization moves θ by at most {worst:.2e} rad over 3 s (the arm swings {swing:.3} rad)");
    assert!(
        swing > 0.05 && worst < 0.01 * swing && worst > 0.0,
        "worst {worst}, swing {swing}"
    );
}

/// The plant killed or stopped mid-session: the drives take the torque off on their own
/// within the heartbeat-consumer time + one period of the fault, by their log; the supervisor
/// names the plant; nothing hangs or is left.
fn plant_gone(tag: &str, signal: i32, words: &str) {
    let _one_at_a_time = realtime_lock();
    let mut attempt = 0;
    loop {
        let prefix = Prefix::new(&format!("{tag}{attempt}"));
        let out = OutDir::new(&format!("{tag}{attempt}"));
        let mut cmd = cia402_cmd(&prefix, &out, &["--seconds", "4"]);
        cmd.env("RUST_LOG", "info");
        let mut launched = Running::start(cmd);
        launched.wait_active();
        // The fault 0.8 s into the session (its time, not a synchronisation).
        std::thread::sleep(Duration::from_millis(800));
        let Some(&plant) = pids_with(&["rehab-plant", &prefix.0]).first() else {
            // Stopped before the fault: only the machine, caught before the stop, excuses it.
            launched.wait(Duration::from_secs(10));
            let s = out.summary();
            let why = stop_time(&out)
                .and_then(|t| machine_within(&s, t.saturating_sub(STOP_WINDOW_NS), t));
            match why {
                Some(why) if attempt + 1 < MAX_ATTEMPTS => {
                    note_retry(
                        &format!("cia402 plant {words}, stopped before the fault"),
                        &why,
                    );
                    attempt += 1;
                    continue;
                }
                _ => panic!(
                    "the plant is gone before the fault:\n{s}\n{}",
                    launched.log()
                ),
            }
        };
        let at = rehab_ipc::now_ns();
        kill(plant, signal);
        let code = launched.wait(Duration::from_secs(10));
        let log = launched.log();
        let s = out.summary();
        let offs = torque_offs(&out);
        let late: Vec<u64> = offs
            .iter()
            .map(|e| e["t_ns"].as_u64().unwrap().saturating_sub(at))
            .collect();
        let ctx = format!("{words}: torque off {late:?} ns after the fault: {offs:?}\n{s}\n{log}");
        let in_time = offs.len() == 2 && late.iter().all(|&l| l <= DRIVE_WATCHDOG_NS + PERIOD_NS);
        // Only the drives' side may excuse a miss, and only by a late wake-up between the
        // fault and the bound: the fault stops the plant, and the stall a stopped plant shows
        // is the fault's, not the machine's.
        // (A drive simulator that woke late may find both watchdogs expired and fire the
        // RPDO's first: the heartbeat's cause is checked with the time.)
        let window = (at, at + DRIVE_WATCHDOG_NS + PERIOD_NS);
        let by_heartbeat = offs.iter().all(|e| e["cause"] == "master heartbeat lost");
        if let (false, true, Some(why)) = (
            in_time && by_heartbeat,
            attempt + 1 < MAX_ATTEMPTS,
            bench_side_late(&s, window.0, window.1),
        ) {
            note_retry(&format!("cia402 plant {words}"), &why);
            attempt += 1;
            continue;
        }
        assert!(in_time, "{ctx}");
        for e in &offs {
            assert_eq!(e["cause"], "master heartbeat lost", "{ctx}");
            assert_eq!(e["code"], 0x8130, "{ctx}");
        }
        println!("{words}: the drives took the torque off {:.2} / {:.2} ms after the fault (bound {} ms)", late[0] as f64 / 1e6, late[1] as f64 / 1e6, (DRIVE_WATCHDOG_NS + PERIOD_NS) / 1_000_000);
        assert_eq!(code, Some(3), "{ctx}");
        assert_eq!(s["culprit"], "plant", "{ctx}");
        assert!(
            s["failure"].as_str().unwrap_or_default().contains(words),
            "{ctx}"
        );
        nothing_left(&prefix, &out, &ctx);
        return;
    }
}

#[test]
fn sigkill_of_the_plant_and_the_drives_take_the_torque_off_on_their_own() {
    plant_gone("c4k", libc::SIGKILL, "killed by signal 9");
}

#[test]
fn sigstop_of_the_plant_and_the_drives_take_the_torque_off_on_their_own() {
    plant_gone("c4s", libc::SIGSTOP, "plant` is hung");
}

/// The plant starved on its core by a SCHED_FIFO spinner above its priority (99 over its 90,
/// on CPU 1, for 200 ms): the drives, on their own CPU, take the torque off within the
/// heartbeat-consumer time + one period of the spin's start; the session ends stopped.
#[test]
fn a_plant_starved_by_a_fifo_spinner_and_the_drives_take_the_torque_off() {
    let _one_at_a_time = realtime_lock();
    let mut attempt = 0;
    let (prefix, out, code, offs, late, s, ctx) = loop {
        let prefix = Prefix::new(&format!("c4f{attempt}"));
        let out = OutDir::new(&format!("c4f{attempt}"));
        let mut launched = Running::start(cia402_cmd(&prefix, &out, &["--seconds", "4"]));
        launched.wait_active();
        // The fault 0.8 s into the session (its time, not a synchronisation).
        std::thread::sleep(Duration::from_millis(800));
        // The spinner's priority is checked from /proc once it runs: a refused SCHED_FIFO
        // would starve nothing and prove nothing.
        let spinner = std::thread::spawn(|| {
            let at = rehab_ipc::now_ns();
            (spin_at_fifo(1, 99, Duration::from_millis(200)), at)
        });
        let (spun, at) = spinner.join().unwrap();
        spun.unwrap_or_else(|e| panic!("the spinner did not run as asked: {e}"));
        let code = launched.wait(Duration::from_secs(10));
        let log = launched.log();
        let offs = torque_offs(&out);
        let late: Vec<u64> = offs
            .iter()
            .map(|e| e["t_ns"].as_u64().unwrap().saturating_sub(at))
            .collect();
        let s = out.summary();
        let ctx = format!("torque off {late:?} ns after the spin began: {offs:?}\n{s}\n{log}");
        let in_time = offs.len() == 2 && late.iter().all(|&l| l <= DRIVE_WATCHDOG_NS + PERIOD_NS);
        // A miss is excused only by the drives' side caught late between the spin's start
        // and the bound, or by the machine stopping the session before the spin: the spinner
        // on CPU 1 is the fault, and what it starves there is its doing.
        let before_spin = stop_time(&out).filter(|&t| t < at);
        let why = match (in_time, before_spin) {
            (true, _) => None,
            (false, Some(t)) => machine_within(&s, t.saturating_sub(STOP_WINDOW_NS), t),
            (false, None) => bench_side_late(&s, at, at + DRIVE_WATCHDOG_NS + PERIOD_NS),
        };
        match why {
            Some(why) if attempt + 1 < MAX_ATTEMPTS => {
                note_retry("cia402 plant starved by a spinner", &why);
                attempt += 1;
            }
            _ => break (prefix, out, code, offs, late, s, ctx),
        }
    };
    assert_eq!(offs.len(), 2, "{ctx}");
    assert!(
        late.iter().all(|&l| l <= DRIVE_WATCHDOG_NS + PERIOD_NS),
        "{ctx}"
    );
    println!(
        "starved plant: the drives took the torque off {:.2} / {:.2} ms after the spin began",
        late[0] as f64 / 1e6,
        late[1] as f64 / 1e6
    );
    assert_ne!(
        code,
        Some(0),
        "the session cannot have finished normally: {ctx}"
    );
    assert_ne!(s["outcome"], "finished", "{ctx}");
    nothing_left(&prefix, &out, &ctx);
}

/// A drive fault mid-session (over-current on node 2 at its 1500th SYNC): EMCY, and a
/// protective stop naming joint 2, node 2 and the code.
#[test]
fn a_drive_fault_mid_session_is_a_protective_stop_naming_joint_node_and_code() {
    // The stop follows the drive's fault (its EMCY) within a few periods, by the drive's log
    // and the plant's samples (one clock).
    const REACTION_NS: i64 = 3 * PERIOD_NS as i64;
    let reaction = |out: &OutDir| {
        let fault_at = drive_events(out)
            .iter()
            .find(|e| e["event"] == "fault")
            .and_then(|e| e["t_ns"].as_u64())?;
        Some(stop_time(out)? as i64 - fault_at as i64)
    };
    let _one_at_a_time = realtime_lock();
    const WORDS: &str = "drive fault on joint 2 (node 2): error code 0x2310";
    let (o, out, prefix) = run_judged(
        "c4d",
        &[
            "--seconds",
            "3",
            "--drive-sim-arg=--drive-fault=2:over-current@1500",
        ],
        |_, s, out| {
            s["plant_stop"]["reason"] != WORDS || reaction(out).is_none_or(|r| r > REACTION_NS)
        },
    );
    let s = out.summary();
    let ctx = format!("{s}\n{}", stderr(&o));
    assert_eq!(s["outcome"], "protective_stop", "{ctx}");
    let reason = s["plant_stop"]["reason"].as_str().unwrap_or_default();
    assert_eq!(reason, WORDS, "{ctx}");
    assert!(stderr(&o).contains("EMCY 0x2310 (over-current)"), "{ctx}");
    let r = reaction(&out).unwrap_or_else(|| panic!("no drive fault logged, or no stop: {ctx}"));
    println!(
        "the plant stopped {:.2} ms after the drive's fault",
        r as f64 / 1e6
    );
    assert!(
        (0..=REACTION_NS).contains(&r),
        "stopped {r} ns after the fault: {ctx}"
    );
    // At the drive's 1500th SYNC: the plant's tick then, less the SYNCs before the start.
    let stop_tick = s["plant_stop"]["tick"].as_u64().unwrap();
    assert!(
        (1400..=1500).contains(&stop_tick),
        "stopped at tick {stop_tick}: {ctx}"
    );
    nothing_left(&prefix, &out, &ctx);
}

/// Drives that cannot be brought up start nothing, each with an error naming the node and
/// what was found.
#[test]
fn drives_that_cannot_be_brought_up_start_nothing_and_are_named() {
    let _one_at_a_time = realtime_lock();
    for (k, (fault, words)) in [
        ("2:never-enables", "node 2 did not reach operation enabled within 200 ms after controlword 0x000F: stuck at statusword 0x0233 (switched on)"),
        ("1:silent", "node 1 did not boot within 2000 ms (no boot-up message 0x701)"),
        ("1:device-type=0x00020191", "node 1 is not a CiA 402 drive: device type 0x1000 = 0x00020191"),
        ("2:sdo-abort=0x6060", "node 2: SDO write of 0x6060:00 aborted by the drive: 0x06090030 (value range of parameter exceeded)"),
        ("1:refuses-watchdog", "node 1 refused its heartbeat consumer 0x1016:01 (the drive's watchdog)"),
    ]
    .into_iter()
    .enumerate()
    {
        let prefix = Prefix::new(&format!("c4u{k}"));
        let out = OutDir::new(&format!("c4u{k}"));
        let arg = format!("--drive-sim-arg=--drive-fault={fault}");
        let o: Output = run(cia402_cmd(&prefix, &out, &["--seconds", "2", &arg]));
        let err = stderr(&o);
        let s = out.summary();
        let ctx = format!("{fault}: {s}\n{err}");
        assert!(!o.status.success(), "{ctx}");
        assert!(err.contains(words), "the error names it ({words:?}): {ctx}");
        assert_eq!(s["metrics"]["ticks"].as_u64().unwrap_or(0), 0, "no tick ran: {ctx}");
        assert!(!drive_events(&out).iter().any(|e| e["to"] == "operation enabled" && fault.starts_with("1:")), "nothing enabled: {ctx}");
        nothing_left(&prefix, &out, &ctx);
    }
}

/// Bus faults: one position frame lost is held and counted and the session goes on; a run
/// of them is a protective stop naming the joint; corrupted, unknown and malformed frames are
/// counted, never trusted.
#[test]
fn bus_faults_are_held_counted_or_stop_and_never_trusted() {
    const FEEDBACK_2_LOST: &str =
        "feedback of joint 2 (node 2) lost: a run of its position frames did not come";
    let _one_at_a_time = realtime_lock();
    let launch = |tag: &str, arg: &str| {
        let expected_stop = arg.contains(":8");
        let (o, out, prefix) = run_judged(
            tag,
            &[
                "--seconds",
                "2",
                "--mode",
                "lockstep",
                &format!("--drive-sim-arg={arg}"),
            ],
            |o, s, _| match expected_stop {
                true => s["plant_stop"]["reason"] != FEEDBACK_2_LOST,
                false => !o.status.success(),
            },
        );
        let ctx = format!("{arg}: {}\n{}", out.summary(), stderr(&o));
        nothing_left(&prefix, &out, &ctx);
        (o, out, ctx)
    };
    // One TPDO1 of node 1 lost: the last reading held, counted; the session finishes.
    let (o, out, ctx) = launch("c4b1", "--bus-fault=181:drop:1000:1");
    assert!(o.status.success(), "{ctx}");
    assert_eq!(out.summary()["drive_bus"]["dropped"], 1, "{ctx}");
    let t = out.ticks();
    assert!(
        last(&t, "lost_feedback") >= 1,
        "the lost frame counted: {ctx}"
    );
    // A run of 8 of node 2's: a protective stop, joint 2 named.
    let (_, out, ctx) = launch("c4b2", "--bus-fault=182:drop:1000:8");
    assert_eq!(
        out.summary()["plant_stop"]["reason"],
        FEEDBACK_2_LOST,
        "{ctx}"
    );
    // Corrupted: the CRC fails at the master, the frame is counted and not used.
    let (o, out, ctx) = launch("c4b3", "--bus-fault=181:corrupt:1000:2");
    assert!(o.status.success(), "{ctx}");
    let t = out.ticks();
    assert!(
        last(&t, "bad_frames") >= 2 && last(&t, "lost_feedback") >= 2,
        "{ctx}"
    );
    // A foreign station's unknown id and a TPDO1 of the wrong length: counted, never used.
    let (o, out, ctx) = launch("c4b4", "--bus-inject=1F0#0011@1000");
    assert!(o.status.success(), "{ctx}");
    // (A TPDO that came after its cycle counts as not used too, once it was counted lost:
    // the machine may make some late.)
    let used_none = |t: &Csv| {
        let (bad, lost) = (last(t, "bad_frames"), last(t, "lost_feedback"));
        (1..=1 + lost).contains(&bad)
    };
    assert!(used_none(&out.ticks()), "{ctx}");
    let (o, out, ctx) = launch("c4b5", "--bus-inject=181#00@1200");
    assert!(o.status.success(), "{ctx}");
    assert!(used_none(&out.ticks()), "{ctx}");
}

/// A bus that plays a candump log back to the master in step with it: each frame the master
/// sends moves the log past its own copy there, and releases what the drives answered up to
/// the master's next frame (heartbeats, sent by the clock, are left out both ways).
struct Replay {
    log: Vec<CanFrame>,
    cursor: usize,
    pending: std::collections::VecDeque<CanFrame>,
}

fn from_master(id: u16) -> bool {
    id == 0x000 || id == 0x080 || (0x200..0x280).contains(&id) || (0x600..0x680).contains(&id)
}

impl CanBus for Replay {
    fn send(&mut self, f: &CanFrame) -> Result<(), BusError> {
        if f.id() == 0x77F {
            return Ok(());
        }
        let Some(at) = (self.cursor..self.log.len()).find(|&i| from_master(self.log[i].id()))
        else {
            self.cursor = self.log.len();
            return Ok(());
        };
        self.cursor = at + 1;
        while let Some(next) = self.log.get(self.cursor).filter(|n| !from_master(n.id())) {
            if next.id() != 0x77F {
                self.pending.push_back(*next);
            }
            self.cursor += 1;
        }
        Ok(())
    }
    fn recv(&mut self, _t: Duration) -> Result<Option<CanFrame>, BusError> {
        Ok(self.pending.pop_front())
    }
}

/// The bus log is candump's format, and a replay of it drives the master's decoder through
/// the whole lifecycle: it reads back every position the plant published.
#[test]
fn the_candump_log_replays_through_the_masters_decoder() {
    let _one_at_a_time = realtime_lock();
    let (o, out, prefix) = run_judged(
        "c4r",
        &["--seconds", "1", "--mode", "lockstep"],
        |o, _, _| !o.status.success(),
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let log = out.0.join("drive-sim/can0.log");
    let text = std::fs::read_to_string(&log).unwrap();
    let first = text.lines().next().unwrap();
    assert!(
        first.starts_with('(') && first.ends_with(" can0 701#00"),
        "{first}"
    );
    let frames: Vec<CanFrame> =
        read_log(std::io::BufReader::new(std::fs::File::open(&log).unwrap()))
            .unwrap_or_else(|(line, e)| panic!("{}: line {line}: {e}", log.display()))
            .into_iter()
            .map(|(_, f)| f)
            .collect();
    let cfg = SessionConfig::load(&session("case1"))
        .unwrap()
        .with_robot_pc_file(&robot_pc())
        .unwrap();
    let Some(c) = cfg.robot_pc.driver.cia402() else {
        panic!("not cia402")
    };
    let drives = c
        .joints
        .iter()
        .map(rehab_drivers::cia402::drive_settings)
        .collect();
    let settings = rehab_drivers::cia402::master_settings(c, cfg.control_period_s);
    let mut master = Master::new(
        Replay {
            log: frames,
            cursor: 0,
            pending: Default::default(),
        },
        settings,
        drives,
    );
    master.configure().unwrap();
    master.activate().unwrap();
    let scale = rehab_drivers::cia402::scaling(&c.joints[0]);
    let mut decoded = vec![scale.rad(master.feedback(0).position_counts)];
    while master.exchange(&[0, 0], false).is_ok() {
        let f = master.feedback(0);
        if f.fresh {
            decoded.push(scale.rad(f.position_counts));
        }
    }
    let t = out.ticks();
    let published: Vec<f64> = (0..t.rows.len())
        .filter(|&r| t.u64(r, "parts") & 1 != 0)
        .map(|r| t.f64(r, "theta1"))
        .collect();
    let distinct = |v: &[f64]| {
        let mut d: Vec<f64> = v.to_vec();
        d.dedup_by(|a, b| a.to_bits() == b.to_bits());
        d
    };
    let (decoded, published) = (distinct(&decoded), distinct(&published));
    assert!(published.len() > 500, "{} distinct angles", published.len());
    // Every angle the plant published, in order, is what the replayed log decodes to.
    let at = decoded
        .iter()
        .position(|x| x.to_bits() == published[0].to_bits())
        .expect("the first angle in the replay");
    assert_eq!(
        &decoded[at..at + published.len()],
        &published[..],
        "the replay decodes the session's angles"
    );
    nothing_left(&prefix, &out, "replay");
}

/// The shipped bench-top config validates, and the config rejects a drive watchdog longer than
/// the hold time, naming file, field and rule.
#[test]
fn the_config_rejects_a_drive_watchdog_longer_than_the_hold_time() {
    let dir = OutDir::new("c4c");
    std::fs::create_dir_all(&dir.0).unwrap();
    let text = std::fs::read_to_string(robot_pc())
        .unwrap()
        .replace("drive_watchdog_ms = 15", "drive_watchdog_ms = 25");
    let bad = dir.0.join("robot_pc.toml");
    std::fs::write(&bad, text).unwrap();
    std::fs::copy(
        config_dir().join("zenoh/robot-peer.json5"),
        dir.0.join("robot-peer.json5"),
    )
    .ok();
    let e = SessionConfig::load(&session("case1"))
        .unwrap()
        .with_robot_pc_file(&bad)
        .unwrap_err();
    assert_eq!(e.field, "driver.cia402.drive_watchdog_ms", "{e}");
    assert!(e.rule.contains("hold time (20 ms)"), "{e}");
    assert!(e.to_string().starts_with(&bad.display().to_string()), "{e}");
}
