//! The classic geometric next-best-view baseline: greedily pick the viewpoint
//! that sees the most not-yet-seen surface of the look-at region.

use nalgebra::{Isometry3, Point3, Vector3};
use protocol::CameraIntrinsics;

/// Surface samples of the look-at region and which of them each viewpoint sees.
pub struct Coverage {
    /// `sees[v]` = indices of surface samples visible from viewpoint v, with weights.
    sees: Vec<Vec<(usize, f32)>>,
    samples: usize,
}

impl Coverage {
    /// Samples a `n × n` grid on the plane `z = target.z` within `half` metres of the target
    /// and tests each against each camera's frustum, weighting by the cosine of the viewing angle.
    pub fn new(
        poses: &[Isometry3<f64>],
        k: &CameraIntrinsics,
        target: Point3<f64>,
        half: f64,
        n: usize,
    ) -> Self {
        let points: Vec<Point3<f64>> = (0..n * n)
            .map(|i| {
                let (x, y) = (
                    (i % n) as f64 / (n - 1) as f64 * 2.0 - 1.0,
                    (i / n) as f64 / (n - 1) as f64 * 2.0 - 1.0,
                );
                Point3::new(target.x + x * half, target.y + y * half, target.z)
            })
            .collect();
        let sees = poses
            .iter()
            .map(|pose| {
                let inv = pose.inverse();
                points
                    .iter()
                    .enumerate()
                    .filter_map(|(i, p)| {
                        let c = inv * p;
                        if c.z <= 0.01 {
                            return None;
                        }
                        let (u, v, _) = k.project(&c)?;
                        if u < 0.0 || v < 0.0 || u >= k.width as f64 || v >= k.height as f64 {
                            return None;
                        }
                        let to_cam = (Point3::from(pose.translation.vector) - p).normalize();
                        let cos = to_cam.dot(&Vector3::z());
                        (cos > 0.1).then_some((i, cos as f32))
                    })
                    .collect()
            })
            .collect();
        Self {
            sees,
            samples: n * n,
        }
    }

    /// Greedy trajectory of `k` viewpoints from `start`: each step adds the
    /// viewpoint with the most newly seen (cosine-weighted) surface, ties to the nearer move.
    pub fn greedy(&self, start: usize, k: usize, cost: &dyn Fn(usize, usize) -> f64) -> Vec<usize> {
        let mut seen = vec![0f32; self.samples];
        let mut path = vec![start];
        for &(i, w) in &self.sees[start] {
            seen[i] = seen[i].max(w);
        }
        while path.len() < k {
            let cur = *path.last().unwrap();
            let best = (0..self.sees.len())
                .filter(|v| !path.contains(v) && cost(cur, *v).is_finite())
                .map(|v| {
                    let gain: f32 = self.sees[v]
                        .iter()
                        .map(|&(i, w)| (w - seen[i]).max(0.0))
                        .sum();
                    (v, gain as f64 - 1e-3 * cost(cur, v))
                })
                .max_by(|a, b| a.1.total_cmp(&b.1));
            let Some((v, _)) = best else { break };
            for &(i, w) in &self.sees[v] {
                seen[i] = seen[i].max(w);
            }
            path.push(v);
        }
        path
    }
}
