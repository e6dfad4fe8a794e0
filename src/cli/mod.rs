//! Subcommands of the `marvin` binary; each one is a thin layer over the library.

mod bench;
mod dataset;
mod eval;
mod graph;
mod report;
mod run;
mod scenario;
mod sumo;
mod sweep;
pub(crate) mod train;
mod weights;

use clap::{Parser, Subcommand};

/// Exit codes of `marvin`, the same for every command (README.md lists them too).
pub const EXIT_CODES: &str = "Exit codes: 0 done; 1 error (nothing was run, or the work failed: \
the message says which); 2 bad command line; 3 a run ended unfinished (status `incomplete` or \
`mapped`: segments unmapped or vehicles not back at the time limit; its result folder is \
written); 4 a run aborted part-way (its result folder says `aborted` and holds what was \
mapped).";

/// A command that finished its work but not its job: a run that ended `incomplete` or
/// `aborted`. Its result is written; the binary exits with `code` ([`EXIT_CODES`]).
#[derive(Debug, thiserror::Error)]
#[error("{message}")]
pub struct Unfinished {
    /// The process's exit code.
    pub code: i32,
    /// What ended unfinished, on one line.
    pub message: String,
}

/// Route a fleet of mapping vehicles across real cities (MARVIN, ICML 2020).
#[derive(Debug, Parser)]
#[command(name = "marvin", version, about, after_help = EXIT_CODES)]
pub struct Cli {
    #[command(subcommand)]
    command: Command,
    /// No progress on stderr (bars, progress lines, stage notes); errors and warnings still
    /// print.
    #[arg(long, global = true)]
    quiet: bool,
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
    /// Train the MARVIN network by imitation (il) or reinforcement (rl).
    Train(train::TrainArgs),
    /// SUMO co-simulation setup: create the Python venv, check versions and paths.
    #[command(subcommand)]
    Sumo(sumo::SumoCmd),
    /// Run scenario files (SUMO co-simulation or the macroscopic model) into result folders.
    Run(run::RunArgs),
    /// Plan a scenario's routes before anyone drives (pass counts known, expected traffic);
    /// drive the plan with `marvin run SCENARIO --follow PLAN_DIR`.
    Plan(run::PlanArgs),
    /// Scenario files: write a new one for an extract, a region and a fleet.
    #[command(subcommand)]
    Scenario(scenario::ScenarioCmd),
    /// Compare two result folders of a scenario (e.g. `--traffic macro` against `sumo`).
    Compare(run::CompareArgs),
    /// The paper's evaluation suite on the test city: report.md, report.html, JSON, plots.
    Report(report::ReportArgs),
    /// A sweep file's grid of eval, run or train cells, on this machine or a Ray cluster.
    Sweep(sweep::SweepArgs),
    /// Weights files: what one holds (network, provenance), and averaging several.
    #[command(subcommand)]
    Weights(weights::WeightsCmd),
    /// One attempt of one sweep cell (what `marvin sweep` runs in each cell's folder).
    #[command(hide = true)]
    SweepCell(sweep::SweepCellArgs),
}

/// Refuses `--jobs 0`: no work would ever start.
fn check_jobs(jobs: usize) -> anyhow::Result<()> {
    if jobs == 0 {
        anyhow::bail!("--jobs must be at least 1");
    }
    Ok(())
}

/// Runs one parsed command line.
pub fn run(cli: Cli) -> anyhow::Result<()> {
    marvin::progress::set_quiet(cli.quiet);
    match cli.command {
        Command::Graph(c) => graph::run(c),
        Command::Bench(c) => bench::run(c),
        Command::Dataset(c) => dataset::run(c),
        Command::Eval(a) => eval::run(a),
        Command::Train(a) => train::run(a),
        Command::Sumo(c) => sumo::run(c),
        Command::Run(a) => run::run(a),
        Command::Plan(a) => run::plan(a),
        Command::Report(a) => report::run(a),
        Command::Compare(a) => run::compare(a),
        Command::Scenario(c) => scenario::run(c),
        Command::Sweep(a) => sweep::run(a),
        Command::Weights(c) => weights::run(c),
        Command::SweepCell(a) => sweep::cell(a),
    }
}
