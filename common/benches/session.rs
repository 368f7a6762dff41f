//! One 30 s session at 1 kHz per controller, built from scratch (the exercise planned) and
//! run with its metrics. Goal: ≥ 10,000× real time, a session in ≤ 3 ms (BENCHMARKS.md, "The
//! simulation's speed"). Baseline in the same run: the plant alone (RK4 + patient, behind the
//! enforcement layer) for the same 30,000 ticks. `scripts/bench-against REV` runs it beside an
//! earlier commit's build.

use std::path::Path;

use criterion::{criterion_group, criterion_main, Criterion};
use rehab_common::config::{ControllerKind, SessionConfig};
use rehab_common::sim::Simulation;

fn config() -> SessionConfig {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/session/case1.toml");
    SessionConfig::load(&path).expect("config/session/case1.toml")
}

/// A controller by its id, through serde: `scripts/bench-against` builds this file against
/// earlier commits too, whose `ControllerKind` was an enum without the registry's constants.
fn controller(id: &str) -> ControllerKind {
    serde::Deserialize::deserialize(toml::Value::String(id.into())).expect("a controller id")
}

fn sessions(c: &mut Criterion) {
    let cfg = config();
    let mut group = c.benchmark_group("session_30s_1khz");
    group.sample_size(30);
    for kind in [controller("hipc"), controller("haipc")] {
        group.bench_function(kind.name(), |b| {
            b.iter(|| {
                let mut sim = Simulation::new(&cfg, kind).unwrap();
                std::hint::black_box(sim.run(|_| {}))
            })
        });
    }
    group.bench_function("construction_only", |b| {
        b.iter(|| std::hint::black_box(Simulation::new(&cfg, controller("haipc")).unwrap()))
    });
    group.bench_function("plant_only_baseline", |b| {
        b.iter(|| {
            let mut plant = rehab_common::assembly::simulated_plant(&cfg).unwrap();
            let cmd = Default::default();
            for _ in 0..cfg.ticks() {
                std::hint::black_box(plant.advance(Some(&cmd)));
            }
        })
    });
    group.finish();
}

criterion_group!(benches, sessions);
criterion_main!(benches);
