//! Kinematics of the arm from its URDF: forward kinematics over the parsed
//! chain, and the closed-form inverse kinematics of the UR family (all eight
//! branches) with the parameters read from the same chain.

use std::f64::consts::{PI, TAU};
use std::path::Path;

use nalgebra::{Isometry3, Matrix4, Translation3, Unit, UnitQuaternion, Vector3, Vector4};

/// What can go wrong building a chain.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum KinematicsError {
    /// The URDF did not parse.
    #[error("malformed URDF {origin}: {reason}")]
    Malformed { origin: String, reason: String },
    /// No chain of joints connects the two links.
    #[error("URDF {origin}: no joint chain from '{base}' to '{tip}' ({reason})")]
    NoChain {
        origin: String,
        base: String,
        tip: String,
        reason: String,
    },
    /// The chain is not a UR arm, so the closed-form IK does not apply.
    #[error("URDF {origin}: joint '{joint}' does not fit the UR kinematic structure: {reason}")]
    NotUr {
        origin: String,
        joint: String,
        reason: String,
    },
}

/// A moving joint of the chain, with its limits.
#[derive(Debug, Clone, PartialEq)]
pub struct JointSpec {
    /// URDF joint name.
    pub name: String,
    /// Child link name.
    pub link: String,
    /// Position limits, radians.
    pub lower: f64,
    pub upper: f64,
    /// Velocity limit, radians per second.
    pub max_velocity: f64,
}

#[derive(Debug, Clone)]
enum Element {
    Fixed {
        origin: Isometry3<f64>,
    },
    Revolute {
        origin: Isometry3<f64>,
        axis: Unit<Vector3<f64>>,
        index: usize,
    },
}

/// The serial chain from a base link to a tip link.
#[derive(Debug, Clone)]
pub struct Chain {
    elements: Vec<Element>,
    joints: Vec<JointSpec>,
    /// Base and tip link names.
    pub base: String,
    pub tip: String,
}

fn pose_of(p: &urdf_rs::Pose) -> Isometry3<f64> {
    let [r, pi, y] = p.rpy.0;
    Isometry3::from_parts(
        Translation3::new(p.xyz.0[0], p.xyz.0[1], p.xyz.0[2]),
        UnitQuaternion::from_euler_angles(r, pi, y),
    )
}

impl Chain {
    /// Reads `path` and extracts the chain `base` → `tip`.
    pub fn from_urdf_file(path: &Path, base: &str, tip: &str) -> Result<Self, KinematicsError> {
        let text = std::fs::read_to_string(path).map_err(|e| KinematicsError::Malformed {
            origin: path.display().to_string(),
            reason: e.to_string(),
        })?;
        Self::from_urdf_str(&text, &path.display().to_string(), base, tip)
    }

    /// The UR3e shipped with the control node.
    pub fn ur3e() -> Self {
        Self::from_urdf_str(
            include_str!("../assets/ur3e.urdf"),
            "assets/ur3e.urdf",
            "base_link",
            "tool0",
        )
        .expect("the shipped URDF is valid")
    }

    /// Parses URDF text (`origin` names it in errors) and extracts `base` → `tip`.
    pub fn from_urdf_str(
        text: &str,
        origin: &str,
        base: &str,
        tip: &str,
    ) -> Result<Self, KinematicsError> {
        let robot = urdf_rs::read_from_string(text).map_err(|e| KinematicsError::Malformed {
            origin: origin.into(),
            reason: e.to_string(),
        })?;
        let no_chain = |reason: String| KinematicsError::NoChain {
            origin: origin.into(),
            base: base.into(),
            tip: tip.into(),
            reason,
        };
        // Walk from the tip up to the base through each link's parent joint.
        let mut path = Vec::new();
        let mut link = tip.to_string();
        while link != base {
            let joint = robot
                .joints
                .iter()
                .find(|j| j.child.link == link)
                .ok_or_else(|| no_chain(format!("link '{link}' has no parent joint")))?;
            if path.len() > robot.joints.len() {
                return Err(no_chain("the joints form a loop".into()));
            }
            path.push(joint);
            link = joint.parent.link.clone();
        }
        path.reverse();
        let mut elements = Vec::new();
        let mut joints = Vec::new();
        for j in path {
            let origin_iso = pose_of(&j.origin);
            match j.joint_type {
                urdf_rs::JointType::Fixed => elements.push(Element::Fixed { origin: origin_iso }),
                urdf_rs::JointType::Revolute | urdf_rs::JointType::Continuous => {
                    let axis = Vector3::from(j.axis.xyz.0);
                    if axis.norm() < 1e-9 {
                        return Err(KinematicsError::Malformed { origin: origin.into(), reason: format!("joint '{}' has a zero axis", j.name) });
                    }
                    let (lower, upper) = if j.joint_type == urdf_rs::JointType::Continuous {
                        (-TAU, TAU)
                    } else {
                        (j.limit.lower, j.limit.upper)
                    };
                    if !(lower < upper) || !(j.limit.velocity > 0.0) {
                        return Err(KinematicsError::Malformed {
                            origin: origin.into(),
                            reason: format!("joint '{}' needs limit lower < upper and velocity > 0", j.name),
                        });
                    }
                    elements.push(Element::Revolute { origin: origin_iso, axis: Unit::new_normalize(axis), index: joints.len() });
                    joints.push(JointSpec { name: j.name.clone(), link: j.child.link.clone(), lower, upper, max_velocity: j.limit.velocity });
                }
                ref other => {
                    return Err(KinematicsError::Malformed {
                        origin: origin.into(),
                        reason: format!("joint '{}' is {other:?}; only revolute, continuous and fixed joints are supported", j.name),
                    })
                }
            }
        }
        Ok(Self {
            elements,
            joints,
            base: base.into(),
            tip: tip.into(),
        })
    }

    /// The moving joints in chain order.
    pub fn joints(&self) -> &[JointSpec] {
        &self.joints
    }

    /// `base_from_tip` for joint positions `q`.
    pub fn fk(&self, q: &[f64]) -> Isometry3<f64> {
        let mut t = Isometry3::identity();
        for e in &self.elements {
            match e {
                Element::Fixed { origin } => t *= origin,
                Element::Revolute {
                    origin,
                    axis,
                    index,
                } => t = t * origin * UnitQuaternion::from_axis_angle(axis, q[*index]),
            }
        }
        t
    }

    /// `base_from_link` of every moving joint's child link, then of the tip.
    pub fn link_frames(&self, q: &[f64]) -> Vec<Isometry3<f64>> {
        let mut t = Isometry3::identity();
        let mut out = Vec::with_capacity(self.joints.len() + 1);
        for e in &self.elements {
            match e {
                Element::Fixed { origin } => t *= origin,
                Element::Revolute {
                    origin,
                    axis,
                    index,
                } => {
                    t = t * origin * UnitQuaternion::from_axis_angle(axis, q[*index]);
                    out.push(t);
                }
            }
        }
        out.push(t);
        out
    }

    fn fixed_before_first_joint(&self) -> Isometry3<f64> {
        let mut t = Isometry3::identity();
        for e in &self.elements {
            match e {
                Element::Fixed { origin } => t *= origin,
                Element::Revolute { .. } => break,
            }
        }
        t
    }

    fn fixed_after_last_joint(&self) -> Isometry3<f64> {
        let mut t = Isometry3::identity();
        for e in self.elements.iter().rev() {
            match e {
                Element::Fixed { origin } => t = origin * t,
                Element::Revolute { .. } => break,
            }
        }
        t
    }

    fn revolute_origins(&self) -> Vec<(Isometry3<f64>, Vector3<f64>)> {
        self.elements
            .iter()
            .filter_map(|e| match e {
                Element::Revolute { origin, axis, .. } => Some((*origin, axis.into_inner())),
                _ => None,
            })
            .collect()
    }
}

/// Closed-form inverse kinematics of a UR arm (Hawkins' derivation over the
/// standard DH model), all eight branches.
#[derive(Debug, Clone)]
pub struct UrIk {
    d1: f64,
    a2: f64,
    a3: f64,
    d4: f64,
    d5: f64,
    d6: f64,
    base_from_dh: Isometry3<f64>,
    dh6_from_tip: Isometry3<f64>,
    lower: [f64; 6],
    upper: [f64; 6],
}

const ALPHA: [f64; 6] = [PI / 2.0, 0.0, 0.0, PI / 2.0, -PI / 2.0, 0.0];

fn dh(theta: f64, d: f64, a: f64, alpha: f64) -> Matrix4<f64> {
    let (st, ct) = theta.sin_cos();
    let (sa, ca) = alpha.sin_cos();
    Matrix4::new(
        ct,
        -st * ca,
        st * sa,
        a * ct,
        st,
        ct * ca,
        -ct * sa,
        a * st,
        0.0,
        sa,
        ca,
        d,
        0.0,
        0.0,
        0.0,
        1.0,
    )
}

fn inv(m: &Matrix4<f64>) -> Matrix4<f64> {
    // Rigid transforms: R^T, -R^T t.
    let r = m.fixed_view::<3, 3>(0, 0).transpose();
    let t = -(r * m.fixed_view::<3, 1>(0, 3));
    let mut out = Matrix4::identity();
    out.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
    out.fixed_view_mut::<3, 1>(0, 3).copy_from(&t);
    out
}

/// Wraps to (-π, π].
pub fn wrap(a: f64) -> f64 {
    let w = (a + PI).rem_euclid(TAU) - PI;
    if w <= -PI {
        w + TAU
    } else {
        w
    }
}

impl UrIk {
    /// Reads the UR parameters off `chain`, failing where it is not UR-shaped.
    pub fn from_chain(chain: &Chain, origin: &str) -> Result<Self, KinematicsError> {
        let revs = chain.revolute_origins();
        let not_ur = |i: usize, reason: &str| KinematicsError::NotUr {
            origin: origin.into(),
            joint: chain
                .joints
                .get(i)
                .map(|j| j.name.clone())
                .unwrap_or_default(),
            reason: reason.into(),
        };
        if revs.len() != 6 {
            return Err(not_ur(
                0,
                &format!(
                    "a UR arm has 6 revolute joints, this chain has {}",
                    revs.len()
                ),
            ));
        }
        let near = |a: f64, b: f64| (a - b).abs() < 1e-6;
        for (i, (_, axis)) in revs.iter().enumerate() {
            if (axis - Vector3::z()).norm() > 1e-9 {
                return Err(not_ur(i, "every joint must turn about its own z axis"));
            }
        }
        let t = |i: usize| revs[i].0.translation.vector;
        let expected_rot = [0.0, PI / 2.0, 0.0, 0.0, PI / 2.0, -PI / 2.0];
        for (i, &alpha) in expected_rot.iter().enumerate() {
            let want = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), alpha);
            if revs[i].0.rotation.angle_to(&want) > 1e-6 {
                return Err(not_ur(
                    i,
                    &format!("joint origin must be rotated {alpha:.4} rad about x"),
                ));
            }
        }
        let (d1, a2, a3, d4, d5, d6) = (t(0).z, t(2).x, t(3).x, t(3).z, -t(4).y, t(5).y);
        if !(near(t(0).x, 0.0)
            && near(t(0).y, 0.0)
            && t(1).norm() < 1e-6
            && near(t(2).y, 0.0)
            && near(t(2).z, 0.0)
            && near(t(3).y, 0.0))
        {
            return Err(not_ur(
                1,
                "joint offsets do not match the UR layout (d1, a2, a3, d4, d5, d6 only)",
            ));
        }
        if !(near(t(4).x, 0.0) && near(t(4).z, 0.0) && near(t(5).x, 0.0) && near(t(5).z, 0.0)) {
            return Err(not_ur(4, "wrist offsets do not match the UR layout"));
        }
        let mut lower = [0.0; 6];
        let mut upper = [0.0; 6];
        for (i, j) in chain.joints.iter().enumerate() {
            lower[i] = j.lower;
            upper[i] = j.upper;
        }
        Ok(Self {
            d1,
            a2,
            a3,
            d4,
            d5,
            d6,
            base_from_dh: chain.fixed_before_first_joint(),
            dh6_from_tip: chain.fixed_after_last_joint(),
            lower,
            upper,
        })
    }

    /// Furthest the wrist centre gets from the shoulder, metres.
    pub fn reach(&self) -> f64 {
        (self.a2.abs() + self.a3.abs()).hypot(self.d4) + self.d5.abs()
    }
    /// Shoulder-to-wrist lateral offset (radius of the unreachable cylinder), metres.
    pub fn d4(&self) -> f64 {
        self.d4
    }
    /// Wrist-3-to-flange distance, metres.
    pub fn d6(&self) -> f64 {
        self.d6
    }

    fn d(&self) -> [f64; 6] {
        [self.d1, 0.0, 0.0, self.d4, self.d5, self.d6]
    }
    fn a(&self) -> [f64; 6] {
        [0.0, self.a2, self.a3, 0.0, 0.0, 0.0]
    }

    /// Every joint solution (each angle in (-π, π]) that puts the tip at
    /// `base_from_tip`; `q6_hint` is used for θ6 when the wrist is singular.
    pub fn solve(&self, base_from_tip: &Isometry3<f64>, q6_hint: f64) -> Vec<[f64; 6]> {
        let t06 = (self.base_from_dh.inverse() * base_from_tip * self.dh6_from_tip.inverse())
            .to_homogeneous();
        let (d, a) = (self.d(), self.a());
        let mut out = Vec::with_capacity(8);
        let p05 = t06 * Vector4::new(0.0, 0.0, -self.d6, 1.0);
        let r = p05.x.hypot(p05.y);
        if r < self.d4.abs() {
            return out;
        }
        let psi = p05.y.atan2(p05.x);
        let phi = (self.d4 / r).clamp(-1.0, 1.0).acos();
        let t60 = inv(&t06);
        for s1 in [1.0, -1.0] {
            let th1 = psi + s1 * phi + PI / 2.0;
            let (s, c) = th1.sin_cos();
            let arg5 = (t06[(0, 3)] * s - t06[(1, 3)] * c - self.d4) / self.d6;
            if arg5.abs() > 1.0 + 1e-9 {
                continue;
            }
            for s5 in [1.0, -1.0] {
                let th5 = s5 * arg5.clamp(-1.0, 1.0).acos();
                let s5v = th5.sin();
                let th6 = if s5v.abs() < 1e-10 {
                    q6_hint
                } else {
                    ((-t60[(1, 0)] * s + t60[(1, 1)] * c) / s5v)
                        .atan2((t60[(0, 0)] * s - t60[(0, 1)] * c) / s5v)
                };
                let t01 = dh(th1, d[0], a[0], ALPHA[0]);
                let t45 = dh(th5, d[4], a[4], ALPHA[4]);
                let t56 = dh(th6, d[5], a[5], ALPHA[5]);
                let t14 = inv(&t01) * t06 * inv(&(t45 * t56));
                let p13v =
                    t14 * Vector4::new(0.0, -self.d4, 0.0, 1.0) - Vector4::new(0.0, 0.0, 0.0, 1.0);
                let p13 = Vector3::new(p13v.x, p13v.y, p13v.z);
                let n = p13.norm();
                let arg3 =
                    (n * n - self.a2 * self.a2 - self.a3 * self.a3) / (2.0 * self.a2 * self.a3);
                if arg3.abs() > 1.0 + 1e-9 {
                    continue;
                }
                for s3 in [1.0, -1.0] {
                    let th3 = s3 * arg3.clamp(-1.0, 1.0).acos();
                    let th2 =
                        -p13.y.atan2(-p13.x) + (self.a3 * th3.sin() / n).clamp(-1.0, 1.0).asin();
                    let t12 = dh(th2, d[1], a[1], ALPHA[1]);
                    let t23 = dh(th3, d[2], a[2], ALPHA[2]);
                    let t34 = inv(&(t12 * t23)) * t14;
                    let th4 = t34[(1, 0)].atan2(t34[(0, 0)]);
                    out.push([
                        wrap(th1),
                        wrap(th2),
                        wrap(th3),
                        wrap(th4),
                        wrap(th5),
                        wrap(th6),
                    ]);
                }
            }
        }
        out
    }

    /// The solution nearest `current` (largest single-joint move smallest,
    /// then the sum), each angle shifted by ±2π where that is nearer and
    /// within the limits. `None` when no branch fits the limits.
    pub fn nearest(&self, base_from_tip: &Isometry3<f64>, current: &[f64]) -> Option<[f64; 6]> {
        let mut best: Option<([f64; 6], f64)> = None;
        for sol in self.solve(base_from_tip, current[5]) {
            let mut q = [0.0; 6];
            let mut ok = true;
            for i in 0..6 {
                let cands = [sol[i] - TAU, sol[i], sol[i] + TAU];
                match cands
                    .iter()
                    .filter(|&&c| c >= self.lower[i] && c <= self.upper[i])
                    .min_by(|x, y| (*x - current[i]).abs().total_cmp(&(*y - current[i]).abs()))
                {
                    Some(&c) => q[i] = c,
                    None => ok = false,
                }
            }
            if !ok {
                continue;
            }
            let diffs: Vec<f64> = (0..6).map(|i| (q[i] - current[i]).abs()).collect();
            let cost = diffs.iter().cloned().fold(0.0, f64::max) * 10.0 + diffs.iter().sum::<f64>();
            if best.as_ref().is_none_or(|(_, c)| cost < *c) {
                best = Some((q, cost));
            }
        }
        best.map(|(q, _)| q)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn chain_has_the_six_ur3e_joints_with_manual_limits() {
        let c = Chain::ur3e();
        let names: Vec<_> = c.joints().iter().map(|j| j.name.as_str()).collect();
        assert_eq!(
            names,
            [
                "shoulder_pan_joint",
                "shoulder_lift_joint",
                "elbow_joint",
                "wrist_1_joint",
                "wrist_2_joint",
                "wrist_3_joint"
            ]
        );
        assert!(
            (c.joints()[2].upper - PI).abs() < 1e-12 && (c.joints()[0].upper - TAU).abs() < 1e-12
        );
        assert!(
            (c.joints()[0].max_velocity - PI).abs() < 1e-12
                && (c.joints()[5].max_velocity - TAU).abs() < 1e-12
        );
    }

    #[test]
    fn zero_pose_matches_the_published_geometry() {
        // All joints at 0: arm stretched along -x of the DH base, i.e. +x of base_link
        // (base_link_inertia is turned by π).
        let t = Chain::ur3e().fk(&[0.0; 6]);
        let p = t.translation.vector;
        let (a2, a3, d1, d4, d5, d6) = (-0.24355, -0.2132, 0.15185, 0.13105, 0.08535, 0.0921);
        let expect = Vector3::new(-(a2 + a3), d4 + d6, d1 - d5);
        assert!(
            (p - Vector3::new(expect.x, expect.y, expect.z)).norm() < 1e-9,
            "{p:?} vs {expect:?}"
        );
    }

    #[test]
    fn ik_inverts_fk_on_thousands_of_random_configurations() {
        let chain = Chain::ur3e();
        let ik = UrIk::from_chain(&chain, "ur3e").unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(42);
        let mut found_exact = 0;
        let n = 5000;
        for _ in 0..n {
            let q: Vec<f64> = (0..6)
                .map(|i| rng.random_range(chain.joints()[i].lower..chain.joints()[i].upper))
                .collect();
            let target = chain.fk(&q);
            let sols = ik.solve(&target, q[5]);
            assert!(!sols.is_empty(), "no IK solution for reachable q={q:?}");
            for s in &sols {
                let t = chain.fk(s);
                let dp = (t.translation.vector - target.translation.vector).norm();
                let dr = t.rotation.angle_to(&target.rotation);
                assert!(
                    dp < 1e-7 && dr < 1e-7,
                    "solution {s:?} of q={q:?} misses by {dp} m, {dr} rad"
                );
            }
            if sols
                .iter()
                .any(|s| (0..6).all(|i| wrap(s[i] - q[i]).abs() < 1e-6))
            {
                found_exact += 1;
            }
        }
        // The original configuration is among the branches (except at singularities).
        assert!(
            found_exact as f64 >= 0.99 * n as f64,
            "{found_exact} of {n}"
        );
    }

    #[test]
    fn nearest_solution_is_the_current_one_for_small_moves() {
        let chain = Chain::ur3e();
        let ik = UrIk::from_chain(&chain, "ur3e").unwrap();
        let q = [0.3, -1.2, 1.4, -1.7, -1.5, 0.2];
        let mut q2 = q;
        q2[0] += 0.01;
        q2[4] += 0.02;
        let sol = ik.nearest(&chain.fk(&q2), &q).unwrap();
        for i in 0..6 {
            assert!(
                (sol[i] - q2[i]).abs() < 1e-6,
                "joint {i}: {} vs {}",
                sol[i],
                q2[i]
            );
        }
    }

    #[test]
    fn malformed_urdf_names_the_file() {
        let e = Chain::from_urdf_str(
            "<robot name='x'><joint name='j'",
            "broken.urdf",
            "base_link",
            "tool0",
        )
        .unwrap_err();
        assert!(e.to_string().contains("broken.urdf"), "{e}");
        let e = Chain::from_urdf_str(
            "<robot name='x'><link name='base_link'/></robot>",
            "empty.urdf",
            "base_link",
            "tool0",
        )
        .unwrap_err();
        assert!(
            e.to_string().contains("empty.urdf") && e.to_string().contains("tool0"),
            "{e}"
        );
    }
}
