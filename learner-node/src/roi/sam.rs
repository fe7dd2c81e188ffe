//! SAM / MobileSAM from ONNX files the user supplies.
//!
//! [`Sam`] runs a Segment Anything image encoder and its prompt decoder on
//! CPU with tract (`models.sam_encoder_onnx`, `models.sam_decoder_onnx`);
//! nothing is downloaded. The encoder runs once per image (its embedding is
//! kept for the last image, keyed by a hash of the bytes, since the inspector
//! clicks many times on one image); the decoder runs on every click.
//!
//! # The files' contract
//!
//! The interface is the one of segment-anything's own ONNX export
//! (`scripts/export_onnx_model.py`, `segment_anything/utils/onnx.py`
//! `SamOnnxModel`) for the decoder, and of the common encoder-only exports
//! (samexporter's `export_encoder`, MobileSAM's, plain `torch.onnx.export` of
//! `sam.image_encoder`) for the encoder. SAM ViT-B/L/H and MobileSAM
//! (TinyViT) share it. SAM 2 / SAM 3 files do not (other inputs and outputs) and are refused.
//!
//! **Encoder**: exactly one input, f32 `[1, 3, 1024, 1024]`. Its name is not
//! checked because exports differ (`images`, `input_image` in samexporter,
//! `x`, `image`). It gets the RGB image resized (bilinear) so its longest side
//! is 1024, to `round(h·s) × round(w·s)` with `s = 1024 / max(w, h)` (SAM's
//! `ResizeLongestSide`), normalised per channel on the 0–255 scale with mean
//! `[123.675, 116.28, 103.53]` and std `[58.395, 57.12, 57.375]`, then padded
//! bottom and right with zeros *after* normalisation, as `Sam.preprocess` does.
//! Output: `image_embeddings` (or the only output) f32 `[1, 256, 64, 64]`.
//! Encoders exported with their preprocessing built in (samexporter's
//! `--use-preprocess`, an `[H, W, 3]` input) are refused with that advice.
//!
//! **Decoder**: inputs by name (any order):
//! - `image_embeddings` f32 `[1, 256, 64, 64]`, the encoder's output;
//! - `point_coords` f32 `[1, N, 2]`: the clicks as (x, y) in the resized
//!   1024 frame (`x · new_w / w`, `y · new_h / h`), followed by the padding
//!   point (0, 0) that the official predictor appends when there is no box;
//! - `point_labels` f32 `[1, N]`: 1 positive, 0 negative, −1 for the padding point;
//! - `mask_input` f32 `[1, 1, 256, 256]` zeros and `has_mask_input` f32 `[1]` = 0
//!   (no mask from an earlier call is fed back);
//! - `orig_im_size` f32 `[2]` = `[h, w]`.
//!
//! Outputs: `low_res_masks` f32 `[1, k, 256, 256]` logits in the padded
//! 1024 frame, `iou_predictions` f32 `[1, k]`, `masks` f32 `[1, k, h, w]`.
//! When `k > 1` (a multimask export) the mask with the highest
//! `iou_predictions` is taken. The mask is 255 where the logit is above 0.
//!
//! [`Sam`] reads `low_res_masks` and does SAM's postprocessing itself
//! (bilinear up to 1024 × 1024, crop to `new_h × new_w`, bilinear down to
//! `h × w`; as samexporter does). It does not use `masks` for two reasons.
//! First, the shape of `masks` depends on the *value* of `orig_im_size`, and
//! tract can only type that with one plan per image size. Second, decoders
//! exported with segment-anything 1.0 from PyPI bake the dummy input's
//! aspect ratio into the crop of `masks`
//! (facebookresearch/segment-anything#56, fixed by PR #58 after 1.0 was
//! released). The `masks` branch is pruned before tract types the network.
//! A decoder without `low_res_masks` falls back to `masks`, with one plan per
//! image size and `orig_im_size` given to tract as a constant. If `masks` is
//! not `h × w`, it is resized to it.

use std::collections::hash_map::DefaultHasher;
use std::collections::HashMap;
use std::hash::{Hash, Hasher};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};

use anyhow::{bail, Context};
use tract_onnx::prelude::*;

use super::segment::Segmenter;
use super::Click;

type Plan = Arc<TypedRunnableModel>;

/// The side of SAM's square input, in pixels.
pub const SIDE: usize = 1024;
/// The side of the decoder's `mask_input` and `low_res_masks`.
const LOW_RES: usize = 256;
const EMBEDDING: [usize; 4] = [1, 256, 64, 64];
const PIXEL_MEAN: [f32; 3] = [123.675, 116.28, 103.53];
const PIXEL_STD: [f32; 3] = [58.395, 57.12, 57.375];
/// The decoder's inputs, by name; [`Decoder::slots`] follows this order.
const DECODER_INPUTS: [&str; 6] = [
    "image_embeddings",
    "point_coords",
    "point_labels",
    "mask_input",
    "has_mask_input",
    "orig_im_size",
];
/// Decoder plans kept (one per click count, or per click count and image size).
const MAX_PLANS: usize = 32;

const FIX_ENCODER: &str = "give models.sam_encoder_onnx an image encoder exported alone \
     (SAM ViT-B/L/H or MobileSAM), taking one float image [1, 3, 1024, 1024] without built-in \
     preprocessing and returning image_embeddings [1, 256, 64, 64] (e.g. samexporter's \
     export_encoder without --use-preprocess)";
const FIX_DECODER: &str = "give models.sam_decoder_onnx the prompt decoder exported by \
     segment-anything's scripts/export_onnx_model.py (or samexporter's export_decoder), taking \
     image_embeddings, point_coords, point_labels, mask_input, has_mask_input, orig_im_size and \
     returning masks, iou_predictions, low_res_masks";

/// Segment Anything (SAM or MobileSAM) from an encoder and a decoder ONNX file.
pub struct Sam {
    encoder: Plan,
    decoder: Decoder,
    /// The last image's embedding, keyed by [`image_key`].
    cache: Mutex<Option<(u64, TValue)>>,
    encoder_runs: AtomicUsize,
}

/// Which decoder output holds the mask logits.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum MaskOutput {
    /// `low_res_masks` [1, k, 256, 256] in the padded 1024 frame.
    LowRes,
    /// `masks` [1, k, h, w]; its shape depends on `orig_im_size`'s value.
    Full,
}

struct Decoder {
    path: PathBuf,
    /// Pruned to the outputs read ([mask logits, iou_predictions?]), inputs untyped.
    model: InferenceModel,
    /// The model's input index of each of [`DECODER_INPUTS`].
    slots: [usize; 6],
    output: MaskOutput,
    has_iou: bool,
    /// Typed plans by (points, h, w); h = w = 0 for [`MaskOutput::LowRes`].
    ///
    /// N (clicks + the padding point) varies per call and tract needs concrete
    /// shapes, so the decoder is re-typed per N rather than padded to a fixed N
    /// with label −1. Extra padding points would feed extra not-a-point tokens
    /// into the decoder's transformer, which changes the masks compared with
    /// the official predictor (one padding point). The decoder is small, and
    /// the inspector adds one click at a time, so few plans are built.
    plans: Mutex<HashMap<(usize, usize, usize), Plan>>,
}

/// Where an image of `w × h` lies in SAM's 1024 × 1024 frame.
#[derive(Debug, Clone, Copy)]
struct Frame {
    w: usize,
    h: usize,
    new_w: usize,
    new_h: usize,
}

impl Frame {
    /// SAM's `ResizeLongestSide.get_preprocess_shape`.
    fn new(w: usize, h: usize) -> Self {
        let s = SIDE as f64 / w.max(h) as f64;
        let round = |v: usize| ((v as f64 * s + 0.5) as usize).clamp(1, SIDE);
        Self {
            w,
            h,
            new_w: round(w),
            new_h: round(h),
        }
    }

    /// Image coordinates → the resized frame (SAM's `apply_coords`).
    fn point(&self, x: f64, y: f64) -> [f32; 2] {
        [
            (x * self.new_w as f64 / self.w as f64) as f32,
            (y * self.new_h as f64 / self.h as f64) as f32,
        ]
    }
}

fn read_onnx(path: &Path, what: &str, key: &str) -> anyhow::Result<InferenceModel> {
    if !path.is_file() {
        bail!(
            "{}: no such file (models.{key} must be the path of the SAM {what} ONNX file)",
            path.display()
        );
    }
    tract_onnx::onnx().model_for_path(path).with_context(|| {
        format!(
            "{}: the SAM {what} is not a readable ONNX network (models.{key} must be an .onnx \
             file; a ViT-H export keeps its weights in a separate data file that must lie next \
             to it)",
            path.display()
        )
    })
}

fn input_names(model: &InferenceModel) -> anyhow::Result<Vec<String>> {
    Ok(model
        .input_outlets()?
        .iter()
        .map(|o| model.node(o.node).name.clone())
        .collect())
}

fn output_names(model: &InferenceModel) -> anyhow::Result<Vec<String>> {
    Ok(model
        .output_outlets()?
        .iter()
        .map(|o| {
            model
                .outlet_label(*o)
                .map(str::to_string)
                .unwrap_or_else(|| model.node(o.node).name.clone())
        })
        .collect())
}

fn load_encoder(path: &Path) -> anyhow::Result<Plan> {
    let mut model = read_onnx(path, "image encoder", "sam_encoder_onnx")?;
    let inputs = input_names(&model)?;
    if inputs.len() != 1 {
        bail!(
            "{}: a SAM image encoder takes one input (the image), this network takes {} ({}); \
             is it the decoder? {FIX_ENCODER}",
            path.display(),
            inputs.len(),
            inputs.join(", ")
        );
    }
    let declared = format!("{:?}", model.input_fact(0)?);
    let outputs = output_names(&model)?;
    if outputs.len() > 1 {
        if !outputs.iter().any(|o| o == "image_embeddings") {
            bail!(
                "{}: the encoder has outputs {} but no image_embeddings (a SAM 2 encoder?); \
                 {FIX_ENCODER}",
                path.display(),
                outputs.join(", ")
            );
        }
        model.select_outputs_by_name(["image_embeddings"])?;
        model = model.into_compact()?;
    }
    let shape = [1, 3, SIDE, SIDE];
    let plan = model
        .with_input_fact(0, f32::fact(shape).into())
        .and_then(|m| m.into_optimized())
        .and_then(|m| m.into_runnable())
        .with_context(|| {
            format!(
                "{}: the encoder's input `{}` (declared {declared}) does not take an f32 image \
                 {shape:?}; {FIX_ENCODER}",
                path.display(),
                inputs[0]
            )
        })?;
    let out = plan
        .model()
        .output_fact(0)?
        .shape
        .as_concrete()
        .map(<[usize]>::to_vec);
    if out.as_deref() != Some(&EMBEDDING[..]) {
        bail!(
            "{}: the encoder returns {} where SAM's decoder needs image_embeddings {EMBEDDING:?}; \
             {FIX_ENCODER}",
            path.display(),
            out.map_or("a shape tract cannot tell".to_string(), |s| format!(
                "{s:?}"
            ))
        );
    }
    Ok(plan)
}

impl Decoder {
    fn load(path: &Path) -> anyhow::Result<Self> {
        let mut model = read_onnx(path, "prompt decoder", "sam_decoder_onnx")?;
        let inputs = input_names(&model)?;
        let missing: Vec<&str> = DECODER_INPUTS
            .iter()
            .copied()
            .filter(|n| !inputs.iter().any(|i| i == n))
            .collect();
        let extra: Vec<&str> = inputs
            .iter()
            .map(String::as_str)
            .filter(|i| !DECODER_INPUTS.contains(i))
            .collect();
        if !missing.is_empty() || !extra.is_empty() {
            bail!(
                "{}: not a SAM prompt decoder: {}{}{} (its inputs: {}); {FIX_DECODER}",
                path.display(),
                if missing.is_empty() {
                    String::new()
                } else {
                    format!("no input {}", missing.join(", "))
                },
                if missing.is_empty() || extra.is_empty() {
                    ""
                } else {
                    "; "
                },
                if extra.is_empty() {
                    String::new()
                } else {
                    format!("unknown input {}", extra.join(", "))
                },
                inputs.join(", ")
            );
        }
        let slots = DECODER_INPUTS.map(|n| inputs.iter().position(|i| i == n).unwrap());
        let outputs = output_names(&model)?;
        let has = |n: &str| outputs.iter().any(|o| o == n);
        let output = if has("low_res_masks") {
            MaskOutput::LowRes
        } else if has("masks") {
            MaskOutput::Full
        } else {
            bail!(
                "{}: the decoder has no output low_res_masks or masks (its outputs: {}); \
                 {FIX_DECODER}",
                path.display(),
                outputs.join(", ")
            );
        };
        let has_iou = has("iou_predictions");
        let mut read = vec![match output {
            MaskOutput::LowRes => "low_res_masks",
            MaskOutput::Full => "masks",
        }];
        if has_iou {
            read.push("iou_predictions");
        }
        model.select_outputs_by_name(read)?;
        let decoder = Self {
            path: path.to_path_buf(),
            model: model.into_compact()?,
            slots,
            output,
            has_iou,
            plans: Mutex::new(HashMap::new()),
        };
        // Type it now for one click, so that a wrong file fails here, not on the first click.
        decoder.plan(2, &Frame::new(1024, 768))?;
        Ok(decoder)
    }

    fn orig_im_size(frame: &Frame) -> anyhow::Result<Tensor> {
        Tensor::from_shape(&[2], &[frame.h as f32, frame.w as f32])
    }

    /// The plan for `n` points (and, for [`MaskOutput::Full`], this image size).
    fn plan(&self, n: usize, frame: &Frame) -> anyhow::Result<Plan> {
        let key = match self.output {
            MaskOutput::LowRes => (n, 0, 0),
            MaskOutput::Full => (n, frame.h, frame.w),
        };
        let mut plans = self.plans.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(p) = plans.get(&key) {
            return Ok(p.clone());
        }
        let orig: InferenceFact = match self.output {
            MaskOutput::LowRes => f32::fact([2]).into(),
            MaskOutput::Full => Self::orig_im_size(frame)?.into(),
        };
        let facts: [InferenceFact; 6] = [
            f32::fact(EMBEDDING).into(),
            f32::fact([1, n, 2]).into(),
            f32::fact([1, n]).into(),
            f32::fact([1, 1, LOW_RES, LOW_RES]).into(),
            f32::fact([1]).into(),
            orig,
        ];
        let mut model = self.model.clone();
        let typed = facts
            .into_iter()
            .enumerate()
            .try_for_each(|(k, f)| model.set_input_fact(self.slots[k], f))
            .and_then(|_| model.into_optimized())
            .and_then(|m| m.into_runnable());
        let plan = typed.with_context(|| {
            format!(
                "{}: the decoder cannot be run with image_embeddings {EMBEDDING:?}, point_coords \
                 [1, {n}, 2], point_labels [1, {n}], mask_input [1, 1, 256, 256], has_mask_input \
                 [1], orig_im_size [2] (all f32); {FIX_DECODER}",
                self.path.display()
            )
        })?;
        let shape = plan
            .model()
            .output_fact(0)?
            .shape
            .as_concrete()
            .map(<[usize]>::to_vec);
        let ok = match (&shape, self.output) {
            (Some(s), MaskOutput::LowRes) => {
                s.len() == 4 && s[0] == 1 && s[1] >= 1 && s[2] == LOW_RES && s[3] == LOW_RES
            }
            (Some(s), MaskOutput::Full) => s.len() == 4 && s[0] == 1 && s[1] >= 1,
            (None, _) => false,
        };
        if !ok {
            bail!(
                "{}: the decoder's {} has shape {shape:?}, not [1, k, {}]; {FIX_DECODER}",
                self.path.display(),
                match self.output {
                    MaskOutput::LowRes => "low_res_masks",
                    MaskOutput::Full => "masks",
                },
                match self.output {
                    MaskOutput::LowRes => "256, 256",
                    MaskOutput::Full => "h, w",
                }
            );
        }
        if plans.len() >= MAX_PLANS {
            plans.clear();
        }
        plans.insert(key, plan.clone());
        Ok(plan)
    }

    /// The mask logits at the image's size (`h × w`) for these clicks.
    fn logits(
        &self,
        embedding: TValue,
        frame: &Frame,
        clicks: &[Click],
    ) -> anyhow::Result<Vec<f32>> {
        let n = clicks.len() + 1;
        let mut coords = Vec::with_capacity(2 * n);
        let mut labels = Vec::with_capacity(n);
        for c in clicks {
            coords.extend(frame.point(c.x, c.y));
            labels.push(if c.positive { 1.0f32 } else { 0.0 });
        }
        coords.extend([0.0f32, 0.0]);
        labels.push(-1.0);
        let values: [TValue; 6] = [
            embedding,
            Tensor::from_shape(&[1, n, 2], &coords)?.into_tvalue(),
            Tensor::from_shape(&[1, n], &labels)?.into_tvalue(),
            Tensor::zero::<f32>(&[1, 1, LOW_RES, LOW_RES])?.into_tvalue(),
            Tensor::from_shape(&[1], &[0.0f32])?.into_tvalue(),
            Self::orig_im_size(frame)?.into_tvalue(),
        ];
        let mut ordered: Vec<Option<TValue>> = vec![None; 6];
        for (k, v) in values.into_iter().enumerate() {
            ordered[self.slots[k]] = Some(v);
        }
        let plan = self.plan(n, frame)?;
        let out = plan
            .run(
                ordered
                    .into_iter()
                    .map(|v| v.expect("every slot set"))
                    .collect(),
            )
            .with_context(|| format!("{}: the SAM decoder failed", self.path.display()))?;
        let masks = out[0].to_plain_array_view::<f32>()?;
        let &[_, k, mh, mw] = masks.shape() else {
            bail!(
                "{}: masks of shape {:?}",
                self.path.display(),
                masks.shape()
            );
        };
        let best = if self.has_iou && k > 1 {
            let iou = out[1].to_plain_array_view::<f32>()?;
            let iou: Vec<f32> = iou.iter().copied().take(k).collect();
            (0..iou.len())
                .max_by(|&a, &b| iou[a].total_cmp(&iou[b]))
                .unwrap_or(0)
        } else {
            0
        };
        let plane: Vec<f32> = masks
            .index_axis(tract_ndarray::Axis(1), best)
            .iter()
            .copied()
            .collect();
        let (w, h) = (frame.w, frame.h);
        Ok(match self.output {
            // SAM's mask_postprocessing: up to 1024² (only the image's part,
            // the crop), then down to the image.
            MaskOutput::LowRes => {
                let up = resample(
                    &plane,
                    mw,
                    mh,
                    1,
                    mw as f64 / SIDE as f64,
                    mh as f64 / SIDE as f64,
                    frame.new_w,
                    frame.new_h,
                );
                resample(
                    &up,
                    frame.new_w,
                    frame.new_h,
                    1,
                    frame.new_w as f64 / w as f64,
                    frame.new_h as f64 / h as f64,
                    w,
                    h,
                )
            }
            MaskOutput::Full if (mw, mh) == (w, h) => plane,
            MaskOutput::Full => resample(
                &plane,
                mw,
                mh,
                1,
                mw as f64 / w as f64,
                mh as f64 / h as f64,
                w,
                h,
            ),
        })
    }
}

/// Bilinear resampling as PyTorch's `interpolate(mode="bilinear",
/// align_corners=False)`: output pixel (x, y) samples the source at
/// `((x + 0.5)·fx − 0.5, (y + 0.5)·fy − 0.5)` (clamped at 0 and the last
/// pixel), where `f` is the source-to-output scale. `ch` channels are
/// interleaved. An output smaller than `f` implies is a crop of the top-left.
#[allow(clippy::too_many_arguments)]
fn resample(
    src: &[f32],
    sw: usize,
    sh: usize,
    ch: usize,
    fx: f64,
    fy: f64,
    dw: usize,
    dh: usize,
) -> Vec<f32> {
    let taps = |d: usize, f: f64, n: usize| -> Vec<(usize, usize, f32)> {
        (0..d)
            .map(|i| {
                let r = ((i as f64 + 0.5) * f - 0.5).max(0.0);
                let i0 = (r.floor() as usize).min(n - 1);
                let i1 = (i0 + 1).min(n - 1);
                (i0, i1, (r - i0 as f64).clamp(0.0, 1.0) as f32)
            })
            .collect()
    };
    let (xs, ys) = (taps(dw, fx, sw), taps(dh, fy, sh));
    let mut out = vec![0f32; dw * dh * ch];
    for (y, &(y0, y1, ly)) in ys.iter().enumerate() {
        let (r0, r1) = (
            &src[y0 * sw * ch..(y0 + 1) * sw * ch],
            &src[y1 * sw * ch..(y1 + 1) * sw * ch],
        );
        let row = &mut out[y * dw * ch..(y + 1) * dw * ch];
        for (x, &(x0, x1, lx)) in xs.iter().enumerate() {
            for c in 0..ch {
                let top = r0[x0 * ch + c] * (1.0 - lx) + r0[x1 * ch + c] * lx;
                let bottom = r1[x0 * ch + c] * (1.0 - lx) + r1[x1 * ch + c] * lx;
                row[x * ch + c] = top * (1.0 - ly) + bottom * ly;
            }
        }
    }
    out
}

/// The cache key of an image: a hash of its size and bytes.
fn image_key(rgb: &[u8], width: usize, height: usize) -> u64 {
    let mut h = DefaultHasher::new();
    (width, height).hash(&mut h);
    rgb.hash(&mut h);
    h.finish()
}

/// The encoder's input for an rgb8 image (see the module's contract).
fn encoder_input(rgb: &[u8], frame: &Frame) -> anyhow::Result<Tensor> {
    let src: Vec<f32> = rgb.iter().map(|&b| b as f32).collect();
    let (nw, nh) = (frame.new_w, frame.new_h);
    let resized = resample(
        &src,
        frame.w,
        frame.h,
        3,
        frame.w as f64 / nw as f64,
        frame.h as f64 / nh as f64,
        nw,
        nh,
    );
    let mut data = vec![0f32; 3 * SIDE * SIDE];
    for c in 0..3 {
        let plane = &mut data[c * SIDE * SIDE..(c + 1) * SIDE * SIDE];
        for y in 0..nh {
            for x in 0..nw {
                plane[y * SIDE + x] =
                    (resized[(y * nw + x) * 3 + c] - PIXEL_MEAN[c]) / PIXEL_STD[c];
            }
        }
    }
    Tensor::from_shape(&[1, 3, SIDE, SIDE], &data)
}

impl Sam {
    /// Loads and types both networks; the errors name the file, what is wrong and how to fix it.
    pub fn load(encoder: &Path, decoder: &Path) -> anyhow::Result<Sam> {
        Ok(Sam {
            encoder: load_encoder(encoder)?,
            decoder: Decoder::load(decoder)?,
            cache: Mutex::new(None),
            encoder_runs: AtomicUsize::new(0),
        })
    }

    /// How often the encoder has run (the embedding of the last image is reused).
    pub fn encoder_runs(&self) -> usize {
        self.encoder_runs.load(Ordering::Relaxed)
    }

    fn embedding(&self, rgb: &[u8], frame: &Frame) -> anyhow::Result<TValue> {
        let key = image_key(rgb, frame.w, frame.h);
        let mut cache = self.cache.lock().unwrap_or_else(|e| e.into_inner());
        if let Some((k, e)) = cache.as_ref() {
            if *k == key {
                return Ok(e.clone());
            }
        }
        let input = encoder_input(rgb, frame)?;
        let out = self
            .encoder
            .run(tvec!(input.into_tvalue()))
            .context("the SAM image encoder failed")?;
        self.encoder_runs.fetch_add(1, Ordering::Relaxed);
        let e = out
            .into_iter()
            .next()
            .context("the SAM encoder returned nothing")?;
        *cache = Some((key, e.clone()));
        Ok(e)
    }
}

impl Segmenter for Sam {
    fn name(&self) -> &'static str {
        "sam"
    }

    fn segment(
        &self,
        rgb: &[u8],
        width: usize,
        height: usize,
        clicks: &[Click],
    ) -> anyhow::Result<Vec<u8>> {
        if width == 0 || height == 0 || rgb.len() != width * height * 3 {
            bail!(
                "SAM: an rgb8 image of {width}×{height} needs {} bytes, got {}",
                width * height * 3,
                rgb.len()
            );
        }
        if !clicks.iter().any(|c| c.positive) {
            return Ok(vec![0; width * height]);
        }
        let frame = Frame::new(width, height);
        let embedding = self.embedding(rgb, &frame)?;
        let logits = self.decoder.logits(embedding, &frame, clicks)?;
        Ok(logits
            .iter()
            .map(|&v| if v > 0.0 { 255 } else { 0 })
            .collect())
    }
}

/// Tiny SAM-shaped ONNX networks generated in code, for tests and examples
/// (real SAM weights are the user's files; none are downloaded).
///
/// They have exactly the contract of the module's doc. The encoder
/// average-pools 1024² to 64² and spreads the three channels over 256. The
/// decoder ignores the embedding's values and returns, in `low_res_masks`,
/// two masks. Mask 1 (`iou_predictions` 0.9) has logits `R² − d²`, where d is
/// the distance from the *first* point in original-image pixels
/// (`s = 1024 / max(orig_im_size)`), so it is a disk of radius
/// [`DISK_RADIUS`] around the first click. Mask 0 (iou 0.2) is its negation,
/// so taking the wrong one fails. Its `masks` output is the same disk
/// computed on a fixed [`FULL_W`] × [`FULL_H`] pixel grid. It is right only
/// for images of that size, which is enough to test the `masks` fallback.
#[doc(hidden)]
pub mod testnets {
    use crate::onnx::testnets::{ints, model, node, value};
    use tract_onnx::pb::*;

    /// The test decoder's disk radius, in original-image pixels.
    pub const DISK_RADIUS: f32 = 6.0;
    /// The image size the test decoder's `masks` output is computed for.
    pub const FULL_W: usize = 64;
    #[allow(missing_docs)]
    pub const FULL_H: usize = 48;

    fn int(name: &str, v: i64) -> AttributeProto {
        AttributeProto {
            name: name.into(),
            r#type: attribute_proto::AttributeType::Int as i32,
            i: v,
            ..Default::default()
        }
    }

    fn floats(name: &str, dims: &[i64], data: Vec<f32>) -> TensorProto {
        TensorProto {
            name: name.into(),
            dims: dims.to_vec(),
            data_type: tensor_proto::DataType::Float as i32,
            float_data: data,
            ..Default::default()
        }
    }

    fn index(name: &str, v: i64) -> TensorProto {
        TensorProto {
            name: name.into(),
            dims: vec![],
            data_type: tensor_proto::DataType::Int64 as i32,
            int64_data: vec![v],
            ..Default::default()
        }
    }

    /// `images` [1, 3, 1024, 1024] → `image_embeddings` [1, 256, 64, 64]:
    /// 16 × 16 average pooling, then output channel o copies colour channel o % 3.
    pub fn sam_encoder() -> Vec<u8> {
        let w: Vec<f32> = (0..256 * 3)
            .map(|k| if k % 3 == (k / 3) % 3 { 1.0 } else { 0.0 })
            .collect();
        model(GraphProto {
            name: "sam_encoder_like".into(),
            node: vec![
                node(
                    "AveragePool",
                    &["images"],
                    "pooled",
                    vec![ints("kernel_shape", &[16, 16]), ints("strides", &[16, 16])],
                ),
                node(
                    "Conv",
                    &["pooled", "w"],
                    "image_embeddings",
                    vec![ints("kernel_shape", &[1, 1])],
                ),
            ],
            initializer: vec![floats("w", &[256, 3, 1, 1], w)],
            input: vec![value("images", &[1, 3, 1024, 1024])],
            output: vec![value("image_embeddings", &[1, 256, 64, 64])],
            ..Default::default()
        })
    }

    /// The official decoder's interface; masks are disks around the first point (see the module).
    pub fn sam_decoder() -> Vec<u8> {
        let low = super::LOW_RES as i64;
        // Low-res pixel j covers [4j, 4j + 4) of the 1024 frame: its centre is 4j + 2.
        let grid = |n: usize, step: f32, off: f32| (0..n).map(|j| j as f32 * step + off).collect();
        let (fw, fh) = (FULL_W as i64, FULL_H as i64);
        let r = DISK_RADIUS;
        let n = |op, i: &[&str], o| node(op, i, o, vec![]);
        let gather = |i: &[&str], o| node("Gather", i, o, vec![int("axis", 1)]);
        model(GraphProto {
            name: "sam_decoder_like".into(),
            node: vec![
                gather(&["point_coords", "i0"], "p0"),
                gather(&["p0", "i0"], "px"),
                gather(&["p0", "i1"], "py"),
                node(
                    "ReduceMax",
                    &["orig_im_size"],
                    "long_side",
                    vec![ints("axes", &[0]), int("keepdims", 1)],
                ),
                n("Div", &["side", "long_side"], "s"),
                n("Mul", &["radius", "s"], "rs"),
                n("Mul", &["rs", "rs"], "rs2"),
                n("Sub", &["gx", "px"], "dx"),
                n("Mul", &["dx", "dx"], "dx2"),
                n("Sub", &["gy", "py"], "dy"),
                n("Mul", &["dy", "dy"], "dy2"),
                n("Add", &["dx2", "dy2"], "d2"),
                n("Sub", &["rs2", "d2"], "disk"),
                // The embedding's values do not matter, but it must be wired in (typed, fed).
                node(
                    "ReduceMean",
                    &["image_embeddings"],
                    "e",
                    vec![ints("axes", &[1, 2, 3]), int("keepdims", 0)],
                ),
                n("Mul", &["e", "zero"], "ez"),
                n("Add", &["disk", "ez"], "disk_e"),
                n("Neg", &["disk_e"], "anti"),
                node(
                    "Concat",
                    &["anti", "disk_e"],
                    "low_res_masks",
                    vec![int("axis", 1)],
                ),
                n("Add", &["iou", "ez"], "iou_predictions"),
                // `masks` on the fixed FULL_W × FULL_H grid, in original pixels.
                n("Div", &["px", "s"], "px0"),
                n("Div", &["py", "s"], "py0"),
                n("Sub", &["gx0", "px0"], "ex"),
                n("Mul", &["ex", "ex"], "ex2"),
                n("Sub", &["gy0", "py0"], "ey"),
                n("Mul", &["ey", "ey"], "ey2"),
                n("Add", &["ex2", "ey2"], "e2"),
                n("Sub", &["r2", "e2"], "full"),
                n("Neg", &["full"], "full_anti"),
                node(
                    "Concat",
                    &["full_anti", "full"],
                    "masks",
                    vec![int("axis", 1)],
                ),
            ],
            initializer: vec![
                index("i0", 0),
                index("i1", 1),
                floats("side", &[1], vec![super::SIDE as f32]),
                floats("radius", &[1], vec![r]),
                floats("r2", &[1], vec![r * r]),
                floats("zero", &[1], vec![0.0]),
                floats("iou", &[1, 2], vec![0.2, 0.9]),
                floats("gx", &[1, 1, 1, low], grid(super::LOW_RES, 4.0, 2.0)),
                floats("gy", &[1, 1, low, 1], grid(super::LOW_RES, 4.0, 2.0)),
                floats("gx0", &[1, 1, 1, fw], grid(FULL_W, 1.0, 0.5)),
                floats("gy0", &[1, 1, fh, 1], grid(FULL_H, 1.0, 0.5)),
            ],
            input: vec![
                value("image_embeddings", &[1, 256, 64, 64]),
                value("point_coords", &[1, -1, 2]),
                value("point_labels", &[1, -1]),
                value("mask_input", &[1, 1, low, low]),
                value("has_mask_input", &[1]),
                value("orig_im_size", &[2]),
            ],
            output: vec![
                value("masks", &[1, 2, fh, fw]),
                value("iou_predictions", &[1, 2]),
                value("low_res_masks", &[1, 2, low, low]),
            ],
            ..Default::default()
        })
    }
}

#[cfg(test)]
mod tests {
    use super::testnets::*;
    use super::*;
    use prost::Message;

    fn tmp(name: &str, bytes: &[u8]) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("prefview-sam-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join(name);
        std::fs::write(&p, bytes).unwrap();
        p
    }

    fn sam() -> Sam {
        let e = tmp("encoder.onnx", &sam_encoder());
        let d = tmp("decoder.onnx", &sam_decoder());
        Sam::load(&e, &d).unwrap()
    }

    /// The test decoder's graph, edited.
    fn decoder_edited(edit: impl FnOnce(&mut tract_onnx::pb::GraphProto)) -> Vec<u8> {
        let mut m = tract_onnx::pb::ModelProto::decode(&sam_decoder()[..]).unwrap();
        edit(m.graph.as_mut().unwrap());
        m.encode_to_vec()
    }

    fn image(w: usize, h: usize, seed: usize) -> Vec<u8> {
        (0..w * h * 3)
            .map(|i| ((i * 31 + seed * 97) % 251) as u8)
            .collect()
    }

    fn click(x: f64, y: f64, positive: bool) -> Click {
        Click { x, y, positive }
    }

    /// IoU of `mask` with the disk of [`DISK_RADIUS`] around (cx, cy) (pixel centres).
    fn iou_with_disk(mask: &[u8], w: usize, h: usize, cx: f64, cy: f64) -> f64 {
        let r = DISK_RADIUS as f64;
        let (mut inter, mut union) = (0, 0);
        for y in 0..h {
            for x in 0..w {
                let (dx, dy) = (x as f64 + 0.5 - cx, y as f64 + 0.5 - cy);
                let want = dx * dx + dy * dy < r * r;
                let got = mask[y * w + x] == 255;
                assert!(mask[y * w + x] == 0 || got, "mono8 mask of 0 and 255");
                inter += (want && got) as usize;
                union += (want || got) as usize;
            }
        }
        inter as f64 / union.max(1) as f64
    }

    #[test]
    fn test_networks_from_files_give_a_disk_at_the_click_and_move_with_it() {
        let s = sam();
        assert_eq!(s.name(), "sam");
        let (w, h) = (64, 48);
        let img = image(w, h, 1);
        let m = s.segment(&img, w, h, &[click(20.5, 15.5, true)]).unwrap();
        assert_eq!(m.len(), w * h);
        let iou = iou_with_disk(&m, w, h, 20.5, 15.5);
        assert!(iou > 0.9, "IoU with the expected disk {iou}");
        // A click elsewhere moves it (and a negative click after it is fed too).
        let m2 = s
            .segment(
                &img,
                w,
                h,
                &[click(45.0, 30.0, true), click(5.0, 5.0, false)],
            )
            .unwrap();
        assert!(iou_with_disk(&m2, w, h, 45.0, 30.0) > 0.9);
        assert!(iou_with_disk(&m2, w, h, 20.5, 15.5) < 0.05);
        // One encoder run for the image, another for a new one.
        assert_eq!(s.encoder_runs(), 1);
        s.segment(&image(w, h, 2), w, h, &[click(10.0, 10.0, true)])
            .unwrap();
        assert_eq!(s.encoder_runs(), 2);
    }

    #[test]
    fn portrait_image_is_cropped_and_scaled_back_to_its_size() {
        // Width 30, height 50: the image takes the left 614 columns of the 1024 frame.
        let s = sam();
        let (w, h) = (30, 50);
        let m = s
            .segment(&image(w, h, 3), w, h, &[click(22.5, 40.5, true)])
            .unwrap();
        let iou = iou_with_disk(&m, w, h, 22.5, 40.5);
        assert!(iou > 0.9, "IoU {iou}");
    }

    #[test]
    fn decoder_without_low_res_masks_falls_back_to_masks() {
        let d = decoder_edited(|g| g.output.retain(|o| o.name != "low_res_masks"));
        let s = Sam::load(
            &tmp("encoder-b.onnx", &sam_encoder()),
            &tmp("decoder-full.onnx", &d),
        )
        .unwrap();
        assert_eq!(s.decoder.output, MaskOutput::Full);
        let (w, h) = (FULL_W, FULL_H);
        let m = s
            .segment(&image(w, h, 4), w, h, &[click(30.0, 20.0, true)])
            .unwrap();
        let iou = iou_with_disk(&m, w, h, 30.0, 20.0);
        assert!(iou > 0.9, "IoU {iou}");
    }

    #[test]
    fn a_file_that_is_not_onnx_is_named_in_the_error() {
        let bad = tmp("sam-broken.onnx", b"not a network");
        let d = tmp("decoder-c.onnx", &sam_decoder());
        let e = format!("{:#}", Sam::load(&bad, &d).err().unwrap());
        assert!(
            e.contains("sam-broken.onnx") && e.contains("not a readable ONNX"),
            "{e}"
        );
        let enc = tmp("encoder-c.onnx", &sam_encoder());
        let e = format!("{:#}", Sam::load(&enc, &bad).err().unwrap());
        assert!(
            e.contains("sam-broken.onnx") && e.contains("decoder"),
            "{e}"
        );
        let e = format!(
            "{:#}",
            Sam::load(Path::new("/nonexistent/enc.onnx"), &d)
                .err()
                .unwrap()
        );
        assert!(
            e.contains("no such file") && e.contains("sam_encoder_onnx"),
            "{e}"
        );
    }

    #[test]
    fn a_decoder_without_point_coords_is_refused_with_the_missing_name() {
        let d = decoder_edited(|g| {
            for i in &mut g.input {
                if i.name == "point_coords" {
                    i.name = "points".into();
                }
            }
            for n in &mut g.node {
                for i in &mut n.input {
                    if i == "point_coords" {
                        *i = "points".into();
                    }
                }
            }
        });
        let p = tmp("decoder-nocoords.onnx", &d);
        let e = format!(
            "{:#}",
            Sam::load(&tmp("encoder-d.onnx", &sam_encoder()), &p)
                .err()
                .unwrap()
        );
        assert!(e.contains("decoder-nocoords.onnx"), "{e}");
        assert!(
            e.contains("no input point_coords") && e.contains("unknown input points"),
            "{e}"
        );
        assert!(e.contains("export_onnx_model.py"), "{e}");
    }

    #[test]
    fn swapped_files_are_refused() {
        let e = tmp("encoder-e.onnx", &sam_encoder());
        let d = tmp("decoder-e.onnx", &sam_decoder());
        let err = format!("{:#}", Sam::load(&d, &e).err().unwrap());
        assert!(
            err.contains("decoder-e.onnx") && err.contains("takes one input"),
            "{err}"
        );
    }

    #[test]
    fn no_positive_click_gives_an_empty_mask_without_running_anything() {
        let s = sam();
        let (w, h) = (64, 48);
        let img = image(w, h, 5);
        for clicks in [vec![], vec![click(10.0, 10.0, false)]] {
            let m = s.segment(&img, w, h, &clicks).unwrap();
            assert_eq!(m, vec![0; w * h]);
        }
        assert_eq!(s.encoder_runs(), 0);
        assert!(s
            .segment(&img[..10], w, h, &[click(1.0, 1.0, true)])
            .is_err());
    }

    #[test]
    fn resample_matches_align_corners_false() {
        // 2 → 4 upsampling of [0, 1]: samples at -0.25 (clamped), 0.25, 0.75, 1.25 (clamped).
        let up = resample(&[0.0, 1.0], 2, 1, 1, 0.5, 1.0, 4, 1);
        assert_eq!(up, vec![0.0, 0.25, 0.75, 1.0]);
        // Crop: only the first 3 of the 4.
        assert_eq!(
            resample(&[0.0, 1.0], 2, 1, 1, 0.5, 1.0, 3, 1),
            vec![0.0, 0.25, 0.75]
        );
        let f = Frame::new(640, 480);
        assert_eq!((f.new_w, f.new_h), (1024, 768));
        assert_eq!(f.point(320.0, 240.0), [512.0, 384.0]);
    }

    #[test]
    fn config_needs_both_sam_files_or_neither() {
        let mut c = crate::config::Config::default();
        c.models.sam_encoder_onnx = Some("enc.onnx".into());
        let e = c.validate().unwrap_err().to_string();
        assert!(
            e.contains("models.sam_encoder_onnx") && e.contains("models.sam_decoder_onnx"),
            "{e}"
        );
        c.models.sam_decoder_onnx = Some("dec.onnx".into());
        c.validate().unwrap();
    }
}
