//! Arm backends behind one trait.

pub mod sim;

use nalgebra::Isometry3;
use protocol::{ControlError, FrameSink, ImageLayout, JointInfo};

/// What one executed move reports.
#[derive(Debug, Clone, PartialEq)]
pub struct MoveReport {
    /// Measured joint positions after the move, radians.
    pub joint_positions: Vec<f64>,
    /// Achieved camera pose (FK of the measured joints + hand-eye).
    pub world_from_camera: Isometry3<f64>,
    /// End-effector path length along the executed trajectory, metres.
    pub path_length_m: f64,
    /// Move plus settle time, seconds.
    pub duration_s: f64,
}

/// An arm with a camera on its flange.
pub trait Arm: Send {
    /// Arm model, e.g. `ur3e`.
    fn model(&self) -> &str;
    /// Joints in controller order, with limits.
    fn joints(&self) -> &[JointInfo];
    /// Current joint positions, radians.
    fn joint_positions(&mut self) -> Result<Vec<f64>, ControlError>;
    /// Current camera pose.
    fn world_from_camera(&mut self) -> Result<Isometry3<f64>, ControlError>;
    /// Moves the camera to `world_from_camera` and settles.
    fn move_camera_to(
        &mut self,
        viewpoint_id: u32,
        world_from_camera: &Isometry3<f64>,
    ) -> Result<MoveReport, ControlError>;
    /// Moves to the home pose.
    fn home(&mut self) -> Result<MoveReport, ControlError>;
    /// Stops where it is.
    fn hold(&mut self) -> Result<(), ControlError>;
}

/// A camera that writes frames straight into the transport's buffers.
pub trait Camera: Send {
    /// Colour image layout.
    fn layout(&self) -> ImageLayout;
    /// Captures at the camera's current pose; writes the image (and ROI mask when `mask`).
    fn capture(
        &mut self,
        world_from_camera: &Isometry3<f64>,
        mask: bool,
        frame: &mut dyn FrameSink,
    ) -> Result<(), ControlError>;
}
