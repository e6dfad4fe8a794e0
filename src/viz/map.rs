//! Drawn maps: polylines in projected metres rendered to PNG or SVG with a legend and scale bar.
//!
//! Every picture in marvin (networks, dataset graphs, routes) is a [`MapSpec`] handed to
//! [`render`], so they all share one look.

use crate::error::{Error, Result};
use crate::fsutil::write_atomic;
use crate::graph::road::HighwayClass;
use crate::graph::RoadGraph;
use plotters::coord::Shift;
use plotters::prelude::*;
use std::path::Path;
use std::sync::Once;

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

/// Colour `i` of `k` that should be told apart (vehicles, curves): a ten-colour qualitative
/// palette up to ten (cycling), hues evenly around the wheel for more.
pub fn distinct_color(i: usize, k: usize) -> RGBColor {
    const P: [RGBColor; 10] = [
        RGBColor(228, 26, 28),
        RGBColor(55, 126, 184),
        RGBColor(77, 175, 74),
        RGBColor(152, 78, 163),
        RGBColor(255, 127, 0),
        RGBColor(166, 86, 40),
        RGBColor(247, 129, 191),
        RGBColor(0, 160, 160),
        RGBColor(200, 200, 0),
        RGBColor(20, 20, 20),
    ];
    if k <= P.len() {
        return P[i % P.len()];
    }
    let h = (i % k) as f64 / k as f64 * 6.0;
    let x = 1.0 - (h % 2.0 - 1.0).abs();
    let (r, g, b) = match h as usize {
        0 => (1.0, x, 0.0),
        1 => (x, 1.0, 0.0),
        2 => (0.0, 1.0, x),
        3 => (0.0, x, 1.0),
        4 => (x, 0.0, 1.0),
        _ => (1.0, 0.0, x),
    };
    // Darkened a little so that yellow and cyan stay visible on white.
    RGBColor((r * 210.0) as u8, (g * 190.0) as u8, (b * 210.0) as u8)
}

/// One polyline to draw.
#[derive(Debug, Clone)]
pub struct Line {
    /// Points in projected metres.
    pub points: Vec<[f64; 2]>,
    /// Colour.
    pub color: RGBColor,
    /// Stroke width in pixels.
    pub width: u32,
}

/// One dot to draw, optionally labelled.
#[derive(Debug, Clone)]
pub struct Marker {
    /// Position in projected metres.
    pub at: [f64; 2],
    /// Colour.
    pub color: RGBColor,
    /// Radius in pixels.
    pub radius: u32,
    /// Text next to the dot.
    pub label: Option<String>,
}

/// Everything one map picture shows.
#[derive(Debug, Clone, Default)]
pub struct MapSpec {
    /// Bold first line at the top.
    pub title: String,
    /// Second line at the top.
    pub subtitle: String,
    /// Polylines, drawn in order (later on top).
    pub lines: Vec<Line>,
    /// Dots, drawn above the lines.
    pub markers: Vec<Marker>,
    /// Legend entries.
    pub legend: Vec<(String, RGBColor)>,
    /// Picture width in pixels (height follows the map's aspect ratio).
    pub width: u32,
}

/// Raster or vector output.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ImageFormat {
    /// PNG raster.
    Png,
    /// SVG vector.
    Svg,
}

/// Colour of a highway class on every map.
pub fn class_color(c: HighwayClass) -> RGBColor {
    match c {
        HighwayClass::Motorway | HighwayClass::MotorwayLink => RGBColor(200, 30, 60),
        HighwayClass::Trunk | HighwayClass::TrunkLink => RGBColor(230, 90, 30),
        HighwayClass::Primary | HighwayClass::PrimaryLink => RGBColor(235, 160, 20),
        HighwayClass::Secondary | HighwayClass::SecondaryLink => RGBColor(160, 170, 20),
        HighwayClass::Tertiary | HighwayClass::TertiaryLink => RGBColor(40, 150, 80),
        HighwayClass::Unclassified => RGBColor(40, 130, 160),
        HighwayClass::Residential => RGBColor(50, 90, 190),
        HighwayClass::LivingStreet => RGBColor(140, 80, 190),
        HighwayClass::Service => RGBColor(120, 120, 150),
    }
}

fn class_width(c: HighwayClass) -> u32 {
    match c {
        HighwayClass::Motorway | HighwayClass::Trunk | HighwayClass::Primary => 3,
        HighwayClass::Secondary | HighwayClass::Tertiary => 2,
        _ => 1,
    }
}

/// Grey used for everything outside the routable component.
pub const DROPPED: RGBColor = RGBColor(185, 185, 185);

/// The map of a road network: SCC coloured by class, the dropped parts in grey.
pub fn network_map(g: &RoadGraph, width: u32) -> MapSpec {
    let project = |s: &crate::graph::Segment| -> Vec<[f64; 2]> {
        s.geometry
            .iter()
            .map(|&p| g.projection.project(p))
            .collect()
    };
    let mut lines: Vec<Line> = g
        .dropped
        .iter()
        .map(|s| Line {
            points: project(s),
            color: DROPPED,
            width: 1,
        })
        .collect();
    let mut scc: Vec<_> = g.segments().collect();
    // Minor roads first so that major roads are drawn on top.
    scc.sort_by_key(|s| std::cmp::Reverse(s.class));
    lines.extend(scc.into_iter().map(|s| Line {
        points: project(s),
        color: class_color(s.class),
        width: class_width(s.class),
    }));
    let mut legend: Vec<(String, RGBColor)> = Vec::new();
    for c in HighwayClass::ALL {
        let n = g.segments().filter(|s| s.class == c).count();
        if n > 0 {
            legend.push((format!("{} ({n})", c.as_str()), class_color(c)));
        }
    }
    if !g.dropped.is_empty() {
        legend.push((format!("outside SCC ({})", g.dropped.len()), DROPPED));
    }
    let name = Path::new(&g.stats.file)
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    MapSpec {
        title: name,
        subtitle: format!(
            "{} segments, {} transitions, {:.1} km in the largest SCC",
            g.stats.scc_segments, g.stats.scc_transitions, g.stats.length_km
        ),
        lines,
        markers: Vec::new(),
        legend,
        width,
    }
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
        root.draw(&PathElement::new(pts, l.color.stroke_width(l.width)))?;
    }
    for m in &spec.markers {
        let c = px(&m.at);
        root.draw(&Circle::new(c, m.radius as i32, m.color.filled()))?;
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
                color.filled(),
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
