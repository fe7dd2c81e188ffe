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

/// The arm's joints as last measured.
#[derive(Debug, Clone, PartialEq)]
pub struct MeasuredJoints {
    /// Radians, controller order.
    pub positions: Vec<f64>,
    /// rad/s, controller order.
    pub velocities: Vec<f64>,
    /// How old the measurement is, seconds (from its stamp, not from when it was read).
    pub age_s: f64,
}

impl MeasuredJoints {
    /// Measured just now, at rest at `q`.
    pub fn at_rest(q: Vec<f64>) -> Self {
        let n = q.len();
        Self {
            positions: q,
            velocities: vec![0.0; n],
            age_s: 0.0,
        }
    }
}

/// A joint-trajectory arm (simulated, or the UR driver).
pub trait Arm: Send {
    /// The latest measured joint state.
    fn joint_state(&mut self) -> Result<MeasuredJoints, ControlError>;
    /// Current joint positions, radians, controller order.
    fn joint_positions(&mut self) -> Result<Vec<f64>, ControlError> {
        self.joint_state().map(|m| m.positions)
    }
    /// Executes the trajectory and returns when the arm has settled at its end.
    /// On any failure the arm is stopped, and at rest, before it returns,
    /// or the error says it may still be moving.
    fn execute(&mut self, trajectory: &JointTrajectory) -> Result<(), ControlError>;
    /// Stops where the arm is, and returns once it is at rest.
    fn stop(&mut self) -> Result<(), ControlError>;
    /// The instant by which the current move must be over (the learner stops
    /// waiting soon after): past it, a backend that executes in real time
    /// cancels the goal, waits for rest and returns `Timeout`. `None`: no limit.
    fn set_deadline(&mut self, _deadline: Option<std::time::Instant>) {}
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
