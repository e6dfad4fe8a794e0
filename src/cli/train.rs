//! `marvin train`: imitation or reinforcement training of the MARVIN network (docs/design.md §9).

use clap::Args;
use marvin::eval::EpisodeTraffic;
use marvin::model::{Comm, Inputs, ModelConfig, Variant};
use marvin::policy::Method;
use marvin::train::{self, bench, Mode, TrainConfig};
use std::path::PathBuf;

#[derive(Debug, Args)]
pub struct TrainArgs {
    /// il: imitate the oracle; rl: REINFORCE; dagger: imitate --expert on the network's own
    /// states.
    #[arg(long)]
    mode: Mode,
    /// DAgger's expert: replan (the re-planning solver) or the rollout planner with its
    /// effort (rollout, rollout:w=4:k=3:near=1:it=50; see `marvin eval --methods`).
    #[arg(long, default_value = "replan")]
    expert: Method,
    /// Dataset folder (from `marvin dataset generate`); the IL cache is written there.
    #[arg(long)]
    dataset: PathBuf,
    /// Run folder: checkpoints, best weights, metrics.csv, curves.
    #[arg(long)]
    out: PathBuf,
    /// Epochs (one epoch = one batch of graphs).
    #[arg(long, default_value_t = 5000)]
    epochs: usize,
    /// Graphs per batch.
    #[arg(long, default_value_t = 50)]
    batch: usize,
    /// Fleet size in training.
    #[arg(long, default_value_t = 2)]
    agents: usize,
    /// RL and DAgger: train on these fleet sizes (e.g. 1,2,5), one drawn per batch;
    /// validation stays at --agents.
    #[arg(long, value_delimiter = ',')]
    fleet_mix: Vec<usize>,
    /// RL and DAgger: the dataset of each --fleet-mix size, in the same order (e.g. small
    /// graphs for 1 and 2 vehicles, large ones for 5); default: --dataset for every size.
    /// Validation stays on --dataset.
    #[arg(long, value_delimiter = ',', requires = "fleet_mix")]
    mix_datasets: Vec<PathBuf>,
    /// Network variant: marvin, nolstm, gat or gvin.
    #[arg(long, default_value = "marvin")]
    variant: Variant,
    /// Communication module: att, mean, max or none.
    #[arg(long, default_value = "att")]
    comm: Comm,
    /// Value iterations K (1 to 100); with --init, the network runs this K whatever K the file
    /// was trained at (the iterations share their weights).
    #[arg(long, default_value_t = 5)]
    iterations: usize,
    /// Give the network a retire action (stay home while the rest of the fleet works); with
    /// --init from weights without one, the head is added and the rest copied.
    #[arg(long)]
    retire: bool,
    /// Observation columns (docs/design.md §6): home (the paper's ten plus where the vehicle's
    /// home is), paper (the ten alone: the paper's exact encoder, which the original weights
    /// fit) or fleet (home plus what the fleet has mapped and where another vehicle is nearer) or route (fleet
    /// plus the time from each segment back home and to the nearest other unmapped one) or plan
    /// (route plus the re-planning solver's plan for the vehicle, kept beside the network: its
    /// next target and its order). With --init from weights that read fewer columns, the network
    /// starts as their function (zero rows).
    #[arg(long, default_value = "home")]
    inputs: Inputs,
    /// Node width h: 16 (the paper), 32 or 64. With --init from a narrower network, the wider
    /// one starts as its function (new units that nothing old reads yet).
    #[arg(long, default_value_t = marvin::model::HIDDEN)]
    hidden: usize,
    /// Seed of everything (weights, batches, draws, sampling).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Continue the run in --out from its last checkpoint (an error if there is none).
    #[arg(long, conflicts_with = "overwrite")]
    resume: bool,
    /// Start over in an --out that already holds a run, deleting it (without this, such an
    /// --out is an error).
    #[arg(long)]
    overwrite: bool,
    /// Initial learning rate (Adam), above 0.
    #[arg(long, default_value_t = 1e-3)]
    lr: f64,
    /// Epochs between ×--lr-decay decays of the learning rate (at least 1).
    #[arg(long, default_value_t = 2000)]
    lr_decay_every: usize,
    /// Learning-rate decay factor, above 0 and at most 1 (1 = no decay).
    #[arg(long, default_value_t = 0.1)]
    lr_decay: f64,
    /// Gradient-norm clip, at least 0 (0 = none).
    #[arg(long, default_value_t = 1.0)]
    clip: f64,
    /// RL: advantage against the batch mean (docs/design.md §9), against the network's own greedy
    /// rollout on the same instance (self-critical), or against the mean of the other sampled
    /// rollouts of the same instance (`samples`: 5 rollouts per instance in each batch).
    #[arg(long, default_value = "batch")]
    baseline: marvin::train::Baseline,
    /// RL: weight of the policy's entropy in the loss (an exploration bonus; 0 = none).
    #[arg(long, default_value_t = 0.0)]
    entropy: f64,
    /// Epochs between validations (at least 1).
    #[arg(long, default_value_t = 100)]
    val_every: usize,
    /// Validation episodes (0 = no validation).
    #[arg(long, default_value_t = 50)]
    val_episodes: usize,
    /// Keep the weights of every validation point as OUT/validated/epoch-N.safetensors (to
    /// rank them afterwards with `marvin eval --weights` on the whole validation split).
    #[arg(long)]
    keep_validated: bool,
    /// Roll out and back-propagate this many episodes of a batch at a time, summing their
    /// gradients into one step: memory grows with it instead of --batch (RL advantages are
    /// normalised within each; with --baseline samples a multiple of 5).
    #[arg(long)]
    micro_batch: Option<usize>,
    /// Epochs between checkpoints (at least 1).
    #[arg(long, default_value_t = 50)]
    checkpoint_every: usize,
    /// Use only the first N training graphs (IL solves only these with the oracle).
    #[arg(long)]
    train_graphs: Option<usize>,
    /// Pass distribution of the draws.
    #[arg(long, default_value = "uniform:3")]
    passes: String,
    /// Traffic model of the draws: macro or none.
    #[arg(long, default_value = "macro")]
    traffic: EpisodeTraffic,
    /// Start from these weights (e.g. RL fine-tuning of IL weights).
    #[arg(long)]
    init: Option<PathBuf>,
    /// The objective: IL imitates its oracle, RL is rewarded by minus its cost, validation is judged by it: paper (the paper's protocol: sum of travel times, every
    /// vehicle working, balanced oracle tours), fleet-hours (sum, vehicles may stay home) or
    /// makespan (the last vehicle home, ties broken by the sum).
    #[arg(long, default_value = "paper")]
    objective: marvin::objective::Objective,
}

pub fn run(a: TrainArgs) -> anyhow::Result<()> {
    let cfg = TrainConfig {
        dataset_id: None,
        objective: a.objective,
        mode: a.mode,
        dataset: a.dataset,
        out: a.out,
        epochs: a.epochs,
        batch: a.batch,
        agents: a.agents,
        fleet_mix: a.fleet_mix,
        mix_datasets: a.mix_datasets,
        model: ModelConfig {
            variant: a.variant,
            comm: a.comm,
            iterations: a.iterations,
            seed: a.seed,
            retire: a.retire,
            inputs: a.inputs,
            hidden: a.hidden,
            ..ModelConfig::default()
        },
        seed: a.seed,
        lr: a.lr,
        lr_decay_every: a.lr_decay_every,
        lr_decay: a.lr_decay,
        clip: a.clip,
        val_every: a.val_every,
        val_episodes: a.val_episodes,
        checkpoint_every: a.checkpoint_every,
        train_graphs: a.train_graphs,
        passes: a.passes,
        traffic: a.traffic,
        init: a.init,
        baseline: a.baseline,
        entropy: a.entropy,
        keep_validated: a.keep_validated,
        micro_batch: a.micro_batch,
        expert: a.expert,
    };
    // Checked before the progress bar shows: a bad setting is one line, not a bar and a line.
    cfg.validate()?;
    let bar = marvin::progress::bar(
        cfg.epochs as u64,
        "{bar:30} {pos}/{len} epochs {elapsed} (eta {eta}) {msg}",
    );
    let launch = match (a.resume, a.overwrite) {
        (true, _) => train::Launch::Resume,
        (false, true) => train::Launch::Overwrite,
        (false, false) => train::Launch::Start,
    };
    let s = train::train(&cfg, launch, &bar, &marvin::viz::Plotters)?;
    bar.finish();
    println!(
        "trained {} epochs in {:.0} s; {}; weights in {}",
        s.epochs,
        s.seconds,
        s.best_val_cost_h
            .map_or("no validation".into(), |v| format!(
                "best validation cost {v:.3} h ({:+.1}%) (oracle {:.3} h)",
                (v / s.oracle_val_cost_h - 1.0) * 100.0,
                s.oracle_val_cost_h
            )),
        cfg.out.join("best.safetensors").display()
    );
    Ok(())
}

#[derive(Debug, Args)]
pub struct BenchModelArgs {
    /// Graph sizes for the inference timing, each from 2 to 10000 segments.
    #[arg(long, value_delimiter = ',', default_value = "25,100,1000")]
    sizes: Vec<usize>,
    /// Weights to time (default: a fresh network; the speed does not depend on the values).
    #[arg(long)]
    weights: Option<PathBuf>,
    /// Node width of the fresh network timed without --weights: 16, 32 or 64.
    #[arg(long, default_value_t = marvin::model::HIDDEN, conflicts_with = "weights")]
    hidden: usize,
    /// Decisions timed per size (at least).
    #[arg(long, default_value_t = 20)]
    decisions: usize,
    /// Training batches timed (batch of --batch graphs of --train-size segments, 2 agents).
    #[arg(long, default_value_t = 3)]
    train_batches: usize,
    /// Graphs per training batch, from 1 to 1000.
    #[arg(long, default_value_t = 50)]
    batch: usize,
    /// Segments per training graph, from 2 to 1000.
    #[arg(long, default_value_t = 20)]
    train_size: usize,
    /// Time training with this many episodes rolled out and back-propagated at a time (as
    /// `marvin train --micro-batch`; default: the whole batch).
    #[arg(long)]
    micro_batch: Option<usize>,
    /// Also time the candle path (slow at large n).
    #[arg(long)]
    candle: bool,
}

pub fn bench_model(a: BenchModelArgs) -> anyhow::Result<()> {
    let opts = bench::BenchOptions {
        sizes: a.sizes,
        decisions: a.decisions,
        candle: a.candle,
        train_batches: a.train_batches,
        batch: a.batch,
        train_size: a.train_size,
        micro_batch: a.micro_batch,
    };
    // Before the network is read or built: a bad size is one line, at once.
    opts.validate()?;
    let model = match &a.weights {
        Some(p) => marvin::model::load(p)?.0,
        None => marvin::model::Marvin::new(
            ModelConfig {
                hidden: a.hidden,
                ..ModelConfig::default()
            },
            candle_core::DType::F32,
            &candle_core::Device::Cpu,
        )?,
    };
    println!(
        "parameters: {} ({:.3} MB as f32)",
        model.parameter_count(),
        model.parameter_count() as f64 * 4e-6
    );
    let bar = marvin::progress::bar(0, "{spinner} {msg} ({elapsed})");
    let r = bench::bench(&model, &opts, &bar)?;
    println!("| n | path | ms / decision | reset ms | peak memory so far (MB) |");
    println!("|---|---|---|---|---|");
    for t in &r.inference {
        println!(
            "| {} | {} | {:.3} | {:.1} | {} |",
            t.n,
            if t.fast { "hand-written f32" } else { "candle" },
            t.ms_per_decision,
            t.reset_ms,
            t.peak_rss_mb.map_or("n/a".into(), |m| format!("{m:.0}"))
        );
    }
    for t in &r.training {
        println!(
            "training ({:?}): {:.1} graphs/s ({} batches of {} graphs{}, n = {}, 2 agents, {:.2} s per batch)",
            t.mode,
            t.graphs_per_s(),
            t.batches,
            t.batch,
            opts.micro_batch
                .map_or(String::new(), |m| format!(" in micro-batches of {m}")),
            t.n,
            t.seconds_per_batch()
        );
    }
    Ok(())
}
