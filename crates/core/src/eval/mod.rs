//! `marvin eval`: methods against each other on the same hidden draws (paper Table 1).
//!
//! Each episode takes one graph of the chosen split and size bucket, draws the agents' starts,
//! the pass counts and the congestion once from its own seeded generator, and runs every method on
//! exactly those draws (asynchronous execution, as in the paper's evaluation). Episodes run in
//! parallel; each method's runtime is the wall-clock time of its whole episode, planning included.

use crate::env::passes::PassDist;
use crate::env::{check_agents, Env, EpisodeSetup, Execution};
use crate::objective::Objective;
use crate::policy::{Method, NoNetworks, Policy};
pub use crate::traffic::EpisodeTraffic;
use indicatif::ProgressBar;
use marvin_base::error::{Error, Result};
use marvin_graph::dataset::env_graph::EnvGraph;
use marvin_graph::dataset::{Dataset, GraphRecord, Split};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::time::Instant;

/// Everything that defines an evaluation; written into its JSON as `setting`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Setting {
    /// Dataset folder.
    pub dataset: String,
    /// Split evaluated.
    pub split: Split,
    /// Size bound: the test bucket of this bound, or graphs of at most this size elsewhere.
    pub max_size: usize,
    /// Fleet size.
    pub agents: usize,
    /// Methods, in report order.
    pub methods: Vec<Method>,
    /// Pass distribution (`uniform:3`, ...).
    pub passes: String,
    /// Traffic model.
    pub traffic: EpisodeTraffic,
    /// Episodes; `None` = one per selected graph.
    pub episodes: Option<usize>,
    /// Master seed.
    pub seed: u64,
    /// What the methods are judged by (reports written before objectives existed were
    /// `fleet-hours`).
    #[serde(default = "legacy_objective")]
    pub objective: Objective,
}

fn legacy_objective() -> Objective {
    Objective::FleetHours
}

/// One method's row of the table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MethodRow {
    /// Method name.
    pub name: String,
    /// Mean cost under the objective in force, hours (fleet-hours under `paper` and
    /// `fleet-hours`, the makespan under `makespan`).
    pub mean_cost_h: f64,
    /// Mean total travel time of the fleet, hours, whatever the objective.
    #[serde(default)]
    pub mean_fleet_hours: f64,
    /// Mean time until the last vehicle is home, hours, whatever the objective.
    #[serde(default)]
    pub mean_makespan_h: f64,
    /// Episodes in which some vehicle never left home.
    #[serde(default)]
    pub idle_episodes: usize,
    /// Half-width of the 95% confidence interval of the mean cost, hours.
    pub ci95_h: f64,
    /// Mean cost / oracle mean cost - 1 (`null` without an oracle row).
    pub gap: Option<f64>,
    /// Mean wall-clock time per episode, milliseconds.
    pub runtime_ms: f64,
    /// Wall-clock time per decision (all episodes' time over all their decisions), ms.
    #[serde(default)]
    pub ms_per_decision: f64,
    /// Mean Gini coefficient of the agents' times.
    pub gini: f64,
    /// Largest Gini coefficient seen.
    pub gini_max: f64,
    /// Episodes run.
    pub episodes: usize,
}

/// The method every other one is paired with: the bar a method has to clear is "cheaper than
/// re-planning".
pub const PAIRED_REFERENCE: Method = Method::Replan;

/// One method against [`PAIRED_REFERENCE`] on the same episodes. Both ran on identical draws,
/// so the per-episode difference removes the spread between graphs, which dominates the
/// independent intervals of the two means.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Paired {
    /// Method name.
    pub name: String,
    /// The method it is compared with.
    pub reference: String,
    /// Mean of (method cost − reference cost) over the episodes, hours.
    pub mean_diff_h: f64,
    /// Half-width of the 95% confidence interval of that mean, hours.
    pub ci95_h: f64,
    /// Share of episodes in which the method is strictly cheaper.
    pub cheaper: f64,
    /// Share of episodes in which the two cost the same (to 1 ms).
    pub tied: f64,
}

/// The result of `marvin eval`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Report {
    /// The arguments.
    pub setting: Setting,
    /// Cities of the evaluated graphs.
    pub cities: Vec<String>,
    /// Graphs selected.
    pub graphs: usize,
    /// Mean segments per selected graph.
    pub mean_segments: f64,
    /// One row per method.
    pub methods: Vec<MethodRow>,
    /// Every other method paired with [`PAIRED_REFERENCE`], when that was evaluated.
    #[serde(default)]
    pub paired: Vec<Paired>,
}

/// The graph of episode `e` of `episodes` over `graphs` selected graphs. Fewer episodes than
/// graphs are spread evenly over the selection, because a split is stored city by city: the
/// first 200 validation graphs would be nearly all one city. More episodes cycle through it.
pub fn episode_graph(e: usize, episodes: usize, graphs: usize) -> usize {
    if episodes < graphs {
        e * graphs / episodes
    } else {
        e % graphs.max(1)
    }
}

/// The graphs an evaluation runs on.
pub fn select_graphs(ds: &Dataset, split: Split, max_size: usize) -> Result<Vec<&GraphRecord>> {
    let graphs = ds.split(split);
    let chosen: Vec<&GraphRecord> = if split == Split::Test {
        graphs
            .iter()
            .filter(|g| g.bucket == Some(max_size as u32))
            .collect()
    } else {
        graphs.iter().filter(|g| g.len() <= max_size).collect()
    };
    if chosen.is_empty() {
        let mut buckets: Vec<u32> = graphs.iter().filter_map(|g| g.bucket).collect();
        buckets.sort_unstable();
        buckets.dedup();
        return Err(Error::Invalid(if split == Split::Test {
            format!(
                "the test split has no bucket of at most {max_size} segments (buckets: {buckets:?})"
            )
        } else {
            format!("the {split:?} split has no graph of at most {max_size} segments")
        }));
    }
    Ok(chosen)
}

/// Seed of one episode (and, with `salt`, of one method in it).
fn mix(seed: u64, episode: u64, salt: u64) -> u64 {
    // Not train::mix: the salt's rotation differs, and every published evaluation drew its
    // episodes with this one.
    marvin_base::seed::splitmix64(
        seed ^ episode.wrapping_mul(marvin_base::seed::GOLDEN) ^ salt.rotate_left(32),
    )
}

/// The hidden draws of episode `e` on `g` (starts, pass counts, congestion), from the episode's
/// own generator: what every method of `marvin eval` runs on, and what the Python environment
/// draws for the same `(seed, e)`.
pub fn episode_setup(
    g: &EnvGraph,
    agents: usize,
    passes: PassDist,
    traffic: &dyn crate::traffic::TrafficModel,
    seed: u64,
    e: usize,
) -> Result<EpisodeSetup> {
    let mut rng = ChaCha8Rng::seed_from_u64(mix(seed, e as u64, 0));
    EpisodeSetup::draw(g, agents, passes, traffic, &mut rng)
}

/// The seed of method `name` in episode `e`: by name, not by column, so that a method's numbers
/// do not depend on which other methods run beside it.
pub fn method_seed(seed: u64, e: usize, name: &str) -> u64 {
    mix(seed, e as u64, marvin_graph::dataset::fnv1a(name.bytes()))
}

/// Per-episode outcome of one method.
#[derive(Debug, Clone, Copy)]
struct Outcome {
    /// Under the objective in force.
    cost_h: f64,
    fleet_hours: f64,
    makespan_h: f64,
    runtime_ms: f64,
    decisions: usize,
    gini: f64,
    /// Some vehicle never left home.
    idle: bool,
}

/// Builds a method's policy for one episode.
pub type PolicyFactory<'a> = dyn Fn(&Method, u64) -> Result<Box<dyn Policy>> + Sync + 'a;

/// Runs an evaluation with the baselines.
pub fn run(ds: &Dataset, setting: &Setting, progress: &ProgressBar) -> Result<Report> {
    run_with(
        ds,
        setting,
        &|method, seed| method.build(seed, &NoNetworks),
        progress,
    )
}

/// Runs an evaluation with any policy factory (learned methods plug in here).
pub fn run_with(
    ds: &Dataset,
    setting: &Setting,
    factory: &PolicyFactory<'_>,
    progress: &ProgressBar,
) -> Result<Report> {
    let passes: PassDist = setting.passes.parse()?;
    let graphs = select_graphs(ds, setting.split, setting.max_size)?;
    let episodes = check_run(setting, &graphs, factory)?;
    let traffic = setting.traffic.model();
    let prior = crate::env::Prior {
        passes,
        traffic: setting.traffic,
    };
    progress.set_length(episodes as u64);
    let results: Vec<Vec<Outcome>> = (0..episodes)
        .into_par_iter()
        .map(|e| {
            let record = graphs[episode_graph(e, episodes, graphs.len())];
            let row = run_episode(record, e, setting, factory, prior, traffic.as_ref())?;
            progress.inc(1);
            Ok(row)
        })
        .collect::<Result<_>>()?;
    progress.finish_and_clear();

    let paired = paired_rows(setting, &results);
    let methods = method_rows(setting, &results);
    Ok(Report {
        setting: setting.clone(),
        cities: cities(&graphs),
        graphs: graphs.len(),
        mean_segments: graphs.iter().map(|g| g.len() as f64).sum::<f64>() / graphs.len() as f64,
        methods,
        paired,
    })
}

/// Refuses a setting that cannot run on the selected `graphs` before any episode starts
/// (every policy is built once, so a bad name fails before any work). Returns the number of
/// episodes.
fn check_run(
    setting: &Setting,
    graphs: &[&GraphRecord],
    factory: &PolicyFactory<'_>,
) -> Result<usize> {
    let smallest = graphs.iter().map(|g| g.len()).min().unwrap_or(0);
    check_agents(smallest, setting.agents)?;
    if setting.methods.is_empty() {
        return Err(Error::Invalid("no methods given".into()));
    }
    let episodes = setting.episodes.unwrap_or(graphs.len());
    if episodes == 0 {
        return Err(Error::Invalid("--episodes must be at least 1".into()));
    }
    for m in &setting.methods {
        if let Some(why) = m.unsupported(setting.objective) {
            return Err(Error::Invalid(why));
        }
        factory(m, 0)?;
    }
    Ok(episodes)
}

/// Episode `e` on `record`: one draw of the hidden state, then every method on it, in the
/// setting's order.
fn run_episode(
    record: &GraphRecord,
    e: usize,
    setting: &Setting,
    factory: &PolicyFactory<'_>,
    prior: crate::env::Prior,
    traffic: &dyn crate::traffic::TrafficModel,
) -> Result<Vec<Outcome>> {
    let g = EnvGraph::from_record(record);
    let setup = episode_setup(&g, setting.agents, prior.passes, traffic, setting.seed, e)?;
    let mut row = Vec::with_capacity(setting.methods.len());
    for method in &setting.methods {
        let seed = method_seed(setting.seed, e, &method.to_string());
        let mut policy = factory(method, seed)?;
        let t = Instant::now();
        let r = Env::new(&g, setup.clone())?
            .with_objective(setting.objective)
            .with_prior(prior)
            .run(policy.as_mut(), Execution::Async)?;
        row.push(Outcome {
            cost_h: r.objective_cost_h(),
            fleet_hours: r.cost_h,
            makespan_h: r.makespan_h,
            runtime_ms: t.elapsed().as_secs_f64() * 1e3,
            decisions: r.decisions,
            gini: r.gini,
            idle: r.agent_times_s.iter().any(|&t| t <= 0.0),
        });
    }
    Ok(row)
}

/// The mean of `xs`.
fn mean(xs: &[f64]) -> f64 {
    xs.iter().sum::<f64>() / xs.len() as f64
}

/// Half-width of the 95% confidence interval of the mean of `xs` (0 with fewer than two).
fn ci95(xs: &[f64]) -> f64 {
    if xs.len() < 2 {
        return 0.0;
    }
    let mu = mean(xs);
    let var = xs.iter().map(|c| (c - mu).powi(2)).sum::<f64>() / (xs.len() - 1) as f64;
    1.96 * (var / xs.len() as f64).sqrt()
}

/// Every other method against [`PAIRED_REFERENCE`] on the same episodes; none when the
/// reference did not run.
fn paired_rows(setting: &Setting, results: &[Vec<Outcome>]) -> Vec<Paired> {
    let Some(r) = setting.methods.iter().position(|m| *m == PAIRED_REFERENCE) else {
        return Vec::new();
    };
    (0..setting.methods.len())
        .filter(|&m| m != r)
        .map(|m| {
            let diff: Vec<f64> = results.iter().map(|e| e[m].cost_h - e[r].cost_h).collect();
            let share = |f: &dyn Fn(f64) -> bool| {
                diff.iter().filter(|&&d| f(d)).count() as f64 / diff.len() as f64
            };
            let tie = 1e-3 / 3600.0;
            Paired {
                name: setting.methods[m].to_string(),
                reference: PAIRED_REFERENCE.to_string(),
                mean_diff_h: mean(&diff),
                ci95_h: ci95(&diff),
                cheaper: share(&|d| d < -tie),
                tied: share(&|d| d.abs() <= tie),
            }
        })
        .collect()
}

/// One row per method, in the setting's order, each with its gap to the oracle when the
/// oracle ran.
fn method_rows(setting: &Setting, results: &[Vec<Outcome>]) -> Vec<MethodRow> {
    let mut rows: Vec<MethodRow> = setting
        .methods
        .iter()
        .enumerate()
        .map(|(m, name)| {
            let costs: Vec<f64> = results.iter().map(|r| r[m].cost_h).collect();
            let ginis: Vec<f64> = results.iter().map(|r| r[m].gini).collect();
            let of = |f: fn(&Outcome) -> f64| {
                mean(&results.iter().map(|r| f(&r[m])).collect::<Vec<_>>())
            };
            MethodRow {
                name: name.to_string(),
                mean_cost_h: mean(&costs),
                mean_fleet_hours: of(|o| o.fleet_hours),
                mean_makespan_h: of(|o| o.makespan_h),
                idle_episodes: results.iter().filter(|r| r[m].idle).count(),
                ci95_h: ci95(&costs),
                gap: None,
                runtime_ms: of(|o| o.runtime_ms),
                ms_per_decision: of(|o| o.runtime_ms)
                    / of(|o| o.decisions as f64).max(f64::MIN_POSITIVE),
                gini: mean(&ginis),
                gini_max: ginis.iter().copied().fold(0.0, f64::max),
                episodes: costs.len(),
            }
        })
        .collect();
    if let Some(oracle) = rows
        .iter()
        .find(|r| r.name == "oracle")
        .map(|r| r.mean_cost_h)
    {
        for r in &mut rows {
            r.gap = Some(r.mean_cost_h / oracle - 1.0);
        }
    }
    rows
}

/// The cities of `graphs`, sorted, each once.
fn cities(graphs: &[&GraphRecord]) -> Vec<String> {
    let mut cities: Vec<String> = graphs.iter().map(|g| g.city.clone()).collect();
    cities.sort();
    cities.dedup();
    cities
}

impl Report {
    /// The table as Markdown.
    pub fn markdown(&self) -> String {
        let s = &self.setting;
        let mut out = format!(
            "Objective: {} ({}) · cities: {} · split {:?} · n ≤ {} ({} graphs, {:.1} segments on average) · {} agents · passes {} · traffic {:?} · seed {}\n\n",
            s.objective,
            s.objective.describe(),
            self.cities.join(", "),
            s.split,
            s.max_size,
            self.graphs,
            self.mean_segments,
            s.agents,
            s.passes,
            s.traffic,
            s.seed
        );
        out.push_str(&format!(
            "| method | cost (h, {}) | ± 95% | gap | fleet-hours | makespan (h) | runtime (ms) | ms / decision | Gini (mean / max) | idle | episodes |\n",
            s.objective
        ));
        out.push_str("|---|---|---|---|---|---|---|---|---|---|---|\n");
        for r in &self.methods {
            out.push_str(&format!(
                "| {} | {:.3} | {:.3} | {} | {:.3} | {:.3} | {:.1} | {:.2} | {:.3} / {:.3} | {} | {} |\n",
                r.name,
                r.mean_cost_h,
                r.ci95_h,
                r.gap.map_or("–".into(), |g| format!("{:.1}%", g * 100.0)),
                r.mean_fleet_hours,
                r.mean_makespan_h,
                r.runtime_ms,
                r.ms_per_decision,
                r.gini,
                r.gini_max,
                r.idle_episodes,
                r.episodes
            ));
        }
        out.push_str("\nidle: episodes in which some vehicle never left home.\n");
        if !self.paired.is_empty() {
            out.push_str(&format!(
                "\nAgainst {} on the same episodes (paired difference of the costs, ± its 95% interval):\n\n",
                self.paired[0].reference
            ));
            let base = self
                .methods
                .iter()
                .find(|m| m.name == self.paired[0].reference)
                .map_or(0.0, |m| m.mean_cost_h);
            for p in &self.paired {
                let rel = if base > 0.0 {
                    format!(" ({:+.1}%)", p.mean_diff_h / base * 100.0)
                } else {
                    String::new()
                };
                out.push_str(&format!(
                    "- {}: {:+.4} h ± {:.4}{}, cheaper in {:.0}% of the episodes, tied in {:.0}%\n",
                    p.name,
                    p.mean_diff_h,
                    p.ci95_h,
                    rel,
                    p.cheaper * 100.0,
                    p.tied * 100.0
                ));
            }
        }
        out
    }
}
