//! `rehab sweep`: the study with a progress bar, then per grid a summary of where the saving
//! holds, where it vanishes and which points went unstable; CSV, JSON and heat maps.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use rehab_analysis::sweep::{self, describe, Row, Study};

use crate::cli::SweepArgs;

pub fn run(a: &SweepArgs) -> anyhow::Result<()> {
    let mut study = Study::load(&a.study)?;
    if let Some(seed) = a.job.seed {
        study.seed = seed;
    }
    if let Some(t) = a.job.threads {
        study.threads = t;
    }
    let dir = a
        .job
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from("out/sweep"));
    std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(study.threads)
        .build()?;
    let points = study.points().len();
    println!(
        "Sweep `{}` on `{}`: {} grids, {points} points × 2 controllers = {} sessions of {} s, seed {}, {} threads",
        a.study.display(),
        study.session.name,
        study.grids.len(),
        2 * points,
        study.session.duration_s,
        study.seed,
        pool.current_num_threads()
    );
    let bar = ProgressBar::new(points as u64);
    bar.set_style(
        ProgressStyle::with_template("{bar:30} point {pos}/{len}  [{elapsed_precise}, {eta} left]")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let started = Instant::now();
    let rows = pool.install(|| sweep::run(&study, &|done| bar.set_position(done as u64)));
    bar.finish();
    let wall = started.elapsed().as_secs_f64();
    println!(
        "{} sessions in {wall:.2} s ({:.0} sessions/s)",
        2 * rows.len(),
        2.0 * rows.len() as f64 / wall.max(1e-9)
    );
    for grid in &study.grids {
        let of_grid: Vec<&Row> = rows.iter().filter(|r| r.grid == grid.name).collect();
        print_grid_summary(&grid.name, &of_grid);
    }
    sweep::write(&rows, &study, &dir)?;
    if !a.no_plots {
        for f in sweep::heat_maps(&study, &rows, &dir)? {
            println!("wrote {}", f.display());
        }
    }
    println!("sweep.csv and sweep.json in {}", dir.display());
    Ok(())
}

/// The range of the saving over a grid, its extremes, and the unstable points.
fn print_grid_summary(name: &str, rows: &[&Row]) {
    let stable: Vec<&&Row> = rows
        .iter()
        .filter(|r| !(r.hipc.unstable() || r.haipc.unstable()))
        .collect();
    let by = |r: &&&Row| r.control_tau_reduction_pct;
    let lo = stable.iter().min_by(|a, b| by(a).total_cmp(&by(b)));
    let hi = stable.iter().max_by(|a, b| by(a).total_cmp(&by(b)));
    println!(
        "grid `{name}`: {} points, {} stable",
        rows.len(),
        stable.len()
    );
    if let (Some(lo), Some(hi)) = (lo, hi) {
        println!(
            "  control-τ reduction from {:+.1} % ({}) to {:+.1} % ({})",
            lo.control_tau_reduction_pct,
            varied(lo),
            hi.control_tau_reduction_pct,
            varied(hi)
        );
    }
    let negative = stable
        .iter()
        .filter(|r| {
            r.d_hat_range
                .iter()
                .chain(&r.k_hat_range)
                .any(|[lo, _]| *lo < 0.0)
        })
        .count();
    println!("  HAIPC's D̂ or K̂ went negative at {negative} stable points");
    for r in rows
        .iter()
        .filter(|r| r.hipc.unstable() || r.haipc.unstable())
    {
        let why = |c: &sweep::ControllerResult| {
            c.protective_stop
                .clone()
                .unwrap_or_else(|| format!("{} non-finite ticks", c.non_finite_ticks))
        };
        println!(
            "  UNSTABLE at {}: HIPC {}, HAIPC {}",
            varied(r),
            if r.hipc.unstable() {
                why(&r.hipc)
            } else {
                "ok".into()
            },
            if r.haipc.unstable() {
                why(&r.haipc)
            } else {
                "ok".into()
            },
        );
    }
}

/// The grid's axes at the point, as `axis=value`.
fn varied(r: &Row) -> String {
    describe(&r.point)
}
