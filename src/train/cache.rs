//! The IL cache: for each training graph, the hidden draws of its instance and the oracle's
//! tours under one objective, solved once and kept next to the dataset in
//! `DIR/il-cache-<seed>-<objective>.bin` (postcard).
//! Solving is the dear part of imitation (tens of milliseconds per graph), so a second run with
//! the same seed and settings starts training at once.

use crate::dataset::GraphRecord;
use crate::env::graph::EnvGraph;
use crate::env::passes::PassDist;
use crate::env::{Env, EpisodeSetup};
use crate::error::{Error, Result};
use crate::eval::TrafficKind;
use crate::fsutil::write_atomic;
use crate::objective::Objective;
use crate::solver::{self, SolverOptions};
use crate::traffic::Congestion;
use indicatif::ProgressBar;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Version of the cache layout.
pub const CACHE_VERSION: u32 = 3;

/// One solved training instance.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Solved {
    /// Dataset id of the graph.
    pub graph_id: u32,
    /// Start segment of each agent.
    pub starts: Vec<u32>,
    /// Passes each segment needs.
    pub passes: Vec<u32>,
    /// Congestion of each segment.
    pub rho: Vec<f64>,
    /// Each agent's tour as target segments (a segment appears once per pass it still needs).
    pub tours: Vec<Vec<u32>>,
    /// Planned tour cost, seconds.
    pub planned_s: f64,
}

impl Solved {
    /// The episode setup these draws describe.
    pub fn setup(&self) -> EpisodeSetup {
        EpisodeSetup {
            starts: self.starts.iter().map(|&s| s as usize).collect(),
            passes: self.passes.clone(),
            congestion: Congestion {
                rho: self.rho.clone(),
                step_flows: Vec::new(),
            },
        }
    }

    /// The teacher queues.
    pub fn teacher(&self) -> Vec<Vec<usize>> {
        self.tours
            .iter()
            .map(|t| t.iter().map(|&v| v as usize).collect())
            .collect()
    }
}

/// What a cache was made for; a cache for anything else is recomputed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CacheKey {
    /// Layout version.
    pub version: u32,
    /// Seed of the draws.
    pub seed: u64,
    /// Fleet size.
    pub agents: usize,
    /// Pass distribution.
    pub passes: String,
    /// Traffic model.
    pub traffic: TrafficKind,
    /// The objective the oracle solved for.
    pub objective: Objective,
    /// Identity of the dataset (its files' checksums): a regenerated dataset is another one.
    pub dataset: String,
    /// Version of the solver's search ([`crate::solver::SEARCH_VERSION`]).
    pub solver: u32,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
struct CacheFile {
    key: CacheKey,
    solved: Vec<Solved>,
}

/// Path of the cache for a seed and an objective.
pub fn cache_path(dataset: &Path, seed: u64, objective: Objective) -> PathBuf {
    dataset.join(format!("il-cache-{seed}-{objective}.bin"))
}

/// Seed of training instance `i`.
pub fn instance_seed(seed: u64, i: usize) -> u64 {
    super::mix(seed, i as u64, 0x11)
}

/// Draws instance `i` and solves it with full information under `objective`, like
/// [`crate::policy::Oracle`].
pub fn solve_instance(
    record: &GraphRecord,
    agents: usize,
    passes: PassDist,
    (traffic, objective): (TrafficKind, Objective),
    seed: u64,
    i: usize,
) -> Result<Solved> {
    let g = EnvGraph::from_record(record);
    let mut rng = ChaCha8Rng::seed_from_u64(instance_seed(seed, i));
    let model = traffic.model()?;
    let setup = EpisodeSetup::draw(&g, agents, passes, model.as_ref(), &mut rng)?;
    let env = Env::new(&g, setup.clone())?.with_objective(objective);
    let inst = crate::policy::oracle_instance(&env)?;
    let opts = SolverOptions::for_instance(&inst).with_seed(instance_seed(seed, i) ^ 1);
    let tours = solver::solve(&inst, &opts)?;
    Ok(Solved {
        graph_id: record.id,
        starts: setup.starts.iter().map(|&s| s as u32).collect(),
        passes: setup.passes.clone(),
        rho: setup.congestion.rho.clone(),
        tours: tours
            .routes
            .iter()
            .map(|r| r.iter().map(|&s| inst.sites[s] as u32).collect())
            .collect(),
        planned_s: tours.cost,
    })
}

/// Loads the cache, solving (in parallel) and saving whatever of the first `count` training
/// graphs it lacks.
pub fn load_or_build(
    dataset: &Path,
    train: &[GraphRecord],
    count: usize,
    key: CacheKey,
    progress: &ProgressBar,
) -> Result<Vec<Solved>> {
    let path = cache_path(dataset, key.seed, key.objective);
    let passes: PassDist = key.passes.parse()?;
    let mut solved: Vec<Solved> = match std::fs::read(&path) {
        Ok(bytes) => match postcard::from_bytes::<CacheFile>(&bytes) {
            Ok(f) if f.key == key => f.solved,
            _ => Vec::new(),
        },
        Err(_) => Vec::new(),
    };
    let count = count.min(train.len());
    if solved.len() >= count {
        solved.truncate(count);
        return Ok(solved);
    }
    let have = solved.len();
    progress.set_length((count - have) as u64);
    progress.set_message("oracle solving training instances");
    let fresh: Vec<Solved> = (have..count)
        .into_par_iter()
        .map(|i| {
            let settings = (key.traffic, key.objective);
            let r = solve_instance(&train[i], key.agents, passes, settings, key.seed, i);
            progress.inc(1);
            r
        })
        .collect::<Result<_>>()?;
    solved.extend(fresh);
    let bytes = postcard::to_stdvec(&CacheFile {
        key,
        solved: solved.clone(),
    })
    .map_err(|e| Error::Dataset {
        path: path.clone(),
        message: format!("cannot encode the IL cache: {e}"),
    })?;
    write_atomic(&path, &bytes)?;
    progress.finish_and_clear();
    Ok(solved)
}
