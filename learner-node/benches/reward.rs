//! `PREFVIEW_SESSIONS=DIR[,DIR…] cargo bench -p learner-node --bench reward`:
//! the reward model's cross-validated accuracy on the answers stored in
//! finished session directories (a demo's, or a table's runs), for each
//! input set and a few settings, beside the ceiling the operator's own noise
//! allows. One JSON line per session and variant.
//!
//! The ceiling: a model that knew every segment's true score would still
//! disagree with a fallible operator on some answers. With the synthetic
//! operator's temperature T and mistake rate m, an answer on a pair whose
//! scores differ by d agrees with the sign of d with probability
//! (1 − m)·σ(|d|/T) + m·(1 − σ(|d|/T)); the ceiling is the mean of that over
//! the decisive answers.
//!
//! `true_order_unasked`: the model trained on every answer, on the segment
//! pairs nobody was asked about, against the order of their true scores (not
//! capped by the operator's noise).
//!
//! `PREFVIEW_REWARD_VARIANTS` takes a JSON list of `[reward]` tables
//! (`[{"inputs": "features"}, {"hidden": 16}]`) instead of the built-in ones.

use std::path::{Path, PathBuf};

use learner_node::cache::CaptureCache;
use learner_node::config::Config;
use learner_node::env::EnvData;
use learner_node::features::PooledFeatures;
use learner_node::operator::SyntheticOperator;
use learner_node::reward::{RewardConfig, RewardModel};
use learner_node::store::Store;
use protocol::Description;

fn read<T: serde::de::DeserializeOwned>(p: &Path) -> T {
    serde_json::from_str(
        &std::fs::read_to_string(p).unwrap_or_else(|e| panic!("cannot read {}: {e}", p.display())),
    )
    .unwrap_or_else(|e| panic!("{} does not parse: {e}", p.display()))
}

fn variants(base: &RewardConfig) -> Vec<(String, RewardConfig)> {
    let list: Vec<serde_json::Value> = match std::env::var("PREFVIEW_REWARD_VARIANTS") {
        Ok(j) => serde_json::from_str(&j).expect("PREFVIEW_REWARD_VARIANTS is a JSON list"),
        Err(_) => serde_json::from_str(
            r#"[{}, {"inputs": "cells"}, {"inputs": "features"}, {"hidden": 16}, {"weight_decay": 0.01},
                {"epochs": 60}, {"epochs": 400}, {"ensemble": 5}]"#,
        )
        .unwrap(),
    };
    list.into_iter()
        .map(|v| {
            let mut merged = serde_json::to_value(base).unwrap();
            for (k, x) in v.as_object().expect("each variant is a JSON object") {
                merged[k] = x.clone();
            }
            let label = if v.as_object().unwrap().is_empty() {
                "default".to_string()
            } else {
                v.to_string()
            };
            (
                label,
                serde_json::from_value(merged).expect("a [reward] table"),
            )
        })
        .collect()
}

fn main() {
    let dirs: Vec<PathBuf> = std::env::var("PREFVIEW_SESSIONS")
        .map(|s| s.split(',').map(PathBuf::from).collect())
        .unwrap_or_default();
    if dirs.is_empty() {
        eprintln!("PREFVIEW_SESSIONS names no session directory: nothing to measure (see the bench's doc)");
        return;
    }
    for dir in dirs {
        let cfg: Config = read(&dir.join("config.json"));
        let d: Description = read(&dir.join("description.json"));
        let cache = CaptureCache::open(&dir.join("captures")).expect("the session's captures");
        let store = Store::open(&dir.join("preferences.sqlite")).expect("the session's store");
        let (segments, answers) = (store.segments().unwrap(), store.preferences().unwrap());
        let op = &cfg.operator;
        let score = |id: i64| {
            let s = segments.iter().find(|s| s.id == id).unwrap();
            SyntheticOperator::score(&s.scores.unwrap(), op.whole_image_weight)
        };
        let decisive: Vec<_> = answers.iter().filter(|a| a.mu != 0.5).collect();
        let ceiling = decisive
            .iter()
            .map(|a| {
                let d = (score(a.segment_a) - score(a.segment_b)).abs();
                let p = 1.0 / (1.0 + (-d / op.temperature_db.max(1e-9)).exp());
                (1.0 - op.mistake_rate) * p + op.mistake_rate * (1.0 - p)
            })
            .sum::<f64>()
            / decisive.len().max(1) as f64;
        // The ROI's cells as the session lifted them (a session from before they existed has none).
        let cells_file = dir.join(learner_node::session::CELLS_FILE);
        let cells: Option<learner_node::roi::cells::RoiCells> =
            cells_file.exists().then(|| read(&cells_file));
        for (label, rc) in variants(&cfg.reward) {
            let mut data = EnvData::from_captures(&d, &cache, &PooledFeatures, rc.inputs).unwrap();
            data.roi_cells = cells.clone();
            let pairs = data.labelled(&d, &segments, &answers).unwrap();
            // Three seeds of the folds and weights: one split of 48 answers is noisy.
            let (mut right, mut n) = (0.0, 0usize);
            let (mut order_right, mut order_n) = (0usize, 0usize);
            for seed in [1u64, 2, 3] {
                let mut m = RewardModel::new(data.reward_input_dim(), &rc, seed).unwrap();
                let r = m.train(&pairs, seed).unwrap();
                if let Some(h) = r.holdout {
                    right += h.mean * r.holdout_pairs as f64;
                    n += r.holdout_pairs;
                }
                // The model trained on every answer, on the pairs nobody asked about:
                // does it order them as their true scores do?
                let ret = |s: &learner_node::store::Segment| {
                    m.segment_return(&data.inputs_of(&d, s).unwrap()).unwrap()
                };
                let returns: Vec<f32> = segments.iter().map(ret).collect();
                for i in 0..segments.len() {
                    for j in i + 1..segments.len() {
                        let (a, b) = (segments[i].id, segments[j].id);
                        let asked = answers.iter().any(|p| {
                            (p.segment_a, p.segment_b) == (a, b)
                                || (p.segment_a, p.segment_b) == (b, a)
                        });
                        let dt = score(a) - score(b);
                        if asked || dt.abs() < op.indifference_db {
                            continue;
                        }
                        order_right += ((returns[i] > returns[j]) == (dt > 0.0)) as usize;
                        order_n += 1;
                    }
                }
            }
            // The scale of r̂ against the motion cost: per-step rewards of the
            // model trained on every answer, over the steps of every segment.
            let mut m = RewardModel::new(data.reward_input_dim(), &rc, 1).unwrap();
            m.train(&pairs, 1).unwrap();
            let steps: Vec<f32> = pairs
                .iter()
                .flat_map(|p| {
                    m.reward(&p.a)
                        .unwrap()
                        .into_iter()
                        .chain(m.reward(&p.b).unwrap())
                })
                .collect();
            let mean = steps.iter().sum::<f32>() / steps.len() as f32;
            let step_std =
                (steps.iter().map(|r| (r - mean).powi(2)).sum::<f32>() / steps.len() as f32).sqrt();
            let per_step_m = segments.iter().map(|s| s.path_length_m).sum::<f64>()
                / segments
                    .iter()
                    .map(|s| s.viewpoints.len().saturating_sub(1))
                    .sum::<usize>()
                    .max(1) as f64;
            let acc = right / n.max(1) as f64;
            let order = order_right as f64 / order_n.max(1) as f64;
            println!(
                r#"{{"session":"{}","variant":{},"answers":{},"cv_accuracy":{acc:.3},"ceiling":{ceiling:.3},"true_order_unasked":{order:.3},"reward_step_std":{step_std:.3},"motion_cost_per_step":{:.3}}}"#,
                dir.file_name().unwrap().to_string_lossy(),
                serde_json::to_string(&label).unwrap(),
                pairs.len(),
                cfg.ppo.motion_cost * per_step_m,
            );
        }
    }
}
