//! PPO on the replay environment: actor-critic, clipped surrogate, GAE, value
//! loss, entropy bonus, invalid-action masking. Defaults are the paper's
//! Table I (lr 1e-5, batch 32, n-steps 256, γ 0.99, value coefficient 0.99,
//! clip 0.2).

use std::path::Path;

use anyhow::Context;
use candle_core::{Module, Tensor, D};
use candle_nn::{Optimizer, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::env::ReplayEnv;
use crate::nets::{cpu, init_rng, matrix, vars_named, Mlp};

/// PPO knobs (config `[ppo]`); defaults from the paper's Table I.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct PpoConfig {
    /// Adam learning rate of actor and critic (Table I).
    pub learning_rate: f64,
    /// Minibatch size of an update (Table I).
    pub batch_size: usize,
    /// Environment steps per rollout (Table I).
    pub n_steps: usize,
    /// Discount factor γ (Table I).
    pub gamma: f64,
    /// λ of generalised advantage estimation.
    pub gae_lambda: f64,
    /// Weight of the value loss (Table I).
    pub value_coef: f64,
    /// PPO's clip range ε (Table I).
    pub clip: f64,
    /// Weight of the entropy bonus.
    pub entropy_coef: f64,
    /// Passes over each rollout.
    pub epochs: usize,
    /// Hidden width of actor and critic.
    pub hidden: usize,
    /// λ of the motion-cost term r = r̂ − λ·path_length (metres); 0 = off.
    pub motion_cost: f64,
    /// Rollout-and-update cycles per training round.
    pub updates_per_round: usize,
}

impl Default for PpoConfig {
    fn default() -> Self {
        Self {
            learning_rate: 1e-5,
            batch_size: 32,
            n_steps: 256,
            gamma: 0.99,
            gae_lambda: 0.95,
            value_coef: 0.99,
            clip: 0.2,
            entropy_coef: 0.01,
            epochs: 4,
            hidden: 64,
            motion_cost: 0.0,
            updates_per_round: 20,
        }
    }
}

/// Actor and critic.
pub struct Policy {
    varmap: VarMap,
    actor: Mlp,
    critic: Mlp,
    obs_dim: usize,
    actions: usize,
}

struct Transition {
    obs: Vec<f32>,
    mask: Vec<bool>,
    action: usize,
    logp: f32,
    value: f32,
    reward: f32,
    done: bool,
}

fn masked_logits(logits: &Tensor, masks: &[Vec<bool>]) -> candle_core::Result<Tensor> {
    let pen: Vec<Vec<f32>> = masks
        .iter()
        .map(|m| m.iter().map(|&ok| if ok { 0.0 } else { -1e9 }).collect())
        .collect();
    logits + matrix(&pen, logits.device())?
}

impl Policy {
    /// A fresh policy, its initial weights drawn from `seed`.
    pub fn new(obs_dim: usize, actions: usize, hidden: usize, seed: u64) -> anyhow::Result<Self> {
        let varmap = VarMap::new();
        let mut rng = init_rng(seed);
        let actor = Mlp::new(
            &[obs_dim, hidden, hidden, actions],
            &varmap,
            "actor",
            &mut rng,
        )?;
        let critic = Mlp::new(&[obs_dim, hidden, hidden, 1], &varmap, "critic", &mut rng)?;
        Ok(Self {
            varmap,
            actor,
            critic,
            obs_dim,
            actions,
        })
    }

    /// Picks an action: sampled, or the most likely one when `greedy`. Returns (action, log-prob, value).
    pub fn act(
        &self,
        obs: &[f32],
        mask: &[bool],
        rng: &mut ChaCha8Rng,
        greedy: bool,
    ) -> anyhow::Result<(usize, f32, f32)> {
        let x = matrix(&[obs.to_vec()], &cpu().0)?;
        let logits = masked_logits(&self.actor.forward(&x)?, &[mask.to_vec()])?;
        let logp = candle_nn::ops::log_softmax(&logits, D::Minus1)?
            .flatten_all()?
            .to_vec1::<f32>()?;
        let value = self.critic.forward(&x)?.flatten_all()?.to_vec1::<f32>()?[0];
        let action = if greedy {
            (0..self.actions)
                .filter(|&a| mask[a])
                .max_by(|&a, &b| logp[a].total_cmp(&logp[b]))
                .context("no valid action")?
        } else {
            let u: f32 = rng.random();
            let mut acc = 0.0;
            let mut pick = None;
            for a in (0..self.actions).filter(|&a| mask[a]) {
                acc += logp[a].exp();
                pick = Some(a);
                if u <= acc {
                    break;
                }
            }
            pick.context("no valid action")?
        };
        Ok((action, logp[action], value))
    }

    /// Runs `cfg.updates_per_round` rollout/update cycles; returns the mean episode return of each rollout.
    pub fn train(
        &mut self,
        env: &mut ReplayEnv<'_>,
        cfg: &PpoConfig,
        seed: u64,
    ) -> anyhow::Result<Vec<f64>> {
        anyhow::ensure!(
            env.observation_dim() == self.obs_dim && env.actions() == self.actions,
            "policy does not fit the environment"
        );
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut opt = candle_nn::AdamW::new(
            vars_named(&self.varmap, ""),
            candle_nn::ParamsAdamW {
                lr: cfg.learning_rate,
                weight_decay: 0.0,
                ..Default::default()
            },
        )?;
        let mut returns = Vec::new();
        let (mut obs, mut info) = env.reset(Some(rng.random()));
        for _ in 0..cfg.updates_per_round {
            // Rollout.
            let mut traj: Vec<Transition> = Vec::with_capacity(cfg.n_steps);
            let (mut ep_ret, mut ep_returns) = (0.0f64, Vec::new());
            for _ in 0..cfg.n_steps {
                let (a, logp, value) = self.act(&obs, &info.action_mask, &mut rng, false)?;
                let s = env.step(a)?;
                ep_ret += s.reward as f64;
                traj.push(Transition {
                    obs: obs.clone(),
                    mask: info.action_mask.clone(),
                    action: a,
                    logp,
                    value,
                    reward: s.reward,
                    done: s.terminated,
                });
                if s.terminated || s.truncated {
                    ep_returns.push(ep_ret);
                    ep_ret = 0.0;
                    (obs, info) = env.reset(None);
                } else {
                    (obs, info) = (s.observation, s.info);
                }
            }
            returns.push(if ep_returns.is_empty() {
                ep_ret
            } else {
                ep_returns.iter().sum::<f64>() / ep_returns.len() as f64
            });
            // GAE; the value after the rollout's last step is bootstrapped.
            let last_value = if traj.last().is_some_and(|t| t.done) {
                0.0
            } else {
                self.act(&obs, &info.action_mask, &mut rng, true)?.2
            };
            let n = traj.len();
            let mut adv = vec![0f32; n];
            let mut gae = 0.0f64;
            for t in (0..n).rev() {
                let next_v = if traj[t].done {
                    0.0
                } else if t + 1 < n {
                    traj[t + 1].value as f64
                } else {
                    last_value as f64
                };
                let nonterminal = if traj[t].done { 0.0 } else { 1.0 };
                let delta = traj[t].reward as f64 + cfg.gamma * next_v - traj[t].value as f64;
                gae = delta + cfg.gamma * cfg.gae_lambda * nonterminal * gae;
                adv[t] = gae as f32;
            }
            let targets: Vec<f32> = (0..n).map(|t| adv[t] + traj[t].value).collect();
            let mean = adv.iter().sum::<f32>() / n as f32;
            let std = (adv.iter().map(|a| (a - mean).powi(2)).sum::<f32>() / n as f32)
                .sqrt()
                .max(1e-6);
            let adv: Vec<f32> = adv.iter().map(|a| (a - mean) / std).collect();
            // Clipped-surrogate updates over minibatches.
            let dev = cpu().0;
            let mut idx: Vec<usize> = (0..n).collect();
            for _ in 0..cfg.epochs {
                for i in (1..n).rev() {
                    idx.swap(i, rng.random_range(0..=i));
                }
                for mb in idx.chunks(cfg.batch_size.max(1)) {
                    let obs_t = matrix(
                        &mb.iter().map(|&i| traj[i].obs.clone()).collect::<Vec<_>>(),
                        &dev,
                    )?;
                    let masks: Vec<Vec<bool>> = mb.iter().map(|&i| traj[i].mask.clone()).collect();
                    let logits = masked_logits(&self.actor.forward(&obs_t)?, &masks)?;
                    let logp_all = candle_nn::ops::log_softmax(&logits, D::Minus1)?;
                    let acts = Tensor::from_vec(
                        mb.iter()
                            .map(|&i| traj[i].action as u32)
                            .collect::<Vec<_>>(),
                        (mb.len(), 1),
                        &dev,
                    )?;
                    let logp = logp_all.gather(&acts, 1)?.flatten_all()?;
                    let old = Tensor::from_vec(
                        mb.iter().map(|&i| traj[i].logp).collect::<Vec<_>>(),
                        mb.len(),
                        &dev,
                    )?;
                    let a_t = Tensor::from_vec(
                        mb.iter().map(|&i| adv[i]).collect::<Vec<_>>(),
                        mb.len(),
                        &dev,
                    )?;
                    let ratio = (logp - old)?.exp()?;
                    let s1 = (&ratio * &a_t)?;
                    let s2 = (ratio.clamp(1.0 - cfg.clip, 1.0 + cfg.clip)? * &a_t)?;
                    let policy_loss = s1.minimum(&s2)?.mean_all()?.neg()?;
                    let v = self.critic.forward(&obs_t)?.flatten_all()?;
                    let tgt = Tensor::from_vec(
                        mb.iter().map(|&i| targets[i]).collect::<Vec<_>>(),
                        mb.len(),
                        &dev,
                    )?;
                    let value_loss = (v - tgt)?.sqr()?.mean_all()?;
                    let p = logp_all.exp()?;
                    // Masked entries have p = 0; 0 · (−1e9) is 0, so they add nothing.
                    let entropy = (p * logp_all)?.sum(D::Minus1)?.neg()?.mean_all()?;
                    let loss = ((policy_loss + (value_loss * cfg.value_coef)?)?
                        - (entropy * cfg.entropy_coef)?)?;
                    opt.backward_step(&loss)?;
                }
            }
        }
        Ok(returns)
    }

    /// Saves the checkpoint as safetensors.
    pub fn save(&self, path: &Path) -> anyhow::Result<()> {
        self.varmap
            .save(path)
            .with_context(|| format!("cannot save the policy to {}", path.display()))
    }

    /// Loads a checkpoint of the same shape; a corrupt or foreign file is refused.
    pub fn load(
        path: &Path,
        obs_dim: usize,
        actions: usize,
        hidden: usize,
    ) -> anyhow::Result<Self> {
        // The initial weights are replaced by the file's.
        let mut p = Self::new(obs_dim, actions, hidden, 0)?;
        p.varmap.load(path).with_context(|| {
            format!(
                "policy checkpoint {} is corrupt or of another shape; refusing it",
                path.display()
            )
        })?;
        Ok(p)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::tests::toy;

    #[test]
    fn ppo_learns_to_prefer_rewarded_viewpoints_and_respects_the_mask() {
        let data = toy(8);
        // Reward viewpoints 5, 6, 7 (their feature value is > 0.6).
        let mut env = ReplayEnv::new(
            &data,
            3,
            0.0,
            Box::new(|x: &[f32]| if x[0] > 0.6 { 1.0 } else { 0.0 }),
        );
        let mut policy = Policy::new(env.observation_dim(), env.actions(), 32, 1).unwrap();
        let cfg = PpoConfig {
            learning_rate: 3e-3,
            n_steps: 128,
            updates_per_round: 25,
            ..Default::default()
        };
        let returns = policy.train(&mut env, &cfg, 1).unwrap();
        let first = returns[..3].iter().sum::<f64>() / 3.0;
        let last = returns[returns.len() - 3..].iter().sum::<f64>() / 3.0;
        assert!(
            last > first + 0.3 && last > 1.5,
            "returns did not improve: {returns:?}"
        );
        // Greedy actions are always valid.
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let (obs, info) = env.reset_at(Some(1), Some(6));
        let (a, _, _) = policy.act(&obs, &info.action_mask, &mut rng, true).unwrap();
        assert!(info.action_mask[a] && a != 6);
        let dir = std::env::temp_dir().join(format!("prefview-ppo-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        policy.save(&dir.join("p.safetensors")).unwrap();
        let back = Policy::load(
            &dir.join("p.safetensors"),
            env.observation_dim(),
            env.actions(),
            32,
        )
        .unwrap();
        assert_eq!(
            back.act(&obs, &info.action_mask, &mut rng, true).unwrap().0,
            a
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}
