//! The IL cache: for each training graph, the hidden draws of its instance and the oracle's
//! tours under one objective, solved once and kept next to the dataset in
//! `DIR/il-cache-<seed>-<objective>.bin`.
//! Solving is the dear part of imitation (tens of milliseconds per graph), so a second run with
//! the same seed and settings starts training at once.
//!
//! The file is [`MAGIC`], the CRC-32 of the rest (4 bytes, little-endian), then the key and the
//! instances (postcard). A file whose checksum does not match is solved again (with a note on
//! stderr), never trained on; one that matches is still checked against the dataset's graphs
//! (every index inside its graph), and refused if it does not fit them.

use indicatif::ProgressBar;
use marvin_base::error::{Error, Result};
use marvin_base::fsutil::write_atomic;
use marvin_core::env::graph::EnvGraph;
use marvin_core::env::passes::PassDist;
use marvin_core::env::{Env, EpisodeSetup};
use marvin_core::eval::EpisodeTraffic;
use marvin_core::objective::Objective;
use marvin_core::solver::{self, SolverOptions};
use marvin_core::traffic::Congestion;
use marvin_graph::dataset::GraphRecord;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Version of the cache layout.
pub const CACHE_VERSION: u32 = 4;

/// First bytes of a cache file.
pub const MAGIC: &[u8; 16] = b"marvin-il-cache\n";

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
    pub traffic: EpisodeTraffic,
    /// The objective the oracle solved for.
    pub objective: Objective,
    /// Identity of the dataset (its files' checksums): a regenerated dataset is another one.
    pub dataset: String,
    /// Version of the solver's search ([`marvin_core::solver::SEARCH_VERSION`]).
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
/// [`marvin_core::policy::Oracle`].
pub fn solve_instance(
    record: &GraphRecord,
    agents: usize,
    passes: PassDist,
    (traffic, objective): (EpisodeTraffic, Objective),
    seed: u64,
    i: usize,
) -> Result<Solved> {
    let g = EnvGraph::from_record(record);
    let mut rng = ChaCha8Rng::seed_from_u64(instance_seed(seed, i));
    let model = traffic.model();
    let setup = EpisodeSetup::draw(&g, agents, passes, model.as_ref(), &mut rng)?;
    let env = Env::new(&g, setup.clone())?.with_objective(objective);
    let inst = marvin_core::policy::oracle_instance(&env)?;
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

/// Reads a cache file: `None` where there is none; an error naming the file where it is not a
/// whole cache of this layout (another layout, cut short, or a checksum that does not match).
pub fn read(path: &Path) -> Result<Option<(CacheKey, Vec<Solved>)>> {
    let bytes = match std::fs::read(path) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(Error::io(path, e)),
    };
    let bad = |message: String| Error::Dataset {
        path: path.to_path_buf(),
        message,
    };
    let Some(rest) = bytes.strip_prefix(MAGIC.as_slice()) else {
        return Err(bad("not an IL cache of this layout".into()));
    };
    let (Some(crc), Some(payload)) = (rest.get(..4), rest.get(4..)) else {
        return Err(bad("cut short before its checksum".into()));
    };
    let stored = u32::from_le_bytes([crc[0], crc[1], crc[2], crc[3]]);
    let got = crc32fast::hash(payload);
    if got != stored {
        return Err(bad(format!(
            "its contents do not match its checksum (crc32:{got:08x}, stored crc32:{stored:08x}): \
             the file is corrupt or was changed"
        )));
    }
    let f: CacheFile =
        postcard::from_bytes(payload).map_err(|e| bad(format!("cannot decode: {e}")))?;
    Ok(Some((f.key, f.solved)))
}

/// Writes a cache file atomically, with its checksum.
pub fn write(path: &Path, key: &CacheKey, solved: &[Solved]) -> Result<()> {
    let payload = postcard::to_stdvec(&CacheFile {
        key: key.clone(),
        solved: solved.to_vec(),
    })
    .map_err(|e| Error::Dataset {
        path: path.to_path_buf(),
        message: format!("cannot encode the IL cache: {e}"),
    })?;
    let mut bytes = Vec::with_capacity(MAGIC.len() + 4 + payload.len());
    bytes.extend_from_slice(MAGIC);
    bytes.extend_from_slice(&crc32fast::hash(&payload).to_le_bytes());
    bytes.extend_from_slice(&payload);
    write_atomic(path, &bytes)
}

/// Checks that every cached instance fits its training graph: the graph's id, one start and
/// one tour per vehicle, one pass count and congestion per segment, every segment index inside
/// the graph and every pass count one the distribution can draw. A cache that passes its
/// checksum but not this was not written by this marvin for this dataset.
fn check(
    path: &Path,
    solved: &[Solved],
    train: &[GraphRecord],
    agents: usize,
    passes: PassDist,
) -> Result<()> {
    let bad = |i: usize, message: String| Error::Dataset {
        path: path.to_path_buf(),
        message: format!(
            "instance {i}: {message}; the cache does not fit the dataset (delete it and it is \
             solved again)"
        ),
    };
    if solved.len() > train.len() {
        return Err(bad(
            train.len(),
            format!("the dataset has only {} training graphs", train.len()),
        ));
    }
    let max_passes = passes.max_value();
    for (i, (s, g)) in solved.iter().zip(train).enumerate() {
        let n = g.len();
        if s.graph_id != g.id {
            return Err(bad(
                i,
                format!("graph id {}, the dataset's graph is {}", s.graph_id, g.id),
            ));
        }
        if s.starts.len() != agents || s.tours.len() != agents {
            return Err(bad(
                i,
                format!(
                    "{} starts and {} tours for {agents} vehicles",
                    s.starts.len(),
                    s.tours.len()
                ),
            ));
        }
        if s.passes.len() != n || s.rho.len() != n {
            return Err(bad(
                i,
                format!(
                    "{} pass counts and {} congestion values for {n} segments",
                    s.passes.len(),
                    s.rho.len()
                ),
            ));
        }
        let outside = s
            .starts
            .iter()
            .chain(s.tours.iter().flatten())
            .find(|&&v| v as usize >= n);
        if let Some(v) = outside {
            return Err(bad(i, format!("segment {v} is outside its graph's 0..{n}")));
        }
        if let Some(p) = s.passes.iter().find(|&&p| !(1..=max_passes).contains(&p)) {
            return Err(bad(
                i,
                format!("pass count {p} is outside 1..={max_passes}"),
            ));
        }
        if let Some(r) = s.rho.iter().find(|r| !(r.is_finite() && **r >= 0.0)) {
            return Err(bad(
                i,
                format!("congestion {r} is not a finite number of at least 0"),
            ));
        }
        if !s.planned_s.is_finite() {
            return Err(bad(
                i,
                format!("planned cost {} is not finite", s.planned_s),
            ));
        }
    }
    Ok(())
}

/// Loads the cache, solving (in parallel) and saving whatever of the first `count` training
/// graphs it lacks. A cache for other settings is replaced; a damaged one is solved again,
/// saying so on stderr; one whose instances do not fit `train` is an error.
pub fn load_or_build(
    dataset: &Path,
    train: &[GraphRecord],
    count: usize,
    key: CacheKey,
    progress: &ProgressBar,
) -> Result<Vec<Solved>> {
    let path = cache_path(dataset, key.seed, key.objective);
    let passes: PassDist = key.passes.parse()?;
    let mut solved: Vec<Solved> = match read(&path) {
        Ok(Some((k, s))) if k == key => {
            check(&path, &s, train, key.agents, passes)?;
            s
        }
        Ok(_) => Vec::new(),
        Err(e) => {
            progress.suspend(|| {
                marvin_base::progress::warn(format!("note: {e}; solving its instances again"))
            });
            Vec::new()
        }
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
    write(&path, &key, &solved)?;
    progress.finish_and_clear();
    Ok(solved)
}
