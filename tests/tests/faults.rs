//! The fault matrix: whatever a stage does (dies, stops, spins, hangs, exits or lies), the
//! plant stops, the supervisor names the stage and the fault, `rehab launch` exits with its
//! documented code within 1.5 s, and nothing is left behind. Real processes on the shipped
//! placement (`config/robot_pc.toml`: the three stages on CPU 1, the plant at SCHED_FIFO 90
//! above the others at 80); the faults are injected by the stages themselves from tick 500 on
//! (`--inject-fault`, `rehab_common::faults`), or sent by the test to the supervisor.

use std::time::{Duration, Instant};

use rehab_tests::*;

/// The tick the stage starts misbehaving at (0.5 s into the session).
const FAULT_TICK: u64 = 500;
const PERIOD_NS: u64 = 1_000_000;
const DAMPING: f64 = 0.5;
const TORQUE_LIMIT: [f64; 2] = [10.0, 5.0];

/// How the plant must have stopped.
#[derive(Clone, Copy, Debug)]
enum Expect {
    /// A bad sample: the plant stops within 2 periods of it; exit code 4.
    BadSample(&'static str),
    /// The stage went silent (or died): the plant stops within the hold time + 2 periods of the
    /// last good command; exit code 3.
    Silent(&'static str),
}

struct Faulted {
    summary: serde_json::Value,
    ticks: Csv,
    code: Option<i32>,
    exited_at_ns: u64,
    stderr: String,
}

/// A session with a fault from [`FAULT_TICK`]; run again (noted, at most three attempts) if it
/// stopped before the fault and the probes caught the machine stalling for it (the fault
/// cannot buy this retry: it had not happened).
fn launch_with(tag: &str, fault: &str) -> (Faulted, Prefix) {
    with_attempts(
        &format!("faults {fault}"),
        3,
        |n| launch_once(&format!("{tag}{}", "r".repeat(n)), fault),
        |(f, _)| {
            let early = f.summary["plant_stop"]["tick"]
                .as_u64()
                .is_some_and(|t| t < FAULT_TICK);
            early
                .then(|| unexpected_stop_explained(&f.summary))
                .flatten()
        },
    )
}

/// A session with the fault `plan` that stopped in its bound, or the last of at most five
/// attempts (as in the CiA 402 cells): one more, visibly, each time the probes saw the machine
/// stall the loop's CPU in the window that failed, for at least the overshoot (the machine,
/// not the product, missed the deadline).
fn launch_in_time(tag: &str, plan: &str, expect: Expect) -> (Faulted, Prefix) {
    with_attempts(
        &format!("faults {plan}"),
        5,
        |n| launch_with(&format!("{tag}{n}"), plan),
        |(f, _)| {
            let why = stopped_in_time(f, expect).err()?;
            if spins(plan) {
                return None;
            }
            let caught = machine_caught(f, expect)?;
            Some(format!("{why}; {caught}"))
        },
    )
}

/// Whether the fault of `plan` (`stage=fault@tick`) is a spin. A process spinning at
/// SCHED_FIFO can make the kernel throttle the real-time class on its CPU, the probes with
/// it: a stall seen once the spin began may be the fault's own doing, and buys no retry.
fn spins(plan: &str) -> bool {
    plan.split(['=', '@']).nth(1) == Some("spin")
}

fn launch_once(tag: &str, fault: &str) -> (Faulted, Prefix) {
    let prefix = Prefix::new(tag);
    let out = OutDir::new(tag);
    let mut cmd = launch_cmd(
        &session("case1"),
        &prefix,
        &out,
        &[
            "--seconds",
            "1.5",
            "--no-telemetry",
            "--inject-fault",
            fault,
        ],
    );
    cmd.env("RUST_LOG", "warn");
    let o = wait_output(spawn(cmd), Duration::from_secs(20));
    let exited_at_ns = rehab_ipc::now_ns();
    let f = Faulted {
        summary: out.summary(),
        ticks: out.ticks(),
        code: o.status.code(),
        exited_at_ns,
        stderr: stderr(&o),
    };
    (f, prefix)
}

/// When the first command for a tick at or after `tick` was sent.
fn first_command_sent_from(t: &Csv, tick: u64) -> Option<u64> {
    (0..t.rows.len())
        .filter(|&r| t.u64(r, "parts") & 4 != 0 && t.u64(r, "tick") >= tick)
        .map(|r| t.u64(r, "cmd_timestamp_ns"))
        .min()
}

/// `rehab launch` out within 1.5 s of the tick `fault_tick`'s JointState, and no process and
/// no shared memory of its prefix left.
fn exited_in_time_leaving_nothing(f: &Faulted, prefix: &Prefix, fault_tick: u64, ctx: &str) {
    let t = &f.ticks;
    let fault_at = t.u64(row_of(t, fault_tick).unwrap(), "js_timestamp_ns");
    let exit_after = f.exited_at_ns.saturating_sub(fault_at);
    assert!(
        exit_after <= 1_500_000_000,
        "`rehab launch` exited {} ms after the fault: {ctx}",
        exit_after / 1_000_000
    );
    assert_eq!(
        pids_with(&[&prefix.0]),
        Vec::<i32>::new(),
        "processes left: {ctx}"
    );
    assert_eq!(
        prefix.shm_files(),
        Vec::<String>::new(),
        "shared memory left"
    );
}

fn row_of(ticks: &Csv, tick: u64) -> Option<usize> {
    (0..ticks.rows.len()).find(|&r| ticks.u64(r, "tick") == tick)
}

/// Whether the plant stopped within its bound: 2 periods of the bad sample, or the hold time
/// + 2 periods of the last good command. A stop before its reference is not in time either.
fn stopped_in_time(f: &Faulted, expect: Expect) -> Result<(), String> {
    let stop = &f.summary["plant_stop"];
    let stop_tick = stop["tick"].as_u64().ok_or("the plant reported no stop")?;
    let stop_ns = stop["timestamp_ns"].as_u64().ok_or("no stop time")?;
    if stop_tick < FAULT_TICK {
        return Err(format!("stopped at tick {stop_tick}, before the fault"));
    }
    let (bound, what) = match expect {
        Expect::BadSample(_) => (2 * PERIOD_NS, "the bad sample was sent"),
        Expect::Silent(_) => (HOLD_NS + 2 * PERIOD_NS, "the last good command"),
    };
    let from = reference_ns(&f.ticks, expect).ok_or(format!("no time for {what}"))?;
    match stop_ns.checked_sub(from) {
        Some(after) if after <= bound => Ok(()),
        Some(after) => Err(format!(
            "stopped {} ms after {what} (tick {stop_tick}; bound {} ms)",
            after as f64 / 1e6,
            bound as f64 / 1e6
        )),
        None => Err(format!(
            "stopped {} ms before {what} (tick {stop_tick})",
            (from - stop_ns) as f64 / 1e6
        )),
    }
}

/// The machine caught stalling in the window that failed: between the reference the bound is
/// counted from (the bad sample sent, or the last good command) and the plant's stop, by the
/// session's probes (SCHED_FIFO 99 on every CPU, above every stage: a spinning or stopped
/// stage cannot delay them, so what they saw is never the fault's). No stop at all is never
/// excused.
fn machine_caught(f: &Faulted, expect: Expect) -> Option<String> {
    let stop_ns = f.summary["plant_stop"]["timestamp_ns"].as_u64()?;
    let from = reference_ns(&f.ticks, expect)?;
    // The loop's CPU only, and stalls enough to explain the overshoot: a machine that took
    // 1 ms cannot excuse a stop 70 ms late.
    let bound = match expect {
        Expect::BadSample(_) => 2 * PERIOD_NS,
        Expect::Silent(_) => HOLD_NS + 2 * PERIOD_NS,
    };
    let overshoot_us = stop_ns.saturating_sub(from).saturating_sub(bound) as f64 / 1e3;
    let cpu = f.summary["placement"]["plant_cpu"].as_u64();
    let stalls: Vec<_> = machine_stalls_within(&f.summary, from, stop_ns)
        .into_iter()
        .filter(|st| cpu.is_none_or(|c| st.0 == c))
        .collect();
    let stalled_us: f64 = stalls.iter().map(|st| st.2).sum();
    (!stalls.is_empty() && stalled_us >= overshoot_us).then(|| {
        format!(
            "the probes saw the loop's CPU stall {stalled_us:.0} µs over the {:.1} ms that failed ({overshoot_us:.0} µs past the bound): {stalls:?} (cpu, at, µs)",
            stop_ns.saturating_sub(from) as f64 / 1e6
        )
    })
}

/// What a stop's bound is counted from: the first command sent from the fault's tick on (the
/// bad one), or the last good command before the fault.
fn reference_ns(t: &Csv, expect: Expect) -> Option<u64> {
    match expect {
        Expect::BadSample(_) => first_command_sent_from(t, FAULT_TICK),
        Expect::Silent(_) => (0..t.rows.len())
            .filter(|&r| t.u64(r, "parts") & 4 != 0 && t.u64(r, "tick") < FAULT_TICK)
            .map(|r| t.u64(r, "cmd_timestamp_ns"))
            .max(),
    }
}

/// The cell ran what it names: by `/proc`, as the supervisor read it once every stage was
/// ready, the plant at SCHED_FIFO 90 and the estimator and controller (a spinning one
/// included) at SCHED_FIFO 80, all three on CPU 1 (`config/robot_pc.toml`). A machine that
/// cannot grant SCHED_FIFO fails here, loudly, instead of passing a spin cell that starved
/// nothing.
fn ran_as_shipped(s: &serde_json::Value, ctx: &str) {
    for (process, priority) in [("plant", 90), ("estimator", 80), ("controller", 80)] {
        let p = s["processes"]
            .as_array()
            .and_then(|a| a.iter().find(|p| p["process"] == process))
            .unwrap_or_else(|| panic!("no {process} in the report: {ctx}"));
        let sched = &p["scheduling"];
        assert_eq!(
            (
                sched["policy"].as_str(),
                sched["rt_priority"].as_u64(),
                sched["cpus_allowed"].as_str()
            ),
            (Some("fifo"), Some(priority), Some("1")),
            "the {process} by /proc: {sched}: {ctx}"
        );
    }
}

/// A stall the supervisor diagnosed is one the probes saw: the supervisor's diagnosis (which
/// names the machine instead of a stage, and which the tests of other binaries may retry for)
/// is checked against the probes, over the 30 ms before the plant's stop.
fn stall_diagnosis_backed(s: &serde_json::Value, ctx: &str) {
    if s["machine_stall"] != true {
        return;
    }
    let stop = s["plant_stop"]["timestamp_ns"].as_u64().unwrap_or(u64::MAX);
    let seen = machine_stalls_within(s, stop.saturating_sub(30_000_000), stop);
    assert!(
        !seen.is_empty(),
        "the supervisor diagnosed a machine stall the probes did not see: {ctx}"
    );
}

/// One estimator or controller cell: the checks of the fault matrix.
fn cell(stage: &str, fault: &str, expect: Expect) {
    let _one_at_a_time = realtime_lock();
    let tag = format!("f{}{}", &stage[..1], fault.len());
    let plan = format!("{stage}={fault}@{FAULT_TICK}");
    let (f, prefix) = launch_in_time(&tag, &plan, expect);
    let s = &f.summary;
    let ctx = format!("{plan}: {s}\n{}", f.stderr);
    if let Err(why) = stopped_in_time(&f, expect) {
        panic!("{why}: {ctx}");
    }
    let (words, code) = match expect {
        Expect::BadSample(w) => (w, 4),
        Expect::Silent(w) => (w, 3),
    };
    assert_eq!(f.code, Some(code), "exit code: {ctx}");
    assert_eq!(s["culprit"], stage, "the stage named: {ctx}");
    let failure = s["failure"].as_str().unwrap_or_default();
    assert!(
        failure.contains(words),
        "the fault named ({words:?}): {ctx}"
    );
    assert_eq!(s["injected_fault"], plan.as_str());
    ran_as_shipped(s, &ctx);
    stall_diagnosis_backed(s, &ctx);

    // The plant stopped in time.
    let stop_tick = s["plant_stop"]["tick"]
        .as_u64()
        .expect("the plant reported its stop");
    let t = &f.ticks;
    // First stop latched, and every later tick's torque is the stop torque: damping on the
    // previous tick's speed.
    let first = row_of(t, stop_tick + 1).expect("the tick after the stop is in the record");
    for r in first..t.rows.len() {
        if t.u64(r, "parts") & 1 == 0 || t.u64(r - 1, "parts") & 1 == 0 {
            continue;
        }
        assert_eq!(
            t.u64(r, "plant_mode"),
            1,
            "tick {} in protective stop",
            t.u64(r, "tick")
        );
        for j in 1..=2 {
            let speed = t.f64(r - 1, &format!("theta_dot{j}"));
            let want = (-DAMPING * speed).clamp(-TORQUE_LIMIT[j - 1], TORQUE_LIMIT[j - 1]);
            let got = t.f64(r, &format!("tau_applied_prev{j}"));
            assert!(
                (got - want).abs() < 1e-12,
                "tick {} joint {j}: {got} is not the stop torque {want}",
                t.u64(r, "tick")
            );
        }
    }
    // Every tick the plant published is in the record.
    let last_js = (0..t.rows.len())
        .filter(|&r| t.u64(r, "parts") & 1 != 0)
        .map(|r| t.u64(r, "tick"))
        .max()
        .unwrap();
    for k in 0..=last_js {
        let r = row_of(t, k).unwrap_or_else(|| panic!("tick {k} missing from the record"));
        assert!(t.u64(r, "parts") & 1 != 0, "tick {k}'s joint state missing");
    }
    exited_in_time_leaving_nothing(&f, &prefix, FAULT_TICK, &ctx);
}

macro_rules! cells {
    ($($name:ident: $stage:literal, $fault:literal, $expect:expr;)*) => {$(
        #[test]
        fn $name() {
            cell($stage, $fault, $expect);
        }
    )*};
}

use Expect::{BadSample, Silent};

cells! {
    estimator_sigkill: "estimator", "sigkill", Silent("died: killed by signal 9");
    estimator_sigstop: "estimator", "sigstop", Silent("hung");
    estimator_spin: "estimator", "spin", Silent("spinning");
    estimator_exit: "estimator", "exit", Silent("died: exit code 1");
    estimator_exit0: "estimator", "exit0", Silent("died: exit code 0");
    estimator_nan: "estimator", "nan:tau_h_hat", BadSample("corrupt estimate");
    estimator_inf: "estimator", "inf:theta_hat", BadSample("corrupt estimate");
    estimator_huge: "estimator", "huge:disturbance_accel", BadSample("corrupt estimate");
    estimator_stale: "estimator", "stale", BadSample("estimate out of sequence (stale tick)");
    estimator_duplicate: "estimator", "duplicate", BadSample("estimate out of sequence (duplicate tick)");
    estimator_future: "estimator", "future", BadSample("estimate out of sequence (future tick)");
    estimator_fault_code: "estimator", "fault_code", BadSample("the estimator reported: fault code");
    controller_sigkill: "controller", "sigkill", Silent("died: killed by signal 9");
    controller_sigstop: "controller", "sigstop", Silent("hung");
    controller_spin: "controller", "spin", Silent("spinning");
    controller_exit: "controller", "exit", Silent("died: exit code 1");
    controller_exit0: "controller", "exit0", Silent("died: exit code 0");
    controller_nan: "controller", "nan:tau", BadSample("non-finite torque command");
    controller_inf: "controller", "inf:k_hat", BadSample("corrupt `k_hat`");
    controller_huge: "controller", "huge:tau", BadSample("beyond the torque limit");
    controller_stale: "controller", "stale", Silent("sends stale commands");
    controller_duplicate: "controller", "duplicate", BadSample("out of sequence: duplicate tick");
    controller_future: "controller", "future", BadSample("out of sequence: future tick");
    controller_fault_code: "controller", "fault_code", BadSample("controller fault: fault code");
}

/// Every field of both stages' outputs, NaN, ±inf and 1e300: each a stop naming the stage.
#[test]
fn every_published_field_corrupted_stops_the_plant_naming_the_stage() {
    let _one_at_a_time = realtime_lock();
    let fields: [(&str, &[&str]); 2] = [
        (
            "estimator",
            <rehab_common::samples::Estimate as rehab_common::samples::Sample>::FIELDS,
        ),
        (
            "controller",
            <rehab_common::samples::TorqueCommand as rehab_common::samples::Sample>::FIELDS,
        ),
    ];
    for (stage, names) in fields {
        for (i, field) in names.iter().enumerate() {
            // One kind per field, rotating, keeps the matrix to one session per field.
            let kind = ["nan", "inf", "neg_inf", "huge"][i % 4];
            let plan = format!("{stage}={kind}:{field}@{FAULT_TICK}");
            let expect = Expect::BadSample(kind);
            let (f, prefix) = launch_in_time(&format!("fv{i}{}", &stage[..1]), &plan, expect);
            let s = &f.summary;
            assert_eq!(f.code, Some(4), "{plan}: {s}");
            assert_eq!(s["culprit"], stage, "{plan}: {s}");
            if let Err(why) = stopped_in_time(&f, expect) {
                panic!("{plan}: {why}: {s}");
            }
            assert_eq!(prefix.shm_files(), Vec::<String>::new());
        }
    }
}

fn plant_cell(fault: &str, words: &str) {
    let _one_at_a_time = realtime_lock();
    let plan = format!("plant={fault}@{FAULT_TICK}");
    let (f, prefix) = with_attempts(
        &format!("faults {plan}"),
        5,
        |n| launch_with(&format!("fp{}{n}", fault.len()), &plan),
        |(f, _)| {
            let why = plant_named_in_time(f, words).err()?;
            if spins(&plan) {
                return None;
            }
            let caught = machine_stalled_after_the_plant(f)?;
            Some(format!("{why}; {caught}"))
        },
    );
    let s = &f.summary;
    let ctx = format!("{plan}: {s}\n{}", f.stderr);
    if let Err(why) = plant_named_in_time(&f, words) {
        panic!("{why}: {ctx}");
    }
    ran_as_shipped(s, &ctx);
    stall_diagnosis_backed(s, &ctx);
    // The plant's own last tick before the fault: it publishes none from the fault on.
    exited_in_time_leaving_nothing(&f, &prefix, FAULT_TICK - 1, &ctx);
}

/// A plant fault's session: exit code 3, the plant named with `words`, `rehab launch` out
/// within 1.5 s of the plant's last tick.
fn plant_named_in_time(f: &Faulted, words: &str) -> Result<(), String> {
    let s = &f.summary;
    let failure = s["failure"].as_str().unwrap_or_default();
    if f.code != Some(3) || s["culprit"] != "plant" || !failure.contains(words) {
        return Err(format!(
            "exit code {:?}, culprit {}, failure {failure:?} (wanted 3, the plant, {words:?})",
            f.code, s["culprit"]
        ));
    }
    let last = plant_last_tick_ns(f).ok_or("the plant's tick before the fault is not recorded")?;
    match f.exited_at_ns.saturating_sub(last) {
        after if after <= 1_500_000_000 => Ok(()),
        after => Err(format!(
            "`rehab launch` exited {} ms after the fault",
            after / 1_000_000
        )),
    }
}

fn plant_last_tick_ns(f: &Faulted) -> Option<u64> {
    Some(
        f.ticks
            .u64(row_of(&f.ticks, FAULT_TICK - 1)?, "js_timestamp_ns"),
    )
}

/// The probes (SCHED_FIFO 99, above every stage) caught one CPU stalled for half the hold
/// time or more between the plant's last tick and `rehab launch`'s exit: the machine, not a
/// killed, stopped or exited plant, in the window that failed.
fn machine_stalled_after_the_plant(f: &Faulted) -> Option<String> {
    let from = plant_last_tick_ns(f)?;
    let stalls = machine_stalls_within(&f.summary, from, f.exited_at_ns);
    let worst_us = worst_cpu_stall_us(&stalls);
    (worst_us >= HOLD_NS as f64 / 2e3).then(|| {
        format!("the probes saw a CPU stall {worst_us:.0} µs after the plant's last tick: {stalls:?} (cpu, at, µs)")
    })
}

/// The plant process gone, stopped or spinning, on the simulated driver: the supervisor names
/// it. No software can act for such a plant; the drives' own watchdog must, and
/// `tests/tests/cia402.rs` proves it on the CiA 402 path (SIGKILL, SIGSTOP and a FIFO spinner:
/// the drives' torque off within the heartbeat-consumer time + one period, by their log).
#[test]
fn plant_sigkill() {
    plant_cell("sigkill", "died: killed by signal 9");
}

#[test]
fn plant_sigstop() {
    plant_cell("sigstop", "plant` is hung");
}

#[test]
fn plant_spin() {
    plant_cell("spin", "plant` is spinning");
}

#[test]
fn plant_exit0() {
    plant_cell("exit0", "died: exit code 0");
}

/// A session launched for 3 s, once the supervisor logged it active.
fn running_session(tag: &str) -> (Running, Prefix, OutDir) {
    running_session_of(&session("case1"), tag)
}

fn running_session_of(session_file: &std::path::Path, tag: &str) -> (Running, Prefix, OutDir) {
    let prefix = Prefix::new(tag);
    let out = OutDir::new(tag);
    let running = Running::start(launch_cmd(
        session_file,
        &prefix,
        &out,
        &["--seconds", "3", "--no-telemetry"],
    ));
    running.wait_active();
    // The fault comes mid-session, 0.3 s in (not a synchronisation: any time would do).
    std::thread::sleep(Duration::from_millis(300));
    (running, prefix, out)
}

/// The torque rate limit of the ramp cells: 2 N·m/s, 2 mN·m a tick. The shipped 1 N·m a tick
/// would ramp this session's torques (a few hundredths of a N·m) to zero in one tick, so that
/// a ramp and a cut could not be told apart.
const RAMP_RATE_NM_PER_TICK: f64 = 0.002;

/// The shipped configuration copied, its torque rate limit set to [`RAMP_RATE_NM_PER_TICK`].
fn slow_ramp_config(tag: &str) -> (OutDir, std::path::PathBuf) {
    let dir = OutDir::new(&format!("{tag}cfg"));
    let o = run({
        let mut c = std::process::Command::new("cp");
        c.arg("-r").arg(config_dir()).arg(&dir.0);
        c
    });
    assert!(o.status.success(), "{}", stderr(&o));
    let limits = dir.0.join("limits.toml");
    let text = std::fs::read_to_string(&limits).unwrap();
    let changed = text.replace(
        "torque_rate_limit_nm_per_s = 1000.0",
        &format!(
            "torque_rate_limit_nm_per_s = {}",
            RAMP_RATE_NM_PER_TICK * 1e3
        ),
    );
    assert_ne!(text, changed, "the rate limit in {}", limits.display());
    std::fs::write(&limits, changed).unwrap();
    let session = dir.0.join("session/case1.toml");
    (dir, session)
}

/// SIGTERM and SIGHUP end the session as Ctrl-C does: a controlled stop (the torque ramps to
/// zero within the rate limit, checked tick by tick, over as many ticks as the torque at the
/// stop needs: a cut fails), the record written, exit code 130.
fn supervisor_signalled(sig: i32, tag: &str) {
    let _one_at_a_time = realtime_lock();
    let (_cfg, slow) = slow_ramp_config(tag);
    let (mut launched, prefix, out) = running_session_of(&slow, tag);
    kill(launched.child.id() as i32, sig);
    let code = launched.wait(Duration::from_secs(10));
    let s = out.summary();
    assert_eq!(code, Some(130), "{s}\n{}", launched.log());
    assert_eq!(s["outcome"], "interrupted", "{s}");
    assert_eq!(s["final_state"], "finished", "{s}");
    let states = states_entered(&s);
    assert!(states.contains(&"stopping"), "{states:?}");
    // The ramp, tick by tick: within the rate limit, to zero, then held (plant modes 2 → 3).
    let t = out.ticks();
    let rate = RAMP_RATE_NM_PER_TICK;
    let first = (1..t.rows.len())
        .find(|&r| matches!(t.u64(r, "plant_mode"), 2 | 3))
        .expect("ticks of the controlled stop in the record");
    let settled = (first..t.rows.len())
        .find(|&r| t.u64(r, "plant_mode") == 3)
        .expect("the controlled stop settled");
    for r in first..=(settled + 5).min(t.rows.len() - 1) {
        for j in 1..=2 {
            let (a, b) = (
                t.f64(r - 1, &format!("tau_applied_prev{j}")),
                t.f64(r, &format!("tau_applied_prev{j}")),
            );
            assert!(
                (b - a).abs() <= rate + 1e-12,
                "tick {}: {a} → {b}",
                t.u64(r, "tick")
            );
        }
    }
    for j in 1..=2 {
        assert_eq!(t.f64(settled, &format!("tau_applied_prev{j}")), 0.0);
    }
    // The torque at the stop was more than a tick's rate, so the ramp took ticks: as many as
    // it needs at the limit (a cut would settle at once).
    let at_stop = (1..=2)
        .map(|j| t.f64(first - 1, &format!("tau_applied_prev{j}")).abs())
        .fold(0.0, f64::max);
    let needed = (at_stop / rate).ceil() as usize;
    println!(
        "controlled stop: {at_stop:.4} N·m at the stop, settled in {} ticks (at least {needed})",
        settled - first
    );
    assert!(
        at_stop > 2.0 * rate,
        "{at_stop} N·m at the stop: the check is empty"
    );
    assert!(
        (needed.saturating_sub(1)..=needed + 3).contains(&(settled - first)),
        "settled in {} ticks from {at_stop} N·m at {rate} N·m a tick",
        settled - first
    );
    assert!(pids_with(&[&prefix.0]).is_empty());
    assert!(prefix.shm_files().is_empty());
}

/// The controlled stop's fallback: a plant whose controlled stop never reports settled (the
/// fault `never_settles`: its ramp done, it still says "stopping") is put in protective stop
/// by the supervisor once the ramp's time and 100 ms are over (10 ms + 100 ms on the shipped
/// limits), by the supervisor's own log: exit code 4, the reason named, nothing left.
#[test]
fn a_controlled_stop_that_never_settles_ends_in_a_protective_stop_after_the_ramp_and_100_ms() {
    const FALLBACK_NS: u64 = 110_000_000;
    let _one_at_a_time = realtime_lock();
    let prefix = Prefix::new("fns");
    let out = OutDir::new("fns");
    let mut launched = Running::start(launch_cmd(
        &session("case1"),
        &prefix,
        &out,
        &[
            "--seconds",
            "3",
            "--no-telemetry",
            "--inject-fault",
            "plant=never_settles@0",
        ],
    ));
    launched.wait_active();
    // Mid-session (not a synchronisation: any time would do).
    std::thread::sleep(Duration::from_millis(300));
    let at = unix_now_ns();
    kill(launched.child.id() as i32, libc::SIGTERM);
    let code = launched.wait(Duration::from_secs(10));
    let (s, log) = (out.summary(), launched.log());
    let ctx = format!("{s}\n{log}");
    assert_eq!(code, Some(4), "{ctx}");
    assert_eq!(s["outcome"], "protective_stop", "{ctx}");
    assert!(
        s["failure"]
            .as_str()
            .is_some_and(|f| f.contains("the controlled stop did not settle within 110 ms")),
        "{ctx}"
    );
    let line = log
        .lines()
        .find(|l| l.contains("→ ProtectiveStop"))
        .unwrap_or_else(|| panic!("the transition in the log: {ctx}"));
    let after = log_time_ns(line).unwrap().saturating_sub(at);
    println!(
        "a controlled stop that never settled: protective stop {:.1} ms after SIGTERM (fallback {} ms)",
        after as f64 / 1e6,
        FALLBACK_NS / 1_000_000
    );
    assert!(
        (FALLBACK_NS..=FALLBACK_NS + 50_000_000).contains(&after),
        "{after} ns after SIGTERM: {ctx}"
    );
    assert!(pids_with(&[&prefix.0]).is_empty());
    assert!(prefix.shm_files().is_empty());
}

#[test]
fn supervisor_sigterm() {
    supervisor_signalled(libc::SIGTERM, "fst");
}

#[test]
fn supervisor_sighup() {
    supervisor_signalled(libc::SIGHUP, "fsh");
}

/// The Unix time (ns) a log line was written, from its tracing timestamp
/// (`2026-12-17T08:33:05.527153Z`, colour codes around it or not).
fn log_time_ns(line: &str) -> Option<u64> {
    // The colour codes out (ESC [ … m), then the first thing that reads as a date.
    let mut plain = String::new();
    let mut chars = line.chars();
    while let Some(c) = chars.next() {
        match c {
            '\u{1b}' => {
                chars.by_ref().find(|&c| c == 'm');
            }
            c => plain.push(c),
        }
    }
    let start = plain.find(|c: char| c.is_ascii_digit())?;
    let t = plain.get(start..start + 27)?;
    let num = |a: usize, b: usize| t.get(a..b)?.parse::<i64>().ok();
    let (y, mo, d) = (num(0, 4)?, num(5, 7)?, num(8, 10)?);
    let (h, mi, sec, us) = (num(11, 13)?, num(14, 16)?, num(17, 19)?, num(20, 26)?);
    // Days from the civil date (Howard Hinnant's algorithm).
    let (y, m) = if mo <= 2 {
        (y - 1, mo + 9)
    } else {
        (y, mo - 3)
    };
    let era = y.div_euclid(400);
    let yoe = y - era * 400;
    let doy = (153 * m + 2) / 5 + d - 1;
    let days = era * 146_097 + yoe * 365 + yoe / 4 - yoe / 100 + doy - 719_468;
    let s = days * 86_400 + h * 3600 + mi * 60 + sec;
    u64::try_from(s * 1_000_000_000 + us * 1000).ok()
}

fn unix_now_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

/// A running session whose recording holds tick 500 (what the supervisor tests recover). One
/// that ended first, stopped by a stall the probes caught the machine in, runs again (noted,
/// at most three attempts); one that ended for any other reason fails with its summary.
fn session_recorded_to_tick_500(tag: &str) -> (Running, Prefix, OutDir) {
    const ATTEMPTS: usize = 3;
    for attempt in 0..ATTEMPTS {
        let (mut launched, prefix, out) = running_session(&format!("{tag}{attempt}"));
        let reached = poll_every(
            Duration::from_millis(50),
            "tick 500 readable in the recording, or the session's end",
            Duration::from_secs(10),
            || match out.readable_tick_in_part() {
                Some(t) if t >= 500 => Some(true),
                _ => launched.child.try_wait().ok().flatten().map(|_| false),
            },
        );
        if reached {
            return (launched, prefix, out);
        }
        let s = out.summary();
        match unexpected_stop_explained(&s) {
            Some(why) if attempt + 1 < ATTEMPTS => note_retry(&format!("faults {tag}"), &why),
            _ => panic!("the session ended before tick 500 was recorded: {s}"),
        }
    }
    unreachable!()
}

/// After SIGKILL (or during SIGSTOP) of the supervisor the plant stops on its own within the
/// supervisor's timeout (100 ms) and the hold time (20 ms) and a margin (the stages' own log
/// says when), the stages exit after the orphan hold, no shared memory is left, and the next
/// launch into the same directory starts clean and recovers the killed session's recording.
/// After SIGCONT a stopped supervisor finds its stages gone, ends the session as a fault
/// naming them, writes its report and exits: it neither hangs nor reports a finished session.
fn supervisor_lost(sig: i32, tag: &str) {
    const PLANT_STOP_BOUND_NS: u64 = 200_000_000;
    let _one_at_a_time = realtime_lock();
    let (mut launched, prefix, out) = session_recorded_to_tick_500(tag);
    let supervisor = launched.child.id() as i32;
    let killed = Instant::now();
    let killed_unix_ns = unix_now_ns();
    kill(supervisor, sig);
    // supervisor_timeout_s 0.1 + orphan_hold_s 1.0: then every stage is gone.
    poll_until("the stages gone", Duration::from_secs(5), || {
        pids_with(&["rehab-", &prefix.0])
            .into_iter()
            .all(|p| p == supervisor)
            .then_some(())
    });
    let gone_after = killed.elapsed();
    assert!(
        gone_after <= Duration::from_millis(2500),
        "stages gone after {gone_after:?}"
    );
    let log = launched.log();
    // The plant stopped on its own (on the missing commands when the estimator and controller
    // died with the supervisor, else on the silent heartbeat), held it, and left.
    assert!(
        log.contains("supervisor lost; held the protective stop"),
        "the plant stopped on its own:\n{log}"
    );
    let stop_line = log
        .lines()
        .find(|l| l.contains("protective stop at tick"))
        .unwrap_or_else(|| panic!("the plant's stop in its log:\n{log}"));
    let stopped_after = log_time_ns(stop_line)
        .unwrap_or_else(|| panic!("no time on {stop_line:?}"))
        .checked_sub(killed_unix_ns)
        .unwrap_or_else(|| panic!("the plant stopped before the supervisor was lost: {log}"));
    println!(
        "supervisor {}: the plant stopped {:.1} ms after, the stages were gone {gone_after:?} after",
        if sig == libc::SIGKILL { "killed" } else { "stopped" },
        stopped_after as f64 / 1e6
    );
    assert!(
        stopped_after <= PLANT_STOP_BOUND_NS,
        "the plant stopped {stopped_after} ns after the supervisor was lost:\n{log}"
    );
    if sig == libc::SIGSTOP {
        kill(supervisor, libc::SIGCONT);
        let code = launched.wait(Duration::from_secs(10));
        let s = out.summary();
        let ctx = format!("after SIGCONT: {s}\n{}", launched.log());
        assert!(matches!(code, Some(3 | 4)), "exit code {code:?}: {ctx}");
        assert_ne!(s["outcome"], "finished", "{ctx}");
        assert!(
            s["failure"].as_str().is_some_and(|f| !f.is_empty()),
            "{ctx}"
        );
        // Stopped, it was not runnable: that is no stall of the machine.
        assert_ne!(s["machine_stall"], true, "{ctx}");
        // A supervisor that came back cleans up after itself.
        assert!(prefix.shm_files().is_empty(), "{:?}", prefix.shm_files());
    } else {
        let _ = launched.child.wait();
    }
    // The next launch into the same directory starts clean (a killed supervisor's node left
    // in shared memory is cleaned as stale), and recovers what it left of its recording.
    let o2 = run(launch_cmd(
        &session("case1"),
        &prefix,
        &out,
        &["--seconds", "0.3", "--no-telemetry"],
    ));
    assert!(o2.status.success(), "{}", stderr(&o2));
    if sig == libc::SIGKILL {
        let s2 = out.summary();
        let recovered = s2["recovered"].as_array().cloned().unwrap_or_default();
        assert_eq!(
            recovered.len(),
            1,
            "the killed session's recording recovered: {s2}"
        );
        // Chunks close every 0.5 s: what a kill 1.3 s in leaves reads up to the last one.
        let last_tick = recovered[0]["last_tick"].as_u64().unwrap_or(0);
        assert!(last_tick >= 500, "recovered up to tick {last_tick}: {s2}");
    }
    assert!(prefix.shm_files().is_empty(), "{:?}", prefix.shm_files());
}

/// The supervisor starved on its CPU (0) by a SCHED_FIFO spinner (98: below the probes, above
/// everything else there) for 300 ms, three times its timeout: the plant, on its own core,
/// stops on the lost heartbeats, and the supervisor, running again, names the machine rather
/// than itself, with how long it waited runnable. A session the machine stopped before the
/// spin began runs again (noted, at most three attempts); a stop after it is the fault's.
#[test]
fn a_supervisor_starved_by_a_fifo_spinner_says_the_machine_starved_it() {
    const ATTEMPTS: usize = 3;
    let _one_at_a_time = realtime_lock();
    for attempt in 0..ATTEMPTS {
        let (mut launched, _prefix, out) = running_session(&format!("fsv{attempt}"));
        let spin_began_ns = rehab_ipc::now_ns();
        let spinner = std::thread::spawn(|| spin_at_fifo(0, 98, Duration::from_millis(300)));
        let spun = spinner.join().expect("the spinner thread");
        spun.unwrap_or_else(|e| panic!("the spinner did not run as asked: {e}"));
        let code = launched.wait(Duration::from_secs(10));
        let s = out.summary();
        let ctx = format!("{s}\n{}", launched.log());
        let stopped_before_the_spin = s["plant_stop"]["timestamp_ns"]
            .as_u64()
            .is_some_and(|t| t < spin_began_ns);
        if stopped_before_the_spin && attempt + 1 < ATTEMPTS {
            if let Some(why) = unexpected_stop_explained(&s) {
                note_retry("faults supervisor starved", &why);
                continue;
            }
        }
        assert_eq!(code, Some(4), "{ctx}");
        assert_eq!(
            s["plant_stop"]["reason"], "supervisor heartbeat lost",
            "{ctx}"
        );
        assert_eq!(s["machine_stall"], true, "{ctx}");
        let failure = s["failure"].as_str().unwrap_or_default();
        assert!(
            failure.contains("the supervisor was runnable but waited"),
            "{ctx}"
        );
        return;
    }
}

#[test]
fn supervisor_sigkill() {
    supervisor_lost(libc::SIGKILL, "fsk");
}

#[test]
fn supervisor_sigstop() {
    supervisor_lost(libc::SIGSTOP, "fss");
}

#[test]
fn a_bad_fault_plan_is_refused_naming_what_is_wrong() {
    let prefix = Prefix::new("fbad");
    let out = OutDir::new("fbad");
    let o = run(launch_cmd(
        &session("case1"),
        &prefix,
        &out,
        &[
            "--no-telemetry",
            "--inject-fault",
            "controller=nan:tau_h_hat@5",
        ],
    ));
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("unknown field \"tau_h_hat\": one of tau, theta_r"),
        "{}",
        stderr(&o)
    );
}

/// The machine stalls the plant itself for 40 ms (SIGSTOP, then SIGCONT: what a VM's host
/// does to a guest). On waking the plant does not publish the overdue ticks in a burst, each
/// too soon for any command: it re-anchors its tick clock, counts the lost periods, and the
/// session runs to its end. (Before, the burst of held ticks ran the command watchdog out
/// and the plant stopped on "no torque command within the hold time".)
#[test]
fn a_plant_stalled_by_the_machine_re_anchors_its_clock_and_the_session_runs_on() {
    let _one_at_a_time = realtime_lock();
    let (mut launched, prefix, out) = running_session("fpo");
    let plant = poll_until("the plant's pid", Duration::from_secs(5), || {
        pids_with(&["rehab-plant", &prefix.0]).first().copied()
    });
    kill(plant, libc::SIGSTOP);
    std::thread::sleep(Duration::from_millis(40));
    kill(plant, libc::SIGCONT);
    let code = launched.wait(Duration::from_secs(15));
    let s = out.summary();
    assert_eq!(code, Some(0), "{s}\n{}", launched.log());
    assert_eq!(s["outcome"], "finished", "{s}");
    let lost = s["timing"]["plant_overrun_ticks"]
        .as_u64()
        .expect("overruns");
    assert!(
        lost >= 35,
        "the plant counted {lost} lost periods for a 40 ms stall: {s}"
    );
    assert!(
        s["timing"]["missed_ticks"].as_u64().unwrap() >= lost,
        "the lost periods are missed ticks: {s}"
    );
    assert!(
        launched.log().contains("plant overrun at tick"),
        "{}",
        launched.log()
    );
    // The record has every tick, each once, in order.
    let t = out.ticks();
    for r in 1..t.rows.len() {
        assert_eq!(t.u64(r, "tick"), t.u64(r - 1, "tick") + 1);
    }
}
