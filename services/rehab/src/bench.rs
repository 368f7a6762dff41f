//! `rehab bench loop`: the process group in real time, its per-tick sensor-to-command latency
//! beside two baselines measured in the same run and placement — the same three-hop chain with
//! stages that do no work (the transport's floor), and a bare timer loop (no IPC, the plant's
//! CPU and priority: the platform's floor) — so the cost the product adds is a ratio.

use rehab_common::config::{LoopMode, PlacementConfig, Ros2Config};

use crate::cli::{LoopBenchArgs, TelemetryBenchArgs};
use rehab_supervisor::report::NOISY_PLATFORM_STEAL;
use rehab_supervisor::{self as supervisor, launch_summary, LaunchOptions, LaunchReport};

/// Flushes what the last run wrote (its ticks.csv is megabytes): on this VM the writeback of
/// dirty pages stalls both cores for tens of ms, which would land in the next run.
fn settle() {
    nix::unistd::sync();
    std::thread::sleep(std::time::Duration::from_millis(500));
}

fn check_rate_and_duration(rate: f64, seconds: f64) -> anyhow::Result<()> {
    if !(rate.is_finite() && rate > 0.0 && rate <= 10_000.0) {
        anyhow::bail!("--rate must be in (0, 10000] Hz, got {rate}");
    }
    if !(seconds.is_finite() && seconds > 0.0) {
        anyhow::bail!("--seconds must be positive, got {seconds}");
    }
    Ok(())
}

pub fn run_loop(a: &LoopBenchArgs) -> anyhow::Result<()> {
    let (session, rate, seconds, rt_priority) = (&a.session, a.rate, a.seconds, a.rt_priority);
    let (cpu, deadline_spin_us) = (a.cpu, a.deadline_spin_us);
    check_rate_and_duration(rate, seconds)?;
    let cpu = (cpu >= 0).then_some(cpu as usize);
    let placement = PlacementConfig {
        plant_cpu: cpu,
        estimator_cpu: cpu,
        controller_cpu: cpu,
        // The supervisor off the loop's core (see PlacementConfig::supervisor_cpu).
        supervisor_cpu: cpu.map(|c| if c == 0 { 1 } else { 0 }),
        rt_priority,
        plant_rt_priority: a.plant_rt_priority,
        require_rt: false,
    };
    let prefix = a
        .prefix
        .clone()
        .unwrap_or_else(|| format!("rehab_bench_{}_", std::process::id()));
    let run = |null: bool, record: bool, tag: &str| -> anyhow::Result<LaunchReport> {
        supervisor::launch(&LaunchOptions {
            no_record: !record,
            session: session.to_path_buf(),
            prefix: Some(format!("{prefix}{tag}_")),
            mode: Some(LoopMode::Realtime),
            out: Some(std::path::PathBuf::from(format!("out/bench-loop-{tag}"))),
            null,
            placement: Some(placement.clone()),
            duration_s: Some(seconds),
            period_s: Some(1.0 / rate),
            deadline_spin_s: Some(deadline_spin_us * 1e-6),
            no_telemetry: true,
            ..Default::default()
        })
    };
    if !(1..=100).contains(&a.rounds) {
        anyhow::bail!("--rounds must be in 1..=100, got {}", a.rounds);
    }
    println!(
        "rehab bench loop: {rate} Hz for {seconds} s × {} round(s), placement CPU {cpu:?}, SCHED_FIFO {rt_priority} (plant {}), plant spins the last {deadline_spin_us} µs before each deadline",
        a.rounds, a.plant_rt_priority
    );
    let mut pooled = PooledMisses::default();
    for round in 1..=a.rounds {
        settle();
        let timer = bare_timer(rate, seconds, cpu, a.plant_rt_priority)?;
        settle();
        let floor = run(true, true, "floor")?;
        settle();
        let product = run(false, true, "product")?;
        // The unrecorded product once: it answers what the recorder costs, not the noise.
        let unrecorded = match round {
            1 => {
                settle();
                Some(run(false, false, "unrecorded")?)
            }
            _ => None,
        };
        if a.rounds > 1 {
            println!("== round {round} of {}", a.rounds);
        }
        if round == 1 {
            for (name, r) in [
                ("baseline (null stages, the transport's floor)", &floor),
                ("product (ESO + controller + plant)", &product),
            ] {
                println!("== {name}");
                println!("{}", launch_summary(r));
            }
        }
        print_loop_table(&floor, &product, unrecorded.as_ref());
        let timer_missed = print_timer_line(&timer, &floor, &product, rate);
        if let Some(u) = &unrecorded {
            print_recording_lines(&product, seconds)?;
            check_finished("unrecorded", u)?;
        }
        check_finished("floor", &floor)?;
        check_finished("product", &product)?;
        let timer_row = (
            timer_missed,
            timer.lateness_ns.len() as u64,
            timer.steal_fraction,
        );
        pooled.add(timer_row, &floor, &product);
    }
    if a.rounds > 1 {
        pooled.print(a.rounds);
    }
    Ok(())
}

fn check_finished(name: &str, r: &LaunchReport) -> anyhow::Result<()> {
    match r.outcome {
        supervisor::Outcome::Finished => Ok(()),
        other => anyhow::bail!("the {name} run did not finish: {other:?}"),
    }
}

/// One kind of row's missed ticks, summed over interleaved rounds: all of its rounds, and the
/// quiet ones (the hypervisor took under [`NOISY_PLATFORM_STEAL`] of the CPU meanwhile).
#[derive(Default, Clone, Copy)]
struct Pool {
    missed: u64,
    ticks: u64,
    steal_sum: f64,
    rounds: u32,
    quiet_missed: u64,
    quiet_ticks: u64,
    quiet_rounds: u32,
}

impl Pool {
    fn add(&mut self, missed: u64, ticks: u64, steal: Option<f64>) {
        let steal = steal.unwrap_or(0.0);
        self.missed += missed;
        self.ticks += ticks;
        self.steal_sum += steal;
        self.rounds += 1;
        if steal < NOISY_PLATFORM_STEAL {
            self.quiet_missed += missed;
            self.quiet_ticks += ticks;
            self.quiet_rounds += 1;
        }
    }

    fn fraction(&self) -> f64 {
        self.missed as f64 / self.ticks.max(1) as f64
    }

    fn quiet_fraction(&self) -> Option<f64> {
        (self.quiet_ticks > 0).then(|| self.quiet_missed as f64 / self.quiet_ticks as f64)
    }
}

/// Missed ticks pooled over the rounds: the bare timer, the floor, the product.
#[derive(Default)]
struct PooledMisses([Pool; 3]);

impl PooledMisses {
    fn add(
        &mut self,
        (timer_missed, timer_ticks, timer_steal): (u64, u64, Option<f64>),
        floor: &LaunchReport,
        product: &LaunchReport,
    ) {
        self.0[0].add(timer_missed, timer_ticks, timer_steal);
        for (pool, r) in self.0[1..].iter_mut().zip([floor, product]) {
            let t = &r.timing;
            pool.add(t.missed_ticks, t.ticks, t.loop_cpu_steal_fraction);
        }
    }

    fn print(&self, rounds: u32) {
        println!("== pooled over {rounds} interleaved rounds: missed ticks");
        let names = ["bare timer (no IPC)", "floor (null stages)", "product"];
        for (name, p) in names.iter().zip(&self.0) {
            let quiet = p.quiet_fraction().map_or("none".to_string(), |f| {
                format!("{:.3} % over {} round(s)", 100.0 * f, p.quiet_rounds)
            });
            println!(
                "{name:<28} {:>8} of {:>8} ({:.3} %), mean steal {:.2} %; in rounds with steal under {:.0} %: {quiet}",
                p.missed,
                p.ticks,
                100.0 * p.fraction(),
                100.0 * p.steal_sum / f64::from(p.rounds.max(1)),
                100.0 * NOISY_PLATFORM_STEAL
            );
        }
        let [timer, floor, product] = &self.0;
        match timer.fraction() {
            t if t > 0.0 => println!(
                "pooled against the bare timer: floor {:.2}×, product {:.2}×",
                floor.fraction() / t,
                product.fraction() / t
            ),
            _ => println!("pooled against the bare timer: n/a (the bare timer missed none)"),
        }
        match (timer.quiet_fraction(), product.quiet_fraction()) {
            (Some(t), Some(p)) if t > 0.0 => println!(
                "quiet rounds only, against the bare timer: product {:.2}×",
                p / t
            ),
            _ => println!("quiet rounds only: not enough quiet rounds of both to compare"),
        }
    }
}

/// The recorder's cost: its thread's CPU time, the file per minute of session, and how fast
/// the file replays.
fn print_recording_lines(product: &LaunchReport, seconds: f64) -> anyhow::Result<()> {
    let Some(rec) = &product.recording else {
        return Ok(());
    };
    println!(
        "recording: {} messages, {:.2} MiB ({:.1} MiB per minute of session, zstd), recorder thread CPU {:.3} s ({:.2} % of one core){}",
        rec.messages_written,
        rec.bytes as f64 / (1024.0 * 1024.0),
        rec.bytes as f64 / (1024.0 * 1024.0) / seconds * 60.0,
        rec.cpu_s,
        100.0 * rec.cpu_s / seconds,
        if rec.complete { "" } else { " — INCOMPLETE" }
    );
    let file = rehab_recording::RecordingFile::open(&rec.path)?;
    let r = rehab_replay::replay(&file)?;
    println!(
        "replay: {:.0} ticks per second (both stages, bit-identical: {})",
        r.ticks_per_s,
        r.estimator_stage.identical() && r.controller_stage.identical()
    );
    Ok(())
}

/// The bare timer's wake-up lateness per tick, ns (a thread at the plant's CPU and priority
/// sleeping to each absolute deadline t0 + (k+1)·Δt, nothing else).
struct BareTimer {
    lateness_ns: Vec<u64>,
    /// The share of its CPU the hypervisor took meanwhile (steal time).
    steal_fraction: Option<f64>,
}

fn bare_timer(
    rate: f64,
    seconds: f64,
    cpu: Option<usize>,
    priority: u8,
) -> anyhow::Result<BareTimer> {
    let period_ns = (1e9 / rate).round() as u64;
    let ticks = (seconds * rate).round() as u64;
    std::thread::spawn(move || -> anyhow::Result<BareTimer> {
        rehab_ipc::placement::apply_placement(cpu, priority, false)?;
        rehab_ipc::placement::precise_timers();
        let mut lateness_ns = Vec::with_capacity(ticks as usize);
        let steal0 = cpu.and_then(rehab_ipc::placement::cpu_steal_ns);
        let t0 = rehab_ipc::now_ns();
        for k in 0..ticks {
            let deadline = t0 + (k + 1) * period_ns;
            rehab_ipc::sleep_until(deadline);
            lateness_ns.push(rehab_ipc::now_ns().saturating_sub(deadline));
        }
        let wall = rehab_ipc::now_ns().saturating_sub(t0).max(1);
        let steal1 = cpu.and_then(rehab_ipc::placement::cpu_steal_ns);
        rehab_ipc::placement::leave_realtime();
        let steal_fraction = steal0
            .zip(steal1)
            .map(|(a, b)| b.saturating_sub(a) as f64 / wall as f64);
        Ok(BareTimer {
            lateness_ns,
            steal_fraction,
        })
    })
    .join()
    .map_err(|_| anyhow::anyhow!("the bare timer thread panicked"))?
}

/// The bare timer against both runs: a tick it woke for later than the period less the
/// floor's median chain latency is one the product would miss even on the transport's floor.
fn print_timer_line(
    timer: &BareTimer,
    floor: &LaunchReport,
    product: &LaunchReport,
    rate: f64,
) -> u64 {
    let period_ns = 1e9 / rate;
    let budget_ns = period_ns - floor.timing.latency.p50_us * 1e3;
    let n = timer.lateness_ns.len().max(1) as f64;
    let missed_ticks = timer
        .lateness_ns
        .iter()
        .filter(|&&l| l as f64 > budget_ns)
        .count() as u64;
    let missed = missed_ticks as f64 / n;
    let mut sorted = timer.lateness_ns.clone();
    sorted.sort_unstable();
    let pct = |q: f64| {
        sorted
            .get(((sorted.len() as f64 - 1.0) * q).round() as usize)
            .map_or(0.0, |&v| v as f64 / 1e3)
    };
    println!(
        "{:<28} {:>10.1} {:>10.1} {:>10.1} {:>10.1} {:>10.3} {:>12} {:>8}   (wake-up lateness; missed: later than {:.0} µs)",
        "bare timer (no IPC)",
        pct(0.5),
        pct(0.99),
        pct(0.999),
        pct(1.0),
        100.0 * missed,
        "",
        steal_percent(timer.steal_fraction),
        budget_ns / 1e3
    );
    let ratio = |r: &LaunchReport| match missed {
        m if m > 0.0 => format!("{:.2}", r.timing.missed_fraction / m),
        _ => "n/a (the bare timer missed none)".to_string(),
    };
    println!(
        "missed ticks against the bare timer: floor {}×, product {}×",
        ratio(floor),
        ratio(product)
    );
    missed_ticks
}

/// The hypervisor's share of the loop's CPU, in %, or "n/a".
fn steal_percent(f: Option<f64>) -> String {
    f.map_or("n/a".to_string(), |f| format!("{:.2}", 100.0 * f))
}

/// Floor and product (recorded, and not) side by side, and their ratio.
fn print_loop_table(
    floor: &LaunchReport,
    product: &LaunchReport,
    unrecorded: Option<&LaunchReport>,
) {
    let (f, p) = (&floor.timing.latency, &product.timing.latency);
    let cpu_sum = |r: &LaunchReport| {
        r.processes
            .iter()
            .map(|c| c.cpu_percent_of_one_core)
            .sum::<f64>()
    };
    println!(
        "{:<28} {:>10} {:>10} {:>10} {:>10} {:>10} {:>12} {:>8}",
        "", "p50 µs", "p99 µs", "p99.9 µs", "max µs", "missed %", "CPU % core", "steal %"
    );
    let rows = [
        ("floor", Some(floor)),
        ("product", Some(product)),
        ("product, recording off", unrecorded),
    ];
    for (name, r) in rows.into_iter().filter_map(|(n, r)| Some((n, r?))) {
        let l = &r.timing.latency;
        println!(
            "{:<28} {:>10.1} {:>10.1} {:>10.1} {:>10.1} {:>10.3} {:>12.1} {:>8}",
            name,
            l.p50_us,
            l.p99_us,
            l.p999_us,
            l.max_us,
            100.0 * r.timing.missed_fraction,
            cpu_sum(r),
            steal_percent(r.timing.loop_cpu_steal_fraction)
        );
    }
    println!(
        "{:<28} {:>10.2} {:>10.2} {:>10.2} {:>10.2}",
        "ratio product/floor",
        p.p50_us / f.p50_us,
        p.p99_us / f.p99_us,
        p.p999_us / f.p999_us,
        p.max_us / f.max_us
    );
}

/// One clinic subscriber of the telemetry benchmark: a Zenoh peer listening on loopback (the
/// robot connects to it) that times every sample's arrival against the supervisor's handover.
struct ClinicProbe {
    session: zenoh::Session,
    locator: String,
    seen: std::sync::Arc<std::sync::Mutex<ProbeStats>>,
    _sub: zenoh::pubsub::Subscriber<()>,
}

#[derive(Default)]
struct ProbeStats {
    latencies_ns: Vec<u64>,
    gaps: rehab_telemetry::wire::GapDetector,
    samples: u64,
    rejected: u64,
    first_ns: u64,
    last_ns: u64,
}

impl ClinicProbe {
    fn open(robot: &str) -> anyhow::Result<ClinicProbe> {
        use zenoh::Wait;
        let mut c = zenoh::Config::default();
        for (k, v) in [
            ("mode", r#""peer""#),
            ("scouting/multicast/enabled", "false"),
            ("listen/endpoints", r#"["tcp/127.0.0.1:0"]"#),
        ] {
            c.insert_json5(k, v)
                .map_err(|e| anyhow::anyhow!("{k}: {e}"))?;
        }
        let session = zenoh::open(c).wait().map_err(|e| anyhow::anyhow!("{e}"))?;
        let locator = session
            .info()
            .locators()
            .wait()
            .first()
            .map(|l| l.to_string())
            .ok_or_else(|| anyhow::anyhow!("the probe has no locator"))?;
        let seen = std::sync::Arc::new(std::sync::Mutex::new(ProbeStats::default()));
        let s = seen.clone();
        // The callback only does arithmetic and pushes into a pre-sized vector.
        let sub = session
            .declare_subscriber(format!("rehab/{robot}/session/*/frames"))
            .callback(move |sample| {
                let arrival = rehab_telemetry::now_ns();
                let Ok(mut st) = s.lock() else { return };
                match rehab_telemetry::wire::Frame::decode(&sample.payload().to_bytes()) {
                    Ok(f) => {
                        st.gaps.observe(f.seq);
                        st.samples += f.samples.len() as u64;
                        rehab_clinic::dashboard::sample_latencies_ns(
                            &f,
                            arrival,
                            &mut st.latencies_ns,
                        );
                        if st.first_ns == 0 {
                            st.first_ns = arrival;
                        }
                        st.last_ns = arrival;
                    }
                    Err(_) => st.rejected += 1,
                }
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        if let Ok(mut st) = seen.lock() {
            st.latencies_ns.reserve(200_000);
        }
        Ok(ClinicProbe {
            session,
            locator,
            seen,
            _sub: sub,
        })
    }

    fn close(self) {
        use zenoh::Wait;
        let _ = self.session.close().wait();
    }
}

/// `rehab bench telemetry`: the session published over Zenoh at `rate` with `subscribers`
/// clinic subscribers attached, against the same session with none, in one run.
pub fn run_telemetry(a: &TelemetryBenchArgs) -> anyhow::Result<()> {
    let (rate, seconds, subscribers) = (a.rate, a.seconds, a.subscribers);
    check_rate_and_duration(rate, seconds)?;
    if subscribers == 0 || subscribers > 64 {
        anyhow::bail!("--subscribers must be 1 to 64, got {subscribers}");
    }
    let prefix = a
        .prefix
        .clone()
        .unwrap_or_else(|| format!("rehab_tbench_{}_", std::process::id()));
    let robot = format!("bench{}", std::process::id());
    let run = |tag: &str, connect: Vec<String>| -> anyhow::Result<LaunchReport> {
        let loaded = !connect.is_empty();
        supervisor::launch(&LaunchOptions {
            session: a.session.clone(),
            prefix: Some(format!("{prefix}{tag}_")),
            mode: Some(LoopMode::Realtime),
            out: Some(std::path::PathBuf::from(format!(
                "out/bench-telemetry-{tag}"
            ))),
            duration_s: Some(seconds),
            period_s: Some(1.0 / rate),
            robot_id: Some(robot.clone()),
            zenoh_connect: connect,
            zenoh_listen: vec!["tcp/127.0.0.1:0".into()],
            ros2: (loaded && a.ros2).then(Ros2Config::default),
            ..Default::default()
        })
    };
    println!(
        "rehab bench telemetry: {rate} Hz for {seconds} s, the robot's default placement; {subscribers} clinic subscribers{} against none",
        if a.ros2 { " and ROS 2 (rmw_zenoh, 100 Hz)" } else { "" }
    );
    let unloaded = with_attempts("unloaded", || Ok((run("none", Vec::new())?, ())))?.0;
    settle();
    let (loaded, probes) = with_attempts("loaded", || {
        let probes: Vec<ClinicProbe> = (0..subscribers)
            .map(|_| ClinicProbe::open(&robot))
            .collect::<anyhow::Result<_>>()?;
        let loaded = run(
            "subscribed",
            probes.iter().map(|p| p.locator.clone()).collect(),
        )?;
        std::thread::sleep(std::time::Duration::from_millis(300));
        Ok((loaded, probes))
    })?;
    let published = loaded.telemetry.clone().unwrap_or_default();
    let seen = ProbeTotals::of(&probes, &published)?;
    for p in probes {
        p.close();
    }
    seen.print(subscribers, &published);
    print_loaded_table(&unloaded, &loaded, subscribers);
    if loaded.outcome != supervisor::Outcome::Finished
        || unloaded.outcome != supervisor::Outcome::Finished
    {
        anyhow::bail!(
            "a run did not finish: unloaded {:?}, loaded {:?}",
            unloaded.outcome,
            loaded.outcome
        );
    }
    Ok(())
}

/// This VM freezes now and then for tens of ms (the plant's own tick stops too); a run that
/// meets one ends in a protective stop, as it must. Such a run is reported and run again, up
/// to three attempts.
fn with_attempts<T>(
    what: &str,
    mut run: impl FnMut() -> anyhow::Result<(LaunchReport, T)>,
) -> anyhow::Result<(LaunchReport, T)> {
    const ATTEMPTS: usize = 3;
    let mut attempt = 1;
    loop {
        let (report, extra) = run()?;
        if report.outcome == supervisor::Outcome::Finished || attempt == ATTEMPTS {
            return Ok((report, extra));
        }
        println!(
            "({what} attempt {attempt} ended: {}; again)",
            report.failure.as_deref().unwrap_or("?")
        );
        drop(extra);
        attempt += 1;
        settle();
    }
}

/// What the subscribers saw, all together.
struct ProbeTotals {
    e2e: supervisor::Percentiles,
    lost: u64,
    rejected: u64,
    /// (frames/s, samples/s) per subscriber.
    rates: Vec<(f64, f64)>,
}

impl ProbeTotals {
    fn of(
        probes: &[ClinicProbe],
        published: &rehab_telemetry::TelemetryStats,
    ) -> anyhow::Result<ProbeTotals> {
        let mut all = Vec::new();
        let (mut lost, mut rejected, mut rates) = (0u64, 0u64, Vec::new());
        for p in probes {
            let st = p
                .seen
                .lock()
                .map_err(|_| anyhow::anyhow!("probe poisoned"))?;
            all.extend_from_slice(&st.latencies_ns);
            lost += published.frames_published.saturating_sub(st.gaps.received) + st.gaps.missing;
            rejected += st.rejected;
            let span = (st.last_ns.saturating_sub(st.first_ns)) as f64 * 1e-9;
            if span > 0.0 {
                rates.push((st.gaps.received as f64 / span, st.samples as f64 / span));
            }
        }
        Ok(ProbeTotals {
            e2e: supervisor::Percentiles::of(all),
            lost,
            rejected,
            rates,
        })
    }

    fn print(&self, subscribers: usize, published: &rehab_telemetry::TelemetryStats) {
        let e2e = &self.e2e;
        println!("== end to end, supervisor handover → clinic subscriber ({} samples over {subscribers} subscribers)", e2e.count);
        println!(
            "p50 {:.0} µs, p99 {:.0} µs, p99.9 {:.0} µs, max {:.0} µs",
            e2e.p50_us, e2e.p99_us, e2e.p999_us, e2e.max_us
        );
        let n = self.rates.len().max(1) as f64;
        let mean = |f: fn(&(f64, f64)) -> f64| self.rates.iter().map(f).sum::<f64>() / n;
        println!(
            "published {} frames, {} samples ({:.0} frames/s, {:.0} samples/s per subscriber); lost {} frames over all subscribers, {} rejected, {} items dropped at the queue",
            published.frames_published,
            published.samples_published,
            mean(|r| r.0),
            mean(|r| r.1),
            self.lost,
            self.rejected,
            published.dropped_items
        );
        if published.ros2_messages_published > 0 {
            println!(
                "ROS 2: {} messages published (joint states, patient torque, frames), {} publish errors in all",
                published.ros2_messages_published, published.publish_errors
            );
        }
    }
}

/// The control loop with and without subscribers, and their ratio.
fn print_loaded_table(unloaded: &LaunchReport, loaded: &LaunchReport, subscribers: usize) {
    let (u, l) = (&unloaded.timing.latency, &loaded.timing.latency);
    println!("== the control loop, sensor-to-command latency");
    println!(
        "{:<24} {:>10} {:>10} {:>10} {:>10} {:>10}",
        "", "p50 µs", "p99 µs", "p99.9 µs", "max µs", "missed %"
    );
    for (name, r) in [
        ("no subscriber", unloaded),
        (&*format!("{subscribers} subscribers"), loaded),
    ] {
        let t = &r.timing;
        println!(
            "{:<24} {:>10.1} {:>10.1} {:>10.1} {:>10.1} {:>10.3}",
            name,
            t.latency.p50_us,
            t.latency.p99_us,
            t.latency.p999_us,
            t.latency.max_us,
            100.0 * t.missed_fraction
        );
    }
    println!(
        "{:<24} {:>10.3} {:>10.3} {:>10.3} {:>10.3}",
        "ratio loaded/unloaded",
        l.p50_us / u.p50_us,
        l.p99_us / u.p99_us,
        l.p999_us / u.p999_us,
        l.max_us / u.max_us
    );
}
