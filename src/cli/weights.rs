//! `marvin weights`: operations on weights files.

use anyhow::Context;
use clap::{Args, Subcommand};
use std::path::PathBuf;

#[derive(Debug, Subcommand)]
pub enum WeightsCmd {
    /// Average the parameters of weights files of one network shape (e.g. a run's kept
    /// networks, OUT/validated/epoch-*.safetensors) into one file; evaluate it like any other
    /// with `marvin eval --weights`.
    Average(AverageArgs),
}

#[derive(Debug, Args)]
pub struct AverageArgs {
    /// The weights file to write (an error if it exists).
    #[arg(long)]
    out: PathBuf,
    /// The weights files to average, two or more.
    #[arg(required = true, num_args = 2..)]
    files: Vec<PathBuf>,
}

pub fn run(c: WeightsCmd) -> anyhow::Result<()> {
    match c {
        WeightsCmd::Average(a) => average(a),
    }
}

fn average(a: AverageArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        !a.out.exists(),
        "{} exists: name another --out (a weights file is never overwritten)",
        a.out.display()
    );
    let (model, extra) = marvin::model::average(&a.files)?;
    let extra: Vec<(&str, String)> = extra.iter().map(|(k, v)| (*k, v.clone())).collect();
    marvin::model::save(&model, &a.out, &extra)
        .with_context(|| format!("writing {}", a.out.display()))?;
    println!(
        "averaged {} networks into {}",
        a.files.len(),
        a.out.display()
    );
    Ok(())
}
