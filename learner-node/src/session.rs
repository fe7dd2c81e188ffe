//! One PrefView session — the paper's five steps against a control node,
//! over any transport:
//!
//! describe → random exploration segments on the arm (reconstructed in
//! background jobs while the arm moves on) → questions to the operator →
//! reward model → PPO on the replay environment → online rounds (policy
//! trajectories on the arm, new reconstructions, new questions) → evaluation
//! and report.
//!
//! Everything lives in the session directory; every stage is idempotent over
//! what the directory already holds, so a session killed at any point resumes
//! by running it again with the same `--session-dir`.

use std::fs;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use nalgebra::{Isometry3, Point3, Vector3};
use protocol::{CameraIntrinsics, ClientTransport, ControlClient, ControlError, Description};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::cache::CaptureCache;
use crate::config::{Config, QuerySelection};
use crate::coverage::Coverage;
use crate::env::{EnvData, ReplayEnv};
use crate::features::{FeatureExtractor, PooledFeatures};
pub use crate::files::write_json;
use crate::metrics::{score, Scores};
use crate::operator::{FileOperator, Operator, Query, Side, SyntheticOperator, WebOperator};
use crate::ppo::Policy;
use crate::recon::grid::{GridConfig, GridReconstructor};
use crate::recon::{JobControl, ReconJob, Reconstructor, SceneModel, View};
use crate::record::{self, Recorder};
pub use crate::results::{
    EvalView, Fidelity, Headroom, MeanStd, PerStart, PolicyResult, Report, RoundRecord, VsRandom,
};
use crate::reward::{LabelledPair, RewardModel};
use crate::store::{now, Preference, Question, Segment, Store};

/// A new session directory name under `root`: `<root>/<UTC time>-<pid>`.
pub fn new_session_dir(root: &Path) -> PathBuf {
    let stamp = humantime::format_rfc3339_seconds(std::time::SystemTime::now())
        .to_string()
        .replace(':', "-");
    root.join(format!("{stamp}-{}", std::process::id()))
}

/// Everything a running session holds.
pub struct Session<'a, T: ClientTransport> {
    client: &'a mut ControlClient<T>,
    cfg: Config,
    dir: PathBuf,
    stop: &'a AtomicBool,
    description: Description,
    k: CameraIntrinsics,
    cache: CaptureCache,
    store: Store,
    backend: Arc<dyn Reconstructor>,
    eval: Vec<EvalView>,
    rounds: Vec<RoundRecord>,
    lpips: Option<crate::onnx::Lpips>,
    features: Box<dyn FeatureExtractor>,
    /// `session.mcap` (none when replaying a recording).
    recorder: Option<Recorder>,
    /// The round whose captures are being taken.
    round: u32,
}

/// Whether a session drives the arm or learns again from what a recording holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// Captures, questions and reconstructions as they come; recorded to `session.mcap`.
    Live,
    /// Everything is already in the session directory (imported from a
    /// recording): no new captures or questions, only learning and evaluation.
    Replay,
}

/// Ids are viewpoint ids on the wire; the environment uses candidate indices.
fn index_of(d: &Description, id: u32) -> usize {
    d.candidates
        .iter()
        .position(|v| v.id == id)
        .expect("candidate id")
}

impl<'a, T: ClientTransport> Session<'a, T> {
    fn stopped(&self) -> anyhow::Result<()> {
        if self.stop.load(Ordering::Relaxed) {
            bail!(Interrupted);
        }
        Ok(())
    }

    /// Moves and captures, pausing while the control node is gone and carrying on when it is back.
    fn capture(&mut self, id: u32) -> anyhow::Result<f64> {
        let mut paused_since: Option<Instant> = None;
        loop {
            self.stopped()?;
            match self.client.move_and_capture(id) {
                Ok(c) => {
                    if paused_since.is_some() {
                        tracing::info!("control node is back; the session continues");
                    }
                    let path = c.meta.path_length_m;
                    // Recorded before it is cached: a capture the cache holds (and so
                    // is never taken again) is always in the recording too.
                    if let Some(r) = &mut self.recorder {
                        let names: Vec<String> = self
                            .description
                            .joints
                            .iter()
                            .map(|j| j.name.clone())
                            .collect();
                        r.capture(&c, self.round, &names, &self.k)?;
                    }
                    self.cache.insert(&c)?;
                    return Ok(path);
                }
                Err(ControlError::PeerGone { reason })
                | Err(ControlError::Timeout { what: reason, .. }) => {
                    let since = *paused_since.get_or_insert_with(|| {
                        tracing::warn!(%reason, "control node unavailable: the session is paused until it is back (Ctrl-C to stop)");
                        Instant::now()
                    });
                    if since.elapsed() > Duration::from_secs_f64(self.cfg.link.reconnect_timeout_s)
                    {
                        bail!("the control node has been gone for {:.0} s (link.reconnect_timeout_s); the session directory keeps everything so far — run again with the same --session-dir to resume", since.elapsed().as_secs_f64());
                    }
                    std::thread::sleep(Duration::from_millis(500));
                }
                Err(e) => {
                    return Err(anyhow::Error::new(e)
                        .context(format!("move_and_capture at viewpoint {id}")))
                }
            }
        }
    }

    fn views(&self, ids: &[u32]) -> Vec<View> {
        ids.iter()
            .map(|id| {
                let c = self.cache.get(*id).expect("captured");
                View {
                    rgb: c.rgb.clone(),
                    mask: c.mask.clone(),
                    world_from_camera: crate::pose::from_wire(&c.meta.world_from_camera)
                        .expect("valid pose"),
                    intrinsics: self.k,
                }
            })
            .collect()
    }

    fn score_model(&self, model: &dyn SceneModel) -> Scores {
        self.score_model_at(model, 1)
    }

    /// Scores at 1/`downsample` of the camera's resolution (the quick fidelity at > 1).
    fn score_model_at(&self, model: &dyn SceneModel, downsample: u32) -> Scores {
        let k = crate::recon::scaled_intrinsics(&self.k, downsample);
        let per: Vec<Scores> = self
            .eval
            .iter()
            .map(|e| {
                let r = model.render(&e.pose, &k);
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

    fn path_length(&self, ids: &[u32]) -> f64 {
        ids.windows(2)
            .map(|w| {
                self.description.path_cost(
                    index_of(&self.description, w[0]),
                    index_of(&self.description, w[1]),
                )
            })
            .sum()
    }

    /// Finishes a segment's reconstruction job: scores it and records it.
    fn finish(&mut self, seg: i64, job: ReconJob) -> anyhow::Result<()> {
        let path = job.path.clone();
        let model = job
            .wait()
            .with_context(|| format!("reconstruction of segment {seg}"))?;
        let scores = self.score_model(model.as_ref());
        if self.cfg.session.save_images {
            if let Some(e) = self.eval.first() {
                let r = model.render(&e.pose, &self.k);
                crate::imageio::write_raw_png(
                    &path.with_extension("png"),
                    r.width,
                    r.height,
                    3,
                    &r.rgb,
                )?;
            }
        }
        self.store
            .set_reconstruction(seg, &path.display().to_string(), &scores)?;
        if let Some(r) = &mut self.recorder {
            r.json(
                record::RECONSTRUCTION_TOPIC,
                &record::ReconstructionRecord {
                    segment: seg,
                    backend: self.backend.name().to_string(),
                    model_path: path.display().to_string(),
                    scores,
                },
            )?;
        }
        Ok(())
    }

    /// Executes trajectories on the arm, reconstructing each segment in the
    /// background while the arm moves on to the next.
    fn run_segments(&mut self, round: u32, trajectories: Vec<Vec<u32>>) -> anyhow::Result<()> {
        let mut pending: Option<(i64, ReconJob)> = None;
        let bar = progress(
            trajectories.len() as u64,
            &format!("round {round}: segments"),
        );
        self.round = round;
        for ids in trajectories {
            for &id in &ids {
                self.capture(id)?;
            }
            let length = self.path_length(&ids);
            let seg = self.store.add_segment(round, &ids, length)?;
            if let Some(r) = &mut self.recorder {
                r.json(
                    record::SEGMENT_TOPIC,
                    &Segment {
                        id: seg,
                        round,
                        viewpoints: ids.clone(),
                        path_length_m: length,
                        model_path: None,
                        scores: None,
                    },
                )?;
            }
            if let Some((s, job)) = pending.take() {
                self.finish(s, job)?;
            }
            let job = ReconJob::spawn(
                self.backend.clone(),
                self.views(&ids),
                self.dir
                    .join("recon")
                    .join(format!("segment-{seg}.{}", self.backend.model_extension())),
            );
            pending = Some((seg, job));
            bar.inc(1);
        }
        if let Some((s, job)) = pending.take() {
            self.finish(s, job)?;
        }
        // Segments an earlier, killed run left without a reconstruction.
        for s in self
            .store
            .segments()?
            .into_iter()
            .filter(|s| s.scores.is_none())
        {
            let job = ReconJob::spawn(
                self.backend.clone(),
                self.views(&s.viewpoints),
                self.dir.join("recon").join(format!(
                    "segment-{}.{}",
                    s.id,
                    self.backend.model_extension()
                )),
            );
            self.finish(s.id, job)?;
        }
        bar.finish_and_clear();
        Ok(())
    }

    fn env_data(&self) -> EnvData {
        let fx = &self.features;
        let target = crate::pose::look_at_target(&self.description);
        let mut data = EnvData {
            features: vec![],
            directions: vec![],
            positions: vec![],
            path_cost_m: self.description.path_cost_m.clone(),
        };
        for v in &self.description.candidates {
            let c = self
                .cache
                .get(v.id)
                .expect("every candidate is captured before learning");
            data.features
                .push(fx.extract(&c.rgb, c.width as usize, c.height as usize));
            let pose = crate::pose::from_wire(&v.world_from_camera).expect("valid pose");
            let d = pose.rotation * Vector3::z();
            data.directions.push([d.x as f32, d.y as f32, d.z as f32]);
            let p = Point3::from(pose.translation.vector) - target;
            data.positions
                .push([(p.x / 0.3) as f32, (p.y / 0.3) as f32, (p.z / 0.3) as f32]);
        }
        data
    }

    fn side(&self, s: &Segment) -> Side {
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
    fn ask(
        &mut self,
        n: usize,
        selection: QuerySelection,
        model: Option<&RewardModel>,
        data: &EnvData,
        operator: &mut dyn Operator,
        rng: &mut ChaCha8Rng,
    ) -> anyhow::Result<()> {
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
                    .map(|s| {
                        data.segment_inputs(
                            &s.viewpoints
                                .iter()
                                .map(|id| index_of(&self.description, *id))
                                .collect::<Vec<_>>(),
                        )
                    })
                    .collect();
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
    fn asked_pairs(&self) -> anyhow::Result<std::collections::HashSet<String>> {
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
    fn record_answers(&mut self) -> anyhow::Result<()> {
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
    fn wait_for_answers(&mut self, n: usize, what: &str) -> anyhow::Result<()> {
        let started = Instant::now();
        let mut told = false;
        loop {
            self.stopped()?;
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

    fn labelled(&self, data: &EnvData) -> anyhow::Result<Vec<LabelledPair>> {
        let segs: std::collections::HashMap<i64, Segment> = self
            .store
            .segments()?
            .into_iter()
            .map(|s| (s.id, s))
            .collect();
        let inputs = |id: i64| {
            data.segment_inputs(
                &segs[&id]
                    .viewpoints
                    .iter()
                    .map(|v| index_of(&self.description, *v))
                    .collect::<Vec<_>>(),
            )
        };
        Ok(self
            .store
            .preferences()?
            .iter()
            .map(|p| LabelledPair {
                a: inputs(p.segment_a),
                b: inputs(p.segment_b),
                mu: p.mu as f32,
            })
            .collect())
    }

    /// Trains the reward model on every stored answer and PPO on top; saves both.
    fn learn(
        &mut self,
        round: u32,
        data: &EnvData,
        policy: &mut Policy,
    ) -> anyhow::Result<RewardModel> {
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
            reward_holdout_accuracy: report.holdout_accuracy,
            reward_train_accuracy: report.train_accuracy,
            ppo_returns: returns,
            segment_roi_psnr: MeanStd::of(&roi).map(|m| m.mean),
        };
        let holdout = rec
            .reward_holdout_accuracy
            .map_or_else(|| "none held out".to_string(), |a| format!("{a:.2}"));
        tracing::info!(round, preferences = rec.preferences, holdout_accuracy = %holdout, train_accuracy = %format!("{:.2}", rec.reward_train_accuracy), "reward model and policy trained");
        if let Some(r) = &mut self.recorder {
            r.json(record::ROUND_TOPIC, &rec)?;
        }
        self.rounds.retain(|r| r.round != round);
        self.rounds.push(rec);
        write_json(&self.dir.join("rounds.json"), &self.rounds)?;
        Ok(reward)
    }

    fn policy_trajectory(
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

    fn quick_score(&self, ids: &[u32], iterations: u32) -> anyhow::Result<f64> {
        let quick = GridReconstructor {
            config: GridConfig {
                iterations,
                coarse_iterations: iterations / 3,
                ..self.cfg.recon.grid.clone()
            },
        };
        let f = self.cfg.evaluation.quick_downsample.max(1);
        let views: Vec<View> = self.views(ids).iter().map(|v| v.downsampled(f)).collect();
        let m = quick.fit(&views, &JobControl::default())?;
        Ok(SyntheticOperator::score(
            &self.score_model_at(m.as_ref(), f),
        ))
    }

    fn evaluate(
        &mut self,
        policy: &Policy,
        data: &EnvData,
    ) -> anyhow::Result<std::collections::BTreeMap<String, PolicyResult>> {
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
            .map(|v| crate::pose::from_wire(&v.world_from_camera).expect("pose"))
            .collect();
        let coverage = Coverage::new(
            &poses,
            &self.k,
            crate::pose::look_at_target(&self.description),
            0.12,
            40,
        );
        let cost = |i: usize, j: usize| data.cost(i, j);
        let ids = |v: Vec<usize>| {
            v.into_iter()
                .map(|i| self.description.candidates[i].id)
                .collect::<Vec<u32>>()
        };
        let mut out = std::collections::BTreeMap::new();
        let bar = progress((4 * n) as u64, "evaluation");
        for name in ["random", "coverage", "rlhf", "oracle"] {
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
                    "rlhf" => self.policy_trajectory(policy, data, s, true, &mut rng)?,
                    _ => {
                        // Greedy on the synthetic operator's own score, over a few candidates a step.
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
                                let sc = self
                                    .quick_score(&trial, self.cfg.evaluation.oracle_iterations)?;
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
            for t in &trajs {
                let m = self.backend.fit(&self.views(t), &JobControl::default())?;
                scores.push(self.score_model(m.as_ref()));
            }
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

/// The session was stopped by Ctrl-C / SIGTERM.
#[derive(Debug)]
pub struct Interrupted;

impl std::fmt::Display for Interrupted {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("interrupted")
    }
}

impl std::error::Error for Interrupted {}

fn pair_key(a: i64, b: i64) -> String {
    format!("seg{}-seg{}", a.min(b), a.max(b))
}

fn progress(len: u64, what: &str) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::with_draw_target(
        Some(len),
        indicatif::ProgressDrawTarget::stderr(),
    );
    bar.set_style(
        indicatif::ProgressStyle::with_template("{msg:>22} [{bar:30}] {pos}/{len} {elapsed}")
            .unwrap()
            .progress_chars("=> "),
    );
    bar.set_message(what.to_string());
    bar
}

struct StopOnDrop(Option<crate::web::UiServer>);

impl Drop for StopOnDrop {
    fn drop(&mut self) {
        if let Some(ui) = self.0.take() {
            ui.stop();
        }
    }
}

/// Runs (or resumes) a whole session in `dir`; returns the report.
pub fn run_session<T: ClientTransport>(
    client: &mut ControlClient<T>,
    cfg: &Config,
    dir: &Path,
    stop: &AtomicBool,
) -> anyhow::Result<Report> {
    run_session_in(client, cfg, dir, stop, Mode::Live)
}

/// [`run_session`], live or over a directory a recording was imported into.
/// However it ends, the arm is given back (another learner may then hold it).
pub fn run_session_in<T: ClientTransport>(
    client: &mut ControlClient<T>,
    cfg: &Config,
    dir: &Path,
    stop: &AtomicBool,
    mode: Mode,
) -> anyhow::Result<Report> {
    let result = session_in(client, cfg, dir, stop, mode);
    if let Err(e) = client.release() {
        tracing::debug!(error = %e, "could not release the arm (the control node may be gone)");
    }
    result
}

fn session_in<T: ClientTransport>(
    client: &mut ControlClient<T>,
    cfg: &Config,
    dir: &Path,
    stop: &AtomicBool,
    mode: Mode,
) -> anyhow::Result<Report> {
    let started = Instant::now();
    fs::create_dir_all(dir.join("recon"))
        .with_context(|| format!("cannot create session directory {}", dir.display()))?;
    write_json(&dir.join("config.json"), cfg)?;
    let description = client.describe().context("describe failed")?;
    let a = description.candidates.len();
    let steps = cfg.session.steps as usize;
    if a < steps {
        bail!("the control node offers {a} candidate viewpoints but session.steps is {steps}; lower session.steps or widen the viewpoint set");
    }
    if description.evaluation.is_empty() {
        bail!("the control node offers no evaluation viewpoints; the session cannot score reconstructions (control config viewpoints.evaluation_count)");
    }
    write_json(&dir.join("description.json"), &description)?;
    let store = Store::open(&dir.join("preferences.sqlite"))?;
    // The operator's page, for the whole session (stopped when it ends, however it ends).
    let _ui = match (cfg.operator.kind.as_str(), mode) {
        ("web", Mode::Live) => {
            let ui = crate::web::UiServer::start(&cfg.ui, dir)?;
            ui.announce();
            Some(StopOnDrop(Some(ui)))
        }
        _ => None,
    };
    let cache = CaptureCache::open(&dir.join("captures"))?;
    let rounds: Vec<RoundRecord> = fs::read_to_string(dir.join("rounds.json"))
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .unwrap_or_default();
    let k = description.intrinsics;
    let recorder = match mode {
        Mode::Live => {
            let path = dir.join(record::FILE_NAME);
            let resumed = path.exists();
            let mut r = Recorder::open(&path)?;
            r.json(
                record::SESSION_TOPIC,
                &record::SessionRecord {
                    config: serde_json::to_value(cfg)?,
                    description: description.clone(),
                    resumed,
                    version: env!("CARGO_PKG_VERSION").into(),
                },
            )?;
            Some(r)
        }
        Mode::Replay => None,
    };
    let mut s = Session {
        recorder,
        round: 0,
        client,
        cfg: cfg.clone(),
        dir: dir.to_path_buf(),
        stop,
        k,
        cache,
        store,
        backend: cfg.recon.backend(),
        eval: vec![],
        rounds,
        lpips: match &cfg.models.lpips_onnx {
            Some(p) => Some(
                crate::onnx::Lpips::load(p, k.width as usize, k.height as usize)
                    .context("models.lpips_onnx")?,
            ),
            None => None,
        },
        features: match &cfg.models.features_onnx {
            Some(p) => {
                let [w, h] = cfg.models.features_input;
                Box::new(
                    crate::onnx::OnnxFeatures::load(p, w as usize, h as usize, 6, 8)
                        .context("models.features_onnx")?,
                )
            }
            None => Box::new(PooledFeatures),
        },
        description,
    };
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.session.seed);

    // Ground truth at the held-out evaluation viewpoints.
    let eval_ids: Vec<u32> = s.description.evaluation.iter().map(|v| v.id).collect();
    for &id in &eval_ids {
        if !s.cache.contains(id) {
            s.capture(id)?;
        }
    }
    s.eval = eval_ids
        .iter()
        .map(|id| {
            let c = s.cache.get(*id).unwrap();
            EvalView {
                pose: crate::pose::from_wire(&c.meta.world_from_camera).expect("pose"),
                rgb: c.rgb.clone(),
                mask: c.mask.clone(),
            }
        })
        .collect();

    // Step 2: random exploration segments (resumed where a killed run stopped).
    let done = s.store.segments()?.iter().filter(|x| x.round == 0).count();
    let mut explore = Vec::new();
    for t in 0..cfg.session.trajectories as usize {
        let mut ids: Vec<u32> = s.description.candidates.iter().map(|v| v.id).collect();
        ids.shuffle(&mut rng);
        ids.truncate(steps);
        if t >= done && mode == Mode::Live {
            explore.push(ids);
        }
    }
    s.run_segments(0, explore)?;
    // Every candidate captured once, so PPO can replay any action.
    for id in s
        .description
        .candidates
        .iter()
        .map(|v| v.id)
        .collect::<Vec<_>>()
    {
        if !s.cache.contains(id) {
            s.capture(id)?;
        }
    }
    let data = s.env_data();
    let mut operator: Box<dyn Operator> = match cfg.operator.kind.as_str() {
        "file" => Box::new(FileOperator::new(
            &dir.join("queries"),
            Duration::from_secs_f64(cfg.operator.answer_timeout_s),
        )),
        "web" => Box::new(WebOperator),
        _ => Box::new(SyntheticOperator::new(&cfg.operator)),
    };
    let asynchronous = operator.asynchronous() && mode == Mode::Live;

    // Steps 3–5: questions, reward model, policy.
    let have = s.asked_pairs()?.len();
    let first = cfg.rlhf.initial_queries as usize;
    if have < first && mode == Mode::Live {
        s.ask(
            first - have,
            QuerySelection::Random,
            None,
            &data,
            operator.as_mut(),
            &mut rng,
        )?;
    }
    let obs_dim = data.features[0].len() + a + 1;
    let checkpoint = dir.join("policy.safetensors");
    // A checkpoint from a killed run is continued; a corrupt one is refused, never replaced.
    let mut policy = if checkpoint.exists() {
        Policy::load(&checkpoint, obs_dim, a, cfg.ppo.hidden)?
    } else {
        Policy::new(obs_dim, a, cfg.ppo.hidden, cfg.session.seed)?
    };
    if asynchronous {
        let n = cfg.operator.min_answers_before_training.max(2) as usize;
        s.wait_for_answers(n, "first reward model")?;
    }
    let mut reward = s.learn(0, &data, &mut policy)?;

    // Online rounds.
    for round in 1..=cfg.rlhf.rounds {
        let have = s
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
            trajs.push(s.policy_trajectory(&policy, &data, start, false, &mut rng)?);
        }
        s.run_segments(round, trajs)?;
        let target = first + round as usize * cfg.rlhf.queries_per_round as usize;
        let have = s.asked_pairs()?.len();
        if have < target && mode == Mode::Live {
            s.ask(
                target - have,
                cfg.rlhf.query_selection,
                Some(&reward),
                &data,
                operator.as_mut(),
                &mut rng,
            )?;
        }
        if asynchronous && round == cfg.rlhf.rounds {
            // The last model learns from every question asked.
            s.wait_for_answers(usize::MAX, "final reward model")?;
        }
        reward = s.learn(round, &data, &mut policy)?;
    }

    // Evaluation and report.
    let policies = s.evaluate(&policy, &data)?;
    let last = s.rounds.iter().max_by_key(|r| r.round);
    let report = Report {
        scene: s.description.scene.clone(),
        backend: s.backend.name().to_string(),
        preference_queries: s.store.preferences()?.len(),
        reward_model_accuracy: last
            .and_then(|r| r.reward_holdout_accuracy.or(Some(r.reward_train_accuracy))),
        motion_cost_lambda: cfg.ppo.motion_cost,
        steps_per_trajectory: cfg.session.steps,
        fidelity: Some(Fidelity {
            full: [s.k.width, s.k.height],
            quick: {
                let q = crate::recon::scaled_intrinsics(&s.k, cfg.evaluation.quick_downsample);
                [q.width, q.height]
            },
            quick_iterations: cfg.evaluation.oracle_iterations,
        }),
        policies,
        rounds: s.rounds.clone(),
        wall_s: started.elapsed().as_secs_f64(),
    };
    write_json(&dir.join("report.json"), &report)?;
    if let Some(mut r) = s.recorder.take() {
        r.json(record::REPORT_TOPIC, &report)?;
        r.finish()?;
    }
    fs::write(dir.join("report.md"), crate::report::markdown(&report))
        .context("cannot write report.md")?;
    crate::report::plots(
        dir,
        &report,
        &s.description,
        &s.k,
        &s.cache,
        s.backend.as_ref(),
        &s.eval,
    )?;
    Ok(report)
}
