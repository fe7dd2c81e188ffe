//! One PrefView session — the paper's five steps against a control node,
//! over any transport:
//!
//! describe → random exploration segments on the arm (reconstructed in
//! background jobs while the arm moves on) → questions to the operator →
//! reward model → PPO on the replay environment → online rounds (policy
//! trajectories on the arm, new reconstructions, new questions) → evaluation
//! and report.
//!
//! One module per step: [`explore`] (step 1: capture and reconstruct
//! segments), [`mark`] (the inspector's regions of interest, with
//! `roi.source = "operator"`), [`ask`] (step 2: the operator's preferences), [`learn`]
//! (steps 3–4: reward model and PPO), [`online`] (step 5: online rounds) and
//! [`evaluate`] (the policies compared, paired by start); this file holds the
//! session's state and runs the steps in order.
//!
//! Everything lives in the session directory; every stage is idempotent over
//! what the directory already holds, so a session killed at any point resumes
//! by running it again with the same `--session-dir`.

mod ask;
mod evaluate;
mod explore;
pub use explore::CELLS_FILE;
mod learn;
mod mark;
mod online;

use std::fs;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use protocol::{CameraIntrinsics, ClientTransport, ControlClient, Description};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::cache::CaptureCache;
use crate::config::{Config, QuerySelection};
use crate::features::{FeatureExtractor, PooledFeatures};
use crate::files::write_json;
use crate::operator::{FileOperator, Operator, OperatorKind, SyntheticOperator, WebOperator};
use crate::ppo::Policy;
use crate::recon::{Reconstructor, View};
use crate::record::{self, Recorder};
use crate::results::{EvalView, Fidelity, Report, RoundRecord};
use crate::store::Store;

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
    /// The current segment's viewpoints captured so far, in order (the live
    /// view's highlighted frustums and path).
    visited: Vec<u32>,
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

    fn views(&self, ids: &[u32]) -> Vec<View> {
        ids.iter()
            .map(|id| {
                let c = self.cache.get(*id).expect("captured");
                View {
                    rgb: c.rgb.clone(),
                    mask: c.mask.clone(),
                    world_from_camera: c.meta.world_from_camera.to_isometry().expect("valid pose"),
                    intrinsics: self.k,
                }
            })
            .collect()
    }

    /// Records (and so shows live) the viewpoints' frustums, the current
    /// segment's visited ones highlighted.
    fn publish_viewpoints(&mut self) -> anyhow::Result<()> {
        if let Some(r) = &mut self.recorder {
            let now = protocol::ros::now_ns();
            let markers = crate::scene::viewpoints(
                &self.description,
                &self.visited,
                protocol::ros::Time::from_ns(now),
            );
            r.ros(crate::scene::VIEWPOINTS_TOPIC, now, &markers)?;
        }
        Ok(())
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

/// A step's progress: a bar on a terminal; elsewhere (a container's log, a
/// journal, a file) a log line at each quarter and at the end.
struct Progress {
    bar: indicatif::ProgressBar,
    what: String,
    len: u64,
    done: u64,
    started: std::time::Instant,
    lines: bool,
}

impl Progress {
    fn inc(&mut self, n: u64) {
        self.bar.inc(n);
        let before = self.done * 4 / self.len.max(1);
        self.done += n;
        if self.lines && self.done < self.len && self.done * 4 / self.len.max(1) > before {
            tracing::info!(
                "{}: {} of {} done after {:.0} s",
                self.what,
                self.done,
                self.len,
                self.started.elapsed().as_secs_f64()
            );
        }
    }

    fn finish_and_clear(&self) {
        self.bar.finish_and_clear();
        if self.lines {
            tracing::info!(
                "{}: all {} done in {:.0} s",
                self.what,
                self.len,
                self.started.elapsed().as_secs_f64()
            );
        }
    }
}

fn progress(len: u64, what: &str) -> Progress {
    use std::io::IsTerminal;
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
    Progress {
        bar,
        what: what.to_string(),
        len,
        done: 0,
        started: std::time::Instant::now(),
        lines: !std::io::stderr().is_terminal(),
    }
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
    // The live view first, so a client that connects sees the session from its start.
    let live = match (cfg.live.foxglove, mode) {
        (true, Mode::Live) => Some(crate::live::Live::start(&cfg.live)?),
        _ => None,
    };
    fs::create_dir_all(dir.join("recon"))
        .with_context(|| format!("cannot create session directory {}", dir.display()))?;
    // One process runs a folder; the lock goes with this process however it ends.
    let _lock = crate::files::lock_session_dir(dir)?;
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
    let _ui = match (cfg.operator.kind, mode) {
        (OperatorKind::Web, Mode::Live) => {
            let parts = crate::web::PageParts {
                backend: cfg.recon.backend(),
                segmenter: cfg.roi.segmenter(cfg.models.sam().as_ref())?,
            };
            let ui = crate::web::UiServer::start(&cfg.ui, dir, parts)?;
            ui.announce();
            Some(StopOnDrop(Some(ui)))
        }
        _ => None,
    };
    let mut cache = CaptureCache::open(&dir.join("captures"))?;
    if cfg.roi.source == crate::roi::RoiSource::Operator {
        // The camera's masks are the reference only: every step waits for the inspector's.
        cache.use_operator_masks(&dir.join(crate::roi::MASKS_DIR));
    }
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
            if let Some(l) = &live {
                r.set_live(l.clone());
            }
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
        visited: vec![],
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
    s.publish_viewpoints()?;

    // Ground truth at the held-out evaluation viewpoints.
    let eval_ids: Vec<u32> = s.description.evaluation.iter().map(|v| v.id).collect();
    for &id in &eval_ids {
        if !s.cache.contains(id) {
            s.capture(id)?;
        }
    }
    s.eval = s
        .description
        .evaluation
        .iter()
        .map(|v| {
            let c = s.cache.get(v.id).unwrap();
            EvalView {
                pose: c.meta.world_from_camera.to_isometry().expect("pose"),
                rgb: c.rgb.clone(),
                mask: c.mask.clone(),
                roi_kind: v.roi_kind.clone(),
            }
        })
        .collect();

    // Step 1: random exploration segments (resumed where a killed run stopped).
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
    // Step 1½: the inspector's regions of interest, where they come from marks.
    if cfg.roi.source == crate::roi::RoiSource::Operator {
        s.mark_rois(mode)?;
    }
    let data = s.env_data()?;
    let mut operator: Box<dyn Operator> = match cfg.operator.kind {
        OperatorKind::File => Box::new(FileOperator::new(
            &dir.join("queries"),
            Duration::from_secs_f64(cfg.operator.answer_timeout_s),
        )),
        OperatorKind::Web => Box::new(WebOperator),
        OperatorKind::Synthetic => Box::new(SyntheticOperator::new(&cfg.operator)),
    };
    let asynchronous = operator.asynchronous() && mode == Mode::Live;

    // Steps 2–4: the first questions, reward model and policy.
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
    let reward = s.learn(0, &data, &mut policy)?;

    // Step 5: online rounds.
    let policy = s.online_rounds(mode, &data, operator.as_mut(), policy, reward, &mut rng)?;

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
                let q = s.k.scaled(cfg.evaluation.quick_downsample);
                [q.width, q.height]
            },
            quick_iterations: cfg.evaluation.oracle_iterations,
            quick_backend: cfg.recon.quick_kind().into(),
        }),
        roi: std::fs::read_to_string(dir.join(mark::SUMMARY_FILE))
            .ok()
            .and_then(|t| serde_json::from_str(&t).ok())
            .filter(|_| cfg.roi.source == crate::roi::RoiSource::Operator),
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
