//! Multi-vehicle closed-tour solver: the oracle and the re-planning baseline of SPEC §7.
//!
//! # Problem
//! Locations are road segments; `cost[(a, b)]` is the shortest time from a to b (entering b) and
//! `cycle[a]` the shortest time to leave a and come back into it. Every vehicle leaves its own
//! start and returns to it; every *site* (a location, repeated once per required pass) is visited
//! by exactly one vehicle; the objective is the sum of the tour times ([`tour_cost`] is the one
//! definition). Costs are asymmetric and an unused vehicle costs nothing, so this is an
//! asymmetric multi-depot multiple-TSP with a min-sum objective and no capacities.
//!
//! # Algorithm ([`solve`])
//! Slack-induction-by-string-removals ruin and recreate (Christiaens & Vanden Berghe, 2020) under
//! simulated annealing, with a deterministic local search on every new best solution:
//! - *construction*: greedy cheapest insertion of all sites in random order, then local search;
//! - *ruin*: remove a few strings (consecutive visits, sometimes with a preserved middle part)
//!   from routes near a random seed site, so that nearby visits of different vehicles are freed
//!   together;
//! - *recreate*: greedy cheapest insertion in a random / far-first / close-first order, skipping
//!   each position with a small "blink" probability so that insertion is not purely myopic;
//! - *acceptance*: simulated annealing whose temperature falls geometrically with the iteration
//!   count (not the clock), so that a given seed gives the same result whenever the iteration
//!   budget binds;
//! - *local search* ([`local_search`]): 2-opt* tail exchange between vehicles (no reversal, the
//!   right move for asymmetric costs), Or-opt (chains of 1–3 moved within or between routes, in
//!   either orientation), 1–1 exchange, and intra-route 2-opt whose reversal is priced edge by
//!   edge in the reversed direction.
//!
//! - *restarts*: which vehicles serve the sites is the stickiest decision (handing a whole tour
//!   to another vehicle is a long uphill walk for every move above), so the first restart
//!   constructs freely and the following ones start from a single vehicle serving everything,
//!   vehicles ordered by the cost of a greedy solo tour; the best restart wins. On Monaco regions
//!   this took the worst gap to the long-run reference from 7.4% to 0.
//!
//! Each restart is seeded from the options' seed and its index. The exact solver
//! ([`solve_exact`]) is Held–Karp per vehicle plus a subset-partition DP across vehicles, for
//! up to [`EXACT_MAX_SITES`] sites; the tests check that [`solve`] matches it.
//!
//! # Why hand-written
//! General VRP crates (e.g. `vrp-core`) model time windows, capacities and pragmatic JSON
//! formats we do not need, bring a large dependency tree into a 90-minute CI on two cores, and
//! work in integer or symmetric costs in places; the whole solver here is a few hundred lines,
//! dense-matrix based, and meets the speed and quality targets measured by [`quality_report`].

mod exact;
mod local_search;
pub mod quality;
mod search;

pub use exact::{solve_exact, EXACT_MAX_SITES};
pub use quality::{quality_report, QualityOptions, QualityReport, QualityRow};

use crate::error::{Error, Result};
use nalgebra::DMatrix;
use std::time::{Duration, Instant};

/// A multi-vehicle closed-tour problem over locations `0..cost.nrows()`.
#[derive(Debug, Clone, PartialEq)]
pub struct Instance {
    /// Travel time between locations (a != b), seconds: shortest path from a to b, entering b.
    pub cost: DMatrix<f64>,
    /// Per location: time to leave it and come back into it (shortest cycle); used between two
    /// sites at the same location, and from a start to a site at the start location.
    pub cycle: Vec<f64>,
    /// Start (and end) location of each vehicle.
    pub starts: Vec<usize>,
    /// Locations to visit, with repetition (one entry per required pass).
    pub sites: Vec<usize>,
}

impl Instance {
    /// Builds an instance and checks its shape ([`Instance::validate`]).
    pub fn new(
        cost: DMatrix<f64>,
        cycle: Vec<f64>,
        starts: Vec<usize>,
        sites: Vec<usize>,
    ) -> Result<Self> {
        let inst = Instance {
            cost,
            cycle,
            starts,
            sites,
        };
        inst.validate()?;
        Ok(inst)
    }

    /// Number of locations.
    pub fn n_locations(&self) -> usize {
        self.cycle.len()
    }

    /// Checks shapes and index ranges; the costs themselves are checked where the solver reads
    /// them (a city-sized matrix is mostly never read).
    pub fn validate(&self) -> Result<()> {
        let n = self.cost.nrows();
        if self.cost.ncols() != n {
            return Err(Error::Invalid(format!(
                "solver: cost matrix is {}x{}, it must be square",
                n,
                self.cost.ncols()
            )));
        }
        if self.cycle.len() != n {
            return Err(Error::Invalid(format!(
                "solver: {} cycle times for {} locations",
                self.cycle.len(),
                n
            )));
        }
        if let Some((k, &s)) = self.starts.iter().enumerate().find(|(_, &s)| s >= n) {
            return Err(Error::Invalid(format!(
                "solver: start {s} of vehicle {k} is out of range (0..{n})"
            )));
        }
        if let Some((i, &s)) = self.sites.iter().enumerate().find(|(_, &s)| s >= n) {
            return Err(Error::Invalid(format!(
                "solver: site {i} at location {s} is out of range (0..{n})"
            )));
        }
        if self.starts.is_empty() && !self.sites.is_empty() {
            return Err(Error::Invalid(format!(
                "solver: {} sites but no vehicle",
                self.sites.len()
            )));
        }
        Ok(())
    }

    /// Time of one leg from location a to location b: `cost[(a, b)]`, or `cycle[a]` when a == b.
    pub fn leg(&self, a: usize, b: usize) -> f64 {
        if a == b {
            self.cycle[a]
        } else {
            self.cost[(a, b)]
        }
    }
}

/// A solution: one route per vehicle.
#[derive(Debug, Clone, PartialEq)]
pub struct Tours {
    /// Per vehicle: site indices in visiting order (start and return are implicit).
    pub routes: Vec<Vec<usize>>,
    /// Sum of the vehicles' tour times, seconds ([`tour_cost`]).
    pub cost: f64,
}

/// Search effort of [`solve`].
#[derive(Debug, Clone, PartialEq)]
pub struct SolverOptions {
    /// Seed of the random choices; with the iteration budget binding, the result is a function
    /// of the instance and the seed alone.
    pub seed: u64,
    /// Ruin-and-recreate iterations per restart.
    pub max_iterations: usize,
    /// Independent runs (at least one); the best is returned.
    pub restarts: usize,
    /// Wall-clock safety net over all restarts; when it binds the result depends on timing.
    pub time_limit: Duration,
}

impl Default for SolverOptions {
    /// Defaults for a 50-site instance; prefer [`SolverOptions::for_size`].
    fn default() -> Self {
        Self::for_size(50)
    }
}

impl SolverOptions {
    /// Options sized for `n_sites` sites: budgets chosen so that 50 sites take well under 50 ms
    /// and 200 sites under 2 s on a laptop-class core (see `marvin bench solver`).
    pub fn for_size(n_sites: usize) -> Self {
        let n = n_sites.max(1);
        // Iterations grow with the size (more to rearrange) while each also gets dearer
        // (insertion is linear in the sites); three restarts cover the stickiest decision, which
        // vehicles serve the sites (see `search`).
        SolverOptions {
            seed: 0,
            max_iterations: (700 + 50 * n).min(50_000),
            restarts: 3,
            time_limit: Duration::from_secs(10),
        }
    }

    /// The same options with another seed.
    pub fn with_seed(mut self, seed: u64) -> Self {
        self.seed = seed;
        self
    }
}

/// Tour time of vehicle `vehicle` driving `route` (site indices) and returning home: the legs
/// start -> first site -> ... -> last site -> start, each [`Instance::leg`], except that a last
/// site at the start location needs no way home (the vehicle is already there).
///
/// # Panics
/// If `vehicle` or a site index is out of range; [`check_routes`] checks that first.
pub fn route_cost(inst: &Instance, vehicle: usize, route: &[usize]) -> f64 {
    let start = inst.starts[vehicle];
    let mut total = 0.0;
    let mut at = start;
    for &s in route {
        let loc = inst.sites[s];
        total += inst.leg(at, loc);
        at = loc;
    }
    if at == start {
        total
    } else {
        total + inst.cost[(at, start)]
    }
}

/// The objective: sum over vehicles of [`route_cost`]; an empty route costs 0.
///
/// # Panics
/// If there are more routes than vehicles or a site index is out of range; [`check_routes`]
/// checks that first.
pub fn tour_cost(inst: &Instance, routes: &[Vec<usize>]) -> f64 {
    routes
        .iter()
        .enumerate()
        .map(|(k, r)| route_cost(inst, k, r))
        .sum()
}

/// Checks that there is one route per vehicle and that every site is visited exactly once.
pub fn check_routes(inst: &Instance, routes: &[Vec<usize>]) -> Result<()> {
    if routes.len() != inst.starts.len() {
        return Err(Error::Invalid(format!(
            "solver: {} routes for {} vehicles",
            routes.len(),
            inst.starts.len()
        )));
    }
    let mut seen = vec![false; inst.sites.len()];
    for (k, r) in routes.iter().enumerate() {
        for &s in r {
            match seen.get_mut(s) {
                None => {
                    return Err(Error::Invalid(format!(
                        "solver: route {k} visits site {s}, out of range (0..{})",
                        inst.sites.len()
                    )))
                }
                Some(true) => {
                    return Err(Error::Invalid(format!("solver: site {s} is visited twice")))
                }
                Some(v) => *v = true,
            }
        }
    }
    if let Some(s) = seen.iter().position(|&v| !v) {
        return Err(Error::Invalid(format!("solver: site {s} is never visited")));
    }
    Ok(())
}

/// Shortest cycle through every location: `cycle[v]` = min over out-edges v -> u of
/// (w(v -> u) + cost[(u, v)]), where w is the time to enter u; infinite when v has no way back.
pub fn shortest_cycles(cost: &DMatrix<f64>, out_edges: &[Vec<(usize, f64)>]) -> Result<Vec<f64>> {
    let n = cost.nrows();
    if cost.ncols() != n || out_edges.len() != n {
        return Err(Error::Invalid(format!(
            "shortest_cycles: cost matrix is {}x{} but there are {} adjacency lists",
            n,
            cost.ncols(),
            out_edges.len()
        )));
    }
    let mut out = vec![f64::INFINITY; n];
    for (v, edges) in out_edges.iter().enumerate() {
        for &(u, w) in edges {
            if u >= n {
                return Err(Error::Invalid(format!(
                    "shortest_cycles: edge {v} -> {u} leaves the {n} locations"
                )));
            }
            // A self-loop has cost[(v, v)] = 0 and is a cycle of its own weight.
            let back = if u == v { 0.0 } else { cost[(u, v)] };
            out[v] = out[v].min(w + back);
        }
    }
    Ok(out)
}

/// Solves an instance heuristically (see the module doc); the routes visit every site once.
pub fn solve(inst: &Instance, opts: &SolverOptions) -> Result<Tours> {
    inst.validate()?;
    let model = Model::new(inst)?;
    if inst.sites.is_empty() {
        return Ok(Tours {
            routes: vec![Vec::new(); inst.starts.len()],
            cost: 0.0,
        });
    }
    let deadline = Instant::now() + opts.time_limit;
    let best = search::solve_model(&model, opts, deadline);
    Ok(model.tours(inst, &best))
}

/// Dense cost model over "visits": sites `0..S` and vehicle depots `S..S+V`, with the costs of
/// the locations actually used copied into a small row-major matrix (cache friendly, no a == b
/// branch in the hot loops).
#[derive(Debug, Clone)]
pub(crate) struct Model {
    /// Sites.
    pub s: usize,
    /// Vehicles.
    pub v: usize,
    /// Matrix dimension: distinct site locations plus one row per depot.
    dim: usize,
    /// Row-major `dim x dim` leg times.
    d: Vec<f64>,
    /// Matrix row of every visit (sites then depots).
    node: Vec<usize>,
}

impl Model {
    /// Builds the model; fails on a non-finite or negative cost that the solver would need.
    pub fn new(inst: &Instance) -> Result<Self> {
        let n = inst.n_locations();
        let (s, v) = (inst.sites.len(), inst.starts.len());
        let mut slot = vec![usize::MAX; n];
        let mut locs = Vec::new();
        let mut mult = Vec::new();
        let mut node = Vec::with_capacity(s + v);
        for &l in &inst.sites {
            if slot[l] == usize::MAX {
                slot[l] = locs.len();
                locs.push(l);
                mult.push(0usize);
            }
            mult[slot[l]] += 1;
            node.push(slot[l]);
        }
        let u = locs.len();
        // Depots get their own rows even when a site shares the location, so that a depot-to-
        // itself leg (the empty route) can cost 0 while a depot-to-site leg costs the cycle.
        let all: Vec<usize> = locs
            .iter()
            .copied()
            .chain(inst.starts.iter().copied())
            .collect();
        node.extend(u..u + v);
        let dim = u + v;
        let mut d = vec![0.0; dim * dim];
        for i in 0..dim {
            for j in 0..dim {
                let (a, b) = (all[i], all[j]);
                let value = if i == j {
                    if i >= u || mult[i] < 2 {
                        // Never needed: a depot-to-itself leg is the empty route, and a site
                        // never follows itself.
                        0.0
                    } else {
                        inst.cycle[a]
                    }
                } else if j >= u && (i >= u || a == b) {
                    // Depot-to-depot legs never occur in a route, and a vehicle whose last
                    // site is its start is home already (see `route_cost`).
                    0.0
                } else {
                    inst.leg(a, b)
                };
                if !(value.is_finite() && value >= 0.0) {
                    return Err(Error::Invalid(format!(
                        "solver: travel time from location {a} to {b} is {value}; it must be \
                         finite and non-negative (is every location in one strongly connected \
                         component?)"
                    )));
                }
                d[i * dim + j] = value;
            }
        }
        Ok(Model { s, v, dim, d, node })
    }

    /// Visit id of vehicle k's depot.
    #[inline]
    pub fn depot(&self, k: usize) -> u32 {
        (self.s + k) as u32
    }

    /// True when two visits are at the same matrix row (same location, or the same depot).
    #[inline]
    pub fn same_place(&self, a: u32, b: u32) -> bool {
        self.node[a as usize] == self.node[b as usize]
    }

    /// Leg time between two visits.
    #[inline(always)]
    pub fn c(&self, a: u32, b: u32) -> f64 {
        self.d[self.node[a as usize] * self.dim + self.node[b as usize]]
    }

    /// Cost of a route written with its depot at both ends.
    pub fn route_cost(&self, r: &[u32]) -> f64 {
        r.windows(2).map(|w| self.c(w[0], w[1])).sum()
    }

    /// Converts internal routes (depot sentinels at both ends) into [`Tours`].
    pub fn tours(&self, inst: &Instance, routes: &[Vec<u32>]) -> Tours {
        let routes: Vec<Vec<usize>> = routes
            .iter()
            .map(|r| r[1..r.len() - 1].iter().map(|&x| x as usize).collect())
            .collect();
        let cost = tour_cost(inst, &routes);
        Tours { routes, cost }
    }
}
