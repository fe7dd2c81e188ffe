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
pub mod tiled;

use std::path::Path;
use std::time::Instant;

use nalgebra::{Isometry3, UnitQuaternion, Vector3};
use protocol::CameraIntrinsics;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use raster::{Camera, Gaussian, MEAN, OPACITY, P, ROT, SCALE, SH, SH_C0};
use tiled::{RasterLevers, TilePlanes, TiledFrame, TILE_PX};

use super::{JobControl, ReconError, Reconstructor, Rendered, SceneModel, View};

/// Knobs of the Gaussian backend (config `[recon.gaussians]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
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
    /// Adam learning rate of the means, times the scene extent (decays 100×
    /// over the fit).
    pub lr_mean: f32,
    /// Adam learning rate of the log-scales.
    pub lr_scale: f32,
    /// Adam learning rate of the rotation quaternions.
    pub lr_rotation: f32,
    /// Adam learning rate of the opacity logits.
    pub lr_opacity: f32,
    /// Adam learning rate of the colours (SH degree 0).
    pub lr_sh_dc: f32,
    /// Adam learning rate of the SH degree-1 coefficients.
    pub lr_sh_rest: f32,
    /// First step at which Gaussians are densified.
    pub densify_from: u32,
    /// Last step at which Gaussians are densified.
    pub densify_until: u32,
    /// Densify every this many steps between `densify_from` and `densify_until`.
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
    /// Steps of the initialising grid's fit (a third of them coarse).
    pub init_grid_iterations: u32,
    /// Share of the image's tiles each step renders and learns from (a
    /// random subset; 1: the whole view).
    pub tile_fraction: f32,
    /// The first this many steps render and learn at half the views' size (coarse to fine).
    pub coarse_steps: u32,
    /// The rasteriser's levers.
    pub raster: RasterLevers,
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
            init_grid_iterations: 90,
            tile_fraction: 0.5,
            coarse_steps: 0,
            raster: RasterLevers::default(),
            seed: 0,
        }
    }
}

impl GaussianConfig {
    /// The quick fit of the same kind (oracle-greedy's candidate scoring):
    /// `steps` steps on views at 1/`downsample` of their size, as many
    /// initial Gaussians a pixel, the densification and coarse schedule
    /// scaled to the shorter fit.
    pub fn quick(&self, downsample: u32, steps: u32) -> Self {
        let f = downsample.max(1);
        let scale = |x: u32| ((x as u64 * steps as u64) / self.iterations.max(1) as u64) as u32;
        Self {
            iterations: steps,
            init_per_view: (self.init_per_view / (f * f)).max(64),
            densify_from: scale(self.densify_from),
            densify_until: scale(self.densify_until),
            densify_every: scale(self.densify_every).max(1),
            coarse_steps: scale(self.coarse_steps),
            // The initialising grid keeps its steps: shortened alike (90 → 18)
            // the quick fit took 1.4 s instead of 2.4 s but its ranking of
            // candidate sets fell from Spearman 0.51 to 0.26 (quick bench).
            ..self.clone()
        }
    }
}

/// How the Gaussians are initialised (`[recon.gaussians] init`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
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
    /// Renders to linear float RGB (what training compares), through the
    /// fast path: colour, camera-z depth, transmittance, row-major.
    fn frame(&self, cam: &Camera) -> (Vec<[f32; 3]>, Vec<f32>, Vec<f32>) {
        let levers = RasterLevers::default();
        let mut splats = Vec::new();
        raster::project_into(&self.gaussians, None, cam, &mut splats, None);
        let mut bins = raster::Bins::default();
        tiled::bin_into(
            &splats,
            cam,
            true,
            &mut tiled::BinScratch::default(),
            &mut bins,
        );
        let mut frame = TiledFrame::new(cam);
        tiled::forward(&splats, &bins, self.background, None, &levers, &mut frame);
        frame.to_rows()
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
        let (colour, z, trans) = self.frame(&cam);
        let (w, h) = (cam.width, cam.height);
        let mut rgb = vec![0u8; w * h * 3];
        let mut depth = vec![0f32; w * h];
        for (i, c) in colour.iter().enumerate() {
            for ch in 0..3 {
                rgb[i * 3 + ch] = (c[ch].clamp(0.0, 1.0) * 255.0).round() as u8;
            }
            // Camera z to distance along the ray, as the other backends give it.
            let (u, v) = ((i % w) as f32 + 0.5, (i / w) as f32 + 0.5);
            let (a, b) = ((u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy);
            depth[i] = z[i] * (1.0 + a * a + b * b).sqrt();
        }
        Rendered {
            width: k.width,
            height: k.height,
            rgb,
            depth,
            opacity: trans.iter().map(|t| 1.0 - t).collect(),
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
                    iterations: cfg.init_grid_iterations,
                    coarse_iterations: cfg.init_grid_iterations / 3,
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

    /// Fits the model and says where the time went ([`FitProfile`]).
    pub fn fit_profiled(
        &self,
        views: &[View],
        control: &JobControl,
    ) -> Result<(GaussianModel, FitProfile), ReconError> {
        if views.len() < 2 {
            return Err(ReconError::TooFewCaptures { got: views.len() });
        }
        self.train(views, control)
    }

    fn train(
        &self,
        views: &[View],
        control: &JobControl,
    ) -> Result<(GaussianModel, FitProfile), ReconError> {
        let c = &self.config;
        let levers = c.raster;
        let mut prof = FitProfile {
            lanes: if levers.simd { tiled::simd_lanes() } else { 1 },
            ..Default::default()
        };
        let mut clock = Instant::now();
        let mut rng = ChaCha8Rng::seed_from_u64(c.seed);
        let extent = scene_extent(views);
        let mut model = GaussianModel {
            gaussians: initial_gaussians(views, c, control)?,
            background: c.background.unwrap_or_else(|| mean_colour(views)),
        };
        let mut adam = Adam::new(model.gaussians.len());
        // Each view at full size and, for the coarse steps, at half.
        let levels: Vec<[Level; 2]> = views
            .iter()
            .map(|v| {
                [
                    Level::new(v, c.roi_weight),
                    Level::new(&v.downsampled(2), c.roi_weight),
                ]
            })
            .collect();
        prof.add(Stage::Init, &mut clock);
        let mut order: Vec<usize> = Vec::new();
        let n = model.gaussians.len();
        let (mut grad_sum, mut seen) = (vec![0f32; n], vec![0u32; n]);
        let total = c.iterations.max(1);
        let trace = std::env::var_os("PREFVIEW_GAUSSIANS_TRACE").is_some();
        let mut ws = Workspace::default();
        let mut drops: Vec<f32> = Vec::new();
        let mut active: Vec<bool> = Vec::new();
        for it in 0..c.iterations {
            let step_started = Instant::now();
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
            let level = &levels[vi][usize::from(it < c.coarse_steps)];
            let cam = &level.cam;
            let progress = it as f32 / total as f32;
            let rate = c.drop_rate * progress;
            let use_drops = rate > 0.0;
            if use_drops {
                drops.clear();
                drops.extend((0..model.gaussians.len()).map(|_| {
                    if rng.random::<f32>() < rate {
                        0.0
                    } else {
                        1.0 / (1.0 - rate)
                    }
                }));
            }
            let use_active = c.tile_fraction < 1.0;
            if use_active {
                active.clear();
                active
                    .extend((0..level.target.len()).map(|_| rng.random::<f32>() < c.tile_fraction));
            }
            let (drops_s, active_s) = (
                use_drops.then_some(&drops[..]),
                use_active.then_some(&active[..]),
            );
            prof.add(Stage::Other, &mut clock);
            if levers.reference {
                ws.reference_step(&model, drops_s, active_s, level, c, &mut prof, &mut clock);
            } else {
                ws.fast_step(&model, drops_s, active_s, level, c, &mut prof, &mut clock);
            }
            let sg = std::mem::take(&mut ws.sg);
            if trace && it % 50 == 0 {
                eprintln!(
                    "iteration {it}: view {vi}, {} Gaussians, {} tile entries, {:.0} ms a step",
                    model.gaussians.len(),
                    ws.bins.order.len(),
                    step_started.elapsed().as_secs_f64() * 1e3
                );
            }
            ws.grads.clear();
            ws.grads.resize(model.gaussians.len(), [0.0f32; P]);
            raster::backward_project(
                &model.gaussians,
                &ws.splats,
                drops_s,
                cam,
                &sg,
                (levers.keep_projection && !levers.reference).then_some(&ws.kept[..]),
                &mut ws.grads,
            );
            prof.add(Stage::BackwardProject, &mut clock);
            for (i, s) in ws.splats.iter().enumerate() {
                if s.radius > 0.0 {
                    grad_sum[i] += raster::screen_grad_norm(&sg[i], cam);
                    seen[i] += 1;
                }
            }
            ws.sg = sg;
            adam.update(
                &mut model.gaussians,
                &ws.grads,
                &self.learning_rates(extent, progress),
            );
            prof.add(Stage::Adam, &mut clock);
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
            prof.add(Stage::Densify, &mut clock);
            control.set_progress(step as f32 / total as f32);
        }
        prof.steps = c.iterations;
        prof.gaussians = model.gaussians.len();
        Ok((model, prof))
    }
}

/// One view as the fit reads it: its camera, and its colours and loss
/// weights in tile order (weight 0 on the padding beyond the image).
struct Level {
    cam: Camera,
    target: Vec<TilePlanes>,
    weight: Vec<[f32; TILE_PX]>,
}

impl Level {
    fn new(v: &View, roi_weight: f32) -> Self {
        let cam = Camera::new(&v.world_from_camera, &v.intrinsics);
        let rows: Vec<[f32; 3]> = v
            .rgb
            .chunks_exact(3)
            .map(|p| [p[0], p[1], p[2]].map(|x| x as f32 / 255.0))
            .collect();
        let target = tiled::to_tiles(&cam, &rows);
        let w: Vec<[f32; 3]> = match &v.mask {
            Some(m) => m
                .iter()
                .map(|&x| [if x > 0 { roi_weight } else { 1.0 }; 3])
                .collect(),
            None => vec![[1.0; 3]; rows.len()],
        };
        let weight = tiled::to_tiles(&cam, &w)
            .into_iter()
            .map(|p| p[0])
            .collect();
        Self {
            cam,
            target,
            weight,
        }
    }
}

/// A step's buffers, kept from step to step (no allocation once sizes settle).
#[derive(Default)]
struct Workspace {
    splats: Vec<raster::Splat>,
    kept: Vec<Option<raster::Projection>>,
    bins: raster::Bins,
    bin_scratch: tiled::BinScratch,
    frames: Vec<TiledFrame>,
    dl: Vec<TilePlanes>,
    entries: Vec<raster::SplatGrad>,
    sg: Vec<raster::SplatGrad>,
    grads: Vec<Gaussian>,
}

impl Workspace {
    /// The frame buffer for `cam`'s size.
    fn frame_index(&mut self, cam: &Camera) -> usize {
        match self
            .frames
            .iter()
            .position(|f| f.width == cam.width && f.height == cam.height)
        {
            Some(i) => i,
            None => {
                self.frames.push(TiledFrame::new(cam));
                self.frames.len() - 1
            }
        }
    }

    /// L1 (+ `l2_weight`·L2) over the active tiles' pixels, weighted: its
    /// gradient by pixel colour into `self.dl`, in tile order.
    fn loss(&mut self, fi: usize, level: &Level, active: Option<&[bool]>, c: &GaussianConfig) {
        let frame = &self.frames[fi];
        let on = |t: usize| active.is_none_or(|a| a[t]);
        let wsum: f32 = level
            .weight
            .iter()
            .enumerate()
            .filter(|(t, _)| on(*t))
            .map(|(_, w)| w.iter().sum::<f32>())
            .sum::<f32>()
            .max(1.0)
            * 3.0;
        self.dl.resize(frame.tiles.len(), [[0.0; TILE_PX]; 3]);
        let l2 = c.l2_weight;
        self.dl.par_iter_mut().enumerate().for_each(|(t, dl)| {
            if !on(t) {
                *dl = [[0.0; TILE_PX]; 3];
                return;
            }
            let (px, tgt, w) = (&frame.tiles[t], &level.target[t], &level.weight[t]);
            for ch in 0..3 {
                for p in 0..TILE_PX {
                    let e = px.rgb[ch][p] - tgt[ch][p];
                    dl[ch][p] = w[p] * (e.signum() + 2.0 * l2 * e) / wsum;
                }
            }
        });
    }

    #[allow(clippy::too_many_arguments)]
    fn fast_step(
        &mut self,
        model: &GaussianModel,
        drops: Option<&[f32]>,
        active: Option<&[bool]>,
        level: &Level,
        c: &GaussianConfig,
        prof: &mut FitProfile,
        clock: &mut Instant,
    ) {
        let cam = &level.cam;
        let lv = &c.raster;
        raster::project_into(
            &model.gaussians,
            drops,
            cam,
            &mut self.splats,
            lv.keep_projection.then_some(&mut self.kept),
        );
        prof.add(Stage::Project, clock);
        tiled::bin_into(
            &self.splats,
            cam,
            lv.depth_sort,
            &mut self.bin_scratch,
            &mut self.bins,
        );
        prof.add(Stage::Bin, clock);
        let fi = self.frame_index(cam);
        prof.forward_pairs += tiled::forward(
            &self.splats,
            &self.bins,
            model.background,
            active,
            lv,
            &mut self.frames[fi],
        );
        prof.add(Stage::Forward, clock);
        self.loss(fi, level, active, c);
        prof.add(Stage::Loss, clock);
        prof.backward_pairs += tiled::backward(
            &self.splats,
            &self.bins,
            &self.frames[fi],
            model.background,
            &self.dl,
            lv,
            &mut self.entries,
            &mut self.sg,
        );
        prof.add(Stage::Backward, clock);
    }

    /// Today's reference rasteriser ([`raster`]), row-major, for the levers' baseline.
    #[allow(clippy::too_many_arguments)]
    fn reference_step(
        &mut self,
        model: &GaussianModel,
        drops: Option<&[f32]>,
        active: Option<&[bool]>,
        level: &Level,
        c: &GaussianConfig,
        prof: &mut FitProfile,
        clock: &mut Instant,
    ) {
        let cam = &level.cam;
        self.splats = raster::project(&model.gaussians, drops, cam);
        prof.add(Stage::Project, clock);
        self.bins = raster::bin(&self.splats, cam);
        prof.add(Stage::Bin, clock);
        let f = raster::forward(&self.splats, &self.bins, cam, model.background, active);
        prof.add(Stage::Forward, clock);
        let fi = self.frame_index(cam);
        let tiles = tiled::to_tiles(cam, &f.rgb);
        for (px, t) in self.frames[fi].tiles.iter_mut().zip(tiles) {
            px.rgb = t;
        }
        self.loss(fi, level, active, c);
        let frame = &self.frames[fi];
        let mut dl_rows = vec![[0.0f32; 3]; cam.width * cam.height];
        for y in 0..cam.height {
            for x in 0..cam.width {
                let (t, p) = frame.locate(x, y);
                dl_rows[y * cam.width + x] = [0, 1, 2].map(|ch| self.dl[t][ch][p]);
            }
        }
        prof.add(Stage::Loss, clock);
        self.sg = raster::backward_composite(
            &self.splats,
            &self.bins,
            cam,
            &f,
            model.background,
            &dl_rows,
        );
        prof.add(Stage::Backward, clock);
    }
}

/// The stages of a step that [`FitProfile`] times.
#[derive(Debug, Clone, Copy)]
enum Stage {
    Init,
    Project,
    Bin,
    Forward,
    Loss,
    Backward,
    BackwardProject,
    Adam,
    Densify,
    Other,
}

/// Where a fit's time went, stage by stage (seconds over the whole fit),
/// and the Gaussian–pixel pairs its compositing kernels evaluated.
#[derive(Debug, Clone, Default, Serialize)]
pub struct FitProfile {
    /// The initial Gaussians (the quick grid fit with `init = "grid"`) and the views' tile-order copies.
    pub init_s: f64,
    pub project_s: f64,
    pub bin_s: f64,
    pub forward_s: f64,
    pub loss_s: f64,
    /// Backward of the compositing.
    pub backward_s: f64,
    /// Backward of the projection, to the Gaussians' parameters.
    pub backward_project_s: f64,
    pub adam_s: f64,
    /// Densification, pruning and opacity resets.
    pub densify_s: f64,
    /// Drops, the step's tiles, the view order.
    pub other_s: f64,
    pub steps: u32,
    pub forward_pairs: u64,
    pub backward_pairs: u64,
    /// Gaussians at the end of the fit.
    pub gaussians: usize,
    /// SIMD lanes of the compositing kernels (1: scalar).
    pub lanes: usize,
}

impl FitProfile {
    fn add(&mut self, stage: Stage, clock: &mut Instant) {
        let now = Instant::now();
        let s = (now - *clock).as_secs_f64();
        *clock = now;
        *match stage {
            Stage::Init => &mut self.init_s,
            Stage::Project => &mut self.project_s,
            Stage::Bin => &mut self.bin_s,
            Stage::Forward => &mut self.forward_s,
            Stage::Loss => &mut self.loss_s,
            Stage::Backward => &mut self.backward_s,
            Stage::BackwardProject => &mut self.backward_project_s,
            Stage::Adam => &mut self.adam_s,
            Stage::Densify => &mut self.densify_s,
            Stage::Other => &mut self.other_s,
        } += s;
    }

    /// The whole fit, seconds.
    pub fn total_s(&self) -> f64 {
        self.init_s
            + self.project_s
            + self.bin_s
            + self.forward_s
            + self.loss_s
            + self.backward_s
            + self.backward_project_s
            + self.adam_s
            + self.densify_s
            + self.other_s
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
        Ok(Box::new(self.train(views, control)?.0))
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
