//! From clicks on one image to its mask.

use super::Click;

/// Turns the inspector's clicks on one rgb8 image into a mono8 mask (255 inside).
pub trait Segmenter: Send + Sync {
    /// The segmenter's name for logs and reports.
    fn name(&self) -> &'static str;
    /// The mask of `rgb` (`width × height`, tightly packed) for these clicks;
    /// no positive click gives an empty mask.
    fn segment(
        &self,
        rgb: &[u8],
        width: usize,
        height: usize,
        clicks: &[Click],
    ) -> anyhow::Result<Vec<u8>>;
}

/// Knobs of the built-in segmenter (config `[roi.segmenter]`).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct ClickSegmenterConfig {
    /// Side of the window around a click whose median is the local background,
    /// as a share of the image width.
    pub background_window: f64,
    /// How far a region may grow from its click, share of the image width.
    pub max_radius: f64,
    /// A pixel joins a click's region while its difference from the
    /// background is at least this share of the click's own difference.
    pub threshold: f64,
    /// …and at least this many robust standard deviations of the background.
    pub min_sigma: f64,
    /// The margin the region of interest keeps around the damage itself,
    /// share of the image width (the scene's ROI is 2–3 mm around a site).
    pub margin: f64,
    /// Radius of the disk a click on plain surface adds or takes away, share of the image width.
    pub brush: f64,
}

impl Default for ClickSegmenterConfig {
    fn default() -> Self {
        Self {
            background_window: 0.19,
            max_radius: 0.14,
            threshold: 0.35,
            min_sigma: 1.5,
            margin: 0.006,
            brush: 0.012,
        }
    }
}

/// The built-in segmenter, no weights: damage on graphite is darker (pits,
/// cracks) or brighter and rougher (erosion) than the tile around it. Each
/// positive click grows the connected region of pixels that differ from the
/// local background (a window's median) the way the clicked pixel does; the
/// region is closed, its holes filled and a margin added. A negative click
/// takes away what it grows itself (a dark gap a crack's region spilled
/// into); on plain surface, either click is a small brush stroke.
#[derive(Debug, Clone, Default)]
pub struct ClickSegmenter {
    pub config: ClickSegmenterConfig,
}

/// Luminance blurred with a 3×3 binomial kernel (the graphite's grain is a pixel's scale).
fn luminance(rgb: &[u8], w: usize, h: usize) -> Vec<f32> {
    let l: Vec<f32> = rgb
        .chunks_exact(3)
        .map(|p| 0.299 * p[0] as f32 + 0.587 * p[1] as f32 + 0.114 * p[2] as f32)
        .collect();
    let at = |x: isize, y: isize| {
        l[(y.clamp(0, h as isize - 1) as usize) * w + x.clamp(0, w as isize - 1) as usize]
    };
    let mut out = vec![0f32; w * h];
    for y in 0..h as isize {
        for x in 0..w as isize {
            let mut s = 0.0;
            for (dy, wy) in [(-1, 1.0), (0, 2.0), (1, 1.0)] {
                for (dx, wx) in [(-1, 1.0), (0, 2.0), (1, 1.0)] {
                    s += wy * wx * at(x + dx, y + dy);
                }
            }
            out[y as usize * w + x as usize] = s / 16.0;
        }
    }
    out
}

/// Half-size of the neighbourhood a thin structure is compared with, pixels.
const LOCAL: isize = 5;

fn median(v: &mut [f32]) -> f32 {
    let m = v.len() / 2;
    *v.select_nth_unstable_by(m, |a, b| a.total_cmp(b)).1
}

/// Square dilation (`r` > 0) of a binary mask, separable.
pub(crate) fn dilate(mask: &[bool], w: usize, h: usize, r: usize) -> Vec<bool> {
    if r == 0 {
        return mask.to_vec();
    }
    let mut rows = vec![false; w * h];
    for y in 0..h {
        for x in 0..w {
            let (a, b) = (x.saturating_sub(r), (x + r).min(w - 1));
            rows[y * w + x] = (a..=b).any(|i| mask[y * w + i]);
        }
    }
    let mut out = vec![false; w * h];
    for y in 0..h {
        let (a, b) = (y.saturating_sub(r), (y + r).min(h - 1));
        for x in 0..w {
            out[y * w + x] = (a..=b).any(|j| rows[j * w + x]);
        }
    }
    out
}

/// Round dilation by radius `r` pixels.
fn dilate_disk(mask: &[bool], w: usize, h: usize, r: f64) -> Vec<bool> {
    let ri = r.ceil() as isize;
    if ri <= 0 {
        return mask.to_vec();
    }
    let offsets: Vec<(isize, isize)> = (-ri..=ri)
        .flat_map(|dy| (-ri..=ri).map(move |dx| (dx, dy)))
        .filter(|(dx, dy)| ((dx * dx + dy * dy) as f64) <= r * r + 1e-9)
        .collect();
    let mut out = vec![false; w * h];
    for y in 0..h as isize {
        for x in 0..w as isize {
            if !mask[y as usize * w + x as usize] {
                continue;
            }
            for (dx, dy) in &offsets {
                let (u, v) = (x + dx, y + dy);
                if u >= 0 && v >= 0 && (u as usize) < w && (v as usize) < h {
                    out[v as usize * w + u as usize] = true;
                }
            }
        }
    }
    out
}

/// Morphological closing (dilate, then erode) by a square of half-size `r`.
pub(crate) fn close(mask: &[bool], w: usize, h: usize, r: usize) -> Vec<bool> {
    erode(&dilate(mask, w, h, r), w, h, r)
}

fn erode(mask: &[bool], w: usize, h: usize, r: usize) -> Vec<bool> {
    let inv: Vec<bool> = mask.iter().map(|m| !m).collect();
    dilate(&inv, w, h, r).into_iter().map(|m| !m).collect()
}

/// Holes (background not connected to the image border) filled.
fn fill_holes(mask: &[bool], w: usize, h: usize) -> Vec<bool> {
    let mut outside = vec![false; w * h];
    let mut stack: Vec<usize> = (0..w)
        .flat_map(|x| [x, (h - 1) * w + x])
        .chain((0..h).flat_map(|y| [y * w, y * w + w - 1]))
        .filter(|&i| !mask[i])
        .collect();
    while let Some(i) = stack.pop() {
        if outside[i] || mask[i] {
            continue;
        }
        outside[i] = true;
        let (x, y) = (i % w, i / w);
        if x > 0 {
            stack.push(i - 1);
        }
        if x + 1 < w {
            stack.push(i + 1);
        }
        if y > 0 {
            stack.push(i - w);
        }
        if y + 1 < h {
            stack.push(i + w);
        }
    }
    outside.into_iter().map(|o| !o).collect()
}

impl ClickSegmenter {
    /// The region one click grows (before closing and margin): the connected
    /// pixels around it that differ from the local background the way it
    /// does, at the lowest difference before the region leaks (its area
    /// jumps, as into a dark gap between tiles). A click on plain tile gives
    /// a small disk (a brush stroke).
    fn grow(&self, lum: &[f32], w: usize, h: usize, c: &Click) -> Vec<bool> {
        let cfg = &self.config;
        let (cx, cy) = (
            (c.x.floor() as isize).clamp(0, w as isize - 1),
            (c.y.floor() as isize).clamp(0, h as isize - 1),
        );
        let half = ((cfg.background_window * w as f64) / 2.0).round().max(3.0) as isize;
        let window = |r: isize| {
            (
                (cx - r).max(0) as usize,
                (cx + r).min(w as isize - 1) as usize,
                (cy - r).max(0) as usize,
                (cy + r).min(h as isize - 1) as usize,
            )
        };
        let (x0, x1, y0, y1) = window(half);
        let mut vals: Vec<f32> = (y0..=y1)
            .flat_map(|y| (x0..=x1).map(move |x| (x, y)))
            .map(|(x, y)| lum[y * w + x])
            .collect();
        let bg = median(&mut vals);
        // The grain's spread, from neighbour differences (a large dark
        // structure in the window would inflate a spread about the median).
        let mut diff: Vec<f32> = (y0..=y1)
            .flat_map(|y| (x0..x1).map(move |x| (x, y)))
            .map(|(x, y)| (lum[y * w + x + 1] - lum[y * w + x]).abs())
            .collect();
        let grain = 1.4826 * median(&mut diff) / std::f32::consts::SQRT_2 + 0.5;
        // The floor a region grows down to: the window's spread about its median
        // (measured: the neighbour differences alone let regions leak on graphite).
        let mut dev: Vec<f32> = vals.iter().map(|v| (v - bg).abs()).collect();
        let sigma = 1.4826 * median(&mut dev) + 0.5;
        // The click's own difference: the strongest within a pixel of it, so a
        // click a pixel off a thin crack still finds it.
        let (sx0, sx1, sy0, sy1) = window(1);
        let seed = (sy0..=sy1)
            .flat_map(|y| (sx0..=sx1).map(move |x| lum[y * w + x] - bg))
            .max_by(|a, b| a.abs().total_cmp(&b.abs()))
            .unwrap_or(0.0);
        let r_max = cfg.max_radius * w as f64;
        // A thin structure (a crack) stands out against its own few pixels
        // around too; a blob (pit, erosion) only against the wider tile. A
        // thin one grows by each pixel's difference from its neighbourhood's
        // median, so it does not run into the wide dark of a gap or a side face.
        let (bx0, bx1, by0, by1) = window(r_max.ceil() as isize + LOCAL);
        let bw = bx1 - bx0 + 1;
        let local_median = |x: usize, y: usize| {
            let mut v: Vec<f32> = Vec::with_capacity(((2 * LOCAL + 1) * (2 * LOCAL + 1)) as usize);
            for j in (y as isize - LOCAL).max(0)..=(y as isize + LOCAL).min(h as isize - 1) {
                for i in (x as isize - LOCAL).max(0)..=(x as isize + LOCAL).min(w as isize - 1) {
                    v.push(lum[j as usize * w + i as usize]);
                }
            }
            median(&mut v)
        };
        let seed_local = (sy0..=sy1)
            .flat_map(|y| (sx0..=sx1).map(move |x| (x, y)))
            .map(|(x, y)| lum[y * w + x] - local_median(x, y))
            .max_by(|a, b| a.abs().total_cmp(&b.abs()))
            .unwrap_or(0.0);
        let thin = seed_local.abs() >= 0.6 * seed.abs() && seed_local.signum() == seed.signum();
        let reference: Vec<f32> = if thin {
            (by0..=by1)
                .flat_map(|y| (bx0..=bx1).map(move |x| (x, y)))
                .map(|(x, y)| local_median(x, y))
                .collect()
        } else {
            vec![bg]
        };
        let background = |x: usize, y: usize| {
            if thin {
                reference[(y - by0) * bw + (x - bx0)]
            } else {
                bg
            }
        };
        let seed = if thin { seed_local } else { seed };
        // A crack's region reaches half as far from its click: a long one takes a click more.
        let r_max = if thin { r_max / 2.0 } else { r_max };
        let sign = if seed < 0.0 { -1.0 } else { 1.0 };
        let floor = (cfg.threshold as f32 * seed.abs()).max(cfg.min_sigma as f32 * sigma);
        if seed.abs() < cfg.min_sigma as f32 * sigma.min(3.0 * grain) * 1.5 {
            // Plain tile: nothing stands out to grow from; a brush stroke.
            let r = cfg.brush * w as f64;
            let mut disk = vec![false; w * h];
            for (i, d) in disk.iter_mut().enumerate() {
                let (dx, dy) = ((i % w) as f64 + 0.5 - c.x, (i / w) as f64 + 0.5 - c.y);
                *d = dx * dx + dy * dy <= r * r;
            }
            return disk;
        }
        let flood = |limit: f32| -> (Vec<bool>, usize) {
            let inside = |x: usize, y: usize| {
                let (dx, dy) = (x as f64 - cx as f64, y as f64 - cy as f64);
                dx * dx + dy * dy <= r_max * r_max
                    && sign * (lum[y * w + x] - background(x, y)) >= limit
            };
            let mut region = vec![false; w * h];
            let mut n = 0;
            let mut stack: Vec<(usize, usize)> = (sy0..=sy1)
                .flat_map(|y| (sx0..=sx1).map(move |x| (x, y)))
                .filter(|&(x, y)| inside(x, y))
                .collect();
            while let Some((x, y)) = stack.pop() {
                let i = y * w + x;
                if region[i] || !inside(x, y) {
                    continue;
                }
                region[i] = true;
                n += 1;
                for (dx, dy) in [(-1isize, 0isize), (1, 0), (0, -1), (0, 1)] {
                    let (u, v) = (x as isize + dx, y as isize + dy);
                    if u >= 0 && v >= 0 && (u as usize) < w && (v as usize) < h {
                        stack.push((u as usize, v as usize));
                    }
                }
            }
            (region, n)
        };
        // From 80 % of the click's difference down to the floor, in 16 levels.
        let top = 0.8 * seed.abs();
        let mut best = flood(top.max(floor));
        for k in 1..=16 {
            let limit = top - (top - floor).max(0.0) * k as f32 / 16.0;
            let next = flood(limit);
            // A leak: the region more than doubles (and by more than a few pixels) in one step.
            if next.1 > 2 * best.1 + 8 {
                break;
            }
            best = next;
        }
        best.0
    }
}

impl Segmenter for ClickSegmenter {
    fn name(&self) -> &'static str {
        "clicks"
    }

    fn segment(
        &self,
        rgb: &[u8],
        width: usize,
        height: usize,
        clicks: &[Click],
    ) -> anyhow::Result<Vec<u8>> {
        let (w, h) = (width, height);
        anyhow::ensure!(
            w > 0 && h > 0 && rgb.len() == w * h * 3,
            "the image is {} bytes, not {w}×{h} rgb8",
            rgb.len()
        );
        if !clicks.iter().any(|c| c.positive) {
            return Ok(vec![0; w * h]);
        }
        let lum = luminance(rgb, w, h);
        let mut mask = vec![false; w * h];
        // Clicks in order: a positive one adds its region (with the margin), a
        // negative one takes away what it grows (the spill it was put on).
        for c in clicks {
            let region = self.grow(&lum, w, h, c);
            if c.positive {
                let region = fill_holes(&close(&region, w, h, 1), w, h);
                let region = dilate_disk(&region, w, h, self.config.margin * w as f64);
                for (m, g) in mask.iter_mut().zip(region) {
                    *m |= g;
                }
            } else {
                // With the margin a positive region would have had, and a pixel more.
                let region = dilate_disk(&region, w, h, self.config.margin * w as f64 + 1.0);
                for (m, g) in mask.iter_mut().zip(region) {
                    *m &= !g;
                }
            }
        }
        Ok(mask.into_iter().map(|m| if m { 255 } else { 0 }).collect())
    }
}

/// Intersection over union of two mono8 masks (non-zero inside); `None` when both are empty.
pub fn iou(a: &[u8], b: &[u8]) -> Option<f64> {
    let (mut i, mut u) = (0usize, 0usize);
    for (x, y) in a.iter().zip(b) {
        let (x, y) = (*x > 0, *y > 0);
        i += (x && y) as usize;
        u += (x || y) as usize;
    }
    (u > 0).then(|| i as f64 / u as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A grey, grainy 160×120 image (hash noise of ±12 levels) with painted shapes.
    fn grainy(paint: impl Fn(f64, f64) -> Option<u8>) -> Vec<u8> {
        let (w, h) = (160usize, 120usize);
        let mut rgb = vec![0u8; w * h * 3];
        for i in 0..w * h {
            let (x, y) = ((i % w) as f64 + 0.5, (i / w) as f64 + 0.5);
            let n = ((i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 59) as i32 - 16;
            let v = paint(x, y).map_or(110 + (n * 3) / 4, |v| v as i32 + n / 4);
            rgb[i * 3..i * 3 + 3].fill(v.clamp(0, 255) as u8);
        }
        rgb
    }

    fn disk(cx: f64, cy: f64, r: f64) -> Vec<u8> {
        (0..160 * 120)
            .map(|i| {
                let (x, y) = ((i % 160) as f64 + 0.5, (i / 160) as f64 + 0.5);
                if (x - cx).powi(2) + (y - cy).powi(2) <= r * r {
                    255
                } else {
                    0
                }
            })
            .collect()
    }

    fn click(x: f64, y: f64, positive: bool) -> Click {
        Click { x, y, positive }
    }

    #[test]
    fn one_click_on_a_pit_finds_it_with_its_margin() {
        let rgb = grainy(|x, y| ((x - 60.0).powi(2) + (y - 50.0).powi(2) <= 100.0).then_some(40));
        let s = ClickSegmenter::default();
        let mask = s
            .segment(&rgb, 160, 120, &[click(61.0, 49.0, true)])
            .unwrap();
        // The pit (radius 10) with the margin (0.6 % of the width, about a pixel).
        let want = disk(60.0, 50.0, 11.0);
        let got = iou(&mask, &want).unwrap();
        assert!(got > 0.8, "IoU {got}");
    }

    #[test]
    fn a_click_on_plain_surface_is_a_small_stroke_and_no_positive_click_is_empty() {
        let rgb = grainy(|_, _| None);
        let s = ClickSegmenter::default();
        let mask = s
            .segment(&rgb, 160, 120, &[click(80.0, 60.0, true)])
            .unwrap();
        let area = mask.iter().filter(|m| **m > 0).count();
        // A brush disk of 1.2 % of the width (≈ 1.9 px) with its margin, not the whole tile.
        assert!(area > 3 && area < 80, "{area} pixels");
        let none = s
            .segment(&rgb, 160, 120, &[click(80.0, 60.0, false)])
            .unwrap();
        assert!(none.iter().all(|m| *m == 0));
    }

    #[test]
    fn a_crack_beside_a_dark_gap_does_not_run_into_it_and_a_negative_click_cuts_a_spill() {
        // A 2-pixel dark crack at x = 70, a 14-pixel dark gap from x = 90.
        let rgb = grainy(|x, y| {
            if (69.0..71.0).contains(&x) && (30.0..70.0).contains(&y) {
                Some(25)
            } else if (90.0..104.0).contains(&x) {
                Some(35)
            } else {
                None
            }
        });
        let s = ClickSegmenter::default();
        let mask = s
            .segment(&rgb, 160, 120, &[click(70.0, 50.0, true)])
            .unwrap();
        let gap: usize = (0..160 * 120)
            .filter(|i| mask[*i] > 0 && (i % 160) >= 92)
            .count();
        assert_eq!(gap, 0, "the crack's region ran into the gap");
        let on_crack = (35..65).filter(|y| mask[y * 160 + 70] > 0).count();
        assert!(on_crack >= 20, "only {on_crack} of the crack's rows found");
        // A click on the gap grows into it; a negative click there takes it away again.
        let spilled = s
            .segment(
                &rgb,
                160,
                120,
                &[click(70.0, 50.0, true), click(97.0, 50.0, true)],
            )
            .unwrap();
        let cut = s
            .segment(
                &rgb,
                160,
                120,
                &[
                    click(70.0, 50.0, true),
                    click(97.0, 50.0, true),
                    click(96.0, 52.0, false),
                ],
            )
            .unwrap();
        let in_gap = |m: &[u8]| {
            (0..160 * 120)
                .filter(|i| m[*i] > 0 && (i % 160) >= 92)
                .count()
        };
        assert!(in_gap(&spilled) > 50, "{}", in_gap(&spilled));
        assert!(
            in_gap(&cut) < in_gap(&spilled) / 10,
            "{} of {}",
            in_gap(&cut),
            in_gap(&spilled)
        );
    }

    #[test]
    fn the_synthetic_inspector_marks_a_pit_in_at_most_three_clicks() {
        let rgb = grainy(|x, y| ((x - 100.0).powi(2) + (y - 70.0).powi(2) <= 64.0).then_some(45));
        let truth = disk(100.0, 70.0, 9.5);
        let s = ClickSegmenter::default();
        let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(4);
        let m = crate::roi::marker::mark(&s, &rgb, &truth, 160, 120, &Default::default(), &mut rng)
            .unwrap();
        assert!(
            !m.clicks.is_empty() && m.clicks.len() <= 3,
            "{:?}",
            m.clicks
        );
        assert!(m.clicks[0].positive);
        let got = iou(&m.mask, &truth).unwrap();
        assert!(got > 0.75, "IoU {got}");
    }
}
