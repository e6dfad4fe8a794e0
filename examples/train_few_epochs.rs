//! Trains the MARVIN network for a few epochs of reinforcement on a small dataset and prints
//! its validation cost beside the oracle's: `marvin train --mode rl` in a few lines. Real runs
//! train for thousands of epochs (models/README.md).
//!
//! ```text
//! cargo run --release --example train_few_epochs
//! ```

use indicatif::ProgressBar;
use marvin::dataset::{self, GenerateParams};
use marvin::train::{self, Launch, Mode, TrainConfig};

fn main() -> anyhow::Result<()> {
    let work = std::env::temp_dir().join("marvin-example-train");
    let data = work.join("dataset");
    let params = GenerateParams {
        train_graphs: 40,
        test_graphs: 5,
        test_buckets: vec![25],
        seed: 2,
        ..GenerateParams::default()
    };
    // A dataset is a folder of split files and a manifest; training reads it from there.
    dataset::write(&data, &dataset::generate(&params, &ProgressBar::hidden())?)?;

    let cfg = TrainConfig {
        mode: Mode::Rl,
        dataset: data,
        out: work.join("run"),
        epochs: 6,
        batch: 4,
        val_every: 3,
        val_episodes: 8,
        ..TrainConfig::default()
    };
    // Start over on every run of the example (the folder is the example's own).
    let s = train::train(
        &cfg,
        Launch::Overwrite,
        &ProgressBar::hidden(),
        &marvin::viz::Plotters,
    )?;
    println!(
        "{} epochs in {:.1} s: validation {:.3} h (oracle {:.3} h); weights in {}",
        s.epochs,
        s.seconds,
        s.best_val_cost_h.unwrap_or(f64::NAN),
        s.oracle_val_cost_h,
        cfg.out.join("best.safetensors").display()
    );
    Ok(())
}
