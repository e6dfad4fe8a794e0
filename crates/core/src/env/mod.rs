//! The mapping environment of docs/design.md §5–6: hidden pass counts and congestion, what each
//! agent knows, shortest-path driving where every entered segment is a pass, synchronous and
//! asynchronous execution, the return to the start, costs and load balance.
//!
//! A decision is executed whole: the agent drives the shortest path (by the times it believes:
//! free flow until a segment's congestion has been observed by anyone) to its target, and each
//! segment it enters is one pass, which reveals that segment's congestion and whether it is now
//! fully mapped. In asynchronous mode the next agent to decide is the one with the lowest clock;
//! in synchronous mode agents decide in turn.

pub use marvin_graph::dataset::env_graph as graph;
pub mod passes;
pub mod prior;

use crate::objective::Objective;
use crate::traffic::{Congestion, TrafficModel};
use graph::EnvGraph;
use marvin_base::error::{Error, Result};
use marvin_graph::dataset::apsp::{dijkstra, HeapEntry};
use passes::PassDist;
pub use prior::Prior;
use rand::seq::index::sample;
use rand_chacha::ChaCha8Rng;
use std::collections::BinaryHeap;

/// A decentralised fleet policy: what an episode asks for the next target of a vehicle (the
/// baselines, the planners and MARVIN are in `policy` and `marvin_model`).
pub trait Policy {
    /// Name in reports.
    fn name(&self) -> &str;

    /// Called once when an episode starts (agents on their start segments).
    fn reset(&mut self, _env: &Env<'_>) -> Result<()> {
        Ok(())
    }

    /// The next target segment of `agent` (not yet fully mapped), or `None` to retire it: it will
    /// only drive home at the end.
    fn act(&mut self, env: &Env<'_>, agent: usize) -> Result<Option<usize>>;

    /// Called after `agent` reached its target (a learned policy broadcasts its message here).
    fn observe(&mut self, _env: &Env<'_>, _agent: usize) {}

    /// True if the policy knows the hidden state; the environment then routes its agents by the
    /// true travel times instead of the believed ones.
    fn full_information(&self) -> bool {
        false
    }

    /// Whether `agent` waits where it is for the rest of the fleet instead of deciding now (the
    /// round-based re-planner between its rounds). [`Env::run`] passes over a waiting agent
    /// while another can decide, and asks it all the same when every working agent waits.
    /// Waiting costs no time: an agent's clock is its travel. Drivers that cannot hold a vehicle
    /// back (SUMO, a Python agent stepping the episode) never ask.
    fn waits(&self, _env: &Env<'_>, _agent: usize) -> bool {
        false
    }
}

/// Number of node features per agent without the communication channels (docs/design.md §6): the
/// columns of the `paper` inputs.
pub const NODE_FEATURES: usize = 10;

/// The `paper` columns plus "home" (the `home` inputs, the default network's).
pub const HOME_FEATURES: usize = NODE_FEATURES + 1;

/// The `home` columns plus what the fleet knows and where it is: "mapped" and
/// "nearer_other" (the `fleet` inputs).
pub const FLEET_FEATURES: usize = HOME_FEATURES + 2;

/// The `fleet` columns plus two of route structure: "home_distance" and "next_unmapped" (the
/// `route` inputs).
pub const ROUTE_FEATURES: usize = FLEET_FEATURES + 2;

/// The `route` columns plus two of the re-planner's plan: "plan_next" and "plan_order" (the
/// `plan` inputs). [`Env::observe_into`] leaves them zero; the re-planner's plan hint (`policy::PlanHint`)
/// fills them, since the plan is the policy's state, not the environment's.
pub const PLAN_FEATURES: usize = ROUTE_FEATURES + 2;

/// Column of "plan_next" in a [`PLAN_FEATURES`]-wide row; "plan_order" is the next one.
pub const PLAN_NEXT: usize = ROUTE_FEATURES;

/// Names of the observation columns, in order; the first [`NODE_FEATURES`] are the paper's, the
/// first [`HOME_FEATURES`] the `home` inputs', the first [`FLEET_FEATURES`] the `fleet` inputs',
/// the first [`ROUTE_FEATURES`] the `route` inputs'.
pub const FEATURE_NAMES: [&str; PLAN_FEATURES] = [
    "in_weight_sum",
    "out_weight_sum",
    "in_degree",
    "out_degree",
    "agent_here",
    "unexplored_by_agent",
    "visited_not_mapped",
    "distance_from_agent",
    "traffic",
    "adjacent_to_agent",
    "home",
    "mapped",
    "nearer_other",
    "home_distance",
    "next_unmapped",
    "plan_next",
    "plan_order",
];

/// The hidden draws of one episode, shared by every method evaluated on it.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeSetup {
    /// Start segment of each agent (distinct).
    pub starts: Vec<usize>,
    /// Passes each segment needs in total (>= 1).
    pub passes: Vec<u32>,
    /// Congestion of each segment.
    pub congestion: Congestion,
}

impl EpisodeSetup {
    /// Draws starts, pass counts and congestion.
    pub fn draw(
        g: &EnvGraph,
        agents: usize,
        dist: PassDist,
        traffic: &dyn TrafficModel,
        rng: &mut ChaCha8Rng,
    ) -> Result<Self> {
        check_agents(g.n, agents)?;
        let starts = sample(rng, g.n, agents).into_vec();
        let passes = (0..g.n).map(|_| dist.sample(rng)).collect();
        let congestion = traffic.congestion(g, rng)?;
        Ok(EpisodeSetup {
            starts,
            passes,
            congestion,
        })
    }
}

/// Rejects fleets that cannot start on distinct segments.
pub fn check_agents(n: usize, agents: usize) -> Result<()> {
    if agents == 0 {
        return Err(Error::Invalid("the fleet needs at least one agent".into()));
    }
    if agents > n {
        return Err(Error::Invalid(format!(
            "{agents} agents cannot start on distinct segments of a {n}-segment graph"
        )));
    }
    Ok(())
}

/// Synchronous (training) or asynchronous (evaluation) execution.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Execution {
    /// Agents decide in turn, whatever their clocks.
    Sync,
    /// The agent with the lowest clock decides next.
    Async,
}

/// What one episode cost.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeResult {
    /// The objective the episode was run under.
    pub objective: Objective,
    /// Total travel time of the fleet including the return (fleet-hours), hours.
    pub cost_h: f64,
    /// Time until the last vehicle was home, hours.
    pub makespan_h: f64,
    /// Travel time of each agent including its return, seconds.
    pub agent_times_s: Vec<f64>,
    /// Gini coefficient of the agents' times.
    pub gini: f64,
    /// Decisions taken.
    pub decisions: usize,
    /// Segments entered, return included.
    pub segments_driven: usize,
    /// Segments entered by each agent in order, starting with its start segment.
    pub routes: Vec<Vec<usize>>,
    /// The agent's clock, seconds, when it had driven each segment of `routes` (the pass
    /// counts then; 0 for the start).
    pub route_times_s: Vec<Vec<f64>>,
    /// Segments left unmapped (0 unless a time limit stopped the fleet first).
    pub unmapped: usize,
    /// Per agent: stopped by the time limit away from home (it did not drive back).
    pub stopped: Vec<bool>,
}

impl EpisodeResult {
    /// The episode's cost under its objective ([`Objective::cost`] of the agents' times), hours.
    pub fn objective_cost_h(&self) -> f64 {
        self.objective.cost(&self.agent_times_s) / 3600.0
    }
}

/// Gini coefficient of non-negative loads: 0 when equal, towards 1 when one agent does all.
pub fn gini(x: &[f64]) -> f64 {
    let total: f64 = x.iter().sum();
    if x.len() < 2 || total <= 0.0 {
        return 0.0;
    }
    let mut diff = 0.0;
    for a in x {
        for b in x {
            diff += (a - b).abs();
        }
    }
    diff / (2.0 * x.len() as f64 * total)
}

type HeapItem = HeapEntry<usize>;

/// Reusable Dijkstra buffers, so that driving allocates nothing per decision.
#[derive(Debug, Clone, Default)]
struct Scratch {
    dist: Vec<f64>,
    prev: Vec<usize>,
    heap: BinaryHeap<HeapItem>,
    path: Vec<usize>,
}

/// One episode in progress.
#[derive(Debug, Clone)]
pub struct Env<'g> {
    g: &'g EnvGraph,
    setup: EpisodeSetup,
    factor: Vec<f64>,
    remaining: Vec<u32>,
    made: Vec<u32>,
    mapped: Vec<bool>,
    unmapped: usize,
    observed: Vec<bool>,
    visited: Vec<Vec<bool>>,
    pos: Vec<usize>,
    clock: Vec<f64>,
    retired: Vec<bool>,
    routes: Vec<Vec<usize>>,
    route_times: Vec<Vec<f64>>,
    decisions: usize,
    scratch: Scratch,
    static_max: [f64; 4],
    objective: Objective,
    time_limit: Option<f64>,
    prior: Prior,
    /// Per segment, the time (the externally driven simulation's clock) until which it is
    /// reported blocked; `None` when it is not.
    blocked_until: Vec<Option<f64>>,
    /// Segments not yet mapped and not blocked.
    open: usize,
}

/// What the fleet adds to the believed time of entering a blocked segment, seconds: routes go
/// around it wherever the graph allows, and still exist where it is the only way.
pub const BLOCKED_PENALTY_S: f64 = 1.0e6;

impl<'g> Env<'g> {
    /// Starts an episode: every agent on its start segment, which counts as one pass. The
    /// objective is `fleet-hours` unless [`Env::with_objective`] says otherwise.
    pub fn new(g: &'g EnvGraph, setup: EpisodeSetup) -> Result<Self> {
        check_agents(g.n, setup.starts.len())?;
        if setup.passes.len() != g.n || setup.congestion.rho.len() != g.n {
            return Err(Error::Invalid(format!(
                "episode setup is for {} segments, the graph has {}",
                setup.passes.len(),
                g.n
            )));
        }
        if let Some(&s) = setup.starts.iter().find(|&&s| s >= g.n) {
            return Err(Error::Invalid(format!(
                "start segment {s} is not in the graph"
            )));
        }
        let agents = setup.starts.len();
        let mut static_max = [0.0f64; 4];
        for (c, m) in static_max.iter_mut().enumerate() {
            *m = g.static_features.column(c).max();
        }
        let mut env = Env {
            g,
            factor: setup.congestion.factors(),
            remaining: setup.passes.clone(),
            made: vec![0; g.n],
            mapped: vec![false; g.n],
            unmapped: g.n,
            observed: vec![false; g.n],
            visited: vec![vec![false; g.n]; agents],
            pos: setup.starts.clone(),
            clock: vec![0.0; agents],
            retired: vec![false; agents],
            routes: setup.starts.iter().map(|&s| vec![s]).collect(),
            route_times: vec![vec![0.0]; agents],
            decisions: 0,
            scratch: Scratch::default(),
            static_max,
            setup,
            objective: Objective::FleetHours,
            time_limit: None,
            prior: Prior::default(),
            blocked_until: vec![None; g.n],
            open: g.n,
        };
        for a in 0..agents {
            let s = env.pos[a];
            env.pass(a, s);
        }
        Ok(env)
    }

    /// The same episode judged by another objective (policies read it: the balanced oracle and
    /// re-planner, and whether a learned policy may retire an agent).
    pub fn with_objective(mut self, objective: Objective) -> Self {
        self.objective = objective;
        self
    }

    /// The same episode with a time limit, seconds: an agent whose clock has reached it takes
    /// no more decisions and stays where it is (the decision it was on when the limit passed
    /// is finished); when every working agent is stopped the episode ends with segments
    /// unmapped. Agents that were not stopped still drive home. What `max_time_s` means for a
    /// scenario under the macroscopic model.
    pub fn with_time_limit(mut self, limit_s: f64) -> Self {
        self.time_limit = Some(limit_s);
        self
    }

    /// The same episode with the distributions its hidden state was drawn from (public
    /// knowledge: what the rollout planner and the expected-cost re-planner sample from).
    pub fn with_prior(mut self, prior: Prior) -> Self {
        self.prior = prior;
        self
    }

    /// The distributions the hidden state was drawn from ([`Prior::default`] unless set).
    pub fn prior(&self) -> Prior {
        self.prior
    }

    /// Passes the fleet has made on `v` so far (public knowledge: every vehicle knows what it
    /// drove, and an unmapped segment's passes all came back "not done").
    pub fn passes_made(&self, v: usize) -> u32 {
        self.made[v]
    }

    /// Whether any agent has driven `v` (its congestion is then known).
    pub fn is_observed(&self, v: usize) -> bool {
        self.observed[v]
    }

    /// The objective the episode is judged by (public knowledge).
    pub fn objective(&self) -> Objective {
        self.objective
    }

    /// The static graph.
    pub fn graph(&self) -> &'g EnvGraph {
        self.g
    }

    /// Number of agents.
    pub fn agents(&self) -> usize {
        self.pos.len()
    }

    /// Whether a segment is fully mapped (known to the whole fleet).
    pub fn is_mapped(&self, v: usize) -> bool {
        self.mapped[v]
    }

    /// Segments not yet fully mapped.
    pub fn unmapped_count(&self) -> usize {
        self.unmapped
    }

    /// Whether another vehicle that has not retired is strictly nearer to `v` than `agent`, by
    /// free-flow time from the segments they are on (the observation's "nearer_other").
    pub fn other_is_nearer(&self, agent: usize, v: usize) -> bool {
        let mine = self.g.dense_s(self.pos[agent], v);
        (0..self.agents())
            .any(|a| a != agent && !self.retired[a] && self.g.dense_s(self.pos[a], v) < mine)
    }

    /// Free-flow time from `v` to the nearest other segment not yet fully mapped (the
    /// observation's "next_unmapped"), 0 when none is left: what comes after `v` on a route.
    pub fn next_unmapped_s(&self, v: usize) -> f64 {
        self.nearest_other_unmapped(v).map_or(0.0, |(_, d)| d)
    }

    /// The unmapped segment other than `v` nearest to it, and the free-flow time to it.
    fn nearest_other_unmapped(&self, v: usize) -> Option<(usize, f64)> {
        self.unmapped()
            .filter(|&u| u != v)
            .map(|u| (u, self.g.dense_s(v, u)))
            .filter(|(_, d)| d.is_finite())
            .min_by(|a, b| a.1.total_cmp(&b.1))
    }

    /// Writes "next_unmapped" scaled by its maximum into `cells[v * stride]` for every segment
    /// v: [`Self::next_unmapped_s`] for all segments at once.
    /// The loop runs over the target u outside and the segment v inside because D is stored
    /// column-major, so the inner loop reads one column of D contiguously and has no branch
    /// (u's own cell is put back afterwards instead of skipped). A row-wise loop, measured once
    /// at n = 1000, added about a fifth to the time of a decision.
    fn next_unmapped_into(&self, cells: &mut [f32], stride: usize) {
        for cell in cells.iter_mut().step_by(stride) {
            *cell = f32::INFINITY;
        }
        for u in self.unmapped() {
            let own = cells[u * stride];
            let to_u = self.g.dist_s.column(u);
            for (cell, &d) in cells.iter_mut().step_by(stride).zip(to_u.iter()) {
                *cell = cell.min(d as f32);
            }
            cells[u * stride] = own;
        }
        for cell in cells.iter_mut().step_by(stride) {
            if cell.is_infinite() {
                *cell = 0.0;
            }
        }
        scale_column(cells, stride, self.g.n);
    }

    /// [`Self::next_unmapped_s`] through `memo`, which remembers each segment's nearest other
    /// unmapped one for the rest of the episode.
    fn next_unmapped_memo(&self, v: usize, memo: &mut NearestUnmapped) -> f64 {
        if memo.nearest.len() != self.g.n {
            memo.nearest = vec![None; self.g.n];
        }
        if let Some((u, d)) = memo.nearest[v] {
            if !self.mapped[u] {
                return d;
            }
        }
        let best = self.nearest_other_unmapped(v);
        memo.nearest[v] = best;
        best.map_or(0.0, |(_, d)| d)
    }

    /// Iterator over the segments not yet fully mapped.
    pub fn unmapped(&self) -> impl Iterator<Item = usize> + '_ {
        (0..self.g.n).filter(|&v| !self.mapped[v])
    }

    /// Current segment of an agent.
    pub fn position(&self, agent: usize) -> usize {
        self.pos[agent]
    }

    /// Start segment of an agent.
    pub fn start(&self, agent: usize) -> usize {
        self.setup.starts[agent]
    }

    /// Travel time of an agent so far, seconds.
    pub fn clock(&self, agent: usize) -> f64 {
        self.clock[agent]
    }

    /// Whether an agent has entered a segment (its own knowledge).
    pub fn visited(&self, agent: usize, v: usize) -> bool {
        self.visited[agent][v]
    }

    /// Observed congestion of a segment, if any agent has driven it.
    pub fn observed_congestion(&self, v: usize) -> Option<f64> {
        self.observed[v].then(|| self.setup.congestion.rho[v])
    }

    /// The time the fleet believes entering `v` takes: free flow until observed, plus
    /// [`BLOCKED_PENALTY_S`] while it is reported blocked.
    pub fn believed_time(&self, v: usize) -> f64 {
        let t = if self.observed[v] {
            self.g.free_flow_s[v] * self.factor[v]
        } else {
            self.g.free_flow_s[v]
        };
        if self.blocked_until[v].is_some() {
            t + BLOCKED_PENALTY_S
        } else {
            t
        }
    }

    /// Externally driven episodes: `v` is reported blocked (vehicles cannot enter it or make
    /// no progress on it) until `until_s` on the simulation's clock; a later report extends
    /// it. Public knowledge: while blocked, routes go around it ([`Env::believed_time`]) and
    /// the policies leave it out of their targets ([`Env::candidates`]) unless nothing else is
    /// left to map. Nothing is ever blocked in the macroscopic model.
    pub fn block(&mut self, v: usize, until_s: f64) {
        match &mut self.blocked_until[v] {
            Some(t) => *t = t.max(until_s),
            slot @ None => {
                *slot = Some(until_s);
                if !self.mapped[v] {
                    self.open -= 1;
                }
            }
        }
    }

    /// Externally driven episodes: lifts every block whose time has come at `now_s`; returns
    /// the segments released, in index order.
    pub fn release_blocks(&mut self, now_s: f64) -> Vec<usize> {
        let mut freed = Vec::new();
        for v in 0..self.g.n {
            if self.blocked_until[v].is_some_and(|t| t <= now_s) {
                self.blocked_until[v] = None;
                if !self.mapped[v] {
                    self.open += 1;
                }
                freed.push(v);
            }
        }
        freed
    }

    /// Until when `v` is reported blocked, if it is.
    pub fn blocked_until(&self, v: usize) -> Option<f64> {
        self.blocked_until[v]
    }

    /// Whether `v` is reported blocked.
    pub fn is_blocked(&self, v: usize) -> bool {
        self.blocked_until[v].is_some()
    }

    /// Whether a policy should not choose `v` now: it is blocked and some unmapped segment is
    /// not (when every unmapped segment is blocked nothing is avoided, so the episode cannot
    /// run out of targets; the driver then waits for a block to end).
    pub fn avoids(&self, v: usize) -> bool {
        self.blocked_until[v].is_some() && self.open > 0
    }

    /// The targets a policy may choose: the unmapped segments it does not
    /// [avoid](Env::avoids), in index order. The same as [`Env::unmapped`] while nothing is
    /// blocked.
    pub fn candidates(&self) -> impl Iterator<Item = usize> + '_ {
        self.unmapped().filter(|&v| !self.avoids(v))
    }

    /// The hidden state. Only full-information methods (the oracle) may read it.
    pub fn hidden(&self) -> &EpisodeSetup {
        &self.setup
    }

    /// The true time to enter `v` (hidden; for the oracle).
    pub fn true_time(&self, v: usize) -> f64 {
        self.g.free_flow_s[v] * self.factor[v]
    }

    /// Passes `v` still needs (hidden; for the oracle).
    pub fn remaining_passes(&self, v: usize) -> u32 {
        self.remaining[v]
    }

    /// Believed shortest times from an agent's position to every segment, leaving the position
    /// at least once (so its own segment is reached by the shortest cycle). Writes into `out`.
    pub fn believed_distances(&self, agent: usize, out: &mut Vec<f64>) {
        self.distances_by(self.pos[agent], |v| self.believed_time(v), out);
    }

    /// True shortest times from segment `from` to every segment, leaving it at least once (its
    /// own entry is its shortest cycle). Hidden: for the oracle and for imagined worlds
    /// ([`Env::imagine`]), whose hidden state is their own.
    pub fn true_distances(&self, from: usize, out: &mut Vec<f64>) {
        self.distances_by(from, |v| self.true_time(v), out);
    }

    fn distances_by(&self, from: usize, time: impl Fn(usize) -> f64 + Copy, out: &mut Vec<f64>) {
        let mut heap = BinaryHeap::new();
        out.clear();
        out.resize(self.g.n, f64::INFINITY);
        dijkstra(
            out,
            &mut heap,
            leaving(self.g, from, time),
            |v| successors(self.g, v, time),
            None,
            |_, _| {},
        );
    }

    fn pass(&mut self, agent: usize, v: usize) {
        self.made[v] += 1;
        self.observed[v] = true;
        self.visited[agent][v] = true;
        if self.remaining[v] > 0 {
            self.remaining[v] -= 1;
            if self.remaining[v] == 0 {
                self.mapped[v] = true;
                self.unmapped -= 1;
                if self.blocked_until[v].is_none() {
                    self.open -= 1;
                }
            }
        }
    }

    /// Drives `agent` along the believed shortest path to `target`; `leave` forces at least one
    /// move (a target equal to the position is then reached by a cycle).
    fn drive(&mut self, agent: usize, target: usize, leave: bool, full_info: bool) {
        let from = self.pos[agent];
        if from == target && !leave {
            return;
        }
        let mut s = std::mem::take(&mut self.scratch);
        s.dist.clear();
        s.dist.resize(self.g.n, f64::INFINITY);
        s.prev.clear();
        s.prev.resize(self.g.n, usize::MAX);
        s.heap.clear();
        let time = |v: usize| {
            if full_info {
                self.true_time(v)
            } else {
                self.believed_time(v)
            }
        };
        let prev = &mut s.prev;
        dijkstra(
            &mut s.dist,
            &mut s.heap,
            leaving(self.g, from, time),
            |v| successors(self.g, v, time),
            Some(target),
            |v, via| prev[v] = via,
        );
        s.path.clear();
        let mut v = target;
        // The graph is strongly connected, so the walk back always reaches `from`'s successor.
        while v != usize::MAX {
            s.path.push(v);
            let p = s.prev[v];
            if p == from || p == usize::MAX {
                break;
            }
            v = p;
        }
        for i in (0..s.path.len()).rev() {
            let v = s.path[i];
            self.clock[agent] += self.true_time(v);
            self.routes[agent].push(v);
            self.route_times[agent].push(self.clock[agent]);
            self.pass(agent, v);
        }
        self.pos[agent] = target;
        self.scratch = s;
    }

    /// A world consistent with everything the fleet knows: the same public state, with the
    /// hidden state replaced where it is still hidden. Each unmapped segment needs
    /// `remaining[v]` (at least 1) more passes, and each segment nobody has driven gets
    /// congestion `rho[v]`; mapped segments and observed congestion keep their values. The
    /// rollout planner simulates candidate decisions in such worlds ([`Env::advance`]); their
    /// hidden accessors then read the imagined values, never the real episode's.
    pub fn imagine(&self, remaining: &[u32], rho: &[f64]) -> Env<'g> {
        let mut w = self.clone();
        for v in 0..self.g.n {
            if !self.mapped[v] {
                w.remaining[v] = remaining[v].max(1);
                w.setup.passes[v] = self.made[v] + w.remaining[v];
            }
            if !self.observed[v] {
                let r = rho[v].clamp(0.0, 1.0);
                w.setup.congestion.rho[v] = r;
                w.factor[v] = crate::traffic::slowdown(r);
            }
        }
        w
    }

    /// Executes one decision of `agent` as [`Env::run`] would: drive to `target` by the
    /// believed times (every entered segment a pass), or retire on `None`. For simulated
    /// worlds ([`Env::imagine`]); policies only ever see the real episode by reference.
    pub fn advance(&mut self, agent: usize, target: Option<usize>) {
        match target {
            Some(t) => self.drive(agent, t, true, false),
            None => self.retired[agent] = true,
        }
        self.decisions += 1;
    }

    /// The agent that decides next in asynchronous execution: the working one with the lowest
    /// clock (`None` when every agent is retired).
    pub fn next_agent(&self) -> Option<usize> {
        (0..self.agents())
            .filter(|&a| !self.retired[a])
            .min_by(|&a, &b| self.clock[a].total_cmp(&self.clock[b]).then(a.cmp(&b)))
    }

    /// Runs the episode to full coverage and the return home.
    pub fn run(self, policy: &mut dyn Policy, mode: Execution) -> Result<EpisodeResult> {
        match self.run_partial(policy, mode) {
            (result, None) => Ok(result),
            (_, Some(e)) => Err(e),
        }
    }

    /// As [`Env::run`], but a policy that fails part-way still gives the episode as far as it
    /// got (nobody driven home, `unmapped` counting what is left), with the error beside it:
    /// a scenario run then records what was mapped before it stopped.
    pub fn run_partial(
        mut self,
        policy: &mut dyn Policy,
        mode: Execution,
    ) -> (EpisodeResult, Option<Error>) {
        let mut stopped = vec![false; self.agents()];
        match self.explore(policy, mode, &mut stopped) {
            Ok(()) => {
                let full_info = policy.full_information();
                for a in (0..self.agents()).filter(|&a| !stopped[a]) {
                    let home = self.setup.starts[a];
                    self.drive(a, home, false, full_info);
                }
                (self.result(stopped), None)
            }
            Err(e) => (self.result(stopped), Some(e)),
        }
    }

    /// Ends an episode driven decision by decision ([`Env::advance`], as a Python agent does):
    /// every agent drives home by the believed times and the outcome is what [`Env::run`] would
    /// have returned for the same decisions.
    pub fn finish(mut self) -> EpisodeResult {
        let agents = self.agents();
        for a in 0..agents {
            let home = self.setup.starts[a];
            self.drive(a, home, false, false);
        }
        self.result(vec![false; agents])
    }

    /// Decisions until every segment is mapped (or the time limit stops every working agent).
    fn explore(
        &mut self,
        policy: &mut dyn Policy,
        mode: Execution,
        stopped: &mut [bool],
    ) -> Result<()> {
        policy.reset(self)?;
        let total_passes: u64 = self.setup.passes.iter().map(|&p| u64::from(p)).sum();
        // Every decision targets an unmapped segment and so makes at least one pass.
        let limit = total_passes as usize + self.agents() * 2 + 10;
        let mut turn = 0usize;
        while self.unmapped > 0 {
            if let Some(limit) = self.time_limit {
                for (a, s) in stopped.iter_mut().enumerate() {
                    *s |= !self.retired[a] && self.clock[a] >= limit;
                }
                if (0..self.agents()).all(|a| self.retired[a] || stopped[a])
                    && stopped.iter().any(|&s| s)
                {
                    break;
                }
            }
            let free = |a: usize| !self.retired[a] && !stopped[a];
            let pick = |skip_waiting: bool| {
                let ready = |a: usize| free(a) && !(skip_waiting && policy.waits(self, a));
                match mode {
                    Execution::Async => (0..self.agents())
                        .filter(|&a| ready(a))
                        .min_by(|&a, &b| self.clock[a].total_cmp(&self.clock[b]).then(a.cmp(&b))),
                    Execution::Sync => (0..self.agents())
                        .map(|k| (turn + k) % self.agents())
                        .find(|&a| ready(a)),
                }
            };
            let agent = pick(true).or_else(|| pick(false));
            let Some(agent) = agent else {
                return Err(Error::Invalid(format!(
                    "policy {} retired every agent with {} segments still unmapped",
                    policy.name(),
                    self.unmapped
                )));
            };
            turn = agent + 1;
            match policy.act(self, agent)? {
                Some(target) => {
                    if target >= self.g.n || self.mapped[target] {
                        return Err(Error::Invalid(format!(
                            "policy {} chose segment {target}, which is {}",
                            policy.name(),
                            if target >= self.g.n {
                                "not in the graph"
                            } else {
                                "already mapped"
                            }
                        )));
                    }
                    self.drive(agent, target, true, policy.full_information());
                    policy.observe(self, agent);
                }
                None => self.retired[agent] = true,
            }
            self.decisions += 1;
            if self.decisions > limit {
                return Err(Error::Invalid(format!(
                    "policy {} made no progress after {} decisions",
                    policy.name(),
                    self.decisions
                )));
            }
        }
        Ok(())
    }

    /// The episode's outcome as it stands.
    fn result(self, stopped: Vec<bool>) -> EpisodeResult {
        let cost_h = self.clock.iter().sum::<f64>() / 3600.0;
        EpisodeResult {
            objective: self.objective,
            cost_h,
            makespan_h: Objective::Makespan.cost(&self.clock) / 3600.0,
            gini: gini(&self.clock),
            agent_times_s: self.clock.clone(),
            decisions: self.decisions,
            segments_driven: self.routes.iter().map(|r| r.len() - 1).sum(),
            routes: self.routes,
            route_times_s: self.route_times,
            unmapped: self.unmapped,
            stopped,
        }
    }

    /// Externally driven episodes (SUMO co-simulation): `agent` entered `v` with its clock at
    /// `clock_s`; counts as one pass, like a segment entered by [`Env::run`]'s driving.
    pub fn record_pass(&mut self, agent: usize, v: usize, clock_s: f64) {
        self.clock[agent] = clock_s;
        self.routes[agent].push(v);
        self.route_times[agent].push(clock_s);
        self.pos[agent] = v;
        self.pass(agent, v);
    }

    /// Externally driven episodes: driving `v` took `factor` times its time in the graph, as
    /// measured outside; the fleet believes it from now on. The factor is kept within
    /// `[MIN_SPEED_FRACTION, 1 / MIN_SPEED_FRACTION]` (not a number: 1); below 1 (the graph's
    /// times are expected times, and this drive was quicker) the congestion feature is free
    /// flow.
    pub fn record_slowdown(&mut self, v: usize, factor: f64) {
        let min = crate::traffic::MIN_SPEED_FRACTION;
        let f = if factor.is_finite() {
            factor.clamp(min, 1.0 / min)
        } else {
            1.0
        };
        self.setup.congestion.rho[v] = crate::traffic::density_of_slowdown(f);
        self.factor[v] = f;
        self.observed[v] = true;
    }

    /// Externally driven episodes: moves `agent` to `v` without a pass (a teleport or a
    /// re-insertion drove nothing).
    pub fn set_position(&mut self, agent: usize, v: usize, clock_s: f64) {
        self.clock[agent] = clock_s;
        self.pos[agent] = v;
    }

    /// Externally driven episodes: takes `agent` out of the fleet (it will make no more passes).
    pub fn retire(&mut self, agent: usize) {
        self.retired[agent] = true;
    }

    /// Decisions taken so far (retirements included).
    pub fn decisions(&self) -> usize {
        self.decisions
    }

    /// Whether `agent` was retired.
    pub fn is_retired(&self, agent: usize) -> bool {
        self.retired[agent]
    }

    /// Segments entered by each agent so far, starting with its start segment.
    pub fn routes(&self) -> &[Vec<usize>] {
        &self.routes
    }

    /// Writes agent `agent`'s observation (docs/design.md §6, each column scaled by its maximum)
    /// into `out` as n rows of `features` columns ([`NODE_FEATURES`]; [`HOME_FEATURES`] with the
    /// home column; [`FLEET_FEATURES`] with the fleet's columns too; [`ROUTE_FEATURES`] with the
    /// route columns too; [`PLAN_FEATURES`] with two more, left zero for the plan's columns),
    /// row-major; nothing is allocated.
    ///
    /// As in the original implementation, the distance to the agent's own segment is the
    /// shortest cycle through it (what choosing it costs), and "adjacent" marks the segments
    /// it can enter next.
    ///
    /// The paper's columns are the agent's own view: a segment another vehicle mapped still
    /// reads "unexplored by agent", and only the decoder's mask keeps it from being chosen, so
    /// the value iterations propagate reward from work already done. The fleet columns give
    /// them what the re-planner knows: "mapped" (the fleet's shared knowledge) and
    /// "nearer_other" (another working vehicle is strictly nearer to the segment, by free-flow
    /// time from where it is headed, than this one): the territory a balanced plan would give
    /// someone else.
    ///
    /// The route columns give it two quantities a tour planner uses and a one-step choice
    /// cannot see: "home_distance" (free-flow time from the segment back to the agent's home,
    /// 0 on home itself: what ending there costs) and "next_unmapped" (free-flow time from the
    /// segment to the nearest other unmapped segment: a straggler that will cost a long detour
    /// later reads high), each scaled by its maximum.
    pub fn observe_into(&self, agent: usize, features: usize, out: &mut [f32]) {
        self.observe_rows(agent, features, None, out);
    }

    /// [`Self::observe_into`] for a window of the graph: one row per segment of `nodes`, in
    /// their order, and the columns that are scaled by their maximum scaled by their maximum
    /// over `nodes`, as if the window were the whole graph. The quantities themselves are the whole
    /// graph's: distances are shortest times through the city, "next_unmapped" looks at every
    /// unmapped segment, and "nearer_other" at every vehicle. `out` holds `nodes.len()` rows.
    /// `memo` keeps what "next_unmapped" found for the episode's later decisions (one memo per
    /// episode: segments only ever become mapped, so while a segment's nearest unmapped one
    /// stays unmapped it is still the nearest, and a decision looks it up instead of scanning
    /// every unmapped segment for every row).
    pub fn observe_window(
        &self,
        agent: usize,
        features: usize,
        nodes: &[usize],
        memo: &mut NearestUnmapped,
        out: &mut [f32],
    ) {
        self.observe_rows(agent, features, Some((nodes, memo)), out);
    }

    /// The rows of `window`'s segments (every segment when `None`) of [`Self::observe_into`].
    fn observe_rows(
        &self,
        agent: usize,
        features: usize,
        window: Option<(&[usize], &mut NearestUnmapped)>,
        out: &mut [f32],
    ) {
        let (nodes, memo) = match window {
            Some((nodes, memo)) => (Some(nodes), Some(memo)),
            None => (None, None),
        };
        let count = nodes.map_or(self.g.n, <[usize]>::len);
        let node = |i: usize| nodes.map_or(i, |s| s[i]);
        assert!(
            [
                NODE_FEATURES,
                HOME_FEATURES,
                FLEET_FEATURES,
                ROUTE_FEATURES,
                PLAN_FEATURES
            ]
            .contains(&features),
            "an observation has {NODE_FEATURES}, {HOME_FEATURES}, {FLEET_FEATURES}, \
             {ROUTE_FEATURES} or {PLAN_FEATURES} columns, not {features}"
        );
        assert_eq!(
            out.len(),
            count * features,
            "observation buffer has the wrong size"
        );
        let pos = self.pos[agent];
        let home = self.setup.starts[agent];
        let dist = |v: usize| self.g.dense_s(pos, v);
        let over = |f: &dyn Fn(usize) -> f64| (0..count).map(|i| f(node(i))).fold(0.0f64, f64::max);
        let dmax = over(&dist);
        let tmax = over(&|v| {
            if self.observed[v] {
                self.setup.congestion.rho[v]
            } else {
                0.0
            }
        });
        let static_max: [f64; 4] = match nodes {
            None => self.static_max,
            Some(_) => std::array::from_fn(|c| over(&|v| self.g.static_features[(v, c)])),
        };
        let scale = |x: f64, m: f64| if m > 0.0 { (x / m) as f32 } else { 0.0 };
        let flag = |b: bool| f32::from(u8::from(b));
        // D itself, not the network's `dense_s`: 0 on home, not the cycle through it.
        let home_s = |v: usize| self.g.dist_s[(v, home)];
        let home_max = if features >= ROUTE_FEATURES {
            over(&home_s)
        } else {
            0.0
        };
        let row_of = |i: usize| i * features..(i + 1) * features;
        for i in 0..count {
            let v = node(i);
            let row = &mut out[row_of(i)];
            for (c, cell) in row.iter_mut().take(4).enumerate() {
                *cell = scale(self.g.static_features[(v, c)], static_max[c]);
            }
            row[4] = flag(v == pos);
            row[5] = flag(!self.visited[agent][v]);
            row[6] = flag(self.visited[agent][v] && !self.mapped[v]);
            row[7] = scale(dist(v), dmax);
            row[8] = match self.observed_congestion(v) {
                Some(r) => scale(r, tmax),
                None => 0.0,
            };
            row[9] = 0.0;
            if features >= HOME_FEATURES {
                row[10] = flag(v == home);
            }
            if features >= FLEET_FEATURES {
                row[11] = flag(self.mapped[v]);
                row[12] = flag(self.other_is_nearer(agent, v));
            }
            if features >= ROUTE_FEATURES {
                row[13] = scale(home_s(v), home_max);
            }
            if features == PLAN_FEATURES {
                row[15] = 0.0;
                row[16] = 0.0;
            }
        }
        if features >= ROUTE_FEATURES {
            match (nodes, memo) {
                (Some(nodes), Some(memo)) => {
                    for (i, &v) in nodes.iter().enumerate() {
                        out[i * features + 14] = self.next_unmapped_memo(v, memo) as f32;
                    }
                    scale_column(&mut out[14..], features, count);
                }
                _ => self.next_unmapped_into(&mut out[14..], features),
            }
        }
        for &(u, _) in &self.g.out_edges[pos] {
            let at = match nodes {
                None => Some(u),
                Some(s) => s.iter().position(|&v| v == u),
            };
            if let Some(i) = at {
                out[row_of(i)][9] = 1.0;
            }
        }
    }
}

/// Scales the first `count` cells of a column (`cells[i * stride]`) by their maximum.
fn scale_column(cells: &mut [f32], stride: usize, count: usize) {
    let max = cells
        .iter()
        .step_by(stride)
        .take(count)
        .fold(0.0f32, |m, &c| m.max(c));
    for cell in cells.iter_mut().step_by(stride).take(count) {
        *cell = if max > 0.0 { *cell / max } else { 0.0 };
    }
}

/// Each segment's nearest other unmapped segment and the time to it, remembered across the
/// decisions of one episode ([`Env::observe_window`]); a new episode takes a new memo.
#[derive(Debug, Clone, Default)]
pub struct NearestUnmapped {
    nearest: Vec<Option<(usize, f64)>>,
}

/// The segments an agent on `from` can enter next, with the time to enter each.
fn successors<'a>(
    g: &'a EnvGraph,
    from: usize,
    time: impl Fn(usize) -> f64 + 'a,
) -> impl Iterator<Item = (usize, f64)> + 'a {
    g.out_edges[from].iter().map(move |&(u, _)| (u, time(u)))
}

/// A search from the end of `from`: its successors, reached from it.
fn leaving<'a>(
    g: &'a EnvGraph,
    from: usize,
    time: impl Fn(usize) -> f64 + 'a,
) -> impl Iterator<Item = (usize, f64, usize)> + 'a {
    successors(g, from, time).map(move |(u, d)| (u, d, from))
}
