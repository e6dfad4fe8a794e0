//! PNG curves of a training run: loss per decision, and validation cost and gap.

use super::Metrics;
use crate::error::Result;
use plotters::prelude::*;
use std::path::Path;

const W: u32 = 900;
const H: u32 = 500;

fn png(
    path: &Path,
    draw: impl FnOnce(&crate::viz::png::Area<'_>) -> std::result::Result<(), String>,
) -> Result<()> {
    crate::viz::png::write(path, (W, H), draw)
}

/// One curve: label, colour and (x, y) points.
type Series<'a> = (&'a str, RGBColor, Vec<(f64, f64)>);

fn series(
    root: &DrawingArea<BitMapBackend<'_>, plotters::coord::Shift>,
    title: &str,
    ylabel: &str,
    lines: &[Series<'_>],
) -> std::result::Result<(), String> {
    let e = |x: &dyn std::fmt::Display| x.to_string();
    root.fill(&WHITE).map_err(|x| e(&x))?;
    let pts = lines.iter().flat_map(|l| l.2.iter());
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for &(x, y) in pts {
        if y.is_finite() {
            x0 = x0.min(x);
            x1 = x1.max(x);
            y0 = y0.min(y);
            y1 = y1.max(y);
        }
    }
    if x0 > x1 {
        return Ok(());
    }
    if x1 <= x0 {
        x1 = x0 + 1.0;
    }
    let pad = ((y1 - y0) * 0.05).max(1e-6);
    let mut chart = ChartBuilder::on(root)
        .caption(title, ("sans-serif", 20))
        .margin(15)
        .x_label_area_size(40)
        .y_label_area_size(70)
        .build_cartesian_2d(x0..x1, (y0 - pad)..(y1 + pad))
        .map_err(|x| e(&x))?;
    chart
        .configure_mesh()
        .x_desc("epoch")
        .y_desc(ylabel)
        .label_style(("sans-serif", 13))
        .draw()
        .map_err(|x| e(&x))?;
    for (name, color, data) in lines {
        let c = *color;
        chart
            .draw_series(LineSeries::new(data.iter().copied(), c.stroke_width(2)))
            .map_err(|x| e(&x))?
            .label(*name)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2)));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font(("sans-serif", 13))
        .draw()
        .map_err(|x| e(&x))?;
    Ok(())
}

/// Writes `loss.png` and `validation.png` into the run folder.
pub fn curves(dir: &Path, rows: &[Metrics]) -> Result<()> {
    let loss: Vec<(f64, f64)> = rows
        .iter()
        .map(|r| (r.epoch as f64, r.per_decision))
        .collect();
    let cost: Vec<(f64, f64)> = rows
        .iter()
        .map(|r| (r.epoch as f64, r.train_cost_h))
        .collect();
    png(&dir.join("loss.png"), |root| {
        let (a, b) = root.split_vertically(H / 2);
        series(
            &a,
            "training loss",
            "per decision",
            &[("loss / decision", RGBColor(200, 40, 40), loss)],
        )?;
        series(
            &b,
            "training rollouts",
            "cost (h)",
            &[("mean fleet cost", RGBColor(40, 90, 200), cost)],
        )
    })?;
    let val: Vec<(f64, f64)> = rows
        .iter()
        .filter_map(|r| r.val_cost_h.map(|v| (r.epoch as f64, v)))
        .collect();
    let gap: Vec<(f64, f64)> = rows
        .iter()
        .filter_map(|r| r.val_gap.map(|v| (r.epoch as f64, 100.0 * v)))
        .collect();
    png(&dir.join("validation.png"), |root| {
        let (a, b) = root.split_vertically(H / 2);
        series(
            &a,
            "validation cost",
            "cost (h)",
            &[("greedy decoding", RGBColor(40, 140, 60), val)],
        )?;
        series(
            &b,
            "validation gap to the oracle",
            "gap (%)",
            &[("gap", RGBColor(140, 60, 160), gap)],
        )
    })
}
