//! GA tuning of the PD gains on the simulated robot (issue: GA tuning).

use std::path::{Path, PathBuf};

use rehab_analysis::tuning::{Fitness, GeneticAlgorithm, TuneJob};
use rehab_common::config::ControllerKind;

fn config_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config")
}

fn job() -> TuneJob {
    TuneJob::load(&config_dir().join("tune/default.toml")).expect("config/tune/default.toml")
}

fn paper_genes(job: &TuneJob) -> [f64; 4] {
    let pd = &job.session.controllers.pd;
    [
        pd.kp_nm_per_rad[0],
        pd.kd_nms_per_rad[0],
        pd.kp_nm_per_rad[1],
        pd.kd_nms_per_rad[1],
    ]
}

#[test]
fn tuned_gains_are_no_worse_than_the_papers_on_the_default_robot() {
    let mut job = job();
    // A smaller budget than the default (40 × 60) keeps the test short; it must still win.
    job.file.ga.population = 16;
    job.file.ga.generations = 12;
    let fitness = job.fitness();
    let bounds = job.file.bounds.genes();
    let result = GeneticAlgorithm {
        settings: &job.file.ga,
        bounds: &bounds,
    }
    .run(|g| fitness.fitness(g), |_| {})
    .unwrap();
    let paper = match fitness.fitness(&paper_genes(&job)) {
        Fitness::Value(f) => f,
        Fitness::Penalised(_) => panic!("the paper's gains must be stable on the default robot"),
    };
    assert!(
        result.best_fitness <= paper,
        "tuned {} vs paper {}",
        result.best_fitness,
        paper
    );
    assert!(result.best_fitness > 0.0 && result.best_fitness < job.file.penalty);
    assert_eq!(result.penalised, 0);
}

#[test]
fn same_seed_same_gains_with_one_and_two_threads_on_the_robot() {
    let mut job = job();
    job.file.ga.population = 8;
    job.file.ga.generations = 3;
    let fitness = job.fitness();
    let bounds = job.file.bounds.genes();
    let run = |threads| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            GeneticAlgorithm {
                settings: &job.file.ga,
                bounds: &bounds,
            }
            .run(|g| fitness.fitness(g), |_| {})
            .unwrap()
        })
    };
    assert_eq!(run(1), run(2));
}

#[test]
fn an_unstable_region_in_the_bounds_is_penalised_and_counted_not_fatal() {
    let mut job = job();
    // Kd/M·Δt well above 2 is unstable at 1 kHz; a large part of this box is.
    job.file.bounds.kp_nm_per_rad = [[0.0, 1.0e5], [0.0, 1.0e5]];
    job.file.bounds.kd_nms_per_rad = [[0.0, 5.0e3], [0.0, 5.0e3]];
    job.file.ga.population = 12;
    job.file.ga.generations = 3;
    let fitness = job.fitness();
    let bounds = job.file.bounds.genes();
    let result = GeneticAlgorithm {
        settings: &job.file.ga,
        bounds: &bounds,
    }
    .run(|g| fitness.fitness(g), |_| {})
    .unwrap();
    assert!(
        result.penalised > 0,
        "no candidate in that box was unstable?"
    );
    assert!(result.history.iter().map(|h| h.penalised).sum::<usize>() == result.penalised);
    assert!(result.best_fitness.is_finite());
    // The clearly unstable corner is penalised, not NaN.
    assert_eq!(
        fitness.fitness(&[1.0e5, 5.0e3, 1.0e5, 5.0e3]),
        Fitness::Penalised(job.file.penalty)
    );
}

#[test]
fn bad_tune_files_are_rejected_before_any_work() {
    let dir = std::env::temp_dir().join(format!("rehab-tune-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let base = std::fs::read_to_string(config_dir().join("tune/default.toml")).unwrap();
    let session = config_dir().join("session/passive.toml");
    let base = base.replace(
        "session = \"../session/passive.toml\"",
        &format!("session = {:?}", session.display().to_string()),
    );
    for (name, from, to, expect) in [
        (
            "inverted",
            "kp_nm_per_rad = [[0.0, 100.0], [0.0, 100.0]]",
            "kp_nm_per_rad = [[100.0, 0.0], [0.0, 100.0]]",
            "bounds.kp_nm_per_rad[0]",
        ),
        (
            "negative",
            "kd_nms_per_rad = [[0.0, 20.0], [0.0, 20.0]]",
            "kd_nms_per_rad = [[0.0, 20.0], [-1.0, 20.0]]",
            "must not be negative",
        ),
        (
            "population",
            "population = 40",
            "population = 0",
            "ga.population",
        ),
        (
            "rate",
            "mutation_rate = 0.2",
            "mutation_rate = 1.5",
            "ga.mutation_rate",
        ),
    ] {
        assert!(base.contains(from), "{from}");
        let path = dir.join(format!("{name}.toml"));
        std::fs::write(&path, base.replace(from, to)).unwrap();
        let e = TuneJob::load(&path).expect_err(name).to_string();
        assert!(
            e.contains(expect) && e.contains(&format!("{name}.toml")),
            "{name}: {e}"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// The GA tunes the PD the controller runs: for an assist-as-needed controller that is
/// `[assist_pd]`, so other genes give another fitness (with `[pd]` they would not).
#[test]
fn an_aan_controller_is_tuned_through_its_own_pd() {
    let job = job();
    let cfg = job.judged_session();
    let fitness = rehab_analysis::tuning::PdFitness::new(
        &cfg,
        ControllerKind::AAN_EMKEN,
        rehab_analysis::tuning::FitnessReference::Desired,
        1.0,
    );
    let pd = cfg.controllers.pd_of(ControllerKind::AAN_EMKEN);
    let own = [
        pd.kp_nm_per_rad[0],
        pd.kd_nms_per_rad[0],
        pd.kp_nm_per_rad[1],
        pd.kd_nms_per_rad[1],
    ];
    let stiffer = [own[0] * 2.0, own[1] * 1.4, own[2] * 2.0, own[3] * 1.4];
    let (a, b) = (
        fitness.evaluate(&own).unwrap(),
        fitness.evaluate(&stiffer).unwrap(),
    );
    assert!(b < a, "stiffer gains must track better: {a} vs {b}");
}

#[test]
fn the_batched_ga_equals_the_ga_one_candidate_at_a_time() {
    let mut job = job();
    // A box with stable and unstable candidates, so that some sessions leave the lanes.
    job.file.bounds.kp_nm_per_rad = [[0.0, 1.0e5], [0.0, 1.0e5]];
    job.file.bounds.kd_nms_per_rad = [[0.0, 5.0e3], [0.0, 5.0e3]];
    job.file.ga.population = 14;
    job.file.ga.generations = 4;
    let fitness = job.fitness();
    let bounds = job.file.bounds.genes();
    let ga = GeneticAlgorithm {
        settings: &job.file.ga,
        bounds: &bounds,
    };
    let alone = ga.run(|g| fitness.fitness(g), |_| {}).unwrap();
    let batched = ga
        .run_batched(|g| fitness.fitness_batch(g), |_| {})
        .unwrap();
    assert_eq!(alone, batched);
    assert!(
        alone.penalised > 0 && alone.penalised < alone.evaluations,
        "{} of {} penalised",
        alone.penalised,
        alone.evaluations
    );
    // Candidate by candidate too, the reasons included.
    let genes = [
        paper_genes(&job),
        [1.0e5, 5.0e3, 1.0e5, 5.0e3],
        [60.0, 9.0, 35.0, 7.0],
        [1.0, 0.1, 1.0, 0.1],
        [80.0, 12.0, 50.0, 9.0],
    ];
    let refs: Vec<&[f64]> = genes.iter().map(|g| g.as_slice()).collect();
    let each: Vec<_> = genes.iter().map(|g| fitness.evaluate(g)).collect();
    assert_eq!(fitness.evaluate_batch(&refs), each);
}
