//! Step 1½ (`roi.source = "operator"`): the inspector marks the regions of
//! interest on the first step's captures — on the page, from a marks file,
//! or the synthetic inspector from the camera's ground truth — and the
//! marks become every view's ROI mask through the reconstruction's depth.
//!
//! Marks are committed to the store (and recorded) image by image; the ROI
//! set and the projected masks are files of the session directory, so a
//! killed session resumes from what it holds.

use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use protocol::ClientTransport;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use super::{Mode, Session};
use crate::imageio::write_raw_png;
use crate::operator::OperatorKind;
use crate::recon::grid::GridReconstructor;
use crate::recon::{JobControl, Reconstructor, View};
use crate::record::RoiClicksRecord;
use crate::results::RoiSummary;
use crate::roi::lift::{DepthView, MarkedView, RoiSet};
use crate::roi::segment::iou;
use crate::roi::{self, Click};
use crate::store::MarkOutcome;

/// What the marking step made, relative to the session directory.
pub(super) const SUMMARY_FILE: &str = "roi/summary.json";

/// How the projected masks agree with the camera's ground truth, where it has one.
#[derive(Debug, Clone, Serialize)]
pub struct Agreement {
    /// Views compared (those whose truth or projection is non-empty).
    pub views: usize,
    pub mean_iou: f64,
    pub min_iou: f64,
}

impl<T: ClientTransport> Session<'_, T> {
    /// Each view with the depth of one grid model of them all (the geometry
    /// the ROI's lifting and its cells use; the model's colour is not used).
    pub(super) fn depth_views(&self, views: &[View]) -> anyhow::Result<Vec<DepthView>> {
        let grid = GridReconstructor {
            config: self.cfg.recon.grid.clone(),
        };
        let model = grid.fit(views, &JobControl::default())?;
        Ok(views
            .iter()
            .map(|v| {
                DepthView::new(
                    v.world_from_camera,
                    self.k,
                    &model.render(&v.world_from_camera, &self.k),
                    &v.rgb,
                )
            })
            .collect())
    }

    /// The masks from the inspector's marks: loaded when an earlier run made
    /// them, made now otherwise. Every later step reads them from the cache.
    pub(super) fn mark_rois(&mut self, mode: Mode) -> anyhow::Result<()> {
        self.enter(crate::files::Phase::Marking, 0);
        // The cache already takes its masks from here (the session set it up).
        let masks_dir = self.dir.join(roi::MASKS_DIR);
        let all = self.cache.ids();
        if self.dir.join(roi::SET_FILE).exists()
            && all
                .iter()
                .all(|id| masks_dir.join(format!("vp{id}.png")).exists())
        {
            tracing::info!("ROI masks from the inspector's marks of an earlier run");
            return self.rescore_segments();
        }
        let first = self
            .store
            .segments()?
            .into_iter()
            .filter(|s| s.round == 0)
            .min_by_key(|s| s.id)
            .context("no exploration segment to mark")?;
        let ids = roi::images_to_mark(&first.viewpoints, self.cfg.roi.images as usize);
        self.store.post_mark_images(&ids)?;
        let segmenter = self.cfg.roi.segmenter(self.cfg.models.sam().as_ref())?;
        let (w, h) = (self.k.width as usize, self.k.height as usize);
        // Who marks. A replay has the recording's marks and asks nobody.
        enum Marker {
            Page,
            File(std::path::PathBuf),
            Synthetic,
            Nobody,
        }
        let marker = match (mode, self.cfg.operator.kind, &self.cfg.roi.marks_file) {
            (Mode::Replay, _, _) => Marker::Nobody,
            (Mode::Live, OperatorKind::Web, _) => Marker::Page,
            (Mode::Live, _, Some(path)) => Marker::File(path.clone()),
            (Mode::Live, _, None) => Marker::Synthetic,
        };
        // The clicks of every image: stored ones first (a killed run's, the page's).
        let have: Vec<u32> = self.store.marks()?.iter().map(|m| m.viewpoint).collect();
        match marker {
            Marker::Nobody => {}
            Marker::Page => self.wait_for_marks(&ids)?,
            Marker::File(path) => {
                let operator = "file";
                for m in roi::read_marks_file(&path)? {
                    if !ids.contains(&m.viewpoint) {
                        tracing::warn!(viewpoint = m.viewpoint, file = %path.display(), "marks for an image the session did not ask about are ignored");
                        continue;
                    }
                    if !have.contains(&m.viewpoint) {
                        self.commit_marks(m.viewpoint, &m.clicks, operator)?;
                    }
                }
            }
            Marker::Synthetic => {
                let operator = "synthetic";
                let mut rng = ChaCha8Rng::seed_from_u64(self.cfg.session.seed ^ 0x524f49);
                for &id in ids.iter().filter(|id| !have.contains(id)) {
                    let c = self.cache.get(id).expect("captured");
                    let Some(truth) = c.reference.clone() else {
                        bail!("the synthetic inspector marks from the camera's ground-truth masks, and viewpoint {id}'s capture has none; give roi.marks_file, mark on the page (operator.kind = \"web\"), or turn the control node's camera.roi_mask on");
                    };
                    let rgb = c.rgb.clone();
                    let m = roi::marker::mark(
                        segmenter.as_ref(),
                        &rgb,
                        &truth,
                        w,
                        h,
                        &self.cfg.roi.marker,
                        &mut rng,
                    )?;
                    self.commit_marks(id, &m.clicks, operator)?;
                }
            }
        }
        let marks = self.store.marks()?;
        if marks.is_empty() {
            bail!("no image of the first step is marked: the ROI cannot be found without the inspector's marks (a replay needs a recording with /prefview/roi/clicks)");
        }
        let started = Instant::now();
        // The geometry: one grid model of every captured view (the depth only).
        let views = self.views(&all);
        let depth = self
            .depth_views(&views)
            .context("the geometry model for the ROI could not be fitted")?;
        let marks_dir = self.dir.join(roi::MARKS_DIR);
        std::fs::create_dir_all(&marks_dir)?;
        let mut marked = Vec::new();
        for m in &marks {
            let c = self.cache.get(m.viewpoint).expect("captured");
            let mask = segmenter.segment(&c.rgb, w, h, &m.clicks)?;
            write_raw_png(
                &marks_dir.join(format!("vp{}.png", m.viewpoint)),
                w as u32,
                h as u32,
                1,
                &mask,
            )?;
            // Recorded as used: the image's final clicks and the mask they gave.
            if let Some(r) = &mut self.recorder {
                r.roi_marks(
                    &RoiClicksRecord {
                        viewpoint: m.viewpoint,
                        clicks: m.clicks.clone(),
                        operator: m.operator.clone(),
                        segmenter: segmenter.name().into(),
                    },
                    &mask,
                    c.width,
                    c.height,
                    c.meta.stamp_ns,
                )?;
            }
            let i = all
                .iter()
                .position(|id| *id == m.viewpoint)
                .expect("cached");
            marked.push(MarkedView {
                view: depth[i].clone(),
                mask,
            });
        }
        let set = RoiSet::build(&marked, &depth, &self.cfg.roi.lift);
        crate::files::write_json(&self.dir.join(roi::SET_FILE), &set)?;
        if let Some(r) = &mut self.recorder {
            let now = protocol::ros::now_ns();
            let cells = crate::record::markers::roi_cells(
                set.cell_m,
                &set.cells,
                protocol::ros::Time::from_ns(now),
            );
            r.ros(crate::record::markers::ROI_TOPIC, now, &cells)?;
        }
        let (mut cand, mut eval) = (vec![], vec![]);
        let marked_ids: Vec<u32> = marks.iter().map(|m| m.viewpoint).collect();
        for (i, id) in all.iter().enumerate() {
            let mask = set.project(&depth[i], &self.cfg.roi.lift);
            if !marked_ids.contains(id) {
                if let Some(v) = self
                    .cache
                    .get(*id)
                    .and_then(|c| c.reference.as_ref())
                    .and_then(|r| iou(&mask, r))
                {
                    if self.description.evaluation.iter().any(|e| e.id == *id) {
                        eval.push(v);
                    } else {
                        cand.push(v);
                    }
                }
            }
            self.cache.set_operator_mask(*id, &mask)?;
        }
        let agreement = |v: &[f64]| {
            (!v.is_empty()).then(|| Agreement {
                views: v.len(),
                mean_iou: v.iter().sum::<f64>() / v.len() as f64,
                min_iou: v.iter().copied().fold(f64::INFINITY, f64::min),
            })
        };
        let (cand, eval) = (agreement(&cand), agreement(&eval));
        let pair = |a: &Option<Agreement>| a.as_ref().map(|a| [a.mean_iou, a.min_iou]);
        crate::files::write_json(
            &self.dir.join(SUMMARY_FILE),
            &RoiSummary {
                source: "operator".into(),
                operator: marks
                    .first()
                    .map(|m| m.operator.clone())
                    .unwrap_or_default(),
                segmenter: segmenter.name().into(),
                marked_images: marks.len(),
                clicks: marks.iter().map(|m| m.clicks.len()).sum(),
                candidates_iou: pair(&cand),
                evaluation_iou: pair(&eval),
            },
        )?;
        let said = |a: &Option<Agreement>| match a {
            Some(a) => format!(
                "IoU {:.2} on average, {:.2} at worst over {} views",
                a.mean_iou, a.min_iou, a.views
            ),
            None => "no ground truth to compare with".into(),
        };
        self.rescore_segments()?;
        tracing::info!(
            "ROI from {} marked images: {} voxels of {:.1} mm in base_link, projected into {} views in {:.1} s; against the camera's masks: candidates {}, evaluation views {}",
            marks.len(),
            set.len(),
            set.cell_m * 1000.0,
            all.len(),
            started.elapsed().as_secs_f64(),
            said(&cand),
            said(&eval)
        );
        Ok(())
    }

    /// Scores again, with the new masks, the segments scored before the ROI existed.
    fn rescore_segments(&mut self) -> anyhow::Result<()> {
        // The evaluation views are the description's, in its order.
        for (e, v) in self.eval.iter_mut().zip(&self.description.evaluation) {
            e.mask = self.cache.get(v.id).and_then(|c| c.mask.clone());
        }
        if self.eval.iter().all(|e| e.mask.is_none()) {
            return Ok(());
        }
        for seg in self.store.segments()? {
            let (Some(path), Some(old)) = (&seg.model_path, seg.scores) else {
                continue;
            };
            if old.roi_psnr.is_some() {
                continue;
            }
            let model = self
                .backend
                .load(std::path::Path::new(path))
                .with_context(|| format!("segment {}'s model, to score it in the ROI", seg.id))?;
            let scores = self.score_model(model.as_ref());
            self.store.set_reconstruction(seg.id, path, &scores)?;
        }
        Ok(())
    }

    /// Commits one image's clicks to the store.
    fn commit_marks(
        &mut self,
        viewpoint: u32,
        clicks: &[Click],
        operator: &str,
    ) -> anyhow::Result<()> {
        let key = format!("{operator}-vp{viewpoint}");
        match self.store.put_mark(viewpoint, clicks, operator, &key)? {
            MarkOutcome::Stored | MarkOutcome::Repeat => Ok(()),
            other => bail!("the marks of viewpoint {viewpoint} could not be stored: {other:?}"),
        }
    }

    /// Waits until the inspector says on the page that marking is done (the
    /// page commits each image's marks to the store itself).
    fn wait_for_marks(&mut self, ids: &[u32]) -> anyhow::Result<()> {
        tracing::info!(
            images = ids.len(),
            "mark the regions of interest on the operator page: click on damage (shift-click or right-click: not damage), then Done"
        );
        let started = Instant::now();
        loop {
            self.stopped()?;
            if self.store.marks_done()? && !self.store.marks()?.is_empty() {
                return Ok(());
            }
            if started.elapsed().as_secs_f64() > self.cfg.operator.answer_timeout_s {
                bail!("the regions of interest were not marked on the operator page within {:.0} s (operator.answer_timeout_s); the marks so far are kept — run again with the same --session-dir to go on", self.cfg.operator.answer_timeout_s);
            }
            std::thread::sleep(Duration::from_millis(200));
        }
    }
}
