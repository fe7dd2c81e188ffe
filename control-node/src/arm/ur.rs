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

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use nalgebra::Isometry3;
use protocol::ros::now_ns;
use protocol::ros::{Header, JointState, RosImage, Time, IMAGE_TOPIC, JOINT_STATES_TOPIC};
use protocol::ros2::{
    absolute_name, best_effort, block_on_timeout, join, reliable, subscription, Dropped, Ros2Config,
};
use protocol::{CameraIntrinsics, ControlError, Encoding, FrameSink, ImageLayout};
use ros2_client::action::{ActionClient, ActionClientQosPolicies};
use ros2_client::action_msgs::{GoalId, GoalStatusEnum};
use ros2_client::builtin_interfaces::Time as RosTime;
use ros2_client::qos::History;
use ros2_client::{ActionTypeName, Node, ServiceMapping, Subscription};
use serde::{Deserialize, Serialize};

use super::{Arm, Camera, MeasuredJoints};
use crate::camera::{render, RenderOptions};
use crate::driver_msgs::*;
use crate::planner::JointTrajectory;
use crate::scene::Scene;

/// `[ur]`: where the driver and the camera are on the ROS graph.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct UrSection {
    /// DDS domain of ur_robot_driver and realsense2_camera; unset: the
    /// link's (`ros2.domain_id`), which offers the driver's trajectory action
    /// to every peer on the learners' network, key or not (warned at start
    /// when the link is ROS 2). Give the driver a domain of its own and
    /// `ur.interfaces = ["127.0.0.1"]` where it runs on this PC
    /// (docs/ros2-and-the-lab.md, "Two DDS worlds").
    pub domain_id: Option<u16>,
    /// Addresses of the interfaces discovery with the driver and the camera
    /// may use (127.0.0.1 when they run on this PC); empty: `ros2.interfaces`.
    pub interfaces: Vec<std::net::IpAddr>,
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
            domain_id: None,
            interfaces: vec![],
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
    /// The driver's and the camera's ROS 2 graph: `[ros2]`'s settings with
    /// this section's domain and interfaces, and no key (the driver signs
    /// nothing; the cell key is the learners' link's).
    pub fn driver_graph(
        &self,
        link: &protocol::settings::Ros2Section,
    ) -> anyhow::Result<Ros2Config> {
        let mut ros = link.resolve()?;
        if let Some(d) = self.domain_id {
            if d > protocol::ros2::MAX_DOMAIN_ID {
                anyhow::bail!(
                    "ur.domain_id = {d} is out of range: use 0..={}",
                    protocol::ros2::MAX_DOMAIN_ID
                );
            }
            ros.domain_id = d;
        }
        if !self.interfaces.is_empty() {
            ros.only_networks = self.interfaces.clone();
        }
        ros.key_file = None;
        ros.publish_sensor_topics = false;
        Ok(ros)
    }

    /// Why the driver's graph is the learners' (`link`, the control
    /// service's graph), if it is: then anyone who can join the link can
    /// send the driver's action itself, past the cell key.
    pub fn shared_with(&self, driver: &Ros2Config, link: &Ros2Config) -> Option<String> {
        (driver.domain_id == link.domain_id).then(|| {
            format!(
                "ur_robot_driver and the camera are on ROS 2 domain {}, the learners' link's: every peer on that network can send the driver's trajectory action itself, key or not; give the driver a domain of its own (ur.domain_id, and ROS_DOMAIN_ID where the driver runs) and, where it runs on this PC, ur.interfaces = [\"127.0.0.1\"] (docs/ros2-and-the-lab.md, \"Two DDS worlds\")",
                driver.domain_id
            )
        })
    }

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

/// The QoS of the trajectory action's client, as ur_robot_driver's server
/// offers it.
pub fn action_qos() -> ActionClientQosPolicies {
    ActionClientQosPolicies {
        goal_service: reliable(10),
        result_service: reliable(10),
        cancel_service: reliable(10),
        feedback_subscription: best_effort(),
        status_subscription: reliable(1),
    }
}

/// Positions and velocities of the joints `names` in `m`, in that order, or
/// `None` when it lacks one of them or its arrays are short. Pure: the fuzz
/// target `ur_messages` drives it with joint states from the wire.
pub fn ur_joints(names: &[String], m: &JointState) -> Option<(Vec<f64>, Vec<f64>)> {
    let mut q = Vec::with_capacity(names.len());
    let mut v = Vec::with_capacity(names.len());
    for n in names {
        let i = m.name.iter().position(|x| x == n)?;
        q.push(*m.position.get(i)?);
        // No velocity: unknown, which never counts as at rest.
        v.push(m.velocity.get(i).copied().unwrap_or(f64::NAN));
    }
    Some((q, v))
}

/// The one writer whose samples a reader uses: the first heard at start
/// (the driver's joint_state_broadcaster, realsense2_camera), so that a
/// second writer on the same topic (a forger, a second driver) cannot put
/// its state or image in their place. Its samples are dropped, counted and
/// logged. The pinned writer is never replaced while the control node runs:
/// a reader that is drained only when a move needs it cannot tell a silent
/// writer from one flooded out of its queue, and taking the flooder's
/// samples is the attack. A restarted driver or camera is a new writer, so
/// the control node is restarted with it (the stale-state and no-image
/// errors say so). The first barrier is the driver's own DDS domain
/// (`ur.domain_id`, `ur.interfaces`); this one holds on it.
struct Pin {
    topic: String,
    writer: Option<ros2_client::Gid>,
    /// Samples from writers other than the pinned one.
    others: u64,
}

fn gid_hex(g: &ros2_client::Gid) -> String {
    g.as_bytes().iter().map(|b| format!("{b:02x}")).collect()
}

impl Pin {
    fn new(topic: &str) -> Self {
        Self {
            topic: topic.into(),
            writer: None,
            others: 0,
        }
    }

    /// Whether a sample of `writer` is used.
    fn admits(&mut self, writer: ros2_client::Gid) -> bool {
        match &self.writer {
            None => {
                tracing::info!(topic = %self.topic, writer = %gid_hex(&writer), "using the samples of this writer only");
                self.writer = Some(writer);
                true
            }
            Some(pinned) if *pinned == writer => true,
            Some(pinned) => {
                self.others += 1;
                // Logged at 1, 2, 4, 8, …: a flood does not flood the log.
                if self.others.is_power_of_two() {
                    tracing::warn!(
                        topic = %self.topic,
                        writer = %gid_hex(&writer),
                        used = %gid_hex(pinned),
                        dropped = self.others,
                        "a second writer publishes here: its samples are dropped (a forger, or a second driver or camera on this domain; `ros2 topic info -v` names the writers)"
                    );
                }
                false
            }
        }
    }

    /// For the errors of a silent topic: what to do when the writer restarted.
    fn hint(&self) -> String {
        match (&self.writer, self.others) {
            (Some(w), n) => format!(
                " Only the writer found at start ({}) is used{}: if the driver or camera restarted, restart the control node.",
                gid_hex(w),
                if n > 0 {
                    format!("; {n} sample(s) of another writer were dropped")
                } else {
                    String::new()
                }
            ),
            (None, _) => String::new(),
        }
    }
}

/// The latest joint state, in controller order.
struct Joints {
    sub: Subscription<JointState>,
    topic: String,
    names: Vec<String>,
    /// (header stamp, ns since the epoch; positions; velocities).
    latest: Option<(u64, Vec<f64>, Vec<f64>)>,
    /// Messages on the topic without every UR joint (a gripper's, say): skipped.
    foreign: u64,
    /// Only the driver's writer's states are used.
    pin: Pin,
    undecodable: Dropped,
}

impl Joints {
    fn drain(&mut self) -> Result<(), ControlError> {
        // Bounded: a flood on the topic cannot keep the caller here.
        for _ in 0..4096 {
            match self.sub.take() {
                Ok(Some((m, info))) => match ur_joints(&self.names, &m) {
                    Some((q, v)) => {
                        if self.pin.admits(info.publisher_gid()) {
                            self.latest = Some((m.header.stamp.as_ns(), q, v))
                        }
                    }
                    None => {
                        self.foreign += 1;
                        if self.foreign == 1 {
                            tracing::warn!(
                                topic = %self.topic,
                                names = ?m.name,
                                "skipping joint states that lack the UR joints (another device on the same topic?); they are counted, never used"
                            );
                        }
                    }
                },
                Ok(None) => return Ok(()),
                Err(e) => self.undecodable.note(format!(
                    "a message on {} does not decode as sensor_msgs/msg/JointState: {e:?}",
                    self.topic
                )),
            }
        }
        Ok(())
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
    /// When the learner stops waiting for the current move (see [`Arm::set_deadline`]).
    deadline: Option<Instant>,
    /// Set when the control node is told to stop: a running goal is cancelled at once.
    stop: Arc<AtomicBool>,
    node: Node,
}

impl UrArm {
    /// Joins the graph and waits for the driver's joint states and its trajectory action.
    /// `settle_s` is waited after the arm is at rest at the goal (vibrations);
    /// setting `stop` cancels a running goal at once.
    pub fn connect(
        ros: &Ros2Config,
        cfg: &UrSection,
        names: &[String],
        settle_s: f64,
        stop: Arc<AtomicBool>,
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
        // A deep queue: other devices' joint states on the same topic must not
        // push the UR's out before they are read.
        let sub = subscription::<JointState>(
            &mut node,
            &cfg.joint_states_topic,
            ("sensor_msgs", "JointState"),
            best_effort().history(History::KeepLast { depth: 64 }),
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
                foreign: 0,
                pin: Pin::new(&cfg.joint_states_topic),
                undecodable: Dropped::default(),
            },
            settle_s,
            deadline: None,
            stop,
            node,
        };
        let wait = Duration::from_secs_f64(cfg.connect_timeout_s);
        let started = Instant::now();
        while arm.joints.latest.is_none() {
            arm.joints.drain()?;
            if started.elapsed() > wait {
                let foreign = if arm.joints.foreign > 0 {
                    format!(
                        " ({} messages came without the UR joints {:?})",
                        arm.joints.foreign, names
                    )
                } else {
                    String::new()
                };
                anyhow::bail!(
                    "no sensor_msgs/msg/JointState of the UR joints on {} within {:.0} s (ur.connect_timeout_s){foreign}{}: is ur_robot_driver running on ROS 2 domain {} (ROS_DOMAIN_ID; ur.domain_id), e.g. `ros2 launch ur_robot_driver ur_control.launch.py ur_type:=ur3e robot_ip:=...`?",
                    cfg.joint_states_topic,
                    cfg.connect_timeout_s,
                    arm.joints.undecodable.summary(),
                    ros.domain_id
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
        // A goal left by a control node that died mid-move would keep the arm
        // moving unsupervised: cancel whatever runs, and start only at rest.
        let cancelled = block_on_timeout(
            arm.action.async_cancel_goal(GoalId::ZERO, RosTime::ZERO),
            Duration::from_secs(2),
        );
        if !matches!(cancelled, Some(Ok(_))) {
            tracing::warn!(action = %cfg.controller_action, "the driver did not answer a cancel of leftover goals");
        }
        if let Err(why) = arm.wait_for_rest(Duration::from_secs(5)) {
            anyhow::bail!(
                "the arm is not at rest at start ({why}): a goal from before may still run; stop it from the teach pendant"
            );
        }
        Ok(arm)
    }

    /// The latest joint state, its age taken from its header stamp.
    fn measured(&mut self) -> Result<MeasuredJoints, ControlError> {
        self.joints.drain()?;
        let Some((stamp, q, v)) = &self.joints.latest else {
            return Err(ControlError::ArmFault {
                reason: format!("no joint states of the UR joints on {}", self.joints.topic),
            });
        };
        if *stamp == 0 {
            return Err(ControlError::ArmFault {
                reason: format!(
                    "joint states on {} carry no header stamp, so their age is unknown: is this the UR driver's joint_state_broadcaster?",
                    self.joints.topic
                ),
            });
        }
        let now = now_ns();
        if *stamp > now + 500_000_000 {
            return Err(ControlError::ArmFault {
                reason: format!(
                    "joint states on {} are stamped {:.2} s in the future: are the driver host's and this host's clocks synchronised (chrony)?",
                    self.joints.topic,
                    (*stamp - now) as f64 * 1e-9
                ),
            });
        }
        Ok(MeasuredJoints {
            positions: q.clone(),
            velocities: v.clone(),
            age_s: now.saturating_sub(*stamp) as f64 * 1e-9,
        })
    }

    /// The measured state, refused when older than `ur.joint_states_max_age_s`.
    fn fresh(&mut self) -> Result<MeasuredJoints, ControlError> {
        let m = self.measured()?;
        if m.age_s > self.cfg.joint_states_max_age_s {
            return Err(ControlError::ArmFault {
                reason: format!(
                    "the latest joint state on {} is {:.1} s old (ur.joint_states_max_age_s = {:.1}): has the driver stopped?{}",
                    self.joints.topic,
                    m.age_s,
                    self.cfg.joint_states_max_age_s,
                    self.joints.pin.hint()
                ),
            });
        }
        Ok(m)
    }

    /// Waits until every joint is slower than `ur.settle_velocity_rad_s`.
    fn wait_for_rest(&mut self, timeout: Duration) -> Result<(), String> {
        let started = Instant::now();
        loop {
            match self.fresh() {
                Ok(m) => {
                    let fastest = m.velocities.iter().map(|v| v.abs()).fold(0.0, f64::max);
                    if m.velocities
                        .iter()
                        .all(|v| v.abs() <= self.cfg.settle_velocity_rad_s)
                    {
                        return Ok(());
                    }
                    if started.elapsed() > timeout {
                        return Err(format!(
                            "a joint still moves at {fastest:.4} rad/s {:.1} s after the stop",
                            timeout.as_secs_f64()
                        ));
                    }
                }
                Err(e) if started.elapsed() > timeout => return Err(e.to_string()),
                Err(_) => {}
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    /// Cancels `goal` (every goal when it is not known whether one was
    /// accepted), waits for the driver to confirm and for the arm to be at
    /// rest, and says how that went, for the error it is appended to.
    fn halt(&mut self, goal: Option<GoalId>) -> String {
        let id = goal.unwrap_or(GoalId::ZERO);
        let cancel = block_on_timeout(
            self.action.async_cancel_goal(id, RosTime::ZERO),
            Duration::from_secs(2),
        );
        let confirmed = matches!(cancel, Some(Ok(_)));
        // The controller stops at once; allow it to brake from full speed.
        match self.wait_for_rest(Duration::from_secs(3)) {
            Ok(()) if confirmed => "the goal was cancelled and the arm is at rest".into(),
            Ok(()) => "the driver did not confirm the cancel, but the arm is at rest".into(),
            Err(why) => format!(
                "THE ARM MAY STILL BE MOVING ({}; {why}): check it, and stop it from the teach pendant",
                if confirmed { "cancel confirmed" } else { "cancel not confirmed" }
            ),
        }
    }

    /// The goal the driver receives: every point after the start, with the
    /// positions, velocities and accelerations the limits layer checked
    /// (the controller interpolates quintics between them), the first at t > 0.
    pub fn goal(
        names: &[String],
        t: &JointTrajectory,
        goal_time_tolerance_s: f64,
    ) -> FollowJointTrajectoryGoal {
        let points = t
            .goal_points()
            .into_iter()
            .map(|w| JointTrajectoryPoint {
                positions: w.positions,
                velocities: w.velocities,
                accelerations: w.accelerations,
                effort: vec![],
                time_from_start: RosDuration::from_secs_f64(w.time_s),
            })
            .collect();
        FollowJointTrajectoryGoal {
            trajectory: RosJointTrajectory {
                // Stamp 0: start now (the driver's clock, not ours).
                header: Header::default(),
                joint_names: names.to_vec(),
                points,
            },
            goal_time_tolerance: RosDuration::from_secs_f64(goal_time_tolerance_s),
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
    fn joint_state(&mut self) -> Result<MeasuredJoints, ControlError> {
        self.measured()
    }

    fn execute(&mut self, trajectory: &JointTrajectory) -> Result<(), ControlError> {
        let Some(end) = trajectory.end().map(|e| e.to_vec()) else {
            return Ok(());
        };
        if trajectory.times.len() < 2 {
            return Ok(()); // already there
        }
        let action = self.cfg.controller_action.clone();
        let goal = Self::goal(
            &self.joints.names,
            trajectory,
            self.cfg.goal_time_tolerance_s,
        );
        let fault = |reason: String| ControlError::ArmFault { reason };
        // Without an answer it is not known whether the goal runs: cancel every goal.
        let (goal_id, response) = match block_on_timeout(
            self.action.async_send_goal(goal),
            Duration::from_secs(5),
        ) {
            Some(Ok(sent)) => sent,
            Some(Err(e)) => {
                let how = self.halt(None);
                return Err(fault(format!(
                    "cannot send the trajectory goal on {action}: {e:?}; {how}"
                )));
            }
            None => {
                let how = self.halt(None);
                return Err(fault(format!(
                        "no answer to the trajectory goal on {action} within 5 s (is the controller still active?); {how}"
                    )));
            }
        };
        if !response.accepted {
            return Err(fault(format!("{action} rejected the trajectory (is the robot program running and the controller active? a protective stop?)")));
        }
        let request = match self.action.request_result(goal_id) {
            Ok(r) => r,
            Err(e) => {
                let how = self.halt(Some(goal_id));
                return Err(fault(format!(
                    "cannot ask {action} for the trajectory's result: {e:?}; {how}"
                )));
            }
        };
        // Wait for the result as long as the goal makes progress: the speed
        // slider (scaled controller) may stretch it well past its duration.
        let planned = trajectory.duration();
        let patience = Duration::from_secs_f64(self.cfg.goal_time_tolerance_s + 2.0);
        let started = Instant::now();
        let (mut progress, mut progressed_at) = (0.0f64, Instant::now());
        let result = loop {
            match self.action.receive_result(request) {
                Ok(Some(r)) => break r,
                Ok(None) => {}
                Err(e) => {
                    let how = self.halt(Some(goal_id));
                    return Err(fault(format!(
                        "cannot read the trajectory result on {action}: {e:?}; {how}"
                    )));
                }
            }
            while let Ok(Some(f)) = self.action.receive_feedback(goal_id) {
                let t = f.desired.time_from_start.as_secs_f64();
                if t > progress + 1e-6 {
                    (progress, progressed_at) = (t, Instant::now());
                }
            }
            if self.stop.load(Ordering::Relaxed) {
                let how = self.halt(Some(goal_id));
                return Err(fault(format!(
                    "the control node is stopping (Ctrl-C or SIGTERM) during the trajectory on {action}; {how}"
                )));
            }
            if self.deadline.is_some_and(|d| Instant::now() >= d) {
                let how = self.halt(Some(goal_id));
                return Err(ControlError::Timeout {
                    what: format!(
                        "the trajectory on {action} within the learner's deadline ({progress:.2} of {planned:.2} s done); {how}"
                    ),
                    after_ms: started.elapsed().as_millis() as u64,
                });
            }
            let overdue = started.elapsed().as_secs_f64() > planned + patience.as_secs_f64();
            if overdue && progressed_at.elapsed() > patience {
                let how = self.halt(Some(goal_id));
                return Err(ControlError::Timeout {
                    what: format!(
                        "the trajectory on {action}, which has made no progress for {:.1} s ({progress:.2} of {planned:.2} s done); {how}",
                        progressed_at.elapsed().as_secs_f64()
                    ),
                    after_ms: started.elapsed().as_millis() as u64,
                });
            }
            std::thread::sleep(Duration::from_millis(5));
        };
        let (status, r) = result;
        if status != GoalStatusEnum::Succeeded || r.error_code != error_code::SUCCESSFUL {
            // The controller stopped the arm; make sure it is at rest before saying so.
            let rest = match self.wait_for_rest(Duration::from_secs(3)) {
                Ok(()) => "the arm is at rest".to_string(),
                Err(why) => format!("THE ARM MAY STILL BE MOVING ({why})"),
            };
            return Err(fault(format!(
                "{action} ended {status:?} with error code {} ({}){}; {rest}",
                r.error_code,
                describe_error_code(r.error_code),
                if r.error_string.is_empty() {
                    String::new()
                } else {
                    format!(": {}", r.error_string)
                }
            )));
        }
        // Settle: at the goal and at rest, as the joint states tell.
        let started = Instant::now();
        loop {
            let m = self.fresh()?;
            let at_goal = m
                .positions
                .iter()
                .zip(&end)
                .all(|(a, b)| (a - b).abs() <= self.cfg.settle_position_rad);
            let at_rest = m
                .velocities
                .iter()
                .all(|x| x.abs() <= self.cfg.settle_velocity_rad_s);
            if at_goal && at_rest {
                break;
            }
            if started.elapsed() > Duration::from_secs(5) {
                let worst = m
                    .positions
                    .iter()
                    .zip(&end)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0.0, f64::max);
                return Err(fault(format!(
                    "the arm did not settle at the goal within 5 s after {action} succeeded (off by {worst:.4} rad)"
                )));
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        std::thread::sleep(Duration::from_secs_f64(self.settle_s));
        Ok(())
    }

    fn set_deadline(&mut self, deadline: Option<Instant>) {
        self.deadline = deadline;
    }

    fn stop(&mut self) -> Result<(), ControlError> {
        let how = self.halt(None);
        if how.contains("MAY STILL BE MOVING") {
            return Err(ControlError::ArmFault {
                reason: format!("stop on {}: {how}", self.cfg.controller_action),
            });
        }
        Ok(())
    }
}

/// The RealSense colour stream; the ROI mask rendered from the cell's scene.
pub struct UrCamera {
    sub: Subscription<RosImage>,
    topic: String,
    /// Only realsense2_camera's writer's images are used.
    pin: Pin,
    undecodable: Dropped,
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
        let mut camera = Self {
            sub,
            topic: cfg.image_topic.clone(),
            pin: Pin::new(&cfg.image_topic),
            undecodable: Dropped::default(),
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
                Ok(Some((m, info))) => {
                    camera.check(&m)?;
                    camera.pin.admits(info.publisher_gid());
                    break;
                }
                Ok(None) => {}
                Err(e) => camera.undecodable.note(format!(
                    "a message on {} does not decode as sensor_msgs/msg/Image: {e:?}",
                    cfg.image_topic
                )),
            }
            if started.elapsed().as_secs_f64() > cfg.connect_timeout_s {
                anyhow::bail!(
                    "no image on {} within {:.0} s (ur.connect_timeout_s){}: is realsense2_camera running (`ros2 launch realsense2_camera rs_launch.py`) on ROS 2 domain {} (ur.domain_id)?",
                    cfg.image_topic,
                    cfg.connect_timeout_s,
                    camera.undecodable.summary(),
                    ros.domain_id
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
        // Any peer on the domain can publish here: checked arithmetic, every row inside the data.
        let row = m.width as u64 * 3;
        let needed = (m.height as u64)
            .checked_sub(1)
            .and_then(|h| h.checked_mul(m.step as u64))
            .and_then(|n| n.checked_add(row));
        if (m.step as u64) < row || needed.is_none_or(|n| n > m.data.len() as u64) {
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
            // Every sample but the one used falls through to the timeout:
            // a flood of another writer's cannot keep the capture here.
            let idle = match self.sub.take() {
                Ok(Some((m, info))) => {
                    // Another writer's, or exposed while moving: not used.
                    if self.pin.admits(info.publisher_gid()) && m.header.stamp >= after {
                        break m;
                    }
                    false
                }
                Ok(None) => true,
                Err(e) => {
                    self.undecodable.note(format!(
                        "a message on {} does not decode as sensor_msgs/msg/Image: {e:?}",
                        self.topic
                    ));
                    false
                }
            };
            if started.elapsed() > self.timeout {
                return Err(ControlError::ArmFault {
                    reason: format!(
                        "no fresh image on {} within {:.1} s of settling (ur.image_timeout_s){}: has the camera stopped?{}",
                        self.topic,
                        self.timeout.as_secs_f64(),
                        self.undecodable.summary(),
                        self.pin.hint()
                    ),
                });
            }
            if idle {
                std::thread::sleep(Duration::from_millis(2));
            }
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
