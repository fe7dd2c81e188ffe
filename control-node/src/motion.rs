//! The arm as the control node plans for it: IK from camera poses, collision-
//! checked joint-space plans, path lengths of the end effector.

use nalgebra::{Isometry3, Point3};
use protocol::ControlError;

use crate::collision::{arm_capsules, CollisionModel, Workspace};
use crate::interpolation::{sample, sample_every, Waypoint};
use crate::kinematics::{Chain, UrIk};
use crate::planner::{
    plan_joint_move, polyline_length, JointLimits, JointTrajectory, CONTROLLER_DT, SAMPLE_DT,
};

/// A planned move.
#[derive(Debug, Clone)]
pub struct Plan {
    /// What the arm will execute.
    pub trajectory: JointTrajectory,
    /// End-effector (tool0) path length along the samples, metres.
    pub path_length_m: f64,
    /// Whether the direct move collided and the plan goes via home.
    pub via_home: bool,
}

/// Kinematics, hand-eye, limits, collision model and home of one arm.
#[derive(Debug, Clone)]
pub struct Robot {
    pub chain: Chain,
    pub ik: UrIk,
    pub tool0_from_camera: Isometry3<f64>,
    pub limits: JointLimits,
    pub collision: CollisionModel,
    pub workspace: Workspace,
    pub home: Vec<f64>,
    a3: f64,
    /// Per joint, a bound on the distance from its axis to any point of the
    /// links, camera and capsules it carries, metres: a joint turning by Δθ
    /// moves none of them more than `lever_m · Δθ`.
    lever_m: Vec<f64>,
}

impl Robot {
    /// Assembles the robot; fails when `home` itself is not a valid configuration.
    pub fn new(
        chain: Chain,
        tool0_from_camera: Isometry3<f64>,
        max_acceleration: f64,
        max_jerk: f64,
        collision: CollisionModel,
        workspace: Workspace,
        home: Vec<f64>,
    ) -> anyhow::Result<Self> {
        let ik = UrIk::from_chain(&chain, "URDF")?;
        let j = chain.joints();
        let limits = JointLimits {
            names: j.iter().map(|j| j.name.clone()).collect(),
            lower: j.iter().map(|j| j.lower).collect(),
            upper: j.iter().map(|j| j.upper).collect(),
            max_velocity: j.iter().map(|j| j.max_velocity).collect(),
            max_acceleration: vec![max_acceleration; j.len()],
            max_jerk: vec![max_jerk; j.len()],
        };
        let a3 = {
            let f = chain.link_frames(&[0.0; 6]);
            // a3 is the forearm length: distance wrist_1 origin to elbow along the forearm's x.
            (f[2].inverse() * Point3::from(f[3].translation.vector)).x
        };
        let lever_m = {
            // Along the chain from each joint: the links are rigid, so these
            // distances hold in every configuration (triangle inequality).
            let f = chain.link_frames(&[0.0; 6]);
            let o = |k: usize| f[k].translation.vector;
            let elbow_end = (f[2] * Point3::new(a3, 0.0, 0.0)).coords;
            let mut points = vec![o(0), o(1), o(2), elbow_end];
            points.extend((3..f.len()).map(o));
            // Camera body half-length and the largest capsule radius.
            let tail = tool0_from_camera.translation.vector.norm() + 0.045 + 0.065;
            (0..j.len())
                .map(|i| {
                    let from = if i <= 2 { i } else { i + 1 };
                    points[from..]
                        .windows(2)
                        .map(|w| (w[1] - w[0]).norm())
                        .sum::<f64>()
                        + tail
                })
                .collect()
        };
        let robot = Self {
            chain,
            ik,
            tool0_from_camera,
            limits,
            collision,
            workspace,
            home,
            a3,
            lever_m,
        };
        if let Err(e) = robot.check_configuration(&robot.home) {
            anyhow::bail!("the home pose (config key arm.home_deg) is not valid: {e}");
        }
        Ok(robot)
    }

    /// After [`check_configuration`](Self::check_configuration) passed at
    /// `q`: a lower bound on how far any point of the arm or camera can move
    /// before a check fails, metres (joint limits aside: they are checked on
    /// the interpolated trajectory itself).
    pub fn margin(&self, q: &[f64]) -> f64 {
        let frames = self.chain.link_frames(q);
        let tool = Point3::from(frames[6].translation.vector);
        let cam = Point3::from((frames[6] * self.tool0_from_camera).translation.vector);
        let capsules = arm_capsules(&frames, self.a3, &self.tool0_from_camera);
        self.collision
            .margin(&capsules)
            .min(self.workspace.margin(&tool))
            .min(self.workspace.margin(&cam))
    }

    /// `world_from_camera` at joints `q`.
    pub fn camera_pose(&self, q: &[f64]) -> Isometry3<f64> {
        self.chain.fk(q) * self.tool0_from_camera
    }

    /// Limits, workspace and collision of one configuration.
    pub fn check_configuration(&self, q: &[f64]) -> Result<(), ControlError> {
        for i in 0..q.len() {
            if q[i] < self.limits.lower[i] || q[i] > self.limits.upper[i] {
                return Err(ControlError::OutOfLimits {
                    joint: self.limits.names[i].clone(),
                    reason: format!(
                        "{:.4} rad outside [{:.4}, {:.4}]",
                        q[i], self.limits.lower[i], self.limits.upper[i]
                    ),
                });
            }
        }
        let frames = self.chain.link_frames(q);
        let tool = Point3::from(frames[6].translation.vector);
        let cam = Point3::from((frames[6] * self.tool0_from_camera).translation.vector);
        for (what, p) in [("tool0", tool), ("camera", cam)] {
            if let Some(reason) = self.workspace.violation(what, &p) {
                return Err(ControlError::OutOfLimits {
                    joint: "workspace".into(),
                    reason,
                });
            }
        }
        if let Some((link, reason)) =
            self.collision
                .first_collision(&arm_capsules(&frames, self.a3, &self.tool0_from_camera))
        {
            return Err(ControlError::Collision {
                link: link.into(),
                reason,
            });
        }
        Ok(())
    }

    /// The joint configuration, nearest `current`, that puts the camera at
    /// `world_from_camera` within limits, workspace and free of collision.
    pub fn solve(
        &self,
        viewpoint_id: u32,
        world_from_camera: &Isometry3<f64>,
        current: &[f64],
    ) -> Result<Vec<f64>, ControlError> {
        let tool = world_from_camera * self.tool0_from_camera.inverse();
        let sols = self.ik.solve(&tool, current[5]);
        if sols.is_empty() {
            return Err(ControlError::Unreachable {
                viewpoint_id,
                reason: self.why_unreachable(&tool),
            });
        }
        // Every branch, each angle moved by ±2π where nearer and within limits, nearest first.
        let mut branches: Vec<(f64, Vec<f64>)> = Vec::new();
        let mut first_limit_error = None;
        for s in sols {
            let mut q = vec![0.0; 6];
            let mut ok = true;
            for i in 0..6 {
                let best = [
                    s[i] - std::f64::consts::TAU,
                    s[i],
                    s[i] + std::f64::consts::TAU,
                ]
                .into_iter()
                .filter(|c| *c >= self.limits.lower[i] && *c <= self.limits.upper[i])
                .min_by(|a, b| (a - current[i]).abs().total_cmp(&(b - current[i]).abs()));
                match best {
                    Some(c) => q[i] = c,
                    None => {
                        ok = false;
                        first_limit_error.get_or_insert(ControlError::OutOfLimits {
                            joint: self.limits.names[i].clone(),
                            reason: format!("viewpoint {viewpoint_id}: the IK branch needs {:.3} rad, outside the limits", s[i]),
                        });
                    }
                }
            }
            if ok {
                let d: Vec<f64> = (0..6).map(|i| (q[i] - current[i]).abs()).collect();
                branches.push((
                    d.iter().cloned().fold(0.0, f64::max) * 10.0 + d.iter().sum::<f64>(),
                    q,
                ));
            }
        }
        branches.sort_by(|a, b| a.0.total_cmp(&b.0));
        let mut first_error = first_limit_error;
        for (_, q) in branches {
            match self.check_configuration(&q) {
                Ok(()) => return Ok(q),
                Err(e) => {
                    if first_error.is_none()
                        || matches!(first_error, Some(ControlError::OutOfLimits { .. }))
                    {
                        first_error = Some(e);
                    }
                }
            }
        }
        Err(first_error.unwrap_or(ControlError::Unreachable {
            viewpoint_id,
            reason: "no valid IK branch".into(),
        }))
    }

    /// Why IK has no solution for `base_from_tool0`, in words.
    fn why_unreachable(&self, tool: &Isometry3<f64>) -> String {
        let f = self.chain.link_frames(&[0.0; 6]);
        let shoulder = Point3::new(0.0, 0.0, f[0].translation.z);
        let reach = self.ik.reach();
        let wrist = tool * Point3::new(0.0, 0.0, -self.ik.d6());
        let dist = (wrist - shoulder).norm();
        let axis_dist = wrist.x.hypot(wrist.y);
        if dist > reach {
            format!("no inverse-kinematics solution: the wrist would be {dist:.3} m from the shoulder, the arm reaches {reach:.3} m")
        } else if axis_dist < self.ik.d4().abs() {
            format!(
                "no inverse-kinematics solution: the wrist would be {axis_dist:.3} m from the base axis, inside the arm's unreachable cylinder of radius {:.3} m",
                self.ik.d4().abs()
            )
        } else {
            format!("no inverse-kinematics solution for this camera orientation (wrist {dist:.3} m from the shoulder)")
        }
    }

    /// Limits, workspace and collision all along what the controller executes
    /// when it holds `before` and receives `t`. Checks are as dense as the
    /// geometry needs: after a check that passed with margin m (how far any
    /// point can move before a test could fail), the next comes before any
    /// point of the arm or camera has moved more than max(m, clearance), the
    /// clearance being at least 1 mm.
    pub fn check_path(&self, before: &Waypoint, t: &JointTrajectory) -> Result<(), ControlError> {
        let points = t.goal_points();
        let clearance = self.collision.clearance.max(0.001);
        let moved = |a: &[f64], b: &[f64]| -> f64 {
            (0..a.len())
                .map(|i| self.lever_m[i] * (a[i] - b[i]).abs())
                .sum()
        };
        // Checks q, returning how far the arm may then move unchecked.
        let check = |time: f64, q: &[f64]| -> Result<f64, ControlError> {
            self.check_configuration(q).map_err(|e| match e {
                ControlError::Collision { link, reason } => ControlError::Collision {
                    link,
                    reason: format!("{reason} at {time:.2} s of the planned move"),
                },
                other => other,
            })?;
            Ok(self.margin(q).max(clearance))
        };
        // The executed configurations every 2 ms, subdivided where one step
        // moves a point more than the clearance: consecutive ones are at most
        // the clearance apart.
        let samples = sample_every(before, &points, CONTROLLER_DT);
        let mut path: Vec<(f64, Vec<f64>)> = Vec::with_capacity(samples.len());
        for (time, c) in samples {
            if let Some((t0, q0)) = path.last() {
                let n = (moved(q0, &c.positions) / clearance).ceil() as usize;
                let t0 = *t0;
                for k in 1..n {
                    let tk = t0 + (time - t0) * k as f64 / n as f64;
                    path.push((tk, sample(before, &points, tk).positions));
                }
            }
            path.push((time, c.positions));
        }
        let mut checked = 0;
        let mut reach = check(path[0].0, &path[0].1)?;
        for k in 1..path.len() {
            if moved(&path[checked].1, &path[k].1) > reach {
                // The one before is within reach: check it, and go on from there.
                reach = check(path[k - 1].0, &path[k - 1].1)?;
                checked = k - 1;
            }
        }
        let (time, q) = path.last().unwrap();
        check(*time, q).map(|_| ())
    }

    /// End-effector path length along what the controller executes of `t`, metres.
    pub fn path_length(&self, t: &JointTrajectory) -> f64 {
        let before = Waypoint::at_rest(&t.positions[0]);
        polyline_length(
            sample_every(&before, &t.goal_points(), SAMPLE_DT)
                .iter()
                .map(|(_, c)| self.chain.fk(&c.positions).translation.vector),
        )
    }

    /// A collision-free trajectory `from` → `to`: direct, or via home when the direct one collides.
    pub fn plan(&self, from: &[f64], to: &[f64]) -> Result<Plan, ControlError> {
        let before = Waypoint::at_rest(from);
        let direct = plan_joint_move(from, to, &self.limits);
        let direct_err = match self.check_path(&before, &direct) {
            Ok(()) => {
                return Ok(Plan {
                    path_length_m: self.path_length(&direct),
                    trajectory: direct,
                    via_home: false,
                })
            }
            Err(e) => e,
        };
        let mut via = plan_joint_move(from, &self.home, &self.limits);
        via.append(&plan_joint_move(&self.home, to, &self.limits));
        match self.check_path(&before, &via) {
            Ok(()) => Ok(Plan {
                path_length_m: self.path_length(&via),
                trajectory: via,
                via_home: true,
            }),
            Err(_) => Err(direct_err),
        }
    }
}
