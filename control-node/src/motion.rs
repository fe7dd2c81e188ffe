//! The arm as the control node plans for it: IK from camera poses, collision-
//! checked joint-space plans, path lengths of the end effector.

use nalgebra::{Isometry3, Point3};
use protocol::ControlError;

use crate::collision::{arm_capsules, CollisionModel, Workspace};
use crate::kinematics::{Chain, UrIk};
use crate::planner::{plan_joint_move, polyline_length, JointLimits, JointTrajectory};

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
}

impl Robot {
    /// Assembles the robot; fails when `home` itself is not a valid configuration.
    pub fn new(
        chain: Chain,
        tool0_from_camera: Isometry3<f64>,
        max_acceleration: f64,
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
        };
        let a3 = {
            let f = chain.link_frames(&[0.0; 6]);
            // a3 is the forearm length: distance wrist_1 origin to elbow along the forearm's x.
            (f[2].inverse() * Point3::from(f[3].translation.vector)).x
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
        };
        if let Err(e) = robot.check_configuration(&robot.home) {
            anyhow::bail!("the home pose (config key arm.home_deg) is not valid: {e}");
        }
        Ok(robot)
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

    fn check_path(&self, t: &JointTrajectory) -> Result<(), ControlError> {
        // Every other 10 ms sample: links move < 1 cm between checks at UR3e speeds.
        for (k, q) in t
            .positions
            .iter()
            .enumerate()
            .step_by(2)
            .chain(t.positions.iter().enumerate().next_back())
        {
            if let Err(e) = self.check_configuration(q) {
                return Err(match e {
                    ControlError::Collision { link, reason } => ControlError::Collision {
                        link,
                        reason: format!("{reason} at {:.2} s of the planned move", t.times[k]),
                    },
                    other => other,
                });
            }
        }
        Ok(())
    }

    /// End-effector path length along a trajectory, metres.
    pub fn path_length(&self, t: &JointTrajectory) -> f64 {
        polyline_length(
            t.positions
                .iter()
                .map(|q| self.chain.fk(q).translation.vector),
        )
    }

    /// A collision-free trajectory `from` → `to`: direct, or via home when the direct one collides.
    pub fn plan(&self, from: &[f64], to: &[f64]) -> Result<Plan, ControlError> {
        let direct = plan_joint_move(from, to, &self.limits);
        let direct_err = match self.check_path(&direct) {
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
        match self.check_path(&via) {
            Ok(()) => Ok(Plan {
                path_length_m: self.path_length(&via),
                trajectory: via,
                via_home: true,
            }),
            Err(_) => Err(direct_err),
        }
    }
}
