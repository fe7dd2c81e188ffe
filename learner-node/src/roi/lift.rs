//! From the marks on a few images to every view's ROI mask.
//!
//! A marked region is lifted into `base_link` by stereo, not by the
//! reconstruction's depth alone (a coarse model's depth is centimetres off
//! at tile edges): for its pixels, depths around the model's are tried
//! against the nearest captured views by normalised cross-correlation of
//! small patches; the best depths of a region are fitted with one plane
//! (damage lies on a tile's face), robustly, and every pixel's ray is cut
//! with it. The ROI set is the voxels of those points. A view's mask is the
//! voxels projected into it, kept where the model's depth there does not
//! hide them (occlusion needs only centimetres), the splats closed.
use std::collections::HashSet;

use nalgebra::{Isometry3, Point3, Vector3};
use protocol::CameraIntrinsics;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::recon::Rendered;

/// `[roi.lift]`
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct LiftConfig {
    /// Edge of an ROI voxel, metres (about a pixel's footprint on the tiles).
    pub cell_m: f64,
    /// A voxel is hidden in a view when it lies farther than the model's
    /// depth at its pixel by more than this, metres.
    pub visible_tolerance_m: f64,
    /// Pixels whose rendered opacity is below this have no surface.
    pub min_opacity: f32,
    /// The plane sweep searches this far in front of and behind the model's plane, metres…
    pub search_m: f64,
    /// …in steps of this, metres.
    pub search_step_m: f64,
    /// Views a marked image is matched against (8–40° from it, nearest to 20° first).
    pub stereo_views: usize,
    /// The model's surface points of a region farther than this from the plane
    /// fitted to them are left out of the fit (the sweep's starting plane), metres.
    pub plane_tolerance_m: f64,
    /// A region's pixel whose model surface is farther than this from the
    /// region's plane is on another face and left out, metres.
    pub off_plane_m: f64,
}

impl Default for LiftConfig {
    fn default() -> Self {
        Self {
            cell_m: 0.0008,
            visible_tolerance_m: 0.012,
            min_opacity: 0.5,
            search_m: 0.025,
            search_step_m: 0.0005,
            stereo_views: 4,
            plane_tolerance_m: 0.003,
            off_plane_m: 0.005,
        }
    }
}

/// A captured view: its image's luminance and the model's depth at its pose.
#[derive(Debug, Clone)]
pub struct DepthView {
    pub world_from_camera: Isometry3<f64>,
    pub intrinsics: CameraIntrinsics,
    /// Metres along each pixel's ray to the model's surface, and its opacity.
    pub depth: Vec<f32>,
    pub opacity: Vec<f32>,
    /// The capture's luminance (0–255), for stereo.
    pub lum: Vec<f32>,
}

impl DepthView {
    /// The view of a capture (`rgb`, rgb8) with the model's render at its pose.
    pub fn new(
        world_from_camera: Isometry3<f64>,
        k: CameraIntrinsics,
        r: &Rendered,
        rgb: &[u8],
    ) -> Self {
        Self {
            world_from_camera,
            intrinsics: k,
            // A render's depth is Σ weight·t: divided by the opacity, the mean surface's.
            depth: r
                .depth
                .iter()
                .zip(&r.opacity)
                .map(|(d, a)| if *a > 1e-3 { d / a } else { 0.0 })
                .collect(),
            opacity: r.opacity.clone(),
            lum: rgb
                .chunks_exact(3)
                .map(|p| 0.299 * p[0] as f32 + 0.587 * p[1] as f32 + 0.114 * p[2] as f32)
                .collect(),
        }
    }

    fn width(&self) -> usize {
        self.intrinsics.width as usize
    }

    pub(crate) fn ray_of(&self, i: usize) -> (Point3<f64>, Vector3<f64>) {
        let w = self.width();
        self.intrinsics.ray(
            &self.world_from_camera,
            (i % w) as f64 + 0.5,
            (i / w) as f64 + 0.5,
        )
    }

    /// Image position (pixel units, corner at 0) and distance of a world point, if in front.
    pub(crate) fn project(&self, p: &Point3<f64>) -> Option<(f64, f64, f64)> {
        let c = self.world_from_camera.inverse_transform_point(p);
        if c.z <= 1e-4 {
            return None;
        }
        let (u, v, _) = self.intrinsics.project(&c)?;
        Some((u, v, c.coords.norm()))
    }

    /// Bilinear luminance at (u, v), pixel centres at +0.5; `None` off the image.
    fn sample(&self, u: f64, v: f64) -> Option<f32> {
        let (w, h) = (self.width(), self.intrinsics.height as usize);
        let (x, y) = (u - 0.5, v - 0.5);
        if x < 0.0 || y < 0.0 || x >= (w - 1) as f64 || y >= (h - 1) as f64 {
            return None;
        }
        let (x0, y0) = (x as usize, y as usize);
        let (fx, fy) = ((x - x0 as f64) as f32, (y - y0 as f64) as f32);
        let at = |x: usize, y: usize| self.lum[y * w + x];
        Some(
            (1.0 - fy) * ((1.0 - fx) * at(x0, y0) + fx * at(x0 + 1, y0))
                + fy * ((1.0 - fx) * at(x0, y0 + 1) + fx * at(x0 + 1, y0 + 1)),
        )
    }
}

/// A marked image: its view and the inspector's mask (mono8).
#[derive(Debug, Clone)]
pub struct MarkedView {
    pub view: DepthView,
    pub mask: Vec<u8>,
}

/// Zero-mean normalised cross-correlation of two patches; `None` when either is flat.
fn ncc(a: &[f32], b: &[f32]) -> Option<f32> {
    let n = a.len() as f32;
    let (ma, mb) = (a.iter().sum::<f32>() / n, b.iter().sum::<f32>() / n);
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (x, y) in a.iter().zip(b) {
        let (x, y) = (x - ma, y - mb);
        sab += x * y;
        saa += x * x;
        sbb += y * y;
    }
    (saa > 1.0 && sbb > 1.0).then(|| sab / (saa * sbb).sqrt())
}

/// The views to match `m` against: those whose direction differs from its
/// own by 8–40° (enough parallax to fix depth to a millimetre, little enough
/// to see the same face), nearest to 20° first.
fn neighbours<'a>(m: &DepthView, views: &'a [DepthView], n: usize) -> Vec<&'a DepthView> {
    let axis = |v: &DepthView| v.world_from_camera.rotation * Vector3::z();
    let mut near: Vec<(f64, &DepthView)> = views
        .iter()
        .filter(|v| !v.lum.is_empty())
        .map(|v| (axis(v).angle(&axis(m)).to_degrees(), v))
        .filter(|(a, _)| (8.0..40.0).contains(a))
        .collect();
    near.sort_by(|a, b| (a.0 - 20.0).abs().total_cmp(&(b.0 - 20.0).abs()));
    near.into_iter().take(n).map(|(_, v)| v).collect()
}

/// The plane (unit normal n, offset c: n·x = c) fitted to `points` with
/// outliers beyond `tolerance` left out; `None` with too few inliers.
fn fit_plane(points: &[Point3<f64>], tolerance: f64) -> Option<(Vector3<f64>, f64)> {
    let mut inliers: Vec<Point3<f64>> = points.to_vec();
    let mut plane = None;
    for _ in 0..4 {
        if inliers.len() < 12 {
            return None;
        }
        let n_pts = inliers.len() as f64;
        let mean = inliers.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / n_pts;
        let mut cov = nalgebra::Matrix3::zeros();
        for p in &inliers {
            let d = p.coords - mean;
            cov += d * d.transpose();
        }
        let eig = cov.symmetric_eigen();
        let (k, _) = eig
            .eigenvalues
            .iter()
            .enumerate()
            .min_by(|a, b| a.1.total_cmp(b.1))?;
        let n = eig.eigenvectors.column(k).into_owned().normalize();
        let c = n.dot(&mean);
        plane = Some((n, c));
        // The residuals' median sets the next round's cut (never tighter than the tolerance).
        let mut r: Vec<f64> = points
            .iter()
            .map(|p| (n.dot(&p.coords) - c).abs())
            .collect();
        r.sort_by(f64::total_cmp);
        let cut = (3.0 * r[r.len() / 2]).max(tolerance);
        inliers = points
            .iter()
            .filter(|p| (n.dot(&p.coords) - c).abs() <= cut)
            .copied()
            .collect();
    }
    plane
}

/// The ROI in `base_link`: voxels of the marked regions' surface.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RoiSet {
    /// Always `base_link`.
    pub frame: String,
    /// Voxel edge, metres; voxel (i, j, k) spans [i·cell, (i+1)·cell) on x, and so on.
    pub cell_m: f64,
    /// The voxels, sorted.
    pub cells: Vec<[i32; 3]>,
}

impl RoiSet {
    fn cell(&self, p: &Point3<f64>) -> [i32; 3] {
        [
            (p.x / self.cell_m).floor() as i32,
            (p.y / self.cell_m).floor() as i32,
            (p.z / self.cell_m).floor() as i32,
        ]
    }

    fn centre(&self, c: &[i32; 3]) -> Point3<f64> {
        Point3::new(
            (c[0] as f64 + 0.5) * self.cell_m,
            (c[1] as f64 + 0.5) * self.cell_m,
            (c[2] as f64 + 0.5) * self.cell_m,
        )
    }

    /// The surface points of one marked region: its plane swept against
    /// `others` (offsets around the model's plane, then tilts around the best),
    /// scored by the correlation of the whole region's pixels with each view;
    /// every pixel's ray is cut with the best plane. Without views to match,
    /// the model's plane.
    fn lift_region(
        m: &DepthView,
        region: &[usize],
        others: &[&DepthView],
        cfg: &LiftConfig,
    ) -> Vec<Point3<f64>> {
        let rays: Vec<(Point3<f64>, Vector3<f64>)> = region.iter().map(|&i| m.ray_of(i)).collect();
        let model: Vec<Point3<f64>> = region
            .iter()
            .zip(&rays)
            .filter(|(i, _)| m.opacity[**i] >= cfg.min_opacity)
            .map(|(i, (o, d))| o + d * m.depth[*i] as f64)
            .collect();
        // The model's plane of the region; facing the camera at the median depth without one.
        let (n0, c0) = fit_plane(&model, cfg.plane_tolerance_m).unwrap_or_else(|| {
            let mut t: Vec<f64> = region.iter().map(|&i| m.depth[i] as f64).collect();
            t.sort_by(f64::total_cmp);
            let (o, d) = rays[rays.len() / 2];
            let p = o + d * t.get(t.len() / 2).copied().unwrap_or(0.3);
            (-d, (-d).dot(&p.coords))
        });
        let cut = |n: &Vector3<f64>, c: f64| -> Vec<Option<Point3<f64>>> {
            rays.iter()
                .map(|(o, d)| {
                    let den = n.dot(d);
                    (den.abs() > 0.05)
                        .then(|| (c - n.dot(&o.coords)) / den)
                        .filter(|t| *t > 0.0)
                        .map(|t| o + d * t)
                })
                .collect()
        };
        if others.len() < 2 {
            if std::env::var("PREFVIEW_ROI_DEBUG").is_ok() {
                eprintln!(
                    "region of {} px: {} views to match",
                    region.len(),
                    others.len()
                );
            }
            return cut(&n0, c0).into_iter().flatten().collect();
        }
        // At most ~600 of the region's pixels score a plane.
        let stride = (region.len() / 600).max(1);
        let reference: Vec<f32> = region.iter().step_by(stride).map(|&i| m.lum[i]).collect();
        let score = |n: &Vector3<f64>, c: f64| -> f32 {
            let pts: Vec<Option<Point3<f64>>> = rays
                .iter()
                .step_by(stride)
                .map(|(o, d)| {
                    let den = n.dot(d);
                    (den.abs() > 0.05).then(|| o + d * ((c - n.dot(&o.coords)) / den))
                })
                .collect();
            let mut scores: Vec<f32> = others
                .iter()
                .filter_map(|v| {
                    let (mut a, mut b) = (Vec::new(), Vec::new());
                    for (p, r) in pts.iter().zip(&reference) {
                        if let Some(l) = p
                            .and_then(|p| v.project(&p))
                            .and_then(|(u, w, _)| v.sample(u, w))
                        {
                            a.push(*r);
                            b.push(l);
                        }
                    }
                    // A view that sees less than most of the region does not judge it.
                    (a.len() * 5 >= reference.len() * 4)
                        .then(|| ncc(&a, &b))
                        .flatten()
                })
                .collect();
            if scores.len() < 2 {
                return -1.0;
            }
            scores.sort_by(|a, b| b.total_cmp(a));
            (scores[0] + scores[1]) / 2.0
        };
        // Offsets along the normal, then tilts and fine offsets around the best.
        let steps = (cfg.search_m / (2.0 * cfg.search_step_m)).round() as i64;
        let (_, mut best_c) = (-steps..=steps)
            .into_par_iter()
            .map(|s| {
                let c = c0 + s as f64 * 2.0 * cfg.search_step_m;
                (score(&n0, c), c)
            })
            // Ties go to the nearer offset: the same plane however rayon splits the work.
            .reduce(
                || (-2.0, c0),
                |a, b| {
                    if b.0 > a.0 || (b.0 == a.0 && (b.1 - c0).abs() < (a.1 - c0).abs()) {
                        b
                    } else {
                        a
                    }
                },
            );
        let e1 = n0
            .cross(&if n0.x.abs() < 0.9 {
                Vector3::x()
            } else {
                Vector3::y()
            })
            .normalize();
        let e2 = n0.cross(&e1);
        let tilts: Vec<(f64, f64, i64)> = [-8.0f64, -4.0, 0.0, 4.0, 8.0]
            .iter()
            .flat_map(|a| [-8.0f64, -4.0, 0.0, 4.0, 8.0].map(move |b| (*a, b)))
            .flat_map(|(a, b)| (-2..=2).map(move |s| (a, b, s)))
            .collect();
        let centre = {
            let (o, d) = rays[rays.len() / 2];
            let den = n0.dot(&d);
            o + d * ((best_c - n0.dot(&o.coords)) / den)
        };
        let (best, n, c) = tilts
            .par_iter()
            .map(|&(a, b, s)| {
                let n = (n0 + e1 * a.to_radians().tan() + e2 * b.to_radians().tan()).normalize();
                let c = n.dot(&centre.coords) + s as f64 * cfg.search_step_m;
                (score(&n, c), n, c)
            })
            .reduce(|| (-2.0, n0, best_c), |a, b| if b.0 > a.0 { b } else { a });
        if std::env::var("PREFVIEW_ROI_DEBUG").is_ok() {
            eprintln!(
                "region of {} px: {} views, best NCC {best:.2}, plane moved {:.1} mm, tilted {:.1}°",
                region.len(),
                others.len(),
                (c - n.dot(&centre.coords)) * 1000.0 + (best_c - c0) * 1000.0,
                n.angle(&n0).to_degrees()
            );
        }
        best_c = c;
        if best < 0.3 {
            // Nothing matches (no texture, or no view sees the region): the model's plane.
            return cut(&n0, c0).into_iter().flatten().collect();
        }
        // Pixels whose model surface is far off the plane are on another face
        // (a tile's side a region spilled onto): they are left out.
        cut(&n, best_c)
            .into_iter()
            .zip(region)
            .zip(&rays)
            .filter_map(|((p, &i), (o, _))| {
                let p = p?;
                let off = m.opacity[i] >= cfg.min_opacity
                    && ((p - o).norm() - m.depth[i] as f64).abs() > cfg.off_plane_m;
                (!off).then_some(p)
            })
            .collect()
    }

    /// Builds the set from the marked views, matched against `views` (every
    /// captured view; the marked ones may be among them).
    pub fn build(marked: &[MarkedView], views: &[DepthView], cfg: &LiftConfig) -> Self {
        let mut set = Self {
            frame: "base_link".into(),
            cell_m: cfg.cell_m,
            cells: vec![],
        };
        let mut cells = HashSet::new();
        for m in marked {
            let others = neighbours(&m.view, views, cfg.stereo_views);
            let (w, h) = (m.view.width(), m.view.intrinsics.height as usize);
            for region in crate::roi::marker::components(&m.mask, w, h) {
                for p in Self::lift_region(&m.view, &region, &others, cfg) {
                    cells.insert(set.cell(&p));
                }
            }
        }
        set.cells = cells.into_iter().collect();
        set.cells.sort_unstable();
        set
    }

    /// Number of voxels.
    pub fn len(&self) -> usize {
        self.cells.len()
    }

    pub fn is_empty(&self) -> bool {
        self.cells.is_empty()
    }

    /// The ROI mask of a view (mono8, 255 inside): every voxel splatted where
    /// the model's depth does not hide it, the splats closed.
    pub fn project(&self, view: &DepthView, cfg: &LiftConfig) -> Vec<u8> {
        let (w, h) = (view.width(), view.intrinsics.height as usize);
        let mut hit = vec![false; w * h];
        for c in &self.cells {
            let p = self.centre(c);
            let Some((u, v, dist)) = view.project(&p) else {
                continue;
            };
            // A voxel covers about cell·f/z pixels.
            let r = (0.5 * self.cell_m * view.intrinsics.fx / dist).max(0.5);
            let (x0, x1) = ((u - r).floor().max(0.0), (u + r).ceil().min(w as f64));
            let (y0, y1) = ((v - r).floor().max(0.0), (v + r).ceil().min(h as f64));
            for y in y0 as usize..y1 as usize {
                for x in x0 as usize..x1 as usize {
                    let i = y * w + x;
                    let hidden = view.opacity[i] >= cfg.min_opacity
                        && dist > view.depth[i] as f64 + cfg.visible_tolerance_m;
                    if !hidden {
                        hit[i] = true;
                    }
                }
            }
        }
        let closed = crate::roi::segment::close(&hit, w, h, 1);
        closed
            .into_iter()
            .map(|m| if m { 255 } else { 0 })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Texture of the plane z = 0 (graphite-like grain at millimetre scale).
    fn texture(p: &Point3<f64>) -> f32 {
        let (x, y) = (p.x * 1000.0, p.y * 1000.0);
        (128.0
            + 40.0 * (x * 0.9).sin() * (y * 1.3).cos()
            + 30.0 * (x * 0.37 + y * 0.61).sin()
            + 20.0 * ((x * 2.1).cos() * (y * 1.7).sin())) as f32
    }

    /// A camera at `eye` looking at the origin over the textured plane z = 0;
    /// its "model" depth is the plane's, `error_m` too far.
    fn plane_view(eye: Point3<f64>, error_m: f64) -> DepthView {
        let k = CameraIntrinsics {
            width: 96,
            height: 72,
            fx: 250.0,
            fy: 250.0,
            cx: 48.0,
            cy: 36.0,
        };
        let pose = geometry::look_at(eye, Point3::origin());
        let n = (k.width * k.height) as usize;
        let (mut depth, mut opacity, mut lum) = (vec![0f32; n], vec![0f32; n], vec![0f32; n]);
        for i in 0..n {
            let (o, d) = k.ray(&pose, (i % 96) as f64 + 0.5, (i / 96) as f64 + 0.5);
            if d.z < 0.0 {
                let t = -o.z / d.z;
                depth[i] = (t + error_m) as f32;
                opacity[i] = 1.0;
                lum[i] = texture(&(o + d * t));
            }
        }
        DepthView {
            world_from_camera: pose,
            intrinsics: k,
            depth,
            opacity,
            lum,
        }
    }

    /// The mask of the disk of radius `r` at `c` on the plane, seen from `v`.
    fn disk_mask(v: &DepthView, c: Point3<f64>, r: f64) -> Vec<u8> {
        (0..v.depth.len())
            .map(|i| {
                let (o, d) = v.ray_of(i);
                let p = o + d * (-o.z / d.z);
                if d.z < 0.0 && (p - c).norm() <= r {
                    255
                } else {
                    0
                }
            })
            .collect()
    }

    fn iou(a: &[u8], b: &[u8]) -> f64 {
        crate::roi::segment::iou(a, b).unwrap_or(0.0)
    }

    #[test]
    fn a_disk_marked_in_one_view_is_found_in_another_despite_the_models_depth_error() {
        let cfg = LiftConfig::default();
        let c = Point3::new(0.01, -0.005, 0.0);
        // The model's depth is 4 mm too far everywhere (within roi.lift.off_plane_m,
        // as the grid's is on tile tops): lifting by it alone misplaces the disk.
        let views = [
            plane_view(Point3::new(0.1, 0.05, 0.3), 0.004),
            plane_view(Point3::new(0.13, 0.02, 0.28), 0.004),
            plane_view(Point3::new(0.07, 0.09, 0.31), 0.004),
            plane_view(Point3::new(-0.12, 0.1, 0.25), 0.004),
        ];
        let marked = [MarkedView {
            mask: disk_mask(&views[0], c, 0.02),
            view: views[0].clone(),
        }];
        let set = RoiSet::build(&marked, &views, &cfg);
        assert!(!set.is_empty());
        let target = &views[3];
        let got = set.project(target, &cfg);
        let want = disk_mask(target, c, 0.02);
        let alone = RoiSet::build(&marked, &[], &cfg).project(target, &cfg);
        eprintln!(
            "stereo {} model {} cells {}",
            iou(&got, &want),
            iou(&alone, &want),
            set.len()
        );
        assert!(iou(&got, &want) > 0.8, "IoU {}", iou(&got, &want));
        // The model's depth alone (no stereo views): the disk lands elsewhere.
        let alone = RoiSet::build(&marked, &[], &cfg).project(target, &cfg);
        assert!(
            iou(&alone, &want) < iou(&got, &want) - 0.05,
            "stereo {} vs model depth {}",
            iou(&got, &want),
            iou(&alone, &want)
        );
    }

    #[test]
    fn a_voxel_behind_the_surface_is_not_drawn() {
        let cfg = LiftConfig::default();
        let a = plane_view(Point3::new(0.0, 0.05, 0.3), 0.0);
        let marked = [MarkedView {
            mask: disk_mask(&a, Point3::origin(), 0.01),
            view: a.clone(),
        }];
        let set = RoiSet::build(&marked, &[], &cfg);
        assert!(set.project(&a, &cfg).iter().any(|m| *m > 0));
        // The same view with something 5 cm in front of everything: all hidden.
        let mut occluded = a.clone();
        for d in occluded.depth.iter_mut() {
            *d -= 0.05;
        }
        assert!(set.project(&occluded, &cfg).iter().all(|m| *m == 0));
    }

    #[test]
    fn the_saved_set_is_in_base_link_and_reads_back_the_same() {
        let cfg = LiftConfig::default();
        let a = plane_view(Point3::new(0.0, 0.05, 0.3), 0.0);
        let marked = [MarkedView {
            mask: disk_mask(&a, Point3::origin(), 0.01),
            view: a.clone(),
        }];
        let set = RoiSet::build(&marked, &[], &cfg);
        let text = serde_json::to_string(&set).unwrap();
        let v: serde_json::Value = serde_json::from_str(&text).unwrap();
        assert_eq!(v["frame"], "base_link");
        assert_eq!(v["cell_m"], cfg.cell_m);
        let back: RoiSet = serde_json::from_str(&text).unwrap();
        assert_eq!(back.project(&a, &cfg), set.project(&a, &cfg));
        // The voxels lie on the plane z = 0, around the disk's centre.
        assert!(
            set.cells.iter().all(|c| c[2] == -1 || c[2] == 0),
            "{:?}",
            &set.cells[..3]
        );
    }
}
