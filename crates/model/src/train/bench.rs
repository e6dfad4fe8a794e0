//! `marvin bench model`'s measurements: inference time per decision by graph size (both
//! inference paths), and training throughput (graphs per second) of IL and RL steps, all of one
//! network. The numbers are returned, not printed, so that the CLI only formats them.

use super::rollout::{Slot, Teacher};
use super::{adam::Adam, train_step, Mode, State, TrainConfig};
use crate::model::{GraphInput, Marvin, MarvinPolicy, PolicyOptions};
use indicatif::ProgressBar;
use marvin_base::error::{Error, Result};
use marvin_core::env::graph::{synthetic, EnvGraph};
use marvin_core::env::{Env, EpisodeSetup};
use marvin_core::objective::Objective;
use marvin_core::policy::Policy;
use marvin_core::traffic::Congestion;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::time::Instant;

/// What to measure.
#[derive(Debug, Clone)]
pub struct BenchOptions {
    /// Graph sizes for the inference timing.
    pub sizes: Vec<usize>,
    /// Decisions timed per size (at least; timing also runs for at least half a second).
    pub decisions: usize,
    /// Also time the candle path (slow at large n).
    pub candle: bool,
    /// Training batches timed per mode (0: no training timing).
    pub train_batches: usize,
    /// Graphs per training batch.
    pub batch: usize,
    /// Segments per training graph.
    pub train_size: usize,
    /// Episodes rolled out and back-propagated at a time ([`TrainConfig::micro_batch`]).
    pub micro_batch: Option<usize>,
}

/// Largest graph of the inference timing: the all-pairs matrices grow with n² (0.7 GB of
/// peak memory at the 5,000-segment target, about 3 GB here).
pub const MAX_SIZE: usize = 10_000;
/// Largest graph of the training timing: a training episode holds its rollout's whole graph of
/// n × n tensors for back-propagation.
pub const MAX_TRAIN_SIZE: usize = 1_000;
/// Most graphs in a timed training batch.
pub const MAX_BATCH: usize = 1_000;

impl BenchOptions {
    /// Refuses what cannot be timed, or not in any sensible memory, naming the option and its
    /// range.
    pub fn validate(&self) -> Result<()> {
        if let Some(&n) = self.sizes.iter().find(|n| !(AGENTS..=MAX_SIZE).contains(n)) {
            return Err(Error::Invalid(format!(
                "--sizes {n}: every size must be from {AGENTS} (the timed vehicles start on \
                 different segments) to {MAX_SIZE} segments"
            )));
        }
        if !(AGENTS..=MAX_TRAIN_SIZE).contains(&self.train_size) {
            return Err(Error::Invalid(format!(
                "--train-size {}: must be from {AGENTS} to {MAX_TRAIN_SIZE} segments",
                self.train_size
            )));
        }
        if !(1..=MAX_BATCH).contains(&self.batch) {
            return Err(Error::Invalid(format!(
                "--batch {}: must be from 1 to {MAX_BATCH} graphs",
                self.batch
            )));
        }
        if self.micro_batch == Some(0) {
            return Err(Error::Invalid("--micro-batch 0: must be at least 1".into()));
        }
        Ok(())
    }
}

/// Inference on one graph size with one path.
#[derive(Debug, Clone)]
pub struct InferenceTiming {
    /// Segments of the graph.
    pub n: usize,
    /// The hand-written f32 path (true) or candle (false).
    pub fast: bool,
    /// Milliseconds per decision.
    pub ms_per_decision: f64,
    /// Milliseconds of the policy's reset (its per-graph preparation).
    pub reset_ms: f64,
    /// The process's peak resident memory after this timing, megabytes (Linux only).
    pub peak_rss_mb: Option<f64>,
}

/// Training steps of one mode.
#[derive(Debug, Clone)]
pub struct TrainingTiming {
    /// IL (teacher-forced) or RL (sampled).
    pub mode: Mode,
    /// Batches timed.
    pub batches: usize,
    /// Graphs per batch.
    pub batch: usize,
    /// Segments per graph.
    pub n: usize,
    /// Wall-clock seconds of all the batches.
    pub seconds: f64,
}

impl TrainingTiming {
    /// Training graphs per second.
    pub fn graphs_per_s(&self) -> f64 {
        (self.batches * self.batch) as f64 / self.seconds
    }

    /// Seconds per batch.
    pub fn seconds_per_batch(&self) -> f64 {
        self.seconds / self.batches as f64
    }
}

/// Everything measured of one network.
#[derive(Debug, Clone)]
pub struct BenchReport {
    /// Scalar parameters of the network.
    pub parameters: usize,
    /// Per size, the fast path then (if asked) candle.
    pub inference: Vec<InferenceTiming>,
    /// IL then RL (empty without training batches).
    pub training: Vec<TrainingTiming>,
}

/// Agents of every timed episode.
const AGENTS: usize = 2;

/// Measures `model`: inference at every size, then training steps on copies of it (so that the
/// weights timed are the weights given, and `model` itself is left as it was).
pub fn bench(model: &Marvin, opts: &BenchOptions, progress: &ProgressBar) -> Result<BenchReport> {
    opts.validate()?;
    let mut inference = Vec::new();
    for &n in &opts.sizes {
        let g = synthetic(n, n as u64);
        for fast in [true, false] {
            if !fast && !opts.candle {
                continue;
            }
            progress.set_message(format!(
                "n = {n}, {}",
                if fast { "hand-written f32" } else { "candle" }
            ));
            inference.push(time_inference(model, &g, fast, opts.decisions)?);
        }
    }
    let training = if opts.train_batches > 0 {
        progress.set_message("training steps");
        time_training(model, opts)?
    } else {
        Vec::new()
    };
    progress.finish_and_clear();
    Ok(BenchReport {
        parameters: model.parameter_count(),
        inference,
        training,
    })
}

/// The fixed episode every timing runs: two agents starting at segments 0 and n/2, two passes
/// per segment, no traffic.
fn setup(g: &EnvGraph) -> EpisodeSetup {
    EpisodeSetup {
        starts: vec![0, g.n / 2],
        passes: vec![2; g.n],
        congestion: Congestion::free_flow(g.n),
    }
}

/// Times the policy's decisions on one state of `g`: at least `decisions` of them and at
/// least half a second (at most 20 s), after one untimed warm-up decision.
fn time_inference(
    model: &Marvin,
    g: &EnvGraph,
    fast: bool,
    decisions: usize,
) -> Result<InferenceTiming> {
    let mut p = MarvinPolicy::new(
        model.clone(),
        PolicyOptions {
            fast,
            ..PolicyOptions::default()
        },
    );
    let env = Env::new(g, setup(g))?;
    let t = Instant::now();
    p.reset(&env)?;
    let reset_ms = t.elapsed().as_secs_f64() * 1e3;
    p.act(&env, 0)?; // warm-up
    let t = Instant::now();
    let mut k = 0;
    while k < decisions || t.elapsed().as_secs_f64() < 0.5 {
        p.act(&env, k % AGENTS)?;
        p.observe(&env, k % AGENTS);
        k += 1;
        if t.elapsed().as_secs_f64() > 20.0 {
            break;
        }
    }
    Ok(InferenceTiming {
        n: g.n,
        fast,
        ms_per_decision: t.elapsed().as_secs_f64() * 1e3 / k as f64,
        reset_ms,
        peak_rss_mb: peak_rss_mb(),
    })
}

/// Times `train_batches` IL steps, then as many RL steps, each mode on its own copy of `model`
/// with fresh Adam moments, over one fixed batch of synthetic graphs.
fn time_training(model: &Marvin, opts: &BenchOptions) -> Result<Vec<TrainingTiming>> {
    let graphs: Vec<EnvGraph> = (0..opts.batch)
        .map(|i| synthetic(opts.train_size, 1000 + i as u64))
        .collect();
    let inputs: Vec<GraphInput> = graphs.iter().map(GraphInput::from_env_graph).collect();
    let refs: Vec<&GraphInput> = inputs.iter().collect();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut out = Vec::new();
    for mode in [Mode::Il, Mode::Rl] {
        let cfg = TrainConfig {
            mode,
            micro_batch: opts.micro_batch,
            ..TrainConfig::default()
        };
        let copy = Marvin::new(model.config.clone(), model.dtype(), model.device())?;
        copy.copy_shared(model)?;
        let mut st = State {
            adam: Adam::new(&copy)?,
            model: copy,
            epoch: 0,
            best_val: None,
        };
        let slots: Vec<Slot<'_>> = graphs.iter().map(|g| slot(g, mode)).collect();
        let t = Instant::now();
        for _ in 0..opts.train_batches {
            train_step(&cfg, &mut st, &slots, &refs, &mut rng)?;
        }
        out.push(TrainingTiming {
            mode,
            batches: opts.train_batches,
            batch: opts.batch,
            n: opts.train_size,
            seconds: t.elapsed().as_secs_f64(),
        });
    }
    Ok(out)
}

/// One training episode on `g`. IL is taught fixed tours instead of oracle ones (agent a takes
/// the segments v with v mod 2 = a, each twice for its two passes): teacher-forced work of the
/// same size, without running the solver.
fn slot(g: &EnvGraph, mode: Mode) -> Slot<'_> {
    let teacher = if mode == Mode::Il {
        Teacher::Tours(
            (0..AGENTS)
                .map(|a| {
                    (0..g.n)
                        .filter(|v| v % AGENTS == a)
                        .flat_map(|v| [v, v])
                        .collect()
                })
                .collect(),
        )
    } else {
        Teacher::None
    };
    Slot {
        objective: Objective::FleetHours,
        graph: g,
        setup: setup(g),
        teacher,
    }
}

/// The process's peak resident memory (Linux `VmHWM`), megabytes: the graph, its all-pairs
/// matrices and the network's buffers together, which is what the 5,000-segment target bounds.
fn peak_rss_mb() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::ModelConfig;
    use candle_core::{DType, Device};

    fn weights(m: &Marvin) -> Vec<Vec<f32>> {
        m.named_vars()
            .iter()
            .map(|(_, v)| v.as_tensor().flatten_all().unwrap().to_vec1().unwrap())
            .collect()
    }

    #[test]
    fn bench_times_the_given_network_and_leaves_it_unchanged() {
        // A network unlike the default one (retire head, other variant), as --weights gives.
        let config = ModelConfig {
            retire: true,
            variant: crate::model::Variant::Nolstm,
            seed: 3,
            ..ModelConfig::default()
        };
        let model = Marvin::new(config, DType::F32, &Device::Cpu).unwrap();
        let before = weights(&model);
        let opts = BenchOptions {
            sizes: vec![8],
            decisions: 1,
            candle: false,
            train_batches: 1,
            batch: 2,
            train_size: 8,
            micro_batch: Some(1),
        };
        let r = bench(&model, &opts, &ProgressBar::hidden()).unwrap();
        assert_eq!(r.parameters, model.parameter_count());
        assert_eq!(r.inference.len(), 1);
        assert!(r.inference[0].ms_per_decision > 0.0);
        let modes: Vec<Mode> = r.training.iter().map(|t| t.mode).collect();
        assert_eq!(modes, vec![Mode::Il, Mode::Rl]);
        assert!(r.training.iter().all(|t| t.graphs_per_s() > 0.0));
        assert_eq!(weights(&model), before, "training steps ran on a copy");
    }
}
