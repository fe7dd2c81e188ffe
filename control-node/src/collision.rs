//! Collision checks of the arm's links (capsules) against the table, the
//! tiles and each other, plus the workspace bounds.

use nalgebra::{Isometry3, Point3, Vector3};
use serde::{Deserialize, Serialize};

use crate::scene::Scene;

/// A capsule: all points within `radius` of the segment `a`–`b`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Capsule {
    pub a: Point3<f64>,
    pub b: Point3<f64>,
    pub radius: f64,
}

/// Names of the capsules, in the order [`arm_capsules`] returns them.
pub const LINKS: [&str; 7] = [
    "base_link",
    "upper_arm_link",
    "forearm_link",
    "wrist_1_link",
    "wrist_2_link",
    "wrist_3_link",
    "camera",
];

/// Pairs of capsules that may never come closer than their radii (non-adjacent links).
const SELF_PAIRS: [(usize, usize); 8] = [
    (0, 3),
    (0, 4),
    (0, 5),
    (0, 6),
    (1, 4),
    (1, 5),
    (1, 6),
    (2, 6),
];

/// Axis-aligned box in base_link that the tool and camera must stay inside.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Workspace {
    /// Lower corner of the box the tool and camera stay inside, base_link, metres.
    pub min: [f64; 3],
    /// Upper corner of that box, metres.
    pub max: [f64; 3],
}

impl Default for Workspace {
    fn default() -> Self {
        Self {
            min: [-0.45, -0.5, 0.03],
            max: [0.6, 0.5, 0.7],
        }
    }
}

impl Workspace {
    /// The first coordinate outside the box, as a reason.
    pub fn violation(&self, what: &str, p: &Point3<f64>) -> Option<String> {
        for (i, axis) in ["x", "y", "z"].iter().enumerate() {
            if p[i] < self.min[i] || p[i] > self.max[i] {
                return Some(format!(
                    "{what} at {axis} = {:.3} m leaves the workspace [{:.3}, {:.3}] m (config key workspace.min / workspace.max)",
                    p[i], self.min[i], self.max[i]
                ));
            }
        }
        None
    }

    /// How far the tool and camera points can move before leaving the box,
    /// metres (negative outside).
    pub fn margin(&self, p: &Point3<f64>) -> f64 {
        (0..3)
            .map(|i| (p[i] - self.min[i]).min(self.max[i] - p[i]))
            .fold(f64::INFINITY, f64::min)
    }
}

/// The capsules of the UR3e plus camera for the link frames of
/// [`Chain::link_frames`](crate::kinematics::Chain::link_frames) and `tool0_from_camera`.
pub fn arm_capsules(
    frames: &[Isometry3<f64>],
    a3: f64,
    tool0_from_camera: &Isometry3<f64>,
) -> [Capsule; 7] {
    let o = |f: &Isometry3<f64>| Point3::from(f.translation.vector);
    let (f2, f3, f4, f5, f6) = (&frames[1], &frames[2], &frames[3], &frames[4], &frames[5]);
    let tool0 = frames[6];
    let elbow_end = f3 * Point3::new(a3, 0.0, 0.0);
    let cam = tool0 * tool0_from_camera;
    let cam_o = o(&cam);
    let cam_x = cam.rotation * Vector3::x();
    [
        Capsule {
            a: Point3::new(0.0, 0.0, 0.0),
            b: o(&frames[0]),
            radius: 0.065,
        },
        Capsule {
            a: o(f2),
            b: o(f3),
            radius: 0.054,
        },
        Capsule {
            a: o(f3),
            b: elbow_end,
            radius: 0.045,
        },
        Capsule {
            a: elbow_end,
            b: o(f4),
            radius: 0.04,
        },
        Capsule {
            a: o(f4),
            b: o(f5),
            radius: 0.038,
        },
        Capsule {
            a: o(f5),
            b: o(f6),
            radius: 0.034,
        },
        Capsule {
            a: cam_o - cam_x * 0.045,
            b: cam_o + cam_x * 0.045,
            radius: 0.02,
        },
    ]
}

fn segment_segment_distance(
    p1: Point3<f64>,
    q1: Point3<f64>,
    p2: Point3<f64>,
    q2: Point3<f64>,
) -> f64 {
    // Ericson, Real-Time Collision Detection, 5.1.9.
    let (d1, d2, r) = (q1 - p1, q2 - p2, p1 - p2);
    let (a, e, f) = (d1.dot(&d1), d2.dot(&d2), d2.dot(&r));
    let (s, t);
    if a <= 1e-12 && e <= 1e-12 {
        return r.norm();
    }
    if a <= 1e-12 {
        s = 0.0;
        t = (f / e).clamp(0.0, 1.0);
    } else {
        let c = d1.dot(&r);
        if e <= 1e-12 {
            t = 0.0;
            s = (-c / a).clamp(0.0, 1.0);
        } else {
            let b = d1.dot(&d2);
            let denom = a * e - b * b;
            let s0 = if denom > 1e-12 {
                ((b * f - c * e) / denom).clamp(0.0, 1.0)
            } else {
                0.0
            };
            let t0 = (b * s0 + f) / e;
            if t0 < 0.0 {
                t = 0.0;
                s = (-c / a).clamp(0.0, 1.0);
            } else if t0 > 1.0 {
                t = 1.0;
                s = ((b - c) / a).clamp(0.0, 1.0);
            } else {
                t = t0;
                s = s0;
            }
        }
    }
    ((p1 + d1 * s) - (p2 + d2 * t)).norm()
}

/// Distances from 9 points along the axis of `c` to the box `(pose, half extents)`.
fn tile_distances<'a>(
    c: &'a Capsule,
    (pose, half): &'a (Isometry3<f64>, Vector3<f64>),
) -> impl Iterator<Item = f64> + 'a {
    let inv = pose.inverse();
    (0..=8).map(move |s| {
        let p = inv * (c.a + (c.b - c.a) * (s as f64 / 8.0));
        let q = Point3::new(
            p.x.clamp(-half.x, half.x),
            p.y.clamp(-half.y, half.y),
            p.z.clamp(-half.z, half.z),
        );
        (p - q).norm()
    })
}

/// Collision model of the cell.
#[derive(Debug, Clone)]
pub struct CollisionModel {
    /// Table top height, metres.
    pub table_z: f64,
    /// Tile boxes: pose and half extents.
    pub boxes: Vec<(Isometry3<f64>, Vector3<f64>)>,
    /// Distance every link keeps from everything, metres.
    pub clearance: f64,
}

impl CollisionModel {
    /// The table and the tiles of `scene`.
    pub fn from_scene(scene: &Scene, clearance: f64) -> Self {
        Self {
            table_z: scene.table.height_m,
            boxes: scene
                .tiles
                .iter()
                .map(|t| (t.world_from_tile, t.half))
                .collect(),
            clearance,
        }
    }

    /// The first collision of `capsules`, as (link name, what it hits).
    pub fn first_collision(&self, capsules: &[Capsule; 7]) -> Option<(&'static str, String)> {
        for (i, c) in capsules.iter().enumerate().skip(1) {
            let low = c.a.z.min(c.b.z) - c.radius;
            if low < self.table_z + self.clearance {
                return Some((
                    LINKS[i],
                    format!(
                        "reaches {:.3} m, below the table top at {:.3} m plus clearance",
                        low, self.table_z
                    ),
                ));
            }
            for (k, tile) in self.boxes.iter().enumerate() {
                if tile_distances(c, tile).any(|d| d < c.radius + self.clearance) {
                    return Some((LINKS[i], format!("touches tile {k}")));
                }
            }
        }
        for (i, j) in SELF_PAIRS {
            let (a, b) = (&capsules[i], &capsules[j]);
            if segment_segment_distance(a.a, a.b, b.a, b.b) < a.radius + b.radius {
                return Some((LINKS[j], format!("touches {}", LINKS[i])));
            }
        }
        None
    }

    /// A lower bound on how far any point of `capsules` can move before one
    /// of [`first_collision`](Self::first_collision)'s tests fails, metres
    /// (0 or less when one does). Two capsules moving towards each other each
    /// move at most this, so pairs count half their gap.
    pub fn margin(&self, capsules: &[Capsule; 7]) -> f64 {
        let mut m = f64::INFINITY;
        for c in capsules.iter().skip(1) {
            m = m.min(c.a.z.min(c.b.z) - c.radius - self.table_z - self.clearance);
            // The tiles are tested at 9 points along the axis: a point between
            // two of them is at most half their spacing from one.
            let half_spacing = (c.b - c.a).norm() / 16.0;
            for tile in &self.boxes {
                for d in tile_distances(c, tile) {
                    m = m.min(d - half_spacing - c.radius - self.clearance);
                }
            }
        }
        for (i, j) in SELF_PAIRS {
            let (a, b) = (&capsules[i], &capsules[j]);
            m = m.min(0.5 * (segment_segment_distance(a.a, a.b, b.a, b.b) - a.radius - b.radius));
        }
        m
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn segment_distance_of_crossing_and_parallel_segments() {
        let d = segment_segment_distance(
            Point3::new(-1.0, 0.0, 0.0),
            Point3::new(1.0, 0.0, 0.0),
            Point3::new(0.0, -1.0, 0.5),
            Point3::new(0.0, 1.0, 0.5),
        );
        assert!((d - 0.5).abs() < 1e-12);
        let d = segment_segment_distance(
            Point3::new(0.0, 0.0, 0.0),
            Point3::new(1.0, 0.0, 0.0),
            Point3::new(2.0, 0.3, 0.0),
            Point3::new(3.0, 0.3, 0.0),
        );
        assert!((d - (1.0f64 + 0.09).sqrt()).abs() < 1e-12);
    }
}
