//! Genetic-algorithm tuning of the PD gains (paper §3.1, eqs. 17–18).
//!
//! The paper tunes Kp and Kd per joint by a GA that minimises eq. 18,
//! `J = Σ_t (|e_x(t)| + |e_y(t)|)`, the Cartesian end-point IAE; we report it as
//! `Σ(|e_x| + |e_y|)·Δt` (ERRATA: SAE as ∫|x|dt). The error is taken against the admittance's
//! desired trajectory p(θ_d) by default — what the PD actually tracks — or against the
//! exercise p(θ_r).
//!
//! The engine ([`GeneticAlgorithm`]) is generic over the fitness function. It is
//! deterministic for a given seed whatever the number of threads: every random draw
//! (initialisation, selection, crossover, mutation) happens in order on the calling thread
//! from one seeded ChaCha stream; only the fitness evaluations, pure functions of the genes,
//! run in parallel, and their results are collected in population order.
//!
//! Operators: tournament selection, blend (BLX-α) crossover, Gaussian mutation scaled to each
//! gene's range and clamped to the bounds, elitism (the best individuals survive unchanged and
//! are not re-evaluated).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use rehab_common::batch::{self, Outcome};
use rehab_common::config::{ControllerKind, SessionConfig};
use rehab_common::control::impedance::AccelerationFeedback;
use rehab_common::exercise::ExercisePlan;
use rehab_common::robot::RobotModel;
use rehab_common::samples::v;
use rehab_common::sim::Simulation;

/// GA settings (validated by [`GaSettings::validate`] before any work starts).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GaSettings {
    /// Individuals per generation.
    pub population: usize,
    /// Generations to run.
    pub generations: usize,
    /// Individuals per tournament.
    pub tournament_size: usize,
    /// Probability that two parents are blended (else the first is copied).
    pub crossover_rate: f64,
    /// BLX-α: children may fall up to α·|p1 − p2| outside the parents' interval.
    pub blend_alpha: f64,
    /// Probability that a gene is mutated.
    pub mutation_rate: f64,
    /// Mutation standard deviation as a fraction of the gene's range.
    pub mutation_scale: f64,
    /// Best individuals copied unchanged into the next generation.
    pub elitism: usize,
    /// Seed of the GA's random choices (a run replays to the bit).
    pub seed: u64,
}

/// What is wrong with the GA's settings: the field and the rule.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field}: {rule}")]
pub struct SettingsError {
    /// The field.
    pub field: String,
    /// The rule it breaks.
    pub rule: String,
}

fn bad(field: &str, rule: String) -> SettingsError {
    SettingsError {
        field: field.into(),
        rule,
    }
}

impl GaSettings {
    /// Checks the settings against the genes' bounds; the error names the field and the rule.
    pub fn validate(&self, bounds: &[(f64, f64)]) -> Result<(), SettingsError> {
        if self.population < 2 {
            return Err(bad(
                "ga.population",
                format!("must be at least 2, got {}", self.population),
            ));
        }
        if self.generations == 0 {
            return Err(bad("ga.generations", "must be at least 1".into()));
        }
        if self.tournament_size == 0 || self.tournament_size > self.population {
            return Err(bad(
                "ga.tournament_size",
                format!("must be between 1 and the population ({})", self.population),
            ));
        }
        if self.elitism >= self.population {
            return Err(bad(
                "ga.elitism",
                format!("must be below the population ({})", self.population),
            ));
        }
        for (name, p) in [
            ("ga.crossover_rate", self.crossover_rate),
            ("ga.mutation_rate", self.mutation_rate),
        ] {
            if !(0.0..=1.0).contains(&p) {
                return Err(bad(
                    name,
                    format!("must be a probability in [0, 1], got {p}"),
                ));
            }
        }
        if !(self.mutation_scale.is_finite() && self.mutation_scale >= 0.0) {
            return Err(bad(
                "ga.mutation_scale",
                format!("must be zero or positive, got {}", self.mutation_scale),
            ));
        }
        if !(self.blend_alpha.is_finite() && self.blend_alpha >= 0.0) {
            return Err(bad(
                "ga.blend_alpha",
                format!("must be zero or positive, got {}", self.blend_alpha),
            ));
        }
        if bounds.is_empty() {
            return Err(bad("bounds", "at least one gene is needed".into()));
        }
        for (i, &(lo, hi)) in bounds.iter().enumerate() {
            if !(lo.is_finite() && hi.is_finite()) || lo > hi {
                return Err(bad(
                    &format!("bounds[{i}]"),
                    format!("needs finite min ≤ max, got [{lo}, {hi}]"),
                ));
            }
        }
        Ok(())
    }
}

/// What one generation ended with.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct GenerationStats {
    /// The generation, from 0.
    pub generation: usize,
    /// The best fitness so far.
    pub best: f64,
    /// The generation's median fitness.
    pub median: f64,
    /// Candidates of this generation that were evaluated and came back penalised.
    pub penalised: usize,
}

/// What the GA found: the best genes and their fitness, and every generation's figures.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct GaResult {
    /// The best genes, in the bounds' order.
    pub best_genes: Vec<f64>,
    /// Their fitness.
    pub best_fitness: f64,
    /// Every generation's figures, in order.
    pub history: Vec<GenerationStats>,
    /// Evaluations in all.
    pub evaluations: usize,
    /// The evaluations that were penalised.
    pub penalised: usize,
}

/// A fitness value: `Ok(f)` to minimise, or a penalised (unstable) candidate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Fitness {
    /// A stable candidate's fitness.
    Value(f64),
    /// An unstable candidate's: the penalty.
    Penalised(f64),
}

impl Fitness {
    /// The number, either way (to minimise).
    pub fn value(self) -> f64 {
        match self {
            Fitness::Value(f) | Fitness::Penalised(f) => f,
        }
    }
}

/// Candidates a task of the GA's pool evaluates together: one batch of SIMD lanes
/// ([`rehab_common::batch`]).
pub const BATCH: usize = rehab_common::batch::lanes::LANES;

/// The candidates `to_eval` of the population, [`BATCH`] to a task of the current pool.
fn evaluate<F>(fitness: &F, population: &[Vec<f64>], to_eval: &[usize]) -> Vec<Fitness>
where
    F: Fn(&[&[f64]]) -> Vec<Fitness> + Sync,
{
    to_eval
        .par_chunks(BATCH)
        .flat_map_iter(|chunk| {
            let genes: Vec<&[f64]> = chunk.iter().map(|&i| population[i].as_slice()).collect();
            fitness(&genes)
        })
        .collect()
}

/// The genetic algorithm: tournament selection, BLX-α crossover, Gaussian mutation, elitism.
pub struct GeneticAlgorithm<'a> {
    /// Its settings.
    pub settings: &'a GaSettings,
    /// Each gene's [min, max].
    pub bounds: &'a [(f64, f64)],
}

impl GeneticAlgorithm<'_> {
    /// Runs the GA. `fitness` must be a pure function of the genes. `on_generation` is called
    /// after every generation (for progress display). Uses the current rayon pool.
    pub fn run<F, G>(&self, fitness: F, on_generation: G) -> Result<GaResult, SettingsError>
    where
        F: Fn(&[f64]) -> Fitness + Sync,
        G: FnMut(&GenerationStats),
    {
        self.run_batched(
            |batch: &[&[f64]]| batch.iter().map(|genes| fitness(genes)).collect(),
            on_generation,
        )
    }

    /// As [`GeneticAlgorithm::run`], the fitness taking the candidates [`BATCH`] at a time
    /// (each task of the pool one batch): `fitness` must give each candidate's fitness as
    /// alone, in order. The result is [`GeneticAlgorithm::run`]'s with the same function.
    pub fn run_batched<F, G>(
        &self,
        fitness: F,
        mut on_generation: G,
    ) -> Result<GaResult, SettingsError>
    where
        F: Fn(&[&[f64]]) -> Vec<Fitness> + Sync,
        G: FnMut(&GenerationStats),
    {
        let s = self.settings;
        s.validate(self.bounds)?;
        let mut rng = ChaCha8Rng::seed_from_u64(s.seed);
        let mut population: Vec<Vec<f64>> = (0..s.population)
            .map(|_| {
                self.bounds
                    .iter()
                    .map(|&(lo, hi)| if hi > lo { rng.gen_range(lo..=hi) } else { lo })
                    .collect()
            })
            .collect();
        // Fitness known for the elites carried over (None: to evaluate).
        let mut known: Vec<Option<Fitness>> = vec![None; s.population];
        let mut history = Vec::with_capacity(s.generations);
        let (mut evaluations, mut penalised_total) = (0usize, 0usize);
        let mut best: (Vec<f64>, f64) = (population[0].clone(), f64::INFINITY);

        for generation in 0..s.generations {
            let to_eval: Vec<usize> = (0..s.population).filter(|&i| known[i].is_none()).collect();
            let results = evaluate(&fitness, &population, &to_eval);
            let mut penalised = 0;
            for (&i, f) in to_eval.iter().zip(results) {
                penalised += matches!(f, Fitness::Penalised(_)) as usize;
                known[i] = Some(f);
            }
            evaluations += to_eval.len();
            penalised_total += penalised;
            let scores: Vec<f64> = known
                .iter()
                .map(|f| f.map_or(f64::INFINITY, Fitness::value))
                .collect();
            let mut order: Vec<usize> = (0..s.population).collect();
            order.sort_by(|&a, &b| scores[a].total_cmp(&scores[b]).then(a.cmp(&b)));
            if scores[order[0]] < best.1 {
                best = (population[order[0]].clone(), scores[order[0]]);
            }
            let stats = GenerationStats {
                generation,
                best: scores[order[0]],
                median: scores[order[s.population / 2]],
                penalised,
            };
            history.push(stats);
            on_generation(&stats);
            if generation + 1 == s.generations {
                break;
            }

            (population, known) = self.breed(&population, &known, &scores, &order, &mut rng);
        }
        Ok(GaResult {
            best_genes: best.0,
            best_fitness: best.1,
            history,
            evaluations,
            penalised: penalised_total,
        })
    }

    /// The next generation: the elites carried over with their fitness, the rest bred by
    /// tournament selection, blend (BLX-α) crossover and Gaussian mutation, clamped to the
    /// bounds. `order` ranks the current population by `scores`, best first.
    fn breed(
        &self,
        population: &[Vec<f64>],
        known: &[Option<Fitness>],
        scores: &[f64],
        order: &[usize],
        rng: &mut ChaCha8Rng,
    ) -> (Vec<Vec<f64>>, Vec<Option<Fitness>>) {
        let s = self.settings;
        let mut next: Vec<Vec<f64>> = Vec::with_capacity(s.population);
        let mut next_known: Vec<Option<Fitness>> = Vec::with_capacity(s.population);
        for &i in order.iter().take(s.elitism) {
            next.push(population[i].clone());
            next_known.push(known[i]);
        }
        let tournament = |rng: &mut ChaCha8Rng| -> usize {
            let mut winner = rng.gen_range(0..s.population);
            for _ in 1..s.tournament_size {
                let c = rng.gen_range(0..s.population);
                if scores[c] < scores[winner] || (scores[c] == scores[winner] && c < winner) {
                    winner = c;
                }
            }
            winner
        };
        while next.len() < s.population {
            let p1 = &population[tournament(rng)];
            let p2 = &population[tournament(rng)];
            let crossover = rng.gen_bool(s.crossover_rate);
            let mut child: Vec<f64> = (0..self.bounds.len())
                .map(|g| {
                    if crossover {
                        let (a, b) = (p1[g].min(p2[g]), p1[g].max(p2[g]));
                        let spread = (b - a) * s.blend_alpha;
                        let u: f64 = rng.gen();
                        a - spread + u * (b - a + 2.0 * spread)
                    } else {
                        p1[g]
                    }
                })
                .collect();
            for (g, gene) in child.iter_mut().enumerate() {
                let (lo, hi) = self.bounds[g];
                if rng.gen_bool(s.mutation_rate) {
                    // A Gaussian step scaled to the range.
                    let z: f64 = rng.sample(StandardNormal);
                    *gene += z * s.mutation_scale * (hi - lo);
                }
                *gene = gene.clamp(lo, hi);
            }
            next.push(child);
            next_known.push(None);
        }
        (next, next_known)
    }
}

/// Which end point the fitness compares the arm with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FitnessReference {
    /// p(θ_d): the admittance's desired trajectory, what the PD tracks (default).
    Desired,
    /// p(θ_r): the exercise itself (includes the admittance's lag, which no PD can remove).
    Exercise,
}

/// Evaluates PD gains [Kp1, Kd1, Kp2, Kd2] on a session: eq. 18's Cartesian IAE.
pub struct PdFitness {
    cfg: SessionConfig,
    kind: ControllerKind,
    reference: FitnessReference,
    plan: ExercisePlan,
    /// Fitness of an unstable candidate.
    pub penalty: f64,
}

/// Why a candidate was penalised.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Instability {
    /// A value or the IAE became non-finite.
    NonFinite,
    /// The plant entered protective stop.
    ProtectiveStop,
    /// A limit of the controller or of the plant shaped a command.
    LimitReached,
}

impl PdFitness {
    /// The fitness of PD gains for this controller on this session (`penalty` for an unstable
    /// candidate); the exercise planned once for every candidate.
    pub fn new(
        cfg: &SessionConfig,
        kind: ControllerKind,
        reference: FitnessReference,
        penalty: f64,
    ) -> PdFitness {
        let plan = rehab_common::assembly::exercise_plan(cfg);
        PdFitness {
            cfg: cfg.clone(),
            kind,
            reference,
            plan,
            penalty,
        }
    }

    /// The session with the given gains, ready to run.
    fn simulation(&self, genes: &[f64]) -> Result<Simulation, Instability> {
        let mut cfg = self.cfg.clone();
        let pd = cfg.controllers.pd_of_mut(self.kind);
        pd.kp_nm_per_rad = [genes[0], genes[2]];
        pd.kd_nms_per_rad = [genes[1], genes[3]];
        let mut sim = Simulation::with_plan(
            &cfg,
            self.kind,
            AccelerationFeedback::NominalModel,
            self.plan.clone(),
        )
        .map_err(|_| Instability::NonFinite)?;
        sim.stop_at_protective_stop = true;
        Ok(sim)
    }

    /// A run's IAE (eq. 18, against the configured reference), or why it was unstable.
    fn judge(&self, o: &Outcome) -> Result<f64, Instability> {
        let iae = match self.reference {
            FitnessReference::Desired => o.iae_desired,
            FitnessReference::Exercise => o.iae_reference,
        };
        let m = &o.metrics;
        if !iae.is_finite() || m.non_finite_ticks > 0 {
            return Err(Instability::NonFinite);
        }
        if o.protective_stop {
            return Err(Instability::ProtectiveStop);
        }
        if m.controller_limited_ticks > 0 || m.plant_limited_ticks > 0 {
            return Err(Instability::LimitReached);
        }
        Ok(iae)
    }

    /// Runs the session with the given gains: Ok(IAE) or why it was unstable.
    pub fn evaluate(&self, genes: &[f64]) -> Result<f64, Instability> {
        self.judge(&batch::run_scalar(self.simulation(genes)?))
    }

    /// [`PdFitness::evaluate`] of several candidates, their sessions run together by the
    /// batch (each the same result as alone).
    pub fn evaluate_batch(&self, genes: &[&[f64]]) -> Vec<Result<f64, Instability>> {
        // Per candidate, why its session did not build (None: it built and is in `built`).
        let mut failed = Vec::with_capacity(genes.len());
        let mut built = Vec::with_capacity(genes.len());
        for g in genes {
            match self.simulation(g) {
                Ok(sim) => {
                    built.push(sim);
                    failed.push(None);
                }
                Err(e) => failed.push(Some(e)),
            }
        }
        let mut outcomes = batch::run(built).into_iter();
        failed
            .into_iter()
            .map(|f| match f {
                Some(e) => Err(e),
                None => outcomes
                    .next()
                    .map_or(Err(Instability::NonFinite), |o| self.judge(&o)),
            })
            .collect()
    }

    /// The fitness of one candidate's genes.
    pub fn fitness(&self, genes: &[f64]) -> Fitness {
        self.to_fitness(self.evaluate(genes))
    }

    /// [`PdFitness::fitness`] of several candidates through the batch.
    pub fn fitness_batch(&self, genes: &[&[f64]]) -> Vec<Fitness> {
        self.evaluate_batch(genes)
            .into_iter()
            .map(|r| self.to_fitness(r))
            .collect()
    }

    fn to_fitness(&self, r: Result<f64, Instability>) -> Fitness {
        match r {
            Ok(f) => Fitness::Value(f),
            Err(_) => Fitness::Penalised(self.penalty),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn settings(seed: u64) -> GaSettings {
        GaSettings {
            population: 60,
            generations: 150,
            tournament_size: 3,
            crossover_rate: 0.9,
            blend_alpha: 0.3,
            mutation_rate: 0.2,
            mutation_scale: 0.05,
            elitism: 2,
            seed,
        }
    }

    fn rastrigin(x: &[f64]) -> Fitness {
        let pi2 = 2.0 * std::f64::consts::PI;
        Fitness::Value(
            10.0 * x.len() as f64
                + x.iter()
                    .map(|v| v * v - 10.0 * (pi2 * v).cos())
                    .sum::<f64>(),
        )
    }

    #[test]
    fn finds_the_optimum_of_rastrigin_in_four_dimensions() {
        let bounds = [(-5.12, 5.12); 4];
        let s = settings(42);
        let r = GeneticAlgorithm {
            settings: &s,
            bounds: &bounds,
        }
        .run(rastrigin, |_| {})
        .unwrap();
        // Global minimum 0 at the origin; the nearest local minima are at ≈ 1 (one coordinate ±1).
        assert!(r.best_fitness < 0.5, "best {}", r.best_fitness);
        assert!(
            r.best_genes.iter().all(|g| g.abs() < 0.05),
            "{:?}",
            r.best_genes
        );
        // Best-so-far never worsens (elitism).
        assert!(r.history.windows(2).all(|w| w[1].best <= w[0].best));
    }

    #[test]
    fn same_seed_same_result_on_one_and_two_threads() {
        let bounds = [(-5.12, 5.12); 4];
        let mut s = settings(7);
        s.generations = 30;
        let run = |s: &GaSettings, threads| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| {
                GeneticAlgorithm {
                    settings: s,
                    bounds: &bounds,
                }
                .run(rastrigin, |_| {})
                .unwrap()
            })
        };
        let (one, two) = (run(&s, 1), run(&s, 2));
        assert_eq!(one, two);
        // A different seed gives a different search (the test could fail).
        s.seed = 8;
        assert_ne!(run(&s, 2).best_genes, one.best_genes);
    }

    #[test]
    fn bad_settings_are_rejected_before_any_work() {
        let bounds = [(0.0, 100.0), (0.0, 20.0)];
        let calls = std::sync::atomic::AtomicUsize::new(0);
        let f = |_: &[f64]| {
            calls.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
            Fitness::Value(0.0)
        };
        let mut s = settings(1);
        s.population = 0;
        let e = GeneticAlgorithm {
            settings: &s,
            bounds: &bounds,
        }
        .run(f, |_| {})
        .unwrap_err();
        assert_eq!(e.field, "ga.population");
        let s = settings(1);
        let e = GeneticAlgorithm {
            settings: &s,
            bounds: &[(10.0, 1.0)],
        }
        .run(f, |_| {})
        .unwrap_err();
        assert!(
            e.to_string().contains("bounds[0]") && e.to_string().contains("min ≤ max"),
            "{e}"
        );
        assert_eq!(calls.load(std::sync::atomic::Ordering::SeqCst), 0);
    }
}

/// The tune file as written (`config/tune/*.toml`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TuneFile {
    /// Session to evaluate candidates on, relative to the tune file.
    pub session: std::path::PathBuf,
    /// Which controller wraps the PD.
    pub controller: ControllerKind,
    /// Whether the IAE is against p(θ_d) or p(θ_r).
    pub fitness_reference: FitnessReference,
    /// Fitness given to an unstable candidate.
    pub penalty: f64,
    /// Worker threads; 0 uses every core.
    pub threads: usize,
    /// The genes' search bounds.
    pub bounds: GainBounds,
    /// The GA's settings.
    pub ga: GaSettings,
}

/// Search bounds per joint, [min, max].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GainBounds {
    /// K_p's [min, max] per joint, N·m/rad.
    pub kp_nm_per_rad: [[f64; 2]; 2],
    /// K_d's [min, max] per joint, N·m·s/rad.
    pub kd_nms_per_rad: [[f64; 2]; 2],
}

impl GainBounds {
    /// Gene order [Kp1, Kd1, Kp2, Kd2].
    pub fn genes(&self) -> [(f64, f64); 4] {
        let (p, d) = (self.kp_nm_per_rad, self.kd_nms_per_rad);
        [
            (p[0][0], p[0][1]),
            (d[0][0], d[0][1]),
            (p[1][0], p[1][1]),
            (d[1][0], d[1][1]),
        ]
    }
}

/// A loaded and validated tuning job.
#[derive(Debug, Clone)]
pub struct TuneJob {
    /// The tune file as written.
    pub file: TuneFile,
    /// Its session, loaded and validated.
    pub session: SessionConfig,
}

impl TuneJob {
    /// Loads a tune file and its session; the error names the file, the field and the rule.
    pub fn load(path: &std::path::Path) -> Result<TuneJob, rehab_common::config::ConfigError> {
        let err = |field: &str, rule: String| rehab_common::config::ConfigError {
            file: path.to_path_buf(),
            field: field.into(),
            rule,
        };
        let text = std::fs::read_to_string(path)
            .map_err(|e| err("(file)", format!("cannot be read: {e}")))?;
        let file: TuneFile =
            toml::from_str(&text).map_err(|e| err("(syntax)", e.message().to_string()))?;
        let g = &file.bounds;
        for (name, b) in [
            ("bounds.kp_nm_per_rad", g.kp_nm_per_rad),
            ("bounds.kd_nms_per_rad", g.kd_nms_per_rad),
        ] {
            for (j, [lo, hi]) in b.iter().enumerate() {
                if !(lo.is_finite() && hi.is_finite()) {
                    return Err(err(&format!("{name}[{j}]"), "must be finite".into()));
                }
                if *lo < 0.0 {
                    return Err(err(
                        &format!("{name}[{j}]"),
                        format!("gains must not be negative, got min {lo}"),
                    ));
                }
                if lo > hi {
                    return Err(err(
                        &format!("{name}[{j}]"),
                        format!("min {lo} is above max {hi}"),
                    ));
                }
            }
        }
        if !(file.penalty.is_finite() && file.penalty > 0.0) {
            return Err(err(
                "penalty",
                format!("must be positive, got {}", file.penalty),
            ));
        }
        if file.threads > 1024 {
            return Err(err(
                "threads",
                format!("at most 1024, got {}", file.threads),
            ));
        }
        file.ga
            .validate(&g.genes())
            .map_err(|e| err(&e.field, e.rule))?;
        let dir = path.parent().unwrap_or_else(|| std::path::Path::new("."));
        let session = SessionConfig::load(&dir.join(&file.session))?;
        Ok(TuneJob { file, session })
    }

    /// The fitness evaluator, on [`TuneJob::judged_session`].
    pub fn fitness(&self) -> PdFitness {
        PdFitness::new(
            &self.judged_session(),
            self.file.controller,
            self.file.fitness_reference,
            self.file.penalty,
        )
    }

    /// The session with the ESO's bandwidth pinned to the one the session's own PD gains give
    /// (ω_c = √(Kp/M_ii)), so that every candidate is judged with the same observer.
    pub fn judged_session(&self) -> SessionConfig {
        let mut cfg = self.session.clone();
        if cfg.controllers.eso.crossover_rad_s.is_none() {
            let model = RobotModel::new(&cfg.robot);
            let gains = rehab_common::estimator::EsoGains::from_config(
                &cfg.controllers.eso,
                &model,
                cfg.controllers.pd.kp_nm_per_rad,
                v(cfg.controllers.nominal_posture_rad),
            );
            let w = gains.omega_obs / cfg.controllers.eso.bandwidth_multiplier;
            cfg.controllers.eso.crossover_rad_s = Some([w[0], w[1]]);
        }
        cfg
    }
}
