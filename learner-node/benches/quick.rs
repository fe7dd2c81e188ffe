//! `cargo bench -p learner-node --bench quick`: does oracle-greedy's quick
//! fit rank candidate sets as the full fit does? Draws `PREFVIEW_QUICK_SETS`
//! (default 20) random sets of 10 candidates of the default cell, fits each
//! with the session's backend at full fidelity and with its quick fit
//! (`ReconSection::quick_backend`: 1/`quick_downsample` of the size,
//! `oracle_iterations` steps, the demo's defaults), scores both as the
//! synthetic operator does at the evaluation views, and prints one JSON line:
//! Spearman's rank correlation, the mean seconds of each fit and of the
//! quick fit's scoring (its renders at the evaluation views).
//!
//! `PREFVIEW_BENCH_BACKEND` (default gaussians), `PREFVIEW_BENCH_SIZE`
//! (default 320x240), `PREFVIEW_QUICK_STEPS` (default the config's
//! `oracle_iterations`), `PREFVIEW_GAUSSIANS` (the backend's config as JSON).

use std::time::Instant;

mod cell;

use cell::{env, Cell};
use learner_node::metrics::{score, Scores};
use learner_node::operator::SyntheticOperator;
use learner_node::recon::{JobControl, SceneModel, View};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn main() {
    let (w, h) = {
        let s = env("PREFVIEW_BENCH_SIZE", "320x240".to_string());
        let (a, b) = s.split_once('x').expect("PREFVIEW_BENCH_SIZE is WxH");
        (
            a.parse::<u32>().expect("width"),
            b.parse::<u32>().expect("height"),
        )
    };
    let sets = env("PREFVIEW_QUICK_SETS", 20usize);
    let mut learner = learner_node::demo::demo_config().expect("demo config");
    learner.recon.backend = env("PREFVIEW_BENCH_BACKEND", "gaussians".to_string())
        .parse()
        .expect("PREFVIEW_BENCH_BACKEND");
    if let Ok(j) = std::env::var("PREFVIEW_GAUSSIANS") {
        learner.recon.gaussians =
            serde_json::from_str(&j).expect("PREFVIEW_GAUSSIANS is the backend's config JSON");
    }
    let steps = env("PREFVIEW_QUICK_STEPS", learner.evaluation.oracle_iterations);
    let f = learner.evaluation.quick_downsample.max(1);
    let full = learner.recon.backend();
    let quick = learner.recon.quick_backend(f, steps);

    let cell = Cell::new(w, h);
    let (captures, eval) = cell.shoot_all();
    let weight = learner.operator.whole_image_weight;
    // The synthetic operator's score of a model at the evaluation views, at 1/`f` of the size.
    let judge = |m: &dyn SceneModel, f: u32| -> f64 {
        let per: Vec<Scores> = eval
            .iter()
            .map(|e| {
                let e = e.downsampled(f);
                let r = m.render(&e.world_from_camera, &e.intrinsics);
                let (ew, eh) = (e.intrinsics.width as usize, e.intrinsics.height as usize);
                score(&r.rgb, &e.rgb, ew, eh, e.mask.as_deref())
            })
            .collect();
        per.iter()
            .map(|s| SyntheticOperator::score(s, weight))
            .sum::<f64>()
            / per.len() as f64
    };
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let (mut full_scores, mut quick_scores) = (Vec::new(), Vec::new());
    let (mut full_s, mut quick_s, mut judge_s) = (0.0, 0.0, 0.0);
    for i in 0..sets {
        let mut ids: Vec<usize> = (0..captures.len()).collect();
        ids.shuffle(&mut rng);
        let views: Vec<View> = ids[..10].iter().map(|&j| captures[j].clone()).collect();
        let t = Instant::now();
        let m = full.fit(&views, &JobControl::default()).expect("full fit");
        full_s += t.elapsed().as_secs_f64();
        full_scores.push(judge(m.as_ref(), 1));
        let small: Vec<View> = views.iter().map(|v| v.downsampled(f)).collect();
        let t = Instant::now();
        let q = quick
            .fit(&small, &JobControl::default())
            .expect("quick fit");
        quick_s += t.elapsed().as_secs_f64();
        let t = Instant::now();
        quick_scores.push(judge(q.as_ref(), f));
        judge_s += t.elapsed().as_secs_f64();
        eprintln!(
            "set {}/{sets}: full {:.2} dB, quick {:.2} dB",
            i + 1,
            full_scores[i],
            quick_scores[i]
        );
    }
    let rho = learner_node::stats::spearman(&full_scores, &quick_scores);
    let spread = |v: &[f64]| {
        let m = v.iter().sum::<f64>() / v.len() as f64;
        (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (v.len() - 1).max(1) as f64).sqrt()
    };
    let r3 = |x: f64| (x * 1000.0).round() / 1000.0;
    println!(
        "{}",
        serde_json::json!({"backend": full.name(), "quick_backend": quick.name(), "width": w, "height": h,
            "quick_downsample": f, "quick_steps": steps, "sets": sets,
            "spearman": rho.map(r3), "full_fit_s": r3(full_s / sets as f64), "quick_fit_s": r3(quick_s / sets as f64), "quick_judge_s": r3(judge_s / sets as f64),
            "full_score_std": r3(spread(&full_scores)), "quick_score_std": r3(spread(&quick_scores))})
    );
}
