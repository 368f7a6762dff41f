//! `rehab bench loop`: the process group in real time, its per-tick sensor-to-command latency
//! beside a baseline measured in the same run and placement — the same three-hop chain with
//! stages that do no work (the transport's floor) — so the cost the product adds is a ratio.

use std::path::Path;

use rehab_common::config::{LoopMode, PlacementConfig};
use rehab_services::report;
use rehab_services::supervisor::{self, LaunchOptions, LaunchReport};

pub fn run_loop(
    session: &Path,
    rate: f64,
    seconds: f64,
    cpu: i64,
    rt_priority: u8,
    prefix: Option<String>,
) -> anyhow::Result<()> {
    if !(rate.is_finite() && rate > 0.0 && rate <= 10_000.0) {
        anyhow::bail!("--rate must be in (0, 10000] Hz, got {rate}");
    }
    if !(seconds.is_finite() && seconds > 0.0) {
        anyhow::bail!("--seconds must be positive, got {seconds}");
    }
    let cpu = (cpu >= 0).then_some(cpu as usize);
    let placement = PlacementConfig {
        plant_cpu: cpu,
        estimator_cpu: cpu,
        controller_cpu: cpu,
        // The supervisor off the loop's core (see PlacementConfig::supervisor_cpu).
        supervisor_cpu: cpu.map(|c| if c == 0 { 1 } else { 0 }),
        rt_priority,
        require_rt: false,
    };
    let prefix = prefix.unwrap_or_else(|| format!("rehab_bench_{}_", std::process::id()));
    let run = |null: bool, tag: &str| -> anyhow::Result<LaunchReport> {
        supervisor::launch(&LaunchOptions {
            session: session.to_path_buf(),
            prefix: Some(format!("{prefix}{tag}_")),
            mode: Some(LoopMode::Realtime),
            out: Some(std::path::PathBuf::from(format!("out/bench-loop-{tag}"))),
            null,
            placement: Some(placement.clone()),
            duration_s: Some(seconds),
            period_s: Some(1.0 / rate),
            no_telemetry: true,
            ..Default::default()
        })
    };
    println!("rehab bench loop: {rate} Hz for {seconds} s, placement CPU {cpu:?}, SCHED_FIFO {rt_priority}");
    let floor = run(true, "floor")?;
    let product = run(false, "product")?;
    for (name, r) in [
        ("baseline (null stages, the transport's floor)", &floor),
        ("product (ESO + controller + plant)", &product),
    ] {
        println!("== {name}");
        println!("{}", report::launch_summary(r));
    }
    let (f, p) = (&floor.timing.latency, &product.timing.latency);
    let cpu_sum = |r: &LaunchReport| {
        r.processes
            .iter()
            .map(|c| c.cpu_percent_of_one_core)
            .sum::<f64>()
    };
    println!(
        "{:<28} {:>10} {:>10} {:>10} {:>10} {:>10} {:>12}",
        "", "p50 µs", "p99 µs", "p99.9 µs", "max µs", "missed %", "CPU % core"
    );
    for (name, r) in [("floor", &floor), ("product", &product)] {
        let l = &r.timing.latency;
        println!(
            "{:<28} {:>10.1} {:>10.1} {:>10.1} {:>10.1} {:>10.3} {:>12.1}",
            name,
            l.p50_us,
            l.p99_us,
            l.p999_us,
            l.max_us,
            100.0 * r.timing.missed_fraction,
            cpu_sum(r)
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
    if product.outcome != supervisor::Outcome::Finished
        || floor.outcome != supervisor::Outcome::Finished
    {
        anyhow::bail!(
            "a run did not finish: floor {:?}, product {:?}",
            floor.outcome,
            product.outcome
        );
    }
    Ok(())
}
