//! Steps 3 and 4 of the paper: the reward model r̂ is fitted to every stored
//! answer (Bradley–Terry), then PPO optimises the policy on the replay
//! environment rewarded by r̂ − λ·path length. Both are saved in the session.

use protocol::ClientTransport;

use rand_chacha::ChaCha8Rng;

use super::{Mode, Session};
use crate::config::QuerySelection;
use crate::env::{EnvData, ReplayEnv};
use crate::files::write_json;
use crate::operator::Operator;
use crate::ppo::Policy;
use crate::record;
use crate::results::{MeanStd, RoundRecord};
use crate::reward::{LabelledPair, RewardModel};

impl<T: ClientTransport> Session<'_, T> {
    pub(super) fn labelled(&self, data: &EnvData) -> anyhow::Result<Vec<LabelledPair>> {
        data.labelled(
            &self.description,
            &self.store.segments()?,
            &self.store.preferences()?,
        )
    }

    /// Steps 2–4 the first time: the first `rlhf.initial_queries` questions
    /// (those a killed run did not ask yet), the policy (a killed run's
    /// checkpoint continued; a corrupt one refused, never replaced), and the
    /// first reward model with PPO on top.
    pub(super) fn first_policy(
        &mut self,
        mode: Mode,
        data: &EnvData,
        operator: &mut dyn Operator,
        rng: &mut ChaCha8Rng,
    ) -> anyhow::Result<(Policy, RewardModel)> {
        let have = self.asked_pairs()?.len();
        let first = self.cfg.rlhf.initial_queries as usize;
        if have < first && mode == Mode::Live {
            self.ask(
                first - have,
                QuerySelection::Random,
                None,
                data,
                operator,
                rng,
            )?;
        }
        let a = data.actions();
        let obs_dim = data.features[0].len() + a + 1;
        let checkpoint = self.dir.join("policy.safetensors");
        let (hidden, seed) = (self.cfg.ppo.hidden, self.cfg.session.seed);
        let mut policy = if checkpoint.exists() {
            Policy::load(&checkpoint, obs_dim, a, hidden)?
        } else {
            Policy::new(obs_dim, a, hidden, seed)?
        };
        if operator.asynchronous() && mode == Mode::Live {
            let n = self.cfg.operator.min_answers_before_training.max(2) as usize;
            self.wait_for_answers(n, "first reward model")?;
        }
        let reward = self.learn(0, data, &mut policy)?;
        Ok((policy, reward))
    }

    /// Trains the reward model on every stored answer and PPO on top; saves both.
    pub(super) fn learn(
        &mut self,
        round: u32,
        data: &EnvData,
        policy: &mut Policy,
    ) -> anyhow::Result<RewardModel> {
        self.enter(crate::files::Phase::Learning, round);
        self.record_answers()?;
        let pairs = self.labelled(data)?;
        let seed = self.cfg.session.seed ^ round as u64;
        let mut reward = RewardModel::new(data.reward_input_dim(), &self.cfg.reward, seed)?;
        let report = reward.train(&pairs, seed)?;
        reward.save(&self.dir.join("reward.safetensors"))?;
        let k = self.cfg.session.steps as usize;
        let returns = {
            let r = &reward;
            let mut env = ReplayEnv::new(
                data,
                k,
                self.cfg.ppo.motion_cost,
                Box::new(move |x: &[f32]| r.reward(&[x.to_vec()]).map(|v| v[0]).unwrap_or(0.0)),
            );
            policy.train(
                &mut env,
                &self.cfg.ppo,
                self.cfg.session.seed.wrapping_add(round as u64 * 7919),
            )?
        };
        policy.save(&self.dir.join("policy.safetensors"))?;
        let segs = self.store.segments()?;
        let roi: Vec<f64> = segs
            .iter()
            .filter(|s| s.round == round)
            .filter_map(|s| s.scores.and_then(|x| x.roi_psnr))
            .collect();
        let rec = RoundRecord {
            round,
            preferences: pairs.len(),
            reward_holdout_accuracy: report.holdout.map(|h| h.mean),
            reward_holdout_ci95: report.holdout.map(|h| h.ci95),
            reward_holdout_pairs: report.holdout_pairs,
            reward_train_accuracy: report.train_accuracy,
            ppo_returns: returns,
            segment_roi_psnr: MeanStd::of(&roi).map(|m| m.mean),
        };
        let holdout = report.holdout.map_or_else(
            || "none held out".to_string(),
            |h| {
                format!(
                    "{:.2} (95 % CI {:.2} to {:.2}, {} answers)",
                    h.mean, h.ci95[0], h.ci95[1], report.holdout_pairs
                )
            },
        );
        tracing::info!(round, preferences = rec.preferences, holdout_accuracy = %holdout, train_accuracy = %format!("{:.2}", rec.reward_train_accuracy), "reward model and policy trained");
        if let Some(r) = &mut self.recorder {
            r.json(record::ROUND_TOPIC, &rec)?;
            r.json(
                record::LEARNING_TOPIC,
                &record::LearningRecord {
                    round,
                    reward_train_accuracy: rec.reward_train_accuracy,
                    reward_holdout_accuracy: rec.reward_holdout_accuracy,
                    ppo_return: rec.ppo_returns.last().copied(),
                },
            )?;
        }
        self.rounds.retain(|r| r.round != round);
        self.rounds.push(rec);
        write_json(&self.dir.join("rounds.json"), &self.rounds)?;
        Ok(reward)
    }
}
