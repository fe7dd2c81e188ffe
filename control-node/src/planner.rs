//! Joint-space motion planning: synchronised trapezoidal velocity profiles
//! within the UR3e's velocity and acceleration limits, sampled in time, with
//! the end-effector path length integrated along the samples.

use serde::{Deserialize, Serialize};

use crate::interpolation::Waypoint;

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
    /// Jerk limits the planner keeps to, rad/s³ (what makes the acceleration
    /// continuous, so the controller's splines reproduce the plan).
    pub max_jerk: Vec<f64>,
}

/// A time-parameterised joint trajectory as `trajectory_msgs/JointTrajectory`
/// carries it: waypoints with positions, velocities and accelerations.
///
/// The first point (t = 0) is the state the move starts from, at rest; the
/// driver receives the points after it (the controller starts from its own
/// state). Between two points the controller interpolates a quintic
/// ([`crate::interpolation`]); the planner's waypoints are the knots of a
/// piecewise-cubic profile, which those quintics reproduce exactly.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct JointTrajectory {
    /// Time from start of each point, seconds (strictly increasing, first 0).
    pub times: Vec<f64>,
    /// Joint positions of each point, radians.
    pub positions: Vec<Vec<f64>>,
    /// Joint velocities of each point, rad/s.
    pub velocities: Vec<Vec<f64>>,
    /// Joint accelerations of each point, rad/s².
    pub accelerations: Vec<Vec<f64>>,
}

impl JointTrajectory {
    /// A trajectory of one point: at rest at `q`.
    pub fn at_rest(q: &[f64]) -> Self {
        Self {
            times: vec![0.0],
            positions: vec![q.to_vec()],
            velocities: vec![vec![0.0; q.len()]],
            accelerations: vec![vec![0.0; q.len()]],
        }
    }

    /// Duration, seconds.
    pub fn duration(&self) -> f64 {
        self.times.last().copied().unwrap_or(0.0)
    }

    /// Last point.
    pub fn end(&self) -> Option<&[f64]> {
        self.positions.last().map(|p| p.as_slice())
    }

    /// Point `k` as a controller waypoint.
    pub fn waypoint(&self, k: usize) -> Waypoint {
        Waypoint {
            time_s: self.times[k],
            positions: self.positions[k].clone(),
            velocities: self.velocities.get(k).cloned().unwrap_or_default(),
            accelerations: self.accelerations.get(k).cloned().unwrap_or_default(),
        }
    }

    /// What the driver receives: every point after the start.
    pub fn goal_points(&self) -> Vec<Waypoint> {
        (1..self.times.len()).map(|k| self.waypoint(k)).collect()
    }

    /// Appends `other`, shifted to start where `self` ends (its first point is dropped).
    pub fn append(&mut self, other: &JointTrajectory) {
        if self.times.is_empty() {
            *self = other.clone();
            return;
        }
        let t0 = self.duration();
        for k in 1..other.times.len() {
            self.times.push(t0 + other.times[k]);
            self.positions.push(other.positions[k].clone());
            self.velocities.push(other.velocities[k].clone());
            self.accelerations.push(other.accelerations[k].clone());
        }
    }
}

/// Sample period for path lengths, seconds (the UR controller itself runs at
/// 500 Hz: [`CONTROLLER_DT`]).
pub const SAMPLE_DT: f64 = 0.01;

/// The UR controller's period (500 Hz), at which executed goals are checked.
pub const CONTROLLER_DT: f64 = 0.002;

/// Normalised jerk-limited ("double S") rest-to-rest profile of s from 0 to 1:
/// phase durations and the jerk of each phase.
#[derive(Debug, Clone, Copy)]
struct DoubleS {
    /// (duration s, jerk 1/s³) of up to seven constant-jerk phases.
    phases: [(f64, f64); 7],
}

impl DoubleS {
    /// The fastest profile with |ṡ| ≤ v, |s̈| ≤ a, |s⃛| ≤ j (Biagiotti &
    /// Melchiorri, *Trajectory Planning for Automatic Machines and Robots*, §3.4,
    /// with zero boundary velocities and a displacement of 1).
    fn new(v: f64, a: f64, j: f64) -> Self {
        // Assume the peak velocity is reached.
        let (mut tj, mut ta) = if v * j >= a * a {
            (a / j, a / j + v / a)
        } else {
            ((v / j).sqrt(), 2.0 * (v / j).sqrt())
        };
        let mut tv = 1.0 / v - ta;
        if tv <= 0.0 {
            // No cruise: the peak velocity stays below v.
            tv = 0.0;
            tj = a / j;
            ta = (a * a / j + (a.powi(4) / (j * j) + 4.0 * a).sqrt()) / (2.0 * a);
            if ta < 2.0 * tj {
                // Nor is the acceleration limit reached.
                tj = (0.5 / j).cbrt();
                ta = 2.0 * tj;
            }
        }
        let flat = (ta - 2.0 * tj).max(0.0);
        Self {
            phases: [
                (tj, j),
                (flat, 0.0),
                (tj, -j),
                (tv, 0.0),
                (tj, -j),
                (flat, 0.0),
                (tj, j),
            ],
        }
    }

    /// (s, ṡ, s̈) at time `t`, integrated exactly from the phases.
    #[cfg(test)]
    fn at(&self, t: f64) -> (f64, f64, f64) {
        let (mut left, mut s, mut v, mut a) = (t.max(0.0), 0.0, 0.0, 0.0);
        for &(d, j) in &self.phases {
            let d = d.min(left);
            s += v * d + a * d * d / 2.0 + j * d * d * d / 6.0;
            v += a * d + j * d * d / 2.0;
            a += j * d;
            left -= d;
        }
        (s, v, a)
    }

    /// (t, s, ṡ, s̈) at every phase boundary, integrated exactly.
    fn knots(&self) -> Vec<(f64, f64, f64, f64)> {
        let (mut t, mut s, mut v, mut a) = (0.0, 0.0, 0.0, 0.0);
        let mut out = vec![(t, s, v, a)];
        for &(d, j) in &self.phases {
            if d <= 1e-12 {
                continue;
            }
            s += v * d + a * d * d / 2.0 + j * d * d * d / 6.0;
            v += a * d + j * d * d / 2.0;
            a += j * d;
            t += d;
            out.push((t, s, v, a));
        }
        // Round-off: land exactly at rest at s = 1.
        let last = out.len() - 1;
        out[last] = (t, 1.0, 0.0, 0.0);
        out
    }
}

/// The fastest jerk-limited move from `from` to `to` in which every joint
/// follows the same profile scaled to its distance, so all arrive together and
/// none exceeds its velocity, acceleration or jerk limit. The points are the
/// profile's phase boundaries (at most eight), with exact positions,
/// velocities and accelerations.
pub fn plan_joint_move(from: &[f64], to: &[f64], limits: &JointLimits) -> JointTrajectory {
    let n = from.len();
    let delta: Vec<f64> = (0..n).map(|i| to[i] - from[i]).collect();
    // Normalised path s ∈ [0, 1]: joint i moves delta_i · s(t).
    let (mut vs, mut as_, mut js) = (f64::INFINITY, f64::INFINITY, f64::INFINITY);
    for i in 0..n {
        let d = delta[i].abs();
        if d > 1e-12 {
            vs = vs.min(limits.max_velocity[i] / d);
            as_ = as_.min(limits.max_acceleration[i] / d);
            js = js.min(limits.max_jerk[i] / d);
        }
    }
    if !vs.is_finite() || !as_.is_finite() || !js.is_finite() {
        return JointTrajectory::at_rest(from);
    }
    let mut traj = JointTrajectory::default();
    for (t, s, v, a) in DoubleS::new(vs, as_, js).knots() {
        traj.times.push(t);
        traj.positions
            .push((0..n).map(|i| from[i] + delta[i] * s).collect());
        traj.velocities.push(delta.iter().map(|d| d * v).collect());
        traj.accelerations
            .push(delta.iter().map(|d| d * a).collect());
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
pub(crate) mod tests {
    use super::*;
    use crate::interpolation::{sample_every, Waypoint};

    pub(crate) fn ur3e_limits() -> JointLimits {
        use std::f64::consts::{PI, TAU};
        JointLimits {
            names: (0..6).map(|i| format!("j{i}")).collect(),
            lower: vec![-TAU, -TAU, -PI, -TAU, -TAU, -TAU],
            upper: vec![TAU, TAU, PI, TAU, TAU, TAU],
            max_velocity: vec![PI, PI, PI, TAU, TAU, TAU],
            max_acceleration: vec![3.0; 6],
            max_jerk: vec![30.0; 6],
        }
    }

    fn peaks(t: &JointTrajectory) -> (Vec<f64>, Vec<f64>) {
        let mut v = vec![0.0f64; 6];
        let mut a = vec![0.0f64; 6];
        let start = Waypoint::at_rest(&t.positions[0]);
        for (_, s) in sample_every(&start, &t.goal_points(), CONTROLLER_DT) {
            for i in 0..6 {
                v[i] = v[i].max(s.velocities[i].abs());
                a[i] = a[i].max(s.accelerations[i].abs());
            }
        }
        (v, a)
    }

    #[test]
    fn profile_as_the_controller_interpolates_it_respects_the_limits_and_arrives() {
        let l = ur3e_limits();
        for (from, to) in [
            (
                [0.0, -1.0, 1.0, 0.0, 0.5, 0.0],
                [2.5, -0.2, -1.5, 1.0, -0.5, 3.0],
            ), // cruise
            ([0.0; 6], [0.3, 0.0, 0.0, 0.0, 0.0, 0.0]), // acceleration limit reached, no cruise
            ([0.0; 6], [0.01, 0.0, 0.0, 0.0, 0.0, 0.0]), // neither
        ] {
            let t = plan_joint_move(&from, &to, &l);
            assert_eq!(t.end().unwrap(), &to);
            assert!(t.times.len() <= 8, "{} points", t.times.len());
            let (v, a) = peaks(&t);
            for i in 0..6 {
                assert!(
                    v[i] <= l.max_velocity[i] * 1.0001,
                    "joint {i}: {} rad/s",
                    v[i]
                );
                assert!(
                    a[i] <= l.max_acceleration[i] * 1.0001,
                    "joint {i}: {} rad/s²",
                    a[i]
                );
            }
            // The joint that moves most uses its acceleration (the move is not needlessly slow).
            let (k, _) = (0..6)
                .map(|i| (i, (to[i] - from[i]).abs()))
                .max_by(|x, y| x.1.total_cmp(&y.1))
                .unwrap();
            assert!(a[k] > 0.3, "joint {k} accelerates at only {} rad/s²", a[k]);
        }
    }

    #[test]
    fn the_controllers_splines_reproduce_the_planned_profile_exactly() {
        // Between knots the profile is cubic, and its first phase starts at rest:
        // the cubic first segment and the quintics after it give it back.
        let l = ur3e_limits();
        let from = [0.0, -1.0, 1.0, 0.0, 0.5, 0.0];
        let to = [2.5, -0.2, -1.5, 1.0, -0.5, 3.0];
        let t = plan_joint_move(&from, &to, &l);
        let delta: Vec<f64> = (0..6).map(|i| to[i] - from[i]).collect();
        let (vs, as_, js) = (0..6).fold((f64::INFINITY, f64::INFINITY, f64::INFINITY), |m, i| {
            let d = delta[i].abs();
            (
                m.0.min(l.max_velocity[i] / d),
                m.1.min(l.max_acceleration[i] / d),
                m.2.min(l.max_jerk[i] / d),
            )
        });
        let profile = DoubleS::new(vs, as_, js);
        let start = Waypoint::at_rest(&from);
        let mut worst = (0.0f64, 0.0f64);
        for (time, c) in sample_every(&start, &t.goal_points(), CONTROLLER_DT) {
            let (s, v, _) = profile.at(time);
            for i in 0..6 {
                worst.0 = worst
                    .0
                    .max((c.positions[i] - (from[i] + delta[i] * s)).abs());
                worst.1 = worst.1.max((c.velocities[i] - delta[i] * v).abs());
            }
        }
        assert!(
            worst.0 < 1e-9 && worst.1 < 1e-8,
            "interpolation off the plan by {worst:?}"
        );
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
