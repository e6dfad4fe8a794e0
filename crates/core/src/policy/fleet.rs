//! The rollout planner on whole cities: the fleet's plan as the incumbent, repaired around
//! every new fact and challenged at every decision on sampled worlds (docs/design.md §7).
//!
//! On graphs of more than [`super::LOCAL_ABOVE`] segments a fleet-wide solve per sampled world
//! and candidate does not fit a decision, so the rollout keeps one fleet plan, the
//! re-planner's ([`Replan`]): tours over every unmapped segment once, balanced under `paper`,
//! min-max under `makespan`, solved afresh only when the deciding vehicle's tour is empty.
//! Between solves the plan is repaired instead:
//!
//! - **Repair.** A segment that is still unmapped after its planned visit (its "not done"
//!   report), or that no tour holds for another reason, is inserted where it costs the fleet
//!   least: into any working vehicle's tour, the deciding vehicle's next move included (driving
//!   the segment's shortest cycle at once), by cheapest insertion under the episode's
//!   objective. The re-planner instead leaves it until some vehicle's tour runs out.
//! - **Challenge.** The candidates are the plan's next target for the deciding vehicle, the
//!   next few of its tour (`k`), and its nearest unmapped segments (`near`), which may be
//!   another vehicle's: taking one moves it out of that tour. Each candidate's plan is scored
//!   in every sampled world (the pass posterior's draw of each unmapped segment's remaining
//!   passes, as for the small graphs) by the objective's cost of the whole fleet: each tour's
//!   time from where its vehicle is, through its targets, home, plus one shortest cycle for
//!   every pass a target needs beyond the planned one. The plan's own move wins ties.
//! - **Spoken-for targets.** Under SUMO a decision does not move the vehicle, so while one
//!   vehicle decides the others are still on their way. A target some vehicle is driving to is
//!   left out of the repair and the candidates, and that vehicle's tour is scored from there:
//!   without this the repair put such targets into a second tour, and the rollout measured
//!   dearer than re-planning under SUMO while cheaper in the macroscopic model
//!   (docs/rollout.md, "Whole cities").
//!
//! The times are the free-flow all-pairs times the re-planner plans with, so what the rollout
//! changes is only what it decides, never what it believes about the roads.
//!
//! # Why hand-written
//! Cheapest insertion and move scoring over the project's own plan and posterior; a routing
//! crate would re-solve, which is the cost this avoids.

use super::baselines::Replan;
use crate::env::Env;
use marvin_base::error::Result;

/// The incumbent fleet plan and the times it is scored with.
///
/// The rollout challenges it ([`Self::decide`]); a policy that chooses the next target itself
/// (windowed MARVIN, `marvin_model`) asks for the deciding vehicle's repaired tour
/// ([`Self::tour`]) and hands its choice back ([`Self::assign`]), so the plan goes on around it.
#[derive(Debug, Clone)]
pub struct FleetPlan {
    incumbent: Replan,
    /// Each vehicle's last target: while it is on its way there (under SUMO a decision does
    /// not move the vehicle), the target is spoken for and its tour goes on from there.
    heading: Vec<Option<usize>>,
}

/// A vehicle's tour as the scoring sees it: where it is, its targets, its home.
struct Tour {
    from: usize,
    targets: Vec<usize>,
    home: usize,
    clock: f64,
}

/// Targets a caller adds to a decision's candidates, given the deciding vehicle's repaired tour
/// and which targets are open to it (a learned prior's, `rollout:prior=K`).
pub(crate) type ExtraCandidates<'a> =
    dyn FnMut(&[usize], &dyn Fn(usize) -> bool) -> Result<Vec<usize>> + 'a;

impl FleetPlan {
    /// The re-planner's first plan of the episode.
    pub fn new(env: &Env<'_>, seed: u64) -> Result<Self> {
        let mut incumbent = Replan::new(seed);
        crate::env::Policy::reset(&mut incumbent, env)?;
        Ok(FleetPlan {
            incumbent,
            heading: vec![None; env.agents()],
        })
    }

    /// Free-flow time of the leg from the end of `u` to the end of `v` (`u == v`: driving `v`
    /// again, its shortest cycle).
    fn leg(&self, env: &Env<'_>, u: usize, v: usize) -> f64 {
        env.graph().dense_s(u, v)
    }

    /// The way home from the end of `u` (nothing if it is the home).
    fn back(&self, env: &Env<'_>, u: usize, home: usize) -> f64 {
        if u == home {
            0.0
        } else {
            env.graph().dist_s[(u, home)]
        }
    }

    /// A tour's time under the plan, without the passes beyond the planned ones.
    fn time(&self, env: &Env<'_>, t: &Tour) -> f64 {
        let mut at = t.from;
        let mut s = t.clock;
        for &v in &t.targets {
            s += self.leg(env, at, v);
            at = v;
        }
        s + self.back(env, at, t.home)
    }

    /// Every vehicle's tour of the incumbent: its targets still unmapped and not avoided
    /// (empty for a vehicle the plan has retired).
    fn tours(&self, env: &Env<'_>) -> Vec<Tour> {
        (0..env.agents()).map(|a| self.tour_of(env, a)).collect()
    }

    /// Vehicle `a`'s tour of the incumbent (see [`Self::tours`]).
    fn tour_of(&self, env: &Env<'_>, a: usize) -> Tour {
        let here = env.position(a);
        let (from, clock) = match self.on_the_way_to(env, a) {
            Some(t) => (t, env.clock(a) + self.leg(env, here, t)),
            None => (here, env.clock(a)),
        };
        Tour {
            from,
            targets: if self.incumbent.is_active(a) && !env.is_retired(a) {
                self.incumbent
                    .queue(a)
                    .iter()
                    .copied()
                    .filter(|&v| !env.is_mapped(v) && !env.avoids(v))
                    .collect()
            } else {
                Vec::new()
            },
            home: env.start(a),
            clock,
        }
    }

    /// The target vehicle `a` is driving to and has not reached yet (never in the macroscopic
    /// model, where a decision moves the vehicle; under SUMO the other vehicles are on their
    /// way while one decides).
    fn on_the_way_to(&self, env: &Env<'_>, a: usize) -> Option<usize> {
        self.heading[a].filter(|&t| t != env.position(a) && !env.is_retired(a))
    }

    /// Inserts every unmapped segment that no tour holds where it costs the fleet least
    /// (under `makespan` the largest finishing time first, then the added time).
    fn repair(&mut self, env: &Env<'_>) {
        let n = env.graph().n;
        let mut planned = vec![false; n];
        for a in 0..env.agents() {
            for &v in self.incumbent.queue(a) {
                planned[v] = true;
            }
        }
        // A target some vehicle is on its way to is spoken for.
        for a in 0..env.agents() {
            if let Some(t) = self.on_the_way_to(env, a) {
                planned[t] = true;
            }
        }
        let missing: Vec<usize> = env.candidates().filter(|&v| !planned[v]).collect();
        if missing.is_empty() {
            return;
        }
        let minmax = env.objective() == crate::objective::Objective::Makespan;
        let working: Vec<usize> = (0..env.agents())
            .filter(|&a| self.incumbent.is_active(a) && !env.is_retired(a))
            .collect();
        if working.is_empty() {
            return;
        }
        let mut tours = self.tours(env);
        let mut times: Vec<f64> = tours.iter().map(|t| self.time(env, t)).collect();
        for v in missing {
            // (key, added time, vehicle, position in its targets)
            let mut best: Option<(f64, f64, usize, usize)> = None;
            for &a in &working {
                let t = &tours[a];
                let others = working
                    .iter()
                    .filter(|&&b| b != a)
                    .map(|&b| times[b])
                    .fold(0.0, f64::max);
                for i in 0..=t.targets.len() {
                    let prev = if i == 0 { t.from } else { t.targets[i - 1] };
                    let added = match t.targets.get(i) {
                        Some(&next) => {
                            self.leg(env, prev, v) + self.leg(env, v, next)
                                - self.leg(env, prev, next)
                        }
                        None => {
                            self.leg(env, prev, v) + self.back(env, v, t.home)
                                - self.back(env, prev, t.home)
                        }
                    };
                    let key = if minmax {
                        others.max(times[a] + added)
                    } else {
                        added
                    };
                    if best.is_none_or(|(k, d, _, _)| (key, added) < (k, d)) {
                        best = Some((key, added, a, i));
                    }
                }
            }
            let Some((_, added, a, i)) = best else {
                continue;
            };
            // The position among the targets, as a position in the raw queue (which may still
            // hold mapped or avoided segments).
            let queue = self.incumbent.queue_mut(a);
            let raw = match tours[a].targets.get(i) {
                Some(&next) => queue.iter().position(|&u| u == next).unwrap_or(queue.len()),
                None => queue.len(),
            };
            queue.insert(raw, v);
            tours[a].targets.insert(i, v);
            times[a] += added;
        }
    }

    /// The fleet's cost of `tours` in a world whose unmapped segments need `remaining` passes.
    fn score(&self, env: &Env<'_>, tours: &[Tour], base: &[f64], remaining: &[u32]) -> f64 {
        let times: Vec<f64> = tours
            .iter()
            .zip(base)
            .map(|(t, &b)| {
                b + t
                    .targets
                    .iter()
                    .map(|&v| f64::from(remaining[v].saturating_sub(1)) * self.leg(env, v, v))
                    .sum::<f64>()
            })
            .collect();
        env.objective().search_key(&times)
    }

    /// The deciding `agent`'s next target: the plan's, or a candidate that scores better over
    /// `worlds` (each world: the remaining passes of every segment). `k` more of the agent's
    /// own targets, its `near` nearest unmapped segments (`nearest`, nearest first) and what
    /// `extra` adds (a learned prior's targets, given the agent's repaired tour and which
    /// targets are open to it) are challenged.
    pub(crate) fn decide(
        &mut self,
        env: &Env<'_>,
        agent: usize,
        worlds: &[Vec<u32>],
        nearest: &[usize],
        (k, near): (usize, usize),
        extra: &mut ExtraCandidates<'_>,
    ) -> Result<Option<usize>> {
        let Some(front) = self.prepare(env, agent)? else {
            return Ok(None);
        };
        let tours = self.tours(env);
        let mut candidates = vec![front];
        for &v in tours[agent]
            .targets
            .iter()
            .skip(1)
            .take(k.saturating_sub(1))
        {
            if !candidates.contains(&v) {
                candidates.push(v);
            }
        }
        for &v in nearest.iter().take(near) {
            if !candidates.contains(&v) && !self.spoken_for(env, agent, v) {
                candidates.push(v);
            }
        }
        let open =
            |v: usize| !env.is_mapped(v) && !env.avoids(v) && !self.spoken_for(env, agent, v);
        for v in extra(&tours[agent].targets, &open)? {
            if !candidates.contains(&v) && open(v) {
                candidates.push(v);
            }
        }
        if candidates.len() == 1 || worlds.is_empty() {
            self.incumbent.take(agent);
            self.heading[agent] = Some(front);
            return Ok(Some(front));
        }
        let mut best = (f64::INFINITY, front);
        for &c in &candidates {
            let moved = self.with_first(env, &tours, agent, c);
            let base: Vec<f64> = moved.iter().map(|t| self.time(env, t)).collect();
            let total: f64 = worlds
                .iter()
                .map(|w| self.score(env, &moved, &base, w))
                .sum();
            if total < best.0 {
                best = (total, c);
            }
        }
        let chosen = best.1;
        self.remove_first(env, chosen);
        self.heading[agent] = Some(chosen);
        Ok(Some(chosen))
    }

    /// The deciding `agent`'s plan, made ready for a decision: its next target, or `None`
    /// where the plan sends it home. Whatever it was heading for is open again (a vehicle
    /// decides again on its way when its way is blocked). A vehicle with nothing left is
    /// planned afresh, as the re-planner does (which may send it home for good); otherwise the
    /// plan is repaired around what changed.
    fn prepare(&mut self, env: &Env<'_>, agent: usize) -> Result<Option<usize>> {
        self.heading[agent] = None;
        if self.incumbent.peek(env, agent)?.is_none() {
            return Ok(None);
        }
        self.repair(env);
        self.incumbent.peek(env, agent)
    }

    /// Takes the first tour entry of `v` out of the plan (a vehicle is now sent there).
    fn remove_first(&mut self, env: &Env<'_>, v: usize) {
        for a in 0..env.agents() {
            let q = self.incumbent.queue_mut(a);
            if let Some(i) = q.iter().position(|&u| u == v) {
                q.remove(i);
                break;
            }
        }
    }

    /// The deciding `agent`'s tour for a policy that chooses itself: its unmapped targets in
    /// the plan's order after the plan is repaired around what changed ([`Self::decide`]'s
    /// first step), or `None` where the plan sends the vehicle home (a retired vehicle, or
    /// the re-planner's fresh plan leaving it nothing).
    pub fn tour(&mut self, env: &Env<'_>, agent: usize) -> Result<Option<Vec<usize>>> {
        if self.prepare(env, agent)?.is_none() {
            return Ok(None);
        }
        Ok(Some(self.tour_of(env, agent).targets))
    }

    /// Whether another vehicle than `agent` is on its way to `v` (the spoken-for targets of
    /// the module doc: a chooser leaves them alone).
    pub fn spoken_for(&self, env: &Env<'_>, agent: usize, v: usize) -> bool {
        (0..env.agents()).any(|b| b != agent && self.on_the_way_to(env, b) == Some(v))
    }

    /// Hands `agent`'s tour back to the fleet: a chooser retired the vehicle, and the next
    /// repair inserts its targets into the tours of those still working.
    pub fn release(&mut self, agent: usize) {
        self.incumbent.drop_agent(agent);
        self.heading[agent] = None;
    }

    /// Sends `agent` to `v`, chosen after [`Self::tour`]: `v` leaves the tour that held it
    /// (the agent's own first), and the rest of the plan goes on as it was.
    pub fn assign(&mut self, env: &Env<'_>, agent: usize, v: usize) {
        let own = self.incumbent.queue_mut(agent);
        match own.iter().position(|&u| u == v) {
            Some(i) => {
                own.remove(i);
            }
            None => self.remove_first(env, v),
        }
        self.heading[agent] = Some(v);
    }

    /// The tours with `agent` going to `c` first and `c` taken out of whichever tour held it.
    fn with_first(&self, env: &Env<'_>, tours: &[Tour], agent: usize, c: usize) -> Vec<Tour> {
        (0..env.agents())
            .map(|a| {
                let t = &tours[a];
                let mut targets: Vec<usize> =
                    t.targets.iter().copied().filter(|&v| v != c).collect();
                if a == agent {
                    targets.insert(0, c);
                }
                Tour {
                    from: t.from,
                    targets,
                    home: t.home,
                    clock: t.clock,
                }
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::graph::{synthetic, EnvGraph};
    use crate::env::EpisodeSetup;
    use crate::objective::Objective;
    use crate::traffic::Congestion;

    fn env(g: &EnvGraph, objective: Objective) -> Env<'_> {
        let setup = EpisodeSetup {
            starts: vec![0, 20, 40],
            passes: vec![2; g.n],
            congestion: Congestion::free_flow(g.n),
        };
        Env::new(g, setup).expect("env").with_objective(objective)
    }

    /// The fleet's cost of the incumbent as it stands (one planned visit per target).
    fn plan_key(p: &FleetPlan, env: &Env<'_>) -> f64 {
        let times: Vec<f64> = p.tours(env).iter().map(|t| p.time(env, t)).collect();
        env.objective().search_key(&times)
    }

    /// How often each segment is planned over all tours.
    fn planned(p: &FleetPlan, env: &Env<'_>) -> Vec<usize> {
        let mut n = vec![0; env.graph().n];
        for a in 0..env.agents() {
            for &v in p.incumbent.queue(a) {
                n[v] += 1;
            }
        }
        n
    }

    #[test]
    fn repair_puts_a_missing_segment_where_the_fleet_pays_least() {
        let g = synthetic(60, 5);
        for objective in [Objective::Paper, Objective::Makespan] {
            let env = env(&g, objective);
            let mut p = FleetPlan::new(&env, 3).expect("plan");
            assert!(planned(&p, &env).iter().all(|&k| k <= 1));
            // Take one target out of a tour, as a visit that left it unmapped does.
            let v = p.incumbent.queue(1)[2];
            p.incumbent.queue_mut(1).retain(|&u| u != v);
            let before = plan_key(&p, &env);
            // Every place it could go, tried by hand.
            let mut best = f64::INFINITY;
            for a in 0..env.agents() {
                for i in 0..=p.incumbent.queue(a).len() {
                    let mut q = p.clone();
                    q.incumbent.queue_mut(a).insert(i, v);
                    best = best.min(plan_key(&q, &env));
                }
            }
            p.repair(&env);
            assert_eq!(planned(&p, &env)[v], 1, "{objective}: planned once");
            let after = plan_key(&p, &env);
            // Nothing is added where the segment lies on the way between two targets.
            assert!(after >= before - 1e-9, "{objective}");
            assert!(
                (after - best).abs() < 1e-6,
                "{objective}: repaired plan {after:.3}, the cheapest insertion {best:.3}"
            );
        }
    }

    #[test]
    fn a_decision_takes_the_candidate_cheapest_over_the_worlds_and_the_plan_on_ties() {
        let g = synthetic(60, 7);
        for objective in [Objective::Paper, Objective::Makespan] {
            let env = env(&g, objective);
            let p = FleetPlan::new(&env, 3).expect("plan");
            let front = p.incumbent.queue(0)[0];
            let near: Vec<usize> = env.candidates().filter(|&v| v != front).take(2).collect();
            let tours = p.tours(&env);
            let mut candidates: Vec<usize> = tours[0].targets.iter().copied().take(3).collect();
            for &v in &near {
                if !candidates.contains(&v) {
                    candidates.push(v);
                }
            }
            // A prior's target: the last of another vehicle's tour, far from the plan's front.
            let far = *tours[1].targets.last().expect("vehicle 1 works");
            // Worlds where every unmapped segment needs one pass, and worlds where the plan's
            // front needs many.
            let mut heavy = vec![vec![1u32; g.n]; 3];
            for w in &mut heavy {
                w[front] = 9;
            }
            for worlds in [vec![vec![1u32; g.n]; 3], heavy] {
                let mean = |c: usize| {
                    let moved = p.with_first(&env, &tours, 0, c);
                    let base: Vec<f64> = moved.iter().map(|t| p.time(&env, t)).collect();
                    worlds
                        .iter()
                        .map(|w| p.score(&env, &moved, &base, w))
                        .sum::<f64>()
                };
                for extra in [Vec::new(), vec![far]] {
                    let mut offered = candidates.clone();
                    offered.extend(extra.iter().filter(|v| !candidates.contains(v)));
                    let best = offered
                        .iter()
                        .copied()
                        .min_by(|&a, &b| mean(a).total_cmp(&mean(b)))
                        .expect("candidates");
                    let mut q = p.clone();
                    let mut seen_tour = Vec::new();
                    let c = q
                        .decide(&env, 0, &worlds, &near, (3, 2), &mut |tour, open| {
                            seen_tour = tour.to_vec();
                            Ok(extra.iter().copied().filter(|&v| open(v)).collect())
                        })
                        .expect("decide")
                        .expect("a target");
                    assert_eq!(
                        seen_tour, tours[0].targets,
                        "the prior reads the repaired tour"
                    );
                    assert!(offered.contains(&c), "{objective}: {c} is a candidate");
                    assert!(
                        mean(c) <= mean(best) + 1e-9,
                        "{objective}: chose {c}, cheapest {best} of {offered:?}"
                    );
                    if mean(front) <= mean(best) + 1e-9 {
                        assert_eq!(c, front, "{objective}: ties go to the plan");
                    }
                    // The chosen target left every tour; everything else is still planned once.
                    let counts = planned(&q, &env);
                    assert_eq!(counts[c], 0);
                    for v in env.candidates().filter(|&v| v != c) {
                        assert_eq!(counts[v], 1, "{objective}: segment {v}");
                    }
                }
            }
        }
    }

    #[test]
    fn a_chooser_takes_any_target_and_a_released_tour_goes_to_the_others() {
        let g = synthetic(60, 9);
        let env = env(&g, Objective::Paper);
        let mut p = FleetPlan::new(&env, 3).expect("plan");
        let own = p
            .tour(&env, 0)
            .expect("repair")
            .expect("work for vehicle 0");
        assert_eq!(own, p.tours(&env)[0].targets);
        // Vehicle 0 takes a target of vehicle 2's tour: it leaves that tour, and it is spoken
        // for while vehicle 0 drives there.
        let theirs = p.tours(&env)[2].targets[1];
        p.assign(&env, 0, theirs);
        assert_eq!(planned(&p, &env)[theirs], 0);
        assert!(p.spoken_for(&env, 1, theirs) && !p.spoken_for(&env, 0, theirs));
        // Vehicle 1 retires: its tour is repaired into the tours of 0 and 2 at the next
        // decision, and no plan gives it work again.
        let left = p.tours(&env)[1].targets.clone();
        p.release(1);
        let next = p
            .tour(&env, 2)
            .expect("repair")
            .expect("work for vehicle 2");
        let counts = planned(&p, &env);
        for v in left {
            assert_eq!(
                counts[v], 1,
                "segment {v} of the released tour is planned once"
            );
        }
        assert!(p.tours(&env)[1].targets.is_empty());
        assert!(!next.is_empty());
    }
}
