//! The CPU 3D Gaussian splatting backend (`recon.backend = "gaussians"`, the
//! paper's 3DGS column): anisotropic Gaussians with degree-1 SH colour, the
//! tile rasteriser of [`raster`] with its analytic backward pass, Adam,
//! densification (clone / split / prune) and opacity reset, DropGaussian for
//! sparse views (Park et al. 2025: random drops, opacity rescaled by 1/(1−r)).
//!
//! No COLMAP: the Gaussians start on the plane through the views' look-at
//! point, one per few pixels of every view, where that pixel's ray meets it,
//! with the pixel's colour and its footprint as scale. Models are saved as
//! the reference implementation's PLY ([`ply`]), which splat viewers open.
//!
//! Deterministic for a seed: rayon over Gaussians and tiles with per-tile
//! buffers merged in order (see [`raster`]), and one seeded RNG.

pub mod ply;
pub mod raster;

use std::path::Path;

use nalgebra::{Isometry3, UnitQuaternion, Vector3};
use protocol::CameraIntrinsics;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use raster::{Camera, Gaussian, MEAN, OPACITY, P, ROT, SCALE, SH, SH_C0};

use super::{JobControl, ReconError, Reconstructor, Rendered, SceneModel, View};

/// Knobs of the Gaussian backend (config `[recon.gaussians]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GaussianConfig {
    /// Optimisation steps; each renders one training view whole.
    pub iterations: u32,
    /// About this many initial Gaussians a view: one a block of pixels.
    pub init_per_view: u32,
    /// Opacity of the initial Gaussians.
    pub init_opacity: f32,
    /// Their scale: this fraction of their block's footprint (z: 0.3 of that).
    pub init_scale: f32,
    /// Adam learning rates: mean (times the scene extent; decays 100× over
    /// the fit), log-scale, quaternion, opacity logit, SH DC, SH degree 1.
    pub lr_mean: f32,
    pub lr_scale: f32,
    pub lr_rotation: f32,
    pub lr_opacity: f32,
    pub lr_sh_dc: f32,
    pub lr_sh_rest: f32,
    /// Densify every `densify_every` steps between `densify_from` and `densify_until`.
    pub densify_from: u32,
    pub densify_until: u32,
    pub densify_every: u32,
    /// Mean screen-space (NDC) position gradient above which a Gaussian is densified.
    pub densify_grad: f32,
    /// Densified Gaussians smaller than this fraction of the scene extent are
    /// cloned, larger ones split in two.
    pub percent_dense: f32,
    /// Densification stops growing beyond this many Gaussians.
    pub max_gaussians: u32,
    /// Gaussians below this opacity are pruned at each densification.
    pub prune_opacity: f32,
    /// Opacities are reset to at most 0.01 every this many steps (0: never).
    pub opacity_reset_every: u32,
    /// DropGaussian's final drop rate (it grows linearly from 0 over the fit; 0: off).
    pub drop_rate: f32,
    /// Loss weight of ROI pixels relative to the rest (1 = none).
    pub roi_weight: f32,
    /// Weight of the squared error next to the absolute one (L1 + w·L2).
    pub l2_weight: f32,
    /// Background colour behind the Gaussians, RGB 0–1; unset: the mean
    /// colour of the views (what lies beyond every view is most likely more
    /// of the same table).
    pub background: Option<[f32; 3]>,
    /// Where the Gaussians start: `grid` at the depth a quick voxel-grid fit
    /// of the same views gives each pixel (multi-view consistent, no COLMAP),
    /// `plane` on the horizontal plane through the look-at point.
    pub init: Init,
    /// Share of the image's tiles each step renders and learns from (a
    /// random subset; 1: the whole view).
    pub tile_fraction: f32,
    /// Seed of the view order and the drops.
    pub seed: u64,
}

impl Default for GaussianConfig {
    /// Sized for a 10-view segment at 320×240 in about half a minute on 2
    /// cores (`cargo bench -p learner-node --bench recon`); the reference
    /// implementation's rates, raised for a few hundred steps instead of 30,000.
    fn default() -> Self {
        Self {
            iterations: 300,
            init_per_view: 2100,
            init_opacity: 0.8,
            init_scale: 0.4,
            lr_mean: 4e-4,
            lr_scale: 1e-2,
            lr_rotation: 2e-3,
            lr_opacity: 0.05,
            lr_sh_dc: 0.02,
            lr_sh_rest: 2e-3,
            densify_from: 60,
            densify_until: 220,
            densify_every: 50,
            densify_grad: 2e-4,
            percent_dense: 0.01,
            max_gaussians: 200_000,
            prune_opacity: 0.005,
            opacity_reset_every: 0,
            drop_rate: 0.1,
            roi_weight: 2.0,
            l2_weight: 0.0,
            background: None,
            init: Init::Grid,
            tile_fraction: 0.5,
            seed: 0,
        }
    }
}

/// How the Gaussians are initialised (`[recon.gaussians] init`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Init {
    Grid,
    Plane,
}

/// The fitted model: the Gaussians and the background behind them.
#[derive(Debug, Clone)]
pub struct GaussianModel {
    pub gaussians: Vec<Gaussian>,
    pub background: [f32; 3],
}

impl GaussianModel {
    /// Renders to linear float RGB (what training compares).
    fn frame(
        &self,
        cam: &Camera,
        opacity_scale: Option<&[f32]>,
        active: Option<&[bool]>,
    ) -> (Vec<raster::Splat>, raster::Bins, raster::Frame) {
        let splats = raster::project(&self.gaussians, opacity_scale, cam);
        let bins = raster::bin(&splats, cam);
        let frame = raster::forward(&splats, &bins, cam, self.background, active);
        (splats, bins, frame)
    }
}

impl SceneModel for GaussianModel {
    fn backend(&self) -> &str {
        "gaussians"
    }

    /// Centres of the Gaussians at least 10 % opaque, coloured by their
    /// degree-0 harmonic (the colour seen from every side).
    fn points(&self) -> Vec<([f32; 3], [u8; 3])> {
        self.gaussians
            .iter()
            .filter(|g| super::sigmoid(g[OPACITY]) >= 0.1)
            .map(|g| {
                let c =
                    |a: usize| ((0.5 + SH_C0 * g[SH + a]).clamp(0.0, 1.0) * 255.0).round() as u8;
                ([g[MEAN], g[MEAN + 1], g[MEAN + 2]], [c(0), c(1), c(2)])
            })
            .collect()
    }

    fn render(&self, world_from_camera: &Isometry3<f64>, k: &CameraIntrinsics) -> Rendered {
        let cam = Camera::new(world_from_camera, k);
        let (_, _, f) = self.frame(&cam, None, None);
        let (w, h) = (cam.width, cam.height);
        let mut rgb = vec![0u8; w * h * 3];
        let mut depth = vec![0f32; w * h];
        for (i, c) in f.rgb.iter().enumerate() {
            for ch in 0..3 {
                rgb[i * 3 + ch] = (c[ch].clamp(0.0, 1.0) * 255.0).round() as u8;
            }
            // Camera z to distance along the ray, as the other backends give it.
            let (u, v) = ((i % w) as f32 + 0.5, (i / w) as f32 + 0.5);
            let (a, b) = ((u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy);
            depth[i] = f.depth[i] * (1.0 + a * a + b * b).sqrt();
        }
        Rendered {
            width: k.width,
            height: k.height,
            rgb,
            depth,
            opacity: f.trans.iter().map(|t| 1.0 - t).collect(),
        }
    }

    fn save(&self, path: &Path) -> Result<(), ReconError> {
        ply::write(path, &self.gaussians, self.background).map_err(|e| ReconError::File {
            path: path.into(),
            reason: e.to_string(),
        })
    }
}

/// The Gaussian splatting backend.
#[derive(Debug, Clone, Default)]
pub struct GaussianReconstructor {
    pub config: GaussianConfig,
}

/// Scene extent as the reference implementation takes it: 1.1 × the
/// largest distance of a camera from the cameras' mean.
fn scene_extent(views: &[View]) -> f32 {
    let n = views.len() as f64;
    let mean: Vector3<f64> = views
        .iter()
        .map(|v| v.world_from_camera.translation.vector)
        .sum::<Vector3<f64>>()
        / n;
    let r = views
        .iter()
        .map(|v| (v.world_from_camera.translation.vector - mean).norm())
        .fold(0.0, f64::max);
    (1.1 * r).max(0.05) as f32
}

/// One Gaussian a `stride`² block of pixels of every view (`init_per_view`
/// of them), with the colour of
/// that block of pixels, where its ray meets the scene: at the depth a quick
/// voxel-grid fit renders there (`Init::Grid`, where the grid is opaque), or
/// on the horizontal plane through the look-at point. Its scale is the
/// block's footprint at that depth, flattened along z.
fn initial_gaussians(
    views: &[View],
    cfg: &GaussianConfig,
    control: &JobControl,
) -> Result<Vec<Gaussian>, ReconError> {
    let z = super::look_at_point(views).z;
    let k0 = &views[0].intrinsics;
    let stride = ((k0.width * k0.height) as f64 / cfg.init_per_view.max(1) as f64)
        .sqrt()
        .round()
        .max(1.0) as u32;
    let grid = match cfg.init {
        Init::Grid => Some(
            super::grid::GridReconstructor {
                config: super::grid::GridConfig {
                    inner_voxels: 32,
                    z_voxels: 10,
                    iterations: 90,
                    coarse_iterations: 30,
                    batch_rays: 2048,
                    // Measured: the floor prior pulls the damage's depth down
                    // (ROI 28.5 dB against 34.0 without it, recon bench).
                    floor_prior: false,
                    ..Default::default()
                },
            }
            .fit(views, control)?,
        ),
        Init::Plane => None,
    };
    let logit = (cfg.init_opacity / (1.0 - cfg.init_opacity)).ln();
    let mut out = Vec::new();
    for v in views {
        let small = v.downsampled(stride);
        let k = &small.intrinsics;
        let depth = grid.as_ref().map(|g| g.render(&v.world_from_camera, k));
        for y in 0..k.height as usize {
            for x in 0..k.width as usize {
                let i = y * k.width as usize + x;
                let (o, d) = small.ray(x as f64 + 0.5, y as f64 + 0.5);
                let t = match &depth {
                    Some(r) if r.opacity[i] > 0.5 => (r.depth[i] / r.opacity[i]) as f64,
                    _ if d.z < -1e-3 => (z - o.z) / d.z,
                    _ => continue,
                };
                let p = o + d * t;
                let size = (t / k.fx) as f32 * cfg.init_scale;
                let mut g: Gaussian = [0.0; P];
                for a in 0..3 {
                    g[MEAN + a] = p[a] as f32;
                    g[SH + a] = (small.rgb[i * 3 + a] as f32 / 255.0 - 0.5) / SH_C0;
                }
                g[SCALE] = size.ln();
                g[SCALE + 1] = size.ln();
                g[SCALE + 2] = (size * 0.3).ln();
                g[ROT] = 1.0;
                g[OPACITY] = logit;
                out.push(g);
            }
        }
    }
    Ok(out)
}

/// The mean colour of the views.
fn mean_colour(views: &[View]) -> [f32; 3] {
    let mut sum = [0f64; 3];
    let mut n = 0usize;
    for v in views {
        for p in v.rgb.chunks_exact(3) {
            for c in 0..3 {
                sum[c] += p[c] as f64;
            }
            n += 1;
        }
    }
    sum.map(|s| (s / n.max(1) as f64 / 255.0) as f32)
}

/// Adam over all Gaussians' parameters, with one learning rate a parameter group.
struct Adam {
    m: Vec<Gaussian>,
    v: Vec<Gaussian>,
    step: i32,
}

impl Adam {
    fn new(n: usize) -> Self {
        Self {
            m: vec![[0.0; P]; n],
            v: vec![[0.0; P]; n],
            step: 0,
        }
    }

    fn update(&mut self, params: &mut [Gaussian], grads: &[Gaussian], lr: &[f32; P]) {
        self.step += 1;
        let (b1, b2, eps) = (0.9f32, 0.999f32, 1e-15f32);
        let (bc1, bc2) = (1.0 - b1.powi(self.step), 1.0 - b2.powi(self.step));
        params
            .par_iter_mut()
            .zip(grads.par_iter())
            .zip(self.m.par_iter_mut().zip(self.v.par_iter_mut()))
            .for_each(|((p, g), (m, v))| {
                for i in 0..P {
                    m[i] = b1 * m[i] + (1.0 - b1) * g[i];
                    v[i] = b2 * v[i] + (1.0 - b2) * g[i] * g[i];
                    p[i] -= lr[i] * (m[i] / bc1) / ((v[i] / bc2).sqrt() + eps);
                }
            });
    }

    /// Keeps the rows of `keep` (in order), then appends zeroed rows for `added` new ones.
    fn reshape(&mut self, keep: &[usize], added: usize) {
        let pick = |a: &[Gaussian]| -> Vec<Gaussian> {
            keep.iter()
                .map(|&i| a[i])
                .chain(std::iter::repeat_n([0.0; P], added))
                .collect()
        };
        self.m = pick(&self.m);
        self.v = pick(&self.v);
    }
}

fn max_scale(g: &Gaussian) -> f32 {
    g[SCALE].max(g[SCALE + 1]).max(g[SCALE + 2]).exp()
}

impl GaussianReconstructor {
    fn learning_rates(&self, extent: f32, progress: f32) -> [f32; P] {
        let c = &self.config;
        let mut lr = [0.0; P];
        // Exponential decay of the position rate to 1 % over the fit, as the reference does.
        let mean = c.lr_mean * extent * (0.01f32).powf(progress);
        for (i, r) in lr.iter_mut().enumerate() {
            *r = match i {
                MEAN..SCALE => mean,
                SCALE..ROT => c.lr_scale,
                ROT..OPACITY => c.lr_rotation,
                OPACITY => c.lr_opacity,
                i if i < SH + 3 => c.lr_sh_dc,
                _ => c.lr_sh_rest,
            };
        }
        lr
    }

    /// Clones or splits the Gaussians whose mean screen gradient is high, and
    /// prunes the transparent ones. Returns the rows kept (old indices) and the new ones.
    fn densify(
        &self,
        gs: &[Gaussian],
        grad_sum: &[f32],
        seen: &[u32],
        extent: f32,
        rng: &mut ChaCha8Rng,
    ) -> (Vec<usize>, Vec<Gaussian>) {
        let c = &self.config;
        let room = (c.max_gaussians as usize).saturating_sub(gs.len());
        let mut picked: Vec<(f32, usize)> = (0..gs.len())
            .filter(|&i| seen[i] > 0)
            .map(|i| (grad_sum[i] / seen[i] as f32, i))
            .filter(|(g, _)| *g >= c.densify_grad)
            .collect();
        // The steepest first where there is not room for all (a split adds one net).
        picked.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
        picked.truncate(room);
        let mut split = vec![false; gs.len()];
        let mut added = Vec::new();
        for &(_, i) in &picked {
            let g = gs[i];
            if max_scale(&g) <= c.percent_dense * extent {
                added.push(g);
            } else {
                split[i] = true;
                let q = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
                    g[ROT],
                    g[ROT + 1],
                    g[ROT + 2],
                    g[ROT + 3],
                ));
                let s = Vector3::new(g[SCALE].exp(), g[SCALE + 1].exp(), g[SCALE + 2].exp());
                for _ in 0..2 {
                    let n = Vector3::from_fn(|_, _| StandardNormal.sample(rng));
                    let off = q * s.component_mul(&n);
                    let mut h = g;
                    for a in 0..3 {
                        h[MEAN + a] += off[a];
                        h[SCALE + a] = (s[a] / 1.6).ln();
                    }
                    added.push(h);
                }
            }
        }
        let keep: Vec<usize> = (0..gs.len())
            .filter(|&i| !split[i] && raster::sigmoid(gs[i][OPACITY]) >= c.prune_opacity)
            .collect();
        (keep, added)
    }

    fn train(&self, views: &[View], control: &JobControl) -> Result<GaussianModel, ReconError> {
        let c = &self.config;
        let mut rng = ChaCha8Rng::seed_from_u64(c.seed);
        let extent = scene_extent(views);
        let mut model = GaussianModel {
            gaussians: initial_gaussians(views, c, control)?,
            background: c.background.unwrap_or_else(|| mean_colour(views)),
        };
        let mut adam = Adam::new(model.gaussians.len());
        let cams: Vec<Camera> = views
            .iter()
            .map(|v| Camera::new(&v.world_from_camera, &v.intrinsics))
            .collect();
        let targets: Vec<Vec<[f32; 3]>> = views
            .iter()
            .map(|v| {
                v.rgb
                    .chunks_exact(3)
                    .map(|p| [p[0], p[1], p[2]].map(|x| x as f32 / 255.0))
                    .collect()
            })
            .collect();
        let weights: Vec<Vec<f32>> = views
            .iter()
            .map(|v| {
                let n = (v.intrinsics.width * v.intrinsics.height) as usize;
                match &v.mask {
                    Some(m) => m
                        .iter()
                        .map(|&x| if x > 0 { c.roi_weight } else { 1.0 })
                        .collect(),
                    None => vec![1.0; n],
                }
            })
            .collect();
        let mut order: Vec<usize> = Vec::new();
        let n = model.gaussians.len();
        let (mut grad_sum, mut seen) = (vec![0f32; n], vec![0u32; n]);
        let total = c.iterations.max(1);
        let trace = std::env::var_os("PREFVIEW_GAUSSIANS_TRACE").is_some();
        for it in 0..c.iterations {
            let step_started = std::time::Instant::now();
            if control.cancelled() {
                return Err(ReconError::Cancelled);
            }
            if order.is_empty() {
                order = (0..views.len()).collect();
                for i in (1..order.len()).rev() {
                    order.swap(i, rng.random_range(0..=i));
                }
            }
            let vi = order.pop().unwrap();
            let cam = &cams[vi];
            let progress = it as f32 / total as f32;
            let rate = c.drop_rate * progress;
            let drops: Option<Vec<f32>> = (rate > 0.0).then(|| {
                (0..model.gaussians.len())
                    .map(|_| {
                        if rng.random::<f32>() < rate {
                            0.0
                        } else {
                            1.0 / (1.0 - rate)
                        }
                    })
                    .collect()
            });
            let active: Option<Vec<bool>> = (c.tile_fraction < 1.0).then(|| {
                let tiles = cam.width.div_ceil(raster::TILE) * cam.height.div_ceil(raster::TILE);
                (0..tiles)
                    .map(|_| rng.random::<f32>() < c.tile_fraction)
                    .collect()
            });
            let (splats, bins, frame) = model.frame(cam, drops.as_deref(), active.as_deref());
            let (tgt, wts) = (&targets[vi], &weights[vi]);
            let tiles_x = cam.width.div_ceil(raster::TILE);
            let on = |i: usize| {
                active.as_ref().is_none_or(|a| {
                    a[(i / cam.width / raster::TILE) * tiles_x + (i % cam.width) / raster::TILE]
                })
            };
            let wsum: f32 = wts
                .iter()
                .enumerate()
                .filter(|(i, _)| on(*i))
                .map(|(_, w)| w)
                .sum::<f32>()
                .max(1.0)
                * 3.0;
            let dl: Vec<[f32; 3]> = frame
                .rgb
                .iter()
                .zip(tgt)
                .zip(wts)
                .enumerate()
                .map(|(i, ((r, t), &w))| {
                    let w = if on(i) { w } else { 0.0 };
                    [0, 1, 2].map(|ch| {
                        let e = r[ch] - t[ch];
                        w * (e.signum() + 2.0 * c.l2_weight * e) / wsum
                    })
                })
                .collect();
            if trace && it % 50 == 0 {
                let mse: f32 = frame
                    .rgb
                    .iter()
                    .zip(tgt)
                    .map(|(r, t)| (0..3).map(|ch| (r[ch] - t[ch]).powi(2)).sum::<f32>())
                    .sum::<f32>()
                    / (3 * frame.rgb.len()) as f32;
                eprintln!(
                    "iteration {it}: view {vi}, psnr {:.2} dB, {} Gaussians, {} tile entries, {:.0} ms a step",
                    -10.0 * mse.log10(),
                    model.gaussians.len(),
                    bins.order.len(),
                    step_started.elapsed().as_secs_f64() * 1e3
                );
            }
            let sg = raster::backward_composite(&splats, &bins, cam, &frame, model.background, &dl);
            let mut grads = vec![[0.0f32; P]; model.gaussians.len()];
            raster::backward_project(
                &model.gaussians,
                &splats,
                drops.as_deref(),
                cam,
                &sg,
                &mut grads,
            );
            for (i, s) in splats.iter().enumerate() {
                if s.radius > 0.0 {
                    grad_sum[i] += raster::screen_grad_norm(&sg[i], cam);
                    seen[i] += 1;
                }
            }
            adam.update(
                &mut model.gaussians,
                &grads,
                &self.learning_rates(extent, progress),
            );
            let step = it + 1;
            if step >= c.densify_from
                && step <= c.densify_until
                && c.densify_every > 0
                && step % c.densify_every == 0
            {
                let (keep, added) =
                    self.densify(&model.gaussians, &grad_sum, &seen, extent, &mut rng);
                adam.reshape(&keep, added.len());
                model.gaussians = keep
                    .iter()
                    .map(|&i| model.gaussians[i])
                    .chain(added)
                    .collect();
                let n = model.gaussians.len();
                (grad_sum, seen) = (vec![0.0; n], vec![0; n]);
            }
            if c.opacity_reset_every > 0 && step % c.opacity_reset_every == 0 && step < total {
                let cap = (0.01f32 / 0.99).ln();
                for (g, (m, v)) in model
                    .gaussians
                    .iter_mut()
                    .zip(adam.m.iter_mut().zip(adam.v.iter_mut()))
                {
                    g[OPACITY] = g[OPACITY].min(cap);
                    (m[OPACITY], v[OPACITY]) = (0.0, 0.0);
                }
            }
            control.set_progress(step as f32 / total as f32);
        }
        Ok(model)
    }
}

impl Reconstructor for GaussianReconstructor {
    fn name(&self) -> &str {
        "gaussians"
    }

    fn fit(&self, views: &[View], control: &JobControl) -> Result<Box<dyn SceneModel>, ReconError> {
        if views.len() < 2 {
            return Err(ReconError::TooFewCaptures { got: views.len() });
        }
        Ok(Box::new(self.train(views, control)?))
    }

    fn model_extension(&self) -> &str {
        "ply"
    }

    fn load(&self, path: &Path) -> Result<Box<dyn SceneModel>, ReconError> {
        let (gaussians, background) = ply::read(path).map_err(|e| ReconError::File {
            path: path.into(),
            reason: e.to_string(),
        })?;
        Ok(Box::new(GaussianModel {
            gaussians,
            background: background.or(self.config.background).unwrap_or([0.0; 3]),
        }))
    }
}

#[cfg(test)]
mod tests;
