//! Training of docs/design.md §9: imitation of the oracle (teacher forcing, cross-entropy of the
//! oracle's next target summed over the rollout, averaged over the batch) and REINFORCE (reward = −total
//! cost normalised across the mini-batch, gradients through the messages, gradient-norm
//! clipping); and DAgger, imitation of the re-planning solver on the network's own states.
//! Adam, lr decayed ×0.1 every 2000 epochs by default.
//!
//! An epoch is one batch of `batch` training graphs, as in the paper. The graphs of epoch e and
//! every random choice in it come from generators seeded by (seed, e), so a run resumed from a
//! checkpoint (parameters, Adam moments, epoch) continues exactly as if it had not stopped.
//!
//! Files in the run folder: `checkpoint.safetensors` (parameters, Adam state, epoch, configs in
//! the metadata), `last.safetensors` and `best.safetensors` (weights, best validation cost),
//! `metrics.csv`, `loss.png`, `validation.png`, `train.json` (the configuration).

pub mod adam;
pub mod bench;
pub mod cache;
mod plot;
pub mod rollout;

use crate::model::weights::{CHECKPOINT_ADAM, CHECKPOINT_KIND, CHECKPOINT_PARAM};
use crate::model::{
    self, choice_bias, log_softmax_last, model_err, softmax_last, GraphInput, Marvin, MarvinPolicy,
    ModelConfig, PolicyOptions, CHANNELS,
};
use adam::Adam;
use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Tensor};
use indicatif::ProgressBar;
use marvin_base::error::{Error, Result};
use marvin_base::fsutil::write_atomic;
use marvin_core::env::graph::EnvGraph;
use marvin_core::env::passes::PassDist;
use marvin_core::env::EpisodeSetup;
use marvin_core::eval::{self, EpisodeTraffic, Setting};
use marvin_core::objective::Objective;
use marvin_core::policy::{Method, Network, Policy};
use marvin_graph::dataset::{self, Dataset, GraphRecord, Split};
use marvin_graph::picture::Painter;
use rand::seq::index::sample;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rollout::{rollout, Ask, Slot, Teacher, RETIRE};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Imitation or reinforcement.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    /// Imitation of the oracle.
    Il,
    /// REINFORCE.
    Rl,
    /// Imitation of an expert on the network's own states (DAgger, Ross et al. 2011): the
    /// network drives greedily, and at every decision the expert ([`TrainConfig::expert`]),
    /// which knows only what the fleet knows, says what it would do. The re-planning solver
    /// keeps its plan while the network follows it and plans afresh from wherever the network
    /// went otherwise; the rollout planner scores its candidate moves afresh at every
    /// decision. Unlike the oracle's next target, that label does not depend on the hidden
    /// pass counts.
    Dagger,
}

/// What REINFORCE's advantage is measured against.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Baseline {
    /// The batch's mean cost (docs/design.md §9: reward normalised across the mini-batch).
    #[default]
    Batch,
    /// The cost of the current network's greedy rollout on the same instance (self-critical
    /// REINFORCE), then normalised across the mini-batch: graphs of a batch differ in size,
    /// so against the batch mean the advantage mostly says "small graph", not "good route".
    Greedy,
    /// Several sampled rollouts of each instance ([`SAMPLE_GROUP`] per graph and draw, so a
    /// batch holds batch / SAMPLE_GROUP instances); each rollout's baseline is the mean cost of
    /// the others of its group (Kool et al.'s "buy 4 REINFORCE samples, get a baseline for
    /// free"): no extra greedy rollouts, and the instance's difficulty cancels out exactly.
    Samples,
}

marvin_base::from_str_by_name!(Mode, Baseline);

/// Rollouts per instance with [`Baseline::Samples`].
pub const SAMPLE_GROUP: usize = 5;

/// Everything that defines a training run; stored in `train.json` and in every checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    /// IL or RL.
    pub mode: Mode,
    /// Dataset folder.
    pub dataset: PathBuf,
    /// Run folder.
    pub out: PathBuf,
    /// Epochs (batches) in total.
    pub epochs: usize,
    /// Graphs per batch.
    pub batch: usize,
    /// Fleet size (of validation, and of training unless `fleet_mix` is set).
    pub agents: usize,
    /// RL and DAgger: fleet sizes to train on, one drawn uniformly for each epoch's batch (the
    /// policy then learns the communication of fleets other than `agents`'); empty (runs made
    /// before it existed) trains on `agents` alone. Validation stays at `agents`, so the
    /// checkpoint choice is comparable with runs that have no mix.
    #[serde(default)]
    pub fleet_mix: Vec<usize>,
    /// The dataset of each `fleet_mix` size, in the same order (so that, say, 5 vehicles train
    /// on large graphs while 1 and 2 train on small ones); empty: every size trains on
    /// `dataset`. Validation stays on `dataset`.
    #[serde(default)]
    pub mix_datasets: Vec<PathBuf>,
    /// The network.
    pub model: ModelConfig,
    /// Master seed (weights, batches, draws, sampling).
    pub seed: u64,
    /// Initial learning rate.
    pub lr: f64,
    /// Epochs between learning-rate decays.
    pub lr_decay_every: usize,
    /// Decay factor.
    pub lr_decay: f64,
    /// Gradient-norm clip (0 = none).
    pub clip: f64,
    /// Epochs between validations.
    pub val_every: usize,
    /// Validation episodes.
    pub val_episodes: usize,
    /// Epochs between checkpoints.
    pub checkpoint_every: usize,
    /// Use only the first N training graphs (the IL cache solves only these).
    pub train_graphs: Option<usize>,
    /// Pass distribution of the training and validation draws.
    pub passes: String,
    /// Traffic model of the draws.
    pub traffic: EpisodeTraffic,
    /// Start from these weights instead of a fresh initialisation.
    pub init: Option<PathBuf>,
    /// RL baseline.
    #[serde(default)]
    pub baseline: Baseline,
    /// The objective: IL imitates its oracle, RL's reward is minus its cost, validation is
    /// judged by it (runs made before objectives existed were `fleet-hours`).
    #[serde(default = "legacy_objective")]
    pub objective: Objective,
    /// RL: weight β of the policy's entropy in the loss (loss − β · mean entropy per
    /// episode, in nats summed over its decisions), which keeps the sampled rollouts exploring;
    /// 0 (runs made before it existed) leaves REINFORCE as it was.
    #[serde(default)]
    pub entropy: f64,
    /// Keep the weights of every validation point as `VALIDATED_DIR/epoch-N.safetensors`, so the
    /// run's networks can be ranked afterwards on more episodes than training validates on
    /// (`best.safetensors` is chosen on `val_episodes` alone).
    #[serde(default)]
    pub keep_validated: bool,
    /// Episodes rolled out and back-propagated at a time within a batch; their gradients are
    /// summed into the batch's one optimiser step, so that memory holds one micro-batch's
    /// graph instead of the whole batch's (RL on 100-segment graphs with 5 vehicles needs
    /// about 0.6 GB per episode). RL's advantages are normalised within each micro-batch.
    /// `None` (runs made before it existed) rolls the whole batch out at once.
    #[serde(default)]
    pub micro_batch: Option<usize>,
    /// Identity of the dataset the run trains on ([`dataset::identity`]); set by [`train`],
    /// `None` in runs made before datasets had one.
    #[serde(default)]
    pub dataset_id: Option<String>,
    /// DAgger: who labels the network's states, as a method name: `replan` (runs made before
    /// it existed) or the rollout planner with its effort (`rollout`, `rollout:w=4:it=50`).
    #[serde(default = "default_expert")]
    pub expert: Method,
}

fn default_expert() -> Method {
    Method::Replan
}

/// The DAgger expert of one episode, from [`TrainConfig::expert`].
fn expert_teacher(expert: &Method, seed: u64) -> Result<Teacher> {
    match expert {
        Method::Replan => Ok(Teacher::Replan { seed }),
        Method::Rollout { options, .. } if options.prior > 0 => Err(Error::Invalid(format!(
            "--expert {expert}: DAgger's expert plans without a learned prior (the network it \
             trains would be its own teacher); drop prior="
        ))),
        Method::Rollout { options, .. } => Ok(Teacher::Rollout {
            opts: options.clone(),
            seed,
        }),
        _ => Err(Error::Invalid(format!(
            "--expert {expert}: DAgger's expert is replan or a rollout planner (rollout, \
             rollout:w=4:k=3:near=1:it=50)"
        ))),
    }
}

fn legacy_objective() -> Objective {
    Objective::FleetHours
}

/// How [`train`] treats what the run folder already holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Launch {
    /// A new run; a folder that already holds one is an error.
    Start,
    /// A new run; an earlier run in the folder is deleted first.
    Overwrite,
    /// Continue from the folder's checkpoint; no checkpoint is an error.
    Resume,
    /// Continue from the checkpoint if there is one, else start (the report's own training).
    ResumeOrStart,
}

/// Folder of a run's validated networks ([`TrainConfig::keep_validated`]).
pub const VALIDATED_DIR: &str = "validated";

/// Files a run writes into its folder.
pub const RUN_FILES: [&str; 7] = [
    "checkpoint.safetensors",
    "best.safetensors",
    "last.safetensors",
    "metrics.csv",
    "loss.png",
    "validation.png",
    "train.json",
];

/// A training run's folder: [`RUN_FILES`] and the validated networks.
pub const FOLDER: marvin_base::fsutil::FolderKind = marvin_base::fsutil::FolderKind {
    what: "a training run",
    markers: &["train.json", "checkpoint.safetensors"],
    entries: &FOLDER_ENTRIES,
};

/// [`RUN_FILES`] and [`VALIDATED_DIR`]: what a run folder may hold, derived so the two lists
/// cannot drift apart.
const FOLDER_ENTRIES: [&str; RUN_FILES.len() + 1] = {
    let mut out = [VALIDATED_DIR; RUN_FILES.len() + 1];
    let mut i = 0;
    while i < RUN_FILES.len() {
        out[i] = RUN_FILES[i];
        i += 1;
    }
    out
};

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            mode: Mode::Il,
            dataset: PathBuf::new(),
            out: PathBuf::new(),
            epochs: 5000,
            batch: 50,
            agents: 2,
            fleet_mix: Vec::new(),
            mix_datasets: Vec::new(),
            model: ModelConfig::default(),
            seed: 0,
            lr: 1e-3,
            lr_decay_every: 2000,
            lr_decay: 0.1,
            clip: 1.0,
            val_every: 100,
            val_episodes: 50,
            checkpoint_every: 50,
            train_graphs: None,
            passes: "uniform:3".into(),
            traffic: EpisodeTraffic::Macro,
            init: None,
            entropy: 0.0,
            keep_validated: false,
            micro_batch: None,
            baseline: Baseline::default(),
            objective: Objective::default(),
            dataset_id: None,
            expert: default_expert(),
        }
    }
}

impl TrainConfig {
    /// Refuses settings no run can train with, each error naming the option and the range it
    /// takes; [`train`] calls it before it reads or writes anything. The groups are checked in
    /// this order, so with several bad settings the first group's error is the one reported.
    pub fn validate(&self) -> Result<()> {
        self.check_counts()?;
        self.check_optimiser()?;
        self.check_network()?;
        self.check_micro_batch()?;
        self.check_fleets()?;
        self.check_expert()?;
        self.passes.parse::<PassDist>()?;
        Ok(())
    }

    /// Counts of epochs, graphs, vehicles and intervals: each must be at least 1.
    fn check_counts(&self) -> Result<()> {
        let at_least_one = [
            ("--epochs", self.epochs),
            ("--batch", self.batch),
            ("--agents", self.agents),
            ("--lr-decay-every", self.lr_decay_every),
            ("--val-every", self.val_every),
            ("--checkpoint-every", self.checkpoint_every),
        ];
        for (option, value) in at_least_one {
            if value == 0 {
                return Err(Error::Invalid(format!("{option} 0: must be at least 1")));
            }
        }
        if let Some(0) = self.train_graphs {
            return Err(Error::Invalid(
                "--train-graphs 0: must be at least 1 (leave it out to train on every graph)"
                    .into(),
            ));
        }
        if self.fleet_mix.contains(&0) {
            return Err(Error::Invalid(
                "--fleet-mix: every size must be at least 1 vehicle".into(),
            ));
        }
        Ok(())
    }

    /// The optimiser's rates and weights.
    fn check_optimiser(&self) -> Result<()> {
        // Adam's step is lr times a ratio of moments: a negative rate climbs the loss, zero
        // trains nothing, and NaN or infinity turns every weight into NaN.
        if !(self.lr.is_finite() && self.lr > 0.0) {
            return Err(Error::Invalid(format!(
                "--lr {}: must be a finite number above 0 (e.g. 1e-3)",
                self.lr
            )));
        }
        if !(self.lr_decay.is_finite() && self.lr_decay > 0.0 && self.lr_decay <= 1.0) {
            return Err(Error::Invalid(format!(
                "--lr-decay {}: must be above 0 and at most 1 (1 keeps the learning rate)",
                self.lr_decay
            )));
        }
        if !(self.clip.is_finite() && self.clip >= 0.0) {
            return Err(Error::Invalid(format!(
                "--clip {}: must be a finite number of at least 0 (0 = no clipping)",
                self.clip
            )));
        }
        if !(self.entropy.is_finite() && self.entropy >= 0.0) {
            return Err(Error::Invalid(format!(
                "--entropy {}: must be a finite number of at least 0",
                self.entropy
            )));
        }
        Ok(())
    }

    /// The network's shape: a width and an iteration count the model is built for.
    fn check_network(&self) -> Result<()> {
        if !model::WIDTHS.contains(&self.model.hidden) {
            return Err(Error::Invalid(format!(
                "--hidden {}: must be one of {}",
                self.model.hidden,
                model::WIDTHS.map(|w| w.to_string()).join(", ")
            )));
        }
        if !(1..=model::MAX_ITERATIONS).contains(&self.model.iterations) {
            return Err(Error::Invalid(format!(
                "--iterations {}: must be from 1 to {}",
                self.model.iterations,
                model::MAX_ITERATIONS
            )));
        }
        Ok(())
    }

    /// The micro-batch: at least 1, and under the samples baseline whole groups of an
    /// instance's rollouts.
    fn check_micro_batch(&self) -> Result<()> {
        let Some(m) = self.micro_batch else {
            return Ok(());
        };
        let samples = self.mode == Mode::Rl && self.baseline == Baseline::Samples;
        if m == 0 || (samples && m % SAMPLE_GROUP != 0) {
            return Err(Error::Invalid(format!(
                "--micro-batch {m}: it must be at least 1{}",
                if samples {
                    format!(
                        ", and with --baseline samples a multiple of {SAMPLE_GROUP} (an \
                         instance's rollouts are each other's baseline, so they share a \
                         micro-batch)"
                    )
                } else {
                    String::new()
                }
            )));
        }
        Ok(())
    }

    /// The fleet mix: one dataset per size where datasets are named, and only where the mode
    /// can train on fleets of other sizes.
    fn check_fleets(&self) -> Result<()> {
        if !self.mix_datasets.is_empty() && self.mix_datasets.len() != self.fleet_mix.len() {
            return Err(Error::Invalid(format!(
                "--mix-datasets names {} datasets for {} --fleet-mix sizes: give one per size",
                self.mix_datasets.len(),
                self.fleet_mix.len()
            )));
        }
        if self.mode == Mode::Il && !self.fleet_mix.is_empty() {
            return Err(Error::Invalid(
                "--fleet-mix is for --mode rl and dagger: IL imitates oracle tours solved for \
                 --agents vehicles"
                    .into(),
            ));
        }
        Ok(())
    }

    /// The expert: one DAgger can run, and none for the other modes.
    fn check_expert(&self) -> Result<()> {
        if self.mode == Mode::Dagger {
            expert_teacher(&self.expert, 0)?;
        } else if self.expert != default_expert() {
            return Err(Error::Invalid(format!(
                "--expert {}: only --mode dagger has an expert",
                self.expert
            )));
        }
        Ok(())
    }
}

/// One row of `metrics.csv`.
#[derive(Debug, Clone, PartialEq)]
pub struct Metrics {
    /// Epochs completed.
    pub epoch: usize,
    /// Loss of the batch (IL: cross-entropy summed over the rollout, averaged over graphs).
    pub loss: f64,
    /// Mean loss per decision (IL) or mean log-probability of a decision (RL).
    pub per_decision: f64,
    /// Mean fleet cost of the batch's rollouts, hours.
    pub train_cost_h: f64,
    /// Learning rate used.
    pub lr: f64,
    /// Gradient norm before clipping.
    pub grad_norm: f64,
    /// Validation mean cost, hours (validation epochs only).
    pub val_cost_h: Option<f64>,
    /// Validation gap to the oracle.
    pub val_gap: Option<f64>,
    /// Training graphs per second of this epoch.
    pub graphs_per_s: f64,
}

/// The columns of a training run's `metrics.csv`, in order.
pub const CSV_HEADER: &str =
    "epoch,loss,per_decision,train_cost_h,lr,grad_norm,val_cost_h,val_gap,graphs_per_s";

impl Metrics {
    fn csv(&self) -> String {
        let opt = |x: Option<f64>| x.map_or(String::new(), |v| format!("{v:.6}"));
        format!(
            "{},{:.6},{:.6},{:.6},{:e},{:.6},{},{},{:.3}",
            self.epoch,
            self.loss,
            self.per_decision,
            self.train_cost_h,
            self.lr,
            self.grad_norm,
            opt(self.val_cost_h),
            opt(self.val_gap),
            self.graphs_per_s
        )
    }

    fn parse(line: &str) -> Option<Metrics> {
        let f: Vec<&str> = line.split(',').collect();
        if f.len() != 9 {
            return None;
        }
        let opt = |s: &str| {
            if s.is_empty() {
                Some(None)
            } else {
                s.parse().ok().map(Some)
            }
        };
        Some(Metrics {
            epoch: f[0].parse().ok()?,
            loss: f[1].parse().ok()?,
            per_decision: f[2].parse().ok()?,
            train_cost_h: f[3].parse().ok()?,
            lr: f[4].parse().ok()?,
            grad_norm: f[5].parse().ok()?,
            val_cost_h: opt(f[6])?,
            val_gap: opt(f[7])?,
            graphs_per_s: f[8].parse().ok()?,
        })
    }
}

/// What a finished (or stopped) run reports.
#[derive(Debug, Clone)]
pub struct Summary {
    /// Epochs completed.
    pub epochs: usize,
    /// Best validation cost, hours.
    pub best_val_cost_h: Option<f64>,
    /// Oracle's validation cost, hours.
    pub oracle_val_cost_h: f64,
    /// Every metrics row of the run.
    pub metrics: Vec<Metrics>,
    /// Wall-clock seconds of this invocation.
    pub seconds: f64,
}

/// SplitMix64 of (seed, a, b): independent seeds for every epoch and slot.
pub fn mix(seed: u64, a: u64, b: u64) -> u64 {
    marvin_base::seed::splitmix64(
        seed ^ a.wrapping_mul(marvin_base::seed::GOLDEN) ^ b.rotate_left(29),
    )
}

/// Learning rate after `epoch` completed epochs.
pub fn learning_rate(c: &TrainConfig, epoch: usize) -> f64 {
    let k = epoch.checked_div(c.lr_decay_every).unwrap_or(0);
    c.lr * c.lr_decay.powi(k as i32)
}

/// The training state a checkpoint holds.
#[derive(Debug, Clone)]
pub struct State {
    /// The network.
    pub model: Marvin,
    /// Adam moments.
    pub adam: Adam,
    /// Epochs completed.
    pub epoch: usize,
    /// Best validation cost so far.
    pub best_val: Option<f64>,
}

/// Writes a checkpoint atomically.
pub fn save_checkpoint(path: &Path, cfg: &TrainConfig, st: &State) -> Result<()> {
    let mut tensors = model::weights::model_tensors(&st.model, CHECKPOINT_PARAM);
    for (i, (name, _)) in st.model.named_vars().iter().enumerate() {
        tensors.push((format!("{CHECKPOINT_ADAM}m.{name}"), st.adam.m[i].clone()));
        tensors.push((format!("{CHECKPOINT_ADAM}v.{name}"), st.adam.v[i].clone()));
    }
    let cfg_json = serde_json::to_string(cfg).map_err(|e| Error::Model {
        message: e.to_string(),
    })?;
    // The run's provenance keys ride along, so that the checkpoint used as weights (`eval
    // --weights`, `weights info`) says how it was trained, as the run's weights files do.
    let mut extra = run_provenance(cfg);
    extra.extend([
        ("kind", CHECKPOINT_KIND.to_string()),
        ("train_config", cfg_json),
        ("epoch", st.epoch.to_string()),
        ("adam_step", st.adam.step.to_string()),
        (
            "best_val",
            st.best_val.map_or(String::new(), |v| format!("{v:e}")),
        ),
    ]);
    let meta = model::weights::base_meta(&st.model, &extra)?;
    write_atomic(path, &model::weights::to_bytes(tensors, meta)?)
}

/// Reads a checkpoint with its training configuration.
pub fn load_checkpoint(path: &Path) -> Result<(TrainConfig, State)> {
    let bytes = marvin_base::fsutil::read_input(path)?;
    let (tensors, meta) = model::weights::from_bytes(path, &bytes, DType::F32, &Device::Cpu)?;
    let bad = |m: String| Error::Dataset {
        path: path.to_path_buf(),
        message: m,
    };
    if meta.get("kind").map(String::as_str) != Some(CHECKPOINT_KIND) {
        return Err(bad("not a marvin training checkpoint".into()));
    }
    let cfg: TrainConfig = meta
        .get("train_config")
        .and_then(|s| serde_json::from_str(s).ok())
        .ok_or_else(|| bad("bad train_config".into()))?;
    let config = model::weights::config_from_meta(path, &meta)?;
    let model = Marvin::new(config, DType::F32, &Device::Cpu)?;
    model::weights::assign(path, &model, &tensors, CHECKPOINT_PARAM)?;
    let mut adam = Adam::new(&model)?;
    for (i, (name, _)) in model.named_vars().iter().enumerate() {
        for (moment, slot) in [("m.", &mut adam.m[i]), ("v.", &mut adam.v[i])] {
            *slot = tensors
                .get(&format!("{CHECKPOINT_ADAM}{moment}{name}"))
                .cloned()
                .ok_or_else(|| bad(format!("missing {CHECKPOINT_ADAM}{moment}{name}")))?;
        }
    }
    let num = |k: &str| -> Result<u64> {
        meta.get(k)
            .and_then(|s| s.parse().ok())
            .ok_or_else(|| bad(format!("bad {k}")))
    };
    adam.step = num("adam_step")?;
    let epoch = num("epoch")? as usize;
    let best_val = meta.get("best_val").and_then(|s| s.parse().ok());
    Ok((
        cfg,
        State {
            model,
            adam,
            epoch,
            best_val,
        },
    ))
}

/// Everything prepared once per run.
struct Prepared {
    graphs: Vec<EnvGraph>,
    inputs: Vec<GraphInput>,
    solved: Vec<cache::Solved>,
}

/// The result of one training batch.
#[derive(Debug, Clone)]
pub struct StepOutcome {
    /// Loss value.
    pub loss: f64,
    /// Per-decision loss (IL) or mean log-probability (RL).
    pub per_decision: f64,
    /// Mean fleet cost of the rollouts, hours.
    pub cost_h: f64,
    /// Gradient norm before clipping.
    pub grad_norm: f64,
}

/// What [`batch_rollout`] returns.
pub struct BatchOut {
    /// IL and DAgger: the summed cross-entropy per slot; RL: the summed log-probability per
    /// slot, (B,).
    pub acc: Tensor,
    /// The policy's entropy summed over each slot's decisions (B,), when asked for.
    pub entropy: Option<Tensor>,
    /// The episodes' results.
    pub results: Vec<marvin_core::env::EpisodeResult>,
    /// The decisions that count (DAgger: the labelled ones).
    pub decisions: usize,
}

/// Runs one batch of episodes through the network. IL: teacher-forced, sums the cross-entropy
/// per slot; RL: sampled, sums the log-probability per slot; DAgger: greedy, sums the
/// cross-entropy of the expert's labels per slot. With `entropy` it also sums the policy's
/// entropy over every decision of each slot (RL's entropy bonus).
pub fn batch_rollout(
    model: &Marvin,
    slots: &[Slot<'_>],
    inputs: &[&GraphInput],
    rng: &mut ChaCha8Rng,
    mode: Mode,
    entropy: bool,
) -> Result<BatchOut> {
    let dev = model.device().clone();
    let dt = model.dtype();
    let gb = model.batch(inputs)?;
    let s1 = model.prepare(&gb)?;
    let (b, n) = (gb.b, gb.n);
    let agents = slots.first().map_or(1, |s| s.setup.starts.len());
    let d = Dims {
        b,
        n,
        f: model.config.features(),
        // Logit columns: the padded nodes, then the retire action (column n) if the network has
        // one.
        w: model.choices(n),
        agents,
        retire: model.has_retire(),
    };
    let mut msgs = Tensor::zeros((b, agents, n, CHANNELS), dt, &dev).map_err(model_err)?;
    let mut sums = Sums {
        acc: Tensor::zeros(b, dt, &dev).map_err(model_err)?,
        ent: entropy
            .then(|| Tensor::zeros(b, dt, &dev))
            .transpose()
            .map_err(model_err)?,
    };
    let mut decisions = 0usize;
    let results = rollout(slots, d.retire, d.f, |asks: &[Ask]| {
        decisions += counted_decisions(asks, mode);
        let p = pack_asks(asks, inputs, d, mode);
        let xt = f32_tensor(p.x, &[b, n, d.f], dt, &dev)?;
        let own = f32_tensor(p.hot.clone(), &[b, agents], dt, &dev)?;
        let u = model.receive(&msgs, &own).map_err(model_err)?;
        let bias = choice_bias(&p.valid, b, d.w, dt, &dev)?;
        let out = model.forward(&gb, s1.as_ref(), &xt, &u, &bias, None)?;
        let logp = log_softmax_last(&out.logits).map_err(model_err)?;
        let (chosen, actions) = choose_actions(&out.logits, asks, &p.valid, d, mode, rng)?;
        sums.add_round(&logp, chosen, p.live, mode == Mode::Rl, dt, &dev)?;
        msgs = broadcast_messages(model, &msgs, &out.enc, p.hot, d, &dev)?;
        Ok(actions)
    })?;
    Ok(BatchOut {
        acc: sums.acc,
        entropy: sums.ent,
        results,
        decisions,
    })
}

/// The shapes of one [`batch_rollout`], the same in every decision round.
#[derive(Debug, Clone, Copy)]
struct Dims {
    /// Slots.
    b: usize,
    /// Padded nodes.
    n: usize,
    /// Observation columns the network reads.
    f: usize,
    /// Logit columns: the padded nodes, then the retire action if the network has one.
    w: usize,
    /// Agents per slot.
    agents: usize,
    /// The network has a retire action (column `n`).
    retire: bool,
}

/// The decisions of a round that count: DAgger learns only from the labelled ones.
fn counted_decisions(asks: &[Ask], mode: Mode) -> usize {
    match mode {
        Mode::Dagger => asks.iter().filter(|a| a.target.is_some()).count(),
        Mode::Il | Mode::Rl => asks.len(),
    }
}

/// One round's requests laid out as the network's batch: slot `a.idx` fills row `a.idx`, and
/// slots without a request this round stay padding.
struct Packed {
    /// Observations, (b, n, f).
    x: Vec<f32>,
    /// Selectable columns, (b, w).
    valid: Vec<bool>,
    /// One-hot of the deciding agent, (b, agents).
    hot: Vec<f32>,
    /// 1 where the slot's decision teaches, (b,).
    live: Vec<f32>,
}

/// Packs a round's requests into the batch's padded rows (see [`Packed`]).
fn pack_asks(asks: &[Ask], inputs: &[&GraphInput], d: Dims, mode: Mode) -> Packed {
    let Dims { b, n, f, w, .. } = d;
    let mut p = Packed {
        x: vec![0.0f32; b * n * f],
        valid: vec![false; b * w],
        hot: vec![0.0f32; b * d.agents],
        live: vec![0.0f32; b],
    };
    for a in asks {
        let m = inputs[a.idx].n;
        p.x[a.idx * n * f..a.idx * n * f + m * f].copy_from_slice(&a.obs);
        p.valid[a.idx * w..a.idx * w + m].copy_from_slice(&a.valid[..m]);
        if d.retire {
            p.valid[a.idx * w + n] = a.valid[m];
        }
        p.hot[a.idx * d.agents + a.agent] = 1.0;
        // An unlabelled DAgger decision drives but teaches nothing.
        p.live[a.idx] = if mode == Mode::Dagger && a.target.is_none() {
            0.0
        } else {
            1.0
        };
    }
    p
}

/// An f32 buffer as a tensor of the network's dtype.
fn f32_tensor(v: Vec<f32>, shape: &[usize], dt: DType, dev: &Device) -> Result<Tensor> {
    Tensor::from_vec(v, shape, dev)
        .and_then(|t| t.to_dtype(dt))
        .map_err(model_err)
}

/// Each request's answer and the logit column whose log-probability it learns from: RL
/// samples, DAgger drives greedily and learns the expert's label, IL follows the teacher.
/// Returns the column per slot (b,) and the action per request.
fn choose_actions(
    logits: &Tensor,
    asks: &[Ask],
    valid: &[bool],
    d: Dims,
    mode: Mode,
    rng: &mut ChaCha8Rng,
) -> Result<(Vec<u32>, Vec<usize>)> {
    let mut chosen = vec![0u32; d.b];
    let mut actions = Vec::with_capacity(asks.len());
    match mode {
        Mode::Rl => sample_choices(logits, asks, valid, d, rng, &mut chosen, &mut actions)?,
        Mode::Dagger => greedy_choices(logits, asks, valid, d, &mut chosen, &mut actions)?,
        Mode::Il => teacher_choices(asks, d, &mut chosen, &mut actions)?,
    }
    Ok((chosen, actions))
}

/// The action of logit column `col`.
fn column_action(col: usize, d: Dims) -> usize {
    if col == d.n {
        RETIRE
    } else {
        col
    }
}

/// The logit column of action `t`.
fn action_column(t: usize, d: Dims) -> usize {
    if t == RETIRE {
        d.n
    } else {
        t
    }
}

/// RL: samples each request's column from the policy over its selectable columns (one uniform
/// draw per request, in slot order, so the run stays reproducible).
fn sample_choices(
    logits: &Tensor,
    asks: &[Ask],
    valid: &[bool],
    d: Dims,
    rng: &mut ChaCha8Rng,
    chosen: &mut [u32],
    actions: &mut Vec<usize>,
) -> Result<()> {
    let w = d.w;
    let probs: Vec<Vec<f32>> = softmax_last(logits)
        .and_then(|p| p.to_dtype(DType::F32))
        .and_then(|p| p.to_vec2())
        .map_err(model_err)?;
    for a in asks {
        let row = &probs[a.idx];
        let total: f64 = (0..w)
            .filter(|&v| valid[a.idx * w + v])
            .map(|v| f64::from(row[v]))
            .sum();
        let mut r = rng.random::<f64>() * total;
        let mut pick = None;
        for v in (0..w).filter(|&v| valid[a.idx * w + v]) {
            pick = Some(v);
            r -= f64::from(row[v]);
            if r < 0.0 {
                break;
            }
        }
        let v = pick.ok_or_else(|| Error::Model {
            message: "no selectable segment".into(),
        })?;
        chosen[a.idx] = v as u32;
        actions.push(column_action(v, d));
    }
    Ok(())
}

/// DAgger: the network drives its best selectable column and learns the expert's label
/// (column 0, masked out by `live`, where there is none).
fn greedy_choices(
    logits: &Tensor,
    asks: &[Ask],
    valid: &[bool],
    d: Dims,
    chosen: &mut [u32],
    actions: &mut Vec<usize>,
) -> Result<()> {
    let w = d.w;
    let scores: Vec<Vec<f32>> = logits
        .to_dtype(DType::F32)
        .and_then(|l| l.to_vec2())
        .map_err(model_err)?;
    for a in asks {
        let best =
            model::argmax_valid(&scores[a.idx], |v| valid[a.idx * w + v]).ok_or_else(|| {
                Error::Model {
                    message: "no selectable segment".into(),
                }
            })?;
        chosen[a.idx] = a.target.map_or(0, |t| action_column(t, d)) as u32;
        actions.push(column_action(best, d));
    }
    Ok(())
}

/// IL (teacher forcing): every request follows, and learns, the teacher's target.
fn teacher_choices(
    asks: &[Ask],
    d: Dims,
    chosen: &mut [u32],
    actions: &mut Vec<usize>,
) -> Result<()> {
    for a in asks {
        let v = a.target.ok_or_else(|| Error::Model {
            message: "teacher forcing without a teacher target".into(),
        })?;
        chosen[a.idx] = action_column(v, d) as u32;
        actions.push(v);
    }
    Ok(())
}

/// The per-slot sums a batch builds up over its rounds.
struct Sums {
    /// IL and DAgger: cross-entropy; RL: log-probability (b,).
    acc: Tensor,
    /// The policy's entropy, when asked for (b,).
    ent: Option<Tensor>,
}

impl Sums {
    /// Adds a round: the log-probability of each slot's `chosen` column (RL, `sample`) or its
    /// negative (the cross-entropy), and the entropy of its policy, both only where `live`.
    fn add_round(
        &mut self,
        logp: &Tensor,
        chosen: Vec<u32>,
        live: Vec<f32>,
        sample: bool,
        dt: DType,
        dev: &Device,
    ) -> Result<()> {
        let b = chosen.len();
        let idx = Tensor::from_vec(chosen, (b, 1), dev).map_err(model_err)?;
        let picked = logp
            .gather(&idx, 1)
            .and_then(|p| p.squeeze(1))
            .map_err(model_err)?;
        let livet = f32_tensor(live, &[b], dt, dev)?;
        if let Some(e) = self.ent.as_mut() {
            // −Σ p log p over each row; forbidden choices have p = 0 exactly and a finite
            // log p, so they add nothing. Slots without a decision this round have rows of
            // padding, which `livet` leaves out.
            let h = (|| -> candle_core::Result<Tensor> {
                let p = logp.exp()?;
                (p * logp)?.sum(1)?.neg()?.mul(&livet)
            })()
            .map_err(model_err)?;
            *e = (&*e + h).map_err(model_err)?;
        }
        let term = (picked * &livet).map_err(model_err)?;
        self.acc = if sample {
            (&self.acc + term).map_err(model_err)?
        } else {
            (&self.acc - term).map_err(model_err)?
        };
        Ok(())
    }
}

/// The acting agents (`hot`) broadcast their new messages from the round's encoding `enc`;
/// every other agent's last message stays.
fn broadcast_messages(
    model: &Marvin,
    msgs: &Tensor,
    enc: &Tensor,
    hot: Vec<f32>,
    d: Dims,
    dev: &Device,
) -> Result<Tensor> {
    let c = model.message(enc).map_err(model_err)?;
    let hot4 = f32_tensor(hot, &[d.b, d.agents, 1, 1], model.dtype(), dev)?;
    (|| -> candle_core::Result<Tensor> {
        let keep = (hot4.ones_like()? - &hot4)?;
        msgs.broadcast_mul(&keep)?
            .add(&c.unsqueeze(1)?.broadcast_mul(&hot4)?)
    })()
    .map_err(model_err)
}

/// One optimisation step on one batch: its micro-batches ([`TrainConfig::micro_batch`]) are
/// rolled out and back-propagated one after the other, and their gradients summed, so that
/// memory holds one micro-batch's graph at a time; then one Adam step.
pub fn train_step(
    cfg: &TrainConfig,
    st: &mut State,
    slots: &[Slot<'_>],
    inputs: &[&GraphInput],
    rng: &mut ChaCha8Rng,
) -> Result<StepOutcome> {
    let b = slots.len();
    let micro = cfg.micro_batch.map_or(b, |m| m.clamp(1, b.max(1)));
    let mut grads = GradStore::default();
    let (mut loss_v, mut report, mut cost_sum, mut decisions) = (0.0, 0.0, 0.0, 0usize);
    let mut entropy_v = 0.0;
    for (part, ins) in slots.chunks(micro).zip(inputs.chunks(micro)) {
        let m = micro_loss(cfg, &st.model, part, ins, rng, b as f64)?;
        let g = m.loss.backward().map_err(model_err)?;
        // Only the parameters' gradients are kept: the store also holds one for every
        // intermediate tensor of the rollout, which is the memory a micro-batch frees.
        for (_, var) in st.model.named_vars() {
            if let Some(t) = g.get(var.as_tensor()) {
                let sum = match grads.get(var.as_tensor()) {
                    Some(acc) => (acc + t.detach()).map_err(model_err)?,
                    None => t.detach(),
                };
                grads.insert(var.as_tensor(), sum);
            }
        }
        loss_v += scalar(&m.loss)?;
        entropy_v += m.entropy_term;
        report += m.report;
        cost_sum += m.cost_sum_h;
        decisions += m.decisions;
    }
    let norm = Adam::grad_norm(&st.model, &grads)?;
    let lr = learning_rate(cfg, st.epoch);
    // A non-finite gradient would turn every weight into NaN, and a NaN network still picks
    // moves (every logit ties): stop before the step, with the weights as they were.
    if !norm.is_finite() {
        return Err(diverged(cfg, st.epoch + 1, lr, norm, (loss_v, entropy_v)));
    }
    let scale = if cfg.clip > 0.0 && norm > cfg.clip {
        cfg.clip / norm
    } else {
        1.0
    };
    st.adam.step(&st.model, &grads, lr, scale)?;
    Ok(StepOutcome {
        loss: loss_v,
        per_decision: report / decisions.max(1) as f64,
        cost_h: cost_sum / b.max(1) as f64,
        grad_norm: norm,
    })
}

/// The error of a step whose gradient norm is not finite, naming what diverged (the loss, or
/// only its gradient) and the settings that can cause it: the entropy weight where the entropy
/// term is what grew out of bounds, else the learning rate and the clip that weights grow by.
fn diverged(cfg: &TrainConfig, epoch: usize, lr: f64, norm: f64, loss: (f64, f64)) -> Error {
    let (total, entropy_term) = loss;
    let what = if total.is_finite() {
        format!("the gradient norm is {norm} (the loss is {total:.3e})")
    } else {
        format!("the loss is {total} and the gradient norm {norm}")
    };
    // The entropy term is −β·H with H at most a few tens of nats per episode: where it is not
    // finite, or outweighs the cost term by orders of magnitude, the weight β is the cause.
    let cost_term = total - entropy_term;
    let entropy_grew = cfg.entropy > 0.0
        && (!entropy_term.is_finite() || entropy_term.abs() > 1e6 * cost_term.abs().max(1.0));
    let cause = if entropy_grew {
        format!(
            "the entropy term of the loss ({entropy_term:.3e}: --entropy {:e} times the \
             policy's entropy) swamps its cost term; a weight below 1 (e.g. 0.01) keeps it \
             finite",
            cfg.entropy
        )
    } else {
        if cfg.clip > 0.0 {
            format!(
                "a lower learning rate than --lr {lr:e} keeps it finite (the gradient is \
                 clipped at --clip {:e})",
                cfg.clip
            )
        } else {
            format!(
                "a lower learning rate than --lr {lr:e}, or clipping the gradient (--clip 1; \
                 it is off), keeps it finite"
            )
        }
    };
    Error::Invalid(format!("epoch {epoch}: {what}: training diverged; {cause}"))
}

/// One micro-batch's share of a batch's loss (divided by the whole batch's size `b`, so that
/// the micro-batches' gradients add up to the batch's).
struct MicroLoss {
    loss: Tensor,
    /// Summed over the micro-batch's decisions: the teacher's log-likelihood loss (IL, DAgger)
    /// or the sampled actions' log-probability (RL).
    report: f64,
    /// The entropy bonus's share of `loss` (−β · mean entropy; 0 without the bonus).
    entropy_term: f64,
    cost_sum_h: f64,
    decisions: usize,
}

/// Rolls `slots` out and builds their loss. RL's advantages are baselined and normalised
/// within these slots: with `samples` every group of [`SAMPLE_GROUP`] lies in one micro-batch,
/// so only the spread is per micro-batch.
fn micro_loss(
    cfg: &TrainConfig,
    model: &Marvin,
    slots: &[Slot<'_>],
    inputs: &[&GraphInput],
    rng: &mut ChaCha8Rng,
    b: f64,
) -> Result<MicroLoss> {
    let bonus = cfg.mode == Mode::Rl && cfg.entropy > 0.0;
    let BatchOut {
        acc,
        entropy,
        results,
        decisions,
    } = batch_rollout(model, slots, inputs, rng, cfg.mode, bonus)?;
    // The reward is minus the episode's cost under the objective.
    let costs: Vec<f64> = results.iter().map(|r| r.objective_cost_h()).collect();
    let cost_sum_h = costs.iter().sum::<f64>();
    let mut entropy_term = 0.0;
    let (loss, report) = match cfg.mode {
        Mode::Il | Mode::Dagger => {
            let sum = acc.sum_all().map_err(model_err)?;
            let report = scalar(&sum)?;
            ((sum / b).map_err(model_err)?, report)
        }
        Mode::Rl => {
            // Reward −cost; advantage = (baseline − cost), normalised by its spread.
            let k = costs.len() as f64;
            let base: Vec<f64> = match cfg.baseline {
                Baseline::Batch => vec![cost_sum_h / k; costs.len()],
                Baseline::Greedy => greedy_costs(model, slots)?,
                Baseline::Samples => leave_one_out(&costs, SAMPLE_GROUP),
            };
            let diff: Vec<f64> = base.iter().zip(&costs).map(|(b, c)| b - c).collect();
            let mean = match cfg.baseline {
                Baseline::Batch | Baseline::Samples => 0.0,
                Baseline::Greedy => diff.iter().sum::<f64>() / k,
            };
            let var = diff.iter().map(|d| (d - mean).powi(2)).sum::<f64>() / k;
            let sd = var.sqrt().max(1e-9);
            let adv: Vec<f32> = diff.iter().map(|d| (d / sd) as f32).collect();
            let advt = Tensor::from_vec(adv, slots.len(), model.device())
                .and_then(|t| t.to_dtype(model.dtype()))
                .map_err(model_err)?;
            let mut loss = ((acc.clone() * advt)
                .and_then(|t| t.sum_all())
                .map_err(model_err)?
                / (-b))
                .map_err(model_err)?;
            if let Some(h) = &entropy {
                let mean_h = (h.sum_all().map_err(model_err)? / b).map_err(model_err)?;
                let term = (mean_h * cfg.entropy).map_err(model_err)?;
                entropy_term = -scalar(&term)?;
                loss = (loss - term).map_err(model_err)?;
            }
            (loss, scalar(&acc.sum_all().map_err(model_err)?)?)
        }
    };
    Ok(MicroLoss {
        loss,
        report,
        entropy_term,
        cost_sum_h,
        decisions,
    })
}

/// For consecutive groups of `group` costs, each one's baseline: the mean of the others of its
/// group (its own cost where the group has one member).
fn leave_one_out(costs: &[f64], group: usize) -> Vec<f64> {
    costs
        .chunks(group.max(1))
        .flat_map(|g| {
            let sum: f64 = g.iter().sum();
            let k = g.len();
            g.iter()
                .map(move |&c| if k > 1 { (sum - c) / (k - 1) as f64 } else { c })
        })
        .collect()
}

/// Costs of the network's greedy rollouts on the slots' instances (no gradient), in parallel.
fn greedy_costs(model: &Marvin, slots: &[Slot<'_>]) -> Result<Vec<f64>> {
    use rayon::prelude::*;
    slots
        .par_iter()
        .map(|slot| {
            let mut p = MarvinPolicy::new(model.clone(), PolicyOptions::default());
            let env = marvin_core::env::Env::new(slot.graph, slot.setup.clone())?;
            let r = env
                .with_objective(slot.objective)
                .run(&mut p, marvin_core::env::Execution::Sync)?;
            Ok(r.objective_cost_h())
        })
        .collect()
}

fn scalar(t: &Tensor) -> Result<f64> {
    t.to_dtype(DType::F64)
        .and_then(|t| t.to_scalar::<f64>())
        .map_err(model_err)
}

/// The slots of epoch `epoch`: which graphs, and their draws (IL: the cached oracle instances;
/// RL: fresh draws seeded by (seed, epoch, slot)).
fn epoch_slots<'p>(
    cfg: &TrainConfig,
    p: &'p Prepared,
    epoch: usize,
    passes: PassDist,
) -> Result<(Vec<Slot<'p>>, Vec<usize>)> {
    let pool = p.graphs.len();
    let mut rng = ChaCha8Rng::seed_from_u64(mix(cfg.seed, epoch as u64, 1));
    let b = cfg.batch.min(pool);
    // With the sampled baseline, each instance (graph and draw) is rolled out SAMPLE_GROUP
    // times in consecutive slots.
    let group = if cfg.mode == Mode::Rl && cfg.baseline == Baseline::Samples {
        SAMPLE_GROUP
    } else {
        1
    };
    let picks: Vec<usize> = sample(&mut rng, pool, b.div_ceil(group).min(pool))
        .into_iter()
        .flat_map(|i| std::iter::repeat_n(i, group))
        .collect();
    let traffic = cfg.traffic.model();
    let agents = epoch_fleet(cfg, epoch);
    let mut slots = Vec::with_capacity(picks.len());
    for (slot, &i) in picks.iter().enumerate() {
        let k = slot / group;
        let g = &p.graphs[i];
        let slot = match cfg.mode {
            Mode::Il => Slot {
                graph: g,
                setup: p.solved[i].setup(),
                teacher: Teacher::Tours(p.solved[i].teacher()),
                objective: cfg.objective,
            },
            Mode::Rl | Mode::Dagger => {
                let mut r = ChaCha8Rng::seed_from_u64(mix(cfg.seed, epoch as u64, 100 + k as u64));
                Slot {
                    graph: g,
                    setup: EpisodeSetup::draw(g, agents, passes, traffic.as_ref(), &mut r)?,
                    teacher: match cfg.mode {
                        Mode::Dagger => expert_teacher(
                            &cfg.expert,
                            mix(cfg.seed, epoch as u64, 200 + k as u64),
                        )?,
                        _ => Teacher::None,
                    },
                    objective: cfg.objective,
                }
            }
        };
        slots.push(slot);
    }
    Ok((slots, picks))
}

/// The fleet size of epoch `epoch`'s batch: `agents`, or one of `fleet_mix` drawn from its own
/// stream (so a run without a mix draws exactly what it drew before the mix existed). One size
/// per batch, since a batch's messages are one (graphs × agents) tensor.
fn epoch_fleet(cfg: &TrainConfig, epoch: usize) -> usize {
    epoch_part(cfg, epoch).map_or(cfg.agents, |i| cfg.fleet_mix[i])
}

/// Which entry of `fleet_mix` (and of `mix_datasets`) epoch `epoch` trains on; `None` without
/// a mix.
fn epoch_part(cfg: &TrainConfig, epoch: usize) -> Option<usize> {
    if cfg.fleet_mix.is_empty() {
        return None;
    }
    let mut rng = ChaCha8Rng::seed_from_u64(mix(cfg.seed, epoch as u64, 3));
    Some(rng.random_range(0..cfg.fleet_mix.len()))
}

/// Validation setting: greedy decoding, asynchronous, on the validation split.
fn val_setting(cfg: &TrainConfig, max_size: usize, method: Method) -> Setting {
    Setting {
        dataset: cfg.dataset.display().to_string(),
        split: Split::Val,
        max_size,
        agents: cfg.agents,
        methods: vec![method],
        passes: cfg.passes.clone(),
        traffic: cfg.traffic,
        episodes: Some(cfg.val_episodes),
        seed: mix(cfg.seed, 7, 7),
        objective: cfg.objective,
    }
}

/// Mean validation cost of a network, hours.
pub fn validate(cfg: &TrainConfig, ds: &Dataset, model: &Marvin) -> Result<f64> {
    let max_size = ds.val.iter().map(GraphRecord::len).max().unwrap_or(0);
    let setting = val_setting(cfg, max_size, Method::Learned(Network::Marvin));
    let factory = |_: &Method, seed: u64| -> Result<Box<dyn Policy>> {
        Ok(Box::new(MarvinPolicy::new(
            model.clone(),
            PolicyOptions {
                name: "model".into(),
                seed,
                ..PolicyOptions::default()
            },
        )))
    };
    let r = eval::run_with(ds, &setting, &factory, &ProgressBar::hidden())?;
    Ok(r.methods[0].mean_cost_h)
}

fn read_metrics(path: &Path, upto: usize) -> Vec<Metrics> {
    std::fs::read_to_string(path)
        .map(|s| {
            s.lines()
                .skip(1)
                .filter_map(Metrics::parse)
                .filter(|m| m.epoch <= upto)
                .collect()
        })
        .unwrap_or_default()
}

fn write_metrics(path: &Path, rows: &[Metrics]) -> Result<()> {
    let mut s = String::from(CSV_HEADER);
    s.push('\n');
    for r in rows {
        s.push_str(&r.csv());
        s.push('\n');
    }
    write_atomic(path, s.as_bytes())
}

/// Checks that a resumed run matches the stored one in everything but its length, what it keeps
/// on disk and its micro-batch.
fn check_resume(stored: &TrainConfig, cfg: &TrainConfig) -> Result<()> {
    let mut a = stored.clone();
    let mut b = cfg.clone();
    for c in [&mut a, &mut b] {
        c.epochs = 0;
        c.out = PathBuf::new();
        c.dataset = PathBuf::new();
        c.init = None;
        c.dataset_id = None;
        // What a run keeps on disk, and how much of a batch it holds in memory at once (the
        // machine it resumes on may have less), may change; IL's steps stay the same up to
        // rounding, RL's advantages are then normalised over the new micro-batches.
        c.keep_validated = false;
        c.micro_batch = None;
    }
    if let (Some(was), Some(now)) = (&stored.dataset_id, &cfg.dataset_id) {
        if was != now {
            return Err(Error::Invalid(format!(
                "--resume: the run in {} trained on another dataset (identity {was}; {} is {now}); \
                 resume it with the dataset it started on",
                cfg.out.display(),
                cfg.dataset.display()
            )));
        }
    }
    if a != b {
        let as_json = |c: &TrainConfig| serde_json::to_value(c).unwrap_or_default();
        let mut differ = Vec::new();
        config_diff("", &as_json(&a), &as_json(&b), &mut differ);
        return Err(Error::Invalid(format!(
            "--resume: the run in {} was started with other settings ({}); use the same ones",
            cfg.out.display(),
            differ.join("; ")
        )));
    }
    Ok(())
}

/// Every setting in which two configurations (as JSON) differ, as `--key: was W, now N`
/// (nested keys by their last name, as the command line spells them: `model.hidden` is
/// `--hidden`).
fn config_diff(key: &str, was: &serde_json::Value, now: &serde_json::Value, out: &mut Vec<String>) {
    use serde_json::Value;
    match (was, now) {
        (Value::Object(w), Value::Object(n)) => {
            let mut keys: Vec<&String> = w.keys().chain(n.keys()).collect();
            keys.sort();
            keys.dedup();
            for k in keys {
                let (a, b) = (
                    w.get(k).unwrap_or(&Value::Null),
                    n.get(k).unwrap_or(&Value::Null),
                );
                config_diff(k, a, b, out);
            }
        }
        (w, n) if w != n => {
            let shown = |v: &Value| match v {
                Value::String(s) => s.clone(),
                Value::Null => "none".into(),
                v => v.to_string(),
            };
            let line = format!(
                "--{}: was {}, now {}",
                key.replace('_', "-"),
                shown(w),
                shown(n)
            );
            // The model's seed is the run's: one line for both.
            if !out.contains(&line) {
                out.push(line);
            }
        }
        _ => {}
    }
}

/// What `launch` allows given what `out` holds: whether to resume. A run folder is never
/// replaced or restarted without being asked to.
fn prepare_run_folder(cfg: &TrainConfig, launch: Launch) -> Result<bool> {
    let ckpt = cfg.out.join("checkpoint.safetensors");
    let has_run = RUN_FILES.iter().any(|f| cfg.out.join(f).exists());
    match launch {
        Launch::Resume if !ckpt.exists() => Err(Error::Invalid(format!(
            "--resume: {} has no checkpoint.safetensors, so there is nothing to resume; start \
             without --resume",
            cfg.out.display()
        ))),
        Launch::Resume => Ok(true),
        Launch::ResumeOrStart => Ok(ckpt.exists()),
        Launch::Start if has_run => Err(Error::Invalid(format!(
            "{} already holds a training run; --resume continues it, --overwrite starts over \
             (and deletes it)",
            cfg.out.display()
        ))),
        Launch::Start => Ok(false),
        Launch::Overwrite => {
            for f in RUN_FILES {
                let p = cfg.out.join(f);
                if p.exists() {
                    std::fs::remove_file(&p).map_err(|e| Error::io(&p, e))?;
                }
            }
            let kept = cfg.out.join(VALIDATED_DIR);
            if kept.exists() {
                std::fs::remove_dir_all(&kept).map_err(|e| Error::io(&kept, e))?;
            }
            Ok(false)
        }
    }
}

/// Trains as configured; see [`Launch`] for how an existing run folder is treated. `painter`
/// draws the run's curves (`loss.png`, `validation.png`) at every checkpoint.
pub fn train(
    cfg: &TrainConfig,
    launch: Launch,
    progress: &ProgressBar,
    painter: &dyn Painter,
) -> Result<Summary> {
    let start = Instant::now();
    cfg.validate()?;
    let passes: PassDist = cfg.passes.parse()?;
    let cfg = &TrainConfig {
        dataset_id: Some(dataset::identity(&cfg.dataset)?),
        ..cfg.clone()
    };
    // Only a run folder marvin wrote, and one writer for the whole run: two trainings into
    // one --out would mix their files.
    marvin_base::fsutil::check_output(&cfg.out, &FOLDER, &[cfg.dataset.as_path()])?;
    let _lock = marvin_base::fsutil::FolderLock::take(&cfg.out)?;
    // `--init` is read before the folder is touched: a bad file never costs `--overwrite` the
    // run it would have replaced.
    if cfg.init.is_some() && !matches!(launch, Launch::Resume) {
        initial_network(cfg)?;
    }
    let resume = prepare_run_folder(cfg, launch)?;
    let mut st = initial_state(cfg, resume)?;
    write_train_json(cfg)?;
    let ds = dataset::read(&cfg.dataset)?;
    let preps = prepare_all(cfg, &ds, progress)?;
    let run = Run {
        cfg,
        ds: &ds,
        preps: &preps,
        passes,
        validation: oracle_validation(cfg, &ds)?,
        painter,
    };
    let metrics = run.epochs(&mut st, progress)?;
    if run.validation.is_none() {
        // Without validation the last weights are the best we know.
        model::save(
            &st.model,
            &cfg.out.join("best.safetensors"),
            &provenance(cfg, st.epoch, None, run.oracle_val()),
        )?;
    }
    progress.finish();
    Ok(Summary {
        epochs: st.epoch,
        best_val_cost_h: st.best_val,
        oracle_val_cost_h: run.oracle_val(),
        metrics,
        seconds: start.elapsed().as_secs_f64(),
    })
}

/// The state the run starts from: the checkpoint's when resuming (refused if it was started
/// with other settings), else a fresh network or the `--init` weights with zero Adam moments.
fn initial_state(cfg: &TrainConfig, resume: bool) -> Result<State> {
    if resume {
        let (stored, st) = load_checkpoint(&cfg.out.join("checkpoint.safetensors"))?;
        check_resume(&stored, cfg)?;
        return Ok(st);
    }
    let model = initial_network(cfg)?;
    let adam = Adam::new(&model)?;
    Ok(State {
        model,
        adam,
        epoch: 0,
        best_val: None,
    })
}

/// The network a new run starts from: a fresh one of `cfg.model`, or the `--init` weights as
/// [`init_model`] adapts them.
pub fn initial_network(cfg: &TrainConfig) -> Result<Marvin> {
    match &cfg.init {
        Some(p) => init_model(cfg, p),
        None => Marvin::new(cfg.model.clone(), DType::F32, &Device::Cpu),
    }
}

/// The `--init` weights, which must be of the requested variant and communication. Given a
/// retire head they lack, or inputs with columns theirs lack, they are copied into a
/// network that has them ([`Marvin::copy_shared`]); given a wider node width, they are widened
/// into the same function ([`Marvin::widened`]). The network runs the requested K.
fn init_model(cfg: &TrainConfig, p: &Path) -> Result<Marvin> {
    let (m, _) = model::load(p)?;
    if m.config.variant != cfg.model.variant || m.config.comm != cfg.model.comm {
        return Err(Error::Invalid(format!(
            "--init {}: its variant/communication differ from the requested ones",
            p.display()
        )));
    }
    if m.config.features() > cfg.model.features() {
        return Err(Error::Invalid(format!(
            "--init {}: these weights read the {} inputs ({} columns), more than --inputs {} has",
            p.display(),
            marvin_base::names::name(&m.config.inputs),
            m.config.features(),
            marvin_base::names::name(&cfg.model.inputs),
        )));
    }
    if m.config.hidden > cfg.model.hidden {
        return Err(Error::Invalid(format!(
            "--init {}: these weights are {} wide, wider than --hidden {}",
            p.display(),
            m.config.hidden,
            cfg.model.hidden
        )));
    }
    let add_retire = cfg.model.retire && !m.has_retire();
    let widen = m.config.inputs != cfg.model.inputs;
    let m = if add_retire || widen {
        // Every shared parameter is copied; a new retire head starts from its seeded
        // initialisation, new columns from zero.
        let mut c = m.config.clone();
        c.retire |= cfg.model.retire;
        c.inputs = cfg.model.inputs;
        c.seed = cfg.model.seed;
        let fresh = Marvin::new(c, DType::F32, &Device::Cpu)?;
        fresh.copy_shared(&m)?;
        fresh
    } else {
        m
    };
    let mut m = if m.config.hidden < cfg.model.hidden {
        m.widened(cfg.model.hidden, cfg.model.seed)?
    } else {
        m
    };
    // K is not a shape (every iteration shares the same weights), so the run trains at
    // `--iterations` whatever K the file was trained at.
    model::check_iterations(cfg.model.iterations)?;
    m.config.iterations = cfg.model.iterations;
    Ok(m)
}

/// Writes `train.json`, the run's configuration, into the (created) run folder.
fn write_train_json(cfg: &TrainConfig) -> Result<()> {
    std::fs::create_dir_all(&cfg.out).map_err(|e| Error::io(&cfg.out, e))?;
    let cfg_json = serde_json::to_vec_pretty(cfg).map_err(|e| Error::Json {
        path: cfg.out.join("train.json"),
        source: e,
    })?;
    write_atomic(&cfg.out.join("train.json"), &cfg_json)
}

/// The training graphs (the first `--train-graphs`) as the network and the environment read
/// them, checked against the fleet size; for IL also their oracle solutions, from the
/// dataset's cache or solved now.
fn prepare(
    cfg: &TrainConfig,
    ds: &Dataset,
    largest_fleet: usize,
    progress: &ProgressBar,
) -> Result<Prepared> {
    let all_train = ds.split(Split::Train);
    let count = cfg
        .train_graphs
        .unwrap_or(all_train.len())
        .min(all_train.len());
    if count == 0 {
        return Err(Error::Invalid("the dataset has no training graphs".into()));
    }
    let train = &all_train[..count];
    let solved = if cfg.mode == Mode::Il {
        let key = cache::CacheKey {
            version: cache::CACHE_VERSION,
            seed: cfg.seed,
            agents: cfg.agents,
            passes: cfg.passes.clone(),
            traffic: cfg.traffic,
            objective: cfg.objective,
            dataset: cfg.dataset_id.clone().unwrap_or_default(),
            solver: marvin_core::solver::SEARCH_VERSION,
        };
        cache::load_or_build(&cfg.dataset, all_train, count, key, progress)?
    } else {
        Vec::new()
    };
    for g in train {
        marvin_core::env::check_agents(g.len(), largest_fleet)?;
    }
    let graphs: Vec<EnvGraph> = train.iter().map(EnvGraph::from_record).collect();
    let inputs: Vec<GraphInput> = graphs.iter().map(GraphInput::from_env_graph).collect();
    Ok(Prepared {
        graphs,
        inputs,
        solved,
    })
}

/// A run's training data: one [`Prepared`] per distinct dataset, and which one each
/// `fleet_mix` entry trains on.
struct Preps {
    /// `dataset`'s first.
    sets: Vec<Prepared>,
    /// Index into `sets` of each `fleet_mix` entry (empty without `mix_datasets`).
    of_part: Vec<usize>,
}

impl Preps {
    /// The data of epoch `epoch`'s batch.
    fn of(&self, cfg: &TrainConfig, epoch: usize) -> &Prepared {
        let set = epoch_part(cfg, epoch)
            .and_then(|i| self.of_part.get(i).copied())
            .unwrap_or(0);
        &self.sets[set]
    }
}

/// Prepares `dataset` (already read as `ds`) and every other dataset of `mix_datasets`, each
/// once, checked against the largest fleet that trains on it.
fn prepare_all(cfg: &TrainConfig, ds: &Dataset, progress: &ProgressBar) -> Result<Preps> {
    let mut paths = vec![cfg.dataset.clone()];
    let mut of_part = Vec::with_capacity(cfg.mix_datasets.len());
    for p in &cfg.mix_datasets {
        let at = paths.iter().position(|q| q == p).unwrap_or_else(|| {
            paths.push(p.clone());
            paths.len() - 1
        });
        of_part.push(at);
    }
    let largest = |set: usize| {
        cfg.fleet_mix
            .iter()
            .enumerate()
            .filter(|&(i, _)| of_part.get(i).copied().unwrap_or(0) == set)
            .map(|(_, &l)| l)
            .fold(if set == 0 { cfg.agents } else { 1 }, usize::max)
    };
    let mut sets = vec![prepare(cfg, ds, largest(0), progress)?];
    for (set, p) in paths.iter().enumerate().skip(1) {
        let other = dataset::read(p)?;
        sets.push(prepare(cfg, &other, largest(set), progress)?);
    }
    Ok(Preps { sets, of_part })
}

/// The oracle's mean validation cost, hours, which validation gaps are measured against;
/// `None` when the run does not validate (no episodes asked for, or no validation graphs).
fn oracle_validation(cfg: &TrainConfig, ds: &Dataset) -> Result<Option<f64>> {
    if cfg.val_episodes == 0 || ds.val.is_empty() {
        return Ok(None);
    }
    let val_max = ds.val.iter().map(GraphRecord::len).max().unwrap_or(0);
    let setting = val_setting(cfg, val_max, Method::Oracle);
    Ok(Some(
        eval::run(ds, &setting, &ProgressBar::hidden())?.methods[0].mean_cost_h,
    ))
}

/// What the epoch loop reads: the run's configuration, its data and its validation baseline.
struct Run<'a> {
    cfg: &'a TrainConfig,
    ds: &'a Dataset,
    /// The training data: `dataset`'s first, then each other dataset of `mix_datasets`.
    preps: &'a Preps,
    passes: PassDist,
    /// The oracle's validation cost, hours, if the run validates.
    validation: Option<f64>,
    /// Draws the run's curves.
    painter: &'a dyn Painter,
}

impl Run<'_> {
    /// The oracle's validation cost as written into weights files (0 without validation).
    fn oracle_val(&self) -> f64 {
        self.validation.unwrap_or(0.0)
    }

    /// Runs the epochs left, validating, checkpointing and reporting progress as configured;
    /// returns every metrics row of the run (those of earlier invocations included).
    fn epochs(&self, st: &mut State, progress: &ProgressBar) -> Result<Vec<Metrics>> {
        let cfg = self.cfg;
        let metrics_path = cfg.out.join("metrics.csv");
        let mut metrics = read_metrics(&metrics_path, st.epoch);
        progress.set_length(cfg.epochs as u64);
        progress.set_position(st.epoch as u64);
        progress.reset_eta();
        while st.epoch < cfg.epochs {
            let (mut row, out) = self.epoch(st)?;
            let last = st.epoch == cfg.epochs;
            if st.epoch.is_multiple_of(cfg.val_every.max(1)) || last {
                self.validate(st, &mut row)?;
            }
            let measured = row.val_cost_h.is_some();
            progress.set_message(format!(
                "loss {:.3} ({:.3}/decision), cost {:.3} h{}",
                out.loss,
                out.per_decision,
                out.cost_h,
                st.best_val
                    .map_or(String::new(), |b| format!(", best val {b:.3} h"))
            ));
            progress.inc(1);
            metrics.push(row);
            if st.epoch.is_multiple_of(cfg.checkpoint_every.max(1)) || last {
                self.save(st, &metrics)?;
            } else if measured {
                // Each validation point is on disk as soon as it is measured: a sweep's early
                // stopping reads them while the run goes on. (A resumed run keeps only the rows
                // up to its checkpoint.)
                write_metrics(&metrics_path, &metrics)?;
            }
        }
        Ok(metrics)
    }

    /// One epoch: its batch (seeded by the epoch, so that a resumed run continues exactly), one
    /// optimisation step, and the row it adds to `metrics.csv` (without validation).
    fn epoch(&self, st: &mut State) -> Result<(Metrics, StepOutcome)> {
        let cfg = self.cfg;
        let t0 = Instant::now();
        let prep = self.preps.of(cfg, st.epoch);
        let (slots, picks) = epoch_slots(cfg, prep, st.epoch, self.passes)?;
        let ins: Vec<&GraphInput> = picks.iter().map(|&i| &prep.inputs[i]).collect();
        let mut rng = ChaCha8Rng::seed_from_u64(mix(cfg.seed, st.epoch as u64, 2));
        let out = train_step(cfg, st, &slots, &ins, &mut rng)?;
        let lr = learning_rate(cfg, st.epoch);
        st.epoch += 1;
        let secs = t0.elapsed().as_secs_f64();
        let row = Metrics {
            epoch: st.epoch,
            loss: out.loss,
            per_decision: out.per_decision,
            train_cost_h: out.cost_h,
            lr,
            grad_norm: out.grad_norm,
            val_cost_h: None,
            val_gap: None,
            graphs_per_s: slots.len() as f64 / secs.max(1e-9),
        };
        Ok((row, out))
    }

    /// Validates the network (if the run validates) into `row`, and keeps it as
    /// `best.safetensors` when it is the best so far.
    fn validate(&self, st: &mut State, row: &mut Metrics) -> Result<()> {
        let Some(oracle_val) = self.validation else {
            return Ok(());
        };
        let v = validate(self.cfg, self.ds, &st.model)?;
        row.val_cost_h = Some(v);
        row.val_gap = Some(v / oracle_val - 1.0);
        if self.cfg.keep_validated {
            let dir = self.cfg.out.join(VALIDATED_DIR);
            std::fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
            model::save(
                &st.model,
                &dir.join(format!("epoch-{:05}.safetensors", st.epoch)),
                &provenance(self.cfg, st.epoch, Some(v), oracle_val),
            )?;
        }
        if st.best_val.is_none_or(|b| v < b) {
            st.best_val = Some(v);
            model::save(
                &st.model,
                &self.cfg.out.join("best.safetensors"),
                &provenance(self.cfg, st.epoch, Some(v), oracle_val),
            )?;
        }
        Ok(())
    }

    /// Writes what a resumed run continues from (checkpoint, metrics) and what a stopped one
    /// leaves to look at (last weights, curves).
    fn save(&self, st: &State, metrics: &[Metrics]) -> Result<()> {
        let cfg = self.cfg;
        save_checkpoint(&cfg.out.join("checkpoint.safetensors"), cfg, st)?;
        model::save(
            &st.model,
            &cfg.out.join("last.safetensors"),
            &provenance(cfg, st.epoch, st.best_val, self.oracle_val()),
        )?;
        write_metrics(&cfg.out.join("metrics.csv"), metrics)?;
        plot::curves(self.painter, &cfg.out, metrics)
    }
}

/// Metadata written into weights files: how they were trained.
fn provenance(
    cfg: &TrainConfig,
    epoch: usize,
    val: Option<f64>,
    oracle: f64,
) -> Vec<(&'static str, String)> {
    let mut v = run_provenance(cfg);
    v.push(("epoch", epoch.to_string()));
    v.push(("oracle_val_cost_h", format!("{oracle:.6}")));
    if let Some(x) = val {
        v.push(("val_cost_h", format!("{x:.6}")));
    }
    v
}

/// The provenance keys of a run, the same at every epoch (weights files and checkpoints).
fn run_provenance(cfg: &TrainConfig) -> Vec<(&'static str, String)> {
    vec![
        ("mode", marvin_base::names::name(&cfg.mode)),
        ("seed", cfg.seed.to_string()),
        ("batch", cfg.batch.to_string()),
        ("agents", cfg.agents.to_string()),
        (
            crate::model::learned::OBJECTIVE_KEY,
            cfg.objective.name().to_string(),
        ),
    ]
}

#[cfg(test)]
mod tests {
    use super::{epoch_fleet, leave_one_out, TrainConfig};

    #[test]
    fn a_fleet_mix_draws_each_size_and_no_mix_keeps_agents() {
        let plain = TrainConfig {
            agents: 3,
            ..TrainConfig::default()
        };
        assert!((0..50).all(|e| epoch_fleet(&plain, e) == 3));
        let mixed = TrainConfig {
            fleet_mix: vec![1, 2, 5],
            ..plain
        };
        let drawn: Vec<usize> = (0..300).map(|e| epoch_fleet(&mixed, e)).collect();
        for size in [1, 2, 5] {
            let share = drawn.iter().filter(|&&d| d == size).count() as f64 / 300.0;
            assert!((0.2..0.47).contains(&share), "size {size}: share {share}");
        }
        // The draw is a function of (seed, epoch), so a resumed run draws the same fleets.
        assert_eq!(drawn[17], epoch_fleet(&mixed, 17));
    }

    #[test]
    fn leave_one_out_baselines_are_the_other_samples_mean() {
        let b = leave_one_out(&[1.0, 2.0, 6.0, 10.0, 4.0], 3);
        assert_eq!(b, vec![4.0, 3.5, 1.5, 4.0, 10.0]);
        // Within a group the advantages sum to zero: the instance's difficulty cancels.
        let c = [3.0, 5.0, 1.0, 7.0];
        let adv: f64 = leave_one_out(&c, 4)
            .iter()
            .zip(&c)
            .map(|(b, c)| b - c)
            .sum();
        assert!(adv.abs() < 1e-12);
        // A single sample is its own baseline (no signal rather than a wrong one).
        assert_eq!(leave_one_out(&[2.5], 5), vec![2.5]);
    }
}
