//! The enforcement layer every driver runs behind (`plant::enforcement`): the command checks,
//! the controlled stop's ramp, the stage outputs' own checks, and properties of the plant step
//! over arbitrary command streams (proptest).

mod support;

use proptest::prelude::*;
use rehab_common::config::ControllerKind;
use rehab_common::plant::{ControlledStopCause, DriverError, PlantMode};
use rehab_common::safety::{ControllerFault, EstimatorFault, SequenceFault, StopReason};
use rehab_common::samples::{Estimate, Sample, Stage, TorqueCommand};

fn command(tick: u64, tau: [f64; 2]) -> TorqueCommand {
    TorqueCommand {
        tick,
        tau,
        ..TorqueCommand::default()
    }
}

const BAD: [f64; 4] = [f64::NAN, f64::INFINITY, f64::NEG_INFINITY, 1e300];

#[test]
fn a_controlled_stop_ramps_the_torque_to_zero_within_the_rate_limit_then_holds() {
    let cfg = support::load("case1");
    let rate = cfg.limits.torque_rate_limit_nm_per_s * cfg.control_period_s;
    let mut plant = rehab_common::assembly::simulated_plant(&cfg).unwrap();
    // Build up 3 N·m on joint 1, −2 N·m on joint 2 at the rate limit (1 N·m per tick).
    for k in 0..5 {
        plant.advance(Some(&command(k, [3.0, -2.0])));
    }
    assert_eq!(plant.applied(), rehab_common::robot::Vec2::new(3.0, -2.0));
    plant.controlled_stop(ControlledStopCause::Commanded);
    let mut prev = plant.applied();
    let mut settled_at = None;
    for k in 5..60 {
        // Commands keep coming and are ignored; a missing one never times out a stopping plant.
        let cmd = command(k, [10.0, 5.0]);
        let js = plant.advance((k % 3 != 0).then_some(&cmd));
        let tau = plant.applied();
        for j in 0..2 {
            assert!(
                (tau[j] - prev[j]).abs() <= rate * (1.0 + 1e-12),
                "tick {k} joint {j}: {} → {}",
                prev[j],
                tau[j]
            );
        }
        prev = tau;
        match js.mode() {
            Some(PlantMode::ControlledStop {
                settled: true,
                cause,
            }) => {
                assert_eq!(cause, ControlledStopCause::Commanded);
                settled_at.get_or_insert(k);
            }
            Some(PlantMode::ControlledStop { settled: false, .. }) => {
                assert!(settled_at.is_none(), "settled is latched")
            }
            m => panic!("tick {k}: {m:?}"),
        }
    }
    // 3 N·m at 1 N·m per tick: zero on the third tick, and the hold goes on from there.
    assert_eq!(settled_at, Some(7), "settled within max|τ| / rate ticks");
    // A fault during the stop is still a protective stop, and it latches.
    plant.protective_stop(StopReason::HardwareEstop);
    plant.controlled_stop(ControlledStopCause::SessionEnd);
    assert_eq!(
        plant.mode(),
        PlantMode::ProtectiveStop(StopReason::HardwareEstop)
    );
}

#[test]
fn a_command_beyond_the_torque_limit_or_with_a_corrupt_field_stops_the_plant_naming_it() {
    let cfg = support::load("case1");
    let mut plant = rehab_common::assembly::simulated_plant(&cfg).unwrap();
    plant.advance(Some(&command(0, [10.0 * (1.0 + 1e-12), -5.0])));
    assert!(
        plant.mode().is_running(),
        "rounding at the limit is not a fault"
    );
    plant.advance(Some(&command(1, [0.0, -5.01])));
    assert_eq!(
        plant.mode(),
        PlantMode::ProtectiveStop(StopReason::CommandOutOfRange { joint: 1 })
    );
    // Every field of the command, every kind of corruption: the stop names the field.
    for field in 0..TorqueCommand::FIELDS.len() {
        for bad in BAD {
            let mut plant = rehab_common::assembly::simulated_plant(&cfg).unwrap();
            let mut c = command(0, [0.1, 0.1]);
            c.field_mut(field).unwrap()[1] = bad;
            plant.advance(Some(&c));
            let expected = match (field, bad.is_finite()) {
                (0, false) => StopReason::NonFiniteCommand { joint: 1 },
                (0, true) => StopReason::CommandOutOfRange { joint: 1 },
                (f, _) => StopReason::CorruptCommand { field: f as u8 },
            };
            assert_eq!(
                plant.mode(),
                PlantMode::ProtectiveStop(expected),
                "{} = {bad}",
                TorqueCommand::FIELDS[field]
            );
            assert!(plant.applied().iter().all(|t| t.is_finite()));
            assert_eq!(expected.culprit(), Some(Stage::Controller));
        }
    }
}

#[test]
fn an_estimate_with_any_corrupt_field_or_a_fault_code_is_a_fault_command_naming_the_estimator() {
    let cfg = support::load("case1");
    let plant = rehab_common::assembly::simulated_plant(&cfg).unwrap();
    let js = plant.sample();
    let good = Estimate {
        tick: 0,
        theta: js.theta,
        ..Estimate::default()
    };
    for field in 0..Estimate::FIELDS.len() {
        for bad in BAD {
            let mut controller = rehab_common::assembly::controller(&cfg, ControllerKind::HAIPC);
            let mut e = good;
            e.field_mut(field).unwrap()[0] = bad;
            let c = controller.step_sample(&e, cfg.control_period_s);
            assert_eq!(
                c.fault,
                ControllerFault::CorruptEstimate.code(),
                "{field} {bad}"
            );
            assert_eq!(c.tau, [0.0, 0.0]);
            assert!(
                c.first_corrupt_field().is_none(),
                "the fault command is clean"
            );
        }
    }
    let mut controller = rehab_common::assembly::controller(&cfg, ControllerKind::HIPC);
    let c = controller.step_sample(
        &Estimate {
            fault: EstimatorFault::Injected.code(),
            ..good
        },
        cfg.control_period_s,
    );
    let fault = ControllerFault::from_code(c.fault).unwrap();
    assert_eq!(fault, ControllerFault::Estimator(EstimatorFault::Injected));
    assert_eq!(fault.culprit(), Stage::Estimator);
    // A JointState with a corrupt field never reaches the observer.
    let mut eso = rehab_common::assembly::eso(&cfg);
    let mut bad = js;
    bad.theta_dot[1] = f64::NAN;
    let e = eso.step_sample(&bad, cfg.control_period_s);
    assert_eq!(e.fault, EstimatorFault::CorruptJointState.code());
    assert!(e.first_corrupt_field().is_none());
    let e = eso.step_sample(&js, cfg.control_period_s);
    assert!(e.fault == 0 && e.first_corrupt_field().is_none());
}

#[test]
fn every_fault_code_round_trips_and_sequence_faults_are_judged_by_tick() {
    use SequenceFault::*;
    assert_eq!(SequenceFault::judge(None, 7), None);
    assert_eq!(SequenceFault::judge(Some(6), 7), None);
    assert_eq!(SequenceFault::judge(Some(7), 7), Some(Duplicate));
    assert_eq!(SequenceFault::judge(Some(8), 7), Some(Stale));
    assert_eq!(SequenceFault::judge(Some(5), 7), Some(Future));
    assert_eq!(SequenceFault::judge(Some(u64::MAX), 0), Some(Stale));
    for s in [Stale, Duplicate, Future] {
        for f in [
            ControllerFault::EstimateOutOfSequence(s),
            ControllerFault::Estimator(EstimatorFault::JointStateOutOfSequence(s)),
        ] {
            assert_eq!(ControllerFault::from_code(f.code()), Some(f));
        }
        let r = StopReason::CommandSequence { fault: s };
        let (c, d, w) = r.encode();
        assert_eq!(StopReason::decode(c, d, w), Some(r));
    }
    for code in 0..=255u8 {
        if let Some(f) = ControllerFault::from_code(code) {
            assert_eq!(f.code(), code);
        }
        if let Some(f) = EstimatorFault::from_code(code) {
            assert_eq!(f.code(), code);
        }
    }
}

/// A command the property tests feed: good, missing, or broken in one way.
fn arb_command() -> impl Strategy<Value = Option<([f64; 2], u8)>> {
    let value = prop_oneof![
        8 => -12.0..12.0f64,
        1 => Just(f64::NAN),
        1 => Just(f64::INFINITY),
        1 => Just(1e300),
    ];
    prop_oneof![
        10 => (value.clone(), value, prop_oneof![20 => Just(0u8), 1 => 1..=255u8])
            .prop_map(|(a, b, f)| Some(([a, b], f))),
        3 => Just(None),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    /// Whatever the commands: the applied torque is finite and within the limits, within the
    /// rate limit while running, the stop is latched, and a stream that stops coming stops the
    /// plant within hold ticks + 1 of the last good command.
    #[test]
    fn the_plant_step_is_finite_limited_and_latched(
        commands in proptest::collection::vec(arb_command(), 1..120),
        silent_tail in 0usize..40,
    ) {
        let cfg = support::load("case1");
        let lim = cfg.limits.torque_limit_nm;
        let rate = cfg.limits.torque_rate_limit_nm_per_s * cfg.control_period_s;
        let hold = (cfg.limits.command_hold_time_s / cfg.control_period_s).round() as usize;
        let mut plant = rehab_common::assembly::simulated_plant(&cfg).unwrap();
        let mut first_stop: Option<StopReason> = None;
        let mut last_good = None;
        let mut prev = plant.applied();
        let stream = commands.iter().copied().chain(std::iter::repeat_n(None, silent_tail));
        for (k, c) in stream.enumerate() {
            let cmd = c.map(|(tau, fault)| TorqueCommand { tick: k as u64, tau, fault, ..Default::default() });
            let was_running = plant.mode().is_running();
            let js = plant.advance(cmd.as_ref());
            let tau = plant.applied();
            for j in 0..2 {
                prop_assert!(tau[j].is_finite() && tau[j].abs() <= lim[j], "tick {k}: {tau:?}");
                if was_running && plant.mode().is_running() {
                    prop_assert!((tau[j] - prev[j]).abs() <= rate * (1.0 + 1e-12));
                }
            }
            prop_assert!(js.first_corrupt_field().is_none(), "published sample finite");
            prev = tau;
            match (first_stop, plant.mode()) {
                (None, PlantMode::ProtectiveStop(r)) => first_stop = Some(r),
                (Some(r), m) => prop_assert_eq!(m, PlantMode::ProtectiveStop(r), "latched"),
                (None, _) => {}
            }
            if first_stop.is_none() && cmd.is_some() {
                last_good = Some(k);
            }
            if first_stop.is_none() {
                let since = k - last_good.unwrap_or(0);
                prop_assert!(since <= hold + 1, "running {since} ticks after the last good command");
            }
        }
    }
}

/// A driver that fails as told: its first read, or its apply from a tick on.
struct FailingDriver {
    arm: rehab_common::plant::SimulatedArm,
    first_read_fails: bool,
    apply_fails_from: Option<u64>,
    applied: u64,
}

impl rehab_common::plant::Driver for FailingDriver {
    fn read(&mut self) -> Result<rehab_common::plant::Reading, rehab_common::plant::DriverError> {
        if std::mem::take(&mut self.first_read_fails) {
            return Err(rehab_common::plant::DriverError::DriveLost { joint: 0, node: 1 });
        }
        Ok(self.arm.reading())
    }
    fn apply(
        &mut self,
        tau: &rehab_common::robot::Vec2,
    ) -> Result<(), rehab_common::plant::DriverError> {
        self.applied += 1;
        if self.apply_fails_from.is_some_and(|k| self.applied > k) {
            return Err(rehab_common::plant::DriverError::DriveFault {
                joint: 1,
                node: 2,
                code: 0x2310,
            });
        }
        self.arm.step(tau);
        Ok(())
    }
    fn estop_open(&self) -> Option<bool> {
        None
    }
}

#[test]
fn a_driver_error_is_a_protective_stop_naming_joint_node_and_code() {
    let cfg = support::load("case1");
    let driver = FailingDriver {
        arm: rehab_common::assembly::simulated_arm(&cfg).unwrap(),
        first_read_fails: false,
        apply_fails_from: Some(3),
        applied: 0,
    };
    let mut plant = rehab_common::assembly::enforced(driver, &cfg);
    for k in 0..3 {
        plant.advance(Some(&command(k, [0.1, 0.0])));
        assert!(plant.mode().is_running(), "tick {k}");
    }
    let js = plant.advance(Some(&command(3, [0.1, 0.0])));
    let want = StopReason::Driver(DriverError::DriveFault {
        joint: 1,
        node: 2,
        code: 0x2310,
    });
    assert_eq!(plant.mode(), PlantMode::ProtectiveStop(want));
    // The stop travels whole in the sample: joint, node and the 16-bit code.
    assert_eq!(js.stop_reason(), Some(want));
    assert_eq!(
        want.to_string(),
        "drive fault on joint 2 (node 2): error code 0x2310"
    );
    // A driver that cannot give its first reading starts stopped.
    let driver = FailingDriver {
        arm: rehab_common::assembly::simulated_arm(&cfg).unwrap(),
        first_read_fails: true,
        apply_fails_from: None,
        applied: 0,
    };
    let plant = rehab_common::assembly::enforced(driver, &cfg);
    assert_eq!(
        plant.mode(),
        PlantMode::ProtectiveStop(StopReason::Driver(DriverError::DriveLost {
            joint: 0,
            node: 1
        }))
    );
}

#[test]
fn the_end_point_from_the_arms_own_sines_is_the_forward_kinematics_bit_for_bit() {
    // The simulated arm hands its sines and cosines of θ to the enforcement layer with the
    // reading; the end point must be what computing them again gives, on every tick.
    use rehab_common::robot::{RobotModel, Trig};
    use rehab_common::samples::v;
    use rehab_common::sim::Simulation;
    let cfg = support::load("case1");
    let model = RobotModel::new(&cfg.robot);
    let mut sim = Simulation::new(&cfg, ControllerKind::HAIPC).unwrap();
    let mut ticks = 0;
    sim.run(|r| {
        let js = &r.joint_state;
        assert_eq!(
            js.endpoint,
            {
                let p = model.forward(&v(js.theta));
                [p[0], p[1]]
            },
            "tick {}",
            js.tick
        );
        ticks += 1;
    });
    let reading = sim.plant.reading();
    assert_eq!(reading.trig, Some(Trig::new(&reading.theta)));
    assert_eq!(ticks, cfg.ticks());
}
