//! One PrefView session — the paper's five steps against a control node,
//! over any transport:
//!
//! describe → random exploration segments on the arm (reconstructed in
//! background jobs while the arm moves on) → questions to the operator →
//! reward model → PPO on the replay environment → online rounds (policy
//! trajectories on the arm, new reconstructions, new questions) → evaluation
//! and report.
//!
//! One module per step: [`open`] (the folder locked, the description
//! checked, the store, cache, recording, page and networks; the ground
//! truth), [`explore`] (step 1: capture and reconstruct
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
mod open;

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::bail;
use protocol::{CameraIntrinsics, ClientTransport, ControlClient, Description};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::cache::CaptureCache;
use crate::config::Config;
use crate::features::FeatureExtractor;
use crate::operator::{FileOperator, Operator, OperatorKind, SyntheticOperator, WebOperator};
use crate::recon::{Reconstructor, View};
use crate::record::Recorder;
use crate::results::{EvalView, Report, RoundRecord};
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
    /// Says which step the session is in, in `phase.json` for the page. A
    /// failed write is logged, not fatal: the file informs and holds no data.
    fn enter(&self, phase: crate::files::Phase, round: u32) {
        if let Err(e) = crate::files::write_phase(&self.dir, phase, round) {
            tracing::warn!("the page cannot be told the session's step: {e:#}");
        }
    }

    /// Renews this session's hold of the arm (every request does; a ping
    /// moves nothing). A control node that does not answer is the next
    /// move's business: logged here, not fatal.
    fn renew_lease(&mut self) {
        if let Err(e) = self.client.liveness() {
            tracing::debug!("the lease could not be renewed: {e}");
        }
    }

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
            let markers = crate::record::markers::viewpoints(
                &self.description,
                &self.visited,
                protocol::ros::Time::from_ns(now),
            );
            r.ros(crate::record::markers::VIEWPOINTS_TOPIC, now, &markers)?;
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
/// journal, a file) a log line at each quarter, after any item done a
/// minute or more after the last line (oracle-greedy's trajectories take
/// over a minute each), and at the end.
struct Progress {
    bar: indicatif::ProgressBar,
    what: String,
    len: u64,
    done: u64,
    started: std::time::Instant,
    last_line: std::time::Instant,
    lines: bool,
}

impl Progress {
    fn inc(&mut self, n: u64) {
        self.bar.inc(n);
        let before = self.done * 4 / self.len.max(1);
        self.done += n;
        let quarter = self.done * 4 / self.len.max(1) > before;
        let quiet = self.last_line.elapsed() >= Duration::from_secs(60);
        if self.lines && self.done < self.len && (quarter || quiet) {
            self.last_line = std::time::Instant::now();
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
        last_line: std::time::Instant::now(),
        lines: !std::io::stderr().is_terminal(),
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
    // The folder's lock, the live view and the page last as long as this call.
    let (_held, mut s) = Session::open(client, cfg, dir, stop, mode)?;
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.session.seed);
    s.publish_viewpoints()?;
    s.capture_ground_truth()?;

    // Step 1: random exploration segments (resumed where a killed run
    // stopped), then every candidate captured once, so PPO can replay any action.
    s.explore(mode, &mut rng)?;
    // Step 1½: the inspector's regions of interest, where they come from marks.
    if cfg.roi.source == crate::roi::RoiSource::Operator {
        s.mark_rois(mode)?;
    }
    let data = s.env_data()?;
    let mut operator = operator_for(cfg, dir);

    // Steps 2–4: the first questions, reward model and policy.
    let (policy, reward) = s.first_policy(mode, &data, operator.as_mut(), &mut rng)?;

    // Step 5: online rounds.
    let policy = s.online_rounds(mode, &data, operator.as_mut(), policy, reward, &mut rng)?;

    // Evaluation and report.
    let policies = s.evaluate(&policy, &data)?;
    s.write_report(policies, started)
}

/// The operator `operator.kind` names.
fn operator_for(cfg: &Config, dir: &Path) -> Box<dyn Operator> {
    match cfg.operator.kind {
        OperatorKind::File => Box::new(FileOperator::new(
            &dir.join("queries"),
            Duration::from_secs_f64(cfg.operator.answer_timeout_s),
        )),
        OperatorKind::Web => Box::new(WebOperator),
        OperatorKind::Synthetic => Box::new(SyntheticOperator::new(&cfg.operator)),
    }
}
