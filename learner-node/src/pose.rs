//! Conversions between the wire pose and nalgebra.

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
use protocol::Pose;

/// `Pose` (quaternion x, y, z, w) to an isometry, refusing non-finite or non-unit rotations.
pub fn from_wire(p: &Pose) -> Result<Isometry3<f64>, String> {
    let [x, y, z, w] = p.rotation_xyzw;
    let norm = (x * x + y * y + z * z + w * w).sqrt();
    if !p
        .translation
        .iter()
        .chain(&p.rotation_xyzw)
        .all(|v| v.is_finite())
    {
        return Err("non-finite values".into());
    }
    if (norm - 1.0).abs() > 1e-3 {
        return Err(format!("rotation quaternion has norm {norm:.4}, not 1"));
    }
    Ok(Isometry3::from_parts(
        Translation3::new(p.translation[0], p.translation[1], p.translation[2]),
        UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z)),
    ))
}

/// An isometry to the wire pose.
pub fn to_wire(iso: &Isometry3<f64>) -> Pose {
    let q = iso.rotation.quaternion();
    Pose {
        translation: [iso.translation.x, iso.translation.y, iso.translation.z],
        rotation_xyzw: [q.i, q.j, q.k, q.w],
    }
}
