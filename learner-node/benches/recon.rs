//! `cargo bench -p learner-node --bench recon`: 10 views from the simulated
//! camera, fit, render held-out views near (≤ 15° from a captured view) and
//! far (≥ 30°), print one JSON line per backend, size and set.
//!
//! `PREFVIEW_BENCH_BACKENDS=grid` limits the backends (default grid,gaussians);
//! `PREFVIEW_BENCH_SIZES=320x240` sets the sizes of every backend (default:
//! grid at 128x96 and 320x240, gaussians at 320x240 and 640x480).
//! `PREFVIEW_GRID` / `PREFVIEW_GAUSSIANS` take a backend's config as JSON
//! (`{"iterations": 300}`): the levers measured on and off.
//! `external` (default size 320x240) runs the trainer of the learner config
//! `PREFVIEW_BENCH_CONFIG` names (its `[recon.external]`), so a real
//! trainer is scored on the same views (`scripts/check-nerfstudio`).
//! `PREFVIEW_BENCH_FLIPPED=1` also renders the near views with the camera's
//! axes flipped (y and z, i.e. turned half about its x axis), the set
//! `near-flipped`: a backend that takes poses as meant scores far lower there.
//! `PREFVIEW_BENCH_HELD_OUT=N` scores at most N views of each set, spread
//! evenly over it (the flipped set is the near one's), for a trainer whose renders
//! take long; the same views for every backend of the run.

use std::time::Instant;

use control_node::camera::{render, RenderOptions};
use control_node::config::{CameraSection, Config};
use control_node::rig;
use control_node::viewpoints::ViewpointSet;
use learner_node::metrics::score;
use learner_node::recon::external::ExternalReconstructor;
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

/// The `[recon.external]` of the learner config `PREFVIEW_BENCH_CONFIG` names.
fn external() -> ExternalReconstructor {
    use startup::TomlConfig;
    let path = std::env::var("PREFVIEW_BENCH_CONFIG").expect(
        "the external backend needs PREFVIEW_BENCH_CONFIG=<learner config with [recon.external]>",
    );
    let cfg = learner_node::config::Config::load(Some(std::path::Path::new(&path)))
        .unwrap_or_else(|e| panic!("{e:#}"));
    ExternalReconstructor {
        config: cfg
            .recon
            .external
            .unwrap_or_else(|| panic!("{path} has no [recon.external]")),
    }
}

/// The machine's f32 peak for kernels `lanes` wide: cores × lanes × 2 (an
/// FMA is two flops) × 2 FMA ports (Skylake and later) × clock, the clock
/// read from /proc/cpuinfo (the model name's nominal "@ x.xxGHz", else "cpu MHz").
fn peak_gflops(lanes: usize) -> (f64, f64) {
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let nominal = info
        .lines()
        .find(|l| l.starts_with("model name"))
        .and_then(|l| l.rsplit_once('@'))
        .and_then(|(_, f)| f.trim().trim_end_matches("GHz").parse::<f64>().ok());
    let mhz = info
        .lines()
        .find(|l| l.starts_with("cpu MHz"))
        .and_then(|l| l.split(':').nth(1))
        .and_then(|f| f.trim().parse::<f64>().ok())
        .map(|m| m / 1000.0);
    let ghz = nominal.or(mhz).unwrap_or(2.0);
    let cores = rayon::current_num_threads() as f64;
    (cores * lanes as f64 * 2.0 * 2.0 * ghz, ghz)
}

/// One JSON line: the fit's stages and its kernels' pairs a second against peak.
fn print_profile(p: &learner_node::recon::gaussians::FitProfile, w: u32, h: u32) {
    use learner_node::recon::gaussians::tiled::{BACKWARD_FLOPS_PER_PAIR, FORWARD_FLOPS_PER_PAIR};
    let (peak, ghz) = peak_gflops(p.lanes.max(1));
    let rate = |pairs: u64, s: f64| pairs as f64 / s.max(1e-9);
    let (fwd, bwd) = (
        rate(p.forward_pairs, p.forward_s),
        rate(p.backward_pairs, p.backward_s),
    );
    let frac = |pairs_s: f64, flops: f64| ((pairs_s * flops / 1e9 / peak) * 1e4).round() / 1e4;
    let both = rate(
        p.forward_pairs + p.backward_pairs,
        p.forward_s + p.backward_s,
    );
    let both_flops = (p.forward_pairs as f64 * FORWARD_FLOPS_PER_PAIR
        + p.backward_pairs as f64 * BACKWARD_FLOPS_PER_PAIR)
        / (p.forward_s + p.backward_s).max(1e-9);
    let r3 = |x: f64| (x * 1000.0).round() / 1000.0;
    println!(
        "{}",
        serde_json::json!({"profile": "gaussians", "width": w, "height": h, "steps": p.steps,
            "gaussians": p.gaussians, "lanes": p.lanes, "total_s": r3(p.total_s()),
            "init_s": r3(p.init_s), "project_s": r3(p.project_s), "bin_s": r3(p.bin_s),
            "forward_s": r3(p.forward_s), "loss_s": r3(p.loss_s), "backward_s": r3(p.backward_s),
            "backward_project_s": r3(p.backward_project_s), "adam_s": r3(p.adam_s),
            "densify_s": r3(p.densify_s), "other_s": r3(p.other_s),
            "forward_pairs_per_s": fwd.round(), "backward_pairs_per_s": bwd.round(),
            "forward_peak_fraction": frac(fwd, FORWARD_FLOPS_PER_PAIR),
            "backward_peak_fraction": frac(bwd, BACKWARD_FLOPS_PER_PAIR),
            "pairs_per_s": both.round(),
            "peak_fraction": ((both_flops / 1e9 / peak) * 1e4).round() / 1e4,
            "peak_gflops": peak, "clock_ghz": ghz})
    );
}

fn main() {
    let flipped = std::env::var_os("PREFVIEW_BENCH_FLIPPED").is_some();
    let backends =
        std::env::var("PREFVIEW_BENCH_BACKENDS").unwrap_or_else(|_| "grid,gaussians".into());
    let runs: Vec<(Box<dyn Reconstructor>, (u32, u32))> = backends
        .split(',')
        .flat_map(|b| {
            let default = match b {
                "grid" => "128x96,320x240",
                "external" => "320x240",
                _ => "320x240,640x480",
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
                    "external" => Box::new(external()),
                    other => panic!(
                        "PREFVIEW_BENCH_BACKENDS: unknown backend {other:?} (grid, gaussians, external)"
                    ),
                };
                (r, s)
            })
        })
        .collect();
    let base = Config::default();
    let scene = rig::scene(&base).unwrap();
    let robot = rig::robot(&base, &scene).unwrap();
    let set = ViewpointSet::build(&robot, &scene, &base.viewpoints).unwrap();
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
        let model: Box<dyn learner_node::recon::SceneModel> = if backend.name() == "gaussians" {
            // The same fit, with where its time went.
            let g = GaussianReconstructor {
                config: config("PREFVIEW_GAUSSIANS"),
            };
            let (model, profile) = g.fit_profiled(&views, &JobControl::default()).expect("fit");
            print_profile(&profile, w, h);
            Box::new(model)
        } else {
            backend.fit(&views, &JobControl::default()).expect("fit")
        };
        let wall_s = t.elapsed().as_secs_f64();
        // The held-out views: index, set (0 near, 1 far), pose.
        let held: Vec<(usize, usize, Isometry3<f64>)> = poses
            .iter()
            .enumerate()
            .filter(|(i, _)| !train.contains(i))
            .filter_map(|(i, p)| {
                let angle = train
                    .iter()
                    .map(|&j| axis(p).angle(&axis(&poses[j])).to_degrees())
                    .fold(f64::INFINITY, f64::min);
                let which = if angle <= 15.0 {
                    0
                } else if angle >= 30.0 {
                    1
                } else {
                    return None;
                };
                Some((i, which, *p))
            })
            .collect();
        let held = match std::env::var("PREFVIEW_BENCH_HELD_OUT") {
            Ok(n) => {
                let n: usize = n
                    .parse()
                    .expect("PREFVIEW_BENCH_HELD_OUT is a count of views");
                let spread = |set: usize| {
                    let all: Vec<_> = held.iter().filter(|h| h.1 == set).copied().collect();
                    let keep = n.min(all.len());
                    (0..keep)
                        .map(|i| all[i * all.len() / keep])
                        .collect::<Vec<_>>()
                };
                let mut kept = spread(0);
                kept.extend(spread(1));
                kept
            }
            Err(_) => held,
        };
        // Turned half about the camera's x axis: y and z flipped.
        let flip =
            nalgebra::UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI);
        let mut wanted: Vec<Isometry3<f64>> = held.iter().map(|h| h.2).collect();
        let near: Vec<&(usize, usize, Isometry3<f64>)> = held
            .iter()
            .filter(|h| h.1 == 0)
            .filter(|_| flipped)
            .collect();
        wanted.extend(near.iter().map(|h| h.2 * flip));
        // All at once: an external trainer loads its model once per render call.
        let t = Instant::now();
        let renders = model.render_all(&wanted, &k);
        let render_s = t.elapsed().as_secs_f64() / wanted.len().max(1) as f64;
        let mut sets: [(&str, Vec<learner_node::metrics::Scores>); 3] =
            [("near", vec![]), ("far", vec![]), ("near-flipped", vec![])];
        let jobs = held
            .iter()
            .copied()
            .chain(near.iter().map(|&&(i, _, p)| (i, 2, p)));
        for ((i, which, p), r) in jobs.zip(&renders) {
            let (truth, mask) = shoot(&p);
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
                let name = format!("{dir}/{}-{w}x{h}-{}-{i}.png", backend.name(), sets[which].0);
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
                    "render_ms": (render_s * 1e4).round() / 10.0,
                    "set": name, "held_out": scores.len(), "psnr": mean(&|s| Some(s.psnr)), "ssim": mean(&|s| Some(s.ssim)),
                    "roi_psnr": mean(&|s| s.roi_psnr), "roi_ssim": mean(&|s| s.roi_ssim)})
            );
        }
    }
}
