//! [`Follow`]: drives a plan made beforehand (`marvin plan`), re-planning only where it cannot
//! be followed.
//!
//! Each vehicle is given its planned route as a queue of segments in driving order and goes to
//! the next one not yet mapped, so that under traffic it drives the plan's order whatever the
//! clock says. Where the plan cannot be followed — a planned segment reported blocked (it is
//! passed over until it opens), or a vehicle whose plan is done while segments that nobody's
//! plan still holds are unmapped (the traffic model left some out, or more passes were needed
//! than planned) — the vehicle plans a tour of its own over those orphans, as the re-planner
//! would, and counts it: the counts say how far the run stayed on the plan.

use super::baselines::{free_flow_costs, next_unmapped, plan_into};
use super::Policy;
use crate::env::Env;
use marvin_base::error::Result;
use nalgebra::DMatrix;
use std::collections::VecDeque;

/// How a followed run went, decision by decision.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct FollowStats {
    /// Decisions that took the vehicle's next planned segment.
    pub followed: usize,
    /// Decisions that took a segment of a vehicle's own re-plan.
    pub replanned: usize,
    /// Re-plans made.
    pub plans: usize,
}

/// Follows given routes, one queue of segments per vehicle (see the module doc).
#[derive(Debug, Clone)]
pub struct Follow {
    seed: u64,
    /// The plan as given, kept for a new episode.
    plan: Vec<VecDeque<usize>>,
    /// What is left of each vehicle's plan.
    queues: Vec<VecDeque<usize>>,
    /// Each vehicle's own re-plan, once its plan is done.
    own: Vec<VecDeque<usize>>,
    /// The free-flow tour costs the re-plans use, once computed.
    cost: Option<(DMatrix<f64>, Vec<f64>)>,
    stats: FollowStats,
}

impl Follow {
    /// Follows `plan` (one queue of segment indices per vehicle, in driving order); `seed`
    /// seeds the re-plans.
    pub fn new(plan: Vec<VecDeque<usize>>, seed: u64) -> Self {
        Follow {
            seed,
            queues: plan.clone(),
            own: vec![VecDeque::new(); plan.len()],
            plan,
            cost: None,
            stats: FollowStats::default(),
        }
    }

    /// The decisions so far.
    pub fn stats(&self) -> FollowStats {
        self.stats
    }

    /// The unmapped segments that no vehicle's plan still holds: the work a vehicle whose plan
    /// is done takes on.
    fn orphans(&self, env: &Env<'_>) -> Vec<usize> {
        let mut held = vec![false; env.graph().n];
        for q in &self.queues {
            for &v in q {
                held[v] = true;
            }
        }
        env.candidates().filter(|&v| !held[v]).collect()
    }
}

impl Policy for Follow {
    fn name(&self) -> &str {
        "follow"
    }

    fn reset(&mut self, env: &Env<'_>) -> Result<()> {
        if self.plan.len() != env.agents() {
            return Err(marvin_base::error::Error::Invalid(format!(
                "the plan has routes for {} vehicles and the fleet has {}",
                self.plan.len(),
                env.agents()
            )));
        }
        let n = env.graph().n;
        if let Some(v) = self.plan.iter().flatten().find(|&&v| v >= n) {
            return Err(marvin_base::error::Error::Invalid(format!(
                "the plan names segment {v}, and the region has {n}"
            )));
        }
        self.queues.clone_from(&self.plan);
        self.own = vec![VecDeque::new(); env.agents()];
        self.cost = None;
        self.stats = FollowStats::default();
        Ok(())
    }

    fn act(&mut self, env: &Env<'_>, agent: usize) -> Result<Option<usize>> {
        if let Some(v) = next_unmapped(env, &mut self.queues[agent]) {
            self.stats.followed += 1;
            return Ok(Some(v));
        }
        if let Some(v) = next_unmapped(env, &mut self.own[agent]) {
            self.stats.replanned += 1;
            return Ok(Some(v));
        }
        let orphans = self.orphans(env);
        if orphans.is_empty() {
            // The plan's work is done or in the other vehicles' hands: this one goes home, as
            // the plan has it.
            return Ok(None);
        }
        let costs = free_flow_costs(env, &mut self.cost)?;
        let seed = self.seed.wrapping_add(self.stats.plans as u64);
        plan_into(env, costs, &[agent], orphans, seed, &mut self.own)?;
        self.stats.plans += 1;
        let next = next_unmapped(env, &mut self.own[agent]);
        if next.is_some() {
            self.stats.replanned += 1;
        }
        Ok(next)
    }
}

#[cfg(test)]
mod tests {
    use super::super::baselines::tests::ring;
    use super::*;
    use crate::env::graph::EnvGraph;
    use crate::env::{EpisodeSetup, Execution};
    use crate::traffic::Congestion;

    fn env(g: &EnvGraph, passes: Vec<u32>) -> Env<'_> {
        let n = g.n;
        Env::new(
            g,
            EpisodeSetup {
                starts: vec![0, 3],
                passes,
                congestion: Congestion::free_flow(n),
            },
        )
        .expect("env")
    }

    #[test]
    fn a_plan_that_covers_the_work_is_driven_as_planned() {
        let g = ring(6);
        let plan = vec![[1, 2].into_iter().collect(), [4, 5].into_iter().collect()];
        let mut follow = Follow::new(plan, 1);
        let res = env(&g, vec![1; 6])
            .run(&mut follow, Execution::Async)
            .expect("runs");
        assert_eq!(res.unmapped, 0);
        assert_eq!(res.routes[0][..3], [0, 1, 2]);
        assert_eq!(res.routes[1][..3], [3, 4, 5]);
        assert_eq!(
            follow.stats(),
            FollowStats {
                followed: 4,
                replanned: 0,
                plans: 0
            }
        );
    }

    #[test]
    fn work_the_plan_does_not_hold_is_re_planned_by_a_vehicle_whose_plan_is_done() {
        let g = ring(6);
        // Segment 2 needs a second pass the plan did not know of; 5 is in nobody's plan.
        let plan = vec![[1, 2].into_iter().collect(), [4].into_iter().collect()];
        let mut follow = Follow::new(plan, 1);
        let res = env(&g, vec![1, 1, 2, 1, 1, 1])
            .run(&mut follow, Execution::Async)
            .expect("runs");
        assert_eq!(res.unmapped, 0);
        let s = follow.stats();
        assert_eq!(s.followed, 3);
        assert!(s.replanned >= 2 && s.plans >= 1, "{s:?}");
    }

    #[test]
    fn a_plan_for_another_fleet_is_refused() {
        let g = ring(6);
        let mut follow = Follow::new(vec![[1].into_iter().collect()], 1);
        let e = follow
            .reset(&env(&g, vec![1; 6]))
            .expect_err("one route for two vehicles")
            .to_string();
        assert!(e.contains("1 vehicles") && e.contains("2"), "{e}");
    }
}
