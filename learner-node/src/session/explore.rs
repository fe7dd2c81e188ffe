//! Step 1 of the paper: robotic exploration. The arm moves to each viewpoint
//! of a trajectory and captures; each segment of `session.steps` captures is
//! reconstructed in a background job while the arm moves on, then scored at
//! the held-out evaluation viewpoints. The captures' features are the
//! observations the policy and the reward model see.

use anyhow::{bail, Context};
use protocol::{ClientTransport, ControlError};
use std::time::{Duration, Instant};

use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;

use super::{progress, Mode, Session};
use crate::env::EnvData;
use crate::files::Phase;
use crate::recon::ReconJob;
use crate::record;
use crate::roi::cells::RoiCells;
use crate::store::Segment;

/// The ROI's cells and what each candidate resolves, in the session directory.
pub const CELLS_FILE: &str = "roi_cells.json";

impl<T: ClientTransport> Session<'_, T> {
    /// Moves and captures, pausing while the control node is gone or
    /// another learner holds the arm, and carrying on when that is over.
    pub(super) fn capture(&mut self, id: u32) -> anyhow::Result<f64> {
        let mut paused_since: Option<Instant> = None;
        let mut held_since: Option<Instant> = None;
        loop {
            self.stopped()?;
            match self.client.move_and_capture(id) {
                Ok(c) => {
                    if paused_since.is_some() {
                        tracing::info!("control node is back; the session continues");
                    }
                    if held_since.is_some() {
                        tracing::info!("the arm is this session's again; the session continues");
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
                // Another learner holds the arm (this one's lease lapsed while
                // it was silent, or a second session on one cell): wait for it.
                Err(ControlError::Busy { reason }) => {
                    let since = *held_since.get_or_insert_with(|| {
                        tracing::warn!("the arm is not this session's: {reason}; the session waits for it (Ctrl-C to stop)");
                        Instant::now()
                    });
                    if since.elapsed() > Duration::from_secs_f64(self.cfg.link.reconnect_timeout_s)
                    {
                        bail!("another learner has held the arm for {:.0} s (link.reconnect_timeout_s): {reason}; stop that session, or run this one again with the same --session-dir once it has ended", since.elapsed().as_secs_f64());
                    }
                    std::thread::sleep(Duration::from_secs(1));
                }
                Err(e) => {
                    return Err(anyhow::Error::new(e)
                        .context(format!("move_and_capture at viewpoint {id}")))
                }
            }
        }
    }

    /// Finishes a segment's reconstruction job: scores it and records it.
    pub(super) fn finish(&mut self, seg: i64, job: ReconJob) -> anyhow::Result<()> {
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
            let now = protocol::ros::now_ns();
            let cloud =
                crate::record::markers::cloud(&model.points(), protocol::ros::Time::from_ns(now));
            r.ros(crate::record::markers::CLOUD_TOPIC, now, &cloud)?;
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

    /// Step 1: `session.trajectories` random segments of `session.steps`
    /// viewpoints (drawn from `rng` whether or not they still need running,
    /// so a resumed session draws the same ones and runs those a killed run
    /// left), then every candidate captured once, so PPO can replay any action.
    pub(super) fn explore(&mut self, mode: Mode, rng: &mut ChaCha8Rng) -> anyhow::Result<()> {
        self.enter(Phase::Exploring, 0);
        let steps = self.cfg.session.steps as usize;
        let done = self
            .store
            .segments()?
            .iter()
            .filter(|x| x.round == 0)
            .count();
        let mut explore = Vec::new();
        for t in 0..self.cfg.session.trajectories as usize {
            let mut ids: Vec<u32> = self.description.candidates.iter().map(|v| v.id).collect();
            ids.shuffle(rng);
            ids.truncate(steps);
            if t >= done && mode == Mode::Live {
                explore.push(ids);
            }
        }
        self.run_segments(0, explore)?;
        let all: Vec<u32> = self.description.candidates.iter().map(|v| v.id).collect();
        for id in all {
            if !self.cache.contains(id) {
                self.capture(id)?;
            }
        }
        Ok(())
    }

    /// Executes trajectories on the arm, reconstructing each segment in the
    /// background while the arm moves on to the next.
    pub(super) fn run_segments(
        &mut self,
        round: u32,
        trajectories: Vec<Vec<u32>>,
    ) -> anyhow::Result<()> {
        let mut pending: Option<(i64, ReconJob)> = None;
        let mut bar = progress(
            trajectories.len() as u64,
            &format!("round {round}: segments"),
        );
        self.round = round;
        self.enter(Phase::Exploring, round);
        for ids in trajectories {
            self.visited.clear();
            for &id in &ids {
                self.capture(id)?;
                self.visited.push(id);
                self.publish_viewpoints()?;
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

    pub(super) fn env_data(&self) -> anyhow::Result<EnvData> {
        let mut data = EnvData::from_captures(
            &self.description,
            &self.cache,
            self.features.as_ref(),
            self.cfg.reward.inputs,
        )?;
        data.roi_cells = Some(self.roi_cells()?);
        Ok(data)
    }

    /// The ROI's cells and which candidates resolve them, lifted from every
    /// candidate's mask by one grid model of every candidate's capture
    /// (its depth only); written to `roi_cells.json`.
    fn roi_cells(&self) -> anyhow::Result<RoiCells> {
        let started = Instant::now();
        let ids: Vec<u32> = self.description.candidates.iter().map(|v| v.id).collect();
        let views = self.views(&ids);
        if views.iter().all(|v| v.mask.is_none()) {
            tracing::info!("no capture has an ROI mask, so no step resolves any ROI cell");
            return Ok(RoiCells {
                resolved: vec![vec![]; views.len()],
                ..Default::default()
            });
        }
        let depth = self
            .depth_views(&views)
            .context("the geometry model of the ROI's cells could not be fitted")?;
        let masks: Vec<Option<&[u8]>> = views.iter().map(|v| v.mask.as_deref()).collect();
        let cells = RoiCells::build(&depth, &masks, &self.cfg.roi.cells);
        let mut per: Vec<usize> = cells.resolved.iter().map(Vec::len).collect();
        per.sort_unstable();
        tracing::info!(
            cells = cells.len(),
            median_resolved = per[per.len() / 2],
            resolved_by_any = format!("{:.2}", cells.covered(&(0..per.len()).collect::<Vec<_>>())),
            seconds = format!("{:.1}", started.elapsed().as_secs_f64()),
            "the ROI lifted into cells; each candidate's resolved cells are the reward model's inputs and the ROI-aware baseline's goal"
        );
        crate::files::write_json(&self.dir.join(CELLS_FILE), &cells)?;
        Ok(cells)
    }
}
