//! Step 2 of the paper: the expert operator's preferences. Pairs of scored
//! segments are put to the operator (at random first, then where the reward
//! ensemble disagrees most); every answer is stored durably, and recorded,
//! before it is used.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::bail;
use protocol::ClientTransport;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;

use super::{pair_key, Session};
use crate::config::QuerySelection;
use crate::env::EnvData;
use crate::operator::{Operator, Query, Side};
use crate::reward::RewardModel;
use crate::store::{now, Preference, Question, Segment};

impl<T: ClientTransport> Session<'_, T> {
    pub(super) fn side(&self, s: &Segment) -> Side {
        Side {
            segment: s.id,
            viewpoints: s.viewpoints.clone(),
            path_length_m: s.path_length_m,
            scores: s.scores.expect("scored"),
            images: s
                .model_path
                .iter()
                .map(|p| PathBuf::from(p).with_extension("png"))
                .filter(|p| p.exists())
                .collect(),
        }
    }

    /// Asks `n` new questions, chosen at random or where the ensemble disagrees most.
    pub(super) fn ask(
        &mut self,
        n: usize,
        selection: QuerySelection,
        model: Option<&RewardModel>,
        data: &EnvData,
        operator: &mut dyn Operator,
        rng: &mut ChaCha8Rng,
    ) -> anyhow::Result<()> {
        self.enter(crate::files::Phase::Asking, self.round);
        let segs: Vec<Segment> = self
            .store
            .segments()?
            .into_iter()
            .filter(|s| s.scores.is_some())
            .collect();
        let asked = self.asked_pairs()?;
        let mut candidates: Vec<(usize, usize)> = Vec::new();
        for i in 0..segs.len() {
            for j in i + 1..segs.len() {
                if !asked.contains(&pair_key(segs[i].id, segs[j].id)) {
                    candidates.push((i, j));
                }
            }
        }
        candidates.shuffle(rng);
        let chosen: Vec<(usize, usize)> = match (selection, model) {
            (QuerySelection::Disagreement, Some(m)) => {
                let inputs: Vec<Vec<Vec<f32>>> = segs
                    .iter()
                    .map(|s| data.inputs_of(&self.description, s))
                    .collect::<anyhow::Result<_>>()?;
                let mut scored: Vec<((usize, usize), f32)> = candidates
                    .iter()
                    .take(400)
                    .map(|&(i, j)| Ok(((i, j), m.disagreement(&inputs[i], &inputs[j])?)))
                    .collect::<anyhow::Result<_>>()?;
                scored.sort_by(|a, b| b.1.total_cmp(&a.1));
                scored.into_iter().take(n).map(|x| x.0).collect()
            }
            _ => candidates.into_iter().take(n).collect(),
        };
        let ids: Vec<String> = model
            .map(|_| vec!["reward.safetensors".to_string()])
            .unwrap_or_default();
        for (i, j) in chosen {
            self.stopped()?;
            let q = Query {
                pair: pair_key(segs[i].id, segs[j].id),
                a: self.side(&segs[i]),
                b: self.side(&segs[j]),
            };
            let poses = serde_json::json!({
                "a": segs[i].viewpoints.iter().map(|id| self.description.viewpoint(*id).map(|v| v.0.world_from_camera)).collect::<Vec<_>>(),
                "b": segs[j].viewpoints.iter().map(|id| self.description.viewpoint(*id).map(|v| v.0.world_from_camera)).collect::<Vec<_>>(),
            });
            if operator.asynchronous() {
                // Posted, not waited for: the page answers while the session goes on.
                self.store.post_question(
                    &Question {
                        pair: q.pair,
                        segment_a: segs[i].id,
                        segment_b: segs[j].id,
                        model_ids: ids.clone(),
                        created: now(),
                    },
                    &poses,
                )?;
                continue;
            }
            let mu = operator.answer(&q)?;
            // Durable before it is used.
            let preference = Preference {
                pair: q.pair,
                segment_a: segs[i].id,
                segment_b: segs[j].id,
                mu,
                operator: operator.name().into(),
                model_ids: ids.clone(),
                time: now(),
            };
            self.store.add_preference(&preference, &poses)?;
            self.record_answers()?;
        }
        Ok(())
    }

    /// Questions asked so far: answered ones and, for an asynchronous
    /// operator, those still waiting on the page (so a resumed session or a
    /// slow operator never makes the session ask more than configured).
    pub(super) fn asked_pairs(&self) -> anyhow::Result<std::collections::HashSet<String>> {
        Ok(self
            .store
            .preferences()?
            .into_iter()
            .map(|p| p.pair)
            .chain(self.store.questions()?.into_iter().map(|q| q.0.pair))
            .collect())
    }

    /// Records answers the recording does not hold yet (the page stores them
    /// from its own thread; the synthetic and file operators through [`Self::ask`]).
    pub(super) fn record_answers(&mut self) -> anyhow::Result<()> {
        let Some(r) = &mut self.recorder else {
            return Ok(());
        };
        for p in self.store.preferences()? {
            if !r.has_answer(&p.pair) {
                let poses = self.store.poses(&p.pair)?;
                r.answer(p, poses)?;
            }
        }
        Ok(())
    }

    /// Asynchronous operators: waits until `n` answers are stored (or every
    /// posted question is answered), at most `operator.answer_timeout_s`.
    pub(super) fn wait_for_answers(&mut self, n: usize, what: &str) -> anyhow::Result<()> {
        self.enter(crate::files::Phase::Asking, self.round);
        let started = Instant::now();
        let mut told = false;
        let renewal = Duration::from_secs_f64(self.cfg.link.lease_renewal_s);
        let mut renewed = Instant::now();
        loop {
            self.stopped()?;
            if renewed.elapsed() >= renewal {
                self.renew_lease();
                renewed = Instant::now();
            }
            let qs = self.store.questions()?;
            let answered = qs.iter().filter(|q| q.1).count();
            if answered >= n.min(qs.len()) {
                return Ok(());
            }
            if !told {
                tracing::info!(
                    answered,
                    waiting_for = n.min(qs.len()),
                    "{what}: waiting for the operator's answers on the page"
                );
                told = true;
            }
            if started.elapsed().as_secs_f64() > self.cfg.operator.answer_timeout_s {
                if answered >= 2 {
                    tracing::warn!(answered, "no more answers within operator.answer_timeout_s; going on with what is there");
                    return Ok(());
                }
                bail!("only {answered} of {} questions answered on the operator page within {:.0} s (operator.answer_timeout_s); the questions are kept — run again with the same --session-dir to go on", qs.len(), self.cfg.operator.answer_timeout_s);
            }
            std::thread::sleep(Duration::from_millis(200));
        }
    }
}
