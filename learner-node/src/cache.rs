//! Every capture, cached by viewpoint id on disk (the scene is static): later
//! steps read observations from here instead of moving the arm.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::Context;
use protocol::{Capture, CaptureMeta};

use crate::imageio::{read_png, write_raw_png};

/// One cached capture, with tightly packed bytes.
#[derive(Debug, Clone)]
pub struct Cached {
    pub meta: CaptureMeta,
    pub width: u32,
    pub height: u32,
    pub rgb: Vec<u8>,
    /// The ROI mask every step uses: the camera's (`roi.source = "scene"`) or
    /// the one projected from the inspector's marks (`"operator"`).
    pub mask: Option<Vec<u8>>,
    /// The camera's own mask where it sent one (the scene's ground truth),
    /// kept as the reference when the masks come from the inspector.
    pub reference: Option<Vec<u8>>,
}

/// The cache directory `<session>/captures`.
pub struct CaptureCache {
    dir: PathBuf,
    entries: BTreeMap<u32, Cached>,
    /// Where the inspector's projected masks are (`roi.source = "operator"`).
    operator_masks: Option<PathBuf>,
}

impl CaptureCache {
    /// Opens the cache, loading what an earlier run left (a session resumes from it).
    pub fn open(dir: &Path) -> anyhow::Result<Self> {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        let mut entries = BTreeMap::new();
        for e in std::fs::read_dir(dir)? {
            let p = e?.path();
            if p.extension().and_then(|e| e.to_str()) != Some("json") {
                continue;
            }
            let meta: CaptureMeta = match std::fs::read_to_string(&p)
                .ok()
                .and_then(|t| serde_json::from_str(&t).ok())
            {
                Some(m) => m,
                None => {
                    tracing::warn!(file = %p.display(), "ignoring an unreadable cache record (it will be captured again)");
                    continue;
                }
            };
            let stem = format!("vp{}", meta.viewpoint_id);
            let (w, h, ch, rgb) = match read_png(&dir.join(format!("{stem}.png"))) {
                Ok(v) if v.2 == 3 => v,
                _ => continue,
            };
            let _ = ch;
            let mask = read_png(&dir.join(format!("{stem}-roi.png")))
                .ok()
                .filter(|m| m.2 == 1 && m.0 == w && m.1 == h)
                .map(|m| m.3);
            entries.insert(
                meta.viewpoint_id,
                Cached {
                    meta,
                    width: w,
                    height: h,
                    rgb,
                    reference: mask.clone(),
                    mask,
                },
            );
        }
        Ok(Self {
            dir: dir.into(),
            entries,
            operator_masks: None,
        })
    }

    /// From now on the masks come from the inspector's marks: each capture's
    /// mask is `<dir>/vp<id>.png` where one has been projected, none before;
    /// the camera's stays the reference.
    pub fn use_operator_masks(&mut self, dir: &Path) {
        self.operator_masks = Some(dir.into());
        let ids: Vec<u32> = self.entries.keys().copied().collect();
        for id in ids {
            self.reload_mask(id);
        }
    }

    fn reload_mask(&mut self, id: u32) {
        let Some(dir) = &self.operator_masks else {
            return;
        };
        let e = self.entries.get_mut(&id).expect("cached");
        e.mask = read_png(&dir.join(format!("vp{id}.png")))
            .ok()
            .filter(|m| m.2 == 1 && m.0 == e.width && m.1 == e.height)
            .map(|m| m.3);
    }

    /// Sets a capture's operator mask (written to the operator masks' directory first).
    pub fn set_operator_mask(&mut self, id: u32, mask: &[u8]) -> anyhow::Result<()> {
        let dir = self
            .operator_masks
            .clone()
            .context("set_operator_mask needs use_operator_masks first")?;
        let e = self
            .entries
            .get_mut(&id)
            .context("set_operator_mask: not captured")?;
        anyhow::ensure!(mask.len() == (e.width * e.height) as usize, "mask size");
        std::fs::create_dir_all(&dir)?;
        let tmp = dir.join(format!(".vp{id}.png.tmp"));
        write_raw_png(&tmp, e.width, e.height, 1, mask)?;
        std::fs::rename(&tmp, dir.join(format!("vp{id}.png")))?;
        e.mask = Some(mask.to_vec());
        Ok(())
    }

    /// Viewpoint ids of every capture.
    pub fn ids(&self) -> Vec<u32> {
        self.entries.keys().copied().collect()
    }

    /// Stores a capture (images first, the record last, each by rename: a kill leaves no half entry).
    pub fn insert(&mut self, c: &Capture) -> anyhow::Result<&Cached> {
        let (w, h) = (c.image.width, c.image.height);
        let packed = (w * 3) as usize;
        let rgb: Vec<u8> = if c.image.step as usize == packed {
            c.image.data.to_vec()
        } else {
            c.image
                .data
                .chunks(c.image.step as usize)
                .flat_map(|r| r[..packed].to_vec())
                .collect()
        };
        let mask = c.roi_mask.as_ref().map(|m| m.data.to_vec());
        let stem = format!("vp{}", c.meta.viewpoint_id);
        let put = |name: String, w: u32, h: u32, ch: usize, data: &[u8]| -> anyhow::Result<()> {
            let tmp = self.dir.join(format!(".{name}.tmp"));
            write_raw_png(&tmp, w, h, ch, data)?;
            std::fs::rename(&tmp, self.dir.join(name))?;
            Ok(())
        };
        put(format!("{stem}.png"), w, h, 3, &rgb)?;
        if let Some(m) = &mask {
            put(format!("{stem}-roi.png"), w, h, 1, m)?;
        }
        crate::files::write_json(&self.dir.join(format!("{stem}.json")), &c.meta)?;
        self.entries.insert(
            c.meta.viewpoint_id,
            Cached {
                meta: c.meta.clone(),
                width: w,
                height: h,
                rgb,
                reference: mask.clone(),
                mask,
            },
        );
        self.reload_mask(c.meta.viewpoint_id);
        Ok(&self.entries[&c.meta.viewpoint_id])
    }

    /// The capture at a viewpoint, if taken.
    pub fn get(&self, viewpoint: u32) -> Option<&Cached> {
        self.entries.get(&viewpoint)
    }

    /// Whether the viewpoint has been captured.
    pub fn contains(&self, viewpoint: u32) -> bool {
        self.entries.contains_key(&viewpoint)
    }
}
