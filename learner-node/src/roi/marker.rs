//! The synthetic inspector: clicks on ground-truth damage with a
//! configurable error, the way interactive segmentation is evaluated (RITM,
//! SAM): a first click in the middle of each region, then corrective clicks
//! in the middle of the largest error — positive where the mask misses
//! damage, negative where it spills over — until the region is good enough
//! or the clicks run out.

use rand::Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

use super::segment::{iou, Segmenter};
use super::Click;

/// `[roi.marker]`: how the synthetic inspector clicks.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct MarkerConfig {
    /// Standard deviation of a click's position, pixels.
    pub click_error_px: f64,
    /// Clicks the inspector spends on one region at most.
    pub max_clicks_per_region: u32,
    /// The inspector stops correcting a region at this IoU.
    pub good_iou: f64,
    /// Ground-truth regions smaller than this many pixels are not marked (too small to see).
    pub min_region_px: u32,
}

impl Default for MarkerConfig {
    fn default() -> Self {
        Self {
            click_error_px: 1.0,
            max_clicks_per_region: 3,
            good_iou: 0.85,
            min_region_px: 12,
        }
    }
}

/// 8-connected components of a mono8 mask (non-zero inside), each a list of pixel indices.
pub fn components(mask: &[u8], w: usize, h: usize) -> Vec<Vec<usize>> {
    let mut seen = vec![false; w * h];
    let mut out = Vec::new();
    for start in 0..w * h {
        if mask[start] == 0 || seen[start] {
            continue;
        }
        let mut comp = Vec::new();
        let mut stack = vec![start];
        seen[start] = true;
        while let Some(i) = stack.pop() {
            comp.push(i);
            let (x, y) = ((i % w) as isize, (i / w) as isize);
            for dy in -1..=1 {
                for dx in -1..=1 {
                    let (u, v) = (x + dx, y + dy);
                    if u < 0 || v < 0 || u >= w as isize || v >= h as isize {
                        continue;
                    }
                    let j = v as usize * w + u as usize;
                    if mask[j] != 0 && !seen[j] {
                        seen[j] = true;
                        stack.push(j);
                    }
                }
            }
        }
        out.push(comp);
    }
    out
}

/// The pixel of `region` farthest from its outside (chamfer distance): the
/// middle of a pit, a point on a crack's line.
fn interior(region: &[usize], w: usize, h: usize) -> (usize, usize) {
    let big = u32::MAX / 4;
    let mut d = vec![0u32; w * h];
    for &i in region {
        d[i] = big;
    }
    let at = |d: &Vec<u32>, x: isize, y: isize| {
        if x < 0 || y < 0 || x >= w as isize || y >= h as isize {
            0
        } else {
            d[y as usize * w + x as usize]
        }
    };
    for y in 0..h as isize {
        for x in 0..w as isize {
            let i = y as usize * w + x as usize;
            if d[i] == 0 {
                continue;
            }
            let m = [
                at(&d, x - 1, y) + 3,
                at(&d, x, y - 1) + 3,
                at(&d, x - 1, y - 1) + 4,
                at(&d, x + 1, y - 1) + 4,
            ];
            d[i] = d[i].min(*m.iter().min().unwrap());
        }
    }
    for y in (0..h as isize).rev() {
        for x in (0..w as isize).rev() {
            let i = y as usize * w + x as usize;
            if d[i] == 0 {
                continue;
            }
            let m = [
                at(&d, x + 1, y) + 3,
                at(&d, x, y + 1) + 3,
                at(&d, x + 1, y + 1) + 4,
                at(&d, x - 1, y + 1) + 4,
            ];
            d[i] = d[i].min(*m.iter().min().unwrap());
        }
    }
    let best = region.iter().copied().max_by_key(|&i| (d[i], i)).unwrap();
    (best % w, best / w)
}

/// What the synthetic inspector did on one image.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Marked {
    pub clicks: Vec<Click>,
    /// The segmenter's mask for those clicks (mono8).
    pub mask: Vec<u8>,
}

/// Marks one image whose ground-truth mask is `truth`: clicks region by
/// region until each is segmented well or its clicks are spent.
pub fn mark(
    segmenter: &dyn Segmenter,
    rgb: &[u8],
    truth: &[u8],
    w: usize,
    h: usize,
    cfg: &MarkerConfig,
    rng: &mut impl Rng,
) -> anyhow::Result<Marked> {
    let noise = Normal::new(0.0, cfg.click_error_px.max(0.0)).expect("finite error");
    let mut clicks: Vec<Click> = Vec::new();
    let click = |x: usize, y: usize, positive: bool, rng: &mut dyn rand::RngCore| Click {
        x: (x as f64 + 0.5 + noise.sample(rng)).clamp(0.0, w as f64 - 1e-3),
        y: (y as f64 + 0.5 + noise.sample(rng)).clamp(0.0, h as f64 - 1e-3),
        positive,
    };
    let regions: Vec<Vec<usize>> = components(truth, w, h)
        .into_iter()
        .filter(|c| c.len() >= cfg.min_region_px as usize)
        .collect();
    let mut mask = vec![0u8; w * h];
    for region in &regions {
        // The region and the mask's part around it (its bounding box, grown by a third).
        let (mut x0, mut x1, mut y0, mut y1) = (w, 0, h, 0);
        for &i in region {
            x0 = x0.min(i % w);
            x1 = x1.max(i % w);
            y0 = y0.min(i / w);
            y1 = y1.max(i / w);
        }
        let (mx, my) = ((x1 - x0) / 3 + 3, (y1 - y0) / 3 + 3);
        let (x0, x1, y0, y1) = (
            x0.saturating_sub(mx),
            (x1 + mx).min(w - 1),
            y0.saturating_sub(my),
            (y1 + my).min(h - 1),
        );
        let mut want = vec![0u8; w * h];
        for &i in region {
            want[i] = 255;
        }
        let (cx, cy) = interior(region, w, h);
        clicks.push(click(cx, cy, true, rng));
        for _ in 1..cfg.max_clicks_per_region.max(1) {
            mask = segmenter.segment(rgb, w, h, &clicks)?;
            let local = |m: &[u8]| -> Vec<u8> {
                let mut out = vec![0u8; w * h];
                for y in y0..=y1 {
                    for x in x0..=x1 {
                        out[y * w + x] = m[y * w + x];
                    }
                }
                out
            };
            let got = local(&mask);
            if iou(&got, &want).unwrap_or(1.0) >= cfg.good_iou {
                break;
            }
            // The largest error, missed (positive click) or spilled (negative).
            let missed: Vec<u8> = (0..w * h)
                .map(|i| if want[i] > 0 && got[i] == 0 { 255 } else { 0 })
                .collect();
            let spilled: Vec<u8> = (0..w * h)
                .map(|i| if want[i] == 0 && got[i] > 0 { 255 } else { 0 })
                .collect();
            let largest = |m: &[u8]| {
                components(m, w, h)
                    .into_iter()
                    .max_by_key(|c| c.len())
                    .unwrap_or_default()
            };
            let (fn_, fp) = (largest(&missed), largest(&spilled));
            if fn_.len().max(fp.len()) < 4 {
                break;
            }
            let positive = fn_.len() >= fp.len();
            let (x, y) = interior(if positive { &fn_ } else { &fp }, w, h);
            clicks.push(click(x, y, positive, rng));
        }
    }
    if !clicks.is_empty() {
        mask = segmenter.segment(rgb, w, h, &clicks)?;
    }
    Ok(Marked { clicks, mask })
}
