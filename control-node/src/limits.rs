//! The one limits layer every command to every arm backend passes through:
//! nothing out of position, velocity or acceleration limits, nothing
//! non-finite, nothing of the wrong length ever reaches a backend.

use protocol::ControlError;

use crate::arm::Arm;
use crate::planner::{JointLimits, JointTrajectory};

/// Slack on velocity and acceleration checks for sampling round-off.
const TOLERANCE: f64 = 0.02;

/// Checks a trajectory against `limits`, naming the first joint that violates them.
pub fn check_trajectory(t: &JointTrajectory, limits: &JointLimits) -> Result<(), ControlError> {
    let n = limits.names.len();
    let bad = |joint: &str, reason: String| {
        Err(ControlError::OutOfLimits {
            joint: joint.to_string(),
            reason,
        })
    };
    if t.times.len() != t.positions.len() || t.times.is_empty() {
        return bad(
            "trajectory",
            format!("{} times for {} points", t.times.len(), t.positions.len()),
        );
    }
    if t.times[0] != 0.0 {
        return bad(
            "trajectory",
            format!("must start at t = 0, starts at {}", t.times[0]),
        );
    }
    for (k, p) in t.positions.iter().enumerate() {
        if p.len() != n {
            return bad(
                "trajectory",
                format!("point {k} has {} joints, the arm has {n}", p.len()),
            );
        }
        for i in 0..n {
            let q = p[i];
            if !q.is_finite() || q < limits.lower[i] || q > limits.upper[i] {
                return bad(
                    &limits.names[i],
                    format!(
                        "point {k} at {:.3} s asks {:.4} rad ({:.1}°), limits are [{:.4}, {:.4}] rad",
                        t.times[k],
                        q,
                        q.to_degrees(),
                        limits.lower[i],
                        limits.upper[i]
                    ),
                );
            }
        }
        if k == 0 {
            continue;
        }
        let dt = t.times[k] - t.times[k - 1];
        if !(dt > 0.0) || !dt.is_finite() {
            return bad(
                "trajectory",
                format!("times must increase strictly (point {k})"),
            );
        }
        for i in 0..n {
            let v = (p[i] - t.positions[k - 1][i]) / dt;
            if v.abs() > limits.max_velocity[i] * (1.0 + TOLERANCE) {
                return bad(
                    &limits.names[i],
                    format!(
                        "{:.3} rad/s at {:.3} s exceeds {:.3} rad/s",
                        v.abs(),
                        t.times[k],
                        limits.max_velocity[i]
                    ),
                );
            }
            if k >= 2 {
                let dt0 = t.times[k - 1] - t.times[k - 2];
                let v0 = (t.positions[k - 1][i] - t.positions[k - 2][i]) / dt0;
                let a = (v - v0) / (0.5 * (dt + dt0));
                if a.abs() > limits.max_acceleration[i] * (1.0 + TOLERANCE) + 1e-9 {
                    return bad(
                        &limits.names[i],
                        format!(
                            "{:.3} rad/s² at {:.3} s exceeds {:.3} rad/s²",
                            a.abs(),
                            t.times[k],
                            limits.max_acceleration[i]
                        ),
                    );
                }
            }
        }
    }
    Ok(())
}

/// Wraps any backend so that every trajectory is checked before it moves.
pub struct LimitedArm {
    inner: Box<dyn Arm>,
    limits: JointLimits,
}

impl LimitedArm {
    /// Puts `inner` behind `limits`.
    pub fn new(inner: Box<dyn Arm>, limits: JointLimits) -> Self {
        Self { inner, limits }
    }

    /// The limits in force.
    pub fn limits(&self) -> &JointLimits {
        &self.limits
    }
}

impl Arm for LimitedArm {
    fn joint_positions(&mut self) -> Result<Vec<f64>, ControlError> {
        self.inner.joint_positions()
    }

    fn execute(&mut self, trajectory: &JointTrajectory) -> Result<(), ControlError> {
        check_trajectory(trajectory, &self.limits)?;
        // The trajectory must start where the arm is, or the first step is a jump.
        let now = self.inner.joint_positions()?;
        for (i, (&a, &b)) in now.iter().zip(&trajectory.positions[0]).enumerate() {
            if (a - b).abs() > 0.01 {
                return Err(ControlError::OutOfLimits {
                    joint: self.limits.names[i].clone(),
                    reason: format!(
                        "trajectory starts at {b:.4} rad but the joint is at {a:.4} rad"
                    ),
                });
            }
        }
        self.inner.execute(trajectory)
    }

    fn stop(&mut self) -> Result<(), ControlError> {
        self.inner.stop()
    }
}
