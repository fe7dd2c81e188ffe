//! `cargo bench -p learner-node --bench raster`: the Gaussian rasteriser's
//! stages alone, on the model a default fit of the recon bench's ten views
//! ends with: projection, binning, forward and backward compositing, each
//! timed over `PREFVIEW_RASTER_REPEATS` (default 50) renders of every view,
//! with SIMD on and off; Gaussian–pixel pairs a second.

use std::time::Instant;

mod cell;

use cell::Cell;
use learner_node::recon::gaussians::raster::{self, Bins, Camera};
use learner_node::recon::gaussians::tiled::{self, BinScratch, RasterLevers, TiledFrame};
use learner_node::recon::gaussians::{GaussianConfig, GaussianReconstructor};
use learner_node::recon::{JobControl, View};

fn main() {
    let repeats: usize = std::env::var("PREFVIEW_RASTER_REPEATS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(50);
    let (w, h) = (320u32, 240u32);
    let cell = Cell::new(w, h);
    let a = cell.set.candidates.len();
    let views: Vec<View> = (0..10)
        .map(|i| cell.shoot(&cell.set.candidates[i * a / 10].world_from_camera))
        .collect();
    let fit = GaussianReconstructor {
        config: GaussianConfig::default(),
    };
    let (model, _) = fit
        .fit_profiled(&views, &JobControl::default())
        .expect("fit");
    let cams: Vec<Camera> = views
        .iter()
        .map(|v| Camera::new(&v.world_from_camera, &v.intrinsics))
        .collect();
    for simd in [true, false] {
        let levers = RasterLevers {
            simd,
            ..Default::default()
        };
        let (mut project_s, mut bin_s, mut fwd_s, mut bwd_s) = (0.0, 0.0, 0.0, 0.0);
        let (mut fwd_pairs, mut bwd_pairs, mut entries_n) = (0u64, 0u64, 0usize);
        let mut splats = Vec::new();
        let mut bins = Bins::default();
        let mut scratch = BinScratch::default();
        let mut frame = TiledFrame::new(&cams[0]);
        let dl_rows = vec![[1e-5f32, -1e-5, 1e-5]; (w * h) as usize];
        let dl = tiled::to_tiles(&cams[0], &dl_rows);
        let (mut entries, mut grads) = (Vec::new(), Vec::new());
        for _ in 0..repeats {
            for cam in &cams {
                let t = Instant::now();
                raster::project_into(&model.gaussians, None, cam, &mut splats, None);
                let t1 = Instant::now();
                tiled::bin_into(&splats, cam, true, &mut scratch, &mut bins);
                let t2 = Instant::now();
                fwd_pairs +=
                    tiled::forward(&splats, &bins, model.background, None, &levers, &mut frame);
                let t3 = Instant::now();
                bwd_pairs += tiled::backward(
                    &splats,
                    &bins,
                    &frame,
                    model.background,
                    &dl,
                    &levers,
                    &mut entries,
                    &mut grads,
                );
                let t4 = Instant::now();
                project_s += (t1 - t).as_secs_f64();
                bin_s += (t2 - t1).as_secs_f64();
                fwd_s += (t3 - t2).as_secs_f64();
                bwd_s += (t4 - t3).as_secs_f64();
                entries_n += bins.order.len();
            }
        }
        let renders = (repeats * cams.len()) as f64;
        let ms = |s: f64| (s / renders * 1e4).round() / 10.0;
        println!(
            "{}",
            serde_json::json!({"simd": simd, "lanes": if simd { tiled::simd_lanes() } else { 1 },
                "gaussians": model.gaussians.len(), "tile_entries": (entries_n as f64 / renders).round(),
                "project_ms": ms(project_s), "bin_ms": ms(bin_s), "forward_ms": ms(fwd_s), "backward_ms": ms(bwd_s),
                "forward_pairs_per_s": (fwd_pairs as f64 / fwd_s).round(),
                "backward_pairs_per_s": (bwd_pairs as f64 / bwd_s).round(),
                "pairs_per_render": (fwd_pairs as f64 / renders).round()})
        );
    }
}
