//! Domain messages between the learner and the control node.
//!
//! Frames follow REP 103/105: `base_link` is the world (metres, x forward,
//! y left, z up); camera poses are `world_from_camera` in the optical frame
//! `camera_color_optical_frame` (z forward, x right, y down). Quaternions are
//! in ROS order x, y, z, w.

use serde::{Deserialize, Serialize};

use crate::image::Image;

pub use geometry::{CameraIntrinsics, Pose};

/// A camera pose the arm can be sent to.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Viewpoint {
    /// Unique over candidates and evaluation viewpoints of one description.
    pub id: u32,
    /// The camera's optical frame in `base_link`.
    pub world_from_camera: Pose,
    /// For an evaluation viewpoint that looks at one region of interest: the
    /// kind of place it is on (`top`, `side`, `gap`, `bore`, `groove`), which
    /// reports break their results down by. None for candidates.
    #[serde(default)]
    pub roi_kind: Option<String>,
}

/// One joint of the arm with its limits.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JointInfo {
    /// URDF joint name, e.g. `shoulder_pan_joint`.
    pub name: String,
    /// Lower position limit, radians.
    pub min_rad: f64,
    /// Upper position limit, radians.
    pub max_rad: f64,
    /// Velocity limit, radians per second.
    pub max_velocity_rad_s: f64,
}

/// What the control node offers: step 1 ("Describe") of a session.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Description {
    /// Arm model, e.g. `ur3e`.
    pub arm: String,
    /// Which backend drives it (`sim`, `ur`).
    pub backend: String,
    /// Scene name the simulated arm renders, or the cell's name on hardware.
    pub scene: String,
    /// Joints in controller order.
    pub joints: Vec<JointInfo>,
    /// Colour camera intrinsics at the capture resolution.
    pub intrinsics: CameraIntrinsics,
    /// The action set: camera poses that passed IK, limit and collision checks.
    pub candidates: Vec<Viewpoint>,
    /// Held-out viewpoints near the regions of interest, not in the action set.
    pub evaluation: Vec<Viewpoint>,
    /// Row-major A×A end-effector path length in metres of the planned move
    /// from candidate i to candidate j (A = `candidates.len()`).
    pub path_cost_m: Vec<f64>,
    /// Candidates generated but dropped (IK, limits, collision).
    pub candidates_rejected: u32,
}

impl Description {
    /// Path length in metres of the planned move between candidates `from` and `to`
    /// (indices into `candidates`).
    pub fn path_cost(&self, from: usize, to: usize) -> f64 {
        self.path_cost_m[from * self.candidates.len() + to]
    }
    /// The candidate or evaluation viewpoint with this id.
    pub fn viewpoint(&self, id: u32) -> Option<(&Viewpoint, CapturePurpose)> {
        self.candidates
            .iter()
            .find(|v| v.id == id)
            .map(|v| (v, CapturePurpose::Train))
            .or_else(|| {
                self.evaluation
                    .iter()
                    .find(|v| v.id == id)
                    .map(|v| (v, CapturePurpose::Eval))
            })
    }
}

/// Why an image is taken.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CapturePurpose {
    /// Part of a trajectory: feeds reconstruction and learning.
    Train,
    /// Ground truth at a held-out evaluation viewpoint.
    Eval,
}

/// A request to move the camera to a viewpoint and take a picture.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MoveAndCapture {
    /// Id of a candidate or evaluation viewpoint from the description.
    pub viewpoint_id: u32,
    /// How long the learner waits for the answer, milliseconds (0: no limit).
    /// The control node cancels the move on the driver before that passes, so
    /// a learner that gave up never leaves the arm moving behind its back.
    pub timeout_ms: u32,
}

/// Joint state of the arm.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ArmState {
    /// Joint positions in radians, in the description's joint order.
    pub joint_positions: Vec<f64>,
    /// The camera's optical frame in `base_link`, from FK and hand-eye.
    pub world_from_camera: Pose,
}

/// Everything about a capture except its image bytes (which the transport
/// carries separately, zero-copy where it can).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CaptureMeta {
    /// Capture counter of the control node, from 0.
    pub sequence: u64,
    /// The viewpoint that was requested.
    pub viewpoint_id: u32,
    /// Training or evaluation capture.
    pub purpose: CapturePurpose,
    /// Time of exposure, nanoseconds since the Unix epoch.
    pub stamp_ns: u64,
    /// The achieved camera pose (FK of the measured joints + hand-eye).
    pub world_from_camera: Pose,
    /// Measured joint positions at exposure, radians.
    pub joint_positions: Vec<f64>,
    /// End-effector path length of the move, metres, integrated along the executed trajectory.
    pub path_length_m: f64,
    /// Duration of the move including settling, seconds.
    pub move_duration_s: f64,
}

/// A capture as the learner receives it.
#[derive(Debug, Clone, PartialEq)]
pub struct Capture {
    /// Pose, joints, timing and path length.
    pub meta: CaptureMeta,
    /// The colour image (`rgb8`).
    pub image: Image,
    /// Region-of-interest mask (`mono8`, 255 inside), where the camera or a segmenter provides one.
    pub roi_mask: Option<Image>,
}

impl Capture {
    /// The same capture with its bytes owned, releasing any shared-memory slots.
    pub fn into_owned(self) -> Self {
        Self {
            meta: self.meta,
            image: self.image.into_owned(),
            roi_mask: self.roi_mask.map(Image::into_owned),
        }
    }
}

/// Answer to a liveness probe.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Liveness {
    /// The control node's name.
    pub node: String,
    /// Seconds since it started serving.
    pub uptime_s: f64,
    /// Requests answered so far.
    pub requests_served: u64,
}

/// A request from the learner.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Request {
    /// Send the [`Description`].
    Describe,
    /// Move to a viewpoint and capture.
    MoveAndCapture(MoveAndCapture),
    /// Stop where you are and hold position.
    Hold,
    /// Move to the home pose.
    Home,
    /// Liveness probe.
    Ping,
    /// Gives the arm back: the lease this learner holds ends (a learner sends
    /// it when its session ends).
    Release,
}

impl Request {
    /// A short name for logs and errors.
    pub fn name(&self) -> &'static str {
        match self {
            Request::Describe => "describe",
            Request::MoveAndCapture(_) => "move_and_capture",
            Request::Hold => "hold",
            Request::Home => "home",
            Request::Ping => "ping",
            Request::Release => "release",
        }
    }

    /// Whether the request moves the arm, and so needs the learner to hold
    /// it. `hold` does not: stopping is always allowed.
    pub fn moves_the_arm(&self) -> bool {
        matches!(self, Request::MoveAndCapture(_) | Request::Home)
    }
}

/// A successful answer from the control node.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Reply {
    /// Answer to [`Request::Describe`].
    Description(Box<Description>),
    /// Answer to [`Request::MoveAndCapture`]; the image travels beside it.
    Captured(CaptureMeta),
    /// Answer to [`Request::Hold`] and [`Request::Home`].
    State(ArmState),
    /// Answer to [`Request::Ping`].
    Pong(Liveness),
    /// Answer to [`Request::Release`]: whether this learner held the arm.
    Released { held: bool },
}
