//! The teleop stage against TELEOP.md's acceptance criteria, pure and in lockstep: the
//! arbiter and shaper under random abuse (A1.1), singularity scaling (A1.2), the overlay's
//! fade (A1.3), stale, ended and lost streams with their time bounds (A2.1, A2.2, A2.4), jogs
//! (A3), targets (A4), delay, loss and reordering through the seeded delay line (A12, A13.2).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rehab_common::config::SessionConfig;
use rehab_common::exercise::ExercisePlan;
use rehab_common::robot::{RobotModel, Vec2};
use rehab_common::teleop::command::{Frame, JointName, Malformed, Rejection};
use rehab_common::teleop::delay_line::{DelayLine, Impairment, Loss};
use rehab_common::teleop::stage::LeaseEnd;
use rehab_common::teleop::workspace::{condition_at_reach, condition_number, Region, ServoStatus};
use rehab_common::teleop::{
    Grant, GuidanceMode, LostAction, Motion, Source, Teleop, TeleopCommand, TeleopConfig,
    TeleopInput, TeleopOutput, TeleopState, Verdict,
};

fn session() -> SessionConfig {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/session/case1.toml");
    SessionConfig::load(&dir).expect("the shipped session loads")
}

fn teleop_config() -> TeleopConfig {
    TeleopConfig {
        remote_guidance_allowed: true,
        ..TeleopConfig::default()
    }
}

/// A teleop stage on the shipped arm and exercise, stepped tick by tick.
struct Rig {
    teleop: Teleop,
    plan: ExercisePlan,
    model: RobotModel,
    dt: f64,
    tick: u64,
    seq: u64,
    lease: u64,
    out: Vec<TeleopOutput>,
}

impl Rig {
    fn new(cfg: &TeleopConfig) -> Rig {
        let s = session();
        let model = RobotModel::new(&s.robot);
        let plan = rehab_common::assembly::exercise_plan(&s);
        let teleop = Teleop::new(cfg, &s.limits, &model, &plan, s.control_period_s).unwrap();
        Rig {
            teleop,
            plan,
            model,
            dt: s.control_period_s,
            tick: 0,
            seq: 0,
            lease: 0,
            out: Vec::new(),
        }
    }

    fn grant(&mut self, mode: GuidanceMode) {
        self.lease += 1;
        self.seq = 0;
        let g = Grant {
            lease: self.lease,
            mode,
        };
        assert_eq!(
            self.teleop.receive(&TeleopInput::Grant(g), self.tick),
            Verdict::Noted
        );
    }

    fn send(&mut self, motion: Motion) -> Verdict {
        self.seq += 1;
        let c = TeleopCommand {
            lease: self.lease,
            seq: self.seq,
            source: Source::Native,
            frame: Frame::Unstated,
            motion,
        };
        self.teleop.receive(&TeleopInput::Command(c), self.tick)
    }

    fn input(&mut self, i: TeleopInput) -> Verdict {
        self.teleop.receive(&i, self.tick)
    }

    fn step(&mut self) -> TeleopOutput {
        let o = self.teleop.step(&self.plan, self.tick, self.dt);
        self.tick += 1;
        self.out.push(o);
        o
    }

    fn run(&mut self, ticks: u64) {
        for _ in 0..ticks {
            self.step();
        }
    }

    fn p(&self, i: usize) -> Vec2 {
        self.out[i].reference.endpoint
    }

    /// The reference's velocity by finite difference at output i (i ≥ 1).
    fn v(&self, i: usize) -> Vec2 {
        (self.p(i) - self.p(i - 1)) / self.dt
    }

    fn speed_now(&self) -> f64 {
        self.v(self.out.len() - 1).norm()
    }
}

fn twist(x: f64, y: f64) -> Motion {
    Motion::Twist {
        linear: [x, y, 0.0],
        angular: [0.0; 3],
    }
}

fn target(x: f64, y: f64) -> Motion {
    Motion::Target {
        point: Vec2::new(x, y),
        z: 0.0,
    }
}

#[test]
fn kappa_of_this_arm_matches_a_singular_value_decomposition() {
    let model = RobotModel::new(&session().robot);
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    for _ in 0..2000 {
        let theta = Vec2::new(rng.gen_range(-3.0..3.0), rng.gen_range(-1.55..1.55));
        let j = model.jacobian(&theta);
        let sv = j.svd(false, false).singular_values;
        let kappa = sv.max() / sv.min();
        let r = model.forward(&theta).norm();
        assert!(
            (condition_number(&j) - kappa).abs() <= 1e-6 * kappa,
            "θ {theta:?}"
        );
        assert!(
            (condition_at_reach(&model, r) - kappa).abs() <= 1e-6 * kappa,
            "θ {theta:?}"
        );
    }
}

#[test]
fn the_workspace_is_the_box_and_the_annulus_shrunk_and_keeps_every_margin() {
    let rig = Rig::new(&teleop_config());
    let w = *rig.teleop.workspace().unwrap();
    let (x, y) = w.bounds();
    assert_eq!((x, y), ([0.01, 0.54], [0.01, 0.54]));
    let [r_lo, r_hi] = w.reach();
    let model = rig.model;
    assert!(r_lo >= 0.05 + 0.01 - 1e-12 && r_hi <= 0.55 - 0.01 + 1e-12);
    assert!(condition_at_reach(&model, r_lo) <= 30.0 + 1e-6);
    assert!(condition_at_reach(&model, r_hi) <= 30.0 + 1e-6);
    // Every point of a fine grid inside keeps its joints 0.1 rad inside their ranges.
    let cfg = teleop_config();
    for i in 0..=265 {
        for j in 0..=265 {
            let p = Vec2::new(0.01 + i as f64 * 0.002, 0.01 + j as f64 * 0.002);
            if !w.contains(&p) {
                continue;
            }
            let theta = model.inverse(&p).unwrap();
            for k in 0..2 {
                let [lo, hi] = cfg.joint_limits_rad[k];
                assert!(
                    theta[k] >= lo + 0.1 && theta[k] <= hi - 0.1,
                    "{p:?}: {theta:?}"
                );
            }
            assert!(condition_at_reach(&model, p.norm()) <= 30.0 + 1e-6);
        }
    }
    // A joint range the region does not fit is refused, naming the joint.
    let narrow = TeleopConfig {
        joint_limits_rad: [[-0.5, 0.5], [-1.57, 1.57]],
        ..teleop_config()
    };
    let s = session();
    let err = Teleop::new(&narrow, &s.limits, &model, &rig.plan, 0.001).unwrap_err();
    assert!(err.to_string().contains("shoulder"), "{err}");
}

#[test]
fn without_a_lease_the_reference_is_the_exercise_bit_for_bit() {
    let mut rig = Rig::new(&teleop_config());
    rig.run(3000);
    for (k, o) in rig.out.iter().enumerate() {
        assert_eq!(o.reference, rig.plan.at(k as u64));
        assert_eq!(o.state, TeleopState::Idle);
    }
    // Refused commands change nothing either.
    assert_eq!(
        rig.send(twist(0.05, 0.0)),
        Verdict::Rejected(Rejection::NoLease)
    );
    rig.run(10);
    assert_eq!(rig.out[3005].reference, rig.plan.at(3005));
}

#[test]
fn a_stale_jog_halts_within_its_time_bound_and_travel() {
    // A2.1: v = 0.1 m/s, a_max = 1 m/s², T_stale = 100 ms: at rest by 100 + 100 + 2 ticks.
    let mut rig = Rig::new(&teleop_config());
    rig.run(100);
    rig.grant(GuidanceMode::Replace);
    let mut last_arrival = 0;
    for i in 0..500 {
        if i % 20 == 0 {
            assert_eq!(rig.send(twist(-0.1, 0.0)), Verdict::Applied);
            last_arrival = rig.tick;
        }
        rig.step();
    }
    rig.run(400);
    let stale_at = rig
        .out
        .iter()
        .enumerate()
        .skip(last_arrival as usize)
        .find(|(_, o)| o.state == TeleopState::Holding)
        .map(|(i, _)| i as u64);
    assert_eq!(
        stale_at,
        Some(last_arrival + 100),
        "Holding exactly T_stale after the last arrival"
    );
    let at_rest = (last_arrival as usize + 1..rig.out.len())
        .find(|&i| rig.v(i) == Vec2::zeros() && rig.v(i + 1) == Vec2::zeros())
        .unwrap();
    let bound = 100 + 100 + 2;
    assert!(
        at_rest as u64 - last_arrival <= bound,
        "at rest {} ticks after the last command (bound {bound})",
        at_rest as u64 - last_arrival
    );
    let travel = (rig.p(rig.out.len() - 1) - rig.p(last_arrival as usize - 1)).norm();
    assert!(
        travel <= 0.1 * 0.1 + 0.1 * 0.1 / 2.0 + 0.0005,
        "travel {travel} m"
    );
}

#[test]
fn an_explicit_end_or_a_zero_twist_decelerates_within_two_ticks() {
    for end in [Motion::End, twist(0.0, 0.0)] {
        let mut rig = Rig::new(&teleop_config());
        rig.grant(GuidanceMode::Replace);
        for i in 0..300 {
            if i % 20 == 0 {
                rig.send(twist(0.0, 0.08));
            }
            rig.step();
        }
        let cruising = rig.speed_now();
        assert!((cruising - 0.08).abs() < 1e-9, "{cruising}");
        assert_eq!(rig.send(end), Verdict::Applied);
        rig.step();
        rig.step();
        assert_eq!(rig.out.last().unwrap().state, TeleopState::Holding);
        assert!(
            rig.speed_now() < cruising - 0.0015,
            "{end:?}: still {}",
            rig.speed_now()
        );
    }
}

#[test]
fn a_jog_moves_the_distance_asked_and_an_excess_is_capped_and_flagged() {
    // A3.1: 0.05 m/s for 2 s, ended by a zero twist: 100 ± 0.5 mm.
    let mut rig = Rig::new(&teleop_config());
    rig.run(10);
    rig.grant(GuidanceMode::Replace);
    rig.send(twist(0.0, 0.0));
    rig.run(200);
    rig.send(twist(0.0, -0.05));
    let start = rig.tick as usize;
    for i in 1..=2000 {
        rig.step();
        if i % 20 == 0 && i < 2000 {
            rig.send(twist(0.0, -0.05));
        }
    }
    rig.send(twist(0.0, 0.0));
    rig.run(300);
    let moved = (rig.p(rig.out.len() - 1) - rig.p(start - 1)).norm();
    assert!((moved - 0.100).abs() <= 0.0005, "moved {moved} m");
    // A3.2: 0.3 m/s asked: 0.1 m/s given, flagged.
    let mut rig = Rig::new(&teleop_config());
    rig.grant(GuidanceMode::Replace);
    for i in 0..400 {
        if i % 20 == 0 {
            rig.send(twist(-0.3, 0.0));
        }
        rig.step();
    }
    assert!((rig.speed_now() - 0.1).abs() < 1e-9);
    let flagged = rig
        .out
        .iter()
        .filter(|o| o.flags & rehab_common::teleop::stage::flags::VELOCITY_CLAMPED != 0)
        .count();
    assert!(flagged > 0);
    assert!(rig.teleop.counts.clamped_ticks > 0);
}

#[test]
fn a_joint_jog_names_this_arms_joints_or_is_refused_whole() {
    let mut rig = Rig::new(&teleop_config());
    rig.grant(GuidanceMode::Replace);
    let jog = |names: [JointName; 2], count| Motion::JointJog {
        names,
        velocities: [0.2, -0.1],
        count,
        displacements: false,
    };
    assert_eq!(
        rig.send(jog([JointName::Unknown, JointName::None], 1)),
        Verdict::Rejected(Rejection::UnknownJoint)
    );
    assert_eq!(
        rig.send(jog([JointName::Shoulder, JointName::Shoulder], 2)),
        Verdict::Rejected(Rejection::UnknownJoint)
    );
    assert_eq!(
        rig.send(jog([JointName::Shoulder, JointName::Elbow], 2)),
        Verdict::Applied
    );
    let theta0 = rig.plan.at(0).theta_r;
    for i in 0..200 {
        if i % 20 == 0 && i > 0 {
            rig.send(jog([JointName::Shoulder, JointName::Elbow], 2));
        }
        rig.step();
    }
    let dtheta = rig.out.last().unwrap().reference.theta_r - theta0;
    assert!(
        dtheta[0] > 0.02 && dtheta[1] < -0.01,
        "the joints turned as asked: {dtheta:?}"
    );
}

#[test]
fn a_step_target_is_reached_in_time_without_overshoot_and_an_outside_one_is_clamped() {
    // A4.1: 80 mm, reached to 1 mm within 80/v_max + 2 v_max/a_max + 50 ms = 1.05 s.
    let mut rig = Rig::new(&teleop_config());
    rig.run(50);
    rig.grant(GuidanceMode::Replace);
    let p0 = rig.p(49);
    let goal = p0 + Vec2::new(-0.08, 0.0);
    let sent_at = rig.tick as usize;
    rig.send(target(goal[0], goal[1]));
    for i in 0..2000 {
        if i % 20 == 0 && i > 0 {
            rig.send(target(goal[0], goal[1]));
        }
        rig.step();
    }
    let reached = (sent_at..rig.out.len())
        .find(|&i| (rig.p(i) - goal).norm() <= 0.001)
        .unwrap();
    assert!(
        reached - sent_at <= 1050,
        "reached after {} ms",
        reached - sent_at
    );
    let overshoot = rig.out[sent_at..]
        .iter()
        .map(|o| goal[0] - o.reference.endpoint[0])
        .fold(f64::MIN, f64::max);
    assert!(overshoot <= 0.0005, "overshoot {overshoot} m");
    assert!((rig.p(rig.out.len() - 1) - goal).norm() < 1e-6);
    // A4.2: a target 1 m away ends at its projection, flagged.
    rig.send(target(1.0, 0.3));
    rig.run(5000);
    let w = *rig.teleop.workspace().unwrap();
    let end = rig.p(rig.out.len() - 1);
    assert!(
        (end - w.project(&Vec2::new(1.0, 0.3))).norm() < 1e-6,
        "{end:?}"
    );
    assert!(rig
        .out
        .iter()
        .any(|o| o.flags & rehab_common::teleop::stage::flags::TARGET_CLAMPED != 0));
}

#[test]
fn singularity_scaling_follows_moveit_servo_thresholds_and_codes() {
    let rig = Rig::new(&teleop_config());
    let w = *rig.teleop.workspace().unwrap();
    let model = rig.model;
    // The reach at a given κ, by bisection on an SVD (independent of the stage's own).
    let svd_kappa = |r: f64| {
        let s2 = (model.l1 * model.l1 + model.l2 * model.l2 - r * r) / (2.0 * model.l1 * model.l2);
        let theta = Vec2::new(0.0, s2.asin());
        let sv = model.jacobian(&theta).svd(false, false).singular_values;
        sv.max() / sv.min()
    };
    let reach_at = |kappa: f64| {
        let (mut a, mut b) = (0.35, 0.5499);
        for _ in 0..100 {
            let m = 0.5 * (a + b);
            if svd_kappa(m) < kappa {
                a = m
            } else {
                b = m
            }
        }
        a
    };
    let dir = Vec2::new(0.6, 0.8);
    for (kappa, approaching, scale, status) in [
        (10.0, true, 1.0, ServoStatus::NoWarning),
        (17.0 - 1e-6, true, 1.0, ServoStatus::NoWarning),
        (
            20.0,
            true,
            10.0 / 13.0,
            ServoStatus::DecelerateForApproachingSingularity,
        ),
        (
            29.0,
            true,
            1.0 / 13.0,
            ServoStatus::DecelerateForApproachingSingularity,
        ),
        (29.0, false, 1.0, ServoStatus::NoWarning),
        (
            40.0,
            false,
            20.0 / 26.0,
            ServoStatus::DecelerateForLeavingSingularity,
        ),
    ] {
        let p = dir * reach_at(kappa);
        let v = if approaching { dir * 0.05 } else { -dir * 0.05 };
        let (s, st) = w.singularity_scale(&p, &v);
        assert!(
            (s - scale).abs() < 1e-4,
            "κ {kappa}: scale {s}, expected {scale}"
        );
        assert_eq!(st, status, "κ {kappa}");
    }
    assert_eq!(
        w.singularity_scale(&(dir * reach_at(30.5)), &(dir * 0.05)),
        (0.0, ServoStatus::HaltForSingularity)
    );
    // A jog straight out toward the stretched arm: slowed (1), then stopped at its edge. (At
    // the shipped 10 mm shrink the workspace ends before κ reaches 17 on this arm; at 1 mm the
    // κ bound is the edge.)
    let mut rig = Rig::new(&TeleopConfig {
        workspace_shrink_m: 0.001,
        joint_limits_rad: [[-1.75, 1.75], [-1.7, 1.7]],
        ..teleop_config()
    });
    rig.grant(GuidanceMode::Replace);
    for i in 0..8000 {
        if i % 20 == 0 {
            let p = rig
                .out
                .last()
                .map_or(rig.plan.at(0).endpoint, |o| o.reference.endpoint);
            let out = p.normalize() * 0.1;
            rig.send(twist(out[0], out[1]));
        }
        rig.step();
    }
    let codes: Vec<_> = rig.out.iter().map(|o| o.status).collect();
    assert!(codes.contains(&ServoStatus::DecelerateForApproachingSingularity));
    let last = rig.p(rig.out.len() - 1);
    assert!(condition_at_reach(&model, last.norm()) <= 30.0 + 1e-6);
    assert!(
        rig.speed_now() < 1e-3,
        "stopped at the edge: {}",
        rig.speed_now()
    );
}

#[test]
fn an_overlay_fades_to_5_percent_within_3_tau_without_a_velocity_step() {
    // A1.3, overlay mode: a jog builds the offset to its 30 mm bound, then the stream stops.
    let mut rig = Rig::new(&teleop_config());
    rig.grant(GuidanceMode::Overlay);
    let mut last = 0;
    for i in 0..800 {
        if i % 20 == 0 {
            rig.send(twist(0.1, 0.0));
            last = rig.tick;
        }
        rig.step();
    }
    rig.run(2500);
    let offset = |r: &Rig, i: usize| r.p(i) - r.plan.at(r.out[i].exercise_tick).endpoint;
    let stale = (last + 100) as usize;
    let o_stale = offset(&rig, stale).norm();
    assert!(
        (o_stale - 0.030).abs() < 1e-5,
        "the offset held its bound: {o_stale}"
    );
    assert!(offset(&rig, stale + 1500).norm() <= 0.05 * o_stale);
    let dv_max = (1..rig.out.len() - 1)
        .map(|i| {
            ((offset(&rig, i + 1) - offset(&rig, i)) - (offset(&rig, i) - offset(&rig, i - 1)))
                .norm()
                / (rig.dt * rig.dt)
        })
        .fold(0.0, f64::max);
    assert!(
        dv_max <= 1.0 + 1e-6,
        "the offset's acceleration peaked at {dv_max} m/s²"
    );
    // The exercise ran on underneath, and once faded it is exactly the exercise again.
    let end = rig.out.len() - 1;
    assert_eq!(rig.out[end].reference, rig.plan.at(end as u64));
}

#[test]
fn a_lost_lease_holds_then_pauses_or_hands_back_along_a_bounded_blend() {
    for action in [LostAction::Pause, LostAction::HandBack] {
        let cfg = TeleopConfig {
            lost_action: action,
            ..teleop_config()
        };
        let mut rig = Rig::new(&cfg);
        rig.grant(GuidanceMode::Replace);
        for i in 0..1500 {
            if i % 20 == 0 {
                rig.send(target(0.12, 0.20));
            }
            rig.step();
        }
        rig.input(TeleopInput::LeaseEnded(LeaseEnd::Expired));
        let lost_at = rig.tick as usize;
        assert_eq!(
            rig.send(target(0.3, 0.3)),
            Verdict::Rejected(Rejection::NoLease)
        );
        rig.run(500);
        let lost_state = rig.out.last().unwrap().state;
        if action == LostAction::Pause {
            assert_eq!(
                lost_state,
                TeleopState::Lost,
                "waits for the session's resume"
            );
            rig.input(TeleopInput::HandBack);
        }
        rig.run(6000);
        let blend: Vec<usize> = (lost_at..rig.out.len())
            .filter(|&i| rig.out[i].state == TeleopState::HandingBack)
            .collect();
        let (first, last) = (blend[0], *blend.last().unwrap());
        assert!(
            last - first + 1 >= 2000 + 1000,
            "{action:?}: at least hand_back_s and the ramp"
        );
        // On the exercise at the end, and bounded all along.
        assert_eq!(rig.out[last + 1].state, TeleopState::Idle);
        let ex = rig.plan.at(rig.out[last + 1].exercise_tick).endpoint;
        assert!((rig.p(last + 1) - ex).norm() < 1e-9);
        for i in first.max(2)..last + 2 {
            let a = (rig.v(i) - rig.v(i - 1)).norm() / rig.dt;
            assert!(a <= 1.0 + 1e-6, "{action:?}: |a| {a} at {i}");
            assert!(
                rig.v(i).norm() <= 0.1 + 1e-9,
                "{action:?}: |v| {}",
                rig.v(i).norm()
            );
        }
        assert_eq!(rig.teleop.counts.lost, 1);
        assert_eq!(rig.teleop.counts.hand_backs, 1);
    }
}

/// One random input, garbage included (A1.1).
fn random_input(rng: &mut ChaCha8Rng, lease: u64, seq: &mut u64) -> TeleopInput {
    let wild = |rng: &mut ChaCha8Rng| match rng.gen_range(0..12) {
        0 => f64::NAN,
        1 => f64::INFINITY,
        2 => f64::NEG_INFINITY,
        3 => 1e9 * if rng.gen() { 1.0 } else { -1.0 },
        4 => 2e9,
        5 => rng.gen_range(-1.0..1.0),
        _ => rng.gen_range(-0.2..0.2),
    };
    let roll = rng.gen_range(0..100);
    if roll < 3 {
        return TeleopInput::Grant(Grant {
            lease: lease + 1,
            mode: if rng.gen() {
                GuidanceMode::Replace
            } else {
                GuidanceMode::Overlay
            },
        });
    }
    if roll < 5 {
        let end = [
            LeaseEnd::Released,
            LeaseEnd::Expired,
            LeaseEnd::Revoked,
            LeaseEnd::ClientLost,
            LeaseEnd::Stopped,
        ][rng.gen_range(0..5)];
        return TeleopInput::LeaseEnded(end);
    }
    if roll < 6 {
        return TeleopInput::HandBack;
    }
    let motion = match rng.gen_range(0..9) {
        0 | 1 => Motion::Target {
            point: Vec2::new(wild(rng) + 0.25, wild(rng) + 0.3),
            z: if rng.gen_range(0..10) == 0 { 0.1 } else { 0.0 },
        },
        2 | 3 => Motion::Twist {
            linear: [
                wild(rng),
                wild(rng),
                if rng.gen_range(0..10) == 0 { 0.1 } else { 0.0 },
            ],
            angular: [
                0.0,
                0.0,
                if rng.gen_range(0..10) == 0 {
                    wild(rng)
                } else {
                    0.0
                },
            ],
        },
        4 => {
            let names = [
                JointName::None,
                JointName::Shoulder,
                JointName::Elbow,
                JointName::Unknown,
            ];
            Motion::JointJog {
                names: [names[rng.gen_range(0..4)], names[rng.gen_range(0..4)]],
                velocities: [wild(rng), wild(rng)],
                count: rng.gen_range(0..4),
                displacements: rng.gen_range(0..10) == 0,
            }
        }
        5 => Motion::End,
        6 => Motion::Malformed(if rng.gen() {
            Malformed::Oversize
        } else {
            Malformed::Undecodable
        }),
        _ => Motion::Twist {
            linear: [wild(rng), wild(rng), 0.0],
            angular: [0.0; 3],
        },
    };
    *seq += 1;
    let claimed_seq = match rng.gen_range(0..10) {
        0 => seq.saturating_sub(rng.gen_range(0..3)),
        _ => *seq,
    };
    TeleopInput::Command(TeleopCommand {
        lease: match rng.gen_range(0..12) {
            0 => 0,
            1 => lease + 7,
            _ => lease,
        },
        seq: claimed_seq,
        source: Source::Log,
        frame: [Frame::Unstated, Frame::Base, Frame::Base, Frame::Other][rng.gen_range(0..4)],
        motion,
    })
}

/// Checks every bound at output `i` of a rig (A1.1).
fn check_bounds(rig: &Rig, i: usize, overlay: bool, cfg: &TeleopConfig) -> bool {
    let o = &rig.out[i];
    let w = rig.teleop.workspace().unwrap();
    let p = o.reference.endpoint;
    if o.state == TeleopState::Idle || o.state == TeleopState::Leased {
        return false;
    }
    assert!(
        w.contains(&p) || w.depth(&p) > -1e-12,
        "tick {i}: {p:?} outside the workspace"
    );
    let theta = o.reference.theta_r;
    for k in 0..2 {
        let [lo, hi] = cfg.joint_limits_rad[k];
        assert!(
            theta[k] >= lo + cfg.joint_limit_margin_rad - 1e-12
                && theta[k] <= hi - cfg.joint_limit_margin_rad + 1e-12
        );
    }
    assert!(condition_at_reach(&rig.model, p.norm()) <= cfg.hard_stop_singularity_threshold + 1e-6);
    if i < 2 {
        return true;
    }
    // The operator's part of the motion: all of it in replace, the offset in overlay.
    let part = |j: usize| {
        let ex = rig.plan.at(rig.out[j].exercise_tick).endpoint;
        if overlay {
            rig.p(j) - ex
        } else {
            rig.p(j)
        }
    };
    let prev_kind = |j: usize| matches!(rig.out[j].state, TeleopState::Idle | TeleopState::Leased);
    if prev_kind(i - 1) || prev_kind(i - 2) {
        return true;
    }
    let v1 = (part(i) - part(i - 1)) / rig.dt;
    let v0 = (part(i - 1) - part(i - 2)) / rig.dt;
    let bound = cfg.linear_scale_m_per_s;
    assert!(
        v1.norm() <= bound * (1.0 + 1e-9) + 1e-9,
        "tick {i}: |v| {}",
        v1.norm()
    );
    let a = (v1 - v0).norm() / rig.dt;
    if a > cfg.max_acceleration_m_per_s2 * (1.0 + 1e-6) + 1e-5 {
        for j in i.saturating_sub(6)..=i {
            let oj = &rig.out[j];
            eprintln!(
                "{j}: {:?} {:?} flags {} seq {} p {:?} v {:?}",
                oj.state,
                oj.status,
                oj.flags,
                oj.applied_seq,
                part(j),
                if j > 0 {
                    (part(j) - part(j - 1)) / rig.dt
                } else {
                    Vec2::zeros()
                }
            );
        }
    }
    assert!(
        a <= cfg.max_acceleration_m_per_s2 * (1.0 + 1e-6) + 1e-5,
        "tick {i} ({:?}): |a| {a}",
        o.state
    );
    true
}

#[test]
fn a_hundred_thousand_random_command_sequences_never_break_a_bound() {
    // A1.1: NaN, ±Inf, 1e9, wrong frames, unknown joints, old and repeated seqs, wrong
    // leases, oversize payloads, lease events at random; 100,000 sequences of 40 ticks.
    let mut rng = ChaCha8Rng::seed_from_u64(0x007e_1e0b);
    let mut totals = [0u64; 5];
    let base = Rig::new(&teleop_config());
    let variant = |n: u64| TeleopConfig {
        lost_action: if n.is_multiple_of(2) {
            LostAction::Pause
        } else {
            LostAction::HandBack
        },
        command_in_type: if n.is_multiple_of(3) {
            rehab_common::teleop::CommandInType::Unitless
        } else {
            rehab_common::teleop::CommandInType::SpeedUnits
        },
        ..teleop_config()
    };
    let limits = session().limits;
    let stages: Vec<Teleop> = (0..6)
        .map(|n| Teleop::new(&variant(n), &limits, &base.model, &base.plan, base.dt).unwrap())
        .collect();
    for n in 0..100_000u64 {
        let cfg = variant(n % 6);
        let mut rig = base.clone();
        rig.teleop = stages[(n % 6) as usize].clone();
        rig.tick = rng.gen_range(0..10_000);
        let (mut inputs, mut applied, mut rejected) = (0u64, 0u64, 0u64);
        let mut seq = 0;
        let mut lease = 0;
        let mut overlay = false;
        let mut held: Option<TeleopInput> = None;
        // Most sequences are short bursts; one in ten is a long session at a therapist's
        // rate (about 50 Hz, with gaps that go stale), long enough to reach the edge, lose the
        // lease, come to rest and hand back.
        let long = n % 10 == 0;
        let ticks = if long {
            rng.gen_range(300..3000)
        } else {
            rng.gen_range(20..60)
        };
        for _ in 0..ticks {
            let inputs_now = if long {
                (rng.gen_range(0..100) < 4) as u32
            } else {
                rng.gen_range(0..3)
            };
            for _ in 0..inputs_now {
                let fresh = random_input(&mut rng, lease, &mut seq);
                // A long session mostly holds its direction (a therapist's steady push).
                let input = match (long && rng.gen_range(0..10) < 8, held) {
                    (true, Some(TeleopInput::Command(mut c))) => {
                        seq += 1;
                        c.seq = seq;
                        c.lease = lease;
                        TeleopInput::Command(c)
                    }
                    _ => fresh,
                };
                if matches!(
                    input,
                    TeleopInput::Command(TeleopCommand {
                        motion: Motion::Twist { .. },
                        ..
                    })
                ) {
                    held = Some(input);
                }
                if let TeleopInput::Grant(g) = input {
                    lease = g.lease;
                    seq = 0;
                    if rig.teleop.state() == TeleopState::Idle
                        || rig.teleop.state() == TeleopState::Leased
                    {
                        overlay = g.mode == GuidanceMode::Overlay;
                    }
                }
                let command = matches!(input, TeleopInput::Command(_));
                match rig.input(input) {
                    Verdict::Applied => applied += 1,
                    Verdict::Rejected(_) => rejected += 1,
                    Verdict::Noted => assert!(!command),
                }
                inputs += command as u64;
            }
            rig.step();
            totals[3] += check_bounds(&rig, rig.out.len() - 1, overlay, &cfg) as u64;
        }
        let a = rig.teleop.arbiter();
        assert_eq!(a.accepted, applied);
        assert_eq!(a.rejections.total(), rejected);
        assert_eq!(
            applied + rejected,
            inputs,
            "every command applied or refused once"
        );
        totals[0] += applied;
        totals[1] += rejected;
        totals[2] += rig.teleop.counts.braked_ticks;
        totals[4] += rig.teleop.counts.hand_backs;
    }
    // The generator reached every side: commands applied and refused, ticks under guidance
    // (a third of all), the safety filter at the edge, hand-backs.
    let [applied, refused, braked, guided, hand_backs] = totals;
    assert!(applied > 100_000 && refused > 100_000, "{totals:?}");
    assert!(
        guided > 1_300_000 && braked > 100 && hand_backs > 100,
        "{totals:?}"
    );
}

impl Clone for Rig {
    fn clone(&self) -> Rig {
        Rig {
            teleop: self.teleop.clone(),
            plan: self.plan.clone(),
            model: self.model,
            dt: self.dt,
            tick: self.tick,
            seq: self.seq,
            lease: self.lease,
            out: Vec::new(),
        }
    }
}

#[test]
fn the_delay_line_repeats_its_seed_and_keeps_its_delay_and_loss() {
    // A13.1/A13.2 in process: 10⁵ messages, 5 % Bernoulli loss, 20 ± 10 ticks.
    let run = |seed| {
        let mut line: DelayLine<u64, 64> = DelayLine::new(Impairment {
            delay_ticks: 20,
            jitter_ticks: 10,
            loss: Loss::Bernoulli(0.05),
            seed,
        });
        let mut delivered = Vec::new();
        let mut delay_sum = 0u64;
        for t in 0..100_000u64 + 40 {
            if t < 100_000 {
                line.send(t, t);
            }
            while let Some(sent) = line.receive(t) {
                delay_sum += t - sent;
                delivered.push(sent);
            }
        }
        (delivered, delay_sum, line.stats)
    };
    let (a, delay_sum, stats) = run(11);
    assert_eq!(run(11).0, a, "the same seed, the same pattern");
    assert_ne!(run(12).0, a);
    let n = 100_000.0;
    let p = stats.lost as f64 / n;
    let half = 2.576 * (0.05 * 0.95 / n).sqrt();
    assert!((p - 0.05).abs() <= half, "loss {p}");
    let mean = delay_sum as f64 / a.len() as f64;
    assert!((mean - 20.0).abs() <= 0.5, "mean delay {mean} ticks");
    assert_eq!(stats.delivered + stats.lost + stats.overflow, stats.sent);
    assert!(
        stats.reordered > 1000,
        "jitter over the send interval reorders"
    );
    // Gilbert–Elliott with a mean burst of 5: long-run rate as its two states predict.
    let ge = Loss::GilbertElliott {
        p_good_to_bad: 0.01,
        p_bad_to_good: 0.2,
        loss_good: 0.0,
        loss_bad: 1.0,
    };
    let mut line: DelayLine<u64, 8> = DelayLine::new(Impairment {
        delay_ticks: 0,
        jitter_ticks: 0,
        loss: ge,
        seed: 3,
    });
    let mut bursts = (0u64, 0u64, false);
    for t in 0..200_000u64 {
        let got = line.send(t, t) && line.receive(t).is_some();
        if !got && !bursts.2 {
            bursts.0 += 1
        }
        bursts.1 += !got as u64;
        bursts.2 = !got;
    }
    let rate = bursts.1 as f64 / 200_000.0;
    assert!(
        (rate - ge.mean_rate()).abs() < 0.01,
        "{rate} vs {}",
        ge.mean_rate()
    );
    let mean_burst = bursts.1 as f64 / bursts.0 as f64;
    assert!((mean_burst - 5.0).abs() < 0.5, "mean burst {mean_burst}");
}

/// A therapist's 60 s path for target mode: a circle of 40 mm about the exercise's centre,
/// one lap in 12 s (26 mm/s), sent at 50 Hz.
fn therapist_point(t: f64) -> Vec2 {
    let w = std::f64::consts::TAU / 12.0;
    Vec2::new(0.25 + 0.04 * (w * t).cos(), 0.30 + 0.04 * (w * t).sin())
}

/// Runs the 60 s target path through a delay line; the RMSE of the reference against the
/// path shifted by the delay, the final error, and the rig.
fn target_path_through(imp: Impairment) -> (f64, f64, Rig) {
    let mut rig = Rig::new(&teleop_config());
    rig.grant(GuidanceMode::Replace);
    let mut line: DelayLine<TeleopCommand, 256> = DelayLine::new(imp);
    let (mut sq, mut n) = (0.0, 0u64);
    let total = 60_000 + 1500;
    for k in 0..total {
        if k % 20 == 0 && k < 60_000 {
            rig.seq += 1;
            let p = therapist_point(k as f64 / 1000.0);
            line.send(
                TeleopCommand {
                    lease: rig.lease,
                    seq: rig.seq,
                    source: Source::Log,
                    frame: Frame::Base,
                    motion: target(p[0], p[1]),
                },
                k,
            );
        }
        while let Some(c) = line.receive(k) {
            rig.input(TeleopInput::Command(c));
        }
        let o = rig.step();
        // Past the first lap's approach, against the path as it arrives (shifted by the delay).
        if (3000..60_000).contains(&k) {
            let shifted = therapist_point((k as f64 - imp.delay_ticks as f64) / 1000.0);
            sq += (o.reference.endpoint - shifted).norm_squared();
            n += 1;
        }
    }
    let last_sent = therapist_point(59_980.0 / 1000.0);
    let final_error = (rig.p(rig.out.len() - 1) - last_sent).norm();
    ((sq / n as f64).sqrt(), final_error, rig)
}

#[test]
fn target_mode_tracks_through_delay_and_loss_and_a_steady_delay_never_halts() {
    // A12.2 in lockstep: one-way 0/50/200 ms × loss 0/1/5/10 % (and a Gilbert–Elliott burst),
    // jitter ±10 ms.
    let mut report = Vec::new();
    for delay in [0u64, 50, 200] {
        for (loss, bound) in [
            (Loss::None, 0.002),
            (Loss::Bernoulli(0.01), 0.002),
            (Loss::Bernoulli(0.05), 0.002),
            (Loss::Bernoulli(0.10), 0.004),
            (
                Loss::GilbertElliott {
                    p_good_to_bad: 0.01,
                    p_bad_to_good: 0.2,
                    loss_good: 0.0,
                    loss_bad: 1.0,
                },
                0.004,
            ),
        ] {
            let jitter = if delay == 0 { 0 } else { 10 };
            let (rmse, final_error, rig) = target_path_through(Impairment {
                delay_ticks: delay,
                jitter_ticks: jitter,
                loss,
                seed: delay + 1,
            });
            report.push(format!(
                "{delay} ms {loss:?}: RMSE {:.3} mm, final {:.4} mm",
                rmse * 1e3,
                final_error * 1e3
            ));
            assert!(rmse <= bound, "{}", report.last().unwrap());
            assert!(final_error <= 0.001, "{}", report.last().unwrap());
            // A target stream holds while a gap is under T_stale: only a burst of five or more
            // lost packets (100 ms at 50 Hz) may, and the end of the stream does.
            if loss == Loss::None {
                assert_eq!(
                    rig.teleop.counts.stale, 1,
                    "{delay} ms: only the stream's end goes stale"
                );
            }
        }
    }
    eprintln!("{}", report.join("\n"));
}

#[test]
fn a_reordered_command_is_never_applied() {
    // A12.4: jitter ±30 ms on a 50 Hz jog reorders; each late packet is refused as old.
    let mut rig = Rig::new(&teleop_config());
    rig.grant(GuidanceMode::Replace);
    let mut line: DelayLine<TeleopCommand, 256> = DelayLine::new(Impairment {
        delay_ticks: 50,
        jitter_ticks: 30,
        loss: Loss::None,
        seed: 5,
    });
    let mut applied_seqs = Vec::new();
    for k in 0..30_000u64 {
        if k % 20 == 0 {
            rig.seq += 1;
            let v = if (k / 2000) % 2 == 0 { 0.03 } else { -0.03 };
            line.send(
                TeleopCommand {
                    lease: rig.lease,
                    seq: rig.seq,
                    source: Source::Log,
                    frame: Frame::Base,
                    motion: twist(v, 0.0),
                },
                k,
            );
        }
        while let Some(c) = line.receive(k) {
            if rig.input(TeleopInput::Command(c)) == Verdict::Applied {
                applied_seqs.push(c.seq);
            }
        }
        rig.step();
    }
    let reordered = line.stats.reordered;
    assert!(reordered > 100, "the jitter reordered {reordered}");
    assert_eq!(
        rig.teleop.arbiter().rejections.of(Rejection::OldSeq),
        reordered
    );
    assert!(
        applied_seqs.windows(2).all(|w| w[0] < w[1]),
        "applied in order only"
    );
}

#[test]
fn random_guidance_of_the_closed_loop_never_causes_a_protective_stop() {
    // A1.1's second half and A2.3: the same abuse through the whole loop (the simulated arm,
    // its patient, the ESO, HAIPC, the plant's limits): 200 sessions of 4 s, no protective
    // stop, no controller fault, every command applied or refused.
    use rehab_common::samples::PLANT_PROTECTIVE_STOP;
    use rehab_common::sim::Simulation;
    use rehab_common::teleop::log::TeleopLog;
    let mut cfg = session();
    cfg.duration_s = 4.0;
    let mut rng = ChaCha8Rng::seed_from_u64(0x00c1_05ed);
    let (mut guided_ticks, mut applied) = (0u64, 0u64);
    for _ in 0..200 {
        let mut entries = Vec::new();
        let (mut lease, mut seq) = (0, 0);
        let mut held: Option<TeleopInput> = None;
        for tick in 0..4000u64 {
            if rng.gen_range(0..100) >= 5 {
                continue;
            }
            let fresh = random_input(&mut rng, lease, &mut seq);
            let input = match (rng.gen_range(0..10) < 7, held) {
                (true, Some(TeleopInput::Command(mut c))) => {
                    seq += 1;
                    c.seq = seq;
                    c.lease = lease;
                    TeleopInput::Command(c)
                }
                _ => fresh,
            };
            if let TeleopInput::Grant(g) = input {
                lease = g.lease;
                seq = 0;
            }
            if matches!(
                input,
                TeleopInput::Command(TeleopCommand {
                    motion: Motion::Twist { .. } | Motion::Target { .. },
                    ..
                })
            ) {
                held = Some(input);
            }
            entries.push((tick, input));
        }
        let mut sim =
            Simulation::with_teleop_log(&cfg, cfg.controller, TeleopLog { entries }).unwrap();
        let mut stops = 0;
        let mut faults = 0;
        sim.run(|r| {
            stops += (r.joint_state.plant_mode == PLANT_PROTECTIVE_STOP) as u32;
            faults += (r.command.fault != 0) as u32;
            guided_ticks += (r.command.teleop_state >= 2) as u64;
        });
        assert_eq!(
            (stops, faults),
            (0, 0),
            "a protective stop or a fault under guidance"
        );
        applied += sim.controller().teleop().unwrap().arbiter().accepted;
    }
    assert!(
        guided_ticks > 100_000 && applied > 1000,
        "{guided_ticks} guided ticks, {applied} commands applied"
    );
}
