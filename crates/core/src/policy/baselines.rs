//! The reference methods of docs/design.md §7: Random, Greedy, the full-information oracle and the
//! re-planning solver (the paper's "LKH3" row).

use super::Policy;
use crate::env::Env;
use crate::solver::{self, Instance, SolverOptions};
use marvin_base::error::Result;
use marvin_graph::dataset::{apsp, Edge};
use nalgebra::DMatrix;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::VecDeque;

/// Visits not-yet-mapped segments in random order.
#[derive(Debug, Clone)]
pub struct RandomPolicy {
    rng: ChaCha8Rng,
}

impl RandomPolicy {
    /// A seeded random policy.
    pub fn new(seed: u64) -> Self {
        RandomPolicy {
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }
}

impl Policy for RandomPolicy {
    fn name(&self) -> &str {
        "random"
    }
    fn act(&mut self, env: &Env<'_>, _agent: usize) -> Result<Option<usize>> {
        let k = self.rng.random_range(0..env.candidates().count());
        Ok(env.candidates().nth(k))
    }
}

/// Drives to the nearest segment not yet mapped (by the believed times; the fleet shares what is
/// mapped and what congestion was seen).
#[derive(Debug, Clone, Default)]
pub struct Greedy {
    dist: Vec<f64>,
}

impl Policy for Greedy {
    fn name(&self) -> &str {
        "greedy"
    }
    fn act(&mut self, env: &Env<'_>, agent: usize) -> Result<Option<usize>> {
        env.believed_distances(agent, &mut self.dist);
        Ok(env
            .candidates()
            .min_by(|&a, &b| self.dist[a].total_cmp(&self.dist[b]).then(a.cmp(&b))))
    }
}

/// All-pairs times of the graph with entering v costing `time(v)`, and the shortest cycles.
pub(crate) fn tour_costs(
    env: &Env<'_>,
    time: impl Fn(usize) -> f64,
) -> Result<(DMatrix<f64>, Vec<f64>)> {
    let g = env.graph();
    let mut edges = Vec::with_capacity(g.edge_count());
    let mut out = vec![Vec::new(); g.n];
    for (u, succ) in g.out_edges.iter().enumerate() {
        for &(v, _) in succ {
            let w = time(v);
            edges.push(Edge {
                from: u as u32,
                to: v as u32,
                weight_s: w,
            });
            out[u].push((v, w));
        }
    }
    let cost = apsp::all_pairs(g.n, &edges, apsp::Method::Auto).dist;
    let cycle = solver::shortest_cycles(&cost, &out)?;
    Ok((cost, cycle))
}

/// The oracle's closed-tour problem for an episode: every segment repeated as often as it still
/// needs passes, true congestion-adjusted times, from the agents' current positions back to
/// their starts, under the episode's objective.
pub fn oracle_instance(env: &Env<'_>) -> Result<Instance> {
    let (cost, cycle) = tour_costs(env, |v| env.true_time(v))?;
    let sites: Vec<usize> = (0..env.graph().n)
        .flat_map(|v| std::iter::repeat_n(v, env.remaining_passes(v) as usize))
        .collect();
    let agents: Vec<usize> = (0..env.agents()).collect();
    fleet_instance(env, cost, cycle, &agents, sites)
}

/// The problem of the `agents` from where they are (with the time they have spent) back to their
/// starts, under the episode's objective.
pub(crate) fn fleet_instance(
    env: &Env<'_>,
    cost: DMatrix<f64>,
    cycle: Vec<f64>,
    agents: &[usize],
    sites: Vec<usize>,
) -> Result<Instance> {
    let starts = agents.iter().map(|&a| env.position(a)).collect();
    let homes = agents.iter().map(|&a| env.start(a)).collect();
    let spent = agents.iter().map(|&a| env.clock(a)).collect();
    Instance::new(cost, cycle, starts, sites)?
        .with_objective(env.objective())
        .with_ends(homes)?
        .with_offsets(spent)
}

/// Plans the `agents`' tours over `sites` (the fleet problem of [`fleet_instance`], solved at
/// the instance's default effort with `seed`) and gives each of them its queue of targets:
/// one plan of the re-planners.
pub(crate) fn plan_into(
    env: &Env<'_>,
    (cost, cycle): (DMatrix<f64>, Vec<f64>),
    agents: &[usize],
    sites: Vec<usize>,
    seed: u64,
    tours: &mut [VecDeque<usize>],
) -> Result<()> {
    let inst = fleet_instance(env, cost, cycle, agents, sites)?;
    let opts = SolverOptions::for_instance(&inst).with_seed(seed);
    let solved = solver::solve(&inst, &opts)?;
    for (k, q) in queues(&inst, &solved).into_iter().enumerate() {
        tours[agents[k]] = q;
    }
    Ok(())
}

/// The free-flow tour costs of the episode's graph (all-pairs times and the shortest cycle
/// through each segment) that the re-planners plan over, computed once into `cache`.
pub(crate) fn free_flow_costs(
    env: &Env<'_>,
    cache: &mut Option<(DMatrix<f64>, Vec<f64>)>,
) -> Result<(DMatrix<f64>, Vec<f64>)> {
    if let Some(c) = cache {
        return Ok(c.clone());
    }
    let g = env.graph();
    let c = (
        g.dist_s.clone(),
        solver::shortest_cycles(&g.dist_s, &g.out_edges)?,
    );
    *cache = Some(c.clone());
    Ok(c)
}

/// Turns solved tours into one queue of target locations per vehicle.
fn queues(inst: &Instance, tours: &solver::Tours) -> Vec<VecDeque<usize>> {
    tours
        .routes
        .iter()
        .map(|r| r.iter().map(|&s| inst.sites[s]).collect())
        .collect()
}

/// Pops the next target of a queue that is not yet mapped.
pub fn next_unmapped(env: &Env<'_>, q: &mut VecDeque<usize>) -> Option<usize> {
    let next = front_unmapped(env, q);
    if next.is_some() {
        q.pop_front();
    }
    next
}

/// Drops the mapped targets at the front of a queue and gives the next one, left in place.
/// A target the fleet [avoids](Env::avoids) (reported blocked) stays in the queue behind the
/// first one it does not: that one is moved to the front. A queue of avoided targets only
/// gives nothing, so that the next plan is made over what can be reached.
fn front_unmapped(env: &Env<'_>, q: &mut VecDeque<usize>) -> Option<usize> {
    while let Some(&v) = q.front() {
        if !env.is_mapped(v) {
            if !env.avoids(v) {
                return Some(v);
            }
            let k = q
                .iter()
                .position(|&u| !env.is_mapped(u) && !env.avoids(u))?;
            let u = q.remove(k)?;
            q.push_front(u);
            return Some(u);
        }
        q.pop_front();
    }
    None
}

/// An agent's first target in a plan just made; an agent the plan gave nothing stops working
/// (`active` false: the others cover what is left).
pub(crate) fn first_of_new_plan(
    env: &Env<'_>,
    queue: &mut VecDeque<usize>,
    active: &mut bool,
) -> Option<usize> {
    let next = next_unmapped(env, queue);
    if next.is_none() {
        *active = false;
    }
    next
}

/// Full information: every pass count and congestion. Expands each segment into as many sites
/// as it needs passes, solves the closed-tour problem on the true times once under the
/// episode's objective (balanced tours under `paper`, min-max under `makespan`), and drives
/// it, skipping targets that were already mapped on the way.
#[derive(Debug, Clone)]
pub struct Oracle {
    seed: u64,
    tours: Vec<VecDeque<usize>>,
    /// Planned tour cost, seconds (what the solver found; the driven cost can only be lower).
    pub planned_s: f64,
}

impl Oracle {
    /// A seeded oracle.
    pub fn new(seed: u64) -> Self {
        Oracle {
            seed,
            tours: Vec::new(),
            planned_s: 0.0,
        }
    }
}

impl Policy for Oracle {
    fn name(&self) -> &str {
        "oracle"
    }
    fn full_information(&self) -> bool {
        true
    }
    fn reset(&mut self, env: &Env<'_>) -> Result<()> {
        let inst = oracle_instance(env)?;
        let opts = SolverOptions::for_instance(&inst).with_seed(self.seed);
        let tours = solver::solve(&inst, &opts)?;
        self.planned_s = tours.cost;
        self.tours = queues(&inst, &tours);
        Ok(())
    }
    fn act(&mut self, env: &Env<'_>, agent: usize) -> Result<Option<usize>> {
        Ok(self
            .tours
            .get_mut(agent)
            .and_then(|q| next_unmapped(env, q)))
    }
}

/// The re-planning solver: free-flow times, no knowledge of pass counts. Plans tours that cover
/// every segment not yet mapped once, drives them, and when an agent runs out of targets plans
/// again over what is still unmapped, from where the active agents are back to their starts,
/// under the episode's objective: balanced over the active agents under `paper`, and under
/// `makespan` minimising the largest (time spent so far + remaining tour).
///
/// [`Replan::rounds`] is the paper's LKH3 baseline instead (`replan-rounds`, docs/design.md
/// §7): the same plan, but a new one only when the whole plan is driven. An agent whose share
/// of the round is done [waits](Policy::waits) where it is, at no cost, until every other
/// agent's share is done too; then the next round is planned over what is still unmapped. As in
/// the paper's protocol a vehicle's cost is its driving: its waits are not counted, neither in
/// its time nor in the makespan, so the round-based planner refuses the `makespan` objective. Where
/// a driver cannot hold a vehicle back (SUMO, a Python agent) an agent that asks with nothing
/// left ends the round early, as `replan` would.
#[derive(Debug, Clone)]
pub struct Replan {
    seed: u64,
    /// Plan again only when every agent's share of the plan is done.
    rounds: bool,
    plans: usize,
    cost: Option<(DMatrix<f64>, Vec<f64>)>,
    tours: Vec<VecDeque<usize>>,
    active: Vec<bool>,
}

impl Replan {
    /// A seeded re-planning solver.
    pub fn new(seed: u64) -> Self {
        Replan {
            seed,
            rounds: false,
            plans: 0,
            cost: None,
            tours: Vec::new(),
            active: Vec::new(),
        }
    }

    /// The paper's round-based re-planner, seeded: a new plan only when the last one is
    /// driven.
    pub fn rounds(seed: u64) -> Self {
        Replan {
            rounds: true,
            ..Replan::new(seed)
        }
    }

    /// Whether `agent`'s queue still holds a target it can go for.
    fn has_work(&self, env: &Env<'_>, agent: usize) -> bool {
        self.active[agent]
            && self.tours[agent]
                .iter()
                .any(|&v| !env.is_mapped(v) && !env.avoids(v))
    }

    /// Number of plans made so far in the episode.
    pub fn plans(&self) -> usize {
        self.plans
    }

    /// Drops the current plan, so that the next decision plans afresh from the current state
    /// over the agents still working (when someone else drove the fleet off the plan).
    pub fn forget(&mut self, env: &Env<'_>) {
        for q in &mut self.tours {
            q.clear();
        }
        self.active = (0..env.agents()).map(|a| !env.is_retired(a)).collect();
    }

    /// The target [`Policy::act`] would give `agent` now, left in its queue (a plan is made
    /// first where the agent has nothing left, as `act` does): what [`super::PlanHint`] shows a
    /// network. Asking twice without a move between gives the same answer.
    pub(crate) fn peek(&mut self, env: &Env<'_>, agent: usize) -> Result<Option<usize>> {
        if !self.active[agent] {
            return Ok(None);
        }
        if let Some(v) = front_unmapped(env, &mut self.tours[agent]) {
            return Ok(Some(v));
        }
        self.plan(env)?;
        let next = front_unmapped(env, &mut self.tours[agent]);
        if next.is_none() {
            self.active[agent] = false;
        }
        Ok(next)
    }

    /// The agent's remaining plan, next target first (after [`Self::peek`]; it may still hold
    /// segments others mapped since).
    pub(crate) fn queue(&self, agent: usize) -> &VecDeque<usize> {
        &self.tours[agent]
    }

    /// The agent's remaining plan, to be repaired in place.
    pub(crate) fn queue_mut(&mut self, agent: usize) -> &mut VecDeque<usize> {
        &mut self.tours[agent]
    }

    /// Whether the plan still gives `agent` work (a plan that left it nothing retired it).
    pub(crate) fn is_active(&self, agent: usize) -> bool {
        self.active.get(agent) == Some(&true)
    }

    /// The agent went home for good on another's decision (a policy choosing beside the
    /// plan): no later plan gives it work.
    pub(crate) fn drop_agent(&mut self, agent: usize) {
        self.tours[agent].clear();
        self.active[agent] = false;
    }

    /// The agent took its planned target (the one [`Self::peek`] gave): the plan goes on.
    pub(crate) fn take(&mut self, agent: usize) {
        self.tours[agent].pop_front();
    }

    fn plan(&mut self, env: &Env<'_>) -> Result<()> {
        let (cost, cycle) = free_flow_costs(env, &mut self.cost)?;
        let agents: Vec<usize> = (0..env.agents()).filter(|&a| self.active[a]).collect();
        let sites: Vec<usize> = env.candidates().collect();
        let seed = self.seed.wrapping_add(self.plans as u64);
        plan_into(env, (cost, cycle), &agents, sites, seed, &mut self.tours)?;
        self.plans += 1;
        Ok(())
    }
}

impl Policy for Replan {
    fn name(&self) -> &str {
        if self.rounds {
            "replan-rounds"
        } else {
            "replan"
        }
    }
    fn waits(&self, env: &Env<'_>, agent: usize) -> bool {
        self.rounds
            && self.active.get(agent) == Some(&true)
            && !self.has_work(env, agent)
            && (0..env.agents()).any(|b| b != agent && self.has_work(env, b))
    }
    fn reset(&mut self, env: &Env<'_>) -> Result<()> {
        if self.rounds {
            if let Some(why) = super::Method::ReplanRounds.unsupported(env.objective()) {
                return Err(marvin_base::error::Error::Invalid(why));
            }
        }
        self.plans = 0;
        self.cost = None;
        self.tours = vec![VecDeque::new(); env.agents()];
        self.active = vec![true; env.agents()];
        self.plan(env)
    }
    fn act(&mut self, env: &Env<'_>, agent: usize) -> Result<Option<usize>> {
        if let Some(v) = next_unmapped(env, &mut self.tours[agent]) {
            return Ok(Some(v));
        }
        self.plan(env)?;
        Ok(first_of_new_plan(
            env,
            &mut self.tours[agent],
            &mut self.active[agent],
        ))
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::env::{graph::EnvGraph, EpisodeSetup, BLOCKED_PENALTY_S};
    use crate::traffic::Congestion;

    /// A one-way ring of `n` segments of 10 s each: 0 -> 1 -> ... -> n-1 -> 0.
    pub(crate) fn ring(n: usize) -> EnvGraph {
        let edges: Vec<Edge> = (0..n)
            .map(|v| Edge {
                from: v as u32,
                to: ((v + 1) % n) as u32,
                weight_s: 10.0,
            })
            .collect();
        EnvGraph::from_parts(
            n,
            &edges,
            vec![10.0; n],
            vec![100.0; n],
            vec![10.0; n],
            vec![1; n],
            None,
        )
    }

    fn setup(n: usize) -> EpisodeSetup {
        EpisodeSetup {
            starts: vec![0],
            passes: vec![1; n],
            congestion: Congestion::free_flow(n),
        }
    }

    /// The round-based re-planner holds back an agent whose share of the plan is done while
    /// another's is not, plans again only when every share is done, and maps everything; the
    /// plain re-planner never holds an agent back.
    #[test]
    fn rounds_wait_for_the_whole_plan_to_be_driven() {
        let g = ring(8);
        let setup = EpisodeSetup {
            starts: vec![0, 4],
            passes: vec![3; 8],
            congestion: Congestion::free_flow(8),
        };
        let paper = crate::objective::Objective::Paper;
        let env = Env::new(&g, setup.clone())
            .expect("env")
            .with_objective(paper);
        let mut r = Replan::rounds(1);
        r.reset(&env).expect("reset");
        assert_eq!(r.name(), "replan-rounds");
        assert!(!r.waits(&env, 0) && !r.waits(&env, 1), "{:?}", r.tours);
        r.tours[0].clear();
        assert!(
            r.waits(&env, 0),
            "agent 0's share is done, agent 1's is not"
        );
        assert!(!r.waits(&env, 1));
        r.tours[1].clear();
        assert!(!r.waits(&env, 0), "every share is done: the round is over");
        let mut plain = Replan::new(1);
        plain.reset(&env).expect("reset");
        plain.tours[0].clear();
        assert!(!plain.waits(&env, 0));

        let run = |p: &mut Replan| {
            let env = Env::new(&g, setup.clone())
                .expect("env")
                .with_objective(paper);
            let res = env.run(p, crate::env::Execution::Async).expect("run");
            assert_eq!(res.unmapped, 0);
            res
        };
        let mut rounds = Replan::rounds(1);
        run(&mut rounds);
        let mut replan = Replan::new(1);
        run(&mut replan);
        assert!(rounds.plans() >= 2, "{} rounds", rounds.plans());
        assert!(
            rounds.plans() <= replan.plans(),
            "{} rounds, {} re-plans",
            rounds.plans(),
            replan.plans()
        );
    }

    #[test]
    fn blocked_segments_are_left_out_until_nothing_else_is_left() {
        let g = ring(6);
        let mut env = Env::new(&g, setup(6)).expect("env");
        let mut greedy = Greedy::default();
        assert_eq!(greedy.act(&env, 0).expect("act"), Some(1));
        env.block(1, 100.0);
        assert!(env.is_blocked(1) && env.avoids(1));
        assert_eq!(env.believed_time(1), 10.0 + BLOCKED_PENALTY_S);
        assert_eq!(env.candidates().collect::<Vec<_>>(), vec![2, 3, 4, 5]);
        assert_eq!(greedy.act(&env, 0).expect("act"), Some(2));
        // A later report extends the block; an earlier one does not shorten it.
        env.block(1, 50.0);
        assert_eq!(env.blocked_until(1), Some(100.0));
        // Every unmapped segment blocked: none is avoided, so the targets never run out.
        for v in 2..6 {
            env.block(v, 60.0);
        }
        assert!(!env.avoids(1));
        assert_eq!(env.candidates().count(), env.unmapped_count());
        assert_eq!(env.release_blocks(59.0), Vec::<usize>::new());
        assert_eq!(env.release_blocks(60.0), vec![2, 3, 4, 5]);
        assert!(env.avoids(1));
        assert_eq!(env.candidates().collect::<Vec<_>>(), vec![2, 3, 4, 5]);
        assert_eq!(env.release_blocks(100.0), vec![1]);
        assert_eq!(env.candidates().collect::<Vec<_>>(), vec![1, 2, 3, 4, 5]);
        assert_eq!(env.believed_time(1), 10.0);
    }

    #[test]
    fn a_blocked_segment_mapped_meanwhile_does_not_hide_the_others() {
        let g = ring(4);
        let mut env = Env::new(&g, setup(4)).expect("env");
        env.block(1, 100.0);
        // A vehicle maps it all the same (it was inside when it was reported).
        env.record_pass(0, 1, 10.0);
        assert!(env.is_mapped(1));
        env.block(2, 100.0);
        env.block(3, 100.0);
        // Only blocked segments are left: nothing is avoided.
        assert_eq!(env.candidates().collect::<Vec<_>>(), vec![2, 3]);
        env.release_blocks(100.0);
        assert_eq!(env.candidates().collect::<Vec<_>>(), vec![2, 3]);
        env.block(2, 200.0);
        assert_eq!(env.candidates().collect::<Vec<_>>(), vec![3]);
    }

    #[test]
    fn a_plan_skips_a_blocked_target_and_keeps_it_for_later() {
        let g = ring(6);
        let mut env = Env::new(&g, setup(6)).expect("env");
        let mut q: VecDeque<usize> = [2, 3, 4].into_iter().collect();
        env.block(2, 100.0);
        assert_eq!(next_unmapped(&env, &mut q), Some(3));
        assert_eq!(q.iter().copied().collect::<Vec<_>>(), vec![2, 4]);
        env.release_blocks(100.0);
        assert_eq!(next_unmapped(&env, &mut q), Some(2));
        // A queue of blocked targets only gives nothing while others are open elsewhere.
        let mut q: VecDeque<usize> = [4].into_iter().collect();
        env.block(4, 200.0);
        assert_eq!(next_unmapped(&env, &mut q), None);
        assert_eq!(q.len(), 1);
        // Re-planning leaves blocked segments out of the sites.
        let mut replan = Replan::new(1);
        replan.reset(&env).expect("plan");
        let planned: Vec<usize> = replan.tours[0].iter().copied().collect();
        assert!(!planned.contains(&4), "{planned:?}");
        assert!(planned.contains(&5), "{planned:?}");
    }
}
