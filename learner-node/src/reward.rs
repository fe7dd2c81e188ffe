//! The reward model r̂(o_t, a_t): an ensemble of small MLPs trained with the
//! Bradley–Terry cross-entropy of the paper over stored (σ1, σ2, μ):
//!
//! P(σ1 ≻ σ2) = exp Σ r̂(σ1) / (exp Σ r̂(σ1) + exp Σ r̂(σ2)),
//! loss = −μ log P(σ1 ≻ σ2) − (1 − μ) log P(σ2 ≻ σ1).
//!
//! Each member trains on its own bootstrap of the pairs from its own initial
//! weights, so their disagreement says where the model is unsure (used to
//! choose the next questions). Inputs are standardised with the training rows'
//! mean and spread, saved with the weights.
//!
//! How well r̂ predicts the operator is measured by k-fold cross-validation:
//! every decisive answer is judged by a model that did not see it, and the
//! accuracy comes with its Wilson interval. The model the session uses is then
//! trained on every answer.

use std::path::Path;

use anyhow::Context;
use candle_core::{Module, Tensor, D};
use candle_nn::{Optimizer, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::nets::{cpu, init_rng, matrix, vars_named, Mlp};
use crate::stats::{wilson, Estimate};

/// What r̂ sees of each step (config `reward.inputs`).
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default, schemars::JsonSchema,
)]
#[serde(rename_all = "lowercase")]
pub enum RewardInputs {
    /// Where the camera is and looks, how new its direction is (among all
    /// views and among those that see the ROI), how much of the ROI the
    /// capture shows, and how far into the segment: 10 numbers a step.
    #[default]
    Geometry,
    /// The same plus how much of the ROI's cells the step resolves and how
    /// many of them no earlier step did ([`crate::roi::cells`]): 12 numbers.
    Cells,
    /// The geometry plus the capture's pooled observation features, the
    /// paper's r̂(o_t, a_t) on raw observations (490 numbers with the
    /// weight-free extractor; it overfits a few dozen answers).
    Features,
}

/// Reward-model knobs (config `[reward]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct RewardConfig {
    /// Ensemble members.
    pub ensemble: usize,
    /// Hidden layer width.
    pub hidden: usize,
    /// Adam learning rate.
    pub learning_rate: f64,
    /// Passes over the pairs per training.
    pub epochs: usize,
    /// AdamW's decoupled weight decay.
    pub weight_decay: f64,
    /// Folds of the cross-validation that reports held-out accuracy (0 or 1: none).
    pub folds: usize,
    /// What the model sees of each step.
    pub inputs: RewardInputs,
}

impl Default for RewardConfig {
    fn default() -> Self {
        Self {
            ensemble: 3,
            hidden: 64,
            learning_rate: 3e-3,
            epochs: 150,
            weight_decay: 1e-4,
            folds: 5,
            inputs: RewardInputs::Geometry,
        }
    }
}

/// One labelled comparison, as per-step reward inputs of both segments.
#[derive(Debug, Clone)]
pub struct LabelledPair {
    pub a: Vec<Vec<f32>>,
    pub b: Vec<Vec<f32>>,
    /// 1 = a preferred, 0 = b, 0.5 = can't tell.
    pub mu: f32,
}

/// What a training run reports.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TrainReport {
    pub pairs: usize,
    /// Mean final Bradley–Terry loss over members.
    pub loss: f64,
    /// Cross-validated accuracy on the decisive pairs, each judged by a model
    /// trained without it, with its Wilson interval (None with fewer than
    /// [`MIN_PAIRS_TO_VALIDATE`] pairs or `folds` < 2).
    pub holdout: Option<Estimate>,
    /// Decisive pairs the held-out accuracy counts.
    pub holdout_pairs: usize,
    /// Accuracy of the final model on the pairs it was trained on.
    pub train_accuracy: f64,
}

/// Fewer pairs than this are all trained on, none held out.
pub const MIN_PAIRS_TO_VALIDATE: usize = 10;

/// The ensemble.
pub struct RewardModel {
    varmap: VarMap,
    members: Vec<Mlp>,
    /// Per-input shift and scale: x' = (x − mean)·scale (saved as `norm.mean`, `norm.scale`).
    mean: candle_core::Var,
    scale: candle_core::Var,
    input_dim: usize,
    cfg: RewardConfig,
}

impl RewardModel {
    /// A fresh ensemble for `input_dim` inputs, its initial weights drawn from `seed`.
    pub fn new(input_dim: usize, cfg: &RewardConfig, seed: u64) -> anyhow::Result<Self> {
        let varmap = VarMap::new();
        let mut rng = init_rng(seed);
        let members = (0..cfg.ensemble)
            .map(|m| {
                Mlp::new(
                    &[input_dim, cfg.hidden, cfg.hidden, 1],
                    &varmap,
                    &format!("member{m}"),
                    &mut rng,
                )
            })
            .collect::<candle_core::Result<_>>()?;
        let (dev, _) = cpu();
        let (mean, scale) = {
            let mut vars = varmap
                .data()
                .lock()
                .expect("the varmap lock is never poisoned");
            let mean = candle_core::Var::zeros(input_dim, candle_core::DType::F32, &dev)?;
            let scale = candle_core::Var::ones(input_dim, candle_core::DType::F32, &dev)?;
            vars.insert("norm.mean".into(), mean.clone());
            vars.insert("norm.scale".into(), scale.clone());
            (mean, scale)
        };
        Ok(Self {
            varmap,
            members,
            mean,
            scale,
            input_dim,
            cfg: cfg.clone(),
        })
    }

    /// Sets the standardisation from every step row of `pairs[idx]`: inputs
    /// that never change (spread below 1e-6) get scale 0, so they cannot matter.
    fn fit_normalisation(&mut self, pairs: &[LabelledPair], idx: &[usize]) -> anyhow::Result<()> {
        let d = self.input_dim;
        let rows: Vec<&Vec<f32>> = idx
            .iter()
            .flat_map(|&i| pairs[i].a.iter().chain(&pairs[i].b))
            .collect();
        anyhow::ensure!(
            rows.iter().all(|r| r.len() == d),
            "reward inputs of {} values were given to a model of {d}",
            rows.iter().map(|r| r.len()).find(|&l| l != d).unwrap_or(d)
        );
        let n = rows.len().max(1) as f64;
        let mut mean = vec![0f64; d];
        for r in &rows {
            for (m, &x) in mean.iter_mut().zip(r.iter()) {
                *m += x as f64 / n;
            }
        }
        let mut var = vec![0f64; d];
        for r in &rows {
            for ((v, &x), m) in var.iter_mut().zip(r.iter()).zip(&mean) {
                *v += (x as f64 - m).powi(2) / n;
            }
        }
        let scale: Vec<f32> = var
            .iter()
            .map(|v| {
                if v.sqrt() < 1e-6 {
                    0.0
                } else {
                    (1.0 / v.sqrt()) as f32
                }
            })
            .collect();
        let dev = cpu().0;
        self.mean.set(&Tensor::from_vec(
            mean.into_iter().map(|m| m as f32).collect::<Vec<_>>(),
            d,
            &dev,
        )?)?;
        self.scale.set(&Tensor::from_vec(scale, d, &dev)?)?;
        Ok(())
    }

    fn normalised(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        x.broadcast_sub(self.mean.as_tensor())?
            .broadcast_mul(self.scale.as_tensor())
    }

    /// Input width.
    pub fn input_dim(&self) -> usize {
        self.input_dim
    }

    fn segment_returns(
        &self,
        member: &Mlp,
        segments: &[&Vec<Vec<f32>>],
    ) -> candle_core::Result<Tensor> {
        let (dev, _) = cpu();
        let k = segments[0].len();
        let rows: Vec<Vec<f32>> = segments.iter().flat_map(|s| s.iter().cloned()).collect();
        let r = member.forward(&self.normalised(&matrix(&rows, &dev)?)?)?; // [n*k, 1]
        r.reshape((segments.len(), k))?.sum(D::Minus1)
    }

    /// Trains every member on its bootstrap of all `pairs` (all segments must
    /// have the same length), after cross-validating the same training on them.
    pub fn train(&mut self, pairs: &[LabelledPair], seed: u64) -> anyhow::Result<TrainReport> {
        anyhow::ensure!(!pairs.is_empty(), "no preferences to train on");
        let (holdout, holdout_pairs) =
            if pairs.len() >= MIN_PAIRS_TO_VALIDATE && self.cfg.folds >= 2 {
                self.cross_validate(pairs, seed)?
            } else {
                (None, 0)
            };
        let all: Vec<usize> = (0..pairs.len()).collect();
        let loss = self.fit(pairs, &all, seed)?;
        let (right, decisive) = self.judged(pairs, &all)?;
        Ok(TrainReport {
            pairs: pairs.len(),
            loss,
            holdout,
            holdout_pairs,
            train_accuracy: if decisive == 0 {
                0.0
            } else {
                right as f64 / decisive as f64
            },
        })
    }

    /// k-fold cross-validation: fresh models of the same configuration, each
    /// trained without one fold and judging it. Returns the accuracy over
    /// every decisive pair and how many there were.
    fn cross_validate(
        &self,
        pairs: &[LabelledPair],
        seed: u64,
    ) -> anyhow::Result<(Option<Estimate>, usize)> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xc5_0a11d);
        let mut order: Vec<usize> = (0..pairs.len()).collect();
        for i in (1..order.len()).rev() {
            order.swap(i, rng.random_range(0..=i));
        }
        let folds = self.cfg.folds.min(pairs.len());
        let (mut right, mut decisive) = (0, 0);
        for f in 0..folds {
            let held: Vec<usize> = order.iter().copied().skip(f).step_by(folds).collect();
            let train: Vec<usize> = order
                .iter()
                .copied()
                .enumerate()
                .filter(|(i, _)| i % folds != f)
                .map(|(_, p)| p)
                .collect();
            let mut m =
                RewardModel::new(self.input_dim, &self.cfg, seed.wrapping_add(f as u64 + 1))?;
            m.fit(pairs, &train, seed.wrapping_add(1000 + f as u64))?;
            let (r, d) = m.judged(pairs, &held)?;
            right += r;
            decisive += d;
        }
        Ok((wilson(right, decisive), decisive))
    }

    /// How many of the decisive pairs among `idx` the model orders as the operator did, of how many.
    fn judged(&self, pairs: &[LabelledPair], idx: &[usize]) -> anyhow::Result<(usize, usize)> {
        let (mut right, mut decisive) = (0, 0);
        for &i in idx.iter().filter(|&&i| pairs[i].mu != 0.5) {
            let (ra, rb) = (
                self.segment_return(&pairs[i].a)?,
                self.segment_return(&pairs[i].b)?,
            );
            right += ((ra > rb) == (pairs[i].mu > 0.5)) as usize;
            decisive += 1;
        }
        Ok((right, decisive))
    }

    /// Standardises on `pairs[idx]` and trains each member on a bootstrap of
    /// them; returns the mean final loss.
    fn fit(&mut self, pairs: &[LabelledPair], idx: &[usize], seed: u64) -> anyhow::Result<f64> {
        anyhow::ensure!(!idx.is_empty(), "no preferences to train on");
        self.fit_normalisation(pairs, idx)?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut losses = Vec::new();
        for (mi, member) in self.members.iter().enumerate() {
            let mut opt = candle_nn::AdamW::new(
                vars_named(&self.varmap, &format!("member{mi}.")),
                candle_nn::ParamsAdamW {
                    lr: self.cfg.learning_rate,
                    weight_decay: self.cfg.weight_decay,
                    ..Default::default()
                },
            )?;
            // Bootstrap sample of the training pairs.
            let boot: Vec<usize> = (0..idx.len())
                .map(|_| idx[rng.random_range(0..idx.len())])
                .collect();
            let a: Vec<&Vec<Vec<f32>>> = boot.iter().map(|&i| &pairs[i].a).collect();
            let b: Vec<&Vec<Vec<f32>>> = boot.iter().map(|&i| &pairs[i].b).collect();
            let mu = Tensor::from_vec(
                boot.iter().map(|&i| pairs[i].mu).collect::<Vec<_>>(),
                boot.len(),
                &cpu().0,
            )?;
            let mut last = 0.0;
            for _ in 0..self.cfg.epochs {
                let (ra, rb) = (
                    self.segment_returns(member, &a)?,
                    self.segment_returns(member, &b)?,
                );
                // −μ log σ(ra − rb) − (1 − μ) log σ(rb − ra), with log σ(x) = −softplus(−x).
                let d = (ra - rb)?;
                let log_p_a = softplus(&d.neg()?)?.neg()?;
                let log_p_b = softplus(&d)?.neg()?;
                let loss = ((&mu * &log_p_a)? + ((1.0 - &mu)? * log_p_b)?)?
                    .neg()?
                    .mean_all()?;
                opt.backward_step(&loss)?;
                last = loss.to_scalar::<f32>()? as f64;
            }
            losses.push(last);
        }
        Ok(losses.iter().sum::<f64>() / losses.len() as f64)
    }

    /// Per-member rewards of each input row: `[members][rows]`.
    pub fn member_rewards(&self, rows: &[Vec<f32>]) -> anyhow::Result<Vec<Vec<f32>>> {
        let x = self.normalised(&matrix(rows, &cpu().0)?)?;
        self.members
            .iter()
            .map(|m| Ok(m.forward(&x)?.flatten_all()?.to_vec1::<f32>()?))
            .collect()
    }

    /// Ensemble-mean reward of each row.
    pub fn reward(&self, rows: &[Vec<f32>]) -> anyhow::Result<Vec<f32>> {
        let per = self.member_rewards(rows)?;
        Ok((0..rows.len())
            .map(|i| per.iter().map(|m| m[i]).sum::<f32>() / per.len() as f32)
            .collect())
    }

    /// Σ r̂ over a segment, ensemble mean.
    pub fn segment_return(&self, steps: &[Vec<f32>]) -> anyhow::Result<f32> {
        Ok(self.reward(steps)?.iter().sum())
    }

    /// How much the members disagree about P(a ≻ b): the standard deviation of their probabilities.
    pub fn disagreement(&self, a: &[Vec<f32>], b: &[Vec<f32>]) -> anyhow::Result<f32> {
        let (ra, rb) = (self.member_rewards(a)?, self.member_rewards(b)?);
        let p: Vec<f32> = ra
            .iter()
            .zip(&rb)
            .map(|(x, y)| 1.0 / (1.0 + (y.iter().sum::<f32>() - x.iter().sum::<f32>()).exp()))
            .collect();
        let mean = p.iter().sum::<f32>() / p.len() as f32;
        Ok((p.iter().map(|v| (v - mean).powi(2)).sum::<f32>() / p.len() as f32).sqrt())
    }

    /// Saves as safetensors.
    pub fn save(&self, path: &Path) -> anyhow::Result<()> {
        self.varmap
            .save(path)
            .with_context(|| format!("cannot save the reward model to {}", path.display()))
    }

    /// Loads weights saved by [`RewardModel::save`] into a model of the same shape; a corrupt or foreign file is refused.
    pub fn load(path: &Path, input_dim: usize, cfg: &RewardConfig) -> anyhow::Result<Self> {
        // The initial weights are replaced by the file's.
        let mut m = Self::new(input_dim, cfg, 0)?;
        m.varmap.load(path).with_context(|| {
            format!(
                "reward model {} is corrupt or of another shape; refusing it",
                path.display()
            )
        })?;
        Ok(m)
    }
}

fn softplus(x: &Tensor) -> candle_core::Result<Tensor> {
    // log(1 + e^x) = max(x, 0) + log(1 + e^{-|x|}), stable for large |x|.
    let relu = x.relu()?;
    let tail = (x.abs()?.neg()?.exp()? + 1.0)?.log()?;
    relu + tail
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Segments of 4 steps whose true reward is the first input feature.
    fn synthetic(n: usize, seed: u64) -> Vec<LabelledPair> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let seg = |rng: &mut ChaCha8Rng| {
            (0..4)
                .map(|_| {
                    (0..6)
                        .map(|_| rng.random_range(-1.0..1.0))
                        .collect::<Vec<f32>>()
                })
                .collect::<Vec<_>>()
        };
        (0..n)
            .map(|_| {
                let (a, b) = (seg(&mut rng), seg(&mut rng));
                let (ra, rb): (f32, f32) =
                    (a.iter().map(|s| s[0]).sum(), b.iter().map(|s| s[0]).sum());
                LabelledPair {
                    mu: if ra > rb { 1.0 } else { 0.0 },
                    a,
                    b,
                }
            })
            .collect()
    }

    #[test]
    fn learns_a_hidden_preference_and_reports_holdout_accuracy() {
        let cfg = RewardConfig {
            epochs: 200,
            ..Default::default()
        };
        let mut m = RewardModel::new(6, &cfg, 1).unwrap();
        let report = m.train(&synthetic(120, 1), 7).unwrap();
        let held = report.holdout.unwrap();
        assert!(held.mean > 0.8 && held.ci95[0] > 0.6, "{report:?}");
        assert!(report.holdout_pairs > 100, "{report:?}");
        // On fresh pairs too.
        let fresh = synthetic(100, 99);
        let right = fresh
            .iter()
            .filter(|p| {
                (m.segment_return(&p.a).unwrap() > m.segment_return(&p.b).unwrap()) == (p.mu > 0.5)
            })
            .count();
        assert!(right > 80, "{right} of 100");
    }

    #[test]
    fn cross_validation_reports_chance_on_labels_that_mean_nothing() {
        // The same inputs, labels from a coin: a model that memorises its
        // training pairs must not be credited with predicting held-out ones.
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let pairs: Vec<LabelledPair> = synthetic(60, 4)
            .into_iter()
            .map(|p| LabelledPair {
                mu: if rng.random::<bool>() { 1.0 } else { 0.0 },
                ..p
            })
            .collect();
        let mut m = RewardModel::new(6, &RewardConfig::default(), 1).unwrap();
        let report = m.train(&pairs, 7).unwrap();
        let held = report.holdout.unwrap();
        assert!(report.train_accuracy > 0.75, "{report:?}");
        assert!(held.ci95[0] < 0.5 && held.mean < 0.7, "{report:?}");
        assert_eq!(report.holdout_pairs, 60);
    }

    #[test]
    fn an_input_that_never_changes_does_not_matter() {
        let mut pairs = synthetic(40, 5);
        for p in &mut pairs {
            for row in p.a.iter_mut().chain(p.b.iter_mut()) {
                row[5] = 3.0;
            }
        }
        let mut m = RewardModel::new(6, &RewardConfig::default(), 1).unwrap();
        m.train(&pairs, 1).unwrap();
        let x = |v: f32| vec![vec![0.3f32, -0.2, 0.1, 0.0, 0.5, v]];
        assert_eq!(m.reward(&x(3.0)).unwrap(), m.reward(&x(-40.0)).unwrap());
    }

    #[test]
    fn saved_model_loads_back_identically_and_corrupt_files_are_refused() {
        let cfg = RewardConfig {
            epochs: 5,
            ..Default::default()
        };
        let mut m = RewardModel::new(6, &cfg, 1).unwrap();
        m.train(&synthetic(20, 2), 1).unwrap();
        let dir = std::env::temp_dir().join(format!("prefview-reward-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("reward.safetensors");
        m.save(&p).unwrap();
        let back = RewardModel::load(&p, 6, &cfg).unwrap();
        let x = vec![vec![0.3f32, -0.2, 0.1, 0.0, 0.5, -0.5]];
        assert_eq!(m.reward(&x).unwrap(), back.reward(&x).unwrap());
        std::fs::write(&p, b"garbage").unwrap();
        let e = RewardModel::load(&p, 6, &cfg).err().unwrap();
        assert!(format!("{e:#}").contains("reward.safetensors"), "{e:#}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
