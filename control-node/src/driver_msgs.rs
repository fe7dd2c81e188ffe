//! The ROS 2 interfaces of ur_robot_driver's trajectory controller, as serde
//! structs in their exact CDR field order (control_msgs 4.x/5.x,
//! trajectory_msgs, geometry_msgs; Humble and Jazzy agree on these). Shared
//! by the UR backend (client) and `sim-arm` (server).

use protocol::ros::{Header, Quaternion, Vector3};
use serde::{Deserialize, Serialize};

/// The action's type name.
pub const FOLLOW_JOINT_TRAJECTORY: (&str, &str) = ("control_msgs", "FollowJointTrajectory");

/// `builtin_interfaces/msg/Duration`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct RosDuration {
    pub sec: i32,
    pub nanosec: u32,
}

impl RosDuration {
    pub fn from_secs_f64(s: f64) -> Self {
        let s = s.max(0.0);
        Self {
            sec: s.floor() as i32,
            nanosec: ((s - s.floor()) * 1e9).round().min(999_999_999.0) as u32,
        }
    }
    pub fn as_secs_f64(&self) -> f64 {
        self.sec as f64 + self.nanosec as f64 * 1e-9
    }
}

/// `trajectory_msgs/msg/JointTrajectoryPoint`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct JointTrajectoryPoint {
    pub positions: Vec<f64>,
    pub velocities: Vec<f64>,
    pub accelerations: Vec<f64>,
    pub effort: Vec<f64>,
    pub time_from_start: RosDuration,
}

/// `trajectory_msgs/msg/JointTrajectory`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct RosJointTrajectory {
    pub header: Header,
    pub joint_names: Vec<String>,
    pub points: Vec<JointTrajectoryPoint>,
}

/// `geometry_msgs/msg/Transform`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Transform {
    pub translation: Vector3,
    pub rotation: Quaternion,
}

/// `geometry_msgs/msg/Twist`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Twist {
    pub linear: Vector3,
    pub angular: Vector3,
}

/// `trajectory_msgs/msg/MultiDOFJointTrajectoryPoint`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct MultiDofJointTrajectoryPoint {
    pub transforms: Vec<Transform>,
    pub velocities: Vec<Twist>,
    pub accelerations: Vec<Twist>,
    pub time_from_start: RosDuration,
}

/// `trajectory_msgs/msg/MultiDOFJointTrajectory`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct MultiDofJointTrajectory {
    pub header: Header,
    pub joint_names: Vec<String>,
    pub points: Vec<MultiDofJointTrajectoryPoint>,
}

/// `control_msgs/msg/JointTolerance`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct JointTolerance {
    pub name: String,
    pub position: f64,
    pub velocity: f64,
    pub acceleration: f64,
}

/// `control_msgs/msg/JointComponentTolerance`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct JointComponentTolerance {
    pub joint_name: String,
    pub component: u16,
    pub position: f64,
    pub velocity: f64,
    pub acceleration: f64,
}

/// `control_msgs/action/FollowJointTrajectory` goal.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct FollowJointTrajectoryGoal {
    pub trajectory: RosJointTrajectory,
    pub multi_dof_trajectory: MultiDofJointTrajectory,
    pub path_tolerance: Vec<JointTolerance>,
    pub component_path_tolerance: Vec<JointComponentTolerance>,
    pub goal_tolerance: Vec<JointTolerance>,
    pub component_goal_tolerance: Vec<JointComponentTolerance>,
    pub goal_time_tolerance: RosDuration,
}
impl ros2_client::Message for FollowJointTrajectoryGoal {}

/// `control_msgs/action/FollowJointTrajectory` result.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct FollowJointTrajectoryResult {
    pub error_code: i32,
    pub error_string: String,
}
impl ros2_client::Message for FollowJointTrajectoryResult {}

/// `control_msgs/action/FollowJointTrajectory` feedback.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct FollowJointTrajectoryFeedback {
    pub header: Header,
    pub joint_names: Vec<String>,
    pub desired: JointTrajectoryPoint,
    pub actual: JointTrajectoryPoint,
    pub error: JointTrajectoryPoint,
    pub multi_dof_joint_names: Vec<String>,
    pub multi_dof_desired: MultiDofJointTrajectoryPoint,
    pub multi_dof_actual: MultiDofJointTrajectoryPoint,
    pub multi_dof_error: MultiDofJointTrajectoryPoint,
}
impl ros2_client::Message for FollowJointTrajectoryFeedback {}

/// The result codes of `control_msgs/action/FollowJointTrajectory`.
pub mod error_code {
    pub const SUCCESSFUL: i32 = 0;
    pub const INVALID_GOAL: i32 = -1;
    pub const INVALID_JOINTS: i32 = -2;
    pub const OLD_HEADER_TIMESTAMP: i32 = -3;
    pub const PATH_TOLERANCE_VIOLATED: i32 = -4;
    pub const GOAL_TOLERANCE_VIOLATED: i32 = -5;
}

/// What a result code means, for an operator reading the error.
pub fn describe_error_code(code: i32) -> &'static str {
    match code {
        error_code::SUCCESSFUL => "successful",
        error_code::INVALID_GOAL => "INVALID_GOAL: the controller refused the trajectory (limits, timing, or the controller is not active)",
        error_code::INVALID_JOINTS => "INVALID_JOINTS: the joint names do not match the controller's",
        error_code::OLD_HEADER_TIMESTAMP => "OLD_HEADER_TIMESTAMP: the trajectory's start time had passed (clock skew between the hosts?)",
        error_code::PATH_TOLERANCE_VIOLATED => "PATH_TOLERANCE_VIOLATED: the arm left the planned path (protective stop, collision, or payload?)",
        error_code::GOAL_TOLERANCE_VIOLATED => "GOAL_TOLERANCE_VIOLATED: the arm did not reach the goal in time",
        _ => "unknown error code",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn durations_round_trip_and_never_overflow_nanoseconds() {
        let d = RosDuration::from_secs_f64(1.25);
        assert_eq!((d.sec, d.nanosec), (1, 250_000_000));
        assert!((RosDuration::from_secs_f64(2.9999999999).as_secs_f64() - 3.0).abs() < 1e-6);
        assert!(RosDuration::from_secs_f64(0.9999999999).nanosec <= 999_999_999);
    }

    #[test]
    fn goal_encodes_as_control_msgs_cdr() {
        // Header (stamp 0, frame "") then 6 names: the first bytes a ROS 2 node reads.
        let goal = FollowJointTrajectoryGoal {
            trajectory: RosJointTrajectory {
                joint_names: vec!["a".into()],
                points: vec![JointTrajectoryPoint {
                    positions: vec![1.0],
                    time_from_start: RosDuration { sec: 2, nanosec: 0 },
                    ..Default::default()
                }],
                ..Default::default()
            },
            ..Default::default()
        };
        let bytes = protocol::ros::to_cdr(&goal);
        // encapsulation, sec, nanosec, frame_id (len 1 + NUL), pad, 1 name "a"
        assert_eq!(&bytes[..4], &[0, 1, 0, 0]);
        assert_eq!(&bytes[4..16], &[0, 0, 0, 0, 0, 0, 0, 0, 1, 0, 0, 0]);
        assert_eq!(&bytes[16..20], &[0, 0, 0, 0]); // "" + padding
        assert_eq!(&bytes[20..24], &1u32.to_le_bytes()); // one joint name
        assert_eq!(&bytes[24..30], &[2, 0, 0, 0, b'a', 0]);
    }
}
