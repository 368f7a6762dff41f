//! Safety by fault injection on the plant and controller stages: NaN in, a runaway, missing
//! commands. (The multi-process faults — killed and stalled stages — are in `tests/`.)

mod support;

use rehab_common::config::ControllerKind;
use rehab_common::plant::PlantMode;
use rehab_common::safety::{ControllerFault, StopReason};
use rehab_common::samples::{Estimate, TorqueCommand};

fn command(tick: u64, tau: [f64; 2]) -> TorqueCommand {
    TorqueCommand {
        tick,
        tau,
        ..TorqueCommand::default()
    }
}

#[test]
fn a_nan_torque_command_stops_the_plant_naming_the_joint() {
    let cfg = support::load("case1");
    let mut plant = rehab_common::assembly::simulated_plant(&cfg).unwrap();
    plant.advance(Some(&command(0, [0.5, 0.1])));
    let js = plant.advance(Some(&command(1, [0.5, f64::NAN])));
    assert_eq!(
        plant.mode(),
        PlantMode::ProtectiveStop(StopReason::NonFiniteCommand { joint: 1 })
    );
    assert_eq!(
        js.stop_reason(),
        Some(StopReason::NonFiniteCommand { joint: 1 })
    );
    // Later good commands do not undo it (latched), and nothing non-finite comes out.
    for k in 2..100 {
        let js = plant.advance(Some(&command(k, [3.0, 3.0])));
        assert!(js
            .theta
            .iter()
            .chain(js.tau_applied_prev.iter())
            .all(|v| v.is_finite()));
        assert!(
            js.tau_applied_prev[0].abs() <= 0.5 * js.theta_dot[0].abs() + 0.5 * 3.0,
            "only damping: {:?}",
            js.tau_applied_prev
        );
    }
    assert!(matches!(
        plant.mode(),
        PlantMode::ProtectiveStop(StopReason::NonFiniteCommand { .. })
    ));
}

#[test]
fn a_nan_estimate_makes_the_controller_fault_and_the_plant_stop() {
    let cfg = support::load("case1");
    let mut controller = rehab_common::assembly::controller(&cfg, ControllerKind::HAIPC);
    let mut plant = rehab_common::assembly::simulated_plant(&cfg).unwrap();
    let js = plant.sample();
    let good = Estimate {
        tick: 0,
        theta: js.theta,
        ..Estimate::default()
    };
    let cmd = controller.step_sample(&good, cfg.control_period_s);
    assert_eq!(cmd.fault, 0);
    plant.advance(Some(&cmd));
    let bad = Estimate {
        tick: 1,
        theta: js.theta,
        tau_h_hat: [f64::NAN, 0.0],
        ..Estimate::default()
    };
    let cmd = controller.step_sample(&bad, cfg.control_period_s);
    // The estimate is checked whole before the law sees it.
    assert_eq!(cmd.fault, ControllerFault::CorruptEstimate.code());
    assert_eq!(cmd.tau, [0.0, 0.0]);
    plant.advance(Some(&cmd));
    assert_eq!(
        plant.mode(),
        PlantMode::ProtectiveStop(StopReason::ControllerFault {
            fault: ControllerFault::CorruptEstimate.code()
        })
    );
    assert_eq!(
        StopReason::ControllerFault { fault: cmd.fault }.culprit(),
        Some(rehab_common::samples::Stage::Estimator)
    );
    // The controller's memory was not poisoned: a good estimate gives a finite command again.
    let cmd = controller.step_sample(&Estimate { tick: 2, ..good }, cfg.control_period_s);
    assert!(cmd.tau.iter().all(|t| t.is_finite()) && cmd.fault == 0);
}

#[test]
fn a_runaway_trips_the_joint_speed_limit() {
    let cfg = support::load("case1");
    let mut plant = rehab_common::assembly::simulated_plant(&cfg).unwrap();
    let mut k = 0;
    while plant.mode() == PlantMode::Running && k < 2000 {
        plant.advance(Some(&command(k, [10.0, 5.0])));
        k += 1;
    }
    match plant.mode() {
        PlantMode::ProtectiveStop(StopReason::JointSpeedLimit { .. })
        | PlantMode::ProtectiveStop(StopReason::WorkspaceLimit) => {}
        m => panic!("full torque for {k} ticks: {m:?}"),
    }
    // The stop brakes the arm.
    let w0 = plant.state().theta_dot.norm();
    for _ in 0..3000 {
        plant.advance(Some(&command(k, [10.0, 5.0])));
    }
    assert!(
        plant.state().theta_dot.norm() < w0,
        "protective stop must slow the arm"
    );
}

#[test]
fn missing_commands_are_held_then_the_plant_stops() {
    let cfg = support::load("case1");
    let mut plant = rehab_common::assembly::simulated_plant(&cfg).unwrap();
    plant.advance(Some(&command(0, [0.2, 0.1])));
    for i in 0..20 {
        let js = plant.advance(None);
        assert_eq!(plant.mode(), PlantMode::Running, "held tick {i}");
        assert_eq!(js.held_command, 1);
        assert_eq!(
            js.tau_applied_prev,
            [0.2, 0.1],
            "the last command is repeated"
        );
    }
    plant.advance(None);
    assert_eq!(
        plant.mode(),
        PlantMode::ProtectiveStop(StopReason::CommandTimeout)
    );
}
