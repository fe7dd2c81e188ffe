//! The built-in CPU backend: a voxel-grid radiance field of the DVGO /
//! Plenoxels family. A density grid and an RGB grid (interleaved, 4 floats a
//! voxel), trilinear interpolation, alpha compositing along rays, analytic
//! gradients, sparse Adam, total variation on density, coarse-to-fine.
//!
//! The grid covers a slab around the viewpoints' look-at region: inside an
//! inner box the voxels are uniform; beyond it, x and y are contracted
//! (u ↦ 2 − 1/|u|), so the table the cameras see far away still has a place
//! at coarser resolution. Rays march only through the slab's height.
//!
//! Multithreaded with rayon over fixed chunks of rays, each with its own
//! gradient buffer, merged in a fixed order: deterministic for a seed.

use std::collections::HashMap;
use std::path::Path;

use nalgebra::{Isometry3, Point3, Vector3};
use protocol::CameraIntrinsics;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::{sigmoid, JobControl, ReconError, Reconstructor, Rendered, SceneModel, View};

/// Knobs of the grid backend (config `[recon.grid]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct GridConfig {
    /// Voxels across the inner box along x and y at the finest level.
    pub inner_voxels: u32,
    /// Voxels through the slab's height at the finest level.
    pub z_voxels: u32,
    /// Optimisation steps in total.
    pub iterations: u32,
    /// How many of `iterations` run at half resolution first.
    pub coarse_iterations: u32,
    /// Rays per step.
    pub batch_rays: u32,
    /// Adam learning rate of the grids.
    pub learning_rate: f32,
    /// Total-variation weight on density.
    pub tv_weight: f32,
    /// Loss weight of ROI pixels relative to the rest (1 = none).
    pub roi_weight: f32,
    /// Ray-marching step in (finest) voxels.
    pub step_voxels: f32,
    /// Slab below the look-at point, metres.
    pub below_m: f64,
    /// Slab above the look-at point, metres.
    pub above_m: f64,
    /// Margin of the inner box beyond the views' look-at footprint, metres.
    pub margin_m: f64,
    /// Seed of the ray sampling.
    pub seed: u64,
    /// Opacity of one march step in an untrained voxel (DVGO's low initial
    /// alpha: free space starts free).
    pub init_alpha: f32,
    /// Weight of the Mip-NeRF 360 distortion loss (DVGOv2's O(N) form; 0: off):
    /// pulls each ray's weights into one compact surface, against floaters.
    pub distortion_weight: f32,
    /// After the coarse stage, cells whose corners all have a step opacity
    /// below this are marked empty and skipped (occupancy pruning; 0: off).
    pub prune_alpha: f32,
    /// Start with an opaque grey floor at the slab's bottom (the table prior).
    pub floor_prior: bool,
}

impl Default for GridConfig {
    fn default() -> Self {
        Self {
            inner_voxels: 64,
            z_voxels: 16,
            iterations: 200,
            coarse_iterations: 60,
            batch_rays: 4096,
            learning_rate: 0.12,
            tv_weight: 1e-6,
            roi_weight: 2.0,
            step_voxels: 0.6,
            below_m: 0.045,
            above_m: 0.04,
            margin_m: 0.02,
            seed: 0,
            init_alpha: 6e-3,
            distortion_weight: 0.0,
            prune_alpha: 0.0,
            floor_prior: true,
        }
    }
}

/// Where the grid sits in the world.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Bounds {
    /// Inner box centre (x, y) and half extents, metres.
    pub center: [f64; 2],
    pub half: [f64; 2],
    /// Slab heights, metres.
    pub z0: f64,
    pub z1: f64,
}

impl Bounds {
    /// The look-at region of the views: the point nearest every optical axis,
    /// and the footprint of the central part of each view on its plane.
    pub fn from_views(views: &[View], cfg: &GridConfig) -> Self {
        let target = super::look_at_point(views);
        let mut half = [0.05f64, 0.05];
        for v in views {
            let k = &v.intrinsics;
            for (u, w) in [(0.25, 0.25), (0.75, 0.25), (0.25, 0.75), (0.75, 0.75)] {
                let (o, d) = v.ray(k.width as f64 * u, k.height as f64 * w);
                if d.z < -1e-6 {
                    let t = (target.z - o.z) / d.z;
                    let p = o + d * t;
                    half[0] = half[0].max((p.x - target.x).abs());
                    half[1] = half[1].max((p.y - target.y).abs());
                }
            }
        }
        let clamp = |h: f64| (h + cfg.margin_m).clamp(0.06, 0.3);
        Self {
            center: [target.x, target.y],
            half: [clamp(half[0]), clamp(half[1])],
            z0: target.z - cfg.below_m,
            z1: target.z + cfg.above_m,
        }
    }
}

#[derive(Debug, Clone)]
struct Grid {
    nx: usize,
    ny: usize,
    nz: usize,
    /// [density, r, g, b] raw values per voxel, x fastest.
    data: Vec<f32>,
}

/// Density shift of models saved before it was a setting: softplus(−4.6) ≈ 0.01.
const LEGACY_SHIFT: f32 = -4.6;

/// The raw-density shift that gives a zero voxel the step opacity `alpha`.
fn shift_for(alpha: f32, step_voxels: f32) -> f32 {
    let sigma = -(1.0 - alpha.clamp(1e-9, 0.999)).ln() / step_voxels;
    sigma.exp_m1().ln()
}

fn softplus(x: f32) -> f32 {
    if x > 15.0 {
        x
    } else {
        x.exp().ln_1p()
    }
}

fn contract(u: f64) -> f64 {
    if u.abs() <= 1.0 {
        u
    } else {
        u.signum() * (2.0 - 1.0 / u.abs())
    }
}

impl Grid {
    fn new(nx: usize, ny: usize, nz: usize) -> Self {
        Self {
            nx,
            ny,
            nz,
            data: vec![0.0; nx * ny * nz * 4],
        }
    }

    fn voxels(&self) -> usize {
        self.nx * self.ny * self.nz
    }

    /// Grid coordinates of a world point, and the world-per-grid-unit stretch there.
    fn coords(&self, b: &Bounds, p: &Point3<f64>) -> ([f32; 3], f64) {
        let ux = (p.x - b.center[0]) / b.half[0];
        let uy = (p.y - b.center[1]) / b.half[1];
        let stretch = ux.abs().max(uy.abs()).max(1.0).powi(2);
        let gx = (contract(ux) + 2.0) / 4.0 * (self.nx - 1) as f64;
        let gy = (contract(uy) + 2.0) / 4.0 * (self.ny - 1) as f64;
        let gz = (p.z - b.z0) / (b.z1 - b.z0) * (self.nz - 1) as f64;
        ([gx as f32, gy as f32, gz as f32], stretch)
    }

    /// Base voxel and fractions of a trilinear lookup.
    #[inline]
    fn cell(&self, g: [f32; 3]) -> (usize, [f32; 3]) {
        let cl = |v: f32, n: usize| v.clamp(0.0, (n - 1) as f32 - 1e-4);
        let (x, y, z) = (cl(g[0], self.nx), cl(g[1], self.ny), cl(g[2], self.nz));
        let (ix, iy, iz) = (x as usize, y as usize, z as usize);
        (
            (iz * self.ny + iy) * self.nx + ix,
            [x - ix as f32, y - iy as f32, z - iz as f32],
        )
    }

    #[inline]
    fn corner_offsets(&self) -> [usize; 8] {
        let (sx, sy) = (1, self.nx);
        let sz = self.nx * self.ny;
        [0, sx, sy, sx + sy, sz, sz + sx, sz + sy, sz + sx + sy]
    }

    #[inline]
    fn weights(f: [f32; 3]) -> [f32; 8] {
        let [fx, fy, fz] = f;
        let (gx, gy, gz) = (1.0 - fx, 1.0 - fy, 1.0 - fz);
        [
            gx * gy * gz,
            fx * gy * gz,
            gx * fy * gz,
            fx * fy * gz,
            gx * gy * fz,
            fx * gy * fz,
            gx * fy * fz,
            fx * fy * fz,
        ]
    }

    #[inline]
    fn sample(&self, base: usize, w: &[f32; 8], off: &[usize; 8]) -> [f32; 4] {
        let mut out = [0.0f32; 4];
        for k in 0..8 {
            let i = (base + off[k]) * 4;
            let d = &self.data[i..i + 4];
            for c in 0..4 {
                out[c] += w[k] * d[c];
            }
        }
        out
    }

    /// Trilinear resampling onto a grid of another size (coarse-to-fine).
    fn resampled(&self, nx: usize, ny: usize, nz: usize) -> Grid {
        let mut g = Grid::new(nx, ny, nz);
        let off = self.corner_offsets();
        let s = |i: usize, n: usize, m: usize| i as f32 * (m - 1) as f32 / (n - 1) as f32;
        for z in 0..nz {
            for y in 0..ny {
                for x in 0..nx {
                    let (base, f) =
                        self.cell([s(x, nx, self.nx), s(y, ny, self.ny), s(z, nz, self.nz)]);
                    let v = self.sample(base, &Grid::weights(f), &off);
                    let i = ((z * ny + y) * nx + x) * 4;
                    g.data[i..i + 4].copy_from_slice(&v);
                }
            }
        }
        g
    }
}

/// The fitted model.
#[derive(Debug, Clone)]
pub struct GridModel {
    grid: Grid,
    bounds: Bounds,
    step_voxels: f32,
    /// Added to raw density before the softplus.
    shift: f32,
    /// Cells marked empty by occupancy pruning (skipped by the march), when on.
    empty: Option<Vec<bool>>,
    /// The step opacity below which a cell is empty.
    prune_alpha: f32,
}

struct Sample {
    /// Distance along the ray and step length, as fractions of the slab crossing.
    s: f32,
    ds: f32,
    base: usize,
    w: [f32; 8],
    raw: [f32; 4],
    alpha: f32,
    trans: f32,
    color: [f32; 3],
}

/// Step length of the march in world units at the finest xy voxel.
fn world_step(model: &GridModel) -> f64 {
    let b = &model.bounds;
    let vxy = 4.0 * b.half[0].min(b.half[1]) / (model.grid.nx.min(model.grid.ny) - 1) as f64;
    let vz = (b.z1 - b.z0) / (model.grid.nz - 1) as f64;
    vxy.min(vz) * model.step_voxels as f64
}

impl GridModel {
    /// Occupancy pruning: marks the cells whose eight corners all have a
    /// step opacity below `prune_alpha` (no sample inside can reach it:
    /// trilinear raw density lies between its corners', and the activation is
    /// monotone).
    fn mark_empty(&mut self) {
        if self.prune_alpha <= 0.0 {
            self.empty = None;
            return;
        }
        let g = &self.grid;
        let off = g.corner_offsets();
        let limit = shift_for(self.prune_alpha, self.step_voxels) - self.shift;
        let mut empty = vec![false; g.voxels()];
        for z in 0..g.nz - 1 {
            for y in 0..g.ny - 1 {
                for x in 0..g.nx - 1 {
                    let base = (z * g.ny + y) * g.nx + x;
                    empty[base] = off.iter().all(|o| g.data[(base + o) * 4] < limit);
                }
            }
        }
        self.empty = Some(empty);
    }

    /// Marches one ray; fills `samples` (when given) for the backward pass.
    /// Returns colour, expected depth, opacity.
    fn march(
        &self,
        o: &Point3<f64>,
        d: &Vector3<f64>,
        mut samples: Option<&mut Vec<Sample>>,
    ) -> ([f32; 3], f32, f32) {
        let b = &self.bounds;
        if let Some(s) = samples.as_deref_mut() {
            s.clear();
        }
        if d.z > -1e-6 {
            return ([0.0; 3], 0.0, 0.0);
        }
        let t_in = ((b.z1 - o.z) / d.z).max(0.0);
        let t_out = (b.z0 - o.z) / d.z;
        if t_out <= t_in {
            return ([0.0; 3], 0.0, 0.0);
        }
        let base_step = world_step(self);
        let off = self.grid.corner_offsets();
        let mut t = t_in + base_step * 0.5;
        let (mut trans, mut rgb, mut depth) = (1.0f32, [0.0f32; 3], 0.0f32);
        let mut n = 0;
        let span = (t_out - t_in) as f32;
        while t < t_out && trans > 5e-3 && n < 1024 {
            n += 1;
            let p = o + d * t;
            let (g, stretch) = self.grid.coords(b, &p);
            let (base, f) = self.grid.cell(g);
            let dt = base_step * stretch.min(64.0);
            if self.empty.as_ref().is_some_and(|e| e[base]) {
                t += dt;
                continue;
            }
            let w = Grid::weights(f);
            let raw = self.grid.sample(base, &w, &off);
            let sigma = softplus(raw[0] + self.shift);
            let alpha = 1.0 - (-sigma * self.step_voxels).exp();
            let color = [sigmoid(raw[1]), sigmoid(raw[2]), sigmoid(raw[3])];
            let wgt = trans * alpha;
            for c in 0..3 {
                rgb[c] += wgt * color[c];
            }
            depth += wgt * t as f32;
            if let Some(s) = samples.as_deref_mut() {
                s.push(Sample {
                    s: (t - t_in) as f32 / span,
                    ds: dt as f32 / span,
                    base,
                    w,
                    raw,
                    alpha,
                    trans,
                    color,
                });
            }
            trans *= 1.0 - alpha;
            t += dt;
        }
        (rgb, depth, 1.0 - trans)
    }

    /// Occupied voxels (opacity of one step ≥ `min_alpha`): centre in
    /// `base_link` metres and colour.
    pub fn occupied(&self, min_alpha: f32) -> Vec<([f32; 3], [u8; 3])> {
        let g = &self.grid;
        let b = &self.bounds;
        let uncontract = |c: f64| {
            if c.abs() <= 1.0 {
                c
            } else {
                c.signum() / (2.0 - c.abs()).max(1e-3)
            }
        };
        let mut points = Vec::new();
        for z in 0..g.nz {
            for y in 0..g.ny {
                for x in 0..g.nx {
                    let i = ((z * g.ny + y) * g.nx + x) * 4;
                    let alpha = 1.0 - (-softplus(g.data[i] + self.shift) * self.step_voxels).exp();
                    if alpha < min_alpha {
                        continue;
                    }
                    let ux = uncontract(x as f64 / (g.nx - 1) as f64 * 4.0 - 2.0);
                    let uy = uncontract(y as f64 / (g.ny - 1) as f64 * 4.0 - 2.0);
                    let p = [
                        b.center[0] + ux * b.half[0],
                        b.center[1] + uy * b.half[1],
                        b.z0 + z as f64 / (g.nz - 1) as f64 * (b.z1 - b.z0),
                    ];
                    let c = [
                        sigmoid(g.data[i + 1]),
                        sigmoid(g.data[i + 2]),
                        sigmoid(g.data[i + 3]),
                    ]
                    .map(|v| (v * 255.0).round() as u8);
                    points.push((p.map(|v| v as f32), c));
                }
            }
        }
        points
    }

    /// Exports occupied voxels (opacity of one step ≥ `min_alpha`) as an ASCII coloured point-cloud PLY.
    pub fn export_ply(&self, path: &Path, min_alpha: f32) -> Result<usize, ReconError> {
        let points = self.occupied(min_alpha);
        let mut text = format!(
            "ply\nformat ascii 1.0\ncomment PrefView grid reconstruction, base_link metres\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n",
            points.len()
        );
        for (p, c) in &points {
            text += &format!(
                "{:.5} {:.5} {:.5} {} {} {}\n",
                p[0], p[1], p[2], c[0], c[1], c[2]
            );
        }
        std::fs::write(path, text).map_err(|e| ReconError::File {
            path: path.into(),
            reason: e.to_string(),
        })?;
        Ok(points.len())
    }
}

impl SceneModel for GridModel {
    fn backend(&self) -> &str {
        "grid"
    }

    /// Occupied voxels of the inner box (the contracted shell beyond it is
    /// the background, hundreds of metres away once uncontracted).
    fn points(&self) -> Vec<([f32; 3], [u8; 3])> {
        let b = &self.bounds;
        let inside = |v: f32, c: f64, h: f64| (v as f64 - c).abs() <= h * 1.0001;
        self.occupied(0.3)
            .into_iter()
            .filter(|(p, _)| {
                inside(p[0], b.center[0], b.half[0]) && inside(p[1], b.center[1], b.half[1])
            })
            .collect()
    }

    fn render(&self, world_from_camera: &Isometry3<f64>, k: &CameraIntrinsics) -> Rendered {
        let (w, h) = (k.width as usize, k.height as usize);
        let mut rgb = vec![0u8; w * h * 3];
        let mut depth = vec![0f32; w * h];
        let mut opacity = vec![0f32; w * h];
        rgb.par_chunks_mut(w * 3)
            .zip(depth.par_chunks_mut(w))
            .zip(opacity.par_chunks_mut(w))
            .enumerate()
            .for_each(|(y, ((row, drow), orow))| {
                for x in 0..w {
                    let (o, d) = k.ray(world_from_camera, x as f64 + 0.5, y as f64 + 0.5);
                    let (c, dep, op) = self.march(&o, &d, None);
                    for ch in 0..3 {
                        row[x * 3 + ch] = (c[ch].clamp(0.0, 1.0) * 255.0).round() as u8;
                    }
                    drow[x] = dep;
                    orow[x] = op;
                }
            });
        Rendered {
            width: k.width,
            height: k.height,
            rgb,
            depth,
            opacity,
        }
    }

    fn save(&self, path: &Path) -> Result<(), ReconError> {
        let g = &self.grid;
        let bytes: Vec<u8> = g.data.iter().flat_map(|v| v.to_le_bytes()).collect();
        let view = safetensors::tensor::TensorView::new(
            safetensors::Dtype::F32,
            vec![g.nz, g.ny, g.nx, 4],
            &bytes,
        )
        .map_err(|e| ReconError::File {
            path: path.into(),
            reason: e.to_string(),
        })?;
        let meta = HashMap::from([
            ("format".to_string(), "prefview-grid-1".to_string()),
            (
                "bounds".to_string(),
                serde_json::to_string(&self.bounds).unwrap(),
            ),
            ("step_voxels".to_string(), self.step_voxels.to_string()),
            ("shift".to_string(), self.shift.to_string()),
            ("prune_alpha".to_string(), self.prune_alpha.to_string()),
        ]);
        safetensors::serialize_to_file([("grid", view)], Some(meta), path).map_err(|e| {
            ReconError::File {
                path: path.into(),
                reason: e.to_string(),
            }
        })
    }
}

/// Per-chunk gradient buffer with the list of voxels it touched.
struct GradChunk {
    grad: Vec<f32>,
    stamp: Vec<u32>,
    touched: Vec<u32>,
    samples: Vec<Sample>,
    dlw: Vec<f32>,
    loss: f64,
    distortion: f32,
}

impl GradChunk {
    fn new(voxels: usize) -> Self {
        Self {
            grad: vec![0.0; voxels * 4],
            stamp: vec![0; voxels],
            touched: Vec::new(),
            samples: Vec::new(),
            dlw: Vec::new(),
            loss: 0.0,
            distortion: 0.0,
        }
    }
}

/// One training ray: origin, direction, target colour, loss weight.
struct TrainRay {
    o: Point3<f64>,
    d: Vector3<f64>,
    rgb: [f32; 3],
    weight: f32,
}

/// Forward and backward pass of one ray: adds d(loss)/d(raw grid values) into `ch`.
fn accumulate_ray(
    model: &GridModel,
    r: &TrainRay,
    wsum: f32,
    ch: &mut GradChunk,
    gen: u32,
    off: &[usize; 8],
) {
    let mut samples = std::mem::take(&mut ch.samples);
    let (c, _, _) = model.march(&r.o, &r.d, Some(&mut samples));
    let diff = [c[0] - r.rgb[0], c[1] - r.rgb[1], c[2] - r.rgb[2]];
    ch.loss += (r.weight * (diff[0] * diff[0] + diff[1] * diff[1] + diff[2] * diff[2])) as f64;
    let dl = diff.map(|x| 2.0 * r.weight * x / wsum);
    // Distortion loss λ·(Σᵢⱼ wᵢwⱼ|sᵢ − sⱼ| + ⅓ Σᵢ wᵢ² δᵢ) and its gradient in
    // each weight wᵢ, with prefix sums (DVGOv2).
    let lambda = ch.distortion * r.weight / wsum;
    let mut dlw = std::mem::take(&mut ch.dlw);
    dlw.clear();
    if lambda > 0.0 {
        let (wt, st): (f32, f32) = samples
            .iter()
            .map(|s| (s.trans * s.alpha, s.trans * s.alpha * s.s))
            .fold((0.0, 0.0), |a, b| (a.0 + b.0, a.1 + b.1));
        let (mut wl, mut sl, mut loss) = (0f32, 0f32, 0f32);
        for s in samples.iter() {
            let w = s.trans * s.alpha;
            let (wr, sr) = (wt - wl - w, st - sl - w * s.s);
            let pair = s.s * wl - sl + sr - s.s * wr;
            loss += w * pair + w * w * s.ds / 3.0;
            dlw.push(lambda * (2.0 * pair + 2.0 / 3.0 * w * s.ds));
            wl += w;
            sl += w * s.s;
        }
        ch.loss += (lambda * loss * wsum) as f64;
    }
    // Backward: `rest` is the colour composited after sample i; `later` the
    // distortion gradient carried by the weights after it.
    let mut rest = [0f32; 3];
    let mut later = 0f32;
    for (i, s) in samples.iter().enumerate().rev() {
        let wi = s.trans * s.alpha;
        let mut g = [0f32; 4];
        let mut dsigma = 0.0;
        if let Some(&d) = dlw.get(i) {
            dsigma += d * s.trans * (1.0 - s.alpha) - later;
            later += d * wi;
        }
        for c in 0..3 {
            let cc = s.color[c];
            g[c + 1] = dl[c] * wi * cc * (1.0 - cc);
            dsigma += dl[c] * (s.trans * (1.0 - s.alpha) * cc - rest[c]);
            rest[c] += wi * cc;
        }
        g[0] = dsigma * model.step_voxels * sigmoid(s.raw[0] + model.shift);
        for k in 0..8 {
            let vox = s.base + off[k];
            if ch.stamp[vox] != gen {
                ch.stamp[vox] = gen;
                ch.touched.push(vox as u32);
            }
            let gi = &mut ch.grad[vox * 4..vox * 4 + 4];
            for c in 0..4 {
                gi[c] += s.w[k] * g[c];
            }
        }
    }
    ch.samples = samples;
    ch.dlw = dlw;
}

/// The grid backend.
#[derive(Debug, Clone, Default)]
pub struct GridReconstructor {
    pub config: GridConfig,
}

/// Fixed number of ray chunks (each with its own gradient buffer): the merge
/// order, and so the result, does not depend on the number of threads.
const CHUNKS: usize = 2;

impl GridReconstructor {
    fn train(
        &self,
        model: &mut GridModel,
        rays: &[TrainRay],
        iters: std::ops::Range<u32>,
        control: &JobControl,
        rng: &mut ChaCha8Rng,
    ) -> Result<(), ReconError> {
        let cfg = &self.config;
        let nvox = model.grid.voxels();
        let mut chunks: Vec<GradChunk> = (0..CHUNKS)
            .map(|_| GradChunk {
                distortion: cfg.distortion_weight,
                ..GradChunk::new(nvox)
            })
            .collect();
        let mut m = vec![0f32; nvox * 4];
        let mut v = vec![0f32; nvox * 4];
        let mut stamp = vec![0u32; nvox];
        let mut touched: Vec<u32> = Vec::new();
        let (b1, b2, eps) = (0.9f32, 0.99f32, 1e-8f32);
        let total = cfg.iterations.max(1) as f32;
        let off = model.grid.corner_offsets();
        let batch = cfg.batch_rays as usize;
        for (step, it) in iters.clone().enumerate() {
            if control.cancelled() {
                return Err(ReconError::Cancelled);
            }
            let gen = step as u32 + 1;
            let idx: Vec<usize> = (0..batch)
                .map(|_| rng.random_range(0..rays.len()))
                .collect();
            let wsum: f32 = idx.iter().map(|&i| rays[i].weight).sum();
            let per = batch.div_ceil(CHUNKS);
            let frozen = &*model;
            let t_rays = std::time::Instant::now();
            chunks.par_iter_mut().enumerate().for_each(|(ci, ch)| {
                ch.loss = 0.0;
                for &ri in idx.iter().skip(ci * per).take(per) {
                    accumulate_ray(frozen, &rays[ri], wsum, ch, gen, &off);
                }
            });
            let rays_s = t_rays.elapsed().as_secs_f64();
            let t_rest = std::time::Instant::now();
            // Union of the touched voxels, sorted so that the merge, the TV term
            // and Adam walk memory in order.
            touched.clear();
            for ch in chunks.iter_mut() {
                for &vox in &ch.touched {
                    if stamp[vox as usize] != gen {
                        stamp[vox as usize] = gen;
                        touched.push(vox);
                    }
                }
                ch.touched.clear();
            }
            touched.sort_unstable();
            let t = (step + 1) as i32;
            let (bc1, bc2) = (1.0 - b1.powi(t), 1.0 - b2.powi(t));
            let lr = cfg.learning_rate * (1.0 - 0.7 * it as f32 / total);
            let g = &mut model.grid;
            let (nx, ny, nz) = (g.nx, g.ny, g.nz);
            let (sx, sy, sz) = (1isize, nx as isize, (nx * ny) as isize);
            for &vox in &touched {
                let vox = vox as usize;
                let i0 = vox * 4;
                let mut gsum = [0f32; 4];
                for ch in chunks.iter_mut() {
                    for c in 0..4 {
                        gsum[c] += ch.grad[i0 + c];
                        ch.grad[i0 + c] = 0.0;
                    }
                }
                if cfg.tv_weight > 0.0 {
                    // Total variation on density (6-neighbourhood).
                    let (x, y, z) = (vox % nx, (vox / nx) % ny, vox / (nx * ny));
                    let d0 = g.data[i0];
                    let mut tv = 0.0;
                    for (ok, o) in [
                        (x > 0, -sx),
                        (x + 1 < nx, sx),
                        (y > 0, -sy),
                        (y + 1 < ny, sy),
                        (z > 0, -sz),
                        (z + 1 < nz, sz),
                    ] {
                        if ok {
                            tv += d0 - g.data[(vox as isize + o) as usize * 4];
                        }
                    }
                    gsum[0] += cfg.tv_weight * tv;
                }
                for c in 0..4 {
                    let i = i0 + c;
                    let gi = gsum[c];
                    m[i] = b1 * m[i] + (1.0 - b1) * gi;
                    v[i] = b2 * v[i] + (1.0 - b2) * gi * gi;
                    g.data[i] -= lr * (m[i] / bc1) / ((v[i] / bc2).sqrt() + eps);
                }
            }
            control.set_progress(it as f32 / total);
            if it % 50 == 0 && std::env::var_os("PREFVIEW_GRID_TRACE").is_some() {
                let loss: f64 = chunks.iter().map(|c| c.loss).sum::<f64>() / wsum as f64;
                let samples: usize = chunks.iter().map(|c| c.samples.capacity()).sum();
                eprintln!(
                    "iteration {it}: loss {loss:.5} (psnr {:.2}), touched {}, rays {:.1} ms, update {:.1} ms, sample cap {samples}",
                    -10.0 * (loss / 3.0).log10(),
                    touched.len(),
                    rays_s * 1e3,
                    t_rest.elapsed().as_secs_f64() * 1e3
                );
            }
        }
        Ok(())
    }
}

impl Reconstructor for GridReconstructor {
    fn name(&self) -> &str {
        "grid"
    }

    fn fit(&self, views: &[View], control: &JobControl) -> Result<Box<dyn SceneModel>, ReconError> {
        if views.len() < 2 {
            return Err(ReconError::TooFewCaptures { got: views.len() });
        }
        let cfg = &self.config;
        let bounds = Bounds::from_views(views, cfg);
        let mut rays = Vec::new();
        for v in views {
            let k = &v.intrinsics;
            for y in 0..k.height as usize {
                for x in 0..k.width as usize {
                    let (o, d) = v.ray(x as f64 + 0.5, y as f64 + 0.5);
                    let i = (y * k.width as usize + x) * 3;
                    let inside = v
                        .mask
                        .as_ref()
                        .is_some_and(|m| m[y * k.width as usize + x] > 0);
                    rays.push(TrainRay {
                        o,
                        d,
                        rgb: [
                            v.rgb[i] as f32 / 255.0,
                            v.rgb[i + 1] as f32 / 255.0,
                            v.rgb[i + 2] as f32 / 255.0,
                        ],
                        weight: if inside { cfg.roi_weight } else { 1.0 },
                    });
                }
            }
        }
        let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
        let fine = (
            2 * cfg.inner_voxels as usize + 1,
            2 * cfg.inner_voxels as usize + 1,
            cfg.z_voxels as usize + 1,
        );
        let coarse = (fine.0 / 2 + 1, fine.1 / 2 + 1, fine.2 / 2 + 1);
        let coarse_iters = cfg.coarse_iterations.min(cfg.iterations);
        let mut model = GridModel {
            grid: Grid::new(coarse.0, coarse.1, coarse.2),
            bounds,
            step_voxels: cfg.step_voxels,
            shift: shift_for(cfg.init_alpha, cfg.step_voxels),
            empty: None,
            prune_alpha: cfg.prune_alpha,
        };
        if cfg.floor_prior {
            // An opaque grey floor at the slab's bottom: rays that find no
            // surface end on it instead of in the background.
            let raw = shift_for(0.5, cfg.step_voxels) - model.shift;
            let g = &mut model.grid;
            for i in 0..g.nx * g.ny {
                g.data[i * 4] = raw;
            }
        }
        if coarse_iters > 0 {
            self.train(&mut model, &rays, 0..coarse_iters, control, &mut rng)?;
            model.grid = model.grid.resampled(fine.0, fine.1, fine.2);
        } else {
            model.grid = Grid::new(fine.0, fine.1, fine.2);
        }
        model.mark_empty();
        self.train(
            &mut model,
            &rays,
            coarse_iters..cfg.iterations,
            control,
            &mut rng,
        )?;
        // The saved model's mask is what `load` recomputes from the final densities.
        model.mark_empty();
        Ok(Box::new(model))
    }

    fn load(&self, path: &Path) -> Result<Box<dyn SceneModel>, ReconError> {
        let err = |reason: String| ReconError::File {
            path: path.into(),
            reason,
        };
        let bytes = std::fs::read(path).map_err(|e| err(e.to_string()))?;
        let st = safetensors::SafeTensors::deserialize(&bytes)
            .map_err(|e| err(format!("not a safetensors file: {e}")))?;
        let (_, meta) =
            safetensors::SafeTensors::read_metadata(&bytes).map_err(|e| err(e.to_string()))?;
        let meta = meta.metadata().clone().unwrap_or_default();
        if meta.get("format").map(String::as_str) != Some("prefview-grid-1") {
            return Err(err(
                "not a PrefView grid model (metadata format != prefview-grid-1)".into(),
            ));
        }
        let bounds: Bounds =
            serde_json::from_str(meta.get("bounds").ok_or_else(|| err("no bounds".into()))?)
                .map_err(|e| err(e.to_string()))?;
        let step_voxels: f32 = meta
            .get("step_voxels")
            .and_then(|s| s.parse().ok())
            .ok_or_else(|| err("no step_voxels".into()))?;
        let t = st.tensor("grid").map_err(|e| err(e.to_string()))?;
        let shape = t.shape().to_vec();
        if shape.len() != 4 || shape[3] != 4 || t.dtype() != safetensors::Dtype::F32 {
            return Err(err(format!(
                "grid tensor has shape {shape:?} and dtype {:?}, want [nz, ny, nx, 4] f32",
                t.dtype()
            )));
        }
        let data: Vec<f32> = t
            .data()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        let number = |key: &str, default: f32| {
            meta.get(key)
                .map(|v| {
                    v.parse::<f32>()
                        .map_err(|_| err(format!("metadata {key} = {v:?} is not a number")))
                })
                .unwrap_or(Ok(default))
        };
        let mut model = GridModel {
            grid: Grid {
                nx: shape[2],
                ny: shape[1],
                nz: shape[0],
                data,
            },
            bounds,
            step_voxels,
            shift: number("shift", LEGACY_SHIFT)?,
            empty: None,
            prune_alpha: number("prune_alpha", 0.0)?,
        };
        model.mark_empty();
        Ok(Box::new(model))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The loss of one ray as `accumulate_ray` computes it (colour, plus the
    /// distortion term when `distortion > 0`), and its gradient.
    fn ray_loss(model: &GridModel, r: &TrainRay, distortion: f32) -> (f64, GradChunk) {
        let mut ch = GradChunk {
            distortion,
            ..GradChunk::new(model.grid.voxels())
        };
        let off = model.grid.corner_offsets();
        accumulate_ray(model, r, 1.0, &mut ch, 1, &off);
        (ch.loss, ch)
    }

    /// Checks the gradient of one ray's loss; returns the loss.
    fn check_gradient(distortion: f32) -> f64 {
        let bounds = Bounds {
            center: [0.0, 0.0],
            half: [0.1, 0.1],
            z0: 0.0,
            z1: 0.05,
        };
        let mut grid = Grid::new(9, 9, 5);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for v in grid.data.iter_mut() {
            *v = rng.random_range(-1.0..3.0);
        }
        let mut model = GridModel {
            grid,
            bounds,
            step_voxels: 0.5,
            shift: LEGACY_SHIFT,
            empty: None,
            prune_alpha: 0.0,
        };
        let r = TrainRay {
            o: Point3::new(0.01, -0.02, 0.3),
            d: Vector3::new(0.05, 0.1, -1.0).normalize(),
            rgb: [0.2, 0.5, 0.7],
            weight: 1.0,
        };
        let (loss, ch) = ray_loss(&model, &r, distortion);
        let (mut checked, mut big) = (0, 0);
        for &vox in ch.touched.iter().take(40) {
            for c in 0..4 {
                let i = vox as usize * 4 + c;
                let h = 1e-2f32;
                let orig = model.grid.data[i];
                model.grid.data[i] = orig + h;
                let lp = ray_loss(&model, &r, distortion).0;
                model.grid.data[i] = orig - h;
                let lm = ray_loss(&model, &r, distortion).0;
                model.grid.data[i] = orig;
                let numeric = (lp - lm) / (2.0 * h as f64);
                let analytic = ch.grad[i] as f64;
                assert!(
                    (numeric - analytic).abs() < 2e-3 + 0.05 * numeric.abs(),
                    "voxel {vox} channel {c}: numeric {numeric}, analytic {analytic}"
                );
                checked += 1;
                big += (numeric.abs() > 1e-3) as usize;
            }
        }
        assert!(
            checked > 20 && big > 5,
            "{checked} checked, {big} non-trivial"
        );
        loss
    }

    #[test]
    fn analytic_gradient_matches_finite_differences() {
        check_gradient(0.0);
    }

    #[test]
    fn distortion_loss_gradient_matches_finite_differences() {
        let with = check_gradient(0.5);
        // The term is there: the same ray costs more with it.
        let without = check_gradient(0.0);
        assert!(with > without + 1e-4, "{with} vs {without}");
    }
}

#[cfg(test)]
mod job_tests {
    use super::*;
    use crate::ReconJob;
    use std::sync::Arc;

    fn small() -> GridReconstructor {
        GridReconstructor {
            config: GridConfig {
                inner_voxels: 32,
                z_voxels: 8,
                iterations: 150,
                coarse_iterations: 30,
                batch_rays: 2048,
                // The floor prior would export as a layer under the plane.
                floor_prior: false,
                ..Default::default()
            },
        }
    }

    #[test]
    fn fit_is_deterministic_and_survives_save_and_load() {
        let views = crate::test_scenes::checker_views(4);
        let b = small();
        let m1 = b.fit(&views, &JobControl::default()).unwrap();
        let m2 = b.fit(&views, &JobControl::default()).unwrap();
        let k = views[0].intrinsics;
        let (r1, r2) = (
            m1.render(&views[0].world_from_camera, &k),
            m2.render(&views[0].world_from_camera, &k),
        );
        assert_eq!(r1.rgb, r2.rgb, "same seed, different result");
        let dir = std::env::temp_dir().join(format!("prefview-grid-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("m.safetensors");
        m1.save(&path).unwrap();
        let back = b.load(&path).unwrap();
        assert_eq!(back.render(&views[0].world_from_camera, &k).rgb, r1.rgb);
        // It learned something: better than a grey image.
        let p = crate::metrics::psnr(&r1.rgb, &views[0].rgb, None).unwrap();
        let grey = crate::metrics::psnr(&vec![128u8; r1.rgb.len()], &views[0].rgb, None).unwrap();
        assert!(p > grey + 5.0, "psnr {p} vs grey {grey}");
        assert!(
            r1.opacity.iter().sum::<f32>() / r1.opacity.len() as f32 > 0.8,
            "the plane is not opaque"
        );
        std::fs::write(&path, b"not a model").unwrap();
        let err = b.load(&path).err().expect("garbage loads").to_string();
        assert!(err.contains("m.safetensors"), "{err}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn occupied_voxels_export_as_ply() {
        let views = crate::test_scenes::checker_views(3);
        let m = small().fit(&views, &JobControl::default()).unwrap();
        let m = m.as_ref() as *const dyn SceneModel as *const GridModel;
        let dir = std::env::temp_dir().join(format!("prefview-ply-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let n = unsafe { &*m }.export_ply(&dir.join("m.ply"), 0.3).unwrap();
        let text = std::fs::read_to_string(dir.join("m.ply")).unwrap();
        assert!(
            n > 50
                && text.starts_with("ply\nformat ascii 1.0")
                && text.contains(&format!("element vertex {n}"))
        );
        // The points sit on the plane the views saw.
        let zs: Vec<f64> = text
            .lines()
            .skip_while(|l| *l != "end_header")
            .skip(1)
            .map(|l| l.split(' ').nth(2).unwrap().parse().unwrap())
            .collect();
        let mean = zs.iter().sum::<f64>() / zs.len() as f64;
        assert!(mean.abs() < 0.02, "mean z {mean}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn background_job_reports_progress_saves_and_can_be_cancelled() {
        let dir = std::env::temp_dir().join(format!("prefview-job-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let b: Arc<dyn Reconstructor> = Arc::new(small());
        let job = ReconJob::spawn(
            b.clone(),
            crate::test_scenes::checker_views(3),
            dir.join("a.safetensors"),
        );
        let model = job.wait().unwrap();
        assert!(dir.join("a.safetensors").exists());
        assert_eq!(model.backend(), "grid");
        let slow: Arc<dyn Reconstructor> = Arc::new(GridReconstructor {
            config: GridConfig {
                iterations: 100_000,
                ..small().config
            },
        });
        let job = ReconJob::spawn(
            slow,
            crate::test_scenes::checker_views(3),
            dir.join("b.safetensors"),
        );
        while job.progress() == 0.0 && !job.is_finished() {
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
        job.cancel();
        assert!(matches!(job.wait(), Err(ReconError::Cancelled)));
        assert!(!dir.join("b.safetensors").exists());
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn too_few_views_is_a_clear_error() {
        let err = small()
            .fit(
                &crate::test_scenes::checker_views(1),
                &JobControl::default(),
            )
            .err()
            .unwrap();
        assert!(
            matches!(err, ReconError::TooFewCaptures { got: 1 }),
            "{err}"
        );
    }
}
