//! Joint-space motion planning: synchronised trapezoidal velocity profiles
//! within the UR3e's velocity and acceleration limits, sampled in time, with
//! the end-effector path length integrated along the samples.

use serde::{Deserialize, Serialize};

/// Per-joint kinematic limits.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JointLimits {
    /// Joint names, controller order.
    pub names: Vec<String>,
    /// Position limits, radians.
    pub lower: Vec<f64>,
    pub upper: Vec<f64>,
    /// Velocity limits, rad/s.
    pub max_velocity: Vec<f64>,
    /// Acceleration limits, rad/s².
    pub max_acceleration: Vec<f64>,
}

/// A time-parameterised joint trajectory, as `trajectory_msgs/JointTrajectory` carries it.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct JointTrajectory {
    /// Time from start of each point, seconds (strictly increasing, first 0).
    pub times: Vec<f64>,
    /// Joint positions of each point, radians.
    pub positions: Vec<Vec<f64>>,
}

impl JointTrajectory {
    /// Duration, seconds.
    pub fn duration(&self) -> f64 {
        self.times.last().copied().unwrap_or(0.0)
    }

    /// Last point.
    pub fn end(&self) -> Option<&[f64]> {
        self.positions.last().map(|p| p.as_slice())
    }

    /// Appends `other`, shifted to start where `self` ends (its first point is dropped).
    pub fn append(&mut self, other: &JointTrajectory) {
        if self.times.is_empty() {
            *self = other.clone();
            return;
        }
        let t0 = self.duration();
        for (t, p) in other.times.iter().zip(&other.positions).skip(1) {
            self.times.push(t0 + t);
            self.positions.push(p.clone());
        }
    }
}

/// Sample period of planned trajectories, seconds (the UR controller runs at 500 Hz;
/// 100 Hz is plenty for checks and path length).
pub const SAMPLE_DT: f64 = 0.01;

/// The fastest move from `from` to `to` in which every joint follows the same
/// trapezoidal profile scaled to its distance, so all arrive together and none
/// exceeds its velocity or acceleration limit.
pub fn plan_joint_move(from: &[f64], to: &[f64], limits: &JointLimits) -> JointTrajectory {
    let n = from.len();
    let delta: Vec<f64> = (0..n).map(|i| to[i] - from[i]).collect();
    // Normalised path s ∈ [0, 1]: joint i moves delta_i · s(t).
    let (mut vs, mut as_) = (f64::INFINITY, f64::INFINITY);
    for i in 0..n {
        let d = delta[i].abs();
        if d > 1e-12 {
            vs = vs.min(limits.max_velocity[i] / d);
            as_ = as_.min(limits.max_acceleration[i] / d);
        }
    }
    if !vs.is_finite() {
        return JointTrajectory {
            times: vec![0.0],
            positions: vec![from.to_vec()],
        };
    }
    // Trapezoid (or triangle when the peak speed is never reached).
    let (t_acc, t_total, v_peak) = if vs * vs / as_ <= 1.0 {
        let ta = vs / as_;
        (ta, 1.0 / vs + ta, vs)
    } else {
        let ta = (1.0 / as_).sqrt();
        (ta, 2.0 * ta, as_ * ta)
    };
    let s_at = |t: f64| -> f64 {
        if t <= 0.0 {
            0.0
        } else if t < t_acc {
            0.5 * as_ * t * t
        } else if t <= t_total - t_acc {
            0.5 * as_ * t_acc * t_acc + v_peak * (t - t_acc)
        } else if t < t_total {
            let r = t_total - t;
            1.0 - 0.5 * as_ * r * r
        } else {
            1.0
        }
    };
    let steps = ((t_total / SAMPLE_DT).ceil() as usize).max(2);
    let mut traj = JointTrajectory::default();
    for k in 0..=steps {
        let t = t_total * k as f64 / steps as f64;
        let s = s_at(t).clamp(0.0, 1.0);
        traj.times.push(t);
        traj.positions
            .push((0..n).map(|i| from[i] + delta[i] * s).collect());
    }
    // Land exactly on the target.
    *traj.positions.last_mut().unwrap() = to.to_vec();
    traj
}

/// Path length of `points` (positions in metres) as the sum of their steps.
pub fn polyline_length<I: IntoIterator<Item = nalgebra::Vector3<f64>>>(points: I) -> f64 {
    let mut it = points.into_iter();
    let Some(mut last) = it.next() else {
        return 0.0;
    };
    let mut len = 0.0;
    for p in it {
        len += (p - last).norm();
        last = p;
    }
    len
}

#[cfg(test)]
mod tests {
    use super::*;

    pub(crate) fn ur3e_limits() -> JointLimits {
        use std::f64::consts::{PI, TAU};
        JointLimits {
            names: (0..6).map(|i| format!("j{i}")).collect(),
            lower: vec![-TAU, -TAU, -PI, -TAU, -TAU, -TAU],
            upper: vec![TAU, TAU, PI, TAU, TAU, TAU],
            max_velocity: vec![PI, PI, PI, TAU, TAU, TAU],
            max_acceleration: vec![3.0; 6],
        }
    }

    #[test]
    fn profile_respects_velocity_and_acceleration_limits_and_arrives() {
        let l = ur3e_limits();
        let from = [0.0, -1.0, 1.0, 0.0, 0.5, 0.0];
        let to = [2.5, -0.2, -1.5, 1.0, -0.5, 3.0];
        let t = plan_joint_move(&from, &to, &l);
        assert_eq!(t.end().unwrap(), &to);
        for k in 1..t.times.len() {
            let dt = t.times[k] - t.times[k - 1];
            for i in 0..6 {
                let v = (t.positions[k][i] - t.positions[k - 1][i]) / dt;
                assert!(
                    v.abs() <= l.max_velocity[i] * 1.0001,
                    "joint {i} at {} s: {v} rad/s",
                    t.times[k]
                );
            }
        }
        for k in 1..t.times.len() - 1 {
            let dt = t.times[k] - t.times[k - 1];
            for i in 0..6 {
                let a = (t.positions[k + 1][i] - 2.0 * t.positions[k][i] + t.positions[k - 1][i])
                    / (dt * dt);
                assert!(
                    a.abs() <= l.max_acceleration[i] * 1.05,
                    "joint {i}: {a} rad/s²"
                );
            }
        }
    }

    #[test]
    fn longer_moves_take_longer() {
        let l = ur3e_limits();
        let short = plan_joint_move(&[0.0; 6], &[0.2, 0.0, 0.0, 0.0, 0.0, 0.0], &l).duration();
        let long = plan_joint_move(&[0.0; 6], &[2.0, 0.0, 0.0, 0.0, 0.0, 0.0], &l).duration();
        assert!(long > short * 2.0, "{short} vs {long}");
        assert_eq!(plan_joint_move(&[0.1; 6], &[0.1; 6], &l).duration(), 0.0);
    }
}
