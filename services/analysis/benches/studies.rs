//! The researchers' studies at full size, timed: the GA's default job (`rehab tune
//! config/tune/default.toml`) and the default sweep (`rehab sweep`), each on a pool of
//! `STUDIES_THREADS` threads (default 2), `STUDIES_RUNS` times (default 3). Prints the wall
//! time, the sessions per second per core, how busy the cores were (process CPU time over
//! wall × threads, from /proc/self/stat) and a fingerprint of the result, so that two builds
//! timed in one run can be checked to compute the same study.
//!
//! `cargo bench -p rehab-analysis --bench studies` (BENCHMARKS.md, "The simulation's speed").

use std::path::Path;
use std::time::Instant;

use rehab_analysis::sweep::{self, Study};
use rehab_analysis::tuning::{GeneticAlgorithm, TuneJob};

fn env_usize(name: &str, default: usize) -> usize {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// This process's user + system CPU time, s (Linux: fields 14 and 15 of /proc/self/stat).
fn cpu_seconds() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    // The command name may hold spaces: count fields after its closing parenthesis.
    let rest = stat.rsplit_once(')').map_or("", |(_, r)| r);
    let f: Vec<f64> = rest
        .split_whitespace()
        .skip(11)
        .take(2)
        .filter_map(|v| v.parse().ok())
        .collect();
    f.iter().sum::<f64>() / 100.0
}

struct Timing {
    wall_s: f64,
    busy: f64,
    sessions: usize,
    fingerprint: String,
}

fn timed(threads: usize, job: impl FnOnce() -> (usize, String) + Send) -> Timing {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .expect("a thread pool");
    let (cpu0, t0) = (cpu_seconds(), Instant::now());
    let (sessions, fingerprint) = pool.install(job);
    let wall_s = t0.elapsed().as_secs_f64();
    Timing {
        wall_s,
        busy: (cpu_seconds() - cpu0) / (wall_s * threads as f64),
        sessions,
        fingerprint,
    }
}

fn tune(job: &TuneJob) -> (usize, String) {
    let fitness = job.fitness();
    let bounds = job.file.bounds.genes();
    let r = GeneticAlgorithm {
        settings: &job.file.ga,
        bounds: &bounds,
    }
    .run_batched(|g| fitness.fitness_batch(g), |_| {})
    .expect("the default job's settings are valid");
    let genes: Vec<String> = r.best_genes.iter().map(|g| format!("{g:.9}")).collect();
    (
        r.evaluations,
        format!("best {:.12} at [{}]", r.best_fitness, genes.join(", ")),
    )
}

fn sweep(study: &Study) -> (usize, String) {
    let rows = sweep::run(study, &|_| {});
    let csv: String = rows
        .iter()
        .flat_map(sweep::csv_record)
        .map(|(_, v)| v)
        .collect::<Vec<_>>()
        .join(",");
    // FNV-1a of the CSV's values: equal studies give equal fingerprints.
    let hash = csv.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ b as u64).wrapping_mul(0x0100_0000_01b3)
    });
    (
        2 * rows.len(),
        format!("{} rows, values fnv1a {hash:016x}", rows.len()),
    )
}

fn report(name: &str, threads: usize, runs: &[Timing]) {
    let mut walls: Vec<f64> = runs.iter().map(|t| t.wall_s).collect();
    walls.sort_by(f64::total_cmp);
    let best = &runs
        .iter()
        .min_by(|a, b| a.wall_s.total_cmp(&b.wall_s))
        .expect("at least one run");
    println!(
        "{name}: wall min {:.2} s, median {:.2} s over {} runs; {} sessions, {:.0} sessions/s/core, cores busy {:.0} %; {}",
        walls[0],
        walls[walls.len() / 2],
        runs.len(),
        best.sessions,
        best.sessions as f64 / best.wall_s / threads as f64,
        100.0 * best.busy,
        best.fingerprint
    );
}

fn main() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let threads = env_usize("STUDIES_THREADS", 2);
    let runs = env_usize("STUDIES_RUNS", 3).max(1);
    let job = TuneJob::load(&root.join("config/tune/default.toml")).expect("the GA's default job");
    let study = Study::load(&root.join("config/sweep/default.toml")).expect("the default sweep");
    let mut tunes = Vec::new();
    let mut sweeps = Vec::new();
    // Interleaved: a slow spell of the machine falls on both studies alike.
    for _ in 0..runs {
        tunes.push(timed(threads, || tune(&job)));
        sweeps.push(timed(threads, || sweep(&study)));
    }
    report("tune config/tune/default.toml", threads, &tunes);
    report("sweep config/sweep/default.toml", threads, &sweeps);
}
