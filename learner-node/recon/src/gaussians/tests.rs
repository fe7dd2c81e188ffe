use super::raster::{self, Camera, Gaussian, MEAN, OPACITY, P, ROT, SCALE, SH};
use super::*;
use crate::test_scenes::{checker_views, textured_plane_views};

/// A 32×32 camera (four tiles) at the origin looking down +z, and Gaussians
/// large enough that every pixel sees each of them well inside the alpha
/// cut-offs, so the loss is smooth in every parameter.
fn smooth_scene() -> (Camera, Vec<Gaussian>) {
    let k = CameraIntrinsics {
        width: 32,
        height: 32,
        fx: 30.0,
        fy: 30.0,
        cx: 16.0,
        cy: 16.0,
    };
    let cam = Camera::new(&Isometry3::identity(), &k);
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let gs = (0..5)
        .map(|_| {
            let mut g: Gaussian = [0.0; P];
            let z = rng.random_range(0.8..1.6);
            g[MEAN] = rng.random_range(-0.08..0.08) * z;
            g[MEAN + 1] = rng.random_range(-0.08..0.08) * z;
            g[MEAN + 2] = z;
            for a in 0..3 {
                // σ of 0.5 to 0.8 m at ~1 m: 15–25 pixels.
                g[SCALE + a] = (rng.random_range(0.5..0.8f32) * z).ln();
            }
            for a in 0..4 {
                g[ROT + a] = rng.random_range(-1.0..1.0);
            }
            g[OPACITY] = rng.random_range(-1.2..0.3);
            for c in 0..12 {
                g[SH + c] = rng.random_range(-0.3..0.3);
            }
            g
        })
        .collect();
    (cam, gs)
}

fn weighted_sum(frame: &raster::Frame, w: &[[f32; 3]]) -> f64 {
    frame
        .rgb
        .iter()
        .zip(w)
        .map(|(c, w)| (0..3).map(|i| (c[i] * w[i]) as f64).sum::<f64>())
        .sum()
}

#[test]
fn rasteriser_gradients_match_finite_differences() {
    let (cam, mut gs) = smooth_scene();
    let bg = [0.2, 0.4, 0.1];
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let w: Vec<[f32; 3]> = (0..32 * 32)
        .map(|_| [0, 1, 2].map(|_| rng.random_range(-1.0..1.0)))
        .collect();
    let drops: Vec<f32> = vec![1.0, 1.25, 1.0, 1.25, 1.0];
    let loss = |gs: &[Gaussian]| {
        let s = raster::project(gs, Some(&drops), &cam);
        let b = raster::bin(&s, &cam);
        weighted_sum(&raster::forward(&s, &b, &cam, bg, None), &w)
    };
    let s = raster::project(&gs, Some(&drops), &cam);
    assert!(
        s.iter().all(|s| s.radius > 0.0),
        "a test Gaussian is culled"
    );
    let b = raster::bin(&s, &cam);
    let f = raster::forward(&s, &b, &cam, bg, None);
    assert!(f.trans.iter().all(|&t| t > 0.01 && t < 0.99));
    let sg = raster::backward_composite(&s, &b, &cam, &f, bg, &w);
    let mut grads = vec![[0.0f32; P]; gs.len()];
    raster::backward_project(&gs, &s, Some(&drops), &cam, &sg, None, &mut grads);
    let mut worst = (0.0f64, String::new());
    for i in 0..gs.len() {
        for p in 0..P {
            let h = 1e-3f32;
            let orig = gs[i][p];
            gs[i][p] = orig + h;
            let lp = loss(&gs);
            gs[i][p] = orig - h;
            let lm = loss(&gs);
            gs[i][p] = orig;
            let numeric = (lp - lm) / (2.0 * h as f64);
            let analytic = grads[i][p] as f64;
            let err = (numeric - analytic).abs() / (0.02 + 0.02 * numeric.abs());
            if err > worst.0 {
                worst = (
                    err,
                    format!(
                        "Gaussian {i} parameter {p}: numeric {numeric:.5}, analytic {analytic:.5}"
                    ),
                );
            }
        }
    }
    assert!(worst.0 <= 1.0, "worst: {}", worst.1);
    // The check has teeth: the gradients are not all near zero.
    let big = grads.iter().flatten().filter(|g| g.abs() > 0.1).count();
    assert!(big > 40, "only {big} gradients above 0.1");
}

#[test]
fn binning_orders_each_tile_by_depth_and_covers_every_overlap() {
    let views = checker_views(2);
    let cfg = GaussianConfig::default();
    let gs = initial_gaussians(&views, &cfg, &JobControl::default()).unwrap();
    let cam = Camera::new(&views[1].world_from_camera, &views[1].intrinsics);
    let s = raster::project(&gs, None, &cam);
    let b = raster::bin(&s, &cam);
    let mut count = 0;
    for t in 0..b.ranges.len() - 1 {
        let list = &b.order[b.ranges[t]..b.ranges[t + 1]];
        assert!(list
            .windows(2)
            .all(|w| s[w[0] as usize].depth <= s[w[1] as usize].depth));
        count += list.len();
    }
    let expect: u32 = s
        .iter()
        .filter(|s| s.radius > 0.0)
        .map(|s| (s.rect[2] - s.rect[0]) * (s.rect[3] - s.rect[1]))
        .sum();
    assert_eq!(count, expect as usize);
    assert!(
        count > gs.len() / 2,
        "{count} overlaps of {} Gaussians",
        gs.len()
    );
}

#[test]
fn fits_a_textured_plane_to_a_stated_psnr() {
    // Six views to fit, a seventh between them to check; 300 steps from the
    // plane through the look-at point, every tile every step.
    let mut views = textured_plane_views(7);
    let held = views.remove(3);
    let backend = GaussianReconstructor {
        config: GaussianConfig {
            init: Init::Plane,
            tile_fraction: 1.0,
            ..Default::default()
        },
    };
    let m = backend.fit(&views, &JobControl::default()).unwrap();
    let psnr = |v: &View| {
        let r = m.render(&v.world_from_camera, &v.intrinsics);
        crate::metrics::psnr(&r.rgb, &v.rgb, None).unwrap()
    };
    let fit: f64 = views.iter().map(psnr).sum::<f64>() / views.len() as f64;
    let held_out = psnr(&held);
    assert!(
        fit >= FIT_PSNR,
        "training views: {fit:.2} dB, want ≥ {FIT_PSNR}"
    );
    assert!(
        held_out >= HELD_OUT_PSNR,
        "held-out view: {held_out:.2} dB, want ≥ {HELD_OUT_PSNR}"
    );
    let r = m.render(&held.world_from_camera, &held.intrinsics);
    let opacity = r.opacity.iter().sum::<f32>() / r.opacity.len() as f32;
    assert!(opacity > 0.9, "mean opacity {opacity}");
    // Depth along the ray: the plane z = 0 seen from 0.3 m up.
    let (w, h) = (
        held.intrinsics.width as usize,
        held.intrinsics.height as usize,
    );
    let mid = (h / 2) * w + w / 2;
    let d = r.depth[mid] / r.opacity[mid];
    let (o, dir) = held.ray(w as f64 / 2.0 + 0.5, h as f64 / 2.0 + 0.5);
    let truth = (-o.z / dir.z) as f32;
    assert!((d - truth).abs() < 0.02, "depth {d} vs {truth}");
}

/// What the textured-plane fit must reach (measured 34.1 dB on the training
/// views and 24.9 dB on the held-out one, which sees beyond them).
const FIT_PSNR: f64 = 32.0;
const HELD_OUT_PSNR: f64 = 23.0;

#[test]
fn fit_is_deterministic_and_round_trips_through_its_ply() {
    let views = checker_views(3);
    let b = GaussianReconstructor {
        config: GaussianConfig {
            iterations: 60,
            densify_from: 20,
            densify_until: 40,
            densify_every: 20,
            opacity_reset_every: 30,
            ..Default::default()
        },
    };
    let m1 = b.fit(&views, &JobControl::default()).unwrap();
    let m2 = b.fit(&views, &JobControl::default()).unwrap();
    let (p, k) = (&views[0].world_from_camera, &views[0].intrinsics);
    assert_eq!(
        m1.render(p, k).rgb,
        m2.render(p, k).rgb,
        "same seed, different model"
    );
    let dir = std::env::temp_dir().join(format!("prefview-gs-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("m.ply");
    m1.save(&path).unwrap();
    let back = b.load(&path).unwrap();
    assert_eq!(back.render(p, k).rgb, m1.render(p, k).rgb);
    let text = std::fs::read(&path).unwrap();
    let header = String::from_utf8_lossy(&text[..text.len().min(900)]).to_string();
    assert!(
        header.starts_with("ply\nformat binary_little_endian 1.0\n"),
        "{header}"
    );
    // Bad files are named with the reason.
    std::fs::write(
        &path,
        b"ply\nformat ascii 1.0\nelement vertex 1\nend_header\n",
    )
    .unwrap();
    let e = b.load(&path).err().unwrap().to_string();
    assert!(
        e.contains("m.ply") && e.contains("binary_little_endian"),
        "{e}"
    );
    std::fs::write(&path, &text[..text.len() - 10]).unwrap();
    let e = b.load(&path).err().unwrap().to_string();
    assert!(e.contains("m.ply") && e.contains("cut short"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn densification_grows_where_the_gradient_is_and_prunes_the_transparent() {
    let views = checker_views(2);
    let b = GaussianReconstructor::default();
    let mut gs = initial_gaussians(&views, &b.config, &JobControl::default()).unwrap();
    let n = gs.len();
    gs[0][OPACITY] = -9.0; // transparent: pruned
    gs[1][SCALE] = 0.0; // 1 m: split
    let mut grad = vec![0.0; n];
    let seen = vec![1u32; n];
    grad[1] = 1.0;
    grad[2] = 1.0;
    for a in 0..3 {
        gs[2][SCALE + a] = (1e-4f32).ln(); // 0.1 mm: cloned
    }
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let (keep, added) = b.densify(&gs, &grad, &seen, scene_extent(&views), &mut rng);
    assert_eq!(keep.len(), n - 2, "pruned 0 and split 1");
    assert!(!keep.contains(&0) && !keep.contains(&1));
    assert_eq!(added.len(), 3);
    assert_eq!(added[2], gs[2]);
    assert!(added[..2]
        .iter()
        .all(|g| (g[SCALE] - (1.0f32 / 1.6).ln()).abs() < 1e-5));
}

/// A camera of 70×45 pixels (edge tiles padded) and `n` Gaussians of every
/// size and opacity in front of it, some overlapping, some beyond the edges.
fn random_scene(seed: u64, n: usize) -> (Camera, Vec<Gaussian>) {
    let k = CameraIntrinsics {
        width: 70,
        height: 45,
        fx: 60.0,
        fy: 62.0,
        cx: 35.5,
        cy: 22.0,
    };
    let cam = Camera::new(&Isometry3::identity(), &k);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let gs = (0..n)
        .map(|_| {
            let mut g: Gaussian = [0.0; P];
            let z = rng.random_range(0.5..2.0f32);
            g[MEAN] = rng.random_range(-0.7..0.7) * z;
            g[MEAN + 1] = rng.random_range(-0.45..0.45) * z;
            g[MEAN + 2] = z;
            for a in 0..3 {
                g[SCALE + a] = (rng.random_range(0.003..0.12f32) * z).ln();
            }
            for a in 0..4 {
                g[ROT + a] = rng.random_range(-1.0..1.0);
            }
            g[OPACITY] = rng.random_range(-4.0..5.0);
            for c in 0..12 {
                g[SH + c] = rng.random_range(-0.6..0.6);
            }
            g
        })
        .collect();
    (cam, gs)
}

#[test]
fn the_fast_rasteriser_matches_the_reference_per_pixel_and_per_gradient() {
    use tiled::{RasterLevers, TiledFrame};
    for seed in 0..4 {
        let (cam, gs) = random_scene(seed, 400);
        let bg = [0.3, 0.5, 0.2];
        let splats = raster::project(&gs, None, &cam);
        let bins = raster::bin(&splats, &cam);
        let reference = raster::forward(&splats, &bins, &cam, bg, None);
        let mut rng = ChaCha8Rng::seed_from_u64(100 + seed);
        let dl_rows: Vec<[f32; 3]> = (0..cam.width * cam.height)
            .map(|_| [0, 1, 2].map(|_| rng.random_range(-1.0..1.0)))
            .collect();
        let ref_grads = raster::backward_composite(&splats, &bins, &cam, &reference, bg, &dl_rows);
        let dl = tiled::to_tiles(&cam, &dl_rows);
        let mut fast_bins = raster::Bins::default();
        tiled::bin_into(&splats, &cam, true, &mut Default::default(), &mut fast_bins);
        assert_eq!(
            fast_bins.order, bins.order,
            "seed {seed}: depth-sorted bins differ"
        );
        assert_eq!(fast_bins.ranges, bins.ranges);
        assert!(
            bins.order.len() > 1500,
            "seed {seed}: only {} tile entries",
            bins.order.len()
        );
        for simd in [true, false] {
            let levers = RasterLevers {
                simd,
                ..Default::default()
            };
            let mut frame = TiledFrame::new(&cam);
            let pairs = tiled::forward(&splats, &bins, bg, None, &levers, &mut frame);
            assert!(pairs > 0);
            let (rgb, depth, trans) = frame.to_rows();
            for i in 0..rgb.len() {
                for c in 0..3 {
                    let (a, b) = (rgb[i][c], reference.rgb[i][c]);
                    assert!(
                        (a - b).abs() <= 1e-5,
                        "seed {seed} simd {simd}: pixel {i} channel {c}: {a} vs {b}"
                    );
                }
                assert!((depth[i] - reference.depth[i]).abs() <= 1e-5 * (1.0 + reference.depth[i]));
                assert!((trans[i] - reference.trans[i]).abs() <= 1e-5);
            }
            let (mut entries, mut grads) = (Vec::new(), Vec::new());
            tiled::backward(
                &splats,
                &bins,
                &frame,
                bg,
                &dl,
                &levers,
                &mut entries,
                &mut grads,
            );
            // A splat's gradient sums hundreds of pixels' terms of both signs,
            // so another summation order moves it by the f32 rounding of the
            // terms, not of the sum: each is held to 1e-5 of the largest
            // gradient of its kind (plus 1e-5 of itself).
            let comps = |g: &raster::SplatGrad| {
                [
                    g.xy[0], g.xy[1], g.conic[0], g.conic[1], g.conic[2], g.opacity, g.color[0],
                    g.color[1], g.color[2],
                ]
            };
            let mut scale = [0f32; 9];
            for g in &ref_grads {
                for (s, v) in scale.iter_mut().zip(comps(g)) {
                    *s = s.max(v.abs());
                }
            }
            let mut checked = 0;
            for (i, (a, b)) in grads.iter().zip(&ref_grads).enumerate() {
                for (j, (x, y)) in comps(a).into_iter().zip(comps(b)).enumerate() {
                    assert!(
                        (x - y).abs() <= 1e-5 * (scale[j] + y.abs()),
                        "seed {seed} simd {simd}: splat {i} gradient {j}: {x} vs {y} (largest {})",
                        scale[j]
                    );
                    checked += usize::from(y.abs() > 1e-3);
                }
            }
            assert!(
                checked > 500,
                "seed {seed}: only {checked} gradients of note"
            );
        }
    }
}

#[test]
fn a_fit_is_bit_identical_on_one_and_two_threads() {
    let views = checker_views(3);
    let b = GaussianReconstructor {
        config: GaussianConfig {
            iterations: 40,
            densify_from: 10,
            densify_until: 30,
            densify_every: 10,
            coarse_steps: 10,
            ..Default::default()
        },
    };
    let fit = |threads: usize| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(|| b.fit_profiled(&views, &JobControl::default()).unwrap().0)
    };
    let (one, two) = (fit(1), fit(2));
    assert_eq!(one.gaussians.len(), two.gaussians.len());
    let bits = |m: &GaussianModel| -> Vec<u32> {
        m.gaussians.iter().flatten().map(|x| x.to_bits()).collect()
    };
    assert!(
        bits(&one) == bits(&two),
        "the fit depends on the thread count"
    );
}
