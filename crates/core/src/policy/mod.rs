//! Fleet policies: the one interface that MARVIN, the baselines and the SUMO coupling all use.
//!
//! A policy is asked for the next target of one agent whenever that agent has reached its last
//! target (docs/design.md §5). It sees the environment only through [`Env`](crate::env::Env)'s public knowledge
//! accessors; full-information methods (the oracle) say so through
//! [`Policy::full_information`] and may read [`Env::hidden`](crate::env::Env::hidden).

mod baselines;
mod hint;
mod rollout;

pub use baselines::{next_unmapped, oracle_instance, Greedy, Oracle, RandomPolicy, Replan};
pub use hint::PlanHint;
pub use rollout::{ExpectedReplan, Rollout, RolloutOptions, LOCAL_ABOVE};

use marvin_base::error::{Error, Result};

pub use crate::env::Policy;

/// The methods `marvin eval` knows without trained weights.
pub const BASELINES: [&str; 6] = [
    "oracle",
    "random",
    "greedy",
    "replan",
    "replan-expected",
    "rollout",
];

/// The learned methods (weights in `models/<name>.safetensors`; `marvin` takes `--weights`).
/// `marvin-plan` is MARVIN reading the re-planner's plan (the `plan` inputs).
pub const LEARNED: [&str; 6] = [
    "marvin-il",
    "marvin-rl",
    "marvin-plan",
    "gvin",
    "gat",
    "marvin",
];

/// Whether `name` is a method that needs no trained weights (a baseline, or the rollout
/// planner with its effort in the name).
pub fn is_baseline(name: &str) -> bool {
    BASELINES.contains(&name) || matches!(RolloutOptions::from_method(name), Ok(Some(_)))
}

/// Checks a list of method names before any work starts.
pub fn check_methods(methods: &[String]) -> Result<()> {
    if methods.is_empty() {
        return Err(Error::Invalid("no methods given".into()));
    }
    for m in methods {
        if RolloutOptions::from_method(m)?.is_some() {
            continue;
        }
        if !BASELINES.contains(&m.as_str()) && !LEARNED.contains(&m.as_str()) {
            return Err(Error::Invalid(format!(
                "unknown method {m:?}; known: {}, {}",
                BASELINES.join(", "),
                LEARNED.join(", ")
            )));
        }
    }
    Ok(())
}

/// Builds a baseline by name, seeded for one episode.
pub fn baseline(name: &str, seed: u64) -> Result<Box<dyn Policy>> {
    Ok(match name {
        "oracle" => Box::new(Oracle::new(seed)),
        "random" => Box::new(RandomPolicy::new(seed)),
        "greedy" => Box::new(Greedy::default()),
        "replan" => Box::new(Replan::new(seed)),
        "replan-expected" => Box::new(ExpectedReplan::new(seed)),
        other if other.starts_with("rollout") => match RolloutOptions::from_method(other)? {
            Some(o) => Box::new(Rollout::new(other, o, seed)),
            None => return Err(unknown(other)),
        },
        other => return Err(unknown(other)),
    })
}

fn unknown(name: &str) -> Error {
    Error::Invalid(format!(
        "unknown method {name:?}; known: {} (rollout:w=W:k=K:near=N:it=I sets the rollout's \
         effort)",
        BASELINES.join(", ")
    ))
}
