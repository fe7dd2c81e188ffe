//! The reward model r̂(o_t, a_t): an ensemble of small MLPs trained with the
//! Bradley–Terry cross-entropy of the paper over stored (σ1, σ2, μ):
//!
//! P(σ1 ≻ σ2) = exp Σ r̂(σ1) / (exp Σ r̂(σ1) + exp Σ r̂(σ2)),
//! loss = −μ log P(σ1 ≻ σ2) − (1 − μ) log P(σ2 ≻ σ1).
//!
//! Each member trains on its own bootstrap of the pairs, so their disagreement
//! says where the model is unsure (used to choose the next questions).

use std::path::Path;

use anyhow::Context;
use candle_core::{Module, Tensor, D};
use candle_nn::{Optimizer, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::nets::{cpu, init_rng, matrix, vars_named, Mlp};

/// Reward-model knobs (config `[reward]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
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
    /// Share of pairs held out to report accuracy.
    pub holdout: f64,
}

impl Default for RewardConfig {
    fn default() -> Self {
        Self {
            ensemble: 3,
            hidden: 64,
            learning_rate: 3e-3,
            epochs: 150,
            holdout: 0.2,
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
    /// Accuracy on held-out decisive pairs (None when none were held out).
    pub holdout_accuracy: Option<f64>,
    /// Accuracy on the training pairs.
    pub train_accuracy: f64,
}

/// The ensemble.
pub struct RewardModel {
    varmap: VarMap,
    members: Vec<Mlp>,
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
        Ok(Self {
            varmap,
            members,
            input_dim,
            cfg: cfg.clone(),
        })
    }

    /// Input width.
    pub fn input_dim(&self) -> usize {
        self.input_dim
    }

    fn segment_returns(member: &Mlp, segments: &[&Vec<Vec<f32>>]) -> candle_core::Result<Tensor> {
        let (dev, _) = cpu();
        let k = segments[0].len();
        let rows: Vec<Vec<f32>> = segments.iter().flat_map(|s| s.iter().cloned()).collect();
        let r = member.forward(&matrix(&rows, &dev)?)?; // [n*k, 1]
        r.reshape((segments.len(), k))?.sum(D::Minus1)
    }

    /// Trains every member on its bootstrap of `pairs` (all segments must have the same length).
    pub fn train(&mut self, pairs: &[LabelledPair], seed: u64) -> anyhow::Result<TrainReport> {
        anyhow::ensure!(!pairs.is_empty(), "no preferences to train on");
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut order: Vec<usize> = (0..pairs.len()).collect();
        for i in (1..order.len()).rev() {
            order.swap(i, rng.random_range(0..=i));
        }
        let n_hold = if pairs.len() >= 10 {
            ((pairs.len() as f64) * self.cfg.holdout).round() as usize
        } else {
            0
        };
        let (hold, train) = order.split_at(n_hold);
        let mut losses = Vec::new();
        for (mi, member) in self.members.iter().enumerate() {
            let mut opt = candle_nn::AdamW::new(
                vars_named(&self.varmap, &format!("member{mi}.")),
                candle_nn::ParamsAdamW {
                    lr: self.cfg.learning_rate,
                    weight_decay: 1e-4,
                    ..Default::default()
                },
            )?;
            // Bootstrap sample of the training pairs.
            let boot: Vec<usize> = (0..train.len())
                .map(|_| train[rng.random_range(0..train.len())])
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
                    Self::segment_returns(member, &a)?,
                    Self::segment_returns(member, &b)?,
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
        let accuracy = |idx: &[usize]| -> anyhow::Result<Option<f64>> {
            let decisive: Vec<usize> = idx
                .iter()
                .copied()
                .filter(|&i| pairs[i].mu != 0.5)
                .collect();
            if decisive.is_empty() {
                return Ok(None);
            }
            let mut right = 0;
            for &i in &decisive {
                let (ra, rb) = (
                    self.segment_return(&pairs[i].a)?,
                    self.segment_return(&pairs[i].b)?,
                );
                right += ((ra > rb) == (pairs[i].mu > 0.5)) as usize;
            }
            Ok(Some(right as f64 / decisive.len() as f64))
        };
        Ok(TrainReport {
            pairs: pairs.len(),
            loss: losses.iter().sum::<f64>() / losses.len() as f64,
            holdout_accuracy: accuracy(hold)?,
            train_accuracy: accuracy(train)?.unwrap_or(0.0),
        })
    }

    /// Per-member rewards of each input row: `[members][rows]`.
    pub fn member_rewards(&self, rows: &[Vec<f32>]) -> anyhow::Result<Vec<Vec<f32>>> {
        let x = matrix(rows, &cpu().0)?;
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
        assert!(report.holdout_accuracy.unwrap() > 0.8, "{report:?}");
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
