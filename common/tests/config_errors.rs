//! Bad configurations give clear errors naming the file, the field and the rule.

mod support;

use rehab_common::config::SessionConfig;
use support::ScratchConfig;

fn error_of(s: &ScratchConfig) -> String {
    SessionConfig::load(&s.session())
        .expect_err("must be rejected")
        .to_string()
}

#[test]
fn the_shipped_configs_load() {
    for case in ["case1", "case2", "learning", "passive"] {
        support::load(case);
    }
}

#[test]
fn negative_mass_is_rejected_naming_file_and_field() {
    let s = ScratchConfig::new("mass");
    s.set("robot.toml", "handle_mass_kg", "handle_mass_kg = -0.3");
    let e = error_of(&s);
    assert!(
        e.contains("robot.toml") && e.contains("handle_mass_kg") && e.contains("-0.3"),
        "{e}"
    );
}

#[test]
fn zero_period_is_rejected() {
    let s = ScratchConfig::new("period");
    s.set(
        "session/case1.toml",
        "control_period_s",
        "control_period_s = 0.0",
    );
    let e = error_of(&s);
    assert!(
        e.contains("case1.toml") && e.contains("control_period_s") && e.contains("positive"),
        "{e}"
    );
}

#[test]
fn unreachable_ellipse_is_rejected_naming_point_and_time() {
    let s = ScratchConfig::new("ellipse");
    s.set(
        "session/case1.toml",
        "semi_axes_m",
        "semi_axes_m = [0.40, 0.06]",
    );
    let e = error_of(&s);
    assert!(
        e.contains("exercise") && e.contains("unreachable") && e.contains("at t = "),
        "{e}"
    );
}

#[test]
fn inverted_limits_are_rejected() {
    let s = ScratchConfig::new("limits");
    s.set(
        "limits.toml",
        "workspace_x_m",
        "workspace_x_m = [0.55, 0.0]",
    );
    let e = error_of(&s);
    assert!(
        e.contains("limits.toml") && e.contains("workspace_x_m") && e.contains("min < max"),
        "{e}"
    );
    let s = ScratchConfig::new("torque");
    s.set(
        "limits.toml",
        "torque_limit_nm",
        "torque_limit_nm = [-10.0, 5.0]",
    );
    let e = error_of(&s);
    assert!(e.contains("torque_limit_nm[0]"), "{e}");
}

#[test]
fn unknown_field_missing_file_and_bad_syntax_are_named() {
    let s = ScratchConfig::new("typo");
    s.set("robot.toml", "link1_length_m", "link1_lenght_m = 0.3");
    let e = error_of(&s);
    assert!(
        e.contains("robot.toml") && e.contains("link1_lenght_m"),
        "{e}"
    );

    let s = ScratchConfig::new("missing");
    s.set(
        "session/case1.toml",
        "robot_file",
        "robot_file = \"../nope.toml\"",
    );
    let e = error_of(&s);
    assert!(
        e.contains("nope.toml") && e.contains("cannot be read"),
        "{e}"
    );

    let s = ScratchConfig::new("syntax");
    s.set(
        "limits.toml",
        "joint_speed_limit_rad_s",
        "joint_speed_limit_rad_s = = 3",
    );
    let e = error_of(&s);
    assert!(e.contains("limits.toml") && e.contains("line"), "{e}");
}

#[test]
fn overlapping_windows_and_out_of_box_paths_are_rejected() {
    let s = ScratchConfig::new("windows");
    s.set("session/case1.toml", "start_s = 12.0", "start_s = 6.5");
    let e = error_of(&s);
    assert!(e.contains("patient.window[1].start_s"), "{e}");

    let s = ScratchConfig::new("box");
    s.set(
        "limits.toml",
        "workspace_x_m",
        "workspace_x_m = [0.2, 0.55]",
    );
    let e = error_of(&s);
    assert!(e.contains("outside the workspace box"), "{e}");
}

#[test]
fn a_deadline_spin_beyond_half_the_period_is_rejected() {
    let s = ScratchConfig::new("spin");
    s.set(
        "robot_pc.toml",
        "deadline_spin_s",
        "deadline_spin_s = 0.0006",
    );
    let e = error_of(&s);
    assert!(
        e.contains("robot_pc.toml")
            && e.contains("deadline_spin_s")
            && e.contains("half the control period"),
        "{e}"
    );
}

#[test]
fn a_stage_at_or_above_the_plants_priority_is_rejected() {
    for line in ["plant_rt_priority = 80", "plant_rt_priority = 70"] {
        let s = ScratchConfig::new("prio");
        s.set("robot_pc.toml", "plant_rt_priority", line);
        let e = error_of(&s);
        assert!(
            e.contains("robot_pc.toml")
                && e.contains("placement.plant_rt_priority")
                && e.contains("above rt_priority (80)"),
            "{line}: {e}"
        );
    }
    let s = ScratchConfig::new("prio99");
    s.set(
        "robot_pc.toml",
        "plant_rt_priority",
        "plant_rt_priority = 120",
    );
    assert!(error_of(&s).contains("1–99"));
}

#[test]
fn hold_times_timeouts_torque_limits_and_window_counts_are_bounded() {
    let cases = [
        (
            "limits.toml",
            "command_hold_time_s",
            "command_hold_time_s = 1.0e6",
            "at most 0.1 s",
        ),
        (
            "limits.toml",
            "torque_limit_nm",
            "torque_limit_nm = [1000.0, 5.0]",
            "torque_limit_nm[0]",
        ),
        (
            "robot_pc.toml",
            "stage_timeout_s",
            "stage_timeout_s = 30.0",
            "stage_timeout_s",
        ),
        (
            "robot_pc.toml",
            "orphan_hold_s",
            "orphan_hold_s = 1.0e9",
            "orphan_hold_s",
        ),
        (
            "robot_pc.toml",
            "startup_timeout_s",
            "startup_timeout_s = 1.0e9",
            "startup_timeout_s",
        ),
    ];
    for (file, key, line, words) in cases {
        let s = ScratchConfig::new("bounds");
        s.set(file, key, line);
        let e = error_of(&s);
        assert!(e.contains(file) && e.contains(words), "{line}: {e}");
    }
    // Seventeen windows pass the file's other rules, and are rejected at load.
    let s = ScratchConfig::new("windows17");
    let windows: String = (0..17)
        .map(|i| {
            format!(
                "\n[[patient.window]]\nstart_s = {}.0\nend_s = {}.5\namplitude_nm = [1.0, 1.0]\n",
                i, i
            )
        })
        .collect();
    s.set("session/case1.toml", "duration_s", "duration_s = 30.0");
    let path = s.session();
    let text = std::fs::read_to_string(&path).unwrap();
    let cut = text.find("[[patient.window]]").unwrap();
    std::fs::write(&path, format!("{}{windows}", &text[..cut])).unwrap();
    let e = error_of(&s);
    assert!(
        e.contains("patient.window") && e.contains("at most 16"),
        "{e}"
    );
}

#[test]
fn a_learning_patient_with_bad_or_missing_values_is_rejected_naming_the_field_and_rule() {
    let learning = |tag: &str, key: &str, line: &str| {
        let s = ScratchConfig::new(tag);
        s.set("session/learning.toml", key, line);
        SessionConfig::load(&s.dir.join("session/learning.toml"))
            .expect_err("must be rejected")
            .to_string()
    };
    for (tag, key, line, field, rule) in [
        (
            "ability",
            "ability_start",
            "ability_start = 1.5",
            "patient.learning.ability_start",
            "[0, 1]",
        ),
        (
            "ability-nan",
            "ability_start",
            "ability_start = nan",
            "patient.learning.ability_start",
            "[0, 1]",
        ),
        (
            "change",
            "ability_change_per_movement",
            "ability_change_per_movement = -2.0",
            "patient.learning.ability_change_per_movement",
            "[−1, 1]",
        ),
        (
            "tone",
            "passive_damping_nms_per_rad",
            "passive_damping_nms_per_rad = [1.5, -1.0]",
            "patient.learning.passive_damping_nms_per_rad",
            "",
        ),
        (
            "tremor",
            "tremor_frequency_hz",
            "tremor_frequency_hz = 600.0",
            "patient.learning.tremor_frequency_hz",
            "half the control rate",
        ),
        (
            "table",
            "model = \"learning\"",
            "model = \"stiff_contact\"",
            "patient.learning",
            "model = \"learning\" only",
        ),
    ] {
        let e = learning(tag, key, line);
        assert!(
            e.contains("learning.toml") && e.contains(field) && e.contains(rule),
            "{tag}: {e}"
        );
    }
    // The learning model without its table, and with windows.
    let s = ScratchConfig::new("no-table");
    s.set("session/case1.toml", "model = ", "model = \"learning\"");
    let e = error_of(&s);
    assert!(
        e.contains("patient.learning") && e.contains("needs its [patient.learning] table"),
        "{e}"
    );
}

/// The assist-as-needed controllers' sections are checked where their laws are, and named.
#[test]
fn bad_assist_as_needed_parameters_are_rejected_naming_the_file_and_field() {
    for (key, line, field) in [
        (
            "forgetting_factor = 0.5",
            "forgetting_factor = 0.0",
            "error_based_assist.forgetting_factor",
        ),
        (
            "bins_per_movement",
            "bins_per_movement = 20000",
            "error_based_assist.bins_per_movement",
        ),
        (
            "force_decay_rate_per_s",
            "force_decay_rate_per_s = -1.0",
            "model_based_assist.force_decay_rate_per_s",
        ),
        (
            "basis_per_joint",
            "basis_per_joint = 1",
            "model_based_assist.basis_per_joint",
        ),
    ] {
        let s = ScratchConfig::new("assist");
        s.set("controllers.toml", key, line);
        let e = error_of(&s);
        assert!(
            e.contains("controllers.toml") && e.contains(field),
            "{line}: {e}"
        );
    }
}

#[test]
fn bad_teleop_bounds_are_rejected_naming_file_field_and_rule() {
    for (line_key, line, field, rule) in [
        (
            "linear_scale_m_per_s",
            "linear_scale_m_per_s = 2.0",
            "teleop.linear_scale_m_per_s",
            "at most 0.5",
        ),
        (
            "incoming_command_timeout_s",
            "incoming_command_timeout_s = 0.001",
            "teleop.incoming_command_timeout_s",
            "five control periods",
        ),
        (
            "lease_ttl_s",
            "lease_ttl_s = 0.15",
            "teleop.lease_ttl_s",
            "twice",
        ),
        (
            "max_jerk_m_per_s3",
            "max_jerk_m_per_s3 = 10.0",
            "teleop.max_jerk_m_per_s3",
            "two control periods",
        ),
        (
            "hard_stop_singularity_threshold",
            "hard_stop_singularity_threshold = 12.0",
            "teleop.hard_stop_singularity_threshold",
            "lower",
        ),
        (
            "overlay_fade_tau_s",
            "overlay_fade_tau_s = nan",
            "teleop.overlay_fade_tau_s",
            "positive",
        ),
        // The workspace against the arm: a shoulder range it does not fit.
        (
            "joint_limits_rad",
            "joint_limits_rad = [[-0.5, 0.5], [-1.57, 1.57]]",
            "teleop",
            "shoulder",
        ),
        // ... and against the exercise: shrunk until the ellipse lies outside it.
        (
            "workspace_shrink_m",
            "workspace_shrink_m = 0.2",
            "teleop",
            "outside the teleop workspace",
        ),
    ] {
        let s = ScratchConfig::new("teleop");
        s.set("robot_pc.toml", line_key, line);
        let e = error_of(&s);
        assert!(
            e.contains("robot_pc.toml") && e.contains(&format!("`{field}`")) && e.contains(rule),
            "{line}: {e}"
        );
    }
}
