//! One session against a control node, over any transport.
//!
//! Step 1 (describe) and step 2 (random exploration) of the paper's method,
//! with every capture and its metadata written to the session directory.

use std::fs::{self, File};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use anyhow::{bail, Context};
use protocol::{CaptureMeta, ClientTransport, ControlClient, Description};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::config::SessionSection;
use crate::imageio::write_png;

/// A new session directory name under `root`: `<root>/<UTC time>-<pid>`.
pub fn new_session_dir(root: &Path) -> PathBuf {
    let stamp = humantime::format_rfc3339_seconds(std::time::SystemTime::now())
        .to_string()
        .replace(':', "-");
    root.join(format!("{stamp}-{}", std::process::id()))
}

/// One explored trajectory.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrajectorySummary {
    /// Viewpoint ids in visiting order.
    pub viewpoints: Vec<u32>,
    /// Sum of the moves' end-effector path lengths, metres.
    pub path_length_m: f64,
}

/// What a session did, as written to `summary.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SessionSummary {
    /// Where everything was written.
    pub session_dir: PathBuf,
    /// False when the session was interrupted.
    pub completed: bool,
    /// Arm model, backend and scene from the description.
    pub arm: String,
    pub backend: String,
    pub scene: String,
    /// Candidate and evaluation viewpoints offered.
    pub candidates: usize,
    pub evaluation_viewpoints: usize,
    /// Exploration trajectories, in order.
    pub trajectories: Vec<TrajectorySummary>,
    /// Captures taken (training + evaluation).
    pub captures: usize,
    /// Median and worst request-to-image time of a capture, milliseconds.
    pub capture_p50_ms: f64,
    pub capture_max_ms: f64,
    /// Wall time of the session, seconds.
    pub wall_s: f64,
}

impl SessionSummary {
    /// A few lines for a person.
    pub fn render(&self) -> String {
        let mut s = format!(
            "session {}\n  arm {} ({}), scene {}\n  {} candidate and {} evaluation viewpoints\n",
            self.session_dir.display(),
            self.arm,
            self.backend,
            self.scene,
            self.candidates,
            self.evaluation_viewpoints
        );
        for (i, t) in self.trajectories.iter().enumerate() {
            s += &format!(
                "  trajectory {i}: {} viewpoints, path length {:.3} m\n",
                t.viewpoints.len(),
                t.path_length_m
            );
        }
        s += &format!(
            "  {} captures, capture p50 {:.1} ms, max {:.1} ms, wall {:.1} s{}\n",
            self.captures,
            self.capture_p50_ms,
            self.capture_max_ms,
            self.wall_s,
            if self.completed { "" } else { " (interrupted)" }
        );
        s
    }
}

#[derive(Serialize)]
struct CaptureRecord<'a> {
    #[serde(flatten)]
    meta: &'a CaptureMeta,
    image: String,
    mask: Option<String>,
    trajectory: Option<usize>,
}

/// Runs describe → random exploration → evaluation captures, writing to `dir`.
/// Returns early (with `completed: false`) when `stop` is set.
pub fn run_session<T: ClientTransport>(
    client: &mut ControlClient<T>,
    cfg: &SessionSection,
    dir: &Path,
    stop: &AtomicBool,
) -> anyhow::Result<SessionSummary> {
    let started = Instant::now();
    let captures_dir = dir.join("captures");
    fs::create_dir_all(&captures_dir)
        .with_context(|| format!("cannot create session directory {}", dir.display()))?;
    let description: Description = client.describe().context("describe failed")?;
    if description.candidates.len() < cfg.steps as usize {
        bail!(
            "the control node offers {} candidate viewpoints but session.steps is {}; lower session.steps or widen the viewpoint set",
            description.candidates.len(),
            cfg.steps
        );
    }
    write_json(&dir.join("description.json"), &description)?;
    let mut log = BufWriter::new(
        File::create(dir.join("captures.jsonl")).context("cannot create captures.jsonl")?,
    );
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let mut latencies = Vec::new();
    let mut trajectories = Vec::new();
    let mut completed = true;

    let mut capture =
        |vp: u32, trajectory: Option<usize>, latencies: &mut Vec<f64>| -> anyhow::Result<f64> {
            let t = Instant::now();
            let cap = client
                .move_and_capture(vp)
                .with_context(|| format!("move_and_capture at viewpoint {vp} failed"))?;
            latencies.push(t.elapsed().as_secs_f64() * 1e3);
            let stem = format!("{:04}-vp{}", cap.meta.sequence, vp);
            let (image, mask) = (
                format!("captures/{stem}.png"),
                cap.roi_mask
                    .as_ref()
                    .map(|_| format!("captures/{stem}-roi.png")),
            );
            if cfg.save_images {
                write_png(&dir.join(&image), &cap.image)?;
                if let (Some(m), Some(p)) = (&cap.roi_mask, &mask) {
                    write_png(&dir.join(p), m)?;
                }
            }
            let rec = CaptureRecord {
                meta: &cap.meta,
                image,
                mask,
                trajectory,
            };
            serde_json::to_writer(&mut log, &rec)?;
            log.write_all(b"\n")?;
            // Each record reaches the disk before the next move.
            log.flush().context("cannot write captures.jsonl")?;
            Ok(cap.meta.path_length_m)
        };

    'explore: for t in 0..cfg.trajectories as usize {
        let mut ids: Vec<u32> = description.candidates.iter().map(|v| v.id).collect();
        ids.shuffle(&mut rng);
        ids.truncate(cfg.steps as usize);
        let mut path = 0.0;
        for (step, &vp) in ids.iter().enumerate() {
            if stop.load(Ordering::Relaxed) {
                completed = false;
                break 'explore;
            }
            let len = capture(vp, Some(t), &mut latencies)?;
            // The first move comes from wherever the arm was: not part of the trajectory.
            if step > 0 {
                path += len;
            }
        }
        tracing::info!(
            trajectory = t,
            path_length_m = format!("{path:.3}"),
            "trajectory explored"
        );
        trajectories.push(TrajectorySummary {
            viewpoints: ids,
            path_length_m: path,
        });
    }
    if completed {
        for v in &description.evaluation {
            if stop.load(Ordering::Relaxed) {
                completed = false;
                break;
            }
            capture(v.id, None, &mut latencies)?;
        }
    }
    let mut sorted = latencies.clone();
    sorted.sort_by(f64::total_cmp);
    let summary = SessionSummary {
        session_dir: dir.to_path_buf(),
        completed,
        arm: description.arm.clone(),
        backend: description.backend.clone(),
        scene: description.scene.clone(),
        candidates: description.candidates.len(),
        evaluation_viewpoints: description.evaluation.len(),
        trajectories,
        captures: latencies.len(),
        capture_p50_ms: sorted.get(sorted.len() / 2).copied().unwrap_or(0.0),
        capture_max_ms: sorted.last().copied().unwrap_or(0.0),
        wall_s: started.elapsed().as_secs_f64(),
    };
    write_json(&dir.join("summary.json"), &summary)?;
    Ok(summary)
}

/// Writes pretty JSON atomically (temp file + rename), so a crash never leaves half a file.
pub fn write_json<T: Serialize>(path: &Path, value: &T) -> anyhow::Result<()> {
    let tmp = path.with_extension("json.tmp");
    let mut f = BufWriter::new(
        File::create(&tmp).with_context(|| format!("cannot create {}", tmp.display()))?,
    );
    serde_json::to_writer_pretty(&mut f, value)?;
    f.write_all(b"\n")?;
    f.into_inner()
        .map_err(|e| e.into_error())?
        .sync_all()
        .with_context(|| format!("cannot write {}", tmp.display()))?;
    fs::rename(&tmp, path).with_context(|| format!("cannot write {}", path.display()))?;
    Ok(())
}
