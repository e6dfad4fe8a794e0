//! Subcommands of the `marvin` binary; each one is a thin layer over the library.

mod bench;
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
    /// Measure the speed targets (import, ...).
    #[command(subcommand)]
    Bench(bench::BenchCmd),
}

/// Runs one parsed command line.
pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Graph(c) => graph::run(c),
        Command::Bench(c) => bench::run(c),
    }
}
