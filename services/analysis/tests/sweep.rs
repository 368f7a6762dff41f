//! `rehab sweep` (issue: where HAIPC pays): the study file's checks, the sweep's agreement with
//! `rehab compare`, the torque source's null result, unstable points, determinism.

use std::path::{Path, PathBuf};

use rehab_analysis::sweep::{self, Axis, Row, Study, Value};
use rehab_common::config::{ControllerKind, SessionConfig};
use rehab_common::sim::Simulation;

fn config_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config")
}

/// A study file in a scratch directory, its session the repository's case I.
struct StudyFile(PathBuf);

impl StudyFile {
    fn new(tag: &str, body: &str) -> StudyFile {
        let dir = std::env::temp_dir().join(format!("rehab-sweep-{}-{tag}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("study.toml");
        let session = config_dir().join("session/case1.toml");
        let text = format!("session = {:?}\n{body}", session.display().to_string());
        std::fs::write(&path, text).unwrap();
        StudyFile(path)
    }
    fn load(&self) -> Study {
        Study::load(&self.0).unwrap_or_else(|e| panic!("{e}"))
    }
    fn error(&self) -> String {
        Study::load(&self.0).expect_err("a bad study").to_string()
    }
}

impl Drop for StudyFile {
    fn drop(&mut self) {
        if let Some(d) = self.0.parent() {
            let _ = std::fs::remove_dir_all(d);
        }
    }
}

fn run_on(threads: usize, study: &Study) -> Vec<Row> {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap()
        .install(|| sweep::run(study, &|_| {}))
}

#[test]
fn the_point_at_the_defaults_equals_compare_bit_for_bit() {
    // K_e = 100 N·m/rad is case I's own value: this point is case I.
    let f = StudyFile::new(
        "defaults",
        r#"
seed = 3
[[grid]]
name = "defaults"
axes = [{ axis = "contact_stiffness_nm_per_rad", values = [100.0] }]
"#,
    );
    let rows = run_on(2, &f.load());
    assert_eq!(rows.len(), 1);
    let cfg = SessionConfig::load(&config_dir().join("session/case1.toml")).unwrap();
    for (kind, got) in [
        (
            ControllerKind::HIPC,
            rows[0].result(ControllerKind::HIPC).unwrap(),
        ),
        (
            ControllerKind::HAIPC,
            rows[0].result(ControllerKind::HAIPC).unwrap(),
        ),
    ] {
        // What `rehab compare` computes for this controller.
        let m = Simulation::new(&cfg, kind).unwrap().run(|_| {});
        for (name, a, b) in [
            ("control τ SAE", got.control_tau_sae, m.control_torque.sae),
            (
                "contact-τ error SAE",
                got.contact_tau_error_sae,
                m.contact_torque_error.sae,
            ),
            (
                "end-point error vs θ_d",
                got.endpoint_error_desired_sae,
                m.endpoint_error_desired.sae,
            ),
            (
                "end-point error vs θ_r",
                got.endpoint_error_reference_sae,
                m.endpoint_error_reference.sae,
            ),
            (
                "peak τ",
                got.peak_tau_nm,
                m.peak_torque_nm[0].max(m.peak_torque_nm[1]),
            ),
        ] {
            assert_eq!(
                a.to_bits(),
                b.to_bits(),
                "{kind:?} {name}: sweep {a} vs compare {b}"
            );
        }
    }
    // The saving of case I (README: 33.6 %).
    let r = rows[0].control_tau_reduction_pct.unwrap();
    assert!((30.0..37.0).contains(&r), "{r}");
}

#[test]
fn against_a_torque_source_the_reduction_is_within_one_percent() {
    let f = StudyFile::new(
        "source",
        r#"
duration_s = 15.0
[[grid]]
name = "source"
axes = [
  { axis = "patient_model", values = ["torque_source"] },
  { axis = "patient_amplitude_nm", values = [2.0, 3.0, 4.0, 5.0] },
]
"#,
    );
    let rows = run_on(2, &f.load());
    assert_eq!(rows.len(), 4);
    for r in &rows {
        assert!(!r.unstable(), "{:?}", r.point);
        assert!(
            r.control_tau_reduction_pct.unwrap().abs() <= 1.0,
            "{:?}: {} %",
            r.point,
            r.control_tau_reduction_pct.unwrap()
        );
    }
    // The same amplitudes against the stiff contact do save torque: the control is real.
    let f = StudyFile::new(
        "contact",
        r#"
duration_s = 15.0
[[grid]]
name = "contact"
axes = [{ axis = "patient_amplitude_nm", values = [2.0, 5.0] }]
"#,
    );
    for r in run_on(2, &f.load()) {
        assert!(r.control_tau_reduction_pct.unwrap() > 20.0, "{r:?}");
    }
}

#[test]
fn an_unstable_point_is_reported_in_its_row_and_the_sweep_completes() {
    // An observer bandwidth of 100 ω_c puts its discrete poles outside the unit circle.
    let f = StudyFile::new(
        "unstable",
        r#"
duration_s = 5.0
[[grid]]
name = "eso"
axes = [{ axis = "eso_bandwidth_factor", values = [6.0, 100.0, 3.0] }]
"#,
    );
    let rows = run_on(2, &f.load());
    assert_eq!(rows.len(), 3, "every point has its row");
    let bandwidth = |r: &Row| r.point[0].1.clone();
    assert_eq!(bandwidth(&rows[1]), Value::Number(100.0));
    for r in [
        rows[1].result(ControllerKind::HIPC).unwrap(),
        rows[1].result(ControllerKind::HAIPC).unwrap(),
    ] {
        assert!(r.unstable(), "{r:?}");
        assert!(r.protective_stop.is_some() || r.non_finite_ticks > 0);
    }
    for r in [&rows[0], &rows[2]] {
        assert!(!r.unstable(), "{:?}", r.point);
    }
    // The CSV says so too.
    let dir = f.0.parent().unwrap().join("out");
    std::fs::create_dir_all(&dir).unwrap();
    sweep::write(&rows, &f.load(), &dir).unwrap();
    let mut rd = csv::Reader::from_path(dir.join("sweep.csv")).unwrap();
    let header = rd.headers().unwrap().clone();
    let col = |n: &str| header.iter().position(|h| h == n).unwrap();
    let recs: Vec<csv::StringRecord> = rd.records().map(|r| r.unwrap()).collect();
    assert_eq!(recs.len(), 3);
    let bad = &recs[1];
    assert!(
        !bad[col("haipc_protective_stop")].is_empty() || bad[col("haipc_non_finite_ticks")] != *"0"
    );
    assert_eq!(&recs[0][col("haipc_protective_stop")], "");
}

#[test]
fn bad_studies_are_rejected_before_any_work_naming_the_file_and_the_field() {
    let cases = [
        (
            r#"[[grid]]
name = "g"
axes = [{ axis = "stiffness", values = [1.0] }]"#,
            vec![
                "grid[0].axes[0].axis",
                "unknown axis `stiffness`",
                "contact_stiffness_nm_per_rad",
            ],
        ),
        (
            r#"[[grid]]
name = "g"
axes = [{ axis = "model_error", values = [] }]"#,
            vec!["grid[0].axes[0].values", "empty"],
        ),
        (
            r#"[[grid]]
name = "g"
axes = [{ axis = "angle_noise_rad", from = 0.0, to = 0.01, steps = 0 }]"#,
            vec!["grid[0].axes[0].steps", "1 to 10,000"],
        ),
        (
            r#"[[grid]]
name = "g"
axes = [{ axis = "model_error", values = [0.1, 5.0] }]"#,
            vec!["grid[0].axes[0].values", "model_error = 5", "out of range"],
        ),
        (
            r#"[[grid]]
name = "g"
axes = [{ axis = "patient_model", values = ["robotic"] }]"#,
            vec!["grid[0].axes[0].values", "`robotic`", "torque_source"],
        ),
        (
            r#"[[grid]]
name = "g"
axes = [{ axis = "contact_stiffness_nm_per_rad", from = -1.0, to = 10.0, steps = 3, scale = "log" }]"#,
            vec!["grid[0].axes[0].from", "log range"],
        ),
        (
            r#"[[grid]]
name = "g"
axes = [{ axis = "window_length_s", values = [8.0] }]"#,
            vec!["grid[0] (g) at window_length_s=8", "overlap"],
        ),
    ];
    for (i, (body, words)) in cases.iter().enumerate() {
        let f = StudyFile::new(&format!("bad{i}"), body);
        let e = f.error();
        assert!(
            e.contains("study.toml"),
            "case {i}: the file is not named: {e}"
        );
        for w in words {
            assert!(e.contains(w), "case {i}: `{w}` missing from: {e}");
        }
    }
}

#[test]
fn the_same_file_and_seed_give_the_same_rows_on_one_and_two_threads() {
    let f = StudyFile::new(
        "threads",
        r#"
seed = 11
duration_s = 5.0
[[grid]]
name = "noise"
axes = [
  { axis = "angle_noise_rad", values = [0.0, 1e-3] },
  { axis = "model_error", values = [-0.1, 0.1] },
]
"#,
    );
    let study = f.load();
    let one = serde_json::to_string(&run_on(1, &study)).unwrap();
    let two = serde_json::to_string(&run_on(2, &study)).unwrap();
    assert_eq!(one, two);
    // The noise matters, and a different seed draws different noise.
    let rows: Vec<Row> = serde_json::from_str(&one).unwrap();
    assert_ne!(
        rows[0].result(ControllerKind::HAIPC),
        rows[2].result(ControllerKind::HAIPC)
    );
    let mut reseeded = study.clone();
    reseeded.seed = 12;
    let other = run_on(2, &reseeded);
    assert_eq!(
        other[0].result(ControllerKind::HAIPC),
        rows[0].result(ControllerKind::HAIPC),
        "no noise: the seed does not matter"
    );
    assert_ne!(
        other[2].result(ControllerKind::HAIPC),
        rows[2].result(ControllerKind::HAIPC),
        "noise: it does"
    );
    assert_eq!(rows[2].point[0], (Axis::AngleNoiseRad, Value::Number(1e-3)));
}

#[test]
fn a_point_with_a_model_error_shares_the_studys_plan_and_equals_its_own_session_bit_for_bit() {
    // The study's plan is built on the true robot; this point's controller models the masses
    // 20 % off. The references depend only on the exercise, the lengths and the period, so
    // the shared plan must give exactly what the point's own session gives.
    let f = StudyFile::new(
        "model-error",
        r#"
seed = 5
[[grid]]
name = "model_error"
axes = [{ axis = "model_error", values = [0.2] }]
"#,
    );
    let study = f.load();
    let rows = run_on(1, &study);
    assert_eq!(rows.len(), 1);
    let (_, point) = &study.points()[0];
    let (cfg, mut p) = study.point_config(point);
    assert_eq!(p.model_error, 0.2, "the point carries its model error");
    p.seed = study.seed.wrapping_mul(1_000_003);
    for (kind, got) in [
        (
            ControllerKind::HIPC,
            rows[0].result(ControllerKind::HIPC).unwrap(),
        ),
        (
            ControllerKind::HAIPC,
            rows[0].result(ControllerKind::HAIPC).unwrap(),
        ),
    ] {
        let m = Simulation::perturbed(&cfg, kind, &p).unwrap().run(|_| {});
        assert_eq!(
            got.control_tau_sae.to_bits(),
            m.control_torque.sae.to_bits(),
            "{kind:?}"
        );
        assert_eq!(
            got.contact_tau_error_sae.to_bits(),
            m.contact_torque_error.sae.to_bits(),
            "{kind:?}"
        );
        // The model error changed the session (the comparison is not vacuous).
        let exact = Simulation::new(&cfg, kind).unwrap().run(|_| {});
        assert_ne!(exact.control_torque.sae, m.control_torque.sae, "{kind:?}");
    }
}

/// Any list of controllers: the AAN pair on two points, each equal to its own session bit for
/// bit, their columns in the CSV in the study's order, no HIPC-vs-HAIPC saving (neither ran);
/// a repeated or empty list is refused naming the field.
#[test]
fn a_study_runs_any_list_of_controllers_in_its_order() {
    let f = StudyFile::new(
        "controllers",
        r#"
controllers = ["aan-wolbrecht", "compliant-pd"]
duration_s = 12.0
[[grid]]
name = "amplitude"
axes = [{ axis = "patient_amplitude_nm", values = [2.0, 3.0] }]
"#,
    );
    let study = f.load();
    let rows = run_on(2, &study);
    assert_eq!(rows.len(), 2);
    let kinds: Vec<ControllerKind> = rows[0].results.iter().map(|(k, _)| *k).collect();
    assert_eq!(
        kinds,
        [ControllerKind::AAN_WOLBRECHT, ControllerKind::COMPLIANT_PD]
    );
    assert_eq!(rows[0].control_tau_reduction_pct, None);
    assert_eq!(rows[0].d_hat_range, None);
    for row in &rows {
        let (cfg, _) = study.point_config(&row.point);
        for (kind, got) in &row.results {
            let m = Simulation::new(&cfg, *kind).unwrap().run(|_| {});
            assert_eq!(
                got.control_tau_sae.to_bits(),
                m.control_torque.sae.to_bits(),
                "{kind:?} at {:?}",
                row.point
            );
        }
    }
    let w = rows[0].result(ControllerKind::AAN_WOLBRECHT).unwrap();
    let pd = rows[0].result(ControllerKind::COMPLIANT_PD).unwrap();
    assert_ne!(w.control_tau_sae, pd.control_tau_sae);
    let names: Vec<String> = sweep::csv_record(&rows[0])
        .into_iter()
        .map(|(k, _)| k)
        .collect();
    let at = |n: &str| {
        names
            .iter()
            .position(|k| k == n)
            .unwrap_or_else(|| panic!("{n}: {names:?}"))
    };
    assert!(at("aan_wolbrecht_control_tau_sae") < at("compliant_pd_control_tau_sae"));
    assert!(!names
        .iter()
        .any(|k| k.starts_with("hipc_") || k == "control_tau_reduction_pct"));

    for (list, rule) in [
        (r#"["hipc", "hipc"]"#, "hipc is named twice"),
        ("[]", "name at least one of"),
    ] {
        let bad = StudyFile::new(
            "bad-controllers",
            &format!("controllers = {list}\n[[grid]]\nname = \"g\"\naxes = [{{ axis = \"patient_amplitude_nm\", values = [2.0] }}]\n"),
        );
        let e = bad.error();
        assert!(e.contains("controllers") && e.contains(rule), "{e}");
    }
}

#[test]
fn the_batched_sweep_equals_every_session_run_alone() {
    // Points the lanes keep to the end and points they hand back (an unstable observer, a
    // stiffness that reaches a limit), a torque source, noise and model errors.
    let f = StudyFile::new(
        "batched",
        r#"
duration_s = 8.0
[[grid]]
name = "stiffness"
axes = [{ axis = "contact_stiffness_nm_per_rad", values = [1.0, 100.0, 10000.0] }]
[[grid]]
name = "model"
axes = [
  { axis = "patient_model", values = ["stiff_contact", "torque_source"] },
  { axis = "patient_amplitude_nm", values = [2.0, 6.0] },
]
[[grid]]
name = "noise_x_error"
axes = [
  { axis = "angle_noise_rad", values = [0.0, 1e-3] },
  { axis = "model_error", values = [-0.5, 0.3] },
]
[[grid]]
name = "eso"
axes = [{ axis = "eso_bandwidth_factor", values = [6.0, 100.0] }]
"#,
    );
    let study = f.load();
    let rows = run_on(2, &study);
    let shared = sweep::SharedPlan::of(&study);
    let points = study.points();
    assert_eq!(rows.len(), points.len());
    let mut unstable = 0;
    for (i, ((g, point), row)) in points.iter().zip(&rows).enumerate() {
        let alone = sweep::run_point_alone(&study, &shared, i, *g, point);
        // Debug prints every f64 in its shortest round-trip form: equal text, equal bits.
        assert_eq!(
            format!("{row:?}"),
            format!("{alone:?}"),
            "point {i}: {point:?}"
        );
        unstable += row.results.iter().filter(|(_, r)| r.unstable()).count();
    }
    assert!(
        unstable > 0,
        "the study must include sessions the lanes hand back"
    );
}
