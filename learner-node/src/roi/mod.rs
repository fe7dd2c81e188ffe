//! Regions of interest marked by the inspector (the paper's SAM step).
//!
//! A real cell has no scene file: the inspector marks the damage on the
//! first step's captures with positive and negative clicks. [`segment`]
//! turns the clicks on one image into a mask (built in, no weights; or SAM
//! from ONNX files the user supplies, [`sam`]); [`lift`] lifts the masks into
//! an ROI set in `base_link` with the reconstruction's depth and projects it
//! into every other view, occluded by the model's depth; [`marker`] is the
//! synthetic inspector that clicks on ground-truth damage for tests and the
//! demo. With `roi.source = "operator"` every ROI-based step (metrics, the
//! page's highlight, the synthetic operator, the report) uses the projected
//! masks; `"scene"` (the simulator's default) keeps the camera's ground truth.
//! [`cells`] lifts whichever masks the session uses into cells and says which
//! candidates resolve which of them.

pub mod cells;
pub mod lift;
pub mod marker;
pub mod sam;
pub mod segment;

use serde::{Deserialize, Serialize};

/// One click on an image: the store keeps the inspector's marks, so the type is its.
pub use store::Click;

/// Where the session's ROI masks come from.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default, schemars::JsonSchema,
)]
#[serde(rename_all = "lowercase")]
pub enum RoiSource {
    /// The camera's mask (the simulator renders it from the scene file).
    #[default]
    Scene,
    /// The inspector's marks on the first step's captures, lifted to 3D and projected.
    Operator,
}

use lift::LiftConfig;
use marker::MarkerConfig;
use segment::{ClickSegmenter, ClickSegmenterConfig, Segmenter};

/// `[roi]`: where the ROI masks come from and how marks become masks.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct RoiConfig {
    /// `scene` (the camera's mask) or `operator` (the inspector's marks).
    pub source: RoiSource,
    /// How many of the first step's captures the inspector marks (spread over
    /// the first exploration segment).
    pub images: u32,
    /// Marks made elsewhere, JSON `[{"viewpoint": id, "clicks": [{"x", "y", "positive"}]}]`:
    /// used instead of the synthetic inspector (with `operator.kind` synthetic or file).
    pub marks_file: Option<std::path::PathBuf>,
    /// Who marks with `operator.kind = "synthetic"`: the synthetic inspector.
    pub marker: MarkerConfig,
    /// The built-in click segmenter.
    pub segmenter: ClickSegmenterConfig,
    /// From masks to 3D and back.
    pub lift: LiftConfig,
    /// Which candidates resolve which parts of the ROI (the reward model's
    /// inputs and the ROI-aware next-best-view baseline).
    pub cells: cells::CellsConfig,
}

impl Default for RoiConfig {
    fn default() -> Self {
        Self {
            source: RoiSource::Scene,
            images: 6,
            marks_file: None,
            marker: MarkerConfig::default(),
            segmenter: ClickSegmenterConfig::default(),
            lift: LiftConfig::default(),
            cells: cells::CellsConfig::default(),
        }
    }
}

/// The SAM / MobileSAM ONNX pair (`[models] sam_encoder_onnx`,
/// `sam_decoder_onnx`), where both are given.
#[derive(Debug, Clone, PartialEq)]
pub struct SamFiles {
    pub encoder: std::path::PathBuf,
    pub decoder: std::path::PathBuf,
}

impl RoiConfig {
    /// The segmenter: SAM from `sam`'s files, the built-in one without them.
    pub fn segmenter(&self, sam: Option<&SamFiles>) -> anyhow::Result<Box<dyn Segmenter>> {
        Ok(match sam {
            Some(f) => Box::new(sam::Sam::load(&f.encoder, &f.decoder)?),
            None => Box::new(ClickSegmenter {
                config: self.segmenter.clone(),
            }),
        })
    }
}

/// The first step's captures the inspector marks: `n` spread evenly over the
/// first exploration segment's viewpoints, in its order.
pub fn images_to_mark(first_segment: &[u32], n: usize) -> Vec<u32> {
    let len = first_segment.len();
    let n = n.clamp(1, len.max(1)).min(len);
    (0..n).map(|i| first_segment[i * len / n]).collect()
}

/// One image's marks in `roi.marks_file`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImageMarks {
    pub viewpoint: u32,
    pub clicks: Vec<Click>,
}

/// Reads `roi.marks_file`, naming the file and the problem.
pub fn read_marks_file(path: &std::path::Path) -> anyhow::Result<Vec<ImageMarks>> {
    use anyhow::Context;
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("roi.marks_file {} cannot be read", path.display()))?;
    serde_json::from_str(&text).with_context(|| {
        format!(
            "roi.marks_file {} is not a list of {{\"viewpoint\": id, \"clicks\": [{{\"x\": px, \"y\": px, \"positive\": true}}]}}",
            path.display()
        )
    })
}

/// Where the page and the report find a view's ROI mask in a session
/// directory: the projected one once the inspector's marks made an ROI set,
/// the camera's otherwise.
pub fn mask_file(session: &std::path::Path, viewpoint: u32) -> std::path::PathBuf {
    if session.join(SET_FILE).exists() {
        session.join(MASKS_DIR).join(format!("vp{viewpoint}.png"))
    } else {
        session
            .join("captures")
            .join(format!("vp{viewpoint}-roi.png"))
    }
}

/// The ROI set, relative to the session directory.
pub const SET_FILE: &str = "roi/roi.json";
/// Every view's projected mask, `vp<id>.png`.
pub const MASKS_DIR: &str = "roi/masks";
/// The marked images' own masks, `vp<id>.png`.
pub const MARKS_DIR: &str = "roi/marks";
