//! Quality and speed of [`solve`](super::solve) on oracle-like instances from a real city.
//!
//! An instance of N segments is a strongly connected region of the city ([`sampler::draw`]: a
//! breadth-first region from a random seed segment, largest SCC of the induced subgraph, 90–100%
//! of N segments), with docs/design.md §5 congestion (rho ~ U(0,1), entering v costs
//! t_v / max(1 - rho^3, 0.25)), pass counts uniform in 1..=k expanded into sites, and distinct
//! random starts. The default options are timed one instance at a time on one thread; the
//! reference is the best of several long runs (other seeds, a multiple of the iteration budget)
//! and of the default run itself, so a gap is never negative.

use super::{objective_cost, shortest_cycles, solve, Instance, Objective, SolverOptions};
use indicatif::ProgressBar;
use marvin_base::error::{Error, Result};
use marvin_graph::dataset::apsp::{all_pairs, Method};
use marvin_graph::dataset::sampler::{self, Buffers, CityIndex};
use marvin_graph::dataset::Edge;
use marvin_graph::graph::{self, road::RoadOptions};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::Serialize;
use std::path::PathBuf;
use std::time::{Duration, Instant};

/// Attempts at drawing one region before a size is given up.
const MAX_DRAWS: usize = 2_000;

/// What the report measures.
#[derive(Debug, Clone, PartialEq)]
pub struct QualityOptions {
    /// City extract the regions are drawn from.
    pub network: PathBuf,
    /// Instances per (size, fleet) cell.
    pub instances: usize,
    /// Seed of the instance draws (the solver runs with its default seed 0).
    pub seed: u64,
    /// Region sizes, segments.
    pub sizes: Vec<usize>,
    /// Fleet sizes.
    pub fleets: Vec<usize>,
    /// Pass counts are uniform in 1..=max_passes.
    pub max_passes: usize,
    /// Reference runs use this many times the default iteration budget.
    pub reference_factor: usize,
    /// Reference runs per instance (seeds 1..=n).
    pub reference_seeds: usize,
    /// The objective the instances are solved (and the gaps measured) under.
    pub objective: Objective,
}

impl Default for QualityOptions {
    /// Monaco, 5 instances per cell of {25, 50, 100} segments x {2, 5} vehicles, passes 1..=3,
    /// reference = best of 3 runs at 20x the budget.
    fn default() -> Self {
        QualityOptions {
            network: PathBuf::from("networks/monaco.osm.pbf"),
            instances: 5,
            seed: 0,
            sizes: vec![25, 50, 100],
            fleets: vec![2, 5],
            max_passes: 3,
            reference_factor: 20,
            reference_seeds: 3,
            objective: Objective::FleetHours,
        }
    }
}

/// One (size, fleet) cell of the report.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct QualityRow {
    /// Wanted region size, segments.
    pub segments: usize,
    /// Vehicles.
    pub vehicles: usize,
    /// Instances measured.
    pub instances: usize,
    /// Mean segments actually drawn.
    pub mean_segments: f64,
    /// Mean sites (segments times passes).
    pub mean_sites: f64,
    /// Mean wall time of the default solve, ms.
    pub mean_ms: f64,
    /// Slowest default solve, ms.
    pub max_ms: f64,
    /// Mean of cost / reference - 1.
    pub mean_gap: f64,
    /// Largest cost / reference - 1.
    pub max_gap: f64,
    /// Share of instances where the default run matches the reference (within 1e-9).
    pub matched: f64,
    /// Mean wall time of one reference run, ms.
    pub reference_ms: f64,
}

/// The whole report.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct QualityReport {
    /// City extract.
    pub network: String,
    /// Seed of the instance draws.
    pub seed: u64,
    /// Reference budget multiple.
    pub reference_factor: usize,
    /// Reference runs per instance.
    pub reference_seeds: usize,
    /// The objective.
    pub objective: Objective,
    /// One row per (size, fleet).
    pub rows: Vec<QualityRow>,
}

/// Draws an oracle-like instance of about `segments` segments from a city (see the module doc);
/// `None` when no region of that size is found or the fleet does not fit.
pub fn sample_instance(
    city: &CityIndex,
    segments: usize,
    vehicles: usize,
    max_passes: usize,
    rng: &mut ChaCha8Rng,
) -> Option<Instance> {
    let min = (segments * 9 / 10).max(vehicles).max(2);
    let mut buf = Buffers::new(city.len());
    let draw =
        (0..MAX_DRAWS).find_map(|_| sampler::draw(city, min, segments.max(min), rng, &mut buf))?;
    let nodes = &draw.nodes;
    let n = nodes.len();
    let mut local = vec![u32::MAX; city.len()];
    for (i, &g) in nodes.iter().enumerate() {
        local[g as usize] = i as u32;
    }
    let slow: Vec<f64> = (0..n)
        .map(|_| {
            let rho: f64 = rng.random();
            1.0 / (1.0 - rho.powi(3)).max(0.25)
        })
        .collect();
    let mut edges = Vec::new();
    let mut out = vec![Vec::new(); n];
    for (i, &g) in nodes.iter().enumerate() {
        for &(t, w) in &city.out[g as usize] {
            let j = local[t as usize];
            if j != u32::MAX {
                let weight_s = w * slow[j as usize];
                edges.push(Edge {
                    from: i as u32,
                    to: j,
                    weight_s,
                });
                out[i].push((j as usize, weight_s));
            }
        }
    }
    let cost = all_pairs(n, &edges, Method::Auto).dist;
    let cycle = shortest_cycles(&cost, &out).ok()?;
    let mut order: Vec<usize> = (0..n).collect();
    order.shuffle(rng);
    let starts = order.get(..vehicles)?.to_vec();
    let mut sites = Vec::new();
    for v in 0..n {
        let passes = rng.random_range(1..=max_passes.max(1));
        sites.extend(std::iter::repeat_n(v, passes));
    }
    Instance::new(cost, cycle, starts, sites).ok()
}

/// Runs the report (see the module doc); `progress` advances once per instance.
pub fn quality_report(
    opts: &QualityOptions,
    progress: Option<&ProgressBar>,
) -> Result<QualityReport> {
    if opts.instances == 0 || opts.reference_seeds == 0 || opts.reference_factor == 0 {
        return Err(Error::Invalid(
            "solver quality: instances, reference seeds and reference factor must be at least 1"
                .into(),
        ));
    }
    let g = graph::import(&opts.network, RoadOptions::default())?;
    let city = CityIndex::new(&g.graph);
    let mut rows = Vec::new();
    for (si, &segments) in opts.sizes.iter().enumerate() {
        for (fi, &vehicles) in opts.fleets.iter().enumerate() {
            let mut rng = ChaCha8Rng::seed_from_u64(
                opts.seed ^ ((si as u64) << 40) ^ ((fi as u64) << 32) ^ 0x5EED,
            );
            let mut times = Vec::new();
            let mut gaps = Vec::new();
            let mut ref_times = Vec::new();
            let (mut seg_sum, mut site_sum) = (0usize, 0usize);
            for _ in 0..opts.instances {
                let inst = sample_instance(&city, segments, vehicles, opts.max_passes, &mut rng)
                    .map(|i| i.with_objective(opts.objective))
                    .ok_or_else(|| {
                        Error::Invalid(format!(
                            "solver quality: {}: no strongly connected region of about {segments} \
                             segments for {vehicles} vehicles",
                            opts.network.display()
                        ))
                    })?;
                seg_sum += inst.n_locations();
                site_sum += inst.sites.len();
                let base = SolverOptions::for_instance(&inst);
                let t = Instant::now();
                let tours = solve(&inst, &base)?;
                let own = objective_cost(&inst, &tours.routes);
                times.push(t.elapsed().as_secs_f64() * 1e3);
                let long = SolverOptions {
                    max_iterations: base.max_iterations * opts.reference_factor,
                    max_work: base.max_work.saturating_mul(opts.reference_factor as u64),
                    time_limit: Duration::from_secs(3_600),
                    ..base.clone()
                };
                let refs: Vec<(f64, f64)> = (1..=opts.reference_seeds as u64)
                    .into_par_iter()
                    .map(|seed| {
                        let t = Instant::now();
                        let r = solve(&inst, &long.clone().with_seed(seed));
                        r.map(|r| {
                            (
                                objective_cost(&inst, &r.routes),
                                t.elapsed().as_secs_f64() * 1e3,
                            )
                        })
                    })
                    .collect::<Result<_>>()?;
                let best = refs.iter().map(|r| r.0).fold(own, f64::min);
                ref_times.extend(refs.iter().map(|r| r.1));
                gaps.push(own / best - 1.0);
                if let Some(p) = progress {
                    p.inc(1);
                }
            }
            let k = opts.instances as f64;
            rows.push(QualityRow {
                segments,
                vehicles,
                instances: opts.instances,
                mean_segments: seg_sum as f64 / k,
                mean_sites: site_sum as f64 / k,
                mean_ms: times.iter().sum::<f64>() / k,
                max_ms: times.iter().copied().fold(0.0, f64::max),
                mean_gap: gaps.iter().sum::<f64>() / k,
                max_gap: gaps.iter().copied().fold(0.0, f64::max),
                matched: gaps.iter().filter(|&&g| g <= 1e-9).count() as f64 / k,
                reference_ms: ref_times.iter().sum::<f64>() / ref_times.len().max(1) as f64,
            });
        }
    }
    Ok(QualityReport {
        network: opts.network.display().to_string(),
        seed: opts.seed,
        reference_factor: opts.reference_factor,
        reference_seeds: opts.reference_seeds,
        objective: opts.objective,
        rows,
    })
}
