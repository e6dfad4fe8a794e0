//! Datasets and graphs, read once per process and kept: an episode borrows its graph for as long
//! as Python holds it, so the graphs live for the process (`'static`), interned by the dataset's
//! canonical path and the graph's id. A Python process reads a handful of datasets of at most a
//! few thousand small graphs, which is what the CLI holds in memory for one command.
//!
//! [`Draw`] is everything that picks an episode, as `marvin eval` picks it: the graphs of a split
//! and bucket ([`eval::select_graphs`]), the graph of episode `e` ([`eval::episode_graph`]) and
//! its hidden draws ([`eval::episode_setup`]).

use crate::error::{invalid, Result};
use marvin_core::env::passes::PassDist;
use marvin_core::env::{check_agents, Env, Prior};
use marvin_core::eval;
use marvin_core::objective::Objective;
use marvin_core::traffic::EpisodeTraffic;
use marvin_graph::dataset::env_graph::EnvGraph;
use marvin_graph::dataset::{self, Dataset, GraphRecord, Split};
use pyo3::prelude::*;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

type Datasets = Mutex<HashMap<PathBuf, &'static Dataset>>;
type Graphs = Mutex<HashMap<(PathBuf, u32), &'static EnvGraph>>;

static DATASETS: std::sync::LazyLock<Datasets> = std::sync::LazyLock::new(Default::default);
static GRAPHS: std::sync::LazyLock<Graphs> = std::sync::LazyLock::new(Default::default);

/// The dataset in folder `dir`, read on first use.
fn dataset(dir: &Path) -> Result<(PathBuf, &'static Dataset)> {
    let key = dir
        .canonicalize()
        .map_err(|source| marvin_base::error::Error::Io {
            path: dir.to_path_buf(),
            source,
        })?;
    let mut cache = DATASETS.lock().unwrap_or_else(|p| p.into_inner());
    if let Some(&d) = cache.get(&key) {
        return Ok((key, d));
    }
    let d: &'static Dataset = Box::leak(Box::new(dataset::read(&key)?));
    cache.insert(key.clone(), d);
    Ok((key, d))
}

/// The environment graph of `record` of the dataset at `key`, built on first use.
fn graph(key: &Path, record: &GraphRecord) -> &'static EnvGraph {
    let mut cache = GRAPHS.lock().unwrap_or_else(|p| p.into_inner());
    cache
        .entry((key.to_path_buf(), record.id))
        .or_insert_with(|| Box::leak(Box::new(EnvGraph::from_record(record))))
}

/// What selects and draws episodes: the arguments of `marvin eval` less the methods.
#[derive(Debug, Clone)]
pub struct Draw {
    key: PathBuf,
    graphs: Vec<&'static GraphRecord>,
    /// Fleet size.
    pub agents: usize,
    /// Episodes the draws are spread over (`marvin eval --episodes`; default one per graph).
    pub episodes: usize,
    /// What the fleet is judged by.
    pub objective: Objective,
    traffic: EpisodeTraffic,
    passes: PassDist,
    /// Master seed.
    pub seed: u64,
}

impl Draw {
    /// Reads the dataset and checks the setting as `marvin eval` does before any episode.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        dataset: &Path,
        split: &str,
        max_size: usize,
        agents: usize,
        episodes: Option<usize>,
        objective: &str,
        traffic: &str,
        passes: &str,
        seed: u64,
    ) -> Result<Self> {
        // Cheap checks first: a typo should not cost a dataset load.
        let split: Split = split.parse()?;
        let objective: Objective = objective.parse()?;
        let traffic: EpisodeTraffic = traffic.parse()?;
        let passes: PassDist = passes.parse()?;
        if agents == 0 {
            return Err(invalid("agents must be at least 1"));
        }
        let (key, ds) = self::dataset(dataset)?;
        let graphs = eval::select_graphs(ds, split, max_size)?;
        let smallest = graphs.iter().map(|g| g.len()).min().unwrap_or(0);
        check_agents(smallest, agents)?;
        let episodes = episodes.unwrap_or(graphs.len());
        if episodes == 0 {
            return Err(invalid("episodes must be at least 1"));
        }
        Ok(Draw {
            key,
            graphs,
            agents,
            episodes,
            objective,
            traffic,
            passes,
            seed,
        })
    }

    /// Episode `e`: its graph and its hidden draws, exactly as `marvin eval` draws them.
    pub fn env(&self, e: usize) -> Result<Env<'static>> {
        if e >= self.episodes {
            return Err(invalid(format!(
                "episode {e} is out of range: this setting has {} episodes (0 to {})",
                self.episodes,
                self.episodes - 1
            )));
        }
        let record = self.graphs[eval::episode_graph(e, self.episodes, self.graphs.len())];
        let g = graph(&self.key, record);
        let traffic = self.traffic.model();
        let setup =
            eval::episode_setup(g, self.agents, self.passes, traffic.as_ref(), self.seed, e)?;
        Ok(Env::new(g, setup)?
            .with_objective(self.objective)
            .with_prior(Prior {
                passes: self.passes,
                traffic: self.traffic,
            }))
    }

    /// The largest graph of the selection, segments.
    pub fn max_segments(&self) -> usize {
        self.graphs.iter().map(|g| g.len()).max().unwrap_or(0)
    }
}

/// Number of episodes `marvin eval` runs by default on a split and bucket: one per graph.
#[pyfunction]
#[pyo3(signature = (dataset, split = "test", max_size = 25))]
pub fn episode_count(dataset: PathBuf, split: &str, max_size: usize) -> PyResult<usize> {
    let split: Split = split.parse().map_err(crate::error::Error::from)?;
    let (_, ds) = self::dataset(&dataset)?;
    Ok(eval::select_graphs(ds, split, max_size)
        .map_err(crate::error::Error::from)?
        .len())
}

type Scenarios = Mutex<HashMap<(PathBuf, &'static str), &'static ScenarioEpisode>>;

static SCENARIOS: std::sync::LazyLock<Scenarios> = std::sync::LazyLock::new(Default::default);

/// The episode of a scenario file under the built-in traffic model, as `marvin run --traffic
/// macro|none` runs it: the whole-city region, the fleet's draw placed on it, the scenario's
/// objective, prior and time limit (`marvin_sim::scenario::macro_episode`).
pub struct ScenarioEpisode {
    /// Its initial state.
    pub env: Env<'static>,
    /// The scenario's master seed (the policies' seeds derive from it).
    pub seed: u64,
}

/// The episode of scenario file `path` under `traffic`, built on first use and kept.
pub fn scenario(path: &Path, traffic: &str) -> Result<&'static ScenarioEpisode> {
    use marvin_sim::scenario::{macro_episode, Scenario};
    if traffic == "sumo" {
        return Err(invalid(
            "a stepped episode takes traffic=\"macro\" or \"none\"; a SUMO co-simulation is \
             marvin.env(scenario=FILE, traffic=\"sumo\") (marvin.sumo), or a whole run with \
             marvin.run_scenario",
        ));
    }
    let model: EpisodeTraffic = traffic.parse()?;
    let key = path
        .canonicalize()
        .map_err(|source| marvin_base::error::Error::Io {
            path: path.to_path_buf(),
            source,
        })?;
    let mut cache = SCENARIOS.lock().unwrap_or_else(|p| p.into_inner());
    if let Some(&s) = cache.get(&(key.clone(), model.name())) {
        return Ok(s);
    }
    let scenario = Scenario::load(&key)?;
    let region = scenario.region()?;
    let g: &'static EnvGraph = Box::leak(Box::new(region.env_graph()));
    // The macro model holds the whole region: the draw places on it as drawn.
    let placed = scenario.fleet_draw(&region)?.onto(&region, &region)?;
    let env = macro_episode(&scenario, model, g, &placed)?;
    let s: &'static ScenarioEpisode = Box::leak(Box::new(ScenarioEpisode {
        env,
        seed: scenario.seed,
    }));
    cache.insert((key, model.name()), s);
    Ok(s)
}
