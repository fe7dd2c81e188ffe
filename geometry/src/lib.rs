//! The geometry both nodes share, in one place: rigid transforms as the wire
//! carries them ([`Pose`]) and as nalgebra computes with them, the camera
//! looking at a point in the optical frame ([`look_at`]), the one orbit
//! convention of azimuth and elevation about a target ([`orbit_eye`],
//! [`orbit_of`]), and the pinhole camera's rays and projections
//! ([`CameraIntrinsics`]).
//!
//! Frames follow REP 103/105: `base_link` is the world (metres, x forward,
//! y left, z up); a camera's pose is `world_from_camera` in its optical
//! frame (z forward, x right, y down); quaternions are in ROS order x, y, z,
//! w. Pixel coordinates put the image's corner at (0, 0), so the centre of
//! pixel (i, j) is (i + 0.5, j + 0.5).
//!
//! It imports no PrefView crate: `protocol` carries [`Pose`] and
//! [`CameraIntrinsics`] in its messages, and both nodes compute with the
//! functions here instead of keeping copies. Small functions are
//! `#[inline]`, so the hot loops of the ray tracer and the reconstruction
//! inline them at their own crate's optimisation level.

use nalgebra::{
    Isometry3, Matrix3, Point3, Quaternion, Rotation3, Translation3, UnitQuaternion, Vector3,
};
use serde::{Deserialize, Serialize};

/// A rigid transform `a_from_b`: `point_in_a = rotation * point_in_b + translation`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    /// Translation in metres.
    pub translation: [f64; 3],
    /// Unit quaternion, ROS order x, y, z, w.
    pub rotation_xyzw: [f64; 4],
}

/// Why a [`Pose`] is not a rigid transform.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PoseError {
    /// A translation or rotation component is NaN or infinite.
    #[error("non-finite values")]
    NonFinite,
    /// The rotation quaternion is not of unit length (within 1e-3).
    #[error("rotation quaternion has norm {0:.4}, not 1")]
    NotUnit(f64),
}

impl Pose {
    /// The identity transform.
    pub const IDENTITY: Pose = Pose {
        translation: [0.0; 3],
        rotation_xyzw: [0.0, 0.0, 0.0, 1.0],
    };

    /// Euclidean distance between the two translations, in metres.
    pub fn distance_to(&self, other: &Pose) -> f64 {
        let d: f64 = (0..3)
            .map(|i| (self.translation[i] - other.translation[i]).powi(2))
            .sum();
        d.sqrt()
    }

    /// The pose of an isometry.
    pub fn from_isometry(iso: &Isometry3<f64>) -> Pose {
        let q = iso.rotation.quaternion();
        Pose {
            translation: [iso.translation.x, iso.translation.y, iso.translation.z],
            rotation_xyzw: [q.i, q.j, q.k, q.w],
        }
    }

    /// The isometry of this pose, refusing non-finite values and a rotation
    /// quaternion whose norm is off 1 by more than 1e-3 (it is normalised
    /// within that).
    pub fn to_isometry(&self) -> Result<Isometry3<f64>, PoseError> {
        if !self
            .translation
            .iter()
            .chain(&self.rotation_xyzw)
            .all(|v| v.is_finite())
        {
            return Err(PoseError::NonFinite);
        }
        let [x, y, z, w] = self.rotation_xyzw;
        let norm = (x * x + y * y + z * z + w * w).sqrt();
        if (norm - 1.0).abs() > 1e-3 {
            return Err(PoseError::NotUnit(norm));
        }
        Ok(Isometry3::from_parts(
            Translation3::new(
                self.translation[0],
                self.translation[1],
                self.translation[2],
            ),
            UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z)),
        ))
    }
}

/// `world_from_camera` of a camera at `eye` looking at `target`, in the
/// optical frame: z towards the target, x right and y down with
/// `base_link`'s z up (its x, when looking straight up or down).
#[inline]
pub fn look_at(eye: Point3<f64>, target: Point3<f64>) -> Isometry3<f64> {
    let z = (target - eye).normalize();
    let up = if z.cross(&Vector3::z()).norm() < 1e-6 {
        Vector3::x()
    } else {
        Vector3::z()
    };
    let x = z.cross(&up).normalize();
    let y = z.cross(&x);
    Isometry3::from_parts(
        Translation3::from(eye.coords),
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_basis_unchecked(&[x, y, z])),
    )
}

/// The eye `distance` from `target` at `azimuth_deg` and `elevation_deg`:
/// `target + distance · (−cos el · cos az, −cos el · sin az, sin el)`.
///
/// The one orbit convention of PrefView (the cell's viewpoint shells, the
/// evaluation views and the operator's page): azimuth 0 puts the camera on
/// the target's −x side (towards the arm's base, looking along +x of
/// `base_link`, so that a camera never looks back at the arm), azimuth 90°
/// on its −y side; azimuth grows counter-clockwise seen from above;
/// elevation 90° is straight above the target.
#[inline]
pub fn orbit_eye(
    target: Point3<f64>,
    distance: f64,
    azimuth_deg: f64,
    elevation_deg: f64,
) -> Point3<f64> {
    let (az, el) = (azimuth_deg.to_radians(), elevation_deg.to_radians());
    target + Vector3::new(-el.cos() * az.cos(), -el.cos() * az.sin(), el.sin()) * distance
}

/// The orbit `(azimuth_deg, elevation_deg, distance)` of [`orbit_eye`] that
/// puts the eye at `eye` (azimuth in (−180°, 180°]).
pub fn orbit_of(target: Point3<f64>, eye: Point3<f64>) -> (f64, f64, f64) {
    let v = eye - target;
    let dist = v.norm().max(1e-12);
    (
        (-v.y).atan2(-v.x).to_degrees(),
        (v.z / dist).clamp(-1.0, 1.0).asin().to_degrees(),
        dist,
    )
}

/// The point nearest every optical axis (camera z) of `poses`, in the least
/// squares sense; `None` when the axes are all parallel (or there are none).
pub fn axes_meeting_point(poses: impl IntoIterator<Item = Isometry3<f64>>) -> Option<Point3<f64>> {
    let mut a = Matrix3::<f64>::zeros();
    let mut b = Vector3::zeros();
    for pose in poses {
        let dir = pose.rotation * Vector3::z();
        let p = Matrix3::identity() - dir * dir.transpose();
        a += p;
        b += p * pose.translation.vector;
    }
    a.try_inverse().map(|ai| Point3::from(ai * b))
}

/// Pinhole intrinsics of a colour camera (as `sensor_msgs/msg/CameraInfo` K).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CameraIntrinsics {
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
    /// Focal length along x, pixels.
    pub fx: f64,
    /// Focal length along y, pixels.
    pub fy: f64,
    /// Principal point x, pixels.
    pub cx: f64,
    /// Principal point y, pixels.
    pub cy: f64,
}

impl CameraIntrinsics {
    /// The D435i's colour stream at 640×480 as PrefView's simulated camera
    /// has it (focal length 615 px, principal point at the centre): the
    /// default of `[camera]` and the size the links are measured at.
    pub const D435I_640X480: CameraIntrinsics = CameraIntrinsics {
        width: 640,
        height: 480,
        fx: 615.0,
        fy: 615.0,
        cx: 320.0,
        cy: 240.0,
    };

    /// The direction, in the camera's optical frame, through image point
    /// (u, v), scaled to z = 1 (not unit length).
    #[inline]
    pub fn direction(&self, u: f64, v: f64) -> Vector3<f64> {
        Vector3::new((u - self.cx) / self.fx, (v - self.cy) / self.fy, 1.0)
    }

    /// Origin and unit direction, in the world, of the ray through image
    /// point (u, v) of a camera at `world_from_camera`.
    #[inline]
    pub fn ray(
        &self,
        world_from_camera: &Isometry3<f64>,
        u: f64,
        v: f64,
    ) -> (Point3<f64>, Vector3<f64>) {
        (
            Point3::from(world_from_camera.translation.vector),
            (world_from_camera.rotation * self.direction(u, v)).normalize(),
        )
    }

    /// The image point (u, v) of `p_camera`, a point in the optical frame,
    /// with its depth z; `None` behind the camera (z ≤ 0). The point may
    /// fall outside the image.
    #[inline]
    pub fn project(&self, p_camera: &Point3<f64>) -> Option<(f64, f64, f64)> {
        (p_camera.z > 0.0).then(|| {
            (
                self.fx * p_camera.x / p_camera.z + self.cx,
                self.fy * p_camera.y / p_camera.z + self.cy,
                p_camera.z,
            )
        })
    }

    /// The intrinsics of the image downsampled by `factor` (pixel corners
    /// stay at integer coordinates; a factor of 0 counts as 1).
    pub fn scaled(&self, factor: u32) -> CameraIntrinsics {
        let n = factor.max(1);
        let f = n as f64;
        CameraIntrinsics {
            width: self.width / n,
            height: self.height / n,
            fx: self.fx / f,
            fy: self.fy / f,
            cx: self.cx / f,
            cy: self.cy / f,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: Vector3<f64>, b: Vector3<f64>) -> bool {
        (a - b).norm() < 1e-9
    }

    #[test]
    fn look_at_points_the_optical_z_at_the_target_with_image_y_down() {
        let iso = look_at(Point3::origin(), Point3::new(1.0, 0.0, 0.0));
        assert!(close(iso.rotation * Vector3::z(), Vector3::x()));
        // Looking along +x with z up: image right is −y, image down is −z.
        assert!(close(iso.rotation * Vector3::x(), -Vector3::y()));
        assert!(close(iso.rotation * Vector3::y(), -Vector3::z()));
        // Straight down: a proper rotation still (x of base_link as "up").
        let down = look_at(Point3::new(0.0, 0.0, 1.0), Point3::origin());
        assert!(close(down.rotation * Vector3::z(), -Vector3::z()));
        assert!((down.rotation.to_rotation_matrix().matrix().determinant() - 1.0).abs() < 1e-9);
    }

    #[test]
    fn orbit_of_inverts_orbit_eye_and_azimuth_zero_is_on_the_minus_x_side() {
        let target = Point3::new(0.4, -0.1, 0.05);
        let eye = orbit_eye(target, 0.3, 0.0, 0.0);
        assert!(close(eye - target, Vector3::new(-0.3, 0.0, 0.0)));
        let eye = orbit_eye(target, 0.3, 90.0, 0.0);
        assert!(close(eye - target, Vector3::new(0.0, -0.3, 0.0)));
        for (az, el, d) in [(0.0, 45.0, 0.2), (-135.0, 20.0, 0.12), (170.0, 85.0, 0.3)] {
            let (a, e, r) = orbit_of(target, orbit_eye(target, d, az, el));
            assert!((a - az).abs() < 1e-9 && (e - el).abs() < 1e-9 && (r - d).abs() < 1e-12);
        }
    }

    #[test]
    fn a_pose_round_trips_and_a_bad_one_is_refused_saying_why() {
        let iso = look_at(Point3::new(0.1, 0.2, 0.3), Point3::new(0.5, 0.0, 0.0));
        let back = Pose::from_isometry(&iso).to_isometry().unwrap();
        assert!((back.translation.vector - iso.translation.vector).norm() < 1e-12);
        assert!(back.rotation.angle_to(&iso.rotation) < 1e-9);
        let mut p = Pose::IDENTITY;
        p.rotation_xyzw = [0.0, 0.0, 0.0, 2.0];
        assert_eq!(
            p.to_isometry().unwrap_err().to_string(),
            "rotation quaternion has norm 2.0000, not 1"
        );
        p.translation[1] = f64::NAN;
        assert_eq!(p.to_isometry().unwrap_err(), PoseError::NonFinite);
    }

    #[test]
    fn a_projected_point_lies_on_its_pixels_ray() {
        let k = CameraIntrinsics::D435I_640X480;
        let cam = look_at(Point3::new(-0.2, 0.1, 0.3), Point3::new(0.3, 0.0, 0.0));
        let p = Point3::new(0.35, 0.05, 0.02);
        let (u, v, z) = k.project(&(cam.inverse() * p)).expect("in front");
        let (o, d) = k.ray(&cam, u, v);
        assert!((o + d * (p - o).norm() - p).norm() < 1e-9, "{z}");
        assert!(k.project(&Point3::new(0.0, 0.0, -1.0)).is_none());
        let half = k.scaled(2);
        assert_eq!(
            (half.width, half.height, half.fx, half.cx),
            (320, 240, 307.5, 160.0)
        );
    }

    #[test]
    fn the_optical_axes_of_an_orbit_meet_at_its_target() {
        let target = Point3::new(0.45, 0.0, 0.02);
        let poses = [(0.0, 40.0), (60.0, 55.0), (-70.0, 70.0)]
            .map(|(az, el)| look_at(orbit_eye(target, 0.25, az, el), target));
        let p = axes_meeting_point(poses).expect("axes meet");
        assert!((p - target).norm() < 1e-9);
        assert!(axes_meeting_point([Isometry3::identity(); 2]).is_none());
    }
}
