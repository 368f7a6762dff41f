//! The batched simulation (`rehab_common::batch`): four 30 s sessions at 1 kHz stepped in
//! lanes, against the same four run one by one, in the same run. Both share one planned
//! exercise, as the studies do; the per-session time is the group's over four. Baseline: the
//! plant alone for the same 30,000 ticks (`session.rs`'s, repeated here so the ratio is of
//! one run). Goal (issue #23): ≤ 3 ms a session.

use std::path::Path;

use criterion::{criterion_group, criterion_main, Criterion};
use rehab_common::batch;
use rehab_common::config::{ControllerKind, SessionConfig};
use rehab_common::control::impedance::AccelerationFeedback;
use rehab_common::exercise::ExercisePlan;
use rehab_common::sim::Simulation;

fn config() -> SessionConfig {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/session/case1.toml");
    SessionConfig::load(&path).expect("config/session/case1.toml")
}

/// Four sessions of `kind` with slightly different PD gains (a GA generation's four).
fn four(cfg: &SessionConfig, kind: ControllerKind, plan: &ExercisePlan) -> Vec<Simulation> {
    (0..4)
        .map(|k| {
            let mut cfg = cfg.clone();
            cfg.controllers.pd_of_mut(kind).kp_nm_per_rad[0] += k as f64;
            let fb = AccelerationFeedback::NominalModel;
            Simulation::with_plan(&cfg, kind, fb, plan.clone()).unwrap()
        })
        .collect()
}

fn batches(c: &mut Criterion) {
    let cfg = config();
    let plan = rehab_common::assembly::exercise_plan(&cfg);
    let mut group = c.benchmark_group("four_sessions_30s_1khz");
    group.sample_size(20);
    for kind in [ControllerKind::HIPC, ControllerKind::HAIPC] {
        group.bench_function(format!("{}_in_lanes", kind.name()), |b| {
            b.iter(|| {
                let out = batch::run(four(&cfg, kind, &plan));
                assert!(out.iter().all(|o| o.batched));
                std::hint::black_box(out)
            })
        });
        group.bench_function(format!("{}_one_by_one", kind.name()), |b| {
            b.iter(|| {
                let sims = four(&cfg, kind, &plan);
                std::hint::black_box(sims.into_iter().map(batch::run_scalar).collect::<Vec<_>>())
            })
        });
    }
    group.bench_function("plant_only_baseline_x4", |b| {
        b.iter(|| {
            for _ in 0..4 {
                let mut plant = rehab_common::assembly::simulated_plant(&cfg).unwrap();
                let cmd = Default::default();
                for _ in 0..cfg.ticks() {
                    std::hint::black_box(plant.advance(Some(&cmd)));
                }
            }
        })
    });
    group.finish();
}

criterion_group!(benches, batches);
criterion_main!(benches);
