#![allow(clippy::neg_cmp_op_on_partial_ord, clippy::needless_range_loop)]
//! Safety of the control node: nothing out of limits ever reaches a backend,
//! bad targets are refused before any motion, path lengths follow the geometry.

use std::sync::{Arc, Mutex};

use control_node::arm::Arm;
use control_node::config::Config;
use control_node::limits::{check_trajectory, LimitedArm};
use control_node::planner::{plan_joint_move, JointTrajectory};
use control_node::rig;
use control_node::viewpoints::{look_at, ViewpointSet};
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
    fn joint_positions(&mut self) -> Result<Vec<f64>, ControlError> {
        Ok(self.joints.lock().unwrap().clone())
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

fn cell() -> (control_node::motion::Robot, control_node::scene::Scene) {
    let cfg = Config::default();
    let scene = rig::scene(&cfg).unwrap();
    (rig::robot(&cfg, &scene).unwrap(), scene)
}

/// A trajectory from `from` to `target`: planned, or deliberately broken in one of several ways.
fn candidate_trajectory(
    from: &[f64],
    target: &[f64],
    corruption: u8,
    factor: f64,
    limits: &control_node::planner::JointLimits,
) -> JointTrajectory {
    let mut t = plan_joint_move(from, target, limits);
    let n = t.positions.len();
    let k = ((n as f64 - 1.0) * factor.abs().fract()) as usize;
    match corruption % 6 {
        0 => {}
        1 => {
            // Squeeze time: too fast.
            for x in &mut t.times {
                *x *= 0.2 + 0.5 * factor.abs().fract();
            }
        }
        2 => t.positions[k][k % 6] = f64::NAN,
        3 => t.positions[k][k % 6] += 3.0 * factor, // a jump
        4 => {
            if n > 1 {
                t.times[n - 1] = t.times[n - 2]; // time not increasing
            }
        }
        _ => t.positions[k].pop().map(|_| ()).unwrap_or(()), // wrong length
    }
    t
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 10_000, ..ProptestConfig::default() })]

    #[test]
    fn nothing_out_of_limits_ever_reaches_the_backend(
        target in proptest::collection::vec(-9.0f64..9.0, 6),
        corruption in 0u8..12,
        factor in -1.0f64..1.0,
    ) {
        let (robot, _) = cell();
        let rec = Recorder::default();
        *rec.joints.lock().unwrap() = robot.home.clone();
        let mut arm = LimitedArm::new(Box::new(rec.clone()), robot.limits.clone());
        let from = robot.home.clone();
        let t = candidate_trajectory(&from, &target, corruption, factor, &robot.limits);
        let result = arm.execute(&t);
        let received = rec.received.lock().unwrap();
        for r in received.iter() {
            // Whatever got through is within every limit.
            prop_assert!(check_trajectory(r, &robot.limits).is_ok());
            for q in &r.positions {
                for i in 0..6 {
                    prop_assert!(q[i] >= robot.limits.lower[i] && q[i] <= robot.limits.upper[i]);
                }
            }
        }
        if result.is_err() {
            prop_assert!(received.is_empty(), "a refused trajectory reached the backend");
            let refused_for_limits = matches!(result, Err(ControlError::OutOfLimits { .. }));
            prop_assert!(refused_for_limits, "refused for another reason: {:?}", result);
        }
        let in_limits = target.iter().enumerate().all(|(i, q)| *q >= robot.limits.lower[i] && *q <= robot.limits.upper[i]);
        if corruption % 6 == 0 && in_limits {
            prop_assert!(result.is_ok(), "a valid planned move was refused: {result:?}");
        }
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
    let set = ViewpointSet::build(&robot, &scene, &cfg.viewpoints);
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
        .move_and_capture(&protocol::MoveAndCapture { viewpoint_id: 9999 }, &mut frame)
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
    let set = ViewpointSet::build(&robot, &scene, &cfg.viewpoints);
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
    let set = ViewpointSet::build(&robot, &scene, &cfg.viewpoints);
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
