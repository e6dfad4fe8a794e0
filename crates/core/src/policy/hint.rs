//! [`PlanHint`]: the re-planning solver's plan kept beside a learned policy, as the two `plan`
//! input columns of the network (the `plan` inputs of `marvin_model`).
//!
//! The network reads where the re-planner would send the vehicle next and in which order it
//! would take the rest, and decides itself. While it follows the plan, the plan goes on exactly
//! as [`Replan`] drives it, so a network that always follows "plan_next" is the re-planner,
//! decision for decision. Where it goes elsewhere, the plan no longer fits the fleet and is
//! made afresh from the fleet's state at the next decision: re-solving at every decision
//! instead would flip between near-equal tours. The same plan is DAgger's re-planner expert
//! (`train::rollout`) for every network: its label is [`PlanHint::next`], and only a `plan`
//! network is shown it.

use super::baselines::Replan;
use super::Policy;
use crate::env::{Env, PLAN_FEATURES, PLAN_NEXT};
use marvin_base::error::Result;

/// The re-planner's plan for every vehicle of one episode, shown to a network.
#[derive(Debug, Clone)]
pub struct PlanHint {
    planner: Replan,
    /// The fleet left the plan; plan afresh at the next decision.
    stale: bool,
    /// The target the last [`PlanHint::next`] planned, and for whom.
    shown: Option<(usize, Option<usize>)>,
}

impl PlanHint {
    /// A hint whose plans are solved with `seed` (the seed [`Replan`] would use for the same
    /// episode, so that following the hint is that re-planner).
    pub fn new(seed: u64) -> Self {
        PlanHint {
            planner: Replan::new(seed),
            stale: false,
            shown: None,
        }
    }

    /// Plans the episode's first tours (agents on their start segments).
    pub fn reset(&mut self, env: &Env<'_>) -> Result<()> {
        self.stale = false;
        self.shown = None;
        self.planner.reset(env)
    }

    /// Writes `agent`'s plan into the two plan columns of `obs` (n rows of [`PLAN_FEATURES`],
    /// as [`Env::observe_into`] filled them, which leaves both zero): "plan_next" 1 on the next
    /// planned target, and "plan_order" from 1 on it down to 1/m on the last of the m unmapped
    /// targets the agent's plan still has. Both stay zero where the plan sends the agent home.
    /// Returns the planned target ([`Self::next`]).
    pub fn write(&mut self, env: &Env<'_>, agent: usize, obs: &mut [f32]) -> Result<Option<usize>> {
        let next = self.next(env, agent)?;
        if next.is_some() {
            let planned: Vec<usize> = self
                .planner
                .queue(agent)
                .iter()
                .copied()
                .filter(|&v| !env.is_mapped(v))
                .collect();
            write_plan(&planned, Some, obs);
        }
        Ok(next)
    }

    /// The target the plan has for `agent` now (made afresh first where the fleet left the
    /// last one; `None`: the plan sends it home), as [`Replan`] would send it; [`Self::chose`]
    /// then says what the agent did.
    pub fn next(&mut self, env: &Env<'_>, agent: usize) -> Result<Option<usize>> {
        if self.stale {
            self.planner.forget(env);
            self.stale = false;
        }
        let next = self.planner.peek(env, agent)?;
        self.shown = Some((agent, next));
        Ok(next)
    }

    /// What `agent` was sent to after the last [`PlanHint::next`] for it (`None`: it
    /// retired): the plan goes on where that is its planned target, and is made afresh at the
    /// next decision otherwise.
    pub fn chose(&mut self, agent: usize, choice: Option<usize>) {
        match self.shown.take() {
            Some((a, planned)) if a == agent && planned == choice => {
                if choice.is_some() {
                    self.planner.take(agent);
                }
            }
            _ => self.stale = true,
        }
    }
}

/// Writes a vehicle's plan into the two plan columns of `obs` (rows of [`PLAN_FEATURES`]):
/// "plan_next" 1 on the first of `planned` (its unmapped targets in order), "plan_order" from
/// 1 on it down to 1/m on the last of the m. `row` gives a segment's row, `None` for one the
/// observation does not hold (a window of the graph).
pub fn write_plan(planned: &[usize], row: impl Fn(usize) -> Option<usize>, obs: &mut [f32]) {
    let m = planned.len() as f32;
    for (i, &v) in planned.iter().enumerate() {
        if let Some(r) = row(v) {
            obs[r * PLAN_FEATURES + PLAN_NEXT + 1] = 1.0 - i as f32 / m;
            if i == 0 {
                obs[r * PLAN_FEATURES + PLAN_NEXT] = 1.0;
            }
        }
    }
}
