//! PNG curves of a training run: loss per decision, and validation cost and gap, each picture two
//! charts one above the other.

use super::Metrics;
use crate::error::Result;
use crate::viz::chart::{Chart, Curve};
use plotters::prelude::*;
use std::path::Path;

const W: u32 = 900;
const H: u32 = 500;

/// Writes two charts one above the other into one PNG.
fn stacked(path: &Path, top: &Chart, bottom: &Chart) -> Result<()> {
    crate::viz::png::write(path, (W, H), |root| {
        let (a, b) = root.split_vertically(H / 2);
        top.draw(&a)?;
        bottom.draw(&b)
    })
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
pub fn curves(dir: &Path, rows: &[Metrics]) -> Result<()> {
    let loss = points(rows, |r| Some(r.per_decision));
    let cost = points(rows, |r| Some(r.train_cost_h));
    stacked(
        &dir.join("loss.png"),
        &chart(
            "training loss",
            "per decision",
            Curve::new("loss / decision", loss).colored(RGBColor(200, 40, 40)),
        ),
        &chart(
            "training rollouts",
            "cost (h)",
            Curve::new("mean fleet cost", cost).colored(RGBColor(40, 90, 200)),
        ),
    )?;
    let val = points(rows, |r| r.val_cost_h);
    let gap = points(rows, |r| r.val_gap.map(|g| 100.0 * g));
    stacked(
        &dir.join("validation.png"),
        &chart(
            "validation cost",
            "cost (h)",
            Curve::new("greedy decoding", val).colored(RGBColor(40, 140, 60)),
        ),
        &chart(
            "validation gap to the oracle",
            "gap (%)",
            Curve::new("gap", gap).colored(RGBColor(140, 60, 160)),
        ),
    )
}
