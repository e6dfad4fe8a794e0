//! Pictures as data: charts ([`Chart`]) and maps ([`MapSpec`]) that every layer builds, and the
//! [`Painter`] that turns them into files.
//!
//! The layers below the command line build what a picture shows (a run's coverage curve and
//! routes map, a training run's loss curves, a dataset graph) without depending on a drawing
//! library; the top crate's painter renders them with plotters. A library user without one
//! passes [`NoPictures`] and gets every other file of a folder.

use crate::graph::road::HighwayClass;
use crate::graph::RoadGraph;
use marvin_base::error::Result;
use std::path::Path;

/// A colour: red, green, blue.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Rgb(pub u8, pub u8, pub u8);

/// Renders pictures to files: PNG or SVG maps and PNG charts.
pub trait Painter: Sync {
    /// Writes the map `spec` to `path` (atomically) in `format`.
    fn map(&self, spec: &MapSpec, path: &Path, format: ImageFormat) -> Result<()>;

    /// Writes `charts`, one above the other in equal parts, as one `width` × `height` PNG.
    fn charts(&self, path: &Path, size: (u32, u32), charts: &[&Chart]) -> Result<()>;
}

/// A painter that writes no pictures: for library users who want a folder's data files alone.
#[derive(Debug, Clone, Copy, Default)]
pub struct NoPictures;

impl Painter for NoPictures {
    fn map(&self, _: &MapSpec, _: &Path, _: ImageFormat) -> Result<()> {
        Ok(())
    }

    fn charts(&self, _: &Path, _: (u32, u32), _: &[&Chart]) -> Result<()> {
        Ok(())
    }
}

/// One curve of a chart: label, points (non-finite y are skipped) and, if it matters, its
/// colour (else a distinct colour by position).
#[derive(Debug, Clone)]
pub struct Curve {
    /// Legend text.
    pub label: String,
    /// Points.
    pub points: Vec<(f64, f64)>,
    /// Colour; `None` picks one of the shared palette.
    pub color: Option<Rgb>,
}

impl Curve {
    /// A curve in the palette's colour for its position.
    pub fn new(label: impl Into<String>, points: Vec<(f64, f64)>) -> Curve {
        Curve {
            label: label.into(),
            points,
            color: None,
        }
    }

    /// The same curve in `color`.
    pub fn colored(mut self, color: Rgb) -> Curve {
        self.color = Some(color);
        self
    }
}

/// A chart: titles, curves and how to draw them.
#[derive(Debug, Clone, Default)]
pub struct Chart {
    /// Caption.
    pub title: String,
    /// X axis label.
    pub xlabel: String,
    /// Y axis label.
    pub ylabel: String,
    /// The curves.
    pub curves: Vec<Curve>,
    /// Logarithmic y axis (runtimes span orders of magnitude).
    pub log_y: bool,
    /// A dot on every point (for few points, where the line alone hides them).
    pub markers: bool,
    /// Fixed y range instead of the data's (padded) range.
    pub y_range: Option<(f64, f64)>,
    /// Dots without lines, for categories along x (the x axis then has one label per whole
    /// number): a line between two categories would mean nothing.
    pub dots_only: bool,
}

impl Chart {
    /// A linear chart without markers.
    pub fn new(title: &str, xlabel: &str, ylabel: &str, curves: Vec<Curve>) -> Chart {
        Chart {
            title: title.into(),
            xlabel: xlabel.into(),
            ylabel: ylabel.into(),
            curves,
            ..Chart::default()
        }
    }

    /// The largest x of any point, rounded: the number of categories of a dots-only chart.
    pub fn categories(&self) -> usize {
        let most = self
            .curves
            .iter()
            .flat_map(|c| c.points.iter().map(|p| p.0))
            .fold(0.0f64, f64::max);
        most.round() as usize
    }

    pub fn drawn(&self, y: f64) -> bool {
        y.is_finite() && (!self.log_y || y > 0.0)
    }

    /// The x range and the (padded, or fixed) y range of the drawable points; `None` if there
    /// are none.
    pub fn bounds(&self) -> Option<(f64, f64, f64, f64)> {
        let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
        for &(x, y) in self.curves.iter().flat_map(|c| c.points.iter()) {
            if self.drawn(y) && x.is_finite() {
                x0 = x0.min(x);
                x1 = x1.max(x);
                y0 = y0.min(y);
                y1 = y1.max(y);
            }
        }
        if x0 > x1 {
            return None;
        }
        if x1 <= x0 || self.dots_only {
            x0 -= 0.5;
            x1 += 0.5;
        }
        if let Some((lo, hi)) = self.y_range {
            return Some((x0, x1, lo, hi));
        }
        if self.log_y {
            return Some((x0, x1, y0, y1));
        }
        let pad = ((y1 - y0) * 0.08).max(y1.abs() * 0.02).max(1e-6);
        Some((x0, x1, y0 - pad, y1 + pad))
    }
}

/// Colour `i` of `k` that should be told apart (vehicles, curves): a ten-colour qualitative
/// palette up to ten (cycling), hues evenly around the wheel for more.
pub fn distinct_color(i: usize, k: usize) -> Rgb {
    const P: [Rgb; 10] = [
        Rgb(228, 26, 28),
        Rgb(55, 126, 184),
        Rgb(77, 175, 74),
        Rgb(152, 78, 163),
        Rgb(255, 127, 0),
        Rgb(166, 86, 40),
        Rgb(247, 129, 191),
        Rgb(0, 160, 160),
        Rgb(200, 200, 0),
        Rgb(20, 20, 20),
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
    Rgb((r * 210.0) as u8, (g * 190.0) as u8, (b * 210.0) as u8)
}

/// One polyline to draw.
#[derive(Debug, Clone)]
pub struct Line {
    /// Points in projected metres.
    pub points: Vec<[f64; 2]>,
    /// Colour.
    pub color: Rgb,
    /// Stroke width in pixels.
    pub width: u32,
}

/// One dot to draw, optionally labelled.
#[derive(Debug, Clone)]
pub struct Marker {
    /// Position in projected metres.
    pub at: [f64; 2],
    /// Colour.
    pub color: Rgb,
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
    pub legend: Vec<(String, Rgb)>,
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
pub fn class_color(c: HighwayClass) -> Rgb {
    match c {
        HighwayClass::Motorway | HighwayClass::MotorwayLink => Rgb(200, 30, 60),
        HighwayClass::Trunk | HighwayClass::TrunkLink => Rgb(230, 90, 30),
        HighwayClass::Primary | HighwayClass::PrimaryLink => Rgb(235, 160, 20),
        HighwayClass::Secondary | HighwayClass::SecondaryLink => Rgb(160, 170, 20),
        HighwayClass::Tertiary | HighwayClass::TertiaryLink => Rgb(40, 150, 80),
        HighwayClass::Unclassified => Rgb(40, 130, 160),
        HighwayClass::Residential => Rgb(50, 90, 190),
        HighwayClass::LivingStreet => Rgb(140, 80, 190),
        HighwayClass::Service => Rgb(120, 120, 150),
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
pub const DROPPED: Rgb = Rgb(185, 185, 185);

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
    let mut legend: Vec<(String, Rgb)> = Vec::new();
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
