//! The pictures PrefView writes for people, in one place: camera images as
//! PNG files ([`write_png`], [`read_png`]) and plots drawn with plotters in
//! one embedded font ([`plot`]), so that neither node carries its own PNG
//! writer or its own copy of the font.
//!
//! Plots are drawn into an RGB buffer and written with the same `png`
//! encoder as the camera images (plotters' own encoder would build a second
//! image library). It may import `protocol` (its `Image`) and nothing else
//! of PrefView.

mod png;

use std::path::Path;

use anyhow::Context;
use plotters::coord::Shift;
use plotters::prelude::{BitMapBackend, DrawingArea, IntoDrawingArea};
use plotters::style::FontStyle;

pub use crate::png::{encode_png, read_png, write_png, write_raw_png};

/// DejaVu Sans 2.37 (fonts/README.md has its licence).
static FONT: &[u8] = include_bytes!("../fonts/DejaVuSans.ttf");

/// Makes the embedded font the "sans-serif" of every plot (once per process).
pub fn register_font() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        if plotters::style::register_font("sans-serif", FontStyle::Normal, FONT).is_err() {
            tracing::warn!("cannot register the embedded plot font; plots will have no text");
        }
    });
}

/// The drawing area [`plot`] hands its closure.
pub type Canvas<'a> = DrawingArea<BitMapBackend<'a>, Shift>;

/// Draws a `width` × `height` plot with `draw` (the canvas starts black:
/// fill it first) and writes it to `path` as PNG.
pub fn plot(
    path: &Path,
    (width, height): (u32, u32),
    draw: impl FnOnce(&Canvas) -> anyhow::Result<()>,
) -> anyhow::Result<()> {
    register_font();
    let mut rgb = vec![0u8; width as usize * height as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, (width, height)).into_drawing_area();
        draw(&root).with_context(|| format!("cannot draw {}", path.display()))?;
        root.present()
            .with_context(|| format!("cannot draw {}", path.display()))?;
    }
    write_raw_png(path, width, height, 3, &rgb)
}

/// Draws a chart's legend in the one style of PrefView's plots: upper
/// left, on translucent white with a black border, 14 px labels.
pub fn legend<'a, CT: plotters::coord::CoordTranslate>(
    chart: &mut plotters::chart::ChartContext<'a, BitMapBackend<'a>, CT>,
) -> anyhow::Result<()> {
    use plotters::prelude::*;
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperLeft)
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font(("sans-serif", 14))
        .draw()
        .map_err(|e| anyhow::anyhow!("cannot draw the legend: {e}"))
}

#[cfg(test)]
mod tests {
    use plotters::prelude::*;

    #[test]
    fn a_plot_is_a_png_with_its_text_drawn_in_the_embedded_font() {
        let dir = std::env::temp_dir().join(format!("pictures-plot-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("p.png");
        let ink = |with_text: bool| {
            super::plot(&path, (120, 40), |root| {
                root.fill(&WHITE)?;
                if with_text {
                    root.draw_text(
                        "PrefView",
                        &("sans-serif", 20).into_font().color(&BLACK),
                        (5, 8),
                    )?;
                }
                Ok(())
            })
            .unwrap();
            let (w, h, c, rgb) = super::read_png(&path).unwrap();
            assert_eq!((w, h, c), (120, 40, 3));
            rgb.chunks(3).filter(|p| p[0] < 128).count()
        };
        assert_eq!(ink(false), 0);
        assert!(ink(true) > 100, "the text drew no dark pixels");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
