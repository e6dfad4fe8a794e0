//! Drawn maps: polylines in projected metres rendered to PNG or SVG with a legend and scale bar.
//!
//! Every picture in marvin (networks, dataset graphs, routes) is a [`MapSpec`]
//! ([`marvin_graph::picture`]) handed to [`render`], so they all share one look.

use crate::error::{Error, Result};
use crate::fsutil::write_atomic;
use plotters::coord::Shift;
use plotters::prelude::*;
use std::path::Path;
use std::sync::Once;

pub use marvin_graph::picture::{
    class_color, distinct_color, network_map, ImageFormat, Line, MapSpec, Marker, Rgb, DROPPED,
};

/// The font bundled into the binary (DejaVu Sans, free licence in `assets/`).
static FONT: &[u8] = include_bytes!("../../assets/DejaVuSans.ttf");
static FONT_ONCE: Once = Once::new();

/// Registers the bundled font with plotters once per process.
pub(crate) fn ensure_font() {
    FONT_ONCE.call_once(|| {
        // The bundled font is known-good; failing here would only lose the labels.
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, FONT);
    });
}

/// The plotters colour of a picture colour.
pub fn rgb(c: Rgb) -> RGBColor {
    RGBColor(c.0, c.1, c.2)
}

/// Renders a map to a file atomically.
pub fn render(spec: &MapSpec, path: &Path, format: ImageFormat) -> Result<()> {
    ensure_font();
    let (lo, hi) = bounds(spec);
    let width = spec.width.clamp(200, 8000);
    let header = 60u32;
    let margin = 20.0;
    let span_x = (hi[0] - lo[0]).max(1.0);
    let span_y = (hi[1] - lo[1]).max(1.0);
    let map_h = ((f64::from(width) - 2.0 * margin) * span_y / span_x).clamp(150.0, 8000.0);
    let height = header + map_h as u32 + 2 * margin as u32;
    let draw_err = |e: String| Error::Draw {
        path: path.to_path_buf(),
        message: e,
    };
    match format {
        ImageFormat::Png => super::png::write(path, (width, height), |root| {
            draw(root, spec, lo, hi, header).map_err(|e| e.to_string())
        }),
        ImageFormat::Svg => {
            let mut svg = String::new();
            {
                let root = SVGBackend::with_string(&mut svg, (width, height)).into_drawing_area();
                draw(&root, spec, lo, hi, header).map_err(|e| draw_err(e.to_string()))?;
                root.present().map_err(|e| draw_err(e.to_string()))?;
            }
            write_atomic(path, svg.as_bytes())
        }
    }
}

fn bounds(spec: &MapSpec) -> ([f64; 2], [f64; 2]) {
    let pts = spec
        .lines
        .iter()
        .flat_map(|l| l.points.iter())
        .chain(spec.markers.iter().map(|m| &m.at));
    crate::graph::geo::bbox(pts).unwrap_or(([0.0, 0.0], [1.0, 1.0]))
}

/// A round length (1, 2 or 5 times a power of ten) close to `x`.
fn nice_length(x: f64) -> f64 {
    let p = 10f64.powf(x.log10().floor());
    [1.0, 2.0, 5.0, 10.0]
        .iter()
        .map(|m| m * p)
        .rfind(|&v| v <= x)
        .unwrap_or(p)
}

fn draw<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    spec: &MapSpec,
    lo: [f64; 2],
    hi: [f64; 2],
    header: u32,
) -> std::result::Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    root.fill(&WHITE)?;
    let (w, h) = root.dim_in_pixel();
    let margin = 20.0;
    let avail_w = f64::from(w) - 2.0 * margin;
    let avail_h = f64::from(h) - f64::from(header) - 2.0 * margin;
    let scale = (avail_w / (hi[0] - lo[0]).max(1.0)).min(avail_h / (hi[1] - lo[1]).max(1.0));
    let off_x = margin + (avail_w - scale * (hi[0] - lo[0])) / 2.0;
    let off_y = f64::from(header) + margin + (avail_h - scale * (hi[1] - lo[1])) / 2.0;
    let px = |p: &[f64; 2]| -> (i32, i32) {
        (
            (off_x + (p[0] - lo[0]) * scale) as i32,
            (off_y + (hi[1] - p[1]) * scale) as i32,
        )
    };
    for l in &spec.lines {
        let pts: Vec<(i32, i32)> = l.points.iter().map(px).collect();
        root.draw(&PathElement::new(pts, rgb(l.color).stroke_width(l.width)))?;
    }
    for m in &spec.markers {
        let c = px(&m.at);
        root.draw(&Circle::new(c, m.radius as i32, rgb(m.color).filled()))?;
        root.draw(&Circle::new(c, m.radius as i32, BLACK.stroke_width(1)))?;
        if let Some(label) = &m.label {
            root.draw(&Text::new(
                label.clone(),
                (c.0 + m.radius as i32 + 2, c.1 - 7),
                ("sans-serif", 13).into_font(),
            ))?;
        }
    }
    root.draw(&Text::new(
        spec.title.clone(),
        (12, 8),
        ("sans-serif", 22).into_font().color(&BLACK),
    ))?;
    root.draw(&Text::new(
        spec.subtitle.clone(),
        (12, 36),
        ("sans-serif", 14).into_font().color(&RGBColor(70, 70, 70)),
    ))?;
    // Legend, top right, on a white box so that roads under it stay readable.
    if !spec.legend.is_empty() {
        let row = 17;
        let box_w = 210;
        let x0 = w as i32 - box_w - 10;
        let y0 = header as i32;
        root.draw(&Rectangle::new(
            [
                (x0 - 6, y0 - 6),
                (x0 + box_w, y0 + row * spec.legend.len() as i32 + 4),
            ],
            WHITE.mix(0.85).filled(),
        ))?;
        for (i, (label, color)) in spec.legend.iter().enumerate() {
            let y = y0 + row * i as i32;
            root.draw(&Rectangle::new(
                [(x0, y + 4), (x0 + 18, y + 10)],
                rgb(*color).filled(),
            ))?;
            root.draw(&Text::new(
                label.clone(),
                (x0 + 24, y),
                ("sans-serif", 13).into_font(),
            ))?;
        }
    }
    // Scale bar, bottom left.
    let target_m = avail_w / scale / 5.0;
    let bar_m = nice_length(target_m.max(1.0));
    let bar_px = (bar_m * scale) as i32;
    let y = h as i32 - 12;
    root.draw(&PathElement::new(
        vec![(20, y), (20 + bar_px, y)],
        BLACK.stroke_width(3),
    ))?;
    let label = if bar_m >= 1000.0 {
        format!("{} km", bar_m / 1000.0)
    } else {
        format!("{bar_m} m")
    };
    root.draw(&Text::new(
        label,
        (26 + bar_px, y - 8),
        ("sans-serif", 13).into_font(),
    ))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::nice_length;

    #[test]
    fn nice_lengths_are_round() {
        assert_eq!(nice_length(730.0), 500.0);
        assert_eq!(nice_length(1999.0), 1000.0);
        assert_eq!(nice_length(2500.0), 2000.0);
        assert_eq!(nice_length(10.0), 10.0);
    }
}
