//! `rehab bench history`: the clinic's history on each backend, in one run. For SQLite (a
//! fresh file) and, given `--database-url`, PostgreSQL (a fresh schema of that database):
//! sessions stored per second (one service storing robots' summaries, each its own write),
//! then, with `--sessions` stored over `--patients` patients, the p50/p99 of the store's
//! answer behind a patient's page (`patient_sessions`, every session of one patient, the
//! patients picked in turn). The HTTP layer around it is the same for both backends.

use std::time::{Duration, Instant};

use anyhow::Context;
use rehab_clinic::store::{Location, Source, Store};

use crate::cli::HistoryBenchArgs;

/// A robot's summary as the history keeps it (the fields it reads, a plausible size).
fn summary(robot: &str, id: &str, patient: &str, k: usize) -> serde_json::Value {
    let started = 1_797_000_000_000i64 + k as i64 * 60_000;
    serde_json::json!({
        "session_id": id, "robot_id": robot, "patient_id": patient, "session": "case1",
        "controller": "HAIPC", "started_unix_ms": started, "ended_unix_ms": started + 30_000,
        "outcome": "Finished", "duration_s": 30.0, "timing": {"ticks": 30000, "rate_hz": 1000.0},
        "outcomes": {"repetitions": 3, "session": {"sparc": -1.6, "ldlj": -7.1, "rom_deg": [38.2, 47.5]},
                     "movements": (0..3).map(|m| serde_json::json!({"sparc": -2.5, "peak_speed_m_s": 0.31, "index": m})).collect::<Vec<_>>()},
        "recording": {"path": format!("out/{id}.mcap")},
    })
}

struct Figures {
    stored_per_s: f64,
    page_p50_ms: f64,
    page_p99_ms: f64,
    sessions_per_page: usize,
}

fn measure(
    store: &mut Store,
    a: &HistoryBenchArgs,
    bar: &indicatif::ProgressBar,
) -> anyhow::Result<Figures> {
    let started = Instant::now();
    for k in 0..a.sessions {
        let (robot, patient) = (format!("robot{}", k % 10), format!("P-{}", k % a.patients));
        let id = format!("case1-{k}");
        store
            .store_summary(
                &robot,
                &id,
                &summary(&robot, &id, &patient, k),
                Source::Live,
            )
            .map_err(|e| anyhow::anyhow!(e))?;
        bar.inc(1);
    }
    let stored_per_s = a.sessions as f64 / started.elapsed().as_secs_f64();
    let mut times: Vec<Duration> = Vec::with_capacity(a.queries);
    let mut sessions_per_page = 0;
    for q in 0..a.queries {
        let t = Instant::now();
        let page = store.patient_sessions(&format!("P-{}", q % a.patients))?;
        let body = serde_json::to_string(&page)?;
        times.push(t.elapsed());
        sessions_per_page = page.len();
        std::hint::black_box(body);
        bar.inc(1);
    }
    times.sort();
    let at = |p: f64| times[((times.len() - 1) as f64 * p) as usize].as_secs_f64() * 1e3;
    Ok(Figures {
        stored_per_s,
        page_p50_ms: at(0.5),
        page_p99_ms: at(0.99),
        sessions_per_page,
    })
}

pub fn run(a: &HistoryBenchArgs) -> anyhow::Result<()> {
    if a.sessions == 0 || a.patients == 0 || a.queries == 0 {
        anyhow::bail!("--sessions, --patients and --queries must be positive");
    }
    let dir = std::env::temp_dir().join(format!("rehab-bench-history-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let mut backends = vec![("SQLite", Location::Sqlite(dir.join("clinic.sqlite3")))];
    if let Some(url) = &a.database_url {
        backends.push((
            "PostgreSQL",
            Location::Postgres {
                url: url.clone(),
                ca_file: None,
                queue_file: None,
            },
        ));
    } else {
        println!("(no --database-url: SQLite only)");
    }
    println!(
        "rehab bench history: {} sessions over {} patients, then {} patient pages",
        a.sessions, a.patients, a.queries
    );
    println!("backend        stored/s   page p50 ms   page p99 ms   sessions/page");
    for (name, at) in backends {
        let mut store = Store::open_at(&at).with_context(|| name.to_string())?;
        if !store.robot_sessions("robot0")?.is_empty() {
            anyhow::bail!(
                "{name}: the database already holds sessions: give the benchmark an empty one"
            );
        }
        let bar = indicatif::ProgressBar::new((a.sessions + a.queries) as u64);
        let f = measure(&mut store, a, &bar)?;
        bar.finish_and_clear();
        println!(
            "{name:<12} {:>10.0} {:>13.3} {:>13.3} {:>15}",
            f.stored_per_s, f.page_p50_ms, f.page_p99_ms, f.sessions_per_page
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}
