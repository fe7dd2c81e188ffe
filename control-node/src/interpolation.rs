//! How ros2_controllers' `joint_trajectory_controller` (and so ur_robot_driver's
//! `scaled_joint_trajectory_controller`) turns the waypoints of a goal into the
//! motion it executes: its `Trajectory::sample` with spline interpolation.
//!
//! - between two waypoints: linear when either lacks velocities, a cubic
//!   Hermite when both have positions and velocities, a quintic Hermite when
//!   both also have accelerations;
//! - before the first waypoint: from the state the controller holds when the
//!   goal arrives (measured positions and velocities; the UR has no
//!   acceleration state, so that first segment is a cubic) to the first
//!   waypoint, which is why a first waypoint at t = 0 is a jump;
//! - after the last waypoint: its positions, held.
//!
//! The limits layer checks goals through this, and `sim-arm` executes them
//! through it, so what is checked is what the driver would do.

/// One waypoint (`trajectory_msgs/JointTrajectoryPoint`), controller joint
/// order. Empty `velocities` / `accelerations` mean "not given".
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Waypoint {
    /// Time from the start of the goal, seconds.
    pub time_s: f64,
    /// Radians.
    pub positions: Vec<f64>,
    /// rad/s, or empty.
    pub velocities: Vec<f64>,
    /// rad/s², or empty.
    pub accelerations: Vec<f64>,
}

impl Waypoint {
    /// At rest at `q` at t = 0, as the controller's state before a goal (no accelerations).
    pub fn at_rest(q: &[f64]) -> Self {
        Self {
            time_s: 0.0,
            positions: q.to_vec(),
            velocities: vec![0.0; q.len()],
            accelerations: vec![],
        }
    }
}

/// Positions, velocities and accelerations the controller commands at one instant.
#[derive(Debug, Clone, PartialEq)]
pub struct Commanded {
    pub positions: Vec<f64>,
    pub velocities: Vec<f64>,
    pub accelerations: Vec<f64>,
}

/// `interpolate_between_points`: `a` at `a.time_s`, `b` at `b.time_s`, sampled at `t`.
fn between(a: &Waypoint, b: &Waypoint, t: f64) -> Commanded {
    let n = a.positions.len();
    let span = b.time_s - a.time_s;
    let mut has_velocity = a.velocities.len() == n && b.velocities.len() == n;
    let mut has_acceleration =
        has_velocity && a.accelerations.len() == n && b.accelerations.len() == n;
    let mut x = t - a.time_s;
    if x < 0.0 {
        x = 0.0;
        has_velocity = false;
        has_acceleration = false;
    }
    if x > span {
        x = span;
        has_velocity = false;
        has_acceleration = false;
    }
    let mut out = Commanded {
        positions: vec![0.0; n],
        velocities: vec![0.0; n],
        accelerations: vec![0.0; n],
    };
    for i in 0..n {
        let (p0, p1) = (a.positions[i], b.positions[i]);
        // Coefficients c0 + c1 x + ... + c5 x⁵.
        let c: [f64; 6] = if !has_velocity {
            let slope = if span != 0.0 { (p1 - p0) / span } else { 0.0 };
            [p0, slope, 0.0, 0.0, 0.0, 0.0]
        } else if !has_acceleration {
            let (v0, v1) = (a.velocities[i], b.velocities[i]);
            if span == 0.0 {
                [p0, v0, 0.0, 0.0, 0.0, 0.0]
            } else {
                let (t1, t2, t3) = (span, span * span, span * span * span);
                [
                    p0,
                    v0,
                    (-3.0 * p0 + 3.0 * p1 - 2.0 * v0 * t1 - v1 * t1) / t2,
                    (2.0 * p0 - 2.0 * p1 + v0 * t1 + v1 * t1) / t3,
                    0.0,
                    0.0,
                ]
            }
        } else {
            let (v0, v1) = (a.velocities[i], b.velocities[i]);
            let (a0, a1) = (a.accelerations[i], b.accelerations[i]);
            if span == 0.0 {
                [p0, v0, 0.5 * a0, 0.0, 0.0, 0.0]
            } else {
                let t1 = span;
                let t2 = t1 * t1;
                let (t3, t4, t5) = (t2 * t1, t2 * t2, t2 * t2 * t1);
                [
                    p0,
                    v0,
                    0.5 * a0,
                    (-20.0 * p0 + 20.0 * p1 - 3.0 * a0 * t2 + a1 * t2
                        - 12.0 * v0 * t1
                        - 8.0 * v1 * t1)
                        / (2.0 * t3),
                    (30.0 * p0 - 30.0 * p1 + 3.0 * a0 * t2 - 2.0 * a1 * t2
                        + 16.0 * v0 * t1
                        + 14.0 * v1 * t1)
                        / (2.0 * t4),
                    (-12.0 * p0 + 12.0 * p1 - a0 * t2 + a1 * t2 - 6.0 * v0 * t1 - 6.0 * v1 * t1)
                        / (2.0 * t5),
                ]
            }
        };
        out.positions[i] = c[0] + x * (c[1] + x * (c[2] + x * (c[3] + x * (c[4] + x * c[5]))));
        out.velocities[i] =
            c[1] + x * (2.0 * c[2] + x * (3.0 * c[3] + x * (4.0 * c[4] + x * 5.0 * c[5])));
        out.accelerations[i] = 2.0 * c[2] + x * (6.0 * c[3] + x * (12.0 * c[4] + x * 20.0 * c[5]));
    }
    out
}

/// What the controller commands `t` seconds after it accepted `points`, having
/// held `before` (its state at acceptance, `before.time_s` = 0).
pub fn sample(before: &Waypoint, points: &[Waypoint], t: f64) -> Commanded {
    let Some(first) = points.first() else {
        return hold(before);
    };
    if t < first.time_s {
        return between(before, first, t);
    }
    for w in points.windows(2) {
        if t >= w[0].time_s && t < w[1].time_s {
            return between(&w[0], &w[1], t);
        }
    }
    hold(points.last().unwrap())
}

fn hold(w: &Waypoint) -> Commanded {
    let n = w.positions.len();
    Commanded {
        positions: w.positions.clone(),
        velocities: if w.velocities.len() == n {
            w.velocities.clone()
        } else {
            vec![0.0; n]
        },
        accelerations: if w.accelerations.len() == n {
            w.accelerations.clone()
        } else {
            vec![0.0; n]
        },
    }
}

/// The goal sampled every `dt` from 0 through its last waypoint (which is
/// always included): (time, commanded state).
pub fn sample_every(before: &Waypoint, points: &[Waypoint], dt: f64) -> Vec<(f64, Commanded)> {
    let end = points.last().map(|p| p.time_s).unwrap_or(0.0);
    let steps = (end / dt).ceil().max(0.0) as usize;
    let mut out = Vec::with_capacity(steps + 1);
    for k in 0..steps {
        let t = k as f64 * dt;
        out.push((t, sample(before, points, t)));
    }
    out.push((end, sample(before, points, end)));
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn wp(t: f64, p: f64, v: Option<f64>, a: Option<f64>) -> Waypoint {
        Waypoint {
            time_s: t,
            positions: vec![p],
            velocities: v.into_iter().collect(),
            accelerations: a.into_iter().collect(),
        }
    }

    #[test]
    fn positions_only_interpolate_linearly() {
        let s = sample(&wp(0.0, 0.0, None, None), &[wp(2.0, 1.0, None, None)], 0.5);
        assert!((s.positions[0] - 0.25).abs() < 1e-12);
        assert!((s.velocities[0] - 0.5).abs() < 1e-12);
    }

    #[test]
    fn cubic_and_quintic_match_their_boundary_conditions() {
        let a = wp(1.0, 0.2, Some(0.5), Some(-1.0));
        let b = wp(1.5, 0.6, Some(0.1), Some(2.0));
        let near_end = between(&a, &b, 1.5 - 1e-9);
        assert!((near_end.positions[0] - 0.6).abs() < 1e-6);
        assert!((near_end.velocities[0] - 0.1).abs() < 1e-6);
        assert!((near_end.accelerations[0] - 2.0).abs() < 1e-5);
        let start = between(&a, &b, 1.0);
        assert!((start.accelerations[0] + 1.0).abs() < 1e-9);
        // Without accelerations: cubic, whose start acceleration is not a's.
        let b3 = wp(1.5, 0.6, Some(0.1), None);
        let cubic_end = between(&a, &b3, 1.5 - 1e-9);
        assert!((cubic_end.velocities[0] - 0.1).abs() < 1e-6);
    }

    #[test]
    fn a_first_waypoint_at_zero_is_a_jump_and_after_the_end_the_last_point_is_held() {
        let before = Waypoint::at_rest(&[0.0]);
        let s = sample(&before, &[wp(0.0, 0.3, Some(0.0), Some(0.0))], 0.0);
        assert_eq!(s.positions[0], 0.3);
        let s = sample(&before, &[wp(1.0, 0.3, Some(0.0), Some(0.0))], 5.0);
        assert_eq!((s.positions[0], s.velocities[0]), (0.3, 0.0));
    }
}
