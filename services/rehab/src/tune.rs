//! `rehab tune`: the GA over the PD gains, with a progress bar, the paper's gains as the
//! comparison, a loadable controllers file and a PNG of best and median fitness.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use rehab_analysis::plots::{self, Panel, Series};
use rehab_analysis::tuning::{Fitness, GaResult, GenerationStats, GeneticAlgorithm, TuneJob};
use rehab_common::config::ControllerKind;
use rehab_common::control::registry::PdSection;

pub fn run(
    path: &Path,
    out: Option<PathBuf>,
    seed: Option<u64>,
    threads: Option<usize>,
) -> anyhow::Result<()> {
    let mut job = TuneJob::load(path)?;
    if let Some(seed) = seed {
        job.file.ga.seed = seed;
    }
    if let Some(t) = threads {
        job.file.threads = t;
    }
    let dir = out.unwrap_or_else(|| PathBuf::from("out/tune"));
    std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let fitness = job.fitness();
    let bounds = job.file.bounds.genes();
    let ga = &job.file.ga;
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(job.file.threads)
        .build()?;
    println!(
        "Tuning Kp, Kd per joint inside {} on `{}`: population {} × {} generations, seed {}, {} threads",
        job.file.controller.name(),
        job.session.name,
        ga.population,
        ga.generations,
        ga.seed,
        pool.current_num_threads()
    );
    let bar = ProgressBar::new(ga.generations as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{bar:30} gen {pos}/{len}  {msg}  [{elapsed_precise}, {eta} left]",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let started = Instant::now();
    let result = pool.install(|| {
        GeneticAlgorithm {
            settings: ga,
            bounds: &bounds,
        }
        .run_batched(
            |genes| fitness.fitness_batch(genes),
            |g| {
                bar.set_message(format!(
                    "best {:.6}  median {:.6}  penalised {}",
                    g.best, g.median, g.penalised
                ));
                bar.inc(1);
            },
        )
    })?;
    bar.finish();
    print_result(&job, &result, started.elapsed());
    write_outputs(path, &job, &result, &dir)
}

/// The best gains against the paper's on the same session.
fn print_result(job: &TuneJob, result: &GaResult, wall: std::time::Duration) {
    let fitness = job.fitness();
    let pd = job.session.controllers.pd_of(job.file.controller);
    let paper = [
        pd.kp_nm_per_rad[0],
        pd.kd_nms_per_rad[0],
        pd.kp_nm_per_rad[1],
        pd.kd_nms_per_rad[1],
    ];
    let paper_fitness = match fitness.fitness(&paper) {
        Fitness::Value(f) => format!("{f:.6} m·s"),
        Fitness::Penalised(_) => "unstable (penalised)".into(),
    };
    let g = &result.best_genes;
    println!(
        "{} evaluations in {:.2} s ({} penalised as unstable)",
        result.evaluations,
        wall.as_secs_f64(),
        result.penalised
    );
    println!(
        "best:         joint 1 Kp = {:.4}, Kd = {:.4};  joint 2 Kp = {:.4}, Kd = {:.4}",
        g[0], g[1], g[2], g[3]
    );
    println!(
        "              fitness (eq. 18, Σ(|e_x|+|e_y|)·Δt) = {:.6} m·s",
        result.best_fitness
    );
    println!(
        "{}: joint 1 Kp = {:.4}, Kd = {:.4};  joint 2 Kp = {:.4}, Kd = {:.4}",
        gains_origin(job.file.controller),
        paper[0],
        paper[1],
        paper[2],
        paper[3]
    );
    println!("              fitness on the same session = {paper_fitness}");
}

/// Where the session's own gains come from: the paper's GA for its controllers, the config's
/// `[assist_pd]` for the others.
fn gains_origin(kind: ControllerKind) -> &'static str {
    match kind.entry().pd {
        PdSection::Paper => "paper's gains",
        PdSection::Assist => "[assist_pd]",
    }
}

/// The loadable controllers file, the result as JSON, and the fitness plot.
fn write_outputs(path: &Path, job: &TuneJob, result: &GaResult, dir: &Path) -> anyhow::Result<()> {
    let (g, ga) = (&result.best_genes, &job.file.ga);
    let mut tuned = job.judged_session();
    let pd = tuned.controllers.pd_of_mut(job.file.controller);
    pd.kp_nm_per_rad = [g[0], g[2]];
    pd.kd_nms_per_rad = [g[1], g[3]];
    tuned.controllers.eso.crossover_rad_s = job.judged_session().controllers.eso.crossover_rad_s;
    let snippet = dir.join("controllers.toml");
    std::fs::write(
        &snippet,
        format!(
            "# PD gains tuned by `rehab tune {}` (seed {}, fitness {:.6} m·s); the rest as in {}.\n\
             # The ESO bandwidth is pinned to the one the candidates were judged with.\n{}",
            path.display(),
            ga.seed,
            result.best_fitness,
            job.session.sources.controllers.display(),
            tuned.controllers_toml()
        ),
    )?;
    std::fs::write(
        dir.join("tuning.json"),
        serde_json::to_string_pretty(&result)?,
    )?;
    let history = |f: fn(&GenerationStats) -> f64| -> Vec<(f64, f64)> {
        result
            .history
            .iter()
            .map(|h| (h.generation as f64, f(h)))
            .collect()
    };
    plots::draw(
        &dir.join("fitness.png"),
        &[Panel {
            title: "GA fitness per generation (eq. 18)".into(),
            x_label: "generation".into(),
            y_label: "Σ(|e_x|+|e_y|)·Δt [m·s]".into(),
            series: vec![
                Series {
                    name: "best".into(),
                    color: plots::HAIPC,
                    points: history(|h| h.best),
                },
                Series {
                    name: "median".into(),
                    color: plots::HIPC,
                    points: history(|h| h.median.min(h.best * 50.0)),
                },
            ],
        }],
    )?;
    println!(
        "wrote {} (load it with `rehab compare --controllers-file {}`), tuning.json and fitness.png",
        snippet.display(),
        snippet.display()
    );
    Ok(())
}
