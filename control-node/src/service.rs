//! The control node's [`ControlService`]: viewpoints, planned and checked
//! moves, and captures, over an [`Arm`] backend behind the limits layer and a [`Camera`].

use std::time::{Duration, Instant};

use protocol::{
    ArmState, CameraIntrinsics, CaptureMeta, CapturePurpose, ControlError, ControlService,
    Description, FrameSink, JointInfo, MoveAndCapture, Pose, Viewpoint,
};

use crate::arm::{Arm, Camera};
use crate::limits::{LimitedArm, StartRules};
use crate::motion::Robot;
use crate::viewpoints::ViewpointSet;

/// Evaluation viewpoint ids start here, so they never collide with candidates.
pub const EVALUATION_ID_BASE: u32 = 10_000;

/// Serves one arm and camera with a fixed viewpoint set.
pub struct ArmService {
    robot: Robot,
    arm: LimitedArm,
    camera: Box<dyn Camera>,
    intrinsics: CameraIntrinsics,
    scene: String,
    backend: String,
    viewpoints: ViewpointSet,
    roi_mask: bool,
    settle_s: f64,
    sequence: u64,
}

impl ArmService {
    /// Puts `arm` behind the robot's limits and serves `viewpoints`.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        robot: Robot,
        arm: Box<dyn Arm>,
        camera: Box<dyn Camera>,
        intrinsics: CameraIntrinsics,
        scene: String,
        backend: String,
        viewpoints: ViewpointSet,
        roi_mask: bool,
        settle_s: f64,
        rules: StartRules,
    ) -> Self {
        let arm = LimitedArm::for_robot(arm, robot.clone(), rules);
        Self {
            robot,
            arm,
            camera,
            intrinsics,
            scene,
            backend,
            viewpoints,
            roi_mask,
            settle_s,
            sequence: 0,
        }
    }

    /// The viewpoint set served.
    pub fn viewpoints(&self) -> &ViewpointSet {
        &self.viewpoints
    }

    fn goal(&self, id: u32) -> Result<(Vec<f64>, CapturePurpose), ControlError> {
        if let Some(v) = self.viewpoints.candidates.get(id as usize) {
            return Ok((v.joints.clone(), CapturePurpose::Train));
        }
        if let Some(v) = id
            .checked_sub(EVALUATION_ID_BASE)
            .and_then(|i| self.viewpoints.evaluation.get(i as usize))
        {
            return Ok((v.joints.clone(), CapturePurpose::Eval));
        }
        Err(ControlError::UnknownViewpoint {
            viewpoint_id: id,
            reason: format!(
                "candidates are 0..{} and evaluation viewpoints {}..{}; ask `describe` for the set",
                self.viewpoints.candidates.len(),
                EVALUATION_ID_BASE,
                EVALUATION_ID_BASE as usize + self.viewpoints.evaluation.len()
            ),
        })
    }

    /// Plans from where the arm is to `goal`, executes through the limits layer,
    /// and returns (path length, duration). A move that cannot end before
    /// `deadline` is not started; one still running then is cancelled.
    fn move_to(
        &mut self,
        goal: &[f64],
        deadline: Option<Instant>,
    ) -> Result<(f64, f64), ControlError> {
        let started = Instant::now();
        let now = self.arm.joint_positions()?;
        let plan = self.robot.plan(&now, goal)?;
        if let Some(d) = deadline {
            let left = d.saturating_duration_since(started).as_secs_f64();
            let needs = plan.trajectory.duration() + self.settle_s;
            if needs > left {
                return Err(ControlError::Timeout {
                    what: format!(
                        "room for the move: it takes {needs:.1} s, and the learner waits only {left:.1} s more (link.move_timeout_s); the arm did not move"
                    ),
                    after_ms: 0,
                });
            }
        }
        self.arm.set_deadline(deadline);
        let executed = self.arm.execute(&plan.trajectory);
        self.arm.set_deadline(None);
        executed?;
        let simulated = plan.trajectory.duration() + self.settle_s;
        Ok((
            plan.path_length_m,
            simulated.max(started.elapsed().as_secs_f64()),
        ))
    }

    fn state(&mut self) -> Result<ArmState, ControlError> {
        let q = self.arm.joint_positions()?;
        Ok(ArmState {
            world_from_camera: Pose::from_isometry(&self.robot.camera_pose(&q)),
            joint_positions: q,
        })
    }
}

impl ControlService for ArmService {
    fn describe(&mut self) -> Result<Description, ControlError> {
        let l = &self.robot.limits;
        let vp = |base: u32, v: &[crate::viewpoints::Reachable]| {
            v.iter()
                .enumerate()
                .map(|(i, r)| Viewpoint {
                    id: base + i as u32,
                    world_from_camera: Pose::from_isometry(&r.world_from_camera),
                    roi_kind: r.roi.map(|k| k.as_str().to_string()),
                })
                .collect()
        };
        Ok(Description {
            arm: "ur3e".into(),
            backend: self.backend.clone(),
            scene: self.scene.clone(),
            joints: (0..l.names.len())
                .map(|i| JointInfo {
                    name: l.names[i].clone(),
                    min_rad: l.lower[i],
                    max_rad: l.upper[i],
                    max_velocity_rad_s: l.max_velocity[i],
                })
                .collect(),
            intrinsics: self.intrinsics,
            candidates: vp(0, &self.viewpoints.candidates),
            evaluation: vp(EVALUATION_ID_BASE, &self.viewpoints.evaluation),
            path_cost_m: self.viewpoints.path_cost_m.clone(),
            candidates_rejected: self.viewpoints.rejected.total(),
        })
    }

    fn move_and_capture(
        &mut self,
        request: &MoveAndCapture,
        frame: &mut dyn FrameSink,
    ) -> Result<CaptureMeta, ControlError> {
        let (goal, purpose) = self.goal(request.viewpoint_id)?;
        // Cancel before the learner stops waiting, leaving time to stop the
        // arm and answer: a margin of half the timeout, at most 5 s.
        let deadline = (request.timeout_ms > 0).then(|| {
            let timeout = Duration::from_millis(request.timeout_ms as u64);
            Instant::now() + timeout - (timeout / 2).min(Duration::from_secs(5))
        });
        let (path_length_m, move_duration_s) = self.move_to(&goal, deadline)?;
        let joints = self.arm.joint_positions()?;
        let achieved = self.robot.camera_pose(&joints);
        let stamp_ns = protocol::ros::now_ns();
        self.camera.capture(&achieved, self.roi_mask, frame)?;
        let sequence = self.sequence;
        self.sequence += 1;
        Ok(CaptureMeta {
            sequence,
            viewpoint_id: request.viewpoint_id,
            purpose,
            stamp_ns,
            world_from_camera: Pose::from_isometry(&achieved),
            joint_positions: joints,
            path_length_m,
            move_duration_s,
        })
    }

    fn hold(&mut self) -> Result<ArmState, ControlError> {
        self.arm.stop()?;
        self.state()
    }

    fn home(&mut self) -> Result<ArmState, ControlError> {
        let home = self.robot.home.clone();
        self.move_to(&home, None)?;
        self.state()
    }
}
