//! `curve.png`: success rate per evaluation split over iterations.

use std::path::Path;

use plotters::coord::Shift;
use plotters::prelude::*;

use crate::EvalRecord;

const FONT_PATHS: &[&str] = &[
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
];

/// Registers a system font for labels once; plots have no text where none is found.
pub(crate) fn font_available() -> bool {
    static FONT: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *FONT.get_or_init(|| {
        FONT_PATHS.iter().any(|p| {
            std::fs::read(p).ok().is_some_and(|bytes| {
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok()
            })
        })
    })
}

/// Draws with `draw` on a white canvas of `size` pixels and writes it to `path` as a PNG.
pub(crate) fn draw_png(
    path: &Path,
    size: (u32, u32),
    draw: impl FnOnce(&DrawingArea<BitMapBackend<'_>, Shift>) -> Result<(), String>,
) -> Result<(), String> {
    let mut rgb = vec![0; size.0 as usize * size.1 as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, size).into_drawing_area();
        root.fill(&WHITE).map_err(|e| e.to_string())?;
        draw(&root)?;
        root.present().map_err(|e| e.to_string())?;
    }
    write_png(path, size, &rgb)
}

/// Writes an RGB canvas of `size` pixels to `path` as an 8-bit PNG.
fn write_png(path: &Path, size: (u32, u32), rgb: &[u8]) -> Result<(), String> {
    let fail = |e: &dyn std::fmt::Display| format!("{}: {e}", path.display());
    let file = std::fs::File::create(path).map_err(|e| fail(&e))?;
    let mut encoder = png::Encoder::new(std::io::BufWriter::new(file), size.0, size.1);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    let mut writer = encoder.write_header().map_err(|e| fail(&e))?;
    writer.write_image_data(rgb).map_err(|e| fail(&e))?;
    writer.finish().map_err(|e| fail(&e))
}

/// Draws the success-rate curves of `records` into `path`.
pub fn plot(path: &Path, records: &[EvalRecord]) -> Result<(), String> {
    let splits: Vec<&String> = records
        .first()
        .map(|r| r.splits.keys().collect())
        .unwrap_or_default();
    let series: Vec<(String, Vec<(f64, f64)>)> = splits
        .into_iter()
        .map(|split| {
            let points = records
                .iter()
                .filter_map(|r| r.splits.get(split).map(|m| (r.iter as f64, 100.0 * m.sr)))
                .collect();
            (split.clone(), points)
        })
        .collect();
    plot_series(path, "success rate", "SR (%)", &series)
}

/// Draws named curves of (iteration, value in 0..100) into `path`.
pub fn plot_series(
    path: &Path,
    caption: &str,
    y_desc: &str,
    series: &[(String, Vec<(f64, f64)>)],
) -> Result<(), String> {
    let text = font_available();
    crate::curve::draw_png(path, (800, 500), |root| {
        let points = || series.iter().flat_map(|(_, points)| points.iter());
        let max_iter = points().map(|p| p.0).fold(1.0, f64::max);
        // Runs that all start late (continuations from a checkpoint) get an axis from just
        // before their first evaluation instead of a mostly empty one from 0.
        let min_iter = points().map(|p| p.0).fold(f64::INFINITY, f64::min);
        let x_lo = if min_iter.is_finite() && min_iter > 0.25 * max_iter && min_iter < max_iter {
            (min_iter - 0.05 * (max_iter - min_iter)).max(0.0)
        } else {
            0.0
        };
        // The value axis spans the data (to the next multiple of 5, within 0..100), so curves a
        // few points apart stay apart.
        let lo = points().map(|p| p.1).fold(f64::INFINITY, f64::min);
        let hi = points().map(|p| p.1).fold(f64::NEG_INFINITY, f64::max);
        let (lo, hi) = if lo <= hi {
            (
                ((lo - 2.0) / 5.0).floor().max(0.0) * 5.0,
                ((hi + 2.0) / 5.0).ceil().min(20.0) * 5.0,
            )
        } else {
            (0.0, 100.0)
        };
        let mut builder = ChartBuilder::on(root);
        builder
            .margin(20)
            .x_label_area_size(if text { 40 } else { 5 })
            .y_label_area_size(if text { 50 } else { 5 });
        if text {
            builder.caption(caption, ("sans-serif", 22));
        }
        let mut chart = builder
            .build_cartesian_2d(x_lo..max_iter, lo..hi)
            .map_err(|e| e.to_string())?;
        if text {
            chart
                .configure_mesh()
                .x_desc("iteration")
                .y_desc(y_desc)
                .draw()
                .map_err(|e| e.to_string())?;
        } else {
            chart
                .configure_mesh()
                .disable_x_axis()
                .disable_y_axis()
                .draw()
                .map_err(|e| e.to_string())?;
        }
        for (i, (split, points)) in series.iter().enumerate() {
            let color = Palette99::pick(i).to_rgba();
            chart
                .draw_series(points.iter().map(|&p| Circle::new(p, 3, color.filled())))
                .map_err(|e| e.to_string())?;
            let drawn = chart
                .draw_series(LineSeries::new(points.iter().copied(), color.stroke_width(2)))
                .map_err(|e| e.to_string())?;
            if text {
                drawn
                    .label(split.clone())
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color));
            }
        }
        if text {
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK)
                .draw()
                .map_err(|e| e.to_string())?;
        }
        Ok(())
    })
}
