//! Evaluation: every policy (random, coverage NBV, ROI-aware NBV, RLHF,
//! oracle-greedy) runs
//! from the same starts; each trajectory is reconstructed and scored at the
//! held-out viewpoints, and each policy is compared with random, paired by
//! start (bootstrap CIs, the fraction of oracle-greedy's headroom).

use std::collections::BTreeMap;

use anyhow::Context;
use nalgebra::Isometry3;
use protocol::ClientTransport;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::{progress, Session};
use crate::coverage::Coverage;
use crate::env::EnvData;
use crate::files::write_json;
use crate::metrics::{score, Scores};
use crate::operator::SyntheticOperator;
use crate::ppo::Policy;
use crate::recon::{JobControl, SceneModel, View};
use crate::results::{Fidelity, MeanStd, PerStart, PolicyResult, Report, VsRandom};
use crate::roi::cells::RoiCells;

/// The mean of per-view scores (each ROI figure over the views that show ROI).
fn mean_scores(per: &[Scores]) -> Scores {
    let mean = |f: &dyn Fn(&Scores) -> Option<f64>| {
        let v: Vec<f64> = per.iter().filter_map(f).collect();
        (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
    };
    Scores {
        psnr: mean(&|s| Some(s.psnr)).unwrap_or(0.0),
        ssim: mean(&|s| Some(s.ssim)).unwrap_or(0.0),
        roi_psnr: mean(&|s| s.roi_psnr),
        roi_ssim: mean(&|s| s.roi_ssim),
        lpips: mean(&|s| s.lpips),
    }
}

impl<T: ClientTransport> Session<'_, T> {
    pub(super) fn score_model(&self, model: &dyn SceneModel) -> Scores {
        self.score_model_at(model, 1)
    }

    /// Scores at 1/`downsample` of the camera's resolution (the quick fidelity at > 1).
    pub(super) fn score_model_at(&self, model: &dyn SceneModel, downsample: u32) -> Scores {
        mean_scores(&self.score_views_at(model, downsample))
    }

    /// ROI PSNR over the evaluation views of each kind of region, from
    /// their scores (one per evaluation view, in order).
    fn by_kind(&self, per: &[Scores]) -> BTreeMap<String, f64> {
        let mut acc: BTreeMap<String, Vec<f64>> = BTreeMap::new();
        for (e, s) in self.eval.iter().zip(per) {
            if let (Some(kind), Some(v)) = (&e.roi_kind, s.roi_psnr) {
                acc.entry(kind.clone()).or_default().push(v);
            }
        }
        acc.into_iter()
            .map(|(k, v)| (k, v.iter().sum::<f64>() / v.len() as f64))
            .collect()
    }

    /// Scores at each evaluation view, at 1/`downsample` of the camera's resolution.
    fn score_views_at(&self, model: &dyn SceneModel, downsample: u32) -> Vec<Scores> {
        let k = self.k.scaled(downsample);
        let poses: Vec<Isometry3<f64>> = self.eval.iter().map(|e| e.pose).collect();
        let renders = model.render_all(&poses, &k);
        let per: Vec<Scores> = self
            .eval
            .iter()
            .zip(renders)
            .map(|(e, r)| {
                let (truth, mask) = if downsample > 1 {
                    let v = View {
                        rgb: e.rgb.clone(),
                        mask: e.mask.clone(),
                        world_from_camera: e.pose,
                        intrinsics: self.k,
                    }
                    .downsampled(downsample);
                    (v.rgb, v.mask)
                } else {
                    (e.rgb.clone(), e.mask.clone())
                };
                let mut s = score(
                    &r.rgb,
                    &truth,
                    k.width as usize,
                    k.height as usize,
                    mask.as_deref(),
                );
                s.lpips = self
                    .lpips
                    .as_ref()
                    .filter(|_| downsample == 1)
                    .and_then(|l| {
                        l.distance(&r.rgb, &e.rgb)
                            .map_err(|e| tracing::error!(error = %e, "LPIPS failed"))
                            .ok()
                    });
                s
            })
            .collect();
        per
    }

    /// The synthetic operator's score of a quick fit of `ids` of the
    /// session's own kind ([`crate::config::ReconSection::quick_backend`]),
    /// at the quick fidelity: 1/f of the camera's size.
    pub(super) fn quick_score(&self, ids: &[u32], iterations: u32) -> anyhow::Result<f64> {
        let f = self.cfg.evaluation.quick_downsample.max(1);
        let quick = self.cfg.recon.quick_backend(f, iterations);
        let views: Vec<View> = self.views(ids).iter().map(|v| v.downsampled(f)).collect();
        let m = quick.fit(&views, &JobControl::default())?;
        Ok(SyntheticOperator::score(
            &self.score_model_at(m.as_ref(), f),
            self.cfg.operator.whole_image_weight,
        ))
    }

    pub(super) fn evaluate(
        &mut self,
        policy: &Policy,
        data: &EnvData,
    ) -> anyhow::Result<std::collections::BTreeMap<String, PolicyResult>> {
        self.enter(crate::files::Phase::Evaluating, self.round);
        let n = self.cfg.evaluation.trajectories as usize;
        let k = self.cfg.session.steps as usize;
        let a = data.actions();
        let mut rng = ChaCha8Rng::seed_from_u64(self.cfg.session.seed ^ 0xe7a1);
        // Distinct starts while there are enough candidates: a repeated start
        // would pair a deterministic policy's trajectory with itself.
        let mut starts: Vec<usize> = Vec::with_capacity(n);
        while starts.len() < n {
            let mut all: Vec<usize> = (0..a).collect();
            all.shuffle(&mut rng);
            starts.extend(all.into_iter().take(n - starts.len()));
        }
        let poses: Vec<Isometry3<f64>> = self
            .description
            .candidates
            .iter()
            .map(|v| v.world_from_camera.to_isometry().expect("pose"))
            .collect();
        let coverage = Coverage::new(
            &poses,
            &self.k,
            crate::recon::look_at_target(&self.description),
            0.12,
            40,
        );
        let cost = |i: usize, j: usize| data.cost(i, j);
        // Without cells (no ROI) the ROI-aware baseline only minds its path.
        let roi_cells = data
            .roi_cells
            .clone()
            .filter(|c| c.resolved.len() == a)
            .unwrap_or_else(|| RoiCells {
                resolved: vec![vec![]; a],
                ..Default::default()
            });
        let ids = |v: Vec<usize>| {
            v.into_iter()
                .map(|i| self.description.candidates[i].id)
                .collect::<Vec<u32>>()
        };
        let mut out = std::collections::BTreeMap::new();
        let names = ["random", "coverage", "roi_nbv", "rlhf", "oracle"];
        let mut bar = progress((names.len() * n) as u64, "evaluation");
        for name in names {
            let mut trajs = Vec::new();
            for &s in &starts {
                self.stopped()?;
                let t: Vec<u32> = match name {
                    "random" => {
                        let mut rest: Vec<usize> = (0..a).filter(|&i| i != s).collect();
                        rest.shuffle(&mut rng);
                        ids(std::iter::once(s)
                            .chain(rest.into_iter().take(k - 1))
                            .collect())
                    }
                    "coverage" => ids(coverage.greedy(s, k, &cost)),
                    "roi_nbv" => {
                        ids(roi_cells.greedy(s, k, &cost, self.cfg.evaluation.roi_nbv_cost_per_m))
                    }
                    "rlhf" => self.policy_trajectory(policy, data, s, true, &mut rng)?,
                    _ => {
                        // Greedy on the synthetic operator's own score, over a
                        // few candidates a step, less the policy's motion cost:
                        // λ per metre of the reward model's units, which are the
                        // operator's temperature in dB (Bradley–Terry logits).
                        let per_m = self.cfg.ppo.motion_cost * self.cfg.operator.temperature_db;
                        let index = |id: u32| {
                            self.description
                                .candidates
                                .iter()
                                .position(|v| v.id == id)
                                .expect("a candidate")
                        };
                        let mut visited = vec![self.description.candidates[s].id];
                        while visited.len() < k {
                            let mut cands: Vec<u32> = self
                                .description
                                .candidates
                                .iter()
                                .map(|v| v.id)
                                .filter(|v| !visited.contains(v))
                                .collect();
                            cands.shuffle(&mut rng);
                            let mut best = (f64::NEG_INFINITY, cands[0]);
                            for &c in cands
                                .iter()
                                .take(self.cfg.evaluation.oracle_candidates as usize)
                            {
                                let mut trial = visited.clone();
                                trial.push(c);
                                let here = index(*visited.last().unwrap());
                                let sc = self
                                    .quick_score(&trial, self.cfg.evaluation.oracle_iterations)?
                                    - per_m * data.cost(here, index(c));
                                if sc > best.0 {
                                    best = (sc, c);
                                }
                            }
                            visited.push(best.1);
                        }
                        visited
                    }
                };
                trajs.push(t);
                bar.inc(1);
            }
            let mut scores = Vec::new();
            let mut kinds: BTreeMap<String, Vec<f64>> = BTreeMap::new();
            for t in &trajs {
                let m = self.backend.fit(&self.views(t), &JobControl::default())?;
                let per = self.score_views_at(m.as_ref(), 1);
                for (k, v) in self.by_kind(&per) {
                    kinds.entry(k).or_default().push(v);
                }
                scores.push(mean_scores(&per));
            }
            // A kind counts only where every start has it (pairable).
            kinds.retain(|_, v| v.len() == trajs.len());
            let col = |f: &dyn Fn(&Scores) -> Option<f64>| {
                MeanStd::of(&scores.iter().filter_map(f).collect::<Vec<_>>())
            };
            let paths: Vec<f64> = trajs.iter().map(|t| self.path_length(t)).collect();
            out.insert(
                name.to_string(),
                PolicyResult {
                    path_length_m: MeanStd::of(&paths).unwrap(),
                    psnr: col(&|s| Some(s.psnr)).unwrap(),
                    ssim: col(&|s| Some(s.ssim)).unwrap(),
                    roi_psnr: col(&|s| s.roi_psnr),
                    roi_ssim: col(&|s| s.roi_ssim),
                    lpips: col(&|s| s.lpips),
                    trajectories: trajs,
                    per_start: PerStart::of(paths, &scores),
                    vs_random: None,
                    roi_psnr_by_kind: kinds
                        .iter()
                        .filter_map(|(k, v)| Some((k.clone(), MeanStd::of(v)?)))
                        .collect(),
                    roi_psnr_by_kind_per_start: kinds,
                },
            );
        }
        bar.finish_and_clear();
        if n < 2 {
            tracing::info!(
                starts = n,
                "no confidence intervals: they need at least 2 evaluation starts (evaluation.trajectories)"
            );
            return Ok(out);
        }
        let random = out["random"].per_start.clone();
        let oracle = out["oracle"].per_start.clone();
        for (name, p) in out.iter_mut().filter(|(name, _)| *name != "random") {
            let headroom = (name != "oracle").then_some(&oracle);
            // The evaluation's results stand without it: a bad sample costs the intervals, not the session.
            match VsRandom::of(&p.per_start, &random, headroom, self.cfg.session.seed) {
                Ok(v) => p.vs_random = Some(v),
                Err(e) => {
                    tracing::warn!(policy = %name, error = %e, "the report has no paired comparison with random for this policy")
                }
            }
        }
        Ok(out)
    }
}

impl<T: ClientTransport> Session<'_, T> {
    /// The session's end: `report.json` (also into the recording, which is
    /// then finished), `report.md` and the figures; returns the report.
    pub(super) fn write_report(
        mut self,
        policies: BTreeMap<String, PolicyResult>,
        started: std::time::Instant,
    ) -> anyhow::Result<Report> {
        let cfg = &self.cfg;
        let dir = &self.dir;
        let last = self.rounds.iter().max_by_key(|r| r.round);
        let report = Report {
            scene: self.description.scene.clone(),
            backend: self.backend.name().to_string(),
            preference_queries: self.store.preferences()?.len(),
            reward_model_accuracy: last
                .and_then(|r| r.reward_holdout_accuracy.or(Some(r.reward_train_accuracy))),
            motion_cost_lambda: cfg.ppo.motion_cost,
            steps_per_trajectory: cfg.session.steps,
            fidelity: Some(Fidelity {
                full: [self.k.width, self.k.height],
                quick: {
                    let q = self.k.scaled(cfg.evaluation.quick_downsample);
                    [q.width, q.height]
                },
                quick_iterations: cfg.evaluation.oracle_iterations,
                quick_backend: cfg.recon.quick_kind().into(),
            }),
            roi: std::fs::read_to_string(dir.join(super::mark::SUMMARY_FILE))
                .ok()
                .and_then(|t| serde_json::from_str(&t).ok())
                .filter(|_| cfg.roi.source == crate::roi::RoiSource::Operator),
            policies,
            rounds: self.rounds.clone(),
            wall_s: started.elapsed().as_secs_f64(),
        };
        write_json(&dir.join("report.json"), &report)?;
        if let Some(mut r) = self.recorder.take() {
            r.json(crate::record::REPORT_TOPIC, &report)?;
            r.finish()?;
        }
        std::fs::write(dir.join("report.md"), crate::report::markdown(&report))
            .context("cannot write report.md")?;
        crate::report::plots(
            dir,
            &report,
            &self.description,
            &self.k,
            &self.cache,
            self.backend.as_ref(),
            &self.eval,
        )?;
        self.enter(crate::files::Phase::Finished, self.round);
        Ok(report)
    }
}
