//! Line charts, the one chart drawer of every picture with axes: the report's charts, the
//! training curves and a run's coverage over time.

use crate::error::Result;
use crate::viz::png::Area;
use plotters::coord::ranged1d::ValueFormatter;
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;
use std::path::Path;

/// One curve of a chart: label, points (non-finite y are skipped) and, if it matters, its
/// colour (else a distinct colour by position).
#[derive(Debug, Clone)]
pub struct Curve {
    /// Legend text.
    pub label: String,
    /// Points.
    pub points: Vec<(f64, f64)>,
    /// Colour; `None` picks one of the shared palette.
    pub color: Option<RGBColor>,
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
    pub fn colored(mut self, color: RGBColor) -> Curve {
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

    /// Writes the chart alone as a `width` × `height` PNG.
    pub fn write_png(&self, path: &Path, size: (u32, u32)) -> Result<()> {
        crate::viz::png::write(path, size, |root| self.draw(root))
    }

    /// Draws the chart into `root` (a whole picture or part of one).
    pub fn draw(&self, root: &Area<'_>) -> std::result::Result<(), String> {
        let e = |x: &dyn std::fmt::Display| x.to_string();
        root.fill(&WHITE).map_err(|x| e(&x))?;
        let Some((x0, x1, y0, y1)) = self.bounds() else {
            // Nothing to draw: an empty chart with its title says so better than an error.
            let text = format!("{}: no data", self.title);
            root.draw(&Text::new(text, (20, 20), ("sans-serif", 20)))
                .map_err(|x| e(&x))?;
            return Ok(());
        };
        let mut builder = ChartBuilder::on(root);
        builder
            .caption(&self.title, ("sans-serif", 20))
            .margin(15)
            .x_label_area_size(45)
            .y_label_area_size(75);
        if self.log_y {
            let lo = (y0 / 1.5).max(1e-9);
            let chart = builder
                .build_cartesian_2d(x0..x1, (lo..y1 * 1.5).log_scale())
                .map_err(|x| e(&x))?;
            self.body(chart)
        } else {
            let chart = builder
                .build_cartesian_2d(x0..x1, y0..y1)
                .map_err(|x| e(&x))?;
            self.body(chart)
        }
    }

    /// The largest x of any point, rounded: the number of categories of a dots-only chart.
    fn categories(&self) -> usize {
        let most = self
            .curves
            .iter()
            .flat_map(|c| c.points.iter().map(|p| p.0))
            .fold(0.0f64, f64::max);
        most.round() as usize
    }

    fn drawn(&self, y: f64) -> bool {
        y.is_finite() && (!self.log_y || y > 0.0)
    }

    /// The x range and the (padded, or fixed) y range of the drawable points; `None` if there
    /// are none.
    fn bounds(&self) -> Option<(f64, f64, f64, f64)> {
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

    /// Mesh, curves and legend: the same for linear and logarithmic charts, which plotters types
    /// differently.
    fn body<'a, Y>(
        &self,
        mut chart: ChartContext<'a, BitMapBackend<'a>, Cartesian2d<RangedCoordf64, Y>>,
    ) -> std::result::Result<(), String>
    where
        Y: Ranged<ValueType = f64> + ValueFormatter<f64>,
    {
        let e = |x: &dyn std::fmt::Display| x.to_string();
        let mut mesh = chart.configure_mesh();
        mesh.x_desc(self.xlabel.as_str())
            .y_desc(self.ylabel.as_str())
            .label_style(("sans-serif", 13));
        if self.dots_only {
            mesh.x_labels(self.categories() + 2)
                .x_label_formatter(&|x| format!("{x:.0}"));
        }
        mesh.draw().map_err(|x| e(&x))?;
        for (i, c) in self.curves.iter().enumerate() {
            let col = c
                .color
                .unwrap_or_else(|| crate::viz::map::distinct_color(i, self.curves.len()));
            let pts: Vec<(f64, f64)> = c
                .points
                .iter()
                .copied()
                .filter(|&(_, y)| self.drawn(y))
                .collect();
            if self.dots_only {
                chart
                    .draw_series(pts.iter().map(|&p| Circle::new(p, 6, col.filled())))
                    .map_err(|x| e(&x))?
                    .label(c.label.clone())
                    .legend(move |(x, y)| Circle::new((x + 10, y), 6, col.filled()));
                continue;
            }
            chart
                .draw_series(LineSeries::new(pts.iter().copied(), col.stroke_width(2)))
                .map_err(|x| e(&x))?
                .label(c.label.clone())
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], col.stroke_width(2))
                });
            if self.markers {
                chart
                    .draw_series(pts.iter().map(|&p| Circle::new(p, 4, col.filled())))
                    .map_err(|x| e(&x))?;
            }
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .label_font(("sans-serif", 13))
            .draw()
            .map_err(|x| e(&x))?;
        Ok(())
    }
}
