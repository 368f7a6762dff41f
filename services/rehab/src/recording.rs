//! `rehab record`, `rehab export`, `rehab replay`: the session's recording from the command
//! line (`rehab_recording`).

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::Context;
use rehab_recording::{Recorded, RecordingFile};
use rehab_replay::{self as replay, ReplayReport, StageReplay};

use crate::cli::{ExportArgs, ReplayArgs};

pub fn recover(file: &Path) -> anyhow::Result<()> {
    let r = rehab_recording::recover::recover(file)?;
    println!(
        "recovered {} messages into {} (the last tick: {}){}",
        r.messages,
        r.to.display(),
        r.last_tick.map_or("none".into(), |t| t.to_string()),
        r.cut
            .as_ref()
            .map_or(String::new(), |c| format!("; cut at: {c}"))
    );
    Ok(())
}

pub fn info(file: &Path) -> anyhow::Result<()> {
    let f = RecordingFile::open(file)?;
    let mut per_topic: BTreeMap<String, u64> = BTreeMap::new();
    let mut ticks: Option<(u64, u64)> = None;
    let contents = f.walk(|m, _, raw| {
        *per_topic.entry(raw.channel.topic.clone()).or_default() += 1;
        if let Recorded::JointState(js) = m {
            ticks = Some(ticks.map_or((js.tick, js.tick), |(a, b)| {
                (a.min(js.tick), b.max(js.tick))
            }));
        }
        Ok(())
    })?;
    println!("{}", file.display());
    println!(
        "  {}{}",
        if contents.finished {
            "finished"
        } else {
            "not finished (no footer): read up to its last complete chunk"
        },
        contents
            .cut
            .as_ref()
            .map_or(String::new(), |c| format!("; cut at: {c}"))
    );
    for (topic, n) in &per_topic {
        println!("  {topic:<18} {n:>9} messages");
    }
    if let Some((a, b)) = ticks {
        println!("  ticks {a}..={b}");
    }
    for (name, meta) in &contents.metadata {
        if name == "summary" {
            continue;
        }
        let line: Vec<String> = meta.iter().map(|(k, v)| format!("{k}={v}")).collect();
        println!("  {name}: {}", line.join(" "));
    }
    let names: Vec<&str> = contents
        .attachments
        .iter()
        .map(|(n, _)| n.as_str())
        .collect();
    println!("  attachments: {}", names.join(", "));
    println!(
        "  summary: {}",
        if contents.metadata.contains_key("summary") {
            "yes"
        } else {
            "no (the session did not end)"
        }
    );
    Ok(())
}

pub fn export(a: &ExportArgs) -> anyhow::Result<()> {
    let f = RecordingFile::open(&a.file)?;
    anyhow::ensure!(
        a.csv.is_some() || a.summary.is_some(),
        "nothing to export: give --csv FILE and/or --summary FILE"
    );
    if let Some(csv) = &a.csv {
        let rows = rehab_recording::export::write_ticks_csv(&f, csv)?;
        println!("{rows} ticks → {}", csv.display());
    }
    if let Some(out) = &a.summary {
        let contents = f.walk(|_, _, _| Ok(()))?;
        let json = contents
            .metadata
            .get("summary")
            .and_then(|m| m.get("summary_json"))
            .with_context(|| {
                format!(
                    "{} has no summary (the session did not end)",
                    a.file.display()
                )
            })?;
        let value: serde_json::Value = serde_json::from_str(json)?;
        std::fs::write(out, serde_json::to_string_pretty(&value)?)
            .with_context(|| format!("writing {}", out.display()))?;
        println!("summary → {}", out.display());
    }
    Ok(())
}

fn stage_line(name: &str, s: &StageReplay) -> String {
    match (&s.first_difference, s.unmatched) {
        (None, 0) => format!(
            "  {name:<10} bit-identical: {} outputs from {} inputs",
            s.compared, s.inputs
        ),
        (None, n) => format!(
            "  {name:<10} {} outputs identical, but {n} without a counterpart (the recording lost samples)",
            s.compared
        ),
        (Some(d), _) => format!(
            "  {name:<10} DIFFERS at tick {} (output {}): `{}` recorded {} replayed {}",
            d.tick, d.index, d.field, d.recorded, d.replayed
        ),
    }
}

pub fn replay(a: &ReplayArgs) -> anyhow::Result<()> {
    let f = RecordingFile::open(&a.file)?;
    let report: ReplayReport = replay::replay(&f)?;
    let mut alternatives = Vec::new();
    let cfg = replay::session_config(&f)?;
    for c in &a.controller {
        let kind = *c;
        alternatives.push((kind.name().to_string(), cfg.clone(), kind));
    }
    if let Some(path) = &a.controllers_file {
        let other = cfg
            .clone()
            .with_controllers_file(path)
            .with_context(|| format!("--controllers-file {}", path.display()))?;
        alternatives.push((path.display().to_string(), other, cfg.controller));
    }
    let what_if = if alternatives.is_empty() {
        Vec::new()
    } else {
        replay::what_if(&f, &alternatives)?
    };
    if a.json {
        let v = serde_json::json!({ "replay": report, "what_if": what_if });
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        println!("replay of {} ({:?}):", a.file.display(), report.controller);
        println!("{}", stage_line("estimator", &report.estimator_stage));
        println!("{}", stage_line("controller", &report.controller_stage));
        let m = &report.metrics;
        println!(
            "  metrics over {} ticks: control τ SAE {:.4} N·m·s, end-point error SAE {:.5} m·s (vs θ_r), peak |τ| {:.3} / {:.3} N·m",
            m.ticks, m.control_torque.sae, m.endpoint_error_reference.sae, m.peak_torque_nm[0], m.peak_torque_nm[1]
        );
        println!("  {:.0} ticks per second", report.ticks_per_s);
        if !what_if.is_empty() {
            println!("what-if (the recorded estimates, open loop):");
            println!(
                "  {:<28} {:>14} {:>14} {:>14} {:>14} {:>14} {:>14}",
                "", "mean|τ1| N·m", "mean|τ2| N·m", "peak|τ1|", "peak|τ2|", "RMS Δτ1", "RMS Δτ2"
            );
            for w in &what_if {
                println!(
                    "  {:<28} {:>14.5} {:>14.5} {:>14.5} {:>14.5} {:>14.6} {:>14.6}",
                    format!("{} ({:?})", w.label, w.controller),
                    w.mean_abs_torque_nm[0],
                    w.mean_abs_torque_nm[1],
                    w.peak_abs_torque_nm[0],
                    w.peak_abs_torque_nm[1],
                    w.rms_difference_nm[0],
                    w.rms_difference_nm[1]
                );
            }
        }
    }
    if !(report.estimator_stage.identical() && report.controller_stage.identical()) {
        anyhow::bail!("replay differs from the recording");
    }
    Ok(())
}
