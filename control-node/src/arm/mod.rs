//! Arm backends behind one trait, and the camera beside them.
//!
//! A backend only executes joint trajectories and reports joint positions;
//! planning, IK, collision and limits happen above it, and every backend is
//! wrapped in [`LimitedArm`](crate::limits::LimitedArm).

pub mod sim;
pub mod ur;

use nalgebra::Isometry3;
use protocol::{ControlError, FrameSink, ImageLayout};

use crate::planner::JointTrajectory;

/// A joint-trajectory arm (simulated, or the UR driver).
pub trait Arm: Send {
    /// Current joint positions, radians, controller order.
    fn joint_positions(&mut self) -> Result<Vec<f64>, ControlError>;
    /// Executes the trajectory and returns when the arm has settled at its end.
    fn execute(&mut self, trajectory: &JointTrajectory) -> Result<(), ControlError>;
    /// Stops where the arm is.
    fn stop(&mut self) -> Result<(), ControlError>;
}

/// A camera that writes frames straight into the transport's buffers.
pub trait Camera: Send {
    /// Colour image layout.
    fn layout(&self) -> ImageLayout;
    /// Captures at `world_from_camera`; writes the image (and the ROI mask when `mask`).
    fn capture(
        &mut self,
        world_from_camera: &Isometry3<f64>,
        mask: bool,
        frame: &mut dyn FrameSink,
    ) -> Result<(), ControlError>;
}
