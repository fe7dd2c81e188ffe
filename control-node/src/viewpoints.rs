//! Candidate camera poses on a spherical cap around the tiles, each looking
//! at the target, in the camera's optical frame (z forward, x right, y down).

use nalgebra::{Isometry3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use protocol::Pose;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::config::ViewpointSection;
use crate::motion::Robot;
use crate::scene::Scene;
use protocol::ControlError;

/// `world_from_camera` of a camera at `eye` looking at `target`, optical axes.
pub fn look_at(eye: Point3<f64>, target: Point3<f64>) -> Isometry3<f64> {
    let z = (target - eye).normalize();
    // Right = forward × up; if looking straight down, use +x of base_link as "up".
    let up = if z.cross(&Vector3::z()).norm() < 1e-6 {
        Vector3::x()
    } else {
        Vector3::z()
    };
    let x = z.cross(&up).normalize();
    let y = z.cross(&x);
    let rot = Rotation3::from_basis_unchecked(&[x, y, z]);
    Isometry3::from_parts(
        Translation3::from(eye.coords),
        UnitQuaternion::from_rotation_matrix(&rot),
    )
}

/// An eye position on the cap: `distance` from `target`, at azimuth/elevation in degrees.
pub fn cap_point(
    target: Point3<f64>,
    distance: f64,
    azimuth_deg: f64,
    elevation_deg: f64,
) -> Point3<f64> {
    let (az, el) = (azimuth_deg.to_radians(), elevation_deg.to_radians());
    // Cameras sit on the far side of the target as seen from the base (x beyond
    // the tiles looking back would face the arm): azimuth 0 = camera towards -x of the target.
    target + Vector3::new(-el.cos() * az.cos(), -el.cos() * az.sin(), el.sin()) * distance
}

/// Converts to the wire type (quaternion x, y, z, w).
pub fn to_pose(iso: &Isometry3<f64>) -> Pose {
    let q = iso.rotation.quaternion();
    Pose {
        translation: [iso.translation.x, iso.translation.y, iso.translation.z],
        rotation_xyzw: [q.i, q.j, q.k, q.w],
    }
}

/// Converts from the wire type.
pub fn from_pose(p: &Pose) -> Isometry3<f64> {
    let [x, y, z, w] = p.rotation_xyzw;
    Isometry3::from_parts(
        Translation3::new(p.translation[0], p.translation[1], p.translation[2]),
        UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z)),
    )
}

/// `count` camera poses spread over the cap: stratified in azimuth and
/// elevation (a jittered golden-angle spiral), distances drawn in range.
pub fn sample_cap(
    cfg: &ViewpointSection,
    target: Point3<f64>,
    count: u32,
    seed: u64,
) -> Vec<Isometry3<f64>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let golden = 0.5 * (3.0 - 5f64.sqrt());
    (0..count)
        .map(|i| {
            let u = (i as f64 + rng.random_range(0.2..0.8)) / count as f64;
            let v = (i as f64 * golden + rng.random_range(-0.05..0.05)).rem_euclid(1.0);
            let el = cfg.elevation_deg[0] + u * (cfg.elevation_deg[1] - cfg.elevation_deg[0]);
            let az = cfg.azimuth_deg[0] + v * (cfg.azimuth_deg[1] - cfg.azimuth_deg[0]);
            let d = rng.random_range(cfg.distance_m[0]..=cfg.distance_m[1]);
            look_at(cap_point(target, d, az, el), target)
        })
        .collect()
}

/// Why candidates were dropped.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize)]
pub struct Rejections {
    /// No IK solution at all.
    pub unreachable: u32,
    /// Every IK branch leaves the joint limits or the workspace.
    pub out_of_limits: u32,
    /// Every branch collides, or no collision-free path from home exists.
    pub collision: u32,
}

impl Rejections {
    /// All drops.
    pub fn total(&self) -> u32 {
        self.unreachable + self.out_of_limits + self.collision
    }
    fn count(&mut self, e: &ControlError) {
        match e {
            ControlError::Unreachable { .. } => self.unreachable += 1,
            ControlError::OutOfLimits { .. } => self.out_of_limits += 1,
            _ => self.collision += 1,
        }
    }
}

/// A viewpoint that passed every check, with the joints that reach it.
#[derive(Debug, Clone)]
pub struct Reachable {
    /// Camera pose (achieved: FK of `joints`).
    pub world_from_camera: Isometry3<f64>,
    /// The IK branch chosen (nearest home).
    pub joints: Vec<f64>,
}

/// The action set, the held-out evaluation set and the A×A path costs.
#[derive(Debug, Clone)]
pub struct ViewpointSet {
    /// Candidates, index = viewpoint id.
    pub candidates: Vec<Reachable>,
    /// Evaluation viewpoints (ids from `EVALUATION_ID_BASE`).
    pub evaluation: Vec<Reachable>,
    /// Row-major A×A end-effector path length of the planned move i → j, metres.
    pub path_cost_m: Vec<f64>,
    /// Candidates dropped and why.
    pub rejected: Rejections,
    /// The look-at target.
    pub target: Point3<f64>,
}

fn reach(robot: &Robot, id: u32, pose: &Isometry3<f64>) -> Result<Reachable, ControlError> {
    let joints = robot.solve(id, pose, &robot.home)?;
    robot.plan(&robot.home, &joints)?;
    Ok(Reachable {
        world_from_camera: robot.camera_pose(&joints),
        joints,
    })
}

impl ViewpointSet {
    /// Samples, checks and costs the viewpoints of `cfg` for `robot` in `scene`.
    pub fn build(robot: &Robot, scene: &Scene, cfg: &ViewpointSection) -> Self {
        let target = cfg.look_at.map(Point3::from).unwrap_or(scene.center);
        let mut rejected = Rejections::default();
        let candidates: Vec<Reachable> = sample_cap(cfg, target, cfg.count, cfg.seed)
            .iter()
            .enumerate()
            .filter_map(|(i, pose)| match reach(robot, i as u32, pose) {
                Ok(r) => Some(r),
                Err(e) => {
                    tracing::debug!(candidate = i, error = %e, "candidate dropped");
                    rejected.count(&e);
                    None
                }
            })
            .collect();
        // Evaluation cameras look at the damage sites from close by, from
        // directions between those of the cap; drawn until enough pass.
        let sites = scene.damage_sites();
        let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0xe7a1_5eed);
        let mut evaluation = Vec::new();
        let mut tries = 0;
        while evaluation.len() < cfg.evaluation_count as usize && tries < 400 && !sites.is_empty() {
            let site = sites[tries % sites.len()];
            tries += 1;
            let d = rng.random_range(cfg.evaluation_distance_m[0]..=cfg.evaluation_distance_m[1]);
            let el =
                rng.random_range(cfg.elevation_deg[0].max(50.0)..=cfg.elevation_deg[1].max(55.0));
            let az = rng.random_range(cfg.azimuth_deg[0]..=cfg.azimuth_deg[1]);
            let pose = look_at(cap_point(site, d, az, el), site);
            if let Ok(r) = reach(robot, u32::MAX, &pose) {
                evaluation.push(r);
            }
        }
        let a = candidates.len();
        let path_cost_m: Vec<f64> = (0..a * a)
            .map(|k| {
                let (i, j) = (k / a, k % a);
                if i == j {
                    return 0.0;
                }
                robot
                    .plan(&candidates[i].joints, &candidates[j].joints)
                    .map(|p| p.path_length_m)
                    .unwrap_or(f64::INFINITY)
            })
            .collect();
        Self {
            candidates,
            evaluation,
            path_cost_m,
            rejected,
            target,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn look_at_uses_optical_axes() {
        // Camera at the origin looking along +x of base_link: right is -y, down is -z.
        let iso = look_at(Point3::origin(), Point3::new(1.0, 0.0, 0.0));
        let r = iso.rotation.to_rotation_matrix();
        assert!((r * Vector3::z() - Vector3::x()).norm() < 1e-12);
        assert!((r * Vector3::x() + Vector3::y()).norm() < 1e-12);
        assert!((r * Vector3::y() + Vector3::z()).norm() < 1e-12);
    }

    #[test]
    fn cap_samples_respect_ranges_and_look_at_target() {
        let cfg = ViewpointSection::default();
        let target = Point3::new(0.3, 0.0, 0.02);
        for iso in sample_cap(&cfg, target, 64, 3) {
            let eye = Point3::from(iso.translation.vector);
            let d = (eye - target).norm();
            assert!(
                d >= cfg.distance_m[0] - 1e-9 && d <= cfg.distance_m[1] + 1e-9,
                "distance {d}"
            );
            let el = ((eye.z - target.z) / d).asin().to_degrees();
            assert!(
                el >= cfg.elevation_deg[0] - 1e-6 && el <= cfg.elevation_deg[1] + 1e-6,
                "elevation {el}"
            );
            let forward = iso.rotation * Vector3::z();
            assert!((forward - (target - eye).normalize()).norm() < 1e-9);
            let back = from_pose(&to_pose(&iso));
            assert!((back.translation.vector - iso.translation.vector).norm() < 1e-12);
            assert!(back.rotation.angle_to(&iso.rotation) < 1e-9);
        }
    }
}
