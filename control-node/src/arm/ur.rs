//! The real UR3e through ur_robot_driver, and the RealSense through
//! realsense2_camera, over ROS 2 (ros2-client; no ROS installation needed).
//!
//! - motion: `control_msgs/action/FollowJointTrajectory` on
//!   `ur.controller_action` (default
//!   `/scaled_joint_trajectory_controller/follow_joint_trajectory`); the
//!   action's error codes become [`ControlError::ArmFault`] with what they mean;
//! - joints: `sensor_msgs/msg/JointState` on `/joint_states` (the driver's
//!   alphabetical order is mapped to the controller order by name);
//! - settling: after the action succeeds, the backend waits until every joint
//!   is within `ur.settle_position_rad` of the goal and slower than
//!   `ur.settle_velocity_rad_s`, then `arm.settle_s` more;
//! - images: `sensor_msgs/msg/Image` (rgb8) on `/camera/camera/color/image_raw`,
//!   the first whose stamp is after the arm settled. The ROI mask is rendered
//!   from the cell's scene file at the measured camera pose (the ROI's
//!   geometry is known in `base_link`; no camera publishes it).
//!
//! `sim-arm` speaks exactly these interfaces, so this backend is tested end to
//! end without hardware. It is always wrapped in the limits layer.

use std::sync::Arc;
use std::time::{Duration, Instant};

use nalgebra::Isometry3;
use protocol::ros::{Header, JointState, RosImage, Time, IMAGE_TOPIC, JOINT_STATES_TOPIC};
use protocol::ros2::{
    absolute_name, best_effort, block_on_timeout, join, reliable, subscription, Ros2Config,
};
use protocol::{CameraIntrinsics, ControlError, Encoding, FrameSink, ImageLayout};
use ros2_client::action::{ActionClient, ActionClientQosPolicies};
use ros2_client::action_msgs::GoalStatusEnum;
use ros2_client::{ActionTypeName, Node, ServiceMapping, Subscription};
use serde::{Deserialize, Serialize};

use super::{Arm, Camera};
use crate::camera::{render, RenderOptions};
use crate::driver_msgs::*;
use crate::planner::JointTrajectory;
use crate::scene::Scene;

/// `[ur]`: where the driver and the camera are on the ROS graph.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct UrSection {
    /// The trajectory controller's action.
    pub controller_action: String,
    /// The driver's joint states.
    pub joint_states_topic: String,
    /// The colour stream of realsense2_camera.
    pub image_topic: String,
    /// ROS 2 service mapping of the driver's RMW: `enhanced` (Fast DDS, the
    /// Jazzy default) or `cyclone` (rmw_cyclonedds).
    pub service_mapping: String,
    /// How long to wait for the driver, the controller and the camera at start, seconds.
    pub connect_timeout_s: f64,
    /// Allowed lateness of the arm at the trajectory's end, seconds.
    pub goal_time_tolerance_s: f64,
    /// Settled: every joint within this of the goal, radians...
    pub settle_position_rad: f64,
    /// ...and slower than this, rad/s.
    pub settle_velocity_rad_s: f64,
    /// Longest wait for a fresh image after settling, seconds.
    pub image_timeout_s: f64,
    /// Joint states older than this are stale (driver stopped?), seconds.
    pub joint_states_max_age_s: f64,
}

impl Default for UrSection {
    fn default() -> Self {
        Self {
            controller_action: "/scaled_joint_trajectory_controller/follow_joint_trajectory".into(),
            joint_states_topic: JOINT_STATES_TOPIC.into(),
            image_topic: IMAGE_TOPIC.into(),
            service_mapping: "enhanced".into(),
            connect_timeout_s: 20.0,
            goal_time_tolerance_s: 0.5,
            settle_position_rad: 0.002,
            settle_velocity_rad_s: 0.005,
            image_timeout_s: 2.0,
            joint_states_max_age_s: 1.0,
        }
    }
}

impl UrSection {
    /// The service mapping named by `service_mapping`.
    pub fn mapping(&self) -> anyhow::Result<ServiceMapping> {
        match self.service_mapping.as_str() {
            "enhanced" => Ok(ServiceMapping::Enhanced),
            "cyclone" => Ok(ServiceMapping::Cyclone),
            other => anyhow::bail!(
                "ur.service_mapping = '{other}': use 'enhanced' (Fast DDS) or 'cyclone' (rmw_cyclonedds)"
            ),
        }
    }
}

fn action_qos() -> ActionClientQosPolicies {
    ActionClientQosPolicies {
        goal_service: reliable(10),
        result_service: reliable(10),
        cancel_service: reliable(10),
        feedback_subscription: best_effort(),
        status_subscription: reliable(1),
    }
}

/// The latest joint state, in controller order.
struct Joints {
    sub: Subscription<JointState>,
    topic: String,
    names: Vec<String>,
    latest: Option<(Instant, Vec<f64>, Vec<f64>)>,
}

impl Joints {
    fn drain(&mut self) -> Result<(), ControlError> {
        loop {
            match self.sub.take() {
                Ok(Some((m, _))) => {
                    let mut q = Vec::with_capacity(self.names.len());
                    let mut v = Vec::with_capacity(self.names.len());
                    for n in &self.names {
                        let Some(i) = m.name.iter().position(|x| x == n) else {
                            return Err(ControlError::malformed(format!(
                                "{} has no joint '{n}' (it names {:?}): is this the UR3e's driver?",
                                self.topic, m.name
                            )));
                        };
                        q.push(*m.position.get(i).ok_or_else(|| {
                            ControlError::malformed(format!(
                                "{}: no position for '{n}'",
                                self.topic
                            ))
                        })?);
                        v.push(m.velocity.get(i).copied().unwrap_or(0.0));
                    }
                    self.latest = Some((Instant::now(), q, v));
                }
                Ok(None) => return Ok(()),
                Err(e) => {
                    return Err(ControlError::malformed(format!(
                        "a message on {} does not decode as sensor_msgs/msg/JointState: {e:?}",
                        self.topic
                    )))
                }
            }
        }
    }
}

/// The UR3e through ur_robot_driver.
pub struct UrArm {
    cfg: UrSection,
    action: ActionClient<
        FollowJointTrajectoryGoal,
        FollowJointTrajectoryResult,
        FollowJointTrajectoryFeedback,
    >,
    joints: Joints,
    settle_s: f64,
    node: Node,
}

impl UrArm {
    /// Joins the graph and waits for the driver's joint states and its trajectory action.
    /// `settle_s` is waited after the arm is at rest at the goal (vibrations).
    pub fn connect(
        ros: &Ros2Config,
        cfg: &UrSection,
        names: &[String],
        settle_s: f64,
    ) -> anyhow::Result<Self> {
        let (_context, mut node) = join(ros, "prefview_ur_arm")?;
        let mapping = cfg.mapping()?;
        let action = node
            .create_action_client::<FollowJointTrajectoryGoal, FollowJointTrajectoryResult, FollowJointTrajectoryFeedback>(
                mapping,
                &absolute_name(&cfg.controller_action)?,
                &ActionTypeName::new(FOLLOW_JOINT_TRAJECTORY.0, FOLLOW_JOINT_TRAJECTORY.1),
                action_qos(),
            )
            .map_err(|e| anyhow::anyhow!("cannot create the action client of {}: {e:?}", cfg.controller_action))?;
        let sub = subscription::<JointState>(
            &mut node,
            &cfg.joint_states_topic,
            ("sensor_msgs", "JointState"),
            best_effort(),
        )?;
        // The spinner delivers the discovery events `wait_for_service` needs.
        let spinner = node
            .spinner()
            .map_err(|e| anyhow::anyhow!("cannot start the ROS 2 spinner: {e:?}"))?;
        std::thread::Builder::new()
            .name("ur-spinner".into())
            .spawn(move || {
                let _ = futures::executor::block_on(spinner.spin());
            })?;
        let mut arm = Self {
            cfg: cfg.clone(),
            action,
            joints: Joints {
                sub,
                topic: cfg.joint_states_topic.clone(),
                names: names.to_vec(),
                latest: None,
            },
            settle_s,
            node,
        };
        let wait = Duration::from_secs_f64(cfg.connect_timeout_s);
        let started = Instant::now();
        while arm.joints.latest.is_none() {
            arm.joints.drain()?;
            if started.elapsed() > wait {
                anyhow::bail!(
                    "no sensor_msgs/msg/JointState on {} within {:.0} s (ur.connect_timeout_s): is ur_robot_driver running on ROS 2 domain {} (ROS_DOMAIN_ID), e.g. `ros2 launch ur_robot_driver ur_control.launch.py ur_type:=ur3e robot_ip:=...`?",
                    cfg.joint_states_topic, cfg.connect_timeout_s, ros.domain_id
                );
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let left = wait
            .saturating_sub(started.elapsed())
            .max(Duration::from_secs(1));
        let found = block_on_timeout(arm.action.goal_client().wait_for_service(&arm.node), left);
        if found.is_none() {
            anyhow::bail!(
                "no FollowJointTrajectory action server on {} within {:.0} s: is the controller active (`ros2 control list_controllers`), and is ur.controller_action right?",
                cfg.controller_action, cfg.connect_timeout_s
            );
        }
        tracing::info!(action = %cfg.controller_action, joints = %cfg.joint_states_topic, "UR driver found");
        Ok(arm)
    }

    fn latest(&mut self) -> Result<(Vec<f64>, Vec<f64>), ControlError> {
        self.joints.drain()?;
        match &self.joints.latest {
            Some((at, q, v)) if at.elapsed().as_secs_f64() <= self.cfg.joint_states_max_age_s => {
                Ok((q.clone(), v.clone()))
            }
            Some((at, ..)) => Err(ControlError::ArmFault {
                reason: format!(
                    "joint states on {} are {:.1} s old: has the driver stopped?",
                    self.joints.topic,
                    at.elapsed().as_secs_f64()
                ),
            }),
            None => Err(ControlError::ArmFault {
                reason: format!("no joint states on {}", self.joints.topic),
            }),
        }
    }

    fn goal(&self, t: &JointTrajectory) -> FollowJointTrajectoryGoal {
        // At most ~100 points: a goal stays one small sample on the wire.
        let stride = t.times.len().div_ceil(100).max(1);
        let mut idx: Vec<usize> = (0..t.times.len()).step_by(stride).collect();
        if idx.last() != Some(&(t.times.len() - 1)) {
            idx.push(t.times.len() - 1);
        }
        let points = idx
            .iter()
            .enumerate()
            .map(|(k, &i)| {
                let n = t.positions[i].len();
                // Central differences; zero at both ends (the planner starts and stops at rest).
                let velocities = if k == 0 || k + 1 == idx.len() {
                    vec![0.0; n]
                } else {
                    let (a, b) = (idx[k - 1], idx[k + 1]);
                    let dt = t.times[b] - t.times[a];
                    (0..n)
                        .map(|j| (t.positions[b][j] - t.positions[a][j]) / dt)
                        .collect()
                };
                JointTrajectoryPoint {
                    positions: t.positions[i].clone(),
                    velocities,
                    accelerations: vec![],
                    effort: vec![],
                    time_from_start: RosDuration::from_secs_f64(t.times[i]),
                }
            })
            .collect();
        FollowJointTrajectoryGoal {
            trajectory: RosJointTrajectory {
                // Stamp 0: start now (the driver's clock, not ours).
                header: Header::default(),
                joint_names: self.joints.names.clone(),
                points,
            },
            goal_time_tolerance: RosDuration::from_secs_f64(self.cfg.goal_time_tolerance_s),
            ..Default::default()
        }
    }
}

impl Drop for UrArm {
    fn drop(&mut self) {
        self.node.stop_spinner();
    }
}

impl Arm for UrArm {
    fn joint_positions(&mut self) -> Result<Vec<f64>, ControlError> {
        self.latest().map(|(q, _)| q)
    }

    fn execute(&mut self, trajectory: &JointTrajectory) -> Result<(), ControlError> {
        let Some(end) = trajectory.end().map(|e| e.to_vec()) else {
            return Ok(());
        };
        let action = self.cfg.controller_action.clone();
        let goal = self.goal(trajectory);
        let sent = block_on_timeout(self.action.async_send_goal(goal), Duration::from_secs(5))
            .ok_or_else(|| ControlError::ArmFault {
                reason: format!("no answer to the trajectory goal on {action} within 5 s: is the controller still active?"),
            })?
            .map_err(|e| ControlError::ArmFault {
                reason: format!("cannot send the trajectory goal on {action}: {e:?}"),
            })?;
        let (goal_id, response) = sent;
        if !response.accepted {
            return Err(ControlError::ArmFault {
                reason: format!("{action} rejected the trajectory (is the robot program running and the controller active? a protective stop?)"),
            });
        }
        let budget =
            Duration::from_secs_f64(trajectory.duration() + self.cfg.goal_time_tolerance_s + 10.0);
        let result = match block_on_timeout(self.action.async_request_result(goal_id), budget) {
            Some(Ok(r)) => r,
            Some(Err(e)) => {
                return Err(ControlError::ArmFault {
                    reason: format!("cannot read the trajectory result on {action}: {e:?}"),
                })
            }
            None => {
                let _ = self.stop();
                return Err(ControlError::Timeout {
                    what: format!("the trajectory on {action} (goal cancelled)"),
                    after_ms: budget.as_millis() as u64,
                });
            }
        };
        let (status, r) = result;
        if status != GoalStatusEnum::Succeeded || r.error_code != error_code::SUCCESSFUL {
            return Err(ControlError::ArmFault {
                reason: format!(
                    "{action} ended {status:?} with error code {} ({}){}",
                    r.error_code,
                    describe_error_code(r.error_code),
                    if r.error_string.is_empty() {
                        String::new()
                    } else {
                        format!(": {}", r.error_string)
                    }
                ),
            });
        }
        // Settle: at the goal and at rest, as the joint states tell.
        let started = Instant::now();
        loop {
            let (q, v) = self.latest()?;
            let at_goal = q
                .iter()
                .zip(&end)
                .all(|(a, b)| (a - b).abs() <= self.cfg.settle_position_rad);
            let at_rest = v.iter().all(|x| x.abs() <= self.cfg.settle_velocity_rad_s);
            if at_goal && at_rest {
                break;
            }
            if started.elapsed() > Duration::from_secs(5) {
                let worst = q
                    .iter()
                    .zip(&end)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0.0, f64::max);
                return Err(ControlError::ArmFault {
                    reason: format!(
                        "the arm did not settle at the goal within 5 s after {action} succeeded (off by {:.4} rad)",
                        worst
                    ),
                });
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        std::thread::sleep(Duration::from_secs_f64(self.settle_s));
        Ok(())
    }

    fn stop(&mut self) -> Result<(), ControlError> {
        self.action
            .cancel_all_goals()
            .map(|_| ())
            .map_err(|e| ControlError::ArmFault {
                reason: format!(
                    "cannot cancel the goals on {}: {e:?}",
                    self.cfg.controller_action
                ),
            })
    }
}

/// The RealSense colour stream; the ROI mask rendered from the cell's scene.
pub struct UrCamera {
    sub: Subscription<RosImage>,
    topic: String,
    intrinsics: CameraIntrinsics,
    scene: Arc<Scene>,
    options: RenderOptions,
    timeout: Duration,
    scratch: Vec<u8>,
    _node: Node,
}

impl UrCamera {
    /// Subscribes to `cfg.image_topic`; frames must have `intrinsics`' size.
    pub fn connect(
        ros: &Ros2Config,
        cfg: &UrSection,
        intrinsics: CameraIntrinsics,
        scene: Arc<Scene>,
        options: RenderOptions,
    ) -> anyhow::Result<Self> {
        let (_context, mut node) = join(ros, "prefview_ur_camera")?;
        let sub = subscription::<RosImage>(
            &mut node,
            &cfg.image_topic,
            ("sensor_msgs", "Image"),
            best_effort(),
        )?;
        let camera = Self {
            sub,
            topic: cfg.image_topic.clone(),
            intrinsics,
            scene,
            options,
            timeout: Duration::from_secs_f64(cfg.image_timeout_s),
            scratch: vec![],
            _node: node,
        };
        // One frame at start: the camera is there and sends what we expect.
        let started = Instant::now();
        loop {
            match camera.sub.take() {
                Ok(Some((m, _))) => {
                    camera.check(&m)?;
                    break;
                }
                Ok(None) => {}
                Err(e) => anyhow::bail!(
                    "a message on {} does not decode as sensor_msgs/msg/Image: {e:?}",
                    cfg.image_topic
                ),
            }
            if started.elapsed().as_secs_f64() > cfg.connect_timeout_s {
                anyhow::bail!(
                    "no image on {} within {:.0} s (ur.connect_timeout_s): is realsense2_camera running (`ros2 launch realsense2_camera rs_launch.py`)?",
                    cfg.image_topic, cfg.connect_timeout_s
                );
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        tracing::info!(topic = %cfg.image_topic, "camera found");
        Ok(camera)
    }

    fn check(&self, m: &RosImage) -> Result<(), ControlError> {
        let k = &self.intrinsics;
        if m.encoding != "rgb8" {
            return Err(ControlError::malformed(format!(
                "{} sends '{}' images; set the camera's colour format to rgb8 (rgb_camera.color_format:=RGB8)",
                self.topic, m.encoding
            )));
        }
        if (m.width, m.height) != (k.width, k.height) {
            return Err(ControlError::malformed(format!(
                "{} sends {}×{} images but camera.width/height say {}×{}: make them agree (rgb_camera.color_profile)",
                self.topic, m.width, m.height, k.width, k.height
            )));
        }
        if m.step < m.width * 3 || m.data.len() < (m.step * m.height) as usize {
            return Err(ControlError::malformed(format!(
                "{}: step {} / {} bytes do not hold {}×{} rgb8",
                self.topic,
                m.step,
                m.data.len(),
                m.width,
                m.height
            )));
        }
        Ok(())
    }
}

impl Camera for UrCamera {
    fn layout(&self) -> ImageLayout {
        ImageLayout::packed(
            self.intrinsics.width,
            self.intrinsics.height,
            Encoding::Rgb8,
        )
    }

    fn capture(
        &mut self,
        world_from_camera: &Isometry3<f64>,
        mask: bool,
        frame: &mut dyn FrameSink,
    ) -> Result<(), ControlError> {
        // The arm has settled now: the frame must be exposed after this instant.
        let after = Time::now();
        let started = Instant::now();
        let image = loop {
            match self.sub.take() {
                Ok(Some((m, _))) if m.header.stamp >= after => break m,
                Ok(Some(_)) => continue, // exposed while moving
                Ok(None) => {}
                Err(e) => {
                    return Err(ControlError::malformed(format!(
                        "a message on {} does not decode as sensor_msgs/msg/Image: {e:?}",
                        self.topic
                    )))
                }
            }
            if started.elapsed() > self.timeout {
                return Err(ControlError::ArmFault {
                    reason: format!(
                        "no fresh image on {} within {:.1} s of settling (ur.image_timeout_s): has the camera stopped?",
                        self.topic,
                        self.timeout.as_secs_f64()
                    ),
                });
            }
            std::thread::sleep(Duration::from_millis(2));
        };
        self.check(&image)?;
        let (w, h) = (self.intrinsics.width, self.intrinsics.height);
        let buffers = frame.buffers(
            self.layout(),
            mask.then(|| ImageLayout::packed(w, h, Encoding::Mono8)),
        )?;
        let row = (w * 3) as usize;
        for y in 0..h as usize {
            let src = &image.data[y * image.step as usize..][..row];
            buffers.image[y * row..][..row].copy_from_slice(src);
        }
        if let Some(m) = buffers.mask {
            self.scratch.resize(row * h as usize, 0);
            render(
                &self.scene,
                &self.intrinsics,
                world_from_camera,
                &self.options,
                0,
                &mut self.scratch,
                Some(m),
            );
        }
        Ok(())
    }
}
