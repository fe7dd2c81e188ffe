//! Observations `o_t ∈ [-1, 1]^{d1×d2×d3}` from captures.
//!
//! The default extractor needs no weights: colour and gradient maps pooled
//! on two grids (8×6 and 4×3, the coarse one repeated onto the fine cells),
//! so the spatial layout of the view survives.

/// Turns an rgb8 image into an observation tensor (row-major `shape()`).
pub trait FeatureExtractor: Send + Sync {
    /// `[channels, rows, cols]`.
    fn shape(&self) -> [usize; 3];
    /// Flattened `shape()` values in [-1, 1].
    fn extract(&self, rgb: &[u8], width: usize, height: usize) -> Vec<f32>;
    /// Number of values.
    fn len(&self) -> usize {
        self.shape().iter().product()
    }
    /// True for a zero-size extractor.
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Multi-scale pooled colour (r, g, b) and gradient (|∂x|, |∂y| of luminance).
#[derive(Debug, Clone, Copy, Default)]
pub struct PooledFeatures;

const COLS: usize = 8;
const ROWS: usize = 6;
const CH: usize = 5;

impl PooledFeatures {
    fn pool(maps: &[Vec<f32>; CH], w: usize, h: usize, cols: usize, rows: usize) -> Vec<f32> {
        let mut out = vec![0f32; CH * rows * cols];
        for r in 0..rows {
            for c in 0..cols {
                let (x0, x1) = (c * w / cols, ((c + 1) * w / cols).max(c * w / cols + 1));
                let (y0, y1) = (r * h / rows, ((r + 1) * h / rows).max(r * h / rows + 1));
                let n = ((x1 - x0) * (y1 - y0)) as f32;
                for (k, m) in maps.iter().enumerate() {
                    let mut s = 0.0;
                    for y in y0..y1 {
                        for x in x0..x1 {
                            s += m[y * w + x];
                        }
                    }
                    out[(k * rows + r) * cols + c] = s / n;
                }
            }
        }
        out
    }
}

impl FeatureExtractor for PooledFeatures {
    fn shape(&self) -> [usize; 3] {
        [2 * CH, ROWS, COLS]
    }

    fn extract(&self, rgb: &[u8], w: usize, h: usize) -> Vec<f32> {
        let lum: Vec<f32> = rgb
            .chunks_exact(3)
            .map(|p| 0.299 * p[0] as f32 + 0.587 * p[1] as f32 + 0.114 * p[2] as f32)
            .collect();
        let mut maps: [Vec<f32>; CH] = std::array::from_fn(|_| vec![0f32; w * h]);
        for y in 0..h {
            for x in 0..w {
                let i = y * w + x;
                for c in 0..3 {
                    maps[c][i] = rgb[i * 3 + c] as f32 / 255.0 * 2.0 - 1.0;
                }
                let gx = lum[y * w + (x + 1).min(w - 1)] - lum[y * w + x.saturating_sub(1)];
                let gy = lum[(y + 1).min(h - 1) * w + x] - lum[y.saturating_sub(1) * w + x];
                maps[3][i] = (gx.abs() / 64.0).min(1.0) * 2.0 - 1.0;
                maps[4][i] = (gy.abs() / 64.0).min(1.0) * 2.0 - 1.0;
            }
        }
        let fine = Self::pool(&maps, w, h, COLS, ROWS);
        let coarse = Self::pool(&maps, w, h, COLS / 2, ROWS / 2);
        let mut out = fine;
        out.reserve(CH * ROWS * COLS);
        for k in 0..CH {
            for r in 0..ROWS {
                for c in 0..COLS {
                    out.push(coarse[(k * (ROWS / 2) + r / 2) * (COLS / 2) + c / 2]);
                }
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn features_are_bounded_and_keep_layout() {
        let (w, h) = (64, 48);
        // Left half white, right half black.
        let rgb: Vec<u8> = (0..w * h)
            .flat_map(|i| if i % w < w / 2 { [255u8; 3] } else { [0u8; 3] })
            .collect();
        let f = PooledFeatures.extract(&rgb, w, h);
        assert_eq!(f.len(), PooledFeatures.len());
        assert!(f.iter().all(|v| (-1.0..=1.0).contains(v)));
        // Red channel, first row: bright on the left, dark on the right.
        assert!(f[0] > 0.9 && f[COLS - 1] < -0.9);
        // The edge shows in the x-gradient map in the middle columns.
        let gx_row: Vec<f32> = (0..COLS).map(|c| f[(3 * ROWS) * COLS + c]).collect();
        assert!(
            gx_row[COLS / 2 - 1] > gx_row[0] || gx_row[COLS / 2] > gx_row[0],
            "{gx_row:?}"
        );
    }
}
