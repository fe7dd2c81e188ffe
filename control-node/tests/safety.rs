#![allow(clippy::neg_cmp_op_on_partial_ord, clippy::needless_range_loop)]
//! Safety of the control node: nothing out of limits ever reaches a backend,
//! bad targets are refused before any motion, path lengths follow the geometry.

use std::sync::{Arc, Mutex, OnceLock};

use control_node::arm::{Arm, MeasuredJoints};
use control_node::config::Config;
use control_node::interpolation::Waypoint;
use control_node::limits::{LimitedArm, StartRules};
use control_node::planner::{plan_joint_move, JointTrajectory};
use control_node::rig;
use control_node::viewpoints::ViewpointSet;
use geometry::look_at;
use nalgebra::Point3;
use proptest::prelude::*;
use protocol::ControlError;

/// A backend that records what reaches it.
#[derive(Clone, Default)]
struct Recorder {
    joints: Arc<Mutex<Vec<f64>>>,
    received: Arc<Mutex<Vec<JointTrajectory>>>,
}

impl Arm for Recorder {
    fn joint_state(&mut self) -> Result<MeasuredJoints, ControlError> {
        Ok(MeasuredJoints::at_rest(self.joints.lock().unwrap().clone()))
    }
    fn execute(&mut self, t: &JointTrajectory) -> Result<(), ControlError> {
        self.received.lock().unwrap().push(t.clone());
        *self.joints.lock().unwrap() = t.end().unwrap().to_vec();
        Ok(())
    }
    fn stop(&mut self) -> Result<(), ControlError> {
        Ok(())
    }
}

struct Cell {
    robot: control_node::motion::Robot,
    set: ViewpointSet,
}

fn cell() -> (control_node::motion::Robot, control_node::scene::Scene) {
    let cfg = Config::default();
    let scene = rig::scene(&cfg).unwrap();
    (rig::robot(&cfg, &scene).unwrap(), scene)
}

/// The default cell with its viewpoint set, built once for all cases.
fn shared_cell() -> &'static Cell {
    static CELL: OnceLock<Cell> = OnceLock::new();
    CELL.get_or_init(|| {
        let cfg = Config::default();
        let (robot, scene) = cell();
        let set = ViewpointSet::build(&robot, &scene, &cfg.viewpoints).unwrap();
        Cell { robot, set }
    })
}

/// An independent model of what joint_trajectory_controller executes, for
/// judging what reached the backend: Hermite basis functions (not the
/// library's coefficient form), a cubic from the held state to the first
/// point, quintics after; positions only, every millisecond.
fn executed_positions(t: &JointTrajectory, dt: f64) -> Vec<Vec<f64>> {
    let n = t.positions[0].len();
    let end = t.times[t.times.len() - 1];
    let mut out = vec![];
    let steps = (end / dt).ceil() as usize;
    for k in 0..=steps {
        let time = (k as f64 * dt).min(end);
        let j = t
            .times
            .partition_point(|x| *x <= time)
            .clamp(1, t.times.len() - 1);
        let (t0, t1) = (t.times[j - 1], t.times[j]);
        let h = t1 - t0;
        let s = ((time - t0) / h).clamp(0.0, 1.0);
        let q: Vec<f64> = (0..n)
            .map(|i| {
                let (p0, p1) = (t.positions[j - 1][i], t.positions[j][i]);
                let (v0, v1) = (t.velocities[j - 1][i], t.velocities[j][i]);
                if j == 1 {
                    // The held state has no acceleration: cubic Hermite.
                    let (s2, s3) = (s * s, s * s * s);
                    (2.0 * s3 - 3.0 * s2 + 1.0) * p0
                        + (s3 - 2.0 * s2 + s) * h * v0
                        + (-2.0 * s3 + 3.0 * s2) * p1
                        + (s3 - s2) * h * v1
                } else {
                    let (a0, a1) = (t.accelerations[j - 1][i], t.accelerations[j][i]);
                    let (s2, s3, s4, s5) = (s * s, s * s * s, s.powi(4), s.powi(5));
                    (1.0 - 10.0 * s3 + 15.0 * s4 - 6.0 * s5) * p0
                        + (s - 6.0 * s3 + 8.0 * s4 - 3.0 * s5) * h * v0
                        + 0.5 * (s2 - 3.0 * s3 + 3.0 * s4 - s5) * h * h * a0
                        + 0.5 * (s3 - 2.0 * s4 + s5) * h * h * a1
                        + (-4.0 * s3 + 7.0 * s4 - 3.0 * s5) * h * v1
                        + (10.0 * s3 - 15.0 * s4 + 6.0 * s5) * p1
                }
            })
            .collect();
        out.push(q);
    }
    out
}

/// Why what the controller would execute of `t` breaks a limit (velocity and
/// acceleration from finite differences of the executed positions), if it does.
fn oracle_violation(
    t: &JointTrajectory,
    limits: &control_node::planner::JointLimits,
) -> Option<String> {
    let dt = 0.001;
    let q = executed_positions(t, dt);
    for (k, p) in q.iter().enumerate() {
        for i in 0..6 {
            if !(p[i] >= limits.lower[i] && p[i] <= limits.upper[i]) {
                return Some(format!(
                    "joint {i} at {:.4} rad at {:.3} s",
                    p[i],
                    k as f64 * dt
                ));
            }
            if k >= 1 {
                let v = (p[i] - q[k - 1][i]) / dt;
                if !(v.abs() <= limits.max_velocity[i] * 1.01 + 0.01) {
                    return Some(format!(
                        "joint {i} at {v:.3} rad/s at {:.3} s",
                        k as f64 * dt
                    ));
                }
            }
            if k >= 1 && k + 1 < q.len() {
                let a = (q[k + 1][i] - 2.0 * p[i] + q[k - 1][i]) / (dt * dt);
                if !(a.abs() <= limits.max_acceleration[i] * 1.01 + 0.05) {
                    return Some(format!(
                        "joint {i} at {a:.3} rad/s² at {:.3} s",
                        k as f64 * dt
                    ));
                }
            }
        }
    }
    None
}

/// Ways to break a planned trajectory, each of which the limits layer must refuse.
const CORRUPTIONS: usize = 9;

fn corrupt(t: &mut JointTrajectory, corruption: usize, factor: f64) {
    let n = t.positions.len();
    // An interior point where there is one.
    let k = if n > 2 {
        1 + ((n as f64 - 2.0) * factor.abs().fract()) as usize
    } else {
        n - 1
    };
    let j = k % 6;
    match corruption {
        0 => {}
        1 => {
            // Squeeze time: too fast.
            let f = 0.2 + 0.3 * factor.abs().fract();
            for x in &mut t.times {
                *x *= f;
            }
            for v in t.velocities.iter_mut().flatten() {
                *v /= f;
            }
            for a in t.accelerations.iter_mut().flatten() {
                *a /= f * f;
            }
        }
        2 => t.positions[k][j] = f64::NAN,
        3 => t.positions[k][j] += 0.5 + 2.5 * factor.abs(), // a jump
        4 => t.times[n - 1] = t.times[n - 2],               // time not increasing
        5 => {
            t.positions[k].pop();
        }
        6 => t.velocities[k][j] = 3.0 * (t.velocities[k][j].abs() + 1.0), // overshoot
        7 => t.accelerations[k][j] = 4.0 * (t.accelerations[k][j].abs() + 3.0),
        _ => t.velocities[n - 1][j] = 0.5 + factor.abs(), // does not end at rest
    }
}

/// A planned move of the default cell: between two viewpoints (kind 0),
/// between two viewpoints via home, as the planner composes a move whose
/// direct path collides (kind 1: two moves, the second appended at rest at
/// home), or from home to arbitrary joints (kinds 2, 3).
fn planned(
    target: &[f64],
    pair: (usize, usize),
    kind: u8,
) -> Option<(Vec<f64>, JointTrajectory, bool)> {
    let c = shared_cell();
    let a = c.set.candidates.len();
    let (from, to) = (
        c.set.candidates[pair.0 % a].joints.clone(),
        c.set.candidates[pair.1 % a].joints.clone(),
    );
    match kind {
        0 => {
            let plan = c.robot.plan(&from, &to).ok()?;
            Some((from, plan.trajectory, plan.via_home))
        }
        1 => {
            let mut t = plan_joint_move(&from, &c.robot.home, &c.robot.limits);
            t.append(&plan_joint_move(&c.robot.home, &to, &c.robot.limits));
            c.robot.check_path(&Waypoint::at_rest(&from), &t).ok()?;
            Some((from, t, true))
        }
        _ => {
            let from = c.robot.home.clone();
            let plan = c.robot.plan(&from, target).ok()?;
            Some((from, plan.trajectory, plan.via_home))
        }
    }
}

/// One case of the property: a planned move of `kind`, intact or with one
/// corruption, through the limits layer to a recording backend.
fn nothing_out_of_limits_reaches_the_backend(
    target: &[f64],
    pair: (usize, usize),
    kind: u8,
    corruption: usize,
    factor: f64,
) -> Result<(), TestCaseError> {
    let c = shared_cell();
    // Half the cases are intact plans, the rest carry one corruption each.
    let corruption = corruption.saturating_sub(CORRUPTIONS);
    let Some((from, mut t, _via_home)) = planned(target, pair, kind) else {
        return Ok(()); // the planner refused the target (collision, limits): nothing to send
    };
    if t.times.len() < 3 {
        return Ok(());
    }
    corrupt(&mut t, corruption, factor);
    let rec = Recorder::default();
    *rec.joints.lock().unwrap() = from.clone();
    let mut arm = LimitedArm::for_robot(
        Box::new(rec.clone()),
        c.robot.clone(),
        StartRules::default(),
    );
    let result = arm.execute(&t);
    let received = rec.received.lock().unwrap();
    if corruption == 0 {
        prop_assert!(
            result.is_ok(),
            "a valid planned move was refused: {result:?}"
        );
    } else {
        prop_assert!(
            result.is_err(),
            "corruption {corruption} reached the backend"
        );
        prop_assert!(
            received.is_empty(),
            "a refused trajectory reached the backend"
        );
        let refused_for_limits = matches!(result, Err(ControlError::OutOfLimits { .. }));
        prop_assert!(
            refused_for_limits,
            "refused for another reason: {:?}",
            result
        );
    }
    for r in received.iter() {
        // Judged independently: what the controller would execute of it.
        prop_assert_eq!(oracle_violation(r, &c.robot.limits), None);
        for q in executed_positions(r, 0.002) {
            prop_assert!(
                c.robot.check_configuration(&q).is_ok(),
                "collision or workspace at {q:?}"
            );
        }
    }
    Ok(())
}

// 10,000 cases in all, as two tests of 5,000 so that libtest's threads share
// them: moves between viewpoints (kinds 0 and 1), and from home to arbitrary
// joints (kinds 2 and 3).
proptest! {
    #![proptest_config(ProptestConfig { cases: 5_000, ..ProptestConfig::default() })]

    #[test]
    fn nothing_out_of_limits_ever_reaches_the_backend(
        target in proptest::collection::vec(-3.0f64..3.0, 6),
        pair in (0usize..1000, 0usize..1000),
        kind in 0u8..2,
        corruption in 0usize..(2 * CORRUPTIONS),
        factor in -1.0f64..1.0,
    ) {
        nothing_out_of_limits_reaches_the_backend(&target, pair, kind, corruption, factor)?;
    }

    #[test]
    fn nothing_out_of_limits_from_home_to_arbitrary_joints_reaches_the_backend(
        target in proptest::collection::vec(-3.0f64..3.0, 6),
        pair in (0usize..1000, 0usize..1000),
        kind in 2u8..4,
        corruption in 0usize..(2 * CORRUPTIONS),
        factor in -1.0f64..1.0,
    ) {
        nothing_out_of_limits_reaches_the_backend(&target, pair, kind, corruption, factor)?;
    }
}

#[test]
fn via_home_moves_are_among_the_checked_cases() {
    // The property above must see moves via home, or it says nothing about them:
    // most pairs compose into one, with a stop at home in the middle.
    let a = shared_cell().set.candidates.len();
    let via: Vec<_> = (0..a)
        .filter_map(|i| planned(&[], (i, (i + 7) % a), 1))
        .collect();
    assert!(
        via.len() * 2 > a,
        "only {} of {a} moves via home plan",
        via.len()
    );
    assert!(via.iter().all(|p| p.2 && p.1.times.len() > 8));
}

#[test]
fn every_corruption_is_refused_naming_the_reason() {
    let c = shared_cell();
    let (from, t, _) = planned(&[], (0, 5), 0).unwrap();
    assert_eq!(oracle_violation(&t, &c.robot.limits), None);
    for corruption in 1..CORRUPTIONS {
        let mut bad = t.clone();
        corrupt(&mut bad, corruption, 0.5);
        let rec = Recorder::default();
        *rec.joints.lock().unwrap() = from.clone();
        let mut arm = LimitedArm::for_robot(
            Box::new(rec.clone()),
            c.robot.clone(),
            StartRules::default(),
        );
        match arm.execute(&bad) {
            Err(ControlError::OutOfLimits { joint, reason }) => {
                assert!(!joint.is_empty() && !reason.is_empty())
            }
            other => panic!("corruption {corruption} gave {other:?}"),
        }
        assert!(rec.received.lock().unwrap().is_empty());
    }
}

#[test]
fn a_moving_or_stale_arm_is_refused_before_anything_is_sent() {
    struct Moving(MeasuredJoints);
    impl Arm for Moving {
        fn joint_state(&mut self) -> Result<MeasuredJoints, ControlError> {
            Ok(self.0.clone())
        }
        fn execute(&mut self, _: &JointTrajectory) -> Result<(), ControlError> {
            panic!("a trajectory reached the backend")
        }
        fn stop(&mut self) -> Result<(), ControlError> {
            Ok(())
        }
    }
    let c = shared_cell();
    let (from, t, _) = planned(&[], (0, 5), 0).unwrap();
    let mut moving = MeasuredJoints::at_rest(from.clone());
    moving.velocities[2] = 0.3;
    let mut arm = LimitedArm::for_robot(
        Box::new(Moving(moving)),
        c.robot.clone(),
        StartRules::default(),
    );
    match arm.execute(&t) {
        Err(ControlError::Busy { reason }) => assert!(reason.contains("still moving"), "{reason}"),
        other => panic!("expected Busy, got {other:?}"),
    }
    let mut stale = MeasuredJoints::at_rest(from);
    stale.age_s = 4.0;
    let mut arm = LimitedArm::for_robot(
        Box::new(Moving(stale)),
        c.robot.clone(),
        StartRules::default(),
    );
    match arm.execute(&t) {
        Err(ControlError::ArmFault { reason }) => {
            assert!(reason.contains("4.00 s old"), "{reason}")
        }
        other => panic!("expected ArmFault, got {other:?}"),
    }
}

#[test]
fn unreachable_viewpoint_is_rejected_with_reason() {
    let (robot, _) = cell();
    let far = look_at(Point3::new(0.9, 0.0, 0.3), Point3::new(0.3, 0.0, 0.0));
    match robot.solve(7, &far, &robot.home) {
        Err(ControlError::Unreachable {
            viewpoint_id: 7,
            reason,
        }) => assert!(reason.contains("from the shoulder"), "{reason}"),
        other => panic!("expected Unreachable, got {other:?}"),
    }
}

#[test]
fn colliding_target_is_rejected_naming_the_link() {
    let (robot, _) = cell();
    // A pose that IK can reach, with the camera pushed into the tiles: from a
    // valid candidate, lower the shoulder until the camera is at tile height.
    let q = (1..60)
        .flat_map(|k| [k as f64 * 0.05, -(k as f64) * 0.05])
        .map(|dq| {
            let mut q = robot.home.clone();
            q[1] += dq;
            q
        })
        .find(|q| robot.camera_pose(q).translation.z < 0.02)
        .expect("some shoulder angle puts the camera at the table");
    let target = robot.camera_pose(&q);
    assert!(
        target.translation.z < 0.05,
        "test pose not low enough: {}",
        target.translation.z
    );
    match robot.solve(3, &target, &robot.home) {
        Err(ControlError::Collision { link, reason }) => {
            assert!(
                control_node::collision::LINKS.contains(&link.as_str()),
                "{link}"
            );
            assert!(
                reason.contains("table") || reason.contains("tile") || reason.contains("touches"),
                "{reason}"
            );
        }
        Err(ControlError::OutOfLimits { joint, reason }) => assert!(
            joint == "workspace" && reason.contains("workspace"),
            "{joint}: {reason}"
        ),
        other => panic!("expected a collision or workspace refusal, got {other:?}"),
    }
    // And the configuration itself names the link that hits.
    match robot.check_configuration(&q) {
        Err(ControlError::Collision { link, .. }) => {
            assert!(control_node::collision::LINKS.contains(&link.as_str()))
        }
        Err(ControlError::OutOfLimits { joint, .. }) => assert_eq!(joint, "workspace"),
        other => panic!("the lowered pose passed: {other:?}"),
    }
}

#[test]
fn target_outside_the_workspace_is_rejected_naming_the_bound() {
    let cfg = Config::default();
    let (mut robot, scene) = cell();
    let set = ViewpointSet::build(&robot, &scene, &cfg.viewpoints).unwrap();
    let pose = set.candidates[0].world_from_camera;
    robot.workspace.max[2] = pose.translation.z - 0.02;
    match robot.solve(1, &pose, &robot.home) {
        Err(ControlError::OutOfLimits { joint, reason }) => {
            assert!(joint == "workspace" && reason.contains("z ="), "{reason}")
        }
        other => panic!("expected OutOfLimits(workspace), got {other:?}"),
    }
}

#[test]
fn unknown_viewpoint_is_refused_before_any_motion_naming_the_valid_ids() {
    let cfg = Config::default();
    let mut service = rig::sim_service(&cfg).unwrap();
    let mut frame = NoFrame;
    use protocol::ControlService;
    let before = service.hold().unwrap().joint_positions;
    let err = service
        .move_and_capture(
            &protocol::MoveAndCapture {
                viewpoint_id: 9999,
                timeout_ms: 0,
            },
            &mut frame,
        )
        .unwrap_err();
    assert!(
        matches!(
            err,
            ControlError::UnknownViewpoint {
                viewpoint_id: 9999,
                ..
            }
        ),
        "{err:?}"
    );
    assert!(err.to_string().contains("candidates are 0.."), "{err}");
    assert_eq!(
        service.hold().unwrap().joint_positions,
        before,
        "the arm moved for a refused request"
    );
}

struct NoFrame;
impl protocol::FrameSink for NoFrame {
    fn buffers(
        &mut self,
        _: protocol::ImageLayout,
        _: Option<protocol::ImageLayout>,
    ) -> Result<protocol::FrameBuffers<'_>, ControlError> {
        Err(ControlError::transport("no frame in this test"))
    }
}

#[test]
fn path_lengths_grow_with_the_distance_between_viewpoints() {
    let cfg = Config::default();
    let (robot, scene) = cell();
    let set = ViewpointSet::build(&robot, &scene, &cfg.viewpoints).unwrap();
    let a = set.candidates.len();
    assert!(a >= 30, "only {a} candidates survive");
    let mut pairs = Vec::new();
    for i in 0..a {
        for j in 0..a {
            if i == j {
                continue;
            }
            let cost = set.path_cost_m[i * a + j];
            assert!(cost.is_finite(), "no path {i} -> {j}");
            let tool = |k: usize| robot.chain.fk(&set.candidates[k].joints).translation.vector;
            let straight = (tool(i) - tool(j)).norm();
            // Integrated along the executed curve, never shorter than the chord.
            assert!(
                cost >= straight - 1e-9,
                "{i}->{j}: path {cost} shorter than straight line {straight}"
            );
            pairs.push((straight, cost));
        }
    }
    // Rank correlation between chord and path length.
    let rank = |v: Vec<f64>| {
        let mut idx: Vec<usize> = (0..v.len()).collect();
        idx.sort_by(|&x, &y| v[x].total_cmp(&v[y]));
        let mut r = vec![0.0; v.len()];
        for (k, &i) in idx.iter().enumerate() {
            r[i] = k as f64;
        }
        r
    };
    let (rx, ry) = (
        rank(pairs.iter().map(|p| p.0).collect()),
        rank(pairs.iter().map(|p| p.1).collect()),
    );
    let n = rx.len() as f64;
    let mean = (n - 1.0) / 2.0;
    let cov: f64 = rx
        .iter()
        .zip(&ry)
        .map(|(a, b)| (a - mean) * (b - mean))
        .sum();
    let var: f64 = rx.iter().map(|a| (a - mean).powi(2)).sum();
    let rho = cov / var;
    assert!(
        rho > 0.7,
        "Spearman correlation of chord and path length only {rho:.3}"
    );
}

#[test]
fn captures_from_several_viewpoints_show_damage_in_the_mask() {
    let cfg = Config {
        camera: control_node::config::CameraSection {
            width: 160,
            height: 120,
            ..Default::default()
        },
        ..Default::default()
    };
    let (robot, scene) = cell();
    let set = ViewpointSet::build(&robot, &scene, &cfg.viewpoints).unwrap();
    let k = rig::intrinsics(&cfg);
    let mut with_roi = 0;
    for r in set.evaluation.iter() {
        let mut img = vec![0u8; 160 * 120 * 3];
        let mut mask = vec![0u8; 160 * 120];
        control_node::camera::render(
            &scene,
            &k,
            &r.world_from_camera,
            &cfg.camera.render,
            1,
            &mut img,
            Some(&mut mask),
        );
        if mask.iter().filter(|&&m| m == 255).count() > 10 {
            with_roi += 1;
        }
    }
    // Evaluation viewpoints look at damage sites: every one of them sees some.
    assert_eq!(
        with_roi,
        set.evaluation.len(),
        "evaluation views without ROI"
    );
}

#[test]
fn a_move_too_fast_but_within_the_acceleration_limit_is_refused() {
    // Planned for a shoulder_pan faster than the URDF allows: only the
    // velocity check can catch it (acceleration and jerk stay within limits).
    let c = shared_cell();
    let mut fast = c.robot.limits.clone();
    fast.max_velocity[0] *= 1.05;
    let from = c.robot.home.clone();
    let mut to = from.clone();
    to[0] += 5.0;
    let t = plan_joint_move(&from, &to, &fast);
    let rec = Recorder::default();
    *rec.joints.lock().unwrap() = from;
    let mut arm = LimitedArm::new(Box::new(rec.clone()), c.robot.limits.clone());
    match arm.execute(&t) {
        Err(ControlError::OutOfLimits { joint, reason }) => {
            assert_eq!(joint, c.robot.limits.names[0]);
            assert!(reason.contains("rad/s,"), "{reason}");
        }
        other => panic!("expected OutOfLimits on velocity, got {other:?}"),
    }
    assert!(rec.received.lock().unwrap().is_empty());
}
