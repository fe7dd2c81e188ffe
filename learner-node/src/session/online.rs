//! Step 5 of the paper: online training. Each round the current policy plans
//! new trajectories on the arm, their segments are reconstructed and put to
//! the operator, and the reward model and policy learn again from every
//! answer so far.

use protocol::ClientTransport;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::{Mode, Session};
use crate::env::{EnvData, ReplayEnv};
use crate::operator::Operator;
use crate::ppo::Policy;
use crate::reward::RewardModel;

impl<T: ClientTransport> Session<'_, T> {
    /// Runs `rlhf.rounds` online rounds (resumed where a killed run stopped)
    /// and returns the final policy.
    pub(super) fn online_rounds(
        &mut self,
        mode: Mode,
        data: &EnvData,
        operator: &mut dyn Operator,
        mut policy: Policy,
        mut reward: RewardModel,
        rng: &mut ChaCha8Rng,
    ) -> anyhow::Result<Policy> {
        let cfg = self.cfg.clone();
        let a = data.actions();
        let first = cfg.rlhf.initial_queries as usize;
        let asynchronous = operator.asynchronous() && mode == Mode::Live;
        for round in 1..=cfg.rlhf.rounds {
            let have = self
                .store
                .segments()?
                .iter()
                .filter(|x| x.round == round)
                .count();
            let mut trajs = Vec::new();
            let wanted = match mode {
                Mode::Live => cfg.rlhf.segments_per_round as usize,
                Mode::Replay => 0,
            };
            for _ in have..wanted {
                let start = rng.random_range(0..a);
                trajs.push(self.policy_trajectory(&policy, data, start, false, rng)?);
            }
            self.run_segments(round, trajs)?;
            let target = first + round as usize * cfg.rlhf.queries_per_round as usize;
            let have = self.asked_pairs()?.len();
            if have < target && mode == Mode::Live {
                self.ask(
                    target - have,
                    cfg.rlhf.query_selection,
                    Some(&reward),
                    data,
                    operator,
                    rng,
                )?;
            }
            if asynchronous && round == cfg.rlhf.rounds {
                // The last model learns from every question asked.
                self.wait_for_answers(usize::MAX, "final reward model")?;
            }
            reward = self.learn(round, data, &mut policy)?;
        }
        Ok(policy)
    }

    /// The policy's trajectory of `session.steps` viewpoints from `start`
    /// (sampled, or its most likely actions when `greedy`).
    pub(super) fn policy_trajectory(
        &self,
        policy: &Policy,
        data: &EnvData,
        start: usize,
        greedy: bool,
        rng: &mut ChaCha8Rng,
    ) -> anyhow::Result<Vec<u32>> {
        let k = self.cfg.session.steps as usize;
        let mut env = ReplayEnv::new(data, k, 0.0, Box::new(|_| 0.0));
        let (mut obs, mut info) = env.reset_at(None, Some(start));
        loop {
            let (a, _, _) = policy.act(&obs, &info.action_mask, rng, greedy)?;
            let s = env.step(a)?;
            if s.terminated {
                return Ok(s
                    .info
                    .visited
                    .iter()
                    .map(|&i| self.description.candidates[i].id)
                    .collect());
            }
            (obs, info) = (s.observation, s.info);
        }
    }
}
