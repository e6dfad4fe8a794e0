//! Fleet policies: the one interface that MARVIN, the baselines and the SUMO coupling all use.
//!
//! A policy is asked for the next target of one agent whenever that agent has reached its last
//! target (docs/design.md §5). It sees the environment only through [`Env`](crate::env::Env)'s public knowledge
//! accessors; full-information methods (the oracle) say so through
//! [`Policy::full_information`] and may read [`Env::hidden`](crate::env::Env::hidden).

mod baselines;
mod fleet;
mod follow;
mod hint;
mod method;
mod rollout;

pub use baselines::{next_unmapped, oracle_instance, Greedy, Oracle, RandomPolicy, Replan};
pub use fleet::FleetPlan;
pub use follow::{Follow, FollowStats};
pub use hint::{write_plan, PlanHint};
pub use method::{
    Method, Network, Networks, NoNetworks, MAX_WINDOW, MIN_WINDOW, PRIOR_NETWORK, PRIOR_WINDOW,
};
pub use rollout::{
    nearest_unmapped, CandidatePrior, ExpectedReplan, Rollout, RolloutOptions, LOCAL_ABOVE,
};

pub use crate::env::Policy;
