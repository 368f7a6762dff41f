//! `rehab compare` and `rehab sim`: the control core in-process, no robot PC needed.

use std::path::{Path, PathBuf};

use anyhow::Context;
use rehab_analysis::plots::{self, Run};
use rehab_analysis::report;
use rehab_common::config::{ControllerKind, PatientModelKind, SessionConfig};
use rehab_common::metrics::SessionMetrics;
use rehab_common::outcomes::{OutcomeAccumulator, OutcomeSummary};
use rehab_common::samples::TickRecord;
use rehab_common::sim::{Perturbation, Simulation};
use tracing::info;

fn load(path: &Path, controllers: Option<&Path>) -> anyhow::Result<SessionConfig> {
    let cfg = SessionConfig::load(path)?;
    Ok(match controllers {
        Some(c) => cfg.with_controllers_file(c)?,
        None => cfg,
    })
}

/// Runs one session and keeps every tick (memory reserved before the loop).
fn run(
    cfg: &SessionConfig,
    kind: ControllerKind,
    p: &Perturbation,
) -> anyhow::Result<(SessionMetrics, Vec<TickRecord>)> {
    let mut sim = Simulation::perturbed(cfg, kind, p)?;
    let mut records = Vec::with_capacity(sim.ticks() as usize);
    let metrics = sim.run(|r| records.push(*r));
    Ok((metrics, records))
}

/// The session guided by a remote operator's command log (no perturbation: the log replays
/// the process group's lockstep run).
fn guided(
    cfg: &SessionConfig,
    kind: ControllerKind,
    p: &Perturbation,
    log: &Path,
) -> anyhow::Result<(SessionMetrics, Vec<TickRecord>)> {
    if *p != Perturbation::default() {
        anyhow::bail!("--teleop-log replays the process group's session: no perturbation with it");
    }
    let log = rehab_common::teleop::log::TeleopLog::load(log)
        .map_err(|e| anyhow::anyhow!("--teleop-log: {e}"))?;
    let mut sim = Simulation::with_teleop_log(cfg, kind, log)?;
    let mut records = Vec::with_capacity(sim.ticks() as usize);
    let metrics = sim.run(|r| records.push(*r));
    if let Some(t) = sim.controller().teleop() {
        println!("{}", t.account());
    }
    Ok((metrics, records))
}

fn out_dir(cfg: &SessionConfig, out: Option<PathBuf>) -> anyhow::Result<PathBuf> {
    let dir = out.unwrap_or_else(|| PathBuf::from("out").join(&cfg.name));
    std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
    Ok(dir)
}

/// The same session with the other of the stiff contact and the torque source: what the patient
/// model does to the result (printed, and returned for the summary).
fn other_patient_model(
    cfg: &SessionConfig,
    p: &Perturbation,
) -> anyhow::Result<(SessionConfig, SessionMetrics, SessionMetrics)> {
    let mut source = cfg.clone();
    if source.patient.model == PatientModelKind::TorqueSource {
        source.patient.model = PatientModelKind::StiffContact;
    } else {
        source.patient.model = PatientModelKind::TorqueSource;
    }
    let raised = report::raise_limits_for_torque_source(&mut source);
    let (hipc_s, _) = run(&source, ControllerKind::HIPC, p)?;
    let (haipc_s, _) = run(&source, ControllerKind::HAIPC, p)?;
    println!("Second comparison, same session with the other patient model:");
    if !raised.is_empty() {
        println!(
            "  ({} for this comparison only: the source would otherwise saturate the motor)",
            raised.join("; ")
        );
    }
    println!("{}", report::comparison_table(&source, &hipc_s, &haipc_s));
    println!(
        "Against a pure torque source no compliance law can save torque: at equilibrium the motors must\n\
         push back with the full patient torque, so the control-torque totals come out close. The saving\n\
         above comes from the stiff contact, where a more compliant robot meets a smaller patient torque.\n"
    );
    Ok((source, hipc_s, haipc_s))
}

/// One controller's session: its metrics, every tick, its outcome measures.
struct ControllerSession {
    kind: ControllerKind,
    metrics: SessionMetrics,
    records: Vec<TickRecord>,
    outcomes: OutcomeSummary,
}

fn run_controller(
    cfg: &SessionConfig,
    kind: ControllerKind,
    p: &Perturbation,
) -> anyhow::Result<ControllerSession> {
    let (metrics, records) = run(cfg, kind, p)?;
    let mut acc = OutcomeAccumulator::from_session(cfg);
    records.iter().for_each(|r| acc.step_record(r));
    Ok(ControllerSession {
        kind,
        metrics,
        records,
        outcomes: acc.summary(),
    })
}

/// `rehab compare`: the session through each of `kinds` (at least one, no repeats), one table,
/// the paper's Table 2 when HIPC and HAIPC are both in, the figures overlaid.
pub fn compare(
    session: &Path,
    controllers_file: Option<&Path>,
    kinds: &[ControllerKind],
    out: Option<PathBuf>,
    no_plots: bool,
    p: &Perturbation,
) -> anyhow::Result<()> {
    ControllerKind::check_list(kinds).map_err(|rule| anyhow::anyhow!("--controllers: {rule}"))?;
    let cfg = load(session, controllers_file)?;
    let dir = out_dir(&cfg, out)?;
    let runs = kinds
        .iter()
        .map(|&k| run_controller(&cfg, k, p))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let second = print_comparison(&cfg, &runs, p)?;
    write_comparison(&dir, &cfg, &runs, second)?;
    if !no_plots {
        draw_comparison(&dir, &cfg, &runs)?;
    }
    println!("CSV, summary.json and figures in {}", dir.display());
    Ok(())
}

/// The tables (the paper's Table 2 when HIPC and HAIPC both ran, then every controller's), the
/// outcome measures, and for the paper's pair the second comparison with the other patient model.
fn print_comparison(
    cfg: &SessionConfig,
    runs: &[ControllerSession],
    p: &Perturbation,
) -> anyhow::Result<Option<(SessionConfig, SessionMetrics, SessionMetrics)>> {
    let find = |k: ControllerKind| runs.iter().find(|r| r.kind == k);
    let paper_pair = find(ControllerKind::HIPC).zip(find(ControllerKind::HAIPC));
    if let Some((hipc, haipc)) = paper_pair {
        println!(
            "{}",
            report::comparison_table(cfg, &hipc.metrics, &haipc.metrics)
        );
    }
    let table: Vec<report::ControllerRun> = runs
        .iter()
        .map(|r| report::ControllerRun {
            kind: r.kind,
            metrics: &r.metrics,
            outcomes: &r.outcomes,
        })
        .collect();
    println!("{}", report::controllers_table(cfg, &table));
    println!("Outcome measures (per movement, one lap of the exercise):");
    for r in runs {
        println!("{}", r.kind.name());
        print!("{}", rehab_supervisor::report::outcome_lines(&r.outcomes));
    }
    println!();
    Ok(match (cfg.patient.model, paper_pair) {
        (PatientModelKind::StiffContact | PatientModelKind::TorqueSource, Some(_)) => {
            Some(other_patient_model(cfg, p)?)
        }
        (PatientModelKind::Learning, Some(_)) => {
            println!(
                "No second comparison: it swaps the stiff contact and the torque source, and the learning\n\
                 patient has neither counterpart.\n"
            );
            None
        }
        (_, None) => None,
    })
}

/// Each controller's CSV, and summary.json: each controller's metrics and outcomes by id
/// (`hipc`, `haipc`, … at the top level as before, and under `controllers`).
fn write_comparison(
    dir: &Path,
    cfg: &SessionConfig,
    runs: &[ControllerSession],
    second: Option<(SessionConfig, SessionMetrics, SessionMetrics)>,
) -> anyhow::Result<()> {
    for r in runs {
        let path = dir.join(format!("{}.csv", r.kind.id()));
        report::write_csv(&path, cfg, &r.records)?;
        info!("wrote {}", path.display());
    }
    let mut summary = serde_json::json!({
        "session": cfg.name,
        "patient_model": cfg.patient.model,
        "controllers": runs.iter().map(|r| r.kind.id()).collect::<Vec<_>>(),
        "outcomes": {},
        "torque_source": second.map(|(source, hipc_s, haipc_s)| serde_json::json!(
            { "patient_model": source.patient.model, "hipc": hipc_s, "haipc": haipc_s })),
    });
    for r in runs {
        summary[r.kind.id()] = serde_json::to_value(&r.metrics)?;
        summary["outcomes"][r.kind.id()] = serde_json::to_value(&r.outcomes)?;
    }
    std::fs::write(
        dir.join("summary.json"),
        serde_json::to_string_pretty(&summary)?,
    )?;
    Ok(())
}

/// The paper's figures with every controller overlaid, and the robot's share of the work per
/// movement for each.
fn draw_comparison(
    dir: &Path,
    cfg: &SessionConfig,
    runs: &[ControllerSession],
) -> anyhow::Result<()> {
    let plotted: Vec<Run> = runs
        .iter()
        .map(|r| Run {
            name: r.kind.name(),
            color: plots::controller_color(r.kind),
            records: &r.records,
        })
        .collect();
    for f in plots::paper_figures(dir, cfg, &plotted)? {
        info!("wrote {}", f.display());
    }
    let shares: Vec<(ControllerKind, &OutcomeSummary)> =
        runs.iter().map(|r| (r.kind, &r.outcomes)).collect();
    if let Some(f) = plots::robot_share_per_movement(dir, &shares)? {
        info!("wrote {}", f.display());
    }
    Ok(())
}

pub fn sim(
    session: &Path,
    controllers: Option<&Path>,
    controller: Option<ControllerKind>,
    out: Option<PathBuf>,
    p: &Perturbation,
    teleop_log: Option<&Path>,
) -> anyhow::Result<()> {
    let cfg = load(session, controllers)?;
    let kind = controller.unwrap_or(cfg.controller);
    let dir = out_dir(&cfg, out)?;
    let (m, rec) = match teleop_log {
        None => run(&cfg, kind, p)?,
        Some(path) => guided(&cfg, kind, p, path)?,
    };
    println!(
        "{} on `{}` ({}):",
        kind.name(),
        cfg.name,
        cfg.patient.model.name()
    );
    println!("{}", serde_json::to_string_pretty(&m)?);
    println!("{}", m.limits_line());
    let path = dir.join(format!("{}.csv", kind.id()));
    report::write_csv(&path, &cfg, &rec)?;
    println!("wrote {}", path.display());
    Ok(())
}
