//! Multi-vehicle closed-tour solver: the oracle and the re-planning baseline of docs/design.md §7.
//!
//! # Problem
//! Locations are road segments; `cost[(a, b)]` is the shortest time from a to b (entering b) and
//! `cycle[a]` the shortest time to leave a and come back into it. Every vehicle leaves its own
//! start and ends at its own end (its start unless [`Instance::with_ends`] says otherwise: the
//! re-planner plans from where the vehicles are back to their homes); every *site* (a location,
//! repeated once per required pass) is visited by exactly one vehicle. Costs are asymmetric, so
//! this is an asymmetric multi-depot multiple-TSP without capacities, under one of three
//! objectives ([`Objective`], chosen by [`Instance::with_objective`]):
//! - `fleet-hours`: the sum of the tour times ([`tour_cost`]); an unused vehicle costs nothing;
//! - `paper`: the same sum, with every route covering ⌊S/L⌋ or ⌈S/L⌉ of the S sites
//!   ([`crate::objective::Balance`]), as the original implementation's LKH-3 oracle does;
//! - `makespan`: the largest (time already spent, [`Instance::with_offsets`], + tour time),
//!   ties broken by the sum ([`Objective::search_key`]).
//!
//! [`objective_cost`] is the one definition of an instance's cost under its objective.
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
//! - *restarts*: which vehicles serve the sites is the stickiest decision (handing a whole tour
//!   to another vehicle is a long uphill walk for every move above), so the first restart
//!   constructs freely and the following ones start from a single vehicle serving everything,
//!   vehicles ordered by the cost of a greedy solo tour; the best restart wins.
//!
//! Under `paper` the balance rule holds throughout: recreate only grows a route while the rule
//! still lets every other route reach its share, and local-search moves that would break it are
//! not priced. Under `makespan` every insertion and move is priced by its change of the search
//! key (the largest finishing time is kept as the top three of the routes, so a move between two
//! routes is still O(1)). Only `fleet-hours` uses the single-vehicle restarts.
//!
//! Each restart is seeded from the options' seed and its index. The exact solver
//! ([`solve_exact`]) is Held–Karp per vehicle plus a subset-partition DP across vehicles, for
//! up to [`EXACT_MAX_SITES`] sites and every objective; the tests check that [`solve`] matches
//! it.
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

use crate::objective::Balance;
pub use crate::objective::Objective;
use marvin_base::error::{Error, Result};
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
    /// Start location of each vehicle.
    pub starts: Vec<usize>,
    /// Locations to visit, with repetition (one entry per required pass).
    pub sites: Vec<usize>,
    /// End location of each vehicle (its start unless set otherwise).
    pub ends: Vec<usize>,
    /// Time each vehicle has already spent, seconds (counts only under `makespan`).
    pub offsets: Vec<f64>,
    /// What the solver minimises.
    pub objective: Objective,
}

impl Instance {
    /// Builds a `fleet-hours` instance whose vehicles end where they start, none of them with
    /// time spent, and checks its shape ([`Instance::validate`]).
    pub fn new(
        cost: DMatrix<f64>,
        cycle: Vec<f64>,
        starts: Vec<usize>,
        sites: Vec<usize>,
    ) -> Result<Self> {
        let inst = Instance {
            cost,
            cycle,
            ends: starts.clone(),
            offsets: vec![0.0; starts.len()],
            starts,
            sites,
            objective: Objective::FleetHours,
        };
        inst.validate()?;
        Ok(inst)
    }

    /// The same instance under another objective.
    pub fn with_objective(mut self, objective: Objective) -> Self {
        self.objective = objective;
        self
    }

    /// The same instance with each vehicle ending at `ends[k]` instead of its start.
    pub fn with_ends(mut self, ends: Vec<usize>) -> Result<Self> {
        self.ends = ends;
        self.validate()?;
        Ok(self)
    }

    /// The same instance with the time each vehicle has already spent (seconds).
    pub fn with_offsets(mut self, offsets: Vec<f64>) -> Result<Self> {
        self.offsets = offsets;
        self.validate()?;
        Ok(self)
    }

    /// The balance rule in force, if any.
    pub fn balance(&self) -> Option<Balance> {
        self.objective.balance(self.sites.len(), self.starts.len())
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
        if self.ends.len() != self.starts.len() || self.offsets.len() != self.starts.len() {
            return Err(Error::Invalid(format!(
                "solver: {} vehicles but {} ends and {} time offsets",
                self.starts.len(),
                self.ends.len(),
                self.offsets.len()
            )));
        }
        if let Some((k, &e)) = self.ends.iter().enumerate().find(|(_, &e)| e >= n) {
            return Err(Error::Invalid(format!(
                "solver: end {e} of vehicle {k} is out of range (0..{n})"
            )));
        }
        if let Some((k, o)) = self
            .offsets
            .iter()
            .enumerate()
            .find(|(_, o)| !(o.is_finite() && **o >= 0.0))
        {
            return Err(Error::Invalid(format!(
                "solver: vehicle {k} has spent {o} s; it must be finite and non-negative"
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
    /// Sum of the vehicles' tour times, seconds ([`tour_cost`]), whatever the objective.
    pub cost: f64,
    /// Largest (time spent + tour time) over the vehicles, seconds ([`makespan`]).
    pub makespan: f64,
}

/// Version of the search: bumped whenever a change can alter the tours [`solve`] returns for a
/// given instance and seed, so that stored solutions (the imitation cache) are solved again.
pub const SEARCH_VERSION: u32 = 2;

/// Share of the iterations a `makespan` instance gets. Its routes are balanced, so each ruin
/// removes strings from several routes (under the sums one route often serves nearly all sites
/// and only one string can go) and an iteration costs about twice as much. Measured on the
/// n ≤ 100, 5-vehicle test graphs (docs/table1-baselines.md): all iterations 236 ms per episode
/// and a makespan of 620.6 s; three quarters 196 ms and 621.7 s (+0.18%).
pub const MAKESPAN_ITERATIONS: f64 = 0.75;

/// The work budget of every solve ([`SolverOptions::max_work`]; docs/design.md §7). Measured on
/// Monaco's re-planning (macro, 2-core x86_64): the first plan, 1,994 sites, does 3.1e9 in 10 s;
/// one of 1,042 sites 3.0e9 in 10 s (its third restart cut); one of 727 sites finishes all its
/// iterations at 3.3e9 in 4 s. So instances up to about 800 sites end on their iterations as
/// before, and a whole city's first plan gets about what the former 10 s clock gave it.
pub const MAX_WORK: u64 = 4_000_000_000;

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
    /// Work over all restarts (scanned move neighbourhoods and insertion positions): what
    /// bounds a whole city's solve, where the iterations would take minutes. Counted, not
    /// timed, so the result stays a function of the instance and the seed.
    pub max_work: u64,
    /// Wall-clock safety net over all restarts, far above what [`SolverOptions::max_work`]
    /// takes; only if it binds does the result depend on timing.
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
            max_work: MAX_WORK,
            time_limit: Duration::from_secs(120),
        }
    }

    /// Options for an instance: [`SolverOptions::for_size`] of its sites, with
    /// [`MAKESPAN_ITERATIONS`] of the iterations under `makespan`.
    pub fn for_instance(inst: &Instance) -> Self {
        let mut o = Self::for_size(inst.sites.len());
        if inst.objective == Objective::Makespan {
            o.max_iterations = (o.max_iterations as f64 * MAKESPAN_ITERATIONS) as usize;
        }
        o
    }

    /// The same options with another seed.
    pub fn with_seed(mut self, seed: u64) -> Self {
        self.seed = seed;
        self
    }
}

/// Tour time of vehicle `vehicle` driving `route` (site indices) and going to its end: the legs
/// start -> first site -> ... -> last site -> end, each [`Instance::leg`], except that a last
/// site at the end location needs no further leg (the vehicle is already there); an empty route
/// is the drive from start to end (nothing when they are the same).
///
/// # Panics
/// If `vehicle` or a site index is out of range; [`check_routes`] checks that first.
pub fn route_cost(inst: &Instance, vehicle: usize, route: &[usize]) -> f64 {
    let (start, end) = (inst.starts[vehicle], inst.ends[vehicle]);
    let mut total = 0.0;
    let mut at = start;
    for &s in route {
        let loc = inst.sites[s];
        total += inst.leg(at, loc);
        at = loc;
    }
    if at == end {
        total
    } else {
        total + inst.cost[(at, end)]
    }
}

/// Each vehicle's finishing time: time already spent plus [`route_cost`].
pub fn finish_times(inst: &Instance, routes: &[Vec<usize>]) -> Vec<f64> {
    routes
        .iter()
        .enumerate()
        .map(|(k, r)| inst.offsets[k] + route_cost(inst, k, r))
        .collect()
}

/// The largest finishing time ([`finish_times`]); 0 without vehicles.
pub fn makespan(inst: &Instance, routes: &[Vec<usize>]) -> f64 {
    Objective::Makespan.cost(&finish_times(inst, routes))
}

/// The instance's cost under its own objective ([`Objective::cost`] of the finishing times, less
/// the time already spent for the sums, so that `fleet-hours` and `paper` equal [`tour_cost`]).
pub fn objective_cost(inst: &Instance, routes: &[Vec<usize>]) -> f64 {
    match inst.objective {
        Objective::Makespan => makespan(inst, routes),
        Objective::Paper | Objective::FleetHours => tour_cost(inst, routes),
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
    if let Some(b) = inst.balance() {
        let lengths: Vec<usize> = routes.iter().map(Vec::len).collect();
        if !b.holds(&lengths) {
            return Err(Error::Invalid(format!(
                "solver: route lengths {lengths:?} break the balance rule ({} or {} sites each)",
                b.lo, b.hi
            )));
        }
    }
    Ok(())
}

pub use marvin_graph::dataset::apsp::{shortest_cycle_hops, shortest_cycles};

/// Solves an instance heuristically (see the module doc); the routes visit every site once.
pub fn solve(inst: &Instance, opts: &SolverOptions) -> Result<Tours> {
    inst.validate()?;
    let model = Model::new(inst)?;
    if inst.sites.is_empty() {
        return Ok(Tours::of(inst, vec![Vec::new(); inst.starts.len()]));
    }
    let deadline = Instant::now() + opts.time_limit;
    let best = search::solve_model(&model, opts, deadline);
    Ok(model.tours(inst, &best))
}

/// Solves an instance from a given solution (`routes`: site indices per vehicle, every site
/// exactly once, within the balance rule under `paper`): local search, then
/// `opts.max_iterations` annealed ruin-and-recreate steps. The rollout planner closes its
/// candidates this way from each world's own plan, so that the candidates' estimates differ by
/// the move and not by the noise of independent searches.
pub fn improve(inst: &Instance, routes: &[Vec<usize>], opts: &SolverOptions) -> Result<Tours> {
    check_routes(inst, routes)?;
    let model = Model::new(inst)?;
    if inst.sites.is_empty() {
        return Ok(Tours::of(inst, vec![Vec::new(); inst.starts.len()]));
    }
    let deadline = Instant::now() + opts.time_limit;
    let best = search::improve_routes(&model, routes, opts, deadline);
    Ok(model.tours(inst, &best))
}

impl Tours {
    /// Routes with their sum and makespan.
    pub fn of(inst: &Instance, routes: Vec<Vec<usize>>) -> Self {
        Tours {
            cost: tour_cost(inst, &routes),
            makespan: makespan(inst, &routes),
            routes,
        }
    }
}

/// Dense cost model over "visits": sites `0..S` and vehicle depots `S..S+V`, with the costs of
/// the locations actually used copied into a small row-major matrix (cache friendly, no a == b
/// branch in the hot loops). A depot's row holds the legs out of the vehicle's start and its
/// column the legs into the vehicle's end.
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
    /// The objective.
    pub objective: Objective,
    /// The balance rule (`paper` only).
    pub balance: Option<Balance>,
    /// Time each vehicle has already spent (read under `makespan` only).
    pub offset: Vec<f64>,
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
        // itself leg (the empty route) is the plain drive from start to end while a depot-to-
        // site leg at the start location costs the cycle.
        let from: Vec<usize> = locs
            .iter()
            .copied()
            .chain(inst.starts.iter().copied())
            .collect();
        let to: Vec<usize> = locs
            .iter()
            .copied()
            .chain(inst.ends.iter().copied())
            .collect();
        node.extend(u..u + v);
        let dim = u + v;
        let mut d = vec![0.0; dim * dim];
        for i in 0..dim {
            for j in 0..dim {
                let (a, b) = (from[i], to[j]);
                let value = if i == j && i < u {
                    // A site follows another site at its own location only when it needs
                    // several passes.
                    if mult[i] < 2 {
                        0.0
                    } else {
                        inst.cycle[a]
                    }
                } else if j >= u {
                    if i >= u && i != j {
                        // Depot-to-another-depot legs never occur in a route.
                        0.0
                    } else if a == b {
                        // A vehicle whose last site is its end is there already (see
                        // `route_cost`), and so is one that starts where it ends.
                        0.0
                    } else {
                        inst.cost[(a, b)]
                    }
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
        Ok(Model {
            s,
            v,
            dim,
            d,
            node,
            objective: inst.objective,
            balance: inst.balance(),
            offset: inst.offsets.clone(),
        })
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

    /// True under `makespan`, where moves are priced by the largest finishing time.
    #[inline]
    pub fn minmax(&self) -> bool {
        self.objective == Objective::Makespan
    }

    /// The search key of a solution whose routes cost `cost` ([`Objective::search_key`] of the
    /// finishing times; the sums leave the constant offsets out).
    pub fn score(&self, cost: &[f64]) -> f64 {
        let sum: f64 = cost.iter().sum();
        if self.minmax() {
            let max = cost
                .iter()
                .zip(&self.offset)
                .map(|(c, o)| c + o)
                .fold(0.0, f64::max);
            max + crate::objective::MAKESPAN_TIE * sum
        } else {
            sum
        }
    }

    /// Whether complete routes of these site counts keep the balance rule (always true without
    /// one).
    #[inline]
    pub fn lengths_ok(&self, a: usize, b: usize) -> bool {
        self.balance
            .is_none_or(|bal| (bal.lo..=bal.hi).contains(&a) && (bal.lo..=bal.hi).contains(&b))
    }

    /// Converts internal routes (depot sentinels at both ends) into [`Tours`].
    pub fn tours(&self, inst: &Instance, routes: &[Vec<u32>]) -> Tours {
        let routes: Vec<Vec<usize>> = routes
            .iter()
            .map(|r| r[1..r.len() - 1].iter().map(|&x| x as usize).collect())
            .collect();
        Tours::of(inst, routes)
    }
}

/// The largest finishing times of a solution, for pricing a move of one or two routes in O(1):
/// the three largest (offset + route cost) with their routes.
#[derive(Debug, Clone, Copy)]
pub(crate) struct TopFinish {
    top: [(f64, usize); 3],
}

impl TopFinish {
    /// The top three of `cost` plus the model's offsets.
    pub fn new(model: &Model, cost: &[f64]) -> Self {
        let mut top = [(0.0, usize::MAX); 3];
        for (k, c) in cost.iter().enumerate() {
            // Insertion into the sorted three: the displaced entry moves down.
            let mut item = (c + model.offset[k], k);
            for slot in top.iter_mut() {
                if slot.1 == usize::MAX || item.0 > slot.0 {
                    std::mem::swap(slot, &mut item);
                }
            }
        }
        TopFinish { top }
    }

    /// The largest finishing time (0 without vehicles).
    #[inline]
    pub fn max(&self) -> f64 {
        self.top[0].0
    }

    /// The largest finishing time over the routes other than `a` and `b` (0 when none is left).
    #[inline]
    pub fn max_except(&self, a: usize, b: usize) -> f64 {
        self.top
            .iter()
            .find(|(_, k)| *k != a && *k != b && *k != usize::MAX)
            .map_or(0.0, |t| t.0)
    }
}

/// Change of the search key when routes `a` and `b` (possibly equal) change cost from
/// `cost[a]`, `cost[b]` to `new_a`, `new_b`.
#[inline]
pub(crate) fn key_delta(
    model: &Model,
    top: &TopFinish,
    cost: &[f64],
    (a, new_a): (usize, f64),
    (b, new_b): (usize, f64),
) -> f64 {
    let sum_delta = if a == b {
        new_a - cost[a]
    } else {
        new_a + new_b - cost[a] - cost[b]
    };
    if !model.minmax() {
        return sum_delta;
    }
    let old_max = top.max();
    let mut new_max = top.max_except(a, b).max(new_a + model.offset[a]);
    if a != b {
        new_max = new_max.max(new_b + model.offset[b]);
    }
    new_max - old_max + crate::objective::MAKESPAN_TIE * sum_delta
}
