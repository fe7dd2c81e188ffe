//! Which candidates resolve which parts of the ROI.
//!
//! The ROI's cells in `base_link` are lifted from every capture's mask by a
//! model's depth (the grid model of every captured view, as the marking
//! step fits it); a candidate *resolves* a cell when the cell lies in its
//! image with line of sight (the model's depth there does not hide it), at
//! most `mm_per_px` millimetres a pixel, and at most `max_incidence_deg`
//! from the cell's surface normal. Those are the headroom probe's bars,
//! measured from what the learner has — captures, their masks and a model —
//! not from the scene file.
//!
//! The reward model sees how much of the ROI a step resolves and how much
//! of it no earlier step of the segment resolved ([`crate::env::EnvData`]);
//! the ROI-aware next-best-view baseline ([`RoiCells::greedy`]) covers the
//! cells greedily, less its motion cost.
use std::collections::BTreeMap;

use nalgebra::{Point3, Vector3};
use serde::{Deserialize, Serialize};

use super::lift::DepthView;

/// `[roi.cells]`
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct CellsConfig {
    /// Edge of an ROI cell, metres (a few of the model's millimetres: finer
    /// cells would only spread its depth error).
    pub cell_m: f64,
    /// A view resolves a cell at most this many millimetres a pixel.
    pub mm_per_px: f64,
    /// …and at most this far from square-on to the cell's surface, degrees.
    pub max_incidence_deg: f64,
    /// A cell is hidden in a view when it lies farther than the model's
    /// depth at its pixel by more than this, metres.
    pub visible_tolerance_m: f64,
    /// Pixels whose rendered opacity is below this have no surface.
    pub min_opacity: f32,
}

impl Default for CellsConfig {
    fn default() -> Self {
        Self {
            cell_m: 0.003,
            mm_per_px: 0.5,
            max_incidence_deg: 60.0,
            visible_tolerance_m: 0.006,
            min_opacity: 0.5,
        }
    }
}

/// The ROI's cells and the cells each view resolves.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct RoiCells {
    /// Cell centres (`base_link`, metres) and unit surface normals, facing the views that lifted them.
    pub centres: Vec<[f64; 3]>,
    pub normals: Vec<[f64; 3]>,
    /// For each view, in the order given: the cells it resolves, ascending.
    pub resolved: Vec<Vec<u32>>,
}

#[derive(Default)]
struct Acc {
    p: Vector3<f64>,
    n: Vector3<f64>,
    count: usize,
}

impl RoiCells {
    /// Cells of every masked pixel of `views` (`masks[i]` mono8, non-zero
    /// inside, or none) where the model has a surface, then what each view resolves.
    pub fn build(views: &[DepthView], masks: &[Option<&[u8]>], cfg: &CellsConfig) -> Self {
        assert_eq!(views.len(), masks.len(), "one mask (or none) per view");
        let mut acc: BTreeMap<(i64, i64, i64), Acc> = BTreeMap::new();
        for (view, mask) in views.iter().zip(masks) {
            let Some(mask) = mask else { continue };
            let (w, h) = (
                view.intrinsics.width as usize,
                view.intrinsics.height as usize,
            );
            let point = |i: usize| -> Option<Point3<f64>> {
                (view.opacity[i] >= cfg.min_opacity && view.depth[i] > 0.0).then(|| {
                    let (o, d) = view.ray_of(i);
                    o + d * view.depth[i] as f64
                })
            };
            let eye = Point3::from(view.world_from_camera.translation.vector);
            for (i, _) in mask.iter().enumerate().filter(|(_, m)| **m != 0) {
                let Some(p) = point(i) else { continue };
                let key = (
                    (p.x / cfg.cell_m).floor() as i64,
                    (p.y / cfg.cell_m).floor() as i64,
                    (p.z / cfg.cell_m).floor() as i64,
                );
                let a = acc.entry(key).or_default();
                a.p += p.coords;
                a.count += 1;
                // The surface's normal from the model's depth at the neighbours.
                let (x, y) = (i % w, i / w);
                if x + 1 < w && y + 1 < h {
                    if let (Some(px), Some(py)) = (point(i + 1), point(i + w)) {
                        let n = (px - p).cross(&(py - p));
                        if let Some(mut n) = n.try_normalize(1e-12) {
                            if n.dot(&(eye - p)) < 0.0 {
                                n = -n;
                            }
                            a.n += n;
                        }
                    }
                }
            }
        }
        let (mut centres, mut normals) = (vec![], vec![]);
        for a in acc.values() {
            let c = a.p / a.count as f64;
            centres.push([c.x, c.y, c.z]);
            let n = a.n.try_normalize(1e-9).unwrap_or_else(Vector3::zeros);
            normals.push([n.x, n.y, n.z]);
        }
        let mut cells = Self {
            centres,
            normals,
            resolved: vec![],
        };
        cells.resolved = views.iter().map(|v| cells.resolved_by(v, cfg)).collect();
        cells
    }

    /// Number of cells.
    pub fn len(&self) -> usize {
        self.centres.len()
    }

    /// True without an ROI.
    pub fn is_empty(&self) -> bool {
        self.centres.is_empty()
    }

    /// The cells `view` resolves, ascending. A cell without a normal (lifted
    /// where the model had no neighbours) passes the incidence bar.
    pub fn resolved_by(&self, view: &DepthView, cfg: &CellsConfig) -> Vec<u32> {
        let (w, h) = (
            view.intrinsics.width as usize,
            view.intrinsics.height as usize,
        );
        let eye = Point3::from(view.world_from_camera.translation.vector);
        let max_m_per_px = cfg.mm_per_px / 1000.0;
        let min_cos = cfg.max_incidence_deg.to_radians().cos();
        let mut out = vec![];
        for (c, (p, n)) in self.centres.iter().zip(&self.normals).enumerate() {
            let p = Point3::new(p[0], p[1], p[2]);
            let Some((u, v, dist)) = view.project(&p) else {
                continue;
            };
            if u < 0.0 || v < 0.0 || u >= w as f64 || v >= h as f64 {
                continue;
            }
            if dist / view.intrinsics.fx > max_m_per_px {
                continue;
            }
            let n = Vector3::new(n[0], n[1], n[2]);
            if n.norm() > 0.5 && n.dot(&(eye - p).normalize()) < min_cos {
                continue;
            }
            let i = v as usize * w + u as usize;
            let hidden = view.opacity[i] >= cfg.min_opacity
                && dist > view.depth[i] as f64 + cfg.visible_tolerance_m;
            if !hidden {
                out.push(c as u32);
            }
        }
        out
    }

    /// Share of the cells view `a` resolves (0 without an ROI).
    pub fn share(&self, a: usize) -> f32 {
        if self.is_empty() {
            return 0.0;
        }
        self.resolved[a].len() as f32 / self.len() as f32
    }

    /// Share of the cells view `a` resolves that none of `visited` does.
    pub fn new_share(&self, visited: &[usize], a: usize) -> f32 {
        if self.is_empty() {
            return 0.0;
        }
        self.new_count(&self.seen(visited), a) as f32 / self.len() as f32
    }

    /// Which cells some view of `views` resolves.
    fn seen(&self, views: &[usize]) -> Vec<bool> {
        let mut seen = vec![false; self.len()];
        for &v in views {
            for &c in &self.resolved[v] {
                seen[c as usize] = true;
            }
        }
        seen
    }

    fn new_count(&self, seen: &[bool], a: usize) -> usize {
        self.resolved[a]
            .iter()
            .filter(|&&c| !seen[c as usize])
            .count()
    }

    /// The ROI-aware next-best-view trajectory of `k` views from `start`:
    /// each step takes the reachable unvisited view whose newly resolved
    /// share of the cells, less `per_m` per metre of the move, is largest
    /// (ties to the lower index).
    pub fn greedy(
        &self,
        start: usize,
        k: usize,
        cost: &dyn Fn(usize, usize) -> f64,
        per_m: f64,
    ) -> Vec<usize> {
        let a = self.resolved.len();
        let mut seen = self.seen(&[start]);
        let mut path = vec![start];
        while path.len() < k.min(a) {
            let cur = *path.last().unwrap();
            let total = self.len().max(1) as f64;
            let best = (0..a)
                .filter(|v| !path.contains(v) && cost(cur, *v).is_finite())
                .map(|v| {
                    (
                        v,
                        self.new_count(&seen, v) as f64 / total - per_m * cost(cur, v),
                    )
                })
                .fold(None, |best: Option<(usize, f64)>, (v, s)| match best {
                    Some((_, b)) if b >= s => best,
                    _ => Some((v, s)),
                });
            let Some((v, _)) = best else { break };
            for &c in &self.resolved[v] {
                seen[c as usize] = true;
            }
            path.push(v);
        }
        path
    }

    /// Share of the cells that some view of `views` resolves.
    pub fn covered(&self, views: &[usize]) -> f32 {
        if self.is_empty() {
            return 0.0;
        }
        self.seen(views).iter().filter(|s| **s).count() as f32 / self.len() as f32
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use protocol::CameraIntrinsics;

    const K: CameraIntrinsics = CameraIntrinsics {
        width: 80,
        height: 60,
        fx: 200.0,
        fy: 200.0,
        cx: 40.0,
        cy: 30.0,
    };

    /// The ROI's plane, z = H (mid-cell, so that rounding does not split a layer of cells in two).
    const H: f64 = 0.0015;

    /// A camera at `eye` looking at `at`, with the exact depth of the plane z = H
    /// (opaque everywhere) and, where `wall`, of an opaque wall x = 0 for z ≥ H.
    fn view(eye: Point3<f64>, at: Point3<f64>, wall: bool) -> DepthView {
        let pose = geometry::look_at(eye, at);
        let n = (K.width * K.height) as usize;
        let mut v = DepthView {
            world_from_camera: pose,
            intrinsics: K,
            depth: vec![0.0; n],
            opacity: vec![1.0; n],
            lum: vec![0.0; n],
        };
        for i in 0..n {
            let (o, d) = v.ray_of(i);
            let mut t = if d.z < 0.0 { (H - o.z) / d.z } else { 10.0 };
            if wall && d.x.abs() > 1e-9 {
                let tw = -o.x / d.x;
                if tw > 0.0 && tw < t && (o.z + tw * d.z) >= H {
                    t = tw;
                }
            }
            v.depth[i] = t as f32;
        }
        v
    }

    /// The mask of a view: pixels whose ray meets z = H within 1 cm of the z axis.
    fn mask(v: &DepthView) -> Vec<u8> {
        (0..v.depth.len())
            .map(|i| {
                let (o, d) = v.ray_of(i);
                let p = o + d * v.depth[i] as f64;
                ((p.z - H).abs() < 1e-5 && p.x.abs() < 0.01 && p.y.abs() < 0.01) as u8 * 255
            })
            .collect()
    }

    #[test]
    fn close_square_views_resolve_far_or_grazing_or_occluded_ones_do_not() {
        let origin = Point3::origin();
        let near = view(Point3::new(0.0, 0.0, 0.08), origin, false);
        // 0.4 m away: 2 mm a pixel at fx = 200, over the 0.5 mm bar.
        let far = view(Point3::new(0.0, 0.0, 0.4), origin, false);
        // 75° from the normal.
        let grazing = view(
            Point3::new(
                -0.08 * 75f64.to_radians().sin(),
                0.0,
                0.08 * 75f64.to_radians().cos(),
            ),
            origin,
            false,
        );
        // 45° on, with a wall at x = 0 between it and the ROI's far half.
        let blocked = view(Point3::new(0.06, 0.0, 0.06), origin, true);
        let cfg = CellsConfig::default();
        let views = [near.clone(), far, grazing, blocked];
        let m = mask(&near);
        let cells = RoiCells::build(&views, &[Some(&m), None, None, None], &cfg);
        // A 2 cm square in 3 mm cells.
        assert!((36..=64).contains(&cells.len()), "{} cells", cells.len());
        for n in &cells.normals {
            assert!(n[2] > 0.99, "normal {n:?}");
        }
        assert_eq!(cells.share(0), 1.0);
        assert_eq!(cells.share(1), 0.0, "too coarse");
        assert_eq!(cells.share(2), 0.0, "too oblique");
        // The wall hides the cells behind it, beyond the visibility tolerance.
        let seen: Vec<f64> = cells.resolved[3]
            .iter()
            .map(|&c| cells.centres[c as usize][0])
            .collect();
        assert!(seen.iter().all(|x| *x > -0.0065), "{seen:?}");
        assert!((0.3..0.9).contains(&cells.share(3)), "{}", cells.share(3));
    }

    #[test]
    fn new_share_and_greedy_count_what_is_not_yet_resolved() {
        let cells = RoiCells {
            centres: vec![[0.0; 3]; 4],
            normals: vec![[0.0; 3]; 4],
            resolved: vec![vec![0, 1], vec![0, 1], vec![2], vec![2, 3]],
        };
        assert_eq!(cells.new_share(&[0], 1), 0.0);
        assert_eq!(cells.new_share(&[0], 3), 0.5);
        assert_eq!(cells.covered(&[0, 2]), 0.75);
        let free = |_: usize, _: usize| 0.0;
        assert_eq!(cells.greedy(0, 2, &free, 0.0), vec![0, 3]);
        // Far enough, the nearer view of the same gain… or of less gain wins.
        let cost = |_: usize, j: usize| if j == 3 { 2.0 } else { 0.1 };
        assert_eq!(cells.greedy(0, 2, &cost, 0.2), vec![0, 2]);
        // Unreachable views are never taken.
        let blocked = |_: usize, j: usize| if j == 3 { f64::INFINITY } else { 0.1 };
        assert_eq!(cells.greedy(0, 3, &blocked, 0.0), vec![0, 2, 1]);
    }
}
