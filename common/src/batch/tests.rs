//! The batch against the scalar loop, session by session, to the bit.

use super::*;
use crate::config::{ControllerKind, PatientModelKind, SessionConfig};
use crate::sim::Perturbation;

fn case1() -> SessionConfig {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../config/session/case1.toml");
    SessionConfig::load(std::path::Path::new(path)).unwrap()
}

fn bits(m: &SessionMetrics) -> String {
    // Debug prints every f64 to its shortest round-trip form: equal strings, equal bits.
    format!("{m:?}")
}

/// Each session of `sims` run by the batch equals it run alone; returns how many the lanes
/// ran to the end.
fn same_as_alone(sims: Vec<Simulation>) -> usize {
    let alone: Vec<Outcome> = sims.iter().cloned().map(run_scalar).collect();
    let batched = run(sims);
    for (i, (a, b)) in alone.iter().zip(&batched).enumerate() {
        assert_eq!(bits(&a.metrics), bits(&b.metrics), "session {i}: metrics");
        assert_eq!(
            a.iae_desired.to_bits(),
            b.iae_desired.to_bits(),
            "session {i}: IAE"
        );
        assert_eq!(
            a.iae_reference.to_bits(),
            b.iae_reference.to_bits(),
            "session {i}"
        );
        assert_eq!(
            a.protective_stop, b.protective_stop,
            "session {i}: the stop"
        );
    }
    batched.iter().filter(|o| o.batched).count()
}

fn with_gains(cfg: &SessionConfig, kind: ControllerKind, kp: [f64; 2], kd: [f64; 2]) -> Simulation {
    let mut cfg = cfg.clone();
    let pd = cfg.controllers.pd_of_mut(kind);
    pd.kp_nm_per_rad = kp;
    pd.kd_nms_per_rad = kd;
    let mut sim = Simulation::new(&cfg, kind).unwrap();
    sim.stop_at_protective_stop = true;
    sim
}

/// Four PD gain sets for each of HIPC and HAIPC on `cfg`: eight sessions.
fn four_gains_of_each(cfg: &SessionConfig) -> Vec<Simulation> {
    let mut sims = Vec::new();
    for kind in [ControllerKind::HIPC, ControllerKind::HAIPC] {
        for k in 0..4 {
            sims.push(with_gains(
                cfg,
                kind,
                [60.0 + 5.0 * k as f64, 40.0],
                [8.0, 5.0 + k as f64],
            ));
        }
    }
    sims
}

#[test]
fn case1_in_lanes_is_case1_alone_for_both_controllers() {
    let cfg = case1();
    let sims = four_gains_of_each(&cfg);
    assert_eq!(
        same_as_alone(sims),
        8,
        "all eight on the lanes' normal path"
    );
}

#[test]
fn a_lane_that_stops_is_run_alone_and_one_the_limits_shape_stays_in_lanes() {
    let cfg = case1();
    // Gains the limits shape, one that goes unstable, and two ordinary ones.
    let sims = vec![
        with_gains(&cfg, ControllerKind::HIPC, [60.0, 40.0], [8.0, 5.0]),
        with_gains(&cfg, ControllerKind::HIPC, [100.0, 100.0], [0.0, 0.0]),
        with_gains(&cfg, ControllerKind::HIPC, [1e4, 1e4], [20.0, 20.0]),
        with_gains(&cfg, ControllerKind::HIPC, [70.0, 30.0], [6.0, 4.0]),
    ];
    // And a slow torque rate limit, which the controller's shaping meets at the windows.
    let mut slow = cfg.clone();
    slow.limits.torque_rate_limit_nm_per_s = 30.0;
    let mut sims = sims;
    for kind in [ControllerKind::HIPC, ControllerKind::HAIPC] {
        sims.push(Simulation::new(&slow, kind).unwrap());
    }
    let alone: Vec<Outcome> = sims.iter().cloned().map(run_scalar).collect();
    assert!(alone.iter().any(|o| o.protective_stop));
    let shaped = |o: &&Outcome| {
        !o.protective_stop
            && o.metrics.controller_limited_ticks > 0
            && o.metrics.plant_limited_ticks == 0
    };
    assert!(
        alone.iter().any(|o| shaped(&o)),
        "a session the limits shape"
    );
    let batched = same_as_alone(sims);
    let running_on = alone
        .iter()
        .filter(|o| !o.protective_stop && o.metrics.plant_limited_ticks == 0)
        .count();
    assert_eq!(
        batched, running_on,
        "exactly the sessions that run on stay in lanes"
    );
}

#[test]
fn perturbed_sessions_noise_model_error_and_a_torque_source_in_lanes_equal_alone() {
    let cfg = case1();
    let mut sims = Vec::new();
    for (i, (noise, error)) in [
        (0.0, 0.0),
        (1e-3, 0.0),
        (0.0, -0.3),
        (5e-4, 0.2),
        (2e-4, 0.1),
    ]
    .into_iter()
    .enumerate()
    {
        for kind in [ControllerKind::HIPC, ControllerKind::HAIPC] {
            let p = Perturbation {
                angle_noise_rad: noise,
                model_error: error,
                seed: 40 + i as u64,
            };
            sims.push(Simulation::perturbed(&cfg, kind, &p).unwrap());
        }
    }
    let mut source = cfg.clone();
    source.patient.model = PatientModelKind::TorqueSource;
    for kind in [ControllerKind::HAIPC, ControllerKind::HIPC] {
        sims.push(Simulation::new(&source, kind).unwrap());
    }
    assert!(same_as_alone(sims) >= 8);
}

#[test]
fn sessions_the_lanes_do_not_cover_run_alone() {
    let cfg = case1();
    let mut sims = vec![Simulation::new(&cfg, ControllerKind::COMPLIANT_PD).unwrap()];
    let mut started = Simulation::new(&cfg, ControllerKind::HIPC).unwrap();
    started.plant.advance(None);
    sims.push(started);
    assert_eq!(same_as_alone(sims), 0);
}

#[test]
fn haipc_with_forgetting_and_projection_in_lanes_equals_alone() {
    use crate::control::rls::RlsProjection;
    let cfg = case1();
    let mut sims = Vec::new();
    for (lambda, projection) in [
        (0.99, RlsProjection::NonNegative),
        (0.95, RlsProjection::None),
        (1.0, RlsProjection::NonNegative),
        (0.9995, RlsProjection::None),
        (1.0, RlsProjection::None),
        (0.999, RlsProjection::NonNegative),
    ] {
        let mut c = cfg.clone();
        c.controllers.rls.forgetting_factor = lambda;
        c.controllers.rls.projection = projection;
        sims.push(Simulation::new(&c, ControllerKind::HAIPC).unwrap());
    }
    assert!(same_as_alone(sims) >= 4);
}

/// The admittance's error form (ERRATA: M_a(θ̈_d−θ̈_r) + D_a(θ̇_d−θ̇_r) + K_a(θ_d−θ_r) = τ̂_h),
/// which the shipped config does not select: in the lanes it equals the scalar loop to the bit,
/// for both controllers, and the lanes do run it (not the scalar fallback).
#[test]
fn the_admittance_error_form_in_lanes_equals_alone() {
    use crate::control::admittance::AdmittanceForm;
    let mut cfg = case1();
    cfg.controllers.admittance.form = AdmittanceForm::Error;
    let sims = four_gains_of_each(&cfg);
    let alone_printed = run_scalar(with_gains(
        &case1(),
        ControllerKind::HAIPC,
        [60.0, 40.0],
        [8.0, 5.0],
    ));
    let alone_error = run_scalar(sims[4].clone());
    assert_ne!(
        bits(&alone_printed.metrics),
        bits(&alone_error.metrics),
        "the error form must change the session, or this test tests nothing"
    );
    assert_eq!(same_as_alone(sims), 8, "all eight in the lanes");
}
