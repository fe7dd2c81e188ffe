//! The one limits layer every command to every arm backend passes through:
//! nothing out of position, velocity or acceleration limits, nothing
//! non-finite, nothing of the wrong length ever reaches a backend.

use protocol::ControlError;

use crate::arm::{Arm, MeasuredJoints};
use crate::interpolation::{sample_every, Waypoint};
use crate::motion::Robot;
use crate::planner::{JointLimits, JointTrajectory, CONTROLLER_DT};

/// Slack on velocity and acceleration checks: 1 %.
pub const TOLERANCE: f64 = 0.01;

fn out_of_limits(joint: &str, reason: String) -> ControlError {
    ControlError::OutOfLimits {
        joint: joint.to_string(),
        reason,
    }
}

/// Checks the shape of a trajectory (lengths, finiteness, times, at rest at
/// both ends) and then what the controller would execute from its own start
/// at rest, sampled at the controller's 2 ms, against `limits`: position,
/// velocity and acceleration. Names the first joint that violates them.
pub fn check_trajectory(t: &JointTrajectory, limits: &JointLimits) -> Result<(), ControlError> {
    check_shape(t, limits)?;
    check_execution(&Waypoint::at_rest(&t.positions[0]), t, limits)
}

fn check_shape(t: &JointTrajectory, limits: &JointLimits) -> Result<(), ControlError> {
    let n = limits.names.len();
    let bad = |reason: String| Err(out_of_limits("trajectory", reason));
    let m = t.times.len();
    if m == 0 || t.positions.len() != m || t.velocities.len() != m || t.accelerations.len() != m {
        return bad(format!(
            "{} times for {} positions, {} velocities and {} accelerations",
            m,
            t.positions.len(),
            t.velocities.len(),
            t.accelerations.len()
        ));
    }
    if t.times[0] != 0.0 {
        return bad(format!("must start at t = 0, starts at {}", t.times[0]));
    }
    for k in 0..m {
        for (what, v) in [
            ("positions", &t.positions[k]),
            ("velocities", &t.velocities[k]),
            ("accelerations", &t.accelerations[k]),
        ] {
            if v.len() != n {
                return bad(format!(
                    "point {k} has {} {what}, the arm has {n} joints",
                    v.len()
                ));
            }
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                return Err(out_of_limits(
                    &limits.names[i],
                    format!("point {k} has a non-finite value in its {what}"),
                ));
            }
        }
        if k > 0 && !(t.times[k] > t.times[k - 1] && t.times[k].is_finite()) {
            return bad(format!("times must increase strictly (point {k})"));
        }
    }
    // At rest at both ends: the controller holds the last point, so motion
    // left in it would be stopped dead.
    for (k, label) in [(0, "start"), (m - 1, "end")] {
        for i in 0..n {
            if t.velocities[k][i].abs() > 1e-9 || t.accelerations[k][i].abs() > 1e-9 {
                return Err(out_of_limits(
                    &limits.names[i],
                    format!(
                        "the trajectory must {label} at rest, but has {:.4} rad/s and {:.4} rad/s² there",
                        t.velocities[k][i], t.accelerations[k][i]
                    ),
                ));
            }
        }
    }
    Ok(())
}

/// What the controller executes when it holds `before` and receives `t`'s
/// goal points, sampled every 2 ms, against position, velocity and
/// acceleration limits (with [`TOLERANCE`]).
pub fn check_execution(
    before: &Waypoint,
    t: &JointTrajectory,
    limits: &JointLimits,
) -> Result<(), ControlError> {
    for (time, c) in sample_every(before, &t.goal_points(), CONTROLLER_DT) {
        for i in 0..limits.names.len() {
            let (q, v, a) = (c.positions[i], c.velocities[i], c.accelerations[i]);
            if !(q >= limits.lower[i] && q <= limits.upper[i]) {
                return Err(out_of_limits(
                    &limits.names[i],
                    format!(
                        "at {time:.3} s the controller would command {q:.4} rad ({:.1}°), limits are [{:.4}, {:.4}] rad",
                        q.to_degrees(),
                        limits.lower[i],
                        limits.upper[i]
                    ),
                ));
            }
            if !(v.abs() <= limits.max_velocity[i] * (1.0 + TOLERANCE)) {
                return Err(out_of_limits(
                    &limits.names[i],
                    format!(
                        "at {time:.3} s the controller would command {:.3} rad/s, the limit is {:.3} rad/s",
                        v.abs(),
                        limits.max_velocity[i]
                    ),
                ));
            }
            if !(a.abs() <= limits.max_acceleration[i] * (1.0 + TOLERANCE) + 1e-9) {
                return Err(out_of_limits(
                    &limits.names[i],
                    format!(
                        "at {time:.3} s the controller would command {:.3} rad/s², the limit is {:.3} rad/s²",
                        a.abs(),
                        limits.max_acceleration[i]
                    ),
                ));
            }
        }
    }
    Ok(())
}

/// When the measured state is good enough to start a trajectory from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StartRules {
    /// Joint states older than this are stale, seconds.
    pub max_state_age_s: f64,
    /// At rest: every joint slower than this, rad/s.
    pub rest_velocity_rad_s: f64,
    /// The trajectory's first point within this of the measured joints, radians.
    pub start_tolerance_rad: f64,
}

impl Default for StartRules {
    fn default() -> Self {
        Self {
            max_state_age_s: 1.0,
            rest_velocity_rad_s: 0.005,
            start_tolerance_rad: 0.01,
        }
    }
}

/// Wraps any backend so that every trajectory is checked before it moves:
/// its shape, what the controller would execute from the measured state
/// (position, velocity, acceleration every 2 ms; collision where a robot
/// model is given), and that state itself (fresh, at rest, where the
/// trajectory starts).
pub struct LimitedArm {
    inner: Box<dyn Arm>,
    limits: JointLimits,
    rules: StartRules,
    robot: Option<Robot>,
}

impl LimitedArm {
    /// Puts `inner` behind `limits`, with the default [`StartRules`].
    pub fn new(inner: Box<dyn Arm>, limits: JointLimits) -> Self {
        Self {
            inner,
            limits,
            rules: StartRules::default(),
            robot: None,
        }
    }

    /// Puts `inner` behind `robot`'s limits and collision model.
    pub fn for_robot(inner: Box<dyn Arm>, robot: Robot, rules: StartRules) -> Self {
        Self {
            inner,
            limits: robot.limits.clone(),
            rules,
            robot: Some(robot),
        }
    }

    /// The limits in force.
    pub fn limits(&self) -> &JointLimits {
        &self.limits
    }

    /// The measured state, refused when stale.
    fn fresh_state(&mut self) -> Result<MeasuredJoints, ControlError> {
        let m = self.inner.joint_state()?;
        if !(m.age_s <= self.rules.max_state_age_s) {
            return Err(ControlError::ArmFault {
                reason: format!(
                    "the latest joint state is {:.2} s old (the limit is {:.2} s): has the driver stopped? Nothing is planned from a stale state",
                    m.age_s, self.rules.max_state_age_s
                ),
            });
        }
        Ok(m)
    }
}

impl Arm for LimitedArm {
    fn joint_state(&mut self) -> Result<MeasuredJoints, ControlError> {
        self.fresh_state()
    }

    fn execute(&mut self, trajectory: &JointTrajectory) -> Result<(), ControlError> {
        check_shape(trajectory, &self.limits)?;
        let now = self.fresh_state()?;
        if now.positions.len() != self.limits.names.len()
            || now.velocities.len() != self.limits.names.len()
        {
            return Err(ControlError::ArmFault {
                reason: format!(
                    "the backend reports {} positions and {} velocities for {} joints",
                    now.positions.len(),
                    now.velocities.len(),
                    self.limits.names.len()
                ),
            });
        }
        // A moving arm would be pre-empted by a goal that starts at rest.
        for (i, v) in now.velocities.iter().enumerate() {
            if !(v.abs() <= self.rules.rest_velocity_rad_s) {
                return Err(ControlError::Busy {
                    reason: format!(
                        "the arm is still moving ({} at {:.4} rad/s, at rest is below {:.4} rad/s): a new trajectory starts only from rest",
                        self.limits.names[i], v, self.rules.rest_velocity_rad_s
                    ),
                });
            }
        }
        // The trajectory must start where the arm is, or the first step is a jump.
        for (i, (&a, &b)) in now
            .positions
            .iter()
            .zip(&trajectory.positions[0])
            .enumerate()
        {
            if !((a - b).abs() <= self.rules.start_tolerance_rad) {
                return Err(out_of_limits(
                    &self.limits.names[i],
                    format!("trajectory starts at {b:.4} rad but the joint is at {a:.4} rad"),
                ));
            }
        }
        // What the controller executes starts from the measured state.
        let before = Waypoint {
            time_s: 0.0,
            positions: now.positions.clone(),
            velocities: now.velocities.clone(),
            accelerations: vec![],
        };
        check_execution(&before, trajectory, &self.limits)?;
        if let Some(robot) = &self.robot {
            robot.check_path(&before, trajectory)?;
        }
        self.inner.execute(trajectory)
    }

    fn stop(&mut self) -> Result<(), ControlError> {
        self.inner.stop()
    }

    fn set_deadline(&mut self, deadline: Option<std::time::Instant>) {
        self.inner.set_deadline(deadline)
    }
}
