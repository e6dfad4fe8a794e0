//! `marvin eval`: the rows of the paper's Table 1 on a dataset's graphs.

use anyhow::Context;
use clap::Args;
use marvin::dataset::{self, Split};
use marvin::env::passes::PassDist;
use marvin::eval::{self, EpisodeTraffic, Setting};
use marvin::fsutil::write_atomic;
use marvin::policy::{Method, Network};
use std::path::PathBuf;

#[derive(Debug, Args)]
pub struct EvalArgs {
    /// Dataset folder (from `marvin dataset generate`).
    #[arg(long)]
    dataset: PathBuf,
    /// Split to evaluate on: train, val or test.
    #[arg(long, default_value = "test")]
    split: Split,
    /// Size bucket: test graphs of the bucket with this bound (25, 50, 100).
    #[arg(long, default_value_t = 25)]
    max_size: usize,
    /// Fleet size.
    #[arg(long, default_value_t = 2)]
    agents: usize,
    /// Methods, comma-separated: oracle, random, greedy, replan, replan-rounds (the paper's LKH3
    /// baseline: a new plan only when the last is driven), replan-expected, rollout (its
    /// effort in the name: rollout:w=16:k=4:near=2:it=300; prior=K adds MARVIN RL's K best
    /// targets to its candidates), marvin-il, marvin-rl, marvin-plan
    /// (MARVIN reading the re-planner's plan), gvin, gat (weights from
    /// models/<objective>/<name>.safetensors, else models/<name>.safetensors), marvin (weights
    /// from --weights); a learned method with :window=N (marvin-rl:window=64) reads N segments
    /// around the deciding vehicle and the re-planner's fleet plan drives the rest
    /// (docs/design.md §8).
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "oracle,random,greedy,replan"
    )]
    methods: Vec<Method>,
    /// Pass distribution: uniform:K, tgauss[:MEAN:SD:MAX], 2or4, only:K, exp:MEAN.
    #[arg(long, default_value = "uniform:3")]
    passes: String,
    /// Traffic model for the hidden congestion: macro or none.
    #[arg(long, default_value = "macro")]
    traffic: EpisodeTraffic,
    /// Episodes (default: one per graph of the bucket); fewer are spread evenly over the graphs.
    #[arg(long)]
    episodes: Option<usize>,
    /// Seed of the hidden draws and of the randomised methods.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Also write the report as JSON.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Also write the table as Markdown.
    #[arg(long)]
    markdown: Option<PathBuf>,
    /// Weights file for the method `marvin` (added to the methods if absent); a training
    /// checkpoint (a run's checkpoint.safetensors) evaluates as the network it holds.
    #[arg(long)]
    weights: Option<PathBuf>,
    /// Value iterations K of the learned methods (default: as trained).
    #[arg(long)]
    iterations: Option<usize>,
    /// Learned methods drive the best of N sampled rollouts instead of greedy decoding.
    #[arg(long, default_value_t = 0)]
    sample: usize,
    /// What the fleet is judged by: paper (the paper's protocol: sum of travel times, every
    /// vehicle working, balanced oracle tours), fleet-hours (sum, vehicles may stay home) or
    /// makespan (the last vehicle home, ties broken by the sum).
    #[arg(long, default_value = "paper")]
    objective: marvin::objective::Objective,
    /// Folder of the default weights of the learned methods (default: $MARVIN_MODELS, else
    /// models/ of marvin's project).
    #[arg(long)]
    models: Option<PathBuf>,
}

pub fn run(mut a: EvalArgs) -> anyhow::Result<()> {
    let given = Method::Learned(Network::Marvin);
    if a.weights.is_some() && !a.methods.contains(&given) {
        a.methods.push(given);
    }
    // Cheap checks first: a typo should not cost a dataset load.
    a.passes.parse::<PassDist>()?;
    if a.agents == 0 {
        anyhow::bail!("--agents must be at least 1");
    }
    let models = marvin::project::models(a.models.as_deref());
    let learned = marvin::model::Learned::load(
        &a.methods,
        a.weights.as_deref(),
        (&models, a.objective),
        a.iterations,
        a.sample,
    )?;
    let mut mismatched: Vec<_> = learned
        .trained
        .iter()
        .filter(|(_, &o)| o != a.objective)
        .collect();
    mismatched.sort();
    for (name, trained) in mismatched {
        eprintln!(
            "note: the {name} weights were trained for the {trained} objective; evaluated here under {}",
            a.objective
        );
    }
    let ds = dataset::read(&a.dataset)?;
    let setting = Setting {
        dataset: a.dataset.display().to_string(),
        split: a.split,
        max_size: a.max_size,
        agents: a.agents,
        methods: a.methods,
        passes: a.passes,
        traffic: a.traffic,
        episodes: a.episodes,
        seed: a.seed,
        objective: a.objective,
    };
    let bar = marvin::progress::bar(0, "{bar:40} {pos}/{len} episodes, {elapsed} (eta {eta})");
    let factory = |method: &Method, seed: u64| method.build(seed, &learned);
    let report = eval::run_with(&ds, &setting, &factory, &bar)?;
    bar.finish_and_clear();
    let md = report.markdown();
    print!("{md}");
    if let Some(p) = &a.json {
        let bytes = serde_json::to_vec_pretty(&report)?;
        write_atomic(p, &bytes).with_context(|| format!("writing {}", p.display()))?;
    }
    if let Some(p) = &a.markdown {
        write_atomic(p, md.as_bytes()).with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(())
}
