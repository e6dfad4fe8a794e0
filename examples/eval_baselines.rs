//! Draws a small dataset from the shipped extracts and evaluates the baselines on its test
//! graphs, every method on the same hidden pass counts and congestion: `marvin eval` in a few
//! lines.
//!
//! ```text
//! cargo run --release --example eval_baselines
//! ```

use indicatif::ProgressBar;
use marvin::dataset::{self, GenerateParams, Split};
use marvin::eval::{self, Setting};
use marvin::objective::Objective;
use marvin::policy::Method;
use marvin::traffic::EpisodeTraffic;

fn main() -> anyhow::Result<()> {
    // Graphs of 10–25 segments from the training cities, 20 test graphs from Baltimore.
    let params = GenerateParams {
        train_graphs: 50,
        test_graphs: 20,
        test_buckets: vec![25],
        seed: 1,
        ..GenerateParams::default()
    };
    let ds = dataset::generate(&params, &ProgressBar::hidden())?;

    // Two vehicles, the paper's pass counts (1–3) and the macroscopic traffic model.
    let setting = Setting {
        dataset: "in memory".into(),
        split: Split::Test,
        max_size: 25,
        agents: 2,
        methods: vec![Method::Oracle, Method::Greedy, Method::Replan],
        passes: "uniform:3".into(),
        traffic: EpisodeTraffic::Macro,
        episodes: None,
        seed: 0,
        objective: Objective::Paper,
    };
    let report = eval::run(&ds, &setting, &ProgressBar::hidden())?;
    print!("{}", report.markdown());
    Ok(())
}
