//! `marvin weights`: what a weights file holds, and averaging several.

use anyhow::Context;
use clap::{Args, Subcommand};
use marvin::names::name;
use std::collections::BTreeMap;
use std::path::PathBuf;

#[derive(Debug, Subcommand)]
pub enum WeightsCmd {
    /// Average the parameters of weights files of one network shape (e.g. a run's kept
    /// networks, OUT/validated/epoch-*.safetensors) into one file; evaluate it like any other
    /// with `marvin eval --weights`.
    Average(AverageArgs),
    /// What a weights file holds: its network (variant, width, value iterations, inputs,
    /// retire head, parameter count) and its provenance (mode, objective, epoch, validation
    /// cost, sources of an average). Reading it checks its checksum.
    Info(InfoArgs),
}

#[derive(Debug, Args)]
pub struct InfoArgs {
    /// The weights file.
    file: PathBuf,
    /// Print JSON instead of text.
    #[arg(long)]
    json: bool,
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
        WeightsCmd::Info(a) => info(a),
    }
}

fn info(a: InfoArgs) -> anyhow::Result<()> {
    let (model, meta) = marvin::model::load(&a.file)?;
    let c = &model.config;
    // The configuration is shown parsed; the raw JSON and the checksum add nothing here.
    let provenance: BTreeMap<&String, &String> = meta
        .iter()
        .filter(|(k, _)| {
            ![
                marvin::model::weights::CONFIG_KEY,
                marvin::model::weights::CHECKSUM_KEY,
            ]
            .contains(&k.as_str())
        })
        .collect();
    if a.json {
        let doc = serde_json::json!({
            "file": a.file.display().to_string(),
            "config": c,
            "parameters": model.parameter_count(),
            "metadata": provenance,
        });
        println!("{}", serde_json::to_string_pretty(&doc)?);
        return Ok(());
    }
    println!("{}", a.file.display());
    println!(
        "  network: {}, communication {}, width {}, {} channels, K = {}, inputs {}{}; {} parameters",
        name(&c.variant),
        name(&c.comm),
        c.hidden,
        c.channels,
        c.iterations,
        name(&c.inputs),
        if c.retire { ", retire head" } else { "" },
        model.parameter_count()
    );
    for (k, v) in provenance {
        println!("  {k}: {v}");
    }
    Ok(())
}

fn average(a: AverageArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        !a.out.exists(),
        "{} exists: name another --out (a weights file is never overwritten)",
        a.out.display()
    );
    let (model, extra) = marvin::model::average(&a.files)?;
    marvin::model::save(&model, &a.out, &extra)
        .with_context(|| format!("writing {}", a.out.display()))?;
    println!(
        "averaged {} networks into {}",
        a.files.len(),
        a.out.display()
    );
    Ok(())
}
