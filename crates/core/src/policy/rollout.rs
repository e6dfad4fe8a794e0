//! Rollout planning on sampled worlds (docs/design.md §7, docs/rollout.md), and the
//! expected-cost re-planner beside it.
//!
//! # `rollout`
//! At each decision the planner draws W worlds from the posterior of what the fleet has not seen
//! ([`Env::imagine`]): every unmapped segment's remaining passes from the pass distribution
//! conditioned on its "not done" reports so far ([`PassPosterior`]), and the congestion of every
//! segment nobody has driven from the traffic prior (one field per world, drawn when the
//! episode starts; observed segments keep what was seen). The hidden state of the real episode
//! is never read: every number comes from the public accessors, the prior and the policy's own
//! generator.
//!
//! Candidates are the deciding agent's first move in each world's own plan (the moves some
//! world votes for, most voted first, at most `candidates` of them), plus its `nearest` nearest
//! unmapped segments, plus retiring where some world's plan leaves the agent nothing and
//! another vehicle works (under `paper` only when the balance rule leaves it no share, as for
//! the re-planner).
//! Each candidate is executed in every world ([`Env::advance`], common random numbers: the same
//! worlds and solver seeds for every candidate) and the rest of that world is closed by a
//! short solver run on its now fully known remainder, from where the vehicles are back to their
//! homes, under the episode's objective; candidates are scored by the mean over the worlds of
//! the objective's cost of the whole episode, and the cheapest wins. With W worlds all equal to
//! the truth this is the full-information choice of the best first move, which is how the tests
//! check it on tiny instances.
//!
//! The closing solve is hindsight (it knows the world's passes), so the score is optimistic
//! for every candidate alike; what the average over worlds keeps is how much each first move
//! is worth across the futures the fleet cannot tell apart. With `warm=1` each candidate's
//! closing solve starts from its world's own plan less what the move did
//! ([`solver::improve`]) instead of from scratch; it measured no better, so it is off.
//!
//! On graphs of more than [`LOCAL_ABOVE`] segments (whole cities) all-pairs times per world
//! and fleet-wide solves over thousands of sites no longer fit a decision. There the fleet's
//! plan is the incumbent, repaired around every new fact and challenged at every decision on
//! the same sampled worlds ([`super::fleet`]). With `fleet=0` each world is instead closed by
//! a one-vehicle tour over the agent's `local` nearest unmapped segments, from the candidate
//! back to where the agent decides, on times from Dijkstras in that world, with the other
//! vehicles and retiring left out of the estimate (the older mode, kept for comparison:
//! docs/rollout.md).
//!
//! With `prior=K` a learned [`CandidatePrior`] (MARVIN, on a window around the vehicle on whole
//! cities) adds its K highest valued open targets to the candidates. They are scored like every
//! other candidate, so the network can widen the choice but never makes it. It measured cheaper
//! under SUMO on the shipped whole cities and no better on the sampled graphs or in the
//! macroscopic model (docs/rollout.md), so the default is 0 and the whole-city scenarios ask
//! for it.
//!
//! # `replan-expected`
//! The re-planner with expected costs: each unmapped segment is planned with its expected
//! remaining passes (rounded, at least one), observed congestion on observed segments and the
//! prior's mean slowdown elsewhere, and it plans again whenever the plan has no visit left for
//! a segment that is still unmapped (a "not done" report beyond what was expected) or the
//! deciding agent has run out of targets.
//!
//! # Why hand-written
//! The method is the project's own combination of its environment, posterior and solver; no
//! crate offers sampled-world rollout over a custom simulator.

use super::baselines::{first_of_new_plan, fleet_instance, next_unmapped, plan_into, tour_costs};
use super::fleet::FleetPlan;
use super::Policy;
use crate::env::passes::PassPosterior;
use crate::env::Env;
use crate::objective::Objective;
use crate::solver::{self, SolverOptions};
use marvin_base::error::{Error, Result};
use nalgebra::DMatrix;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use std::collections::VecDeque;

/// How hard the rollout planner looks.
#[derive(Debug, Clone, PartialEq)]
pub struct RolloutOptions {
    /// Worlds sampled per decision (W).
    pub worlds: usize,
    /// Most candidates taken from the worlds' own plans (k).
    pub candidates: usize,
    /// Nearest unmapped segments always considered.
    pub nearest: usize,
    /// Ruin-and-recreate iterations of each closing solve (0: construction and local search).
    pub iterations: usize,
    /// What the closing solve minimises, where it differs from the episode's objective (the
    /// score is always the episode's objective).
    pub close: Option<Objective>,
    /// Unmapped segments in the neighbourhood a decision plans over on graphs of more than
    /// [`LOCAL_ABOVE`] segments.
    pub local: usize,
    /// Close each candidate from its world's own plan (less what the move did) instead of
    /// from scratch (`warm=1`). Off by default: at n ≤ 25 it was no better, within the noise
    /// (docs/rollout.md).
    pub warm: bool,
    /// On graphs of more than [`LOCAL_ABOVE`] segments, challenge the fleet's plan
    /// ([`super::fleet`]) instead of planning the deciding vehicle's neighbourhood alone
    /// (`fleet=0`).
    pub fleet: bool,
    /// Targets a learned prior adds to the candidates (`prior=K`: the network's K highest
    /// valued open segments, [`CandidatePrior`]); 0, the default, uses none.
    pub prior: usize,
}

/// A learned ranking of the deciding vehicle's targets that the rollout adds to its candidates
/// (`rollout:prior=K`): the candidates are still judged only by their cost over the sampled
/// worlds, so a prior can widen the choice but never decides it.
pub trait CandidatePrior: Send + Sync + std::fmt::Debug {
    /// A new episode.
    fn reset(&mut self, env: &Env<'_>) -> Result<()>;

    /// At most `k` targets for `agent`, best first, among those `open` allows; `tour` is the
    /// vehicle's tour in the fleet plan on whole cities (empty on graphs the rollout plans
    /// afresh).
    fn rank(
        &mut self,
        env: &Env<'_>,
        agent: usize,
        tour: &[usize],
        open: &dyn Fn(usize) -> bool,
        k: usize,
    ) -> Result<Vec<usize>>;

    /// `agent` reached its target (a network broadcasts its message here).
    fn observe(&mut self, _env: &Env<'_>, _agent: usize) {}
}

/// Graphs of more segments are planned locally: all-pairs times per world and fleet-wide
/// solves over thousands of sites no longer fit a decision's time (see the module doc).
pub const LOCAL_ABOVE: usize = 150;

impl Default for RolloutOptions {
    fn default() -> Self {
        RolloutOptions {
            worlds: 8,
            candidates: 3,
            nearest: 1,
            iterations: 100,
            close: None,
            local: 24,
            warm: false,
            fleet: true,
            prior: 0,
        }
    }
}

impl RolloutOptions {
    /// The options a method name asks for: `rollout` is the defaults, and
    /// `rollout:w=16:k=4:near=2:it=300:prior=2` sets worlds, candidates, nearest segments,
    /// solver iterations and the learned prior's targets (any subset, in any order). `None`
    /// for a name of another method.
    pub fn from_method(name: &str) -> Result<Option<Self>> {
        let Some(rest) = name.strip_prefix("rollout") else {
            return Ok(None);
        };
        let mut o = RolloutOptions::default();
        let spec = match rest {
            "" => return Ok(Some(o)),
            r => match r.strip_prefix(':') {
                Some(spec) => spec,
                None => return Ok(None),
            },
        };
        for part in spec.split(':') {
            let bad = || {
                Error::Invalid(format!(
                    "method {name:?}: {part:?} is not KEY=COUNT with KEY one of w, k, near, it, local, warm, fleet, prior \
                     (for example rollout:w=16:k=4)"
                ))
            };
            let (key, value) = part.split_once('=').ok_or_else(bad)?;
            if key.trim() == "close" {
                o.close = Some(value.trim().parse()?);
                continue;
            }
            let value: usize = value.trim().parse().map_err(|_| bad())?;
            let slot = match key.trim() {
                "w" => &mut o.worlds,
                "k" => &mut o.candidates,
                "near" => &mut o.nearest,
                "it" => &mut o.iterations,
                "local" => &mut o.local,
                "prior" => &mut o.prior,
                "warm" => {
                    o.warm = value != 0;
                    continue;
                }
                "fleet" => {
                    o.fleet = value != 0;
                    continue;
                }
                _ => return Err(bad()),
            };
            *slot = value;
        }
        if o.worlds == 0 || o.worlds > 1024 {
            return Err(Error::Invalid(format!(
                "method {name:?}: w (worlds) must be from 1 to 1024"
            )));
        }
        if o.candidates + o.nearest == 0 {
            return Err(Error::Invalid(format!(
                "method {name:?}: k + near must be at least 1 (no candidate to choose from)"
            )));
        }
        Ok(Some(o))
    }
}

/// The rollout planner (see the module doc).
#[derive(Debug)]
pub struct Rollout {
    name: String,
    opts: RolloutOptions,
    seed: u64,
    posterior: Option<PassPosterior>,
    /// One prior congestion field per world, drawn at reset.
    fields: Vec<Vec<f64>>,
    decisions: u64,
    /// The fleet's plan on graphs of more than [`LOCAL_ABOVE`] segments.
    fleet: Option<FleetPlan>,
    /// The learned prior of `prior=K`.
    prior: Option<Box<dyn CandidatePrior>>,
}

impl Rollout {
    /// A seeded planner.
    pub fn new(name: &str, opts: RolloutOptions, seed: u64) -> Self {
        Rollout {
            name: name.to_string(),
            opts,
            seed,
            posterior: None,
            fields: Vec::new(),
            decisions: 0,
            fleet: None,
            prior: None,
        }
    }

    /// The planner with a learned prior adding its targets to the candidates (`prior=K`).
    pub fn with_prior(mut self, prior: Box<dyn CandidatePrior>) -> Self {
        self.prior = Some(prior);
        self
    }

    /// The worlds of this decision: the real episode's public state with its hidden state
    /// drawn from the posterior.
    fn draw_worlds<'g>(&self, env: &Env<'g>, posterior: &PassPosterior) -> Vec<Env<'g>> {
        self.draw_remaining(env, posterior)
            .iter()
            .enumerate()
            .map(|(w, remaining)| env.imagine(remaining, &self.fields[w % self.fields.len()]))
            .collect()
    }

    /// Each world's remaining passes of every segment (0 where mapped), drawn from the
    /// posterior of what the fleet has seen.
    fn draw_remaining(&self, env: &Env<'_>, posterior: &PassPosterior) -> Vec<Vec<u32>> {
        let mut rng = ChaCha8Rng::seed_from_u64(marvin_base::seed::splitmix64(
            self.seed ^ self.decisions.wrapping_mul(marvin_base::seed::GOLDEN),
        ));
        let n = env.graph().n;
        (0..self.opts.worlds.max(1))
            .map(|_| {
                (0..n)
                    .map(|v| {
                        if env.is_mapped(v) {
                            0
                        } else {
                            posterior.sample_remaining(env.passes_made(v), &mut rng)
                        }
                    })
                    .collect()
            })
            .collect()
    }

    fn solver_options(&self, world: usize) -> SolverOptions {
        SolverOptions {
            seed: self.seed ^ (world as u64).wrapping_mul(marvin_base::seed::GOLDEN),
            max_iterations: self.opts.iterations,
            restarts: 1,
            ..SolverOptions::default()
        }
    }
}

/// The targets `prior` adds for `agent` with `prior=k` (none without a prior or with `k` 0).
fn prior_targets(
    prior: &mut Option<Box<dyn CandidatePrior>>,
    k: usize,
    (env, agent): (&Env<'_>, usize),
    tour: &[usize],
    open: &dyn Fn(usize) -> bool,
) -> Result<Vec<usize>> {
    match prior.as_mut() {
        Some(p) if k > 0 => p.rank(env, agent, tour, open, k),
        _ => Ok(Vec::new()),
    }
}

/// A world with its true travel times (all pairs and shortest cycles), computed once per
/// decision and shared by every candidate.
struct Scored<'g> {
    env: Env<'g>,
    costs: (DMatrix<f64>, Vec<f64>),
}

/// The candidate with the lowest mean cost over the worlds, `cost(c, w)` being candidate c's
/// cost in world w; every pair is scored in parallel. Every candidate runs in the same worlds,
/// so totals compare as means do; candidates come in vote order, so ties go to the move more
/// worlds chose.
fn cheapest(
    candidates: usize,
    worlds: usize,
    cost: impl Fn(usize, usize) -> Result<f64> + Sync,
) -> Result<usize> {
    let pairs: Vec<(usize, usize)> = (0..candidates)
        .flat_map(|c| (0..worlds).map(move |w| (c, w)))
        .collect();
    let costs: Vec<f64> = pairs
        .par_iter()
        .map(|&(c, w)| cost(c, w))
        .collect::<Result<_>>()?;
    let totals: Vec<f64> = costs
        .chunks(worlds.max(1))
        .map(|c| c.iter().sum())
        .collect();
    Ok((0..totals.len())
        .min_by(|&a, &b| totals[a].total_cmp(&totals[b]).then(a.cmp(&b)))
        .unwrap_or(0))
}

/// Unmapped segments the fleet does not avoid ([`Env::candidates`]) by believed distance from
/// `agent`, nearest first (ties by index).
pub fn nearest_unmapped(env: &Env<'_>, agent: usize) -> Vec<usize> {
    let mut dist = Vec::new();
    env.believed_distances(agent, &mut dist);
    let mut near: Vec<usize> = env.candidates().collect();
    near.sort_by(|&a, &b| dist[a].total_cmp(&dist[b]).then(a.cmp(&b)));
    near
}

/// A world's remainder, closed.
struct Closed {
    /// The objective's cost of the whole episode, seconds.
    cost: f64,
    /// The deciding agent's first move in the plan (`None`: an empty route, it could retire).
    first: Option<usize>,
    /// The plan as locations, per agent (empty for retired agents).
    plan: Vec<Vec<usize>>,
}

/// The full-information remainder of a world: the objective's cost (seconds) of the whole
/// episode when the working agents drive a short solver plan over what is left. With `warm`
/// (a plan of the world before the move, as locations per agent) the solver starts from that
/// plan less what the move has done, instead of from scratch.
fn close(
    world: &Env<'_>,
    costs: &(DMatrix<f64>, Vec<f64>),
    agent: usize,
    opts: &SolverOptions,
    close_as: Option<Objective>,
    warm: Option<&[Vec<usize>]>,
) -> Result<Closed> {
    let (cost, cycle) = costs;
    let working: Vec<usize> = (0..world.agents())
        .filter(|&a| !world.is_retired(a))
        .collect();
    let sites: Vec<usize> = world
        .unmapped()
        .flat_map(|v| std::iter::repeat_n(v, world.remaining_passes(v) as usize))
        .collect();
    let mut inst = fleet_instance(world, cost.clone(), cycle.clone(), &working, sites)?;
    if let Some(o) = close_as {
        inst = inst.with_objective(o);
    }
    let warmed = warm.and_then(|plan| {
        let routes = warm_routes(&inst, &working, agent, plan);
        solver::improve(&inst, &routes, opts).ok()
    });
    let tours = match warmed {
        Some(t) => t,
        None => solver::solve(&inst, opts)?,
    };
    let mut times: Vec<f64> = (0..world.agents())
        .map(|a| {
            let (pos, home) = (world.position(a), world.start(a));
            world.clock(a) + if pos == home { 0.0 } else { cost[(pos, home)] }
        })
        .collect();
    let finish = solver::finish_times(&inst, &tours.routes);
    let mut plan = vec![Vec::new(); world.agents()];
    for (k, &a) in working.iter().enumerate() {
        times[a] = finish[k];
        plan[a] = tours.routes[k].iter().map(|&s| inst.sites[s]).collect();
    }
    Ok(Closed {
        cost: world.objective().cost(&times),
        first: plan[agent].first().copied(),
        plan,
    })
}

/// A plan given as locations per agent, turned into routes over `inst`'s sites: each agent's
/// visits in order while the location still has a site, and what no visit claimed appended to
/// the deciding agent (or the first working one). The solver's check says whether it is
/// valid (the balance rule may not hold after a move).
fn warm_routes(
    inst: &solver::Instance,
    working: &[usize],
    agent: usize,
    plan: &[Vec<usize>],
) -> Vec<Vec<usize>> {
    let mut at: std::collections::HashMap<usize, Vec<usize>> = std::collections::HashMap::new();
    for (i, &l) in inst.sites.iter().enumerate().rev() {
        at.entry(l).or_default().push(i);
    }
    let mut routes: Vec<Vec<usize>> = working
        .iter()
        .map(|&a| {
            plan.get(a)
                .into_iter()
                .flatten()
                .filter_map(|l| at.get_mut(l).and_then(Vec::pop))
                .collect()
        })
        .collect();
    let home = working.iter().position(|&a| a == agent).unwrap_or(0);
    let mut left: Vec<usize> = at.into_values().flatten().collect();
    left.sort_unstable();
    if let Some(r) = routes.get_mut(home) {
        r.extend(left);
    }
    routes
}

impl Policy for Rollout {
    fn name(&self) -> &str {
        &self.name
    }

    fn reset(&mut self, env: &Env<'_>) -> Result<()> {
        let prior = env.prior();
        self.posterior = Some(PassPosterior::new(prior.passes));
        self.decisions = 0;
        if let Some(p) = self.prior.as_mut() {
            p.reset(env)?;
        }
        // The fleet's plan scores with free-flow times: its worlds draw passes only, so the
        // congestion fields are drawn only for the modes that play worlds out.
        if self.opts.fleet && env.graph().n > LOCAL_ABOVE {
            self.fields = Vec::new();
            self.fleet = Some(FleetPlan::new(env, self.seed)?);
            return Ok(());
        }
        self.fleet = None;
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed ^ 0x0052_4f4c_4c4f_5554);
        self.fields = (0..self.opts.worlds.max(1))
            .map(|_| prior.draw_congestion(env.graph(), &mut rng))
            .collect::<Result<_>>()?;
        Ok(())
    }

    fn act(&mut self, env: &Env<'_>, agent: usize) -> Result<Option<usize>> {
        let Some(posterior) = self.posterior.clone() else {
            self.reset(env)?;
            return self.act(env, agent);
        };
        if env.graph().n > LOCAL_ABOVE {
            if let Some(mut fleet) = self.fleet.take() {
                let decided = self.act_fleet(&mut fleet, env, agent, &posterior);
                self.fleet = Some(fleet);
                return decided;
            }
            return self.act_local(env, agent, &posterior);
        }
        let worlds: Vec<Scored<'_>> = self
            .draw_worlds(env, &posterior)
            .into_par_iter()
            .map(|w| {
                let costs = tour_costs(&w, |v| w.true_time(v))?;
                Ok(Scored { env: w, costs })
            })
            .collect::<Result<_>>()?;
        self.decisions += 1;

        // Every world's own plan votes for a first move.
        let roots: Vec<Closed> = worlds
            .par_iter()
            .enumerate()
            .map(|(i, w)| {
                close(
                    &w.env,
                    &w.costs,
                    agent,
                    &self.solver_options(i),
                    self.opts.close,
                    None,
                )
            })
            .collect::<Result<_>>()?;
        let votes: Vec<Option<usize>> = roots.iter().map(|r| r.first).collect();
        let mut candidates = self.candidates(env, agent, &votes, &nearest_unmapped(env, agent));
        let open = |v: usize| !env.is_mapped(v) && !env.avoids(v);
        for v in prior_targets(&mut self.prior, self.opts.prior, (env, agent), &[], &open)? {
            if !candidates.contains(&Some(v)) {
                candidates.push(Some(v));
            }
        }
        if candidates.len() == 1 {
            return Ok(candidates[0]);
        }
        let best = cheapest(candidates.len(), worlds.len(), |c, w| {
            let mut world = worlds[w].env.clone();
            world.advance(agent, candidates[c]);
            let warm = self.opts.warm.then_some(roots[w].plan.as_slice());
            Ok(close(
                &world,
                &worlds[w].costs,
                agent,
                &self.solver_options(w),
                self.opts.close,
                warm,
            )?
            .cost)
        })?;
        Ok(candidates[best])
    }

    fn observe(&mut self, env: &Env<'_>, agent: usize) {
        if let Some(p) = self.prior.as_mut() {
            p.observe(env, agent);
        }
    }
}

impl Rollout {
    /// A decision on a large graph that challenges the fleet's plan ([`super::fleet`]).
    fn act_fleet(
        &mut self,
        fleet: &mut FleetPlan,
        env: &Env<'_>,
        agent: usize,
        posterior: &PassPosterior,
    ) -> Result<Option<usize>> {
        let worlds = self.draw_remaining(env, posterior);
        self.decisions += 1;
        let mut near = nearest_unmapped(env, agent);
        near.truncate(self.opts.nearest);
        let (prior, k) = (&mut self.prior, self.opts.prior);
        fleet.decide(
            env,
            agent,
            &worlds,
            &near,
            (self.opts.candidates, self.opts.nearest),
            &mut |tour, open| prior_targets(prior, k, (env, agent), tour, open),
        )
    }

    /// A decision on a large graph: the same sampled worlds, candidates and common random
    /// numbers, but each world is closed by a one-vehicle tour over the agent's `local`
    /// nearest unmapped segments (their passes in that world), from the candidate back to where
    /// the agent decides. The other vehicles and the rest of the city are left out: they are
    /// the same whatever this agent does next.
    fn act_local(
        &mut self,
        env: &Env<'_>,
        agent: usize,
        posterior: &PassPosterior,
    ) -> Result<Option<usize>> {
        let mut near = nearest_unmapped(env, agent);
        near.truncate(self.opts.local.max(1));
        if near.len() <= 1 {
            return Ok(near.first().copied());
        }
        let here = env.position(agent);
        // Location 0 is where the agent decides; the neighbourhood follows.
        let mut locs = vec![here];
        locs.extend(near.iter().copied().filter(|&v| v != here));
        let index = |v: usize| locs.iter().position(|&l| l == v);
        let worlds: Vec<Scored<'_>> = self
            .draw_worlds(env, posterior)
            .into_par_iter()
            .map(|w| {
                let m = locs.len();
                let (mut cost, mut cycle, mut d) = (DMatrix::zeros(m, m), vec![0.0; m], Vec::new());
                for (i, &a) in locs.iter().enumerate() {
                    w.true_distances(a, &mut d);
                    for (j, &b) in locs.iter().enumerate() {
                        if i == j {
                            cycle[i] = d[a];
                        } else {
                            cost[(i, j)] = d[b];
                        }
                    }
                }
                Scored {
                    env: w,
                    costs: (cost, cycle),
                }
            })
            .collect();
        self.decisions += 1;
        let local_tour =
            |world: &Env<'_>, w: usize, start: usize| -> Result<(f64, Option<usize>)> {
                let (cost, cycle) = &worlds[w].costs;
                let sites: Vec<usize> = near
                    .iter()
                    .filter(|&&v| !world.is_mapped(v))
                    .flat_map(|&v| {
                        let i = index(v).unwrap_or(0);
                        std::iter::repeat_n(i, world.remaining_passes(v) as usize)
                    })
                    .collect();
                let inst = solver::Instance::new(cost.clone(), cycle.clone(), vec![start], sites)?
                    .with_ends(vec![0])?;
                let tours = solver::solve(&inst, &self.solver_options(w))?;
                let first = tours.routes[0].first().map(|&s| locs[inst.sites[s]]);
                Ok((tours.cost, first))
            };
        let votes: Vec<Option<usize>> = (0..worlds.len())
            .into_par_iter()
            .map(|w| Ok(local_tour(&worlds[w].env, w, 0)?.1))
            .collect::<Result<_>>()?;
        let candidates: Vec<usize> = self
            .candidates(env, agent, &votes, &near)
            .into_iter()
            .flatten()
            .collect();
        if candidates.len() <= 1 {
            return Ok(candidates.first().copied().or(Some(near[0])));
        }
        let best = cheapest(candidates.len(), worlds.len(), |c, w| {
            let mut world = worlds[w].env.clone();
            let target = candidates[c];
            world.advance(agent, Some(target));
            let moved = world.clock(agent) - env.clock(agent);
            Ok(moved + local_tour(&world, w, index(target).unwrap_or(0))?.0)
        })?;
        Ok(Some(candidates[best]))
    }

    /// The moves worth simulating: the worlds' votes (most voted first, retiring only where
    /// allowed and another vehicle works), then the first `nearest` of `near` (unmapped
    /// segments, nearest first).
    fn candidates(
        &self,
        env: &Env<'_>,
        agent: usize,
        votes: &[Option<usize>],
        near: &[usize],
    ) -> Vec<Option<usize>> {
        // Retiring is only ever a voted move: a world's plan left the agent nothing. Under
        // `paper` that happens only when the balance rule leaves it no share of what remains,
        // which is when the oracle and the re-planner send a vehicle home too; the last
        // working vehicle never retires.
        let may_retire = (0..env.agents()).any(|a| a != agent && !env.is_retired(a));
        let mut tally: Vec<(Option<usize>, usize)> = Vec::new();
        for &v in votes {
            if v.is_none() && !may_retire {
                continue;
            }
            // A world's plan may start with a segment reported blocked: not while it is.
            if v.is_some_and(|v| env.avoids(v)) {
                continue;
            }
            match tally.iter_mut().find(|(c, _)| *c == v) {
                Some((_, n)) => *n += 1,
                None => tally.push((v, 1)),
            }
        }
        tally.sort_by_key(|t| std::cmp::Reverse(t.1));
        let mut out: Vec<Option<usize>> = tally
            .into_iter()
            .take(self.opts.candidates.max(1))
            .map(|(c, _)| c)
            .collect();
        for &v in near.iter().take(self.opts.nearest) {
            if !out.contains(&Some(v)) {
                out.push(Some(v));
            }
        }
        if out.is_empty() {
            // Only retiring was voted for and it is not allowed: the nearest segment.
            out.extend(near.first().map(|&v| Some(v)));
        }
        out
    }
}

/// The re-planner with expected costs (see the module doc).
#[derive(Debug, Clone)]
pub struct ExpectedReplan {
    seed: u64,
    plans: usize,
    posterior: Option<PassPosterior>,
    /// Mean prior slowdown of each segment, for those nobody has driven.
    mean_factor: Vec<f64>,
    tours: Vec<VecDeque<usize>>,
    active: Vec<bool>,
}

impl ExpectedReplan {
    /// A seeded expected-cost re-planner.
    pub fn new(seed: u64) -> Self {
        ExpectedReplan {
            seed,
            plans: 0,
            posterior: None,
            mean_factor: Vec::new(),
            tours: Vec::new(),
            active: Vec::new(),
        }
    }

    /// Number of plans made so far in the episode.
    pub fn plans(&self) -> usize {
        self.plans
    }

    fn plan(&mut self, env: &Env<'_>) -> Result<()> {
        let Some(posterior) = &self.posterior else {
            return self.reset(env);
        };
        let g = env.graph();
        let time = |v: usize| {
            if env.is_observed(v) {
                env.believed_time(v)
            } else {
                g.free_flow_s[v] * self.mean_factor[v]
            }
        };
        let (cost, cycle) = tour_costs(env, time)?;
        let agents: Vec<usize> = (0..env.agents()).filter(|&a| self.active[a]).collect();
        let sites: Vec<usize> = env
            .candidates()
            .flat_map(|v| {
                let r = posterior
                    .expected_remaining(env.passes_made(v))
                    .round()
                    .max(1.0);
                std::iter::repeat_n(v, r as usize)
            })
            .collect();
        let seed = self.seed.wrapping_add(self.plans as u64);
        plan_into(env, (cost, cycle), &agents, sites, seed, &mut self.tours)?;
        self.plans += 1;
        Ok(())
    }

    /// Whether some unmapped segment has no visit left in any agent's plan.
    fn stale(&self, env: &Env<'_>) -> bool {
        let mut planned = vec![false; env.graph().n];
        for q in &self.tours {
            for &v in q {
                planned[v] = true;
            }
        }
        env.candidates().any(|v| !planned[v])
    }
}

impl Policy for ExpectedReplan {
    fn name(&self) -> &str {
        "replan-expected"
    }

    fn reset(&mut self, env: &Env<'_>) -> Result<()> {
        let prior = env.prior();
        let g = env.graph();
        self.posterior = Some(PassPosterior::new(prior.passes));
        self.mean_factor = prior.mean_slowdown(g, self.seed ^ 0x4558_5045_4354)?;
        self.plans = 0;
        self.tours = vec![VecDeque::new(); env.agents()];
        self.active = vec![true; env.agents()];
        self.plan(env)
    }

    fn act(&mut self, env: &Env<'_>, agent: usize) -> Result<Option<usize>> {
        if self.stale(env) {
            self.active = (0..env.agents())
                .map(|a| self.active[a] && !env.is_retired(a))
                .collect();
            self.plan(env)?;
        }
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
