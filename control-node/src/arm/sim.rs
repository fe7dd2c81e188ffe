//! The simulated arm: executes trajectories kinematically (instantly, or in
//! scaled real time) and reports the joints it reached.

use std::time::Duration;

use protocol::ControlError;

use super::{Arm, MeasuredJoints};
use crate::planner::JointTrajectory;

/// A kinematic UR3e.
pub struct SimArm {
    joints: Vec<f64>,
    time_scale: f64,
    settle_s: f64,
    /// Every trajectory the arm was given, for tests that look at what reached the backend.
    pub log: Option<Vec<JointTrajectory>>,
}

impl SimArm {
    /// Resting at `joints`; `time_scale` 0 moves instantly, 1 in real time; `settle_s` after each move.
    pub fn new(joints: Vec<f64>, time_scale: f64, settle_s: f64) -> Self {
        Self {
            joints,
            time_scale,
            settle_s,
            log: None,
        }
    }
}

impl Arm for SimArm {
    fn joint_state(&mut self) -> Result<MeasuredJoints, ControlError> {
        Ok(MeasuredJoints::at_rest(self.joints.clone()))
    }

    fn execute(&mut self, trajectory: &JointTrajectory) -> Result<(), ControlError> {
        if self.time_scale > 0.0 {
            std::thread::sleep(Duration::from_secs_f64(
                (trajectory.duration() + self.settle_s) * self.time_scale,
            ));
        }
        if let Some(end) = trajectory.end() {
            self.joints = end.to_vec();
        }
        if let Some(log) = &mut self.log {
            log.push(trajectory.clone());
        }
        Ok(())
    }

    fn stop(&mut self) -> Result<(), ControlError> {
        Ok(())
    }
}
