//! PNG curves of a training run: loss per decision, and validation cost and gap, each picture two
//! charts one above the other.

use super::Metrics;
use marvin_base::error::Result;
use marvin_graph::picture::{Chart, Curve, Painter, Rgb};
use std::path::Path;

const W: u32 = 900;
const H: u32 = 500;

/// Writes two charts one above the other into one PNG.
fn stacked(painter: &dyn Painter, path: &Path, top: &Chart, bottom: &Chart) -> Result<()> {
    painter.charts(path, (W, H), &[top, bottom])
}

fn points(rows: &[Metrics], y: impl Fn(&Metrics) -> Option<f64>) -> Vec<(f64, f64)> {
    rows.iter()
        .filter_map(|r| y(r).map(|v| (r.epoch as f64, v)))
        .collect()
}

fn chart(title: &str, ylabel: &str, curve: Curve) -> Chart {
    Chart::new(title, "epoch", ylabel, vec![curve])
}

/// Writes `loss.png` and `validation.png` into the run folder.
pub fn curves(painter: &dyn Painter, dir: &Path, rows: &[Metrics]) -> Result<()> {
    let loss = points(rows, |r| Some(r.per_decision));
    let cost = points(rows, |r| Some(r.train_cost_h));
    stacked(
        painter,
        &dir.join("loss.png"),
        &chart(
            "training loss",
            "per decision",
            Curve::new("loss / decision", loss).colored(Rgb(200, 40, 40)),
        ),
        &chart(
            "training rollouts",
            "cost (h)",
            Curve::new("mean fleet cost", cost).colored(Rgb(40, 90, 200)),
        ),
    )?;
    let val = points(rows, |r| r.val_cost_h);
    let gap = points(rows, |r| r.val_gap.map(|g| 100.0 * g));
    stacked(
        painter,
        &dir.join("validation.png"),
        &chart(
            "validation cost",
            "cost (h)",
            Curve::new("greedy decoding", val).colored(Rgb(40, 140, 60)),
        ),
        &chart(
            "validation gap to the oracle",
            "gap (%)",
            Curve::new("gap", gap).colored(Rgb(140, 60, 160)),
        ),
    )
}
