//! Subcommands of the `marvin` binary; each one is a thin layer over the library.

mod bench;
mod dataset;
mod eval;
mod graph;

use clap::{Parser, Subcommand};

/// Route a fleet of mapping vehicles across real cities (MARVIN, ICML 2020).
#[derive(Debug, Parser)]
#[command(name = "marvin", version, about)]
pub struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Road networks: OSM extracts to directed segment graphs.
    #[command(subcommand)]
    Graph(graph::GraphCmd),
    /// Datasets of small strongly connected city graphs: generate, inspect, draw, export.
    #[command(subcommand)]
    Dataset(dataset::DatasetCmd),
    /// Evaluate fleet methods on a dataset's graphs (paper Table 1).
    Eval(eval::EvalArgs),
    /// Measure the speed targets (import, ...).
    #[command(subcommand)]
    Bench(bench::BenchCmd),
}

/// Runs one parsed command line.
pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Graph(c) => graph::run(c),
        Command::Bench(c) => bench::run(c),
        Command::Dataset(c) => dataset::run(c),
        Command::Eval(a) => eval::run(a),
    }
}
