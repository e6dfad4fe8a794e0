//! `marvin report`: every experiment of the paper on the test city, in one command.

use clap::Args;
use marvin::report::{self, ReportConfig};
use std::path::PathBuf;

#[derive(Debug, Args)]
pub struct ReportArgs {
    /// Dataset folder (from `marvin dataset generate`); its test split is the test city.
    #[arg(long)]
    dataset: PathBuf,
    /// Folder of the shipped weights (`<method>.safetensors`; default: $MARVIN_MODELS, else
    /// models/ of marvin's project).
    #[arg(long)]
    models: Option<PathBuf>,
    /// Report folder: report.md, report.html, one JSON per experiment, the plots.
    #[arg(long)]
    out: PathBuf,
    /// Reduced suite (few episodes, small sizes, tiny report-trained variants) for CI.
    #[arg(long)]
    quick: bool,
    /// Master seed of every draw.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Worker threads for the parallel episodes (default: all cores).
    #[arg(long)]
    jobs: Option<usize>,
    /// Imitation epochs for ablation variants without shipped weights, trained into
    /// OUT/trained/ (default: 3 with --quick, else 0 = report them missing).
    #[arg(long)]
    train_epochs: Option<usize>,
    /// Folder of the city extracts (for the whole-city picture).
    #[arg(long, default_value = "networks")]
    networks: PathBuf,
    /// City of the whole-city picture (file stem in --networks).
    #[arg(long, default_value = "baltimore")]
    city: String,
    /// Segments of the whole-city region (default: 1000, 120 with --quick).
    #[arg(long)]
    city_segments: Option<usize>,
    /// Run only these experiments (comma-separated ids: table1, table3, agents, iterations,
    /// comm, accuracy, tsp, gini, runtime, city); the others keep their stored results.
    #[arg(long, value_delimiter = ',')]
    only: Vec<String>,
    /// What every experiment but Table 1 under the other two objectives is judged by: paper (the paper's protocol: sum of travel times, every
    /// vehicle working, balanced oracle tours), fleet-hours (sum, vehicles may stay home) or
    /// makespan (the last vehicle home, ties broken by the sum).
    #[arg(long, default_value = "paper")]
    objective: marvin::objective::Objective,
}

pub fn run(a: ReportArgs) -> anyhow::Result<()> {
    if let Some(j) = a.jobs {
        super::check_jobs(j)?;
        rayon::ThreadPoolBuilder::new()
            .num_threads(j)
            .build_global()
            .map_err(|e| anyhow::anyhow!("cannot set up {j} worker threads: {e}"))?;
    }
    let cfg = ReportConfig {
        dataset: a.dataset,
        models: marvin::project::models(a.models.as_deref()).path,
        out: a.out,
        quick: a.quick,
        seed: a.seed,
        train_epochs: a.train_epochs.unwrap_or(if a.quick { 3 } else { 0 }),
        networks: a.networks,
        city: a.city,
        city_segments: a.city_segments,
        only: a.only,
        objective: a.objective,
    };
    let bar = marvin::progress::bar(0, "{bar:30} {pos}/{len} experiments: {msg} ({elapsed})");
    let out = report::run(&cfg, &bar)?;
    bar.finish_and_clear();
    println!(
        "report written to {} and {} in {:.0} s (ran: {}; resumed: {})",
        out.markdown.display(),
        out.html.display(),
        out.seconds,
        if out.ran.is_empty() {
            "none".into()
        } else {
            out.ran.join(", ")
        },
        if out.resumed.is_empty() {
            "none".into()
        } else {
            out.resumed.join(", ")
        },
    );
    Ok(())
}
