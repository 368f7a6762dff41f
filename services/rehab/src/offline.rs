//! `rehab compare` and `rehab sim`: the control core in-process, no robot PC needed.

use std::path::{Path, PathBuf};

use anyhow::Context;
use rehab_analysis::plots::{self, Run};
use rehab_analysis::report;
use rehab_common::config::{ControllerKind, PatientModelKind, SessionConfig};
use rehab_common::metrics::SessionMetrics;
use rehab_common::outcomes::OutcomeAccumulator;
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
    let (hipc_s, _) = run(&source, ControllerKind::Hipc, p)?;
    let (haipc_s, _) = run(&source, ControllerKind::Haipc, p)?;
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

pub fn compare(
    session: &Path,
    controllers: Option<&Path>,
    out: Option<PathBuf>,
    no_plots: bool,
    p: &Perturbation,
) -> anyhow::Result<()> {
    let cfg = load(session, controllers)?;
    let dir = out_dir(&cfg, out)?;
    let (hipc, hipc_rec) = run(&cfg, ControllerKind::Hipc, p)?;
    let (haipc, haipc_rec) = run(&cfg, ControllerKind::Haipc, p)?;
    println!("{}", report::comparison_table(&cfg, &hipc, &haipc));
    let outcomes = |rec: &[TickRecord]| {
        let mut acc = OutcomeAccumulator::from_session(&cfg);
        rec.iter().for_each(|r| acc.step_record(r));
        acc.summary()
    };
    let (hipc_out, haipc_out) = (outcomes(&hipc_rec), outcomes(&haipc_rec));
    println!("Outcome measures (per movement, one lap of the exercise):");
    for (name, o) in [("HIPC", &hipc_out), ("HAIPC", &haipc_out)] {
        println!("{name}");
        print!("{}", rehab_supervisor::report::outcome_lines(o));
    }
    println!();

    let second = match cfg.patient.model {
        PatientModelKind::StiffContact | PatientModelKind::TorqueSource => {
            Some(other_patient_model(&cfg, p)?)
        }
        PatientModelKind::Learning => {
            println!(
                "No second comparison: it swaps the stiff contact and the torque source, and the learning\n\
                 patient has neither counterpart.\n"
            );
            None
        }
    };

    for (name, rec) in [("hipc", &hipc_rec), ("haipc", &haipc_rec)] {
        let path = dir.join(format!("{name}.csv"));
        report::write_csv(&path, &cfg, rec)?;
        info!("wrote {}", path.display());
    }
    let summary = serde_json::json!({
        "session": cfg.name,
        "patient_model": cfg.patient.model,
        "hipc": hipc, "haipc": haipc,
        "outcomes": { "hipc": hipc_out, "haipc": haipc_out },
        "torque_source": second.map(|(source, hipc_s, haipc_s)| serde_json::json!(
            { "patient_model": source.patient.model, "hipc": hipc_s, "haipc": haipc_s })),
    });
    std::fs::write(
        dir.join("summary.json"),
        serde_json::to_string_pretty(&summary)?,
    )?;
    if !no_plots {
        let runs = [
            Run {
                name: "HIPC",
                color: plots::HIPC,
                records: &hipc_rec,
            },
            Run {
                name: "HAIPC",
                color: plots::HAIPC,
                records: &haipc_rec,
            },
        ];
        for f in plots::paper_figures(&dir, &cfg, &runs)? {
            info!("wrote {}", f.display());
        }
    }
    println!("CSV, summary.json and figures in {}", dir.display());
    Ok(())
}

pub fn sim(
    session: &Path,
    controllers: Option<&Path>,
    controller: Option<ControllerKind>,
    out: Option<PathBuf>,
    p: &Perturbation,
) -> anyhow::Result<()> {
    let cfg = load(session, controllers)?;
    let kind = controller.unwrap_or(cfg.controller);
    let dir = out_dir(&cfg, out)?;
    let (m, rec) = run(&cfg, kind, p)?;
    println!(
        "{} on `{}` ({}):",
        kind.name(),
        cfg.name,
        cfg.patient.model.name()
    );
    println!("{}", serde_json::to_string_pretty(&m)?);
    println!("{}", m.limits_line());
    let path = dir.join(format!("{}.csv", kind.name().to_lowercase()));
    report::write_csv(&path, &cfg, &rec)?;
    println!("wrote {}", path.display());
    Ok(())
}
