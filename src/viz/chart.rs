//! Line charts, the one chart drawer of every picture with axes: the report's charts, the
//! training curves and a run's coverage over time. What a chart shows is
//! [`marvin_graph::picture::Chart`]; this module draws it with plotters.

use crate::error::Result;
use crate::viz::map::rgb;
use crate::viz::png::Area;
use plotters::coord::ranged1d::ValueFormatter;
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;
use std::path::Path;

pub use marvin_graph::picture::{Chart, Curve};

/// Drawing a [`Chart`] with plotters.
pub trait Draw {
    /// Writes the chart alone as a `width` × `height` PNG.
    fn write_png(&self, path: &Path, size: (u32, u32)) -> Result<()>;

    /// Draws the chart into `root` (a whole picture or part of one).
    fn draw(&self, root: &Area<'_>) -> std::result::Result<(), String>;
}

impl Draw for Chart {
    fn write_png(&self, path: &Path, size: (u32, u32)) -> Result<()> {
        crate::viz::png::write(path, size, |root| self.draw(root))
    }

    fn draw(&self, root: &Area<'_>) -> std::result::Result<(), String> {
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
            body(self, chart)
        } else {
            let chart = builder
                .build_cartesian_2d(x0..x1, y0..y1)
                .map_err(|x| e(&x))?;
            body(self, chart)
        }
    }
}

/// Mesh, curves and legend: the same for linear and logarithmic charts, which plotters types
/// differently.
fn body<'a, Y>(
    c: &Chart,
    mut chart: ChartContext<'a, BitMapBackend<'a>, Cartesian2d<RangedCoordf64, Y>>,
) -> std::result::Result<(), String>
where
    Y: Ranged<ValueType = f64> + ValueFormatter<f64>,
{
    let e = |x: &dyn std::fmt::Display| x.to_string();
    let mut mesh = chart.configure_mesh();
    mesh.x_desc(c.xlabel.as_str())
        .y_desc(c.ylabel.as_str())
        .label_style(("sans-serif", 13));
    if c.dots_only {
        mesh.x_labels(c.categories() + 2)
            .x_label_formatter(&|x| format!("{x:.0}"));
    }
    mesh.draw().map_err(|x| e(&x))?;
    for (i, curve) in c.curves.iter().enumerate() {
        let col = rgb(curve
            .color
            .unwrap_or_else(|| crate::viz::map::distinct_color(i, c.curves.len())));
        let pts: Vec<(f64, f64)> = curve
            .points
            .iter()
            .copied()
            .filter(|&(_, y)| c.drawn(y))
            .collect();
        if c.dots_only {
            chart
                .draw_series(pts.iter().map(|&p| Circle::new(p, 6, col.filled())))
                .map_err(|x| e(&x))?
                .label(curve.label.clone())
                .legend(move |(x, y)| Circle::new((x + 10, y), 6, col.filled()));
            continue;
        }
        chart
            .draw_series(LineSeries::new(pts.iter().copied(), col.stroke_width(2)))
            .map_err(|x| e(&x))?
            .label(curve.label.clone())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], col.stroke_width(2)));
        if c.markers {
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
