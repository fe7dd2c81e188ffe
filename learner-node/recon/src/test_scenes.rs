//! Small synthetic scenes the backends' tests fit (test builds only).

use geometry::look_at;
use nalgebra::Point3;
use protocol::CameraIntrinsics;

use super::View;

/// `n` views of the plane z = 0 painted by `paint` (world point → colour),
/// from cameras 0.3 m up on a circle of 0.25 m, `step` radians apart,
/// looking at the origin.
fn plane_views(
    n: usize,
    k: CameraIntrinsics,
    step: f64,
    paint: impl Fn(Point3<f64>) -> [u8; 3],
) -> Vec<View> {
    let (w, h) = (k.width as usize, k.height as usize);
    (0..n)
        .map(|i| {
            let a = i as f64 * step;
            let pose = look_at(
                Point3::new(0.25 * a.cos(), 0.25 * a.sin(), 0.3),
                Point3::origin(),
            );
            let mut rgb = vec![0u8; w * h * 3];
            for v in 0..h {
                for u in 0..w {
                    let (o, d) = k.ray(&pose, u as f64 + 0.5, v as f64 + 0.5);
                    let c = paint(o + d * (-o.z / d.z));
                    rgb[(v * w + u) * 3..(v * w + u) * 3 + 3].copy_from_slice(&c);
                }
            }
            View {
                rgb,
                mask: None,
                world_from_camera: pose,
                intrinsics: k,
            }
        })
        .collect()
}

/// A red/blue checker of 3 cm squares, 48×36 views 0.6 rad apart.
pub fn checker_views(n: usize) -> Vec<View> {
    let k = CameraIntrinsics {
        width: 48,
        height: 36,
        fx: 46.0,
        fy: 46.0,
        cx: 24.0,
        cy: 18.0,
    };
    plane_views(n, k, 0.6, |p| {
        let on = ((p.x / 0.03).floor() as i64 + (p.y / 0.03).floor() as i64).rem_euclid(2) == 0;
        if on {
            [200, 40, 40]
        } else {
            [40, 40, 200]
        }
    })
}

/// A smooth colour texture (periods of 4–8 cm), 64×48 views 0.45 rad apart.
pub fn textured_plane_views(n: usize) -> Vec<View> {
    let k = CameraIntrinsics {
        width: 64,
        height: 48,
        fx: 60.0,
        fy: 60.0,
        cx: 32.0,
        cy: 24.0,
    };
    let tau = std::f64::consts::TAU;
    plane_views(n, k, 0.45, |p| {
        [
            0.5 + 0.3 * (tau * p.x / 0.06).sin() * (tau * p.y / 0.08).cos(),
            0.5 + 0.3 * (tau * (p.x + p.y) / 0.05).sin(),
            0.5 + 0.3 * (tau * p.y / 0.04).cos(),
        ]
        .map(|c| (c * 255.0).round() as u8)
    })
}
