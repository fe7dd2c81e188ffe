//! The page's views: a segment's model loaded once with what the page draws
//! over it (its ROI lifted into surface cells, its viewpoints' path), and
//! rendered at a pose on the orbit the page's controls move along.

use std::collections::HashSet;
use std::path::Path;
use std::sync::{Arc, PoisonError};

use anyhow::Context;
use nalgebra::{Isometry3, Point3};

use super::App;
use crate::recon::SceneModel;

/// A camera on an orbit around `target` in the cell's one convention
/// ([`geometry::orbit_eye`]): azimuth/elevation in degrees, distance in metres.
pub fn orbit_pose(target: Point3<f64>, az_deg: f64, el_deg: f64, dist: f64) -> Isometry3<f64> {
    geometry::look_at(geometry::orbit_eye(target, dist, az_deg, el_deg), target)
}

const ROI_CELL_M: f64 = 0.006;

pub(super) fn cell(p: &Point3<f64>) -> (i32, i32, i32) {
    (
        (p.x / ROI_CELL_M).floor() as i32,
        (p.y / ROI_CELL_M).floor() as i32,
        (p.z / ROI_CELL_M).floor() as i32,
    )
}

/// One side's model with what the page draws over it.
pub struct Loaded {
    pub(super) model: Box<dyn SceneModel>,
    /// Surface cells inside the ROI: masked pixels of the segment's captures
    /// lifted to 3D with the model's own depth.
    pub(super) roi: HashSet<(i32, i32, i32)>,
    /// Camera centres of the segment's viewpoints, in order.
    pub(super) path: Vec<Point3<f64>>,
}

/// What a render request asks for.
#[derive(Debug, Clone, Copy)]
pub struct ViewRequest {
    pub az_deg: f64,
    pub el_deg: f64,
    pub dist_m: f64,
    pub roi: bool,
}

impl App {
    /// The model of a segment, loaded once (the last few are kept).
    pub fn loaded(&self, segment: i64) -> anyhow::Result<Arc<Loaded>> {
        // The cache is a Vec of finished entries: a poisoned lock still guards a whole one.
        if let Some((_, l)) = self
            .models
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .iter()
            .find(|(s, _)| *s == segment)
        {
            return Ok(l.clone());
        }
        let seg = self.segment(segment)?;
        let path = seg
            .model_path
            .clone()
            .with_context(|| format!("segment {segment} has no reconstruction yet"))?;
        let model = self
            .backend
            .load(Path::new(&path))
            .with_context(|| format!("loading the reconstruction of segment {segment}"))?;
        let mut roi = HashSet::new();
        let mut path_points = vec![];
        for vp in &seg.viewpoints {
            let Some((v, _)) = self.description.viewpoint(*vp) else {
                continue;
            };
            let pose = v
                .world_from_camera
                .to_isometry()
                .map_err(anyhow::Error::msg)?;
            path_points.push(Point3::from(pose.translation.vector));
            let Ok((mw, mh, 1, mask)) =
                crate::imageio::read_png(&crate::roi::mask_file(&self.dir, *vp))
            else {
                continue;
            };
            let kk = self.description.intrinsics;
            if (mw, mh) != (kk.width, kk.height) {
                continue;
            }
            let r = model.render(&pose, &kk);
            for y in 0..mh as usize {
                for x in 0..mw as usize {
                    let j = y * mw as usize + x;
                    if mask[j] > 127 && r.opacity[j] > 0.5 {
                        let (o, d) = kk.ray(&pose, x as f64 + 0.5, y as f64 + 0.5);
                        roi.insert(cell(&(o + d * (r.depth[j] / r.opacity[j]) as f64)));
                    }
                }
            }
        }
        let l = Arc::new(Loaded {
            model,
            roi,
            path: path_points,
        });
        let mut models = self.models.lock().unwrap_or_else(PoisonError::into_inner);
        models.retain(|(s, _)| *s != segment);
        models.push((segment, l.clone()));
        if models.len() > 8 {
            models.remove(0);
        }
        Ok(l)
    }

    /// Renders one side: the reconstruction, the ROI tint, the viewpoint path. Returns rgb8.
    pub fn render(&self, l: &Loaded, v: &ViewRequest) -> Vec<u8> {
        let pose = orbit_pose(self.target, v.az_deg, v.el_deg, v.dist_m);
        let k = &self.k;
        let r = l.model.render(&pose, k);
        let (w, h) = (k.width as usize, k.height as usize);
        let mut rgb = r.rgb;
        if v.roi && !l.roi.is_empty() {
            for y in 0..h {
                for x in 0..w {
                    let j = y * w + x;
                    if r.opacity[j] < 0.5 {
                        continue;
                    }
                    let (o, d) = k.ray(&pose, x as f64 + 0.5, y as f64 + 0.5);
                    // Σ weight·t over the opacity: the surface, not a point pulled towards the camera.
                    let (cx, cy, cz) = cell(&(o + d * (r.depth[j] / r.opacity[j]) as f64));
                    // One cell of slack: two models' surfaces differ by millimetres.
                    let near = (-1..=1).any(|i| {
                        (-1..=1)
                            .any(|k| (-1..=1).any(|m| l.roi.contains(&(cx + i, cy + k, cz + m))))
                    });
                    if near {
                        let p = &mut rgb[j * 3..j * 3 + 3];
                        p[0] = ((p[0] as u16 + 255) / 2) as u8;
                        p[1] = (p[1] as u16 / 3) as u8;
                        p[2] = ((p[2] as u16 + 255) / 2) as u8;
                    }
                }
            }
        }
        // The viewpoints in their order: a yellow line, green start, red end.
        let camera_from_world = pose.inverse();
        let px: Vec<Option<(f64, f64)>> = l
            .path
            .iter()
            .map(|p| {
                let c = camera_from_world * p;
                k.project(&c)
                    .filter(|&(_, _, z)| z > 1e-3)
                    .map(|(u, v, _)| (u, v))
            })
            .collect();
        let mut put = |x: i64, y: i64, c: [u8; 3]| {
            if x >= 0 && y >= 0 && (x as usize) < w && (y as usize) < h {
                let j = (y as usize * w + x as usize) * 3;
                rgb[j..j + 3].copy_from_slice(&c);
            }
        };
        for pair in px.windows(2) {
            if let (Some(a), Some(b)) = (pair[0], pair[1]) {
                let n = ((b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil() as usize).clamp(1, 4096);
                for s in 0..=n {
                    let t = s as f64 / n as f64;
                    let (x, y) = (a.0 + (b.0 - a.0) * t, a.1 + (b.1 - a.1) * t);
                    put(x as i64, y as i64, [255, 220, 0]);
                    put(x as i64 + 1, y as i64, [255, 220, 0]);
                }
            }
        }
        let last = px.len().saturating_sub(1);
        for (i, p) in px.iter().enumerate() {
            if let Some((x, y)) = p {
                let c = match i {
                    0 => [0, 230, 0],
                    i if i == last => [255, 40, 40],
                    _ => [255, 220, 0],
                };
                for dy in -3i64..=3 {
                    for dx in -3i64..=3 {
                        if dx * dx + dy * dy <= 9 {
                            put(*x as i64 + dx, *y as i64 + dy, c);
                        }
                    }
                }
            }
        }
        rgb
    }
}
