//! `cargo bench -p learner-node --bench recon`: 10 views from the simulated
//! camera, fit, render held-out views near (≤ 15° from a captured view) and
//! far (≥ 30°), print one JSON line per backend, size and set.
//!
//! `PREFVIEW_BENCH_BACKENDS=grid` limits the backends (default grid,gaussians);
//! `PREFVIEW_BENCH_SIZES=320x240` sets the sizes of every backend (default:
//! grid at 128x96 and 320x240, gaussians at 320x240 and 640x480).
//! `PREFVIEW_GRID` / `PREFVIEW_GAUSSIANS` take a backend's config as JSON
//! (`{"iterations": 300}`): the levers measured on and off.

use std::time::Instant;

use control_node::camera::{render, RenderOptions};
use control_node::config::{CameraSection, Config};
use control_node::rig;
use control_node::viewpoints::ViewpointSet;
use learner_node::metrics::score;
use learner_node::recon::gaussians::GaussianReconstructor;
use learner_node::recon::grid::GridReconstructor;
use learner_node::recon::{JobControl, Reconstructor, View};
use nalgebra::{Isometry3, Vector3};

fn axis(p: &Isometry3<f64>) -> Vector3<f64> {
    p.rotation * Vector3::z()
}

fn sizes(list: &str) -> Vec<(u32, u32)> {
    list.split(',')
        .map(|s| {
            let (w, h) = s.split_once('x').expect("sizes are WxH, comma-separated");
            (w.parse().expect("width"), h.parse().expect("height"))
        })
        .collect()
}

fn config<T: serde::de::DeserializeOwned + Default>(var: &str) -> T {
    std::env::var(var)
        .map(|j| {
            serde_json::from_str(&j)
                .unwrap_or_else(|e| panic!("{var} is not the backend's config JSON: {e}"))
        })
        .unwrap_or_default()
}

fn main() {
    let backends =
        std::env::var("PREFVIEW_BENCH_BACKENDS").unwrap_or_else(|_| "grid,gaussians".into());
    let runs: Vec<(Box<dyn Reconstructor>, (u32, u32))> = backends
        .split(',')
        .flat_map(|b| {
            let default = if b == "grid" {
                "128x96,320x240"
            } else {
                "320x240,640x480"
            };
            let list = std::env::var("PREFVIEW_BENCH_SIZES").unwrap_or_else(|_| default.into());
            sizes(&list).into_iter().map(move |s| {
                let r: Box<dyn Reconstructor> = match b {
                    "grid" => Box::new(GridReconstructor {
                        config: config("PREFVIEW_GRID"),
                    }),
                    "gaussians" => Box::new(GaussianReconstructor {
                        config: config("PREFVIEW_GAUSSIANS"),
                    }),
                    other => panic!(
                        "PREFVIEW_BENCH_BACKENDS: unknown backend {other:?} (grid, gaussians)"
                    ),
                };
                (r, s)
            })
        })
        .collect();
    let base = Config::default();
    let scene = rig::scene(&base).unwrap();
    let robot = rig::robot(&base, &scene).unwrap();
    let set = ViewpointSet::build(&robot, &scene, &base.viewpoints);
    let poses: Vec<Isometry3<f64>> = set
        .candidates
        .iter()
        .map(|c| c.world_from_camera)
        .chain(set.evaluation.iter().map(|c| c.world_from_camera))
        .collect();
    let a = set.candidates.len();
    // Ten training views spread over the candidate set.
    let train: Vec<usize> = (0..10).map(|i| i * a / 10).collect();
    for (backend, (w, h)) in runs {
        let cfg = Config {
            camera: CameraSection {
                width: w,
                height: h,
                ..Default::default()
            },
            ..base.clone()
        };
        let k = rig::intrinsics(&cfg);
        let shoot = |p: &Isometry3<f64>| {
            let mut rgb = vec![0u8; (w * h * 3) as usize];
            let mut mask = vec![0u8; (w * h) as usize];
            render(
                &scene,
                &k,
                p,
                &RenderOptions::default(),
                1,
                &mut rgb,
                Some(&mut mask),
            );
            (rgb, mask)
        };
        let views: Vec<View> = train
            .iter()
            .map(|&i| {
                let (rgb, mask) = shoot(&poses[i]);
                View {
                    rgb,
                    mask: Some(mask),
                    world_from_camera: poses[i],
                    intrinsics: k,
                }
            })
            .collect();
        let t = Instant::now();
        let model = backend.fit(&views, &JobControl::default()).expect("fit");
        let wall_s = t.elapsed().as_secs_f64();
        let mut render_s = Vec::new();
        let mut sets: [(&str, Vec<learner_node::metrics::Scores>); 2] =
            [("near", vec![]), ("far", vec![])];
        for (i, p) in poses.iter().enumerate() {
            if train.contains(&i) {
                continue;
            }
            let angle = train
                .iter()
                .map(|&j| axis(p).angle(&axis(&poses[j])).to_degrees())
                .fold(f64::INFINITY, f64::min);
            let which = if angle <= 15.0 {
                0
            } else if angle >= 30.0 {
                1
            } else {
                continue;
            };
            let (truth, mask) = shoot(p);
            let t = Instant::now();
            let r = model.render(p, &k);
            render_s.push(t.elapsed().as_secs_f64());
            if let Ok(dir) = std::env::var("PREFVIEW_BENCH_DUMP") {
                // Side by side, truth | render, one file a view.
                let mut both = vec![0u8; (w * h * 6) as usize];
                for y in 0..h as usize {
                    let row = (w * 3) as usize;
                    both[y * 2 * row..y * 2 * row + row]
                        .copy_from_slice(&truth[y * row..(y + 1) * row]);
                    both[y * 2 * row + row..(y + 1) * 2 * row]
                        .copy_from_slice(&r.rgb[y * row..(y + 1) * row]);
                }
                let name = format!(
                    "{dir}/{}-{w}x{h}-{}-{i}.png",
                    backend.name(),
                    ["near", "far"][which]
                );
                learner_node::imageio::write_raw_png(
                    std::path::Path::new(&name),
                    w * 2,
                    h,
                    3,
                    &both,
                )
                .expect("dump");
            }
            sets[which]
                .1
                .push(score(&r.rgb, &truth, w as usize, h as usize, Some(&mask)));
        }
        for (name, scores) in &sets {
            if scores.is_empty() {
                continue;
            }
            let mean = |f: &dyn Fn(&learner_node::metrics::Scores) -> Option<f64>| {
                let v: Vec<f64> = scores.iter().filter_map(f).collect();
                if v.is_empty() {
                    None
                } else {
                    Some(((v.iter().sum::<f64>() / v.len() as f64) * 1000.0).round() / 1000.0)
                }
            };
            println!(
                "{}",
                serde_json::json!({"backend": backend.name(), "width": w, "height": h, "views": views.len(), "wall_s": (wall_s * 100.0).round() / 100.0,
                    "render_ms": (render_s.iter().sum::<f64>() / render_s.len().max(1) as f64 * 1e4).round() / 10.0,
                    "set": name, "held_out": scores.len(), "psnr": mean(&|s| Some(s.psnr)), "ssim": mean(&|s| Some(s.ssim)),
                    "roi_psnr": mean(&|s| s.roi_psnr), "roi_ssim": mean(&|s| s.roi_ssim)})
            );
        }
    }
}
