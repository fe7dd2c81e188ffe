//! Camera images to and from PNG files: rgb8 and mono8, 8 bits.

use std::fs::File;
use std::io::BufWriter;
use std::path::Path;

use anyhow::Context;
use protocol::{Encoding, Image};

/// Writes an `rgb8` or `mono8` image as PNG.
pub fn write_png(path: &Path, image: &Image) -> anyhow::Result<()> {
    let file = File::create(path).with_context(|| format!("cannot create {}", path.display()))?;
    encode(BufWriter::new(file), image)
        .with_context(|| format!("cannot write {} (disk full?)", path.display()))
}

/// Encodes tightly packed rgb8 (3 channels) or mono8 bytes as PNG in memory.
pub fn encode_png(
    width: u32,
    height: u32,
    channels: usize,
    data: &[u8],
) -> anyhow::Result<Vec<u8>> {
    let mut out = Vec::with_capacity(data.len() / 2);
    encode(&mut out, &packed(width, height, channels, data)?)?;
    Ok(out)
}

fn encode<W: std::io::Write>(out: W, image: &Image) -> anyhow::Result<()> {
    let mut enc = png::Encoder::new(out, image.width, image.height);
    enc.set_color(match image.encoding {
        Encoding::Rgb8 => png::ColorType::Rgb,
        Encoding::Mono8 => png::ColorType::Grayscale,
    });
    enc.set_depth(png::BitDepth::Eight);
    enc.set_compression(png::Compression::Fast);
    let mut w = enc.write_header()?;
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
    w.write_image_data(&data)?;
    w.finish()?;
    Ok(())
}

fn packed(width: u32, height: u32, channels: usize, data: &[u8]) -> anyhow::Result<Image> {
    let encoding = if channels == 3 {
        Encoding::Rgb8
    } else {
        Encoding::Mono8
    };
    Ok(Image::new(
        protocol::ImageLayout::packed(width, height, encoding),
        data.to_vec(),
    )?)
}

/// Reads an 8-bit RGB or greyscale PNG: (width, height, channels, bytes).
pub fn read_png(path: &Path) -> anyhow::Result<(u32, u32, usize, Vec<u8>)> {
    let file = File::open(path).with_context(|| format!("cannot open {}", path.display()))?;
    let mut dec = png::Decoder::new(std::io::BufReader::new(file))
        .read_info()
        .with_context(|| format!("{} is not a PNG", path.display()))?;
    let mut buf = vec![0; dec.output_buffer_size().context("PNG too large")?];
    let info = dec
        .next_frame(&mut buf)
        .with_context(|| format!("cannot decode {}", path.display()))?;
    anyhow::ensure!(
        info.bit_depth == png::BitDepth::Eight,
        "{}: only 8-bit PNGs are supported",
        path.display()
    );
    let channels = match info.color_type {
        png::ColorType::Rgb => 3,
        png::ColorType::Grayscale => 1,
        other => anyhow::bail!(
            "{}: colour type {other:?} is not supported (rgb8 or mono8)",
            path.display()
        ),
    };
    buf.truncate(info.buffer_size());
    Ok((info.width, info.height, channels, buf))
}

/// Writes tightly packed rgb8 or mono8 bytes as PNG.
pub fn write_raw_png(
    path: &Path,
    width: u32,
    height: u32,
    channels: usize,
    data: &[u8],
) -> anyhow::Result<()> {
    write_png(path, &packed(width, height, channels, data)?)
}

#[cfg(test)]
mod tests {
    #[test]
    fn an_image_round_trips_through_a_png_file() {
        let dir = std::env::temp_dir().join(format!("pictures-png-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("a.png");
        let rgb: Vec<u8> = (0..4 * 3 * 3).map(|i| (i * 7) as u8).collect();
        super::write_raw_png(&path, 4, 3, 3, &rgb).unwrap();
        assert_eq!(super::read_png(&path).unwrap(), (4, 3, 3, rgb));
        let e = super::read_png(&dir.join("missing.png")).unwrap_err();
        assert!(format!("{e:#}").contains("cannot open"), "{e:#}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
