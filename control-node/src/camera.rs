//! The simulated colour camera: a ray-traced pinhole camera over the
//! [`Scene`](crate::scene::Scene) with D435i intrinsics, anti-aliasing,
//! Lambert shading with shadows, optional sensor noise, and the ROI mask a
//! semantic-segmentation network would give. Rows render in parallel (rayon).
//!
//! Pixel convention: pixel (u, v) covers [u, u+1) × [v, v+1) and its centre is
//! at (u + 0.5, v + 0.5), as in COLMAP and nerfstudio.

use nalgebra::{Isometry3, Point2, Point3, Vector2, Vector3};
use protocol::{CameraIntrinsics, ControlError, Encoding, FrameSink, ImageLayout};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::arm::Camera;
use crate::scene::ray::{self, Target};
use crate::scene::{Damage, DamageKind, Scene, Surface, Tile};

/// How images are rendered.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct RenderOptions {
    /// Samples per pixel along each axis (2 → 4 samples per pixel).
    pub antialias: u32,
    /// Standard deviation of Gaussian sensor noise, in 8-bit grey levels (0: none).
    pub noise_std: f64,
    /// Cast shadow rays.
    pub shadows: bool,
}

impl Default for RenderOptions {
    fn default() -> Self {
        Self {
            antialias: 2,
            noise_std: 0.0,
            shadows: true,
        }
    }
}

struct Hit {
    t: f64,
    albedo: Vector3<f64>,
    normal: Vector3<f64>,
    roi: bool,
}

fn hash(x: i64, y: i64, seed: u32) -> f64 {
    let mut h = (x as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (y as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F)
        ^ (seed as u64).wrapping_mul(0x1656_67B1_9E37_79F9);
    h ^= h >> 33;
    h = h.wrapping_mul(0xFF51_AFD7_ED55_8CCD);
    h ^= h >> 33;
    (h >> 11) as f64 / (1u64 << 53) as f64
}

/// Smooth value noise in [0, 1].
fn value_noise(p: Vector2<f64>, seed: u32) -> f64 {
    let (ix, iy) = (p.x.floor(), p.y.floor());
    let (fx, fy) = (p.x - ix, p.y - iy);
    let (sx, sy) = (fx * fx * (3.0 - 2.0 * fx), fy * fy * (3.0 - 2.0 * fy));
    let (ix, iy) = (ix as i64, iy as i64);
    let a = hash(ix, iy, seed) + (hash(ix + 1, iy, seed) - hash(ix, iy, seed)) * sx;
    let b = hash(ix, iy + 1, seed) + (hash(ix + 1, iy + 1, seed) - hash(ix, iy + 1, seed)) * sx;
    a + (b - a) * sy
}

fn fbm(p: Vector2<f64>, seed: u32) -> f64 {
    (value_noise(p, seed) * 0.5
        + value_noise(p * 2.03, seed + 1) * 0.3
        + value_noise(p * 4.1, seed + 2) * 0.2)
        .clamp(0.0, 1.0)
}

fn segment_distance(p: Point2<f64>, a: Point2<f64>, b: Point2<f64>) -> f64 {
    let ab = b - a;
    let t = ((p - a).dot(&ab) / ab.norm_squared().max(1e-18)).clamp(0.0, 1.0);
    (p - (a + ab * t)).norm()
}

/// Region-of-interest test for a point on a tile face (tile coordinates).
pub fn in_roi(d: &Damage, uv: Point2<f64>) -> bool {
    match d.kind {
        DamageKind::Crack => d
            .polyline
            .windows(2)
            .any(|w| segment_distance(uv, w[0], w[1]) <= 0.003),
        DamageKind::Pit | DamageKind::Erosion => (uv - d.center).norm() <= d.radius + 0.002,
    }
}

/// Albedo, normal tilt and ROI flag of surface `surface` of `tile` at `uv`
/// (metres, [`Tile::uv`]): the graphite's texture, then the damage on that surface.
fn tile_surface(
    tile: &Tile,
    surface: Surface,
    base: &Vector3<f64>,
    uv: Point2<f64>,
    local: &Point3<f64>,
) -> (Vector3<f64>, Vector2<f64>, bool) {
    let v = uv.coords;
    let mut albedo = if surface == Surface::TOP {
        // Fine grain plus faint machining marks across the tile.
        let grain = 0.78 + 0.44 * fbm(v * 350.0, 3);
        let marks = 1.0 + 0.05 * ((v.x * 900.0 + 4.0 * value_noise(v * 80.0, 9)).sin());
        base * (grain * marks)
    } else if matches!(surface, Surface::Face { .. }) {
        base * (0.7
            + 0.2
                * fbm(
                    Vector2::new(local.x + local.z, local.y + local.z) * 300.0,
                    5,
                ))
    } else {
        // Bore wall and bottom: grain, slightly lighter where the drill polished it.
        base * (0.85 + 0.4 * fbm(v * 350.0, 23))
    };
    let mut tilt = Vector2::zeros();
    let mut roi = false;
    for d in tile.damage.iter().filter(|d| d.surface == surface) {
        roi |= in_roi(d, uv);
        let r = (uv - d.center).norm();
        match d.kind {
            DamageKind::Crack => {
                let dist = d
                    .polyline
                    .windows(2)
                    .map(|w| segment_distance(uv, w[0], w[1]))
                    .fold(f64::INFINITY, f64::min);
                let width = d.radius * (0.6 + 0.8 * value_noise(v * 2500.0, d.seed));
                if dist < width {
                    albedo = Vector3::repeat(0.03);
                } else if dist < width * 2.5 {
                    albedo *= 0.55 + 0.45 * (dist - width) / (1.5 * width);
                }
            }
            DamageKind::Pit => {
                let rr = r / d.radius;
                if rr < 1.0 {
                    albedo *= 0.2 + 0.45 * rr * rr;
                    tilt += (d.center - uv) / d.radius * 1.2;
                } else if rr < 1.25 {
                    albedo *= 1.35; // raised, polished rim
                }
            }
            DamageKind::Erosion => {
                let edge = d.radius * (0.65 + 0.6 * fbm(v * 220.0, d.seed));
                if r < edge {
                    let rough = fbm(v * 1400.0, d.seed + 7);
                    albedo = base * (1.7 + 1.2 * rough);
                    tilt += Vector2::new(
                        value_noise(v * 900.0, d.seed + 11) - 0.5,
                        value_noise(v * 900.0, d.seed + 13) - 0.5,
                    ) * 1.4;
                }
            }
        }
    }
    (albedo, tilt, roi)
}

/// A unit vector perpendicular to `n`, and a second one perpendicular to both:
/// the surface's tangent frame for bump tilts (u along +x or +y where it can).
fn tangents(surface: Surface, n: &Vector3<f64>) -> (Vector3<f64>, Vector3<f64>) {
    let u = match surface {
        Surface::Face { axis: 0, .. } => Vector3::y(),
        Surface::Face { .. } | Surface::BoreBottom => Vector3::x(),
        Surface::BoreWall => n.cross(&Vector3::z()).normalize(),
    };
    let v = match surface {
        Surface::Face { axis: 2, .. } | Surface::BoreBottom => Vector3::y(),
        _ => Vector3::z(),
    };
    (u, v)
}

fn trace(scene: &Scene, o: &Point3<f64>, d: &Vector3<f64>) -> Option<Hit> {
    let hit = ray::cast(scene, o, d)?;
    Some(match hit.target {
        Target::Tile {
            tile,
            surface,
            local,
        } => {
            let tile = &scene.tiles[tile];
            let base = Vector3::from(scene.tile_color);
            let uv = tile.uv(surface, &local);
            let (albedo, tilt, roi) = tile_surface(tile, surface, &base, uv, &local);
            let n = tile.normal(surface, &local);
            let (u, v) = tangents(surface, &n);
            let bumped = if tilt == Vector2::zeros() {
                n
            } else {
                (n + u * tilt.x + v * tilt.y).normalize()
            };
            Hit {
                t: hit.t,
                albedo,
                normal: tile.world_from_tile.rotation * bumped,
                roi,
            }
        }
        Target::Table => {
            let tb = &scene.table;
            let p = o + d * hit.t;
            let speckle = 0.85 + 0.3 * fbm(Vector2::new(p.x, p.y) * 120.0, 17);
            Hit {
                t: hit.t,
                albedo: Vector3::from(tb.color) * speckle,
                normal: Vector3::z(),
                roi: false,
            }
        }
    })
}

fn lit(scene: &Scene, p: &Point3<f64>, n: &Vector3<f64>, dir: &Vector3<f64>, shadows: bool) -> f64 {
    let to_light = -dir;
    let lambert = n.dot(&to_light).max(0.0);
    if lambert > 0.0 && shadows && ray::blocked(scene, p, &to_light, f64::INFINITY) {
        0.0
    } else {
        lambert
    }
}

fn shade(scene: &Scene, o: &Point3<f64>, d: &Vector3<f64>, shadows: bool) -> (Vector3<f64>, bool) {
    match trace(scene, o, d) {
        None => (Vector3::new(0.05, 0.05, 0.06), false),
        Some(h) => {
            let mut n = h.normal;
            if n.dot(d) > 0.0 {
                n = -n;
            }
            let p = o + d * h.t + n * 1e-6;
            let mut light = lit(scene, &p, &n, &scene.light_dir, shadows);
            if scene.fill > 0.0 {
                light += scene.fill * lit(scene, &p, &n, &scene.fill_dir, shadows);
            }
            (
                h.albedo * (scene.ambient + (1.0 - scene.ambient) * light),
                h.roi,
            )
        }
    }
}

fn to_srgb8(c: f64) -> f64 {
    255.0 * c.clamp(0.0, 1.0).powf(1.0 / 2.2)
}

/// The scene's true depth at each pixel centre, metres along the ray (0 where
/// the ray meets nothing): the reference the learner's depth is measured against.
pub fn true_depth(
    scene: &Scene,
    k: &CameraIntrinsics,
    world_from_camera: &Isometry3<f64>,
) -> Vec<f32> {
    let (w, h) = (k.width as usize, k.height as usize);
    let o = Point3::from(world_from_camera.translation.vector);
    (0..w * h)
        .map(|i| {
            let (u, v) = ((i % w) as f64 + 0.5, (i / w) as f64 + 0.5);
            let d = (world_from_camera.rotation * k.direction(u, v)).normalize();
            trace(scene, &o, &d).map_or(0.0, |hit| hit.t as f32)
        })
        .collect()
}

/// Renders into `image` (rgb8, tightly packed) and `mask` (mono8: 255 inside the ROI).
pub fn render(
    scene: &Scene,
    k: &CameraIntrinsics,
    world_from_camera: &Isometry3<f64>,
    options: &RenderOptions,
    noise_seed: u64,
    image: &mut [u8],
    mask: Option<&mut [u8]>,
) {
    let (w, h) = (k.width as usize, k.height as usize);
    let o = Point3::from(world_from_camera.translation.vector);
    let aa = options.antialias.max(1);
    let ray = |u: f64, v: f64| (world_from_camera.rotation * k.direction(u, v)).normalize();
    let render_row = |y: usize, row: &mut [u8], mrow: Option<&mut [u8]>| {
        let mut mrow = mrow;
        for x in 0..w {
            let mut acc = Vector3::zeros();
            for sy in 0..aa {
                for sx in 0..aa {
                    let (u, v) = (
                        x as f64 + (sx as f64 + 0.5) / aa as f64,
                        y as f64 + (sy as f64 + 0.5) / aa as f64,
                    );
                    acc += shade(scene, &o, &ray(u, v), options.shadows).0;
                }
            }
            acc /= (aa * aa) as f64;
            for c in 0..3 {
                let mut val = to_srgb8(acc[c]);
                if options.noise_std > 0.0 {
                    // Box–Muller from two hashed uniforms: reproducible per capture.
                    let u1 = hash(x as i64, (y * 3 + c) as i64, noise_seed as u32).max(1e-12);
                    let u2 = hash(
                        y as i64,
                        (x * 3 + c) as i64,
                        (noise_seed >> 32) as u32 ^ 0x5bd1,
                    );
                    val += options.noise_std
                        * (-2.0 * u1.ln()).sqrt()
                        * (std::f64::consts::TAU * u2).cos();
                }
                row[x * 3 + c] = val.round().clamp(0.0, 255.0) as u8;
            }
            if let Some(m) = mrow.as_deref_mut() {
                let (_, roi) = trace(scene, &o, &ray(x as f64 + 0.5, y as f64 + 0.5))
                    .map(|h| (h.t, h.roi))
                    .unwrap_or((0.0, false));
                m[x] = if roi { 255 } else { 0 };
            }
        }
    };
    match mask {
        Some(mask) => image
            .par_chunks_mut(w * 3)
            .zip(mask.par_chunks_mut(w))
            .enumerate()
            .take(h)
            .for_each(|(y, (row, mrow))| render_row(y, row, Some(mrow))),
        None => image
            .par_chunks_mut(w * 3)
            .enumerate()
            .take(h)
            .for_each(|(y, row)| render_row(y, row, None)),
    }
}

/// The simulated camera of the control node.
pub struct SimCamera {
    /// The scene it looks at.
    pub scene: std::sync::Arc<Scene>,
    /// Intrinsics at the capture resolution.
    pub intrinsics: CameraIntrinsics,
    /// Rendering quality.
    pub options: RenderOptions,
    captures: u64,
}

impl SimCamera {
    /// A camera over `scene`.
    pub fn new(
        scene: std::sync::Arc<Scene>,
        intrinsics: CameraIntrinsics,
        options: RenderOptions,
    ) -> Self {
        Self {
            scene,
            intrinsics,
            options,
            captures: 0,
        }
    }
}

impl Camera for SimCamera {
    fn layout(&self) -> ImageLayout {
        ImageLayout::packed(
            self.intrinsics.width,
            self.intrinsics.height,
            Encoding::Rgb8,
        )
    }

    fn capture(
        &mut self,
        world_from_camera: &Isometry3<f64>,
        mask: bool,
        frame: &mut dyn FrameSink,
    ) -> Result<(), ControlError> {
        let (w, h) = (self.intrinsics.width, self.intrinsics.height);
        let buffers = frame.buffers(
            self.layout(),
            mask.then(|| ImageLayout::packed(w, h, Encoding::Mono8)),
        )?;
        self.captures += 1;
        render(
            &self.scene,
            &self.intrinsics,
            world_from_camera,
            &self.options,
            self.captures,
            buffers.image,
            buffers.mask,
        );
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::SceneFile;
    use geometry::look_at;

    fn k(w: u32, h: u32) -> CameraIntrinsics {
        let s = w as f64 / 640.0;
        CameraIntrinsics {
            width: w,
            height: h,
            fx: 615.0 * s,
            fy: 615.0 * s,
            cx: w as f64 / 2.0,
            cy: h as f64 / 2.0,
        }
    }

    #[test]
    fn looking_at_a_damage_site_shows_it_in_the_mask_centre() {
        let scene = SceneFile::default_scene().build().unwrap();
        let site = scene.damage_sites()[1];
        let cam = look_at(site + Vector3::new(-0.05, 0.02, 0.2), site);
        let (w, h) = (160, 120);
        let mut img = vec![0; (w * h * 3) as usize];
        let mut mask = vec![0; (w * h) as usize];
        render(
            &scene,
            &k(w, h),
            &cam,
            &RenderOptions::default(),
            1,
            &mut img,
            Some(&mut mask),
        );
        assert_eq!(
            mask[(h / 2 * w + w / 2) as usize],
            255,
            "the site at the image centre is not in the ROI"
        );
        let roi = mask.iter().filter(|&&m| m == 255).count();
        assert!(roi > 20 && roi < (w * h / 2) as usize, "{roi} ROI pixels");
        // The tiles are darker than the table, and the image is not flat.
        let mean: f64 = img.iter().map(|&b| b as f64).sum::<f64>() / img.len() as f64;
        let var: f64 =
            img.iter().map(|&b| (b as f64 - mean).powi(2)).sum::<f64>() / img.len() as f64;
        assert!(var.sqrt() > 5.0, "image too flat: std {}", var.sqrt());
    }

    #[test]
    fn shadows_darken_the_table_beside_a_tile() {
        let scene = SceneFile::default_scene().build().unwrap();
        let cam = look_at(scene.center + Vector3::new(-0.15, 0.0, 0.3), scene.center);
        let (w, h) = (80, 60);
        let mut with = vec![0; (w * h * 3) as usize];
        let mut without = with.clone();
        render(
            &scene,
            &k(w, h),
            &cam,
            &RenderOptions {
                antialias: 1,
                shadows: true,
                noise_std: 0.0,
            },
            1,
            &mut with,
            None,
        );
        render(
            &scene,
            &k(w, h),
            &cam,
            &RenderOptions {
                antialias: 1,
                shadows: false,
                noise_std: 0.0,
            },
            1,
            &mut without,
            None,
        );
        let darker = with.iter().zip(&without).filter(|(a, b)| a < b).count();
        assert!(darker > 30, "only {darker} channels darker with shadows");
        assert!(with.iter().zip(&without).all(|(a, b)| a <= b));
    }

    #[test]
    fn noise_is_reproducible_per_seed() {
        let scene = SceneFile::default_scene().build().unwrap();
        let cam = look_at(scene.center + Vector3::new(-0.1, 0.0, 0.25), scene.center);
        let opts = RenderOptions {
            antialias: 1,
            noise_std: 4.0,
            shadows: true,
        };
        let r = |seed| {
            let mut img = vec![0; 40 * 30 * 3];
            render(&scene, &k(40, 30), &cam, &opts, seed, &mut img, None);
            img
        };
        assert_eq!(r(5), r(5));
        assert_ne!(r(5), r(6));
    }
}
