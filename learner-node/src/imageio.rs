//! Images to and from PNG files, for people to look at.

use std::fs::File;
use std::io::BufWriter;
use std::path::Path;

use anyhow::Context;
use protocol::{Encoding, Image};

/// Writes an `rgb8` or `mono8` image as PNG.
pub fn write_png(path: &Path, image: &Image) -> anyhow::Result<()> {
    let file = File::create(path).with_context(|| format!("cannot create {}", path.display()))?;
    let mut enc = png::Encoder::new(BufWriter::new(file), image.width, image.height);
    enc.set_color(match image.encoding {
        Encoding::Rgb8 => png::ColorType::Rgb,
        Encoding::Mono8 => png::ColorType::Grayscale,
    });
    enc.set_depth(png::BitDepth::Eight);
    enc.set_compression(png::Compression::Fast);
    let mut w = enc
        .write_header()
        .with_context(|| format!("cannot write {}", path.display()))?;
    let row = (image.width * image.encoding.bytes_per_pixel()) as usize;
    let data: Vec<u8> = if row == image.step as usize {
        image.data.to_vec()
    } else {
        image
            .data
            .chunks(image.step as usize)
            .flat_map(|r| r[..row].iter().copied())
            .collect()
    };
    w.write_image_data(&data)
        .with_context(|| format!("cannot write {}", path.display()))?;
    w.finish()
        .with_context(|| format!("cannot finish {}", path.display()))?;
    Ok(())
}
