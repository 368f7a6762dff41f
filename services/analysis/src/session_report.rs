//! `rehab report FILE`: one session as a self-contained HTML page (no script, no external
//! resource: the plots are inline SVG) for the patient's file or a case conference.
//!
//! - From a recording (`.mcap`): the plots from every tick, the outcome measures recomputed
//!   from the ticks ([`OutcomeAccumulator`], as the supervisor computes them), the session's
//!   events, and the facts of its metadata and final summary (when it has one: a recovered
//!   crash copy has none).
//! - From a stored session (a `summary.json`, or the clinic's `GET /api/sessions/<id>`
//!   answer): the measures and events of the summary, and the plots of its recording when the
//!   file named there is at hand.

use std::fmt::Write as _;
use std::path::Path;

use anyhow::Context;
use rehab_common::outcomes::OutcomeAccumulator;
use rehab_common::samples::TickRecord;
use rehab_recording::{Recorded, RecordingFile};
use serde_json::Value;

use crate::plots::{Panel, Series, EXTRA, HAIPC, HIPC, REFERENCE, TRUTH};

/// What the page shows.
pub struct SessionReport {
    /// The page's title.
    pub title: String,
    /// (label, value) lines of the header.
    pub facts: Vec<(String, String)>,
    /// The figures, one panel each.
    pub panels: Vec<Panel>,
    /// The outcome measures (`OutcomeSummary` as JSON).
    pub outcomes: Value,
    /// (tick, kind, text).
    pub events: Vec<(u64, String, String)>,
    /// Why there are no plots, if there are none.
    pub no_plots: Option<String>,
}

/// One tick in this many is plotted (100 points a second at 1 kHz).
const DECIMATE: u64 = 10;

fn facts_of(summary: &Value) -> Vec<(String, String)> {
    let s = |k: &str| summary[k].as_str().unwrap_or("—").to_string();
    let when = |k: &str| {
        summary[k]
            .as_u64()
            .map_or("—".into(), |ms| format!("{ms} ms since 1970 (UTC)"))
    };
    vec![
        ("robot".into(), s("robot_id")),
        ("session".into(), s("session_id")),
        (
            "patient".into(),
            summary["patient_id"]
                .as_str()
                .unwrap_or("none named")
                .to_string(),
        ),
        ("exercise".into(), s("session")),
        ("controller".into(), s("controller")),
        ("outcome".into(), s("outcome")),
        ("final state".into(), s("final_state")),
        ("started".into(), when("started_unix_ms")),
        ("ended".into(), when("ended_unix_ms")),
        (
            "ticks".into(),
            format!(
                "{} ({} missed)",
                summary["timing"]["ticks"], summary["timing"]["missed_ticks"]
            ),
        ),
    ]
}

/// The series the report plots, filled tick by tick.
struct Traces(Vec<Series>);

impl Traces {
    const NAMES: [(&'static str, plotters::style::RGBColor); 14] = [
        ("θ1", REFERENCE),
        ("θ_d1", EXTRA),
        ("θ_r1", TRUTH),
        ("θ2", REFERENCE),
        ("θ_d2", EXTRA),
        ("θ_r2", TRUTH),
        ("hand", HAIPC),
        ("exercise path", REFERENCE),
        ("τ1", HAIPC),
        ("τ2", HIPC),
        ("τ_h1", TRUTH),
        ("τ̂_h1", HAIPC),
        ("τ_h2", EXTRA),
        ("τ̂_h2", HIPC),
    ];

    fn new() -> Traces {
        Traces(
            Self::NAMES
                .iter()
                .map(|(n, c)| Series {
                    name: n.to_string(),
                    color: *c,
                    points: Vec::new(),
                })
                .collect(),
        )
    }

    fn push(&mut self, r: &TickRecord, dt: f64) {
        let t = r.joint_state.tick as f64 * dt;
        let (j, e, c) = (&r.joint_state, &r.estimate, &r.command);
        let over_time = [
            (0, j.theta[0]),
            (1, c.theta_d[0]),
            (2, c.theta_r[0]),
            (3, j.theta[1]),
            (4, c.theta_d[1]),
            (5, c.theta_r[1]),
            (8, c.tau[0]),
            (9, c.tau[1]),
            (10, j.tau_h_true[0]),
            (11, e.tau_h_hat[0]),
            (12, j.tau_h_true[1]),
            (13, e.tau_h_hat[1]),
        ];
        for (k, y) in over_time {
            self.0[k].points.push((t, y));
        }
        self.0[6].points.push((j.endpoint[0], j.endpoint[1]));
        self.0[7].points.push((c.endpoint_r[0], c.endpoint_r[1]));
    }

    fn panels(self) -> Vec<Panel> {
        let mut s = self.0.into_iter();
        let mut take = |n: usize| s.by_ref().take(n).collect::<Vec<_>>();
        let mut panel = |title: &str, x: &str, y: &str, n: usize| Panel {
            title: title.into(),
            x_label: x.into(),
            y_label: y.into(),
            series: take(n),
        };
        vec![
            panel("Joint 1 angle", "t (s)", "rad", 3),
            panel("Joint 2 angle", "t (s)", "rad", 3),
            panel(
                "End-point path against the exercise path",
                "x (m)",
                "y (m)",
                2,
            ),
            panel("Motor torques", "t (s)", "N·m", 2),
            panel(
                "Patient torque: applied τ_h and estimated τ̂_h",
                "t (s)",
                "N·m",
                4,
            ),
        ]
    }
}

/// What a recording gives the report.
struct FromRecording {
    panels: Vec<Panel>,
    outcomes: Value,
    events: Vec<(u64, String, String)>,
    summary: Option<Value>,
}

/// The plots and measures of a recording's ticks, its events and its final summary.
fn read_recording(path: &Path) -> anyhow::Result<FromRecording> {
    let file = RecordingFile::open(path)?;
    let cfg = rehab_replay::session_config(&file)?;
    let mut acc = OutcomeAccumulator::from_session(&cfg);
    let mut traces = Traces::new();
    rehab_recording::export::ticks(&file, |parts, r: &TickRecord| {
        if parts & 1 != 0 {
            acc.step_record(r);
            if r.joint_state.tick.is_multiple_of(DECIMATE) {
                traces.push(r, cfg.control_period_s);
            }
        }
        Ok(())
    })?;
    let mut events = Vec::new();
    let contents = file.walk(|m, _, _| {
        if let Recorded::Event(ev) = m {
            events.push((ev.tick, ev.kind.clone(), ev.text.clone()));
        }
        Ok(())
    })?;
    let summary = contents
        .metadata
        .get("summary")
        .and_then(|m| m.get("summary_json"))
        .and_then(|t| serde_json::from_str(t).ok());
    Ok(FromRecording {
        panels: traces.panels(),
        outcomes: serde_json::to_value(acc.summary())?,
        events,
        summary,
    })
}

impl SessionReport {
    /// A report of a recording or of a stored session's summary (by its extension: `.mcap`,
    /// else JSON).
    pub fn of_file(path: &Path) -> anyhow::Result<SessionReport> {
        let is_mcap = path.extension().is_some_and(|e| e == "mcap");
        if is_mcap {
            let r = read_recording(path)?;
            let summary = r.summary.unwrap_or(Value::Null);
            return Ok(SessionReport {
                title: format!(
                    "Session {}",
                    summary["session_id"]
                        .as_str()
                        .unwrap_or("(recovered recording)")
                ),
                facts: facts_of(&summary),
                panels: r.panels,
                outcomes: r.outcomes,
                events: r.events,
                no_plots: None,
            });
        }
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read {}", path.display()))?;
        let v: Value = serde_json::from_str(&text)
            .with_context(|| format!("{}: not JSON (a recording ends in .mcap)", path.display()))?;
        // The clinic's API answers {"session": …, "summary": …}; summary.json is the summary.
        let summary = if v["summary"].is_object() {
            v["summary"].clone()
        } else {
            v
        };
        if summary["session_id"].as_str().is_none() {
            anyhow::bail!("{}: not a session summary (no session_id)", path.display());
        }
        let events = summary["transitions"]
            .as_array()
            .into_iter()
            .flatten()
            .map(|t| {
                let text = format!(
                    "{} → {} ({})",
                    t["from"].as_str().unwrap_or("?"),
                    t["to"].as_str().unwrap_or("?"),
                    t["reason"]["reason"].as_str().unwrap_or("?")
                );
                (
                    t["tick"].as_u64().unwrap_or(0),
                    "transition".to_string(),
                    text,
                )
            })
            .collect();
        let recording = summary["recording"]["path"].as_str().map(Path::new);
        let (panels, no_plots) = match recording {
            Some(r) if r.exists() => (read_recording(r)?.panels, None),
            Some(r) => (
                Vec::new(),
                Some(format!("its recording {} is not at hand", r.display())),
            ),
            None => (Vec::new(), Some("the session has no recording".to_string())),
        };
        Ok(SessionReport {
            title: format!("Session {}", summary["session_id"].as_str().unwrap_or("?")),
            facts: facts_of(&summary),
            panels,
            outcomes: summary["outcomes"].clone(),
            events,
            no_plots,
        })
    }

    /// The page.
    pub fn html(&self) -> anyhow::Result<String> {
        let mut h = String::new();
        let _ = write!(
            h,
            "<!doctype html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>{}</title>\n<style>{STYLE}</style></head><body>\n<h1>{}</h1>\n<table class=\"facts\">",
            esc(&self.title),
            esc(&self.title)
        );
        for (k, v) in &self.facts {
            let _ = write!(h, "<tr><th>{}</th><td>{}</td></tr>", esc(k), esc(v));
        }
        h += "</table>\n<h2>Outcome measures</h2>\n";
        h += &measures_table(&self.outcomes);
        h += "<h2>Plots</h2>\n";
        match (&self.no_plots, self.panels.is_empty()) {
            (Some(why), _) => {
                let _ = write!(h, "<p class=\"muted\">No plots: {}.</p>", esc(why));
            }
            (None, false) => {
                h += "<div class=\"plots\">";
                h += &crate::plots::draw_svg(&self.panels, 900, 300)?;
                h += "</div>";
            }
            (None, true) => h += "<p class=\"muted\">No plots.</p>",
        }
        let _ = write!(h, "\n<h2>Events ({})</h2>\n<table class=\"events\"><tr><th>tick</th><th>kind</th><th>what</th></tr>", self.events.len());
        for (tick, kind, text) in &self.events {
            let _ = write!(
                h,
                "<tr class=\"event\"><td>{tick}</td><td>{}</td><td>{}</td></tr>",
                esc(kind),
                esc(text)
            );
        }
        h += "</table>\n</body></html>\n";
        Ok(h)
    }
}

const STYLE: &str = "body{font-family:sans-serif;margin:2em;color:#1d2330}table{border-collapse:collapse;margin:.5em 0}\
td,th{padding:.15em .6em;border-bottom:1px solid #dde2ea;text-align:left;font-size:.9em}\
td.num{text-align:right;font-variant-numeric:tabular-nums}.muted{color:#6b7385}";

/// The measures: one row per movement, then the session's.
fn measures_table(o: &Value) -> String {
    const COLUMNS: [(&str, &str, f64); 12] = [
        ("time (s)", "movement_time_s", 1.0),
        ("SPARC", "sparc", 1.0),
        ("LDLJ", "ldlj", 1.0),
        ("speed peaks", "speed_peaks", 1.0),
        ("mean speed (m/s)", "mean_speed_m_per_s", 1.0),
        ("peak speed (m/s)", "peak_speed_m_per_s", 1.0),
        ("path ratio", "path_length_ratio", 1.0),
        ("tracking RMS (mm)", "tracking_error_rms_m", 1000.0),
        ("robot work (J)", "robot_positive_work_j", 1.0),
        ("patient work (J)", "patient_positive_work_j", 1.0),
        ("robot's share (%)", "robot_work_share", 100.0),
        ("robot braking (J)", "robot_braking_work_j", 1.0),
    ];
    let mut h = format!(
        "<p>{} movement(s), active {:.1} s; SPARC with amplitude threshold {}, cut-off {} Hz, padding level {}.</p>\n<table class=\"measures\"><tr><th></th>",
        o["repetitions"],
        o["active_time_s"].as_f64().unwrap_or(0.0),
        o["sparc_params"]["amplitude_threshold"],
        o["sparc_params"]["cutoff_hz"],
        o["sparc_params"]["pad_level"]
    );
    for (name, _, _) in COLUMNS {
        let _ = write!(h, "<th>{name}</th>");
    }
    h += "<th>ROM j1 (°)</th><th>ROM j2 (°)</th></tr>";
    let row = |h: &mut String, label: String, m: &Value, class: &str| {
        let _ = write!(h, "<tr class=\"{class}\"><th>{}</th>", esc(&label));
        for (_, key, scale) in COLUMNS {
            let _ = match m[key].as_f64() {
                Some(x) if key == "speed_peaks" => write!(h, "<td class=\"num\">{x:.0}</td>"),
                Some(x) => write!(h, "<td class=\"num\">{:.4}</td>", x * scale),
                None => write!(h, "<td class=\"num\">—</td>"),
            };
        }
        for j in 0..2 {
            let rom = m["range_of_motion_rad"][j]
                .as_f64()
                .unwrap_or(f64::NAN)
                .to_degrees();
            let _ = write!(h, "<td class=\"num\">{rom:.1}</td>");
        }
        h.push_str("</tr>");
    };
    for m in o["movements"].as_array().into_iter().flatten() {
        let n = m["index"].as_u64().unwrap_or(0) + 1;
        row(&mut h, format!("movement {n}"), m, "movement");
    }
    if o["session"].is_object() {
        row(&mut h, "session".into(), &o["session"], "session");
    }
    h += "</table>\n";
    h
}

/// HTML-escaped text.
pub fn esc(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn text_is_escaped_and_a_summary_without_recording_says_why_it_has_no_plots() {
        assert_eq!(esc("<b>&\"x\""), "&lt;b&gt;&amp;&quot;x&quot;");
        let dir = std::env::temp_dir().join(format!("rehab-report-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("summary.json");
        let summary = serde_json::json!({
            "session_id": "case1-1", "robot_id": "r<1>", "session": "case1", "controller": "HAIPC",
            "outcome": "finished", "transitions": [{"from": "ready", "to": "active", "tick": 0, "reason": {"reason": "start_commanded"}}],
            "recording": {"path": "/nonexistent/x.mcap"},
            "outcomes": {"repetitions": 1, "active_time_s": 9.5, "sparc_params": {"amplitude_threshold": 0.05, "cutoff_hz": 10.0, "pad_level": 4},
                "movements": [{"index": 0, "sparc": -1.5, "range_of_motion_rad": [0.5, 0.4]}], "session": {"sparc": -1.5, "range_of_motion_rad": [0.5, 0.4]}},
        });
        std::fs::write(&path, summary.to_string()).unwrap();
        let page = SessionReport::of_file(&path).unwrap().html().unwrap();
        assert!(page.contains("r&lt;1&gt;"));
        assert!(page.contains("/nonexistent/x.mcap is not at hand"));
        assert_eq!(page.matches("class=\"movement\"").count(), 1);
        assert!(page.contains("<td class=\"num\">-1.5000</td>"));
        assert!(page.contains("ready → active (start_commanded)"));
        std::fs::write(&path, "{\"robot_id\": 1}").unwrap();
        let e = SessionReport::of_file(&path).err().unwrap().to_string();
        assert!(e.contains("no session_id"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
