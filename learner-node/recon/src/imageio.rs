//! Images for people to look at: PNG files (the `pictures` crate's) and
//! the box filter of the quick fidelity.

pub use pictures::{encode_png, read_png, write_png, write_raw_png};

/// Box-filters a tightly packed `channels`-channel 8-bit image of `width` ×
/// `height` by `factor` both ways (the size is cut down to a multiple of it).
pub fn downsample(
    data: &[u8],
    width: usize,
    height: usize,
    channels: usize,
    factor: usize,
) -> Vec<u8> {
    let f = factor.max(1);
    let (w, h) = (width / f, height / f);
    let mut out = vec![0u8; w * h * channels];
    for y in 0..h {
        for x in 0..w {
            for c in 0..channels {
                let mut sum = 0u32;
                for dy in 0..f {
                    for dx in 0..f {
                        sum += data[((y * f + dy) * width + x * f + dx) * channels + c] as u32;
                    }
                }
                out[(y * w + x) * channels + c] =
                    ((sum + (f * f / 2) as u32) / (f * f) as u32) as u8;
            }
        }
    }
    out
}

#[cfg(test)]
mod downsample_tests {
    #[test]
    fn averages_blocks() {
        // 4×2 mono: blocks [10 20 / 30 40] and [0 0 / 0 255].
        let img = [10, 20, 0, 0, 30, 40, 0, 255];
        assert_eq!(super::downsample(&img, 4, 2, 1, 2), vec![25, 64]);
        assert_eq!(super::downsample(&img, 4, 2, 1, 1), img.to_vec());
    }
}
