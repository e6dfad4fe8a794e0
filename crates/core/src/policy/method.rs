//! [`Method`]: the one typed name of a fleet method, parsed once where a name enters marvin (the
//! command line, a scenario file, a sweep file, a weights file's provenance) and built into a
//! [`Policy`] by [`Method::build`]. Every list of methods (`--help`, error messages, checks)
//! derives from it.
//!
//! The learned methods need networks, which live above this crate (`marvin-model`): a caller
//! that has loaded them passes them as [`Networks`]; [`NoNetworks`] builds the rest.

use super::{
    CandidatePrior, ExpectedReplan, Greedy, Oracle, Policy, RandomPolicy, Replan, Rollout,
    RolloutOptions,
};
use marvin_base::error::{Error, Result};
use std::fmt;
use std::str::FromStr;

/// A learned method: a network's weights, shipped (`models/<name>.safetensors`) or given.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Network {
    /// MARVIN trained by imitation.
    MarvinIl,
    /// MARVIN trained by reinforcement.
    MarvinRl,
    /// MARVIN reading the re-planner's plan (the `plan` inputs).
    MarvinPlan,
    /// The GVIN variant.
    Gvin,
    /// The GAT variant.
    Gat,
    /// Any weights file, given with `--weights` (no shipped file).
    Marvin,
}

impl Network {
    /// Every learned method, in the order lists show them.
    pub const ALL: [Network; 6] = [
        Network::MarvinIl,
        Network::MarvinRl,
        Network::MarvinPlan,
        Network::Gvin,
        Network::Gat,
        Network::Marvin,
    ];

    /// The method's name.
    pub fn name(self) -> &'static str {
        match self {
            Network::MarvinIl => "marvin-il",
            Network::MarvinRl => "marvin-rl",
            Network::MarvinPlan => "marvin-plan",
            Network::Gvin => "gvin",
            Network::Gat => "gat",
            Network::Marvin => "marvin",
        }
    }

    /// Whether the method has a shipped weights file (all but `marvin`, which takes a file).
    pub fn shipped(self) -> bool {
        self != Network::Marvin
    }
}

impl fmt::Display for Network {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// A fleet method: what picks each vehicle's next target.
#[derive(Debug, Clone, PartialEq)]
pub enum Method {
    /// Full information: the tour solver on the hidden pass counts and congestion.
    Oracle,
    /// A random unmapped target.
    Random,
    /// The nearest unmapped target.
    Greedy,
    /// The tour solver on what the fleet knows, re-planned as it learns.
    Replan,
    /// The paper's LKH3 baseline: the same tours, re-planned only when a whole plan is driven.
    ReplanRounds,
    /// Re-planning on the expected remaining passes.
    ReplanExpected,
    /// The rollout planner; `name` is as written (`rollout`, `rollout:w=16:k=4`).
    Rollout {
        /// The name with its effort, as given.
        name: String,
        /// The effort it asks for.
        options: RolloutOptions,
    },
    /// A learned network.
    Learned(Network),
    /// A network on a window of the graph around the deciding vehicle
    /// (`marvin-rl:window=100`): the re-planner's fleet plan drives everything outside it
    /// (docs/design.md §7).
    Windowed {
        /// The network.
        network: Network,
        /// Segments the network reads.
        window: usize,
    },
    /// A network trained by `marvin report` for its own tables, under its label
    /// (`trained-<variant>`); built only by the [`Networks`] that trained it.
    Trained(String),
}

/// The smallest window a network reads (the vehicle's segment and one target).
pub const MIN_WINDOW: usize = 2;

/// The widest window: the networks were trained on graphs of at most 100 segments, and a
/// window this wide costs what a whole city does.
pub const MAX_WINDOW: usize = 1000;

/// The methods that need no trained weights, by name (the rollout planner also with its effort
/// in the name).
const BASELINES: [(&str, Method); 6] = [
    ("oracle", Method::Oracle),
    ("random", Method::Random),
    ("greedy", Method::Greedy),
    ("replan", Method::Replan),
    ("replan-rounds", Method::ReplanRounds),
    ("replan-expected", Method::ReplanExpected),
];

/// The network a rollout's learned prior runs (`rollout:prior=K`), with its weights for the
/// episode's objective.
pub const PRIOR_NETWORK: Network = Network::MarvinRl;

/// The window the prior's network reads on whole cities (the windowed MARVIN that measured
/// closest to re-planning); on graphs the rollout plans afresh it reads the whole graph.
pub const PRIOR_WINDOW: usize = 64;

/// The prefix of the labels of [`Method::Trained`] networks.
pub const TRAINED_PREFIX: &str = "trained-";

impl Method {
    /// Every method name there is, baselines first (`rollout` with its default effort).
    pub fn names() -> Vec<&'static str> {
        BASELINES
            .iter()
            .map(|(n, _)| *n)
            .chain(["rollout"])
            .chain(Network::ALL.iter().map(|n| n.name()))
            .collect()
    }

    /// The methods that need no weights, the rollout planner at its default effort.
    pub fn baselines() -> Vec<Method> {
        BASELINES
            .iter()
            .map(|(_, m)| m.clone())
            .chain([Method::Rollout {
                name: "rollout".into(),
                options: RolloutOptions::default(),
            }])
            .collect()
    }

    /// The names of the learned methods.
    pub fn learned_names() -> Vec<&'static str> {
        Network::ALL.iter().map(|n| n.name()).collect()
    }

    /// The network of a learned method, or of a rollout's learned prior.
    pub fn network(&self) -> Option<Network> {
        match self {
            Method::Learned(n) | Method::Windowed { network: n, .. } => Some(*n),
            Method::Rollout { options, .. } if options.prior > 0 => Some(PRIOR_NETWORK),
            _ => None,
        }
    }

    /// The window a learned method reads (`marvin-rl:window=64`), `None` for the whole graph
    /// or a method without a network.
    pub fn window(&self) -> Option<usize> {
        match self {
            Method::Windowed { window, .. } => Some(*window),
            _ => None,
        }
    }

    /// Whether the method needs trained weights (a rollout with a learned prior does).
    pub fn is_learned(&self) -> bool {
        match self {
            Method::Learned(_) | Method::Windowed { .. } | Method::Trained(_) => true,
            Method::Rollout { options, .. } => options.prior > 0,
            _ => false,
        }
    }

    /// Whether the method can be judged by `objective`: the round-based re-planner's waits are
    /// free, as in the paper's protocol, so it has no `makespan` (docs/design.md §7).
    pub fn supports(&self, objective: crate::objective::Objective) -> bool {
        !(matches!(self, Method::ReplanRounds)
            && objective == crate::objective::Objective::Makespan)
    }

    /// Why the method cannot be judged by `objective`, if it cannot.
    pub fn unsupported(&self, objective: crate::objective::Objective) -> Option<String> {
        (!self.supports(objective)).then(|| {
            format!(
                "{self} is the paper's baseline under its protocol, where a vehicle's cost is its \
                 driving and waiting is free; under {objective} its waits would be time it does \
                 not count: use replan, or the paper or fleet-hours objective"
            )
        })
    }

    /// The policy of this method for one episode, seeded by `seed`; a learned method takes its
    /// network from `networks`.
    pub fn build(&self, seed: u64, networks: &dyn Networks) -> Result<Box<dyn Policy>> {
        Ok(match self {
            Method::Oracle => Box::new(Oracle::new(seed)),
            Method::Random => Box::new(RandomPolicy::new(seed)),
            Method::Greedy => Box::new(Greedy::default()),
            Method::Replan => Box::new(Replan::new(seed)),
            Method::ReplanRounds => Box::new(Replan::rounds(seed)),
            Method::ReplanExpected => Box::new(ExpectedReplan::new(seed)),
            Method::Rollout { name, options } => {
                let rollout = Rollout::new(name, options.clone(), seed);
                if options.prior == 0 {
                    return Ok(Box::new(rollout));
                }
                let prior = networks.prior(seed).ok_or_else(|| {
                    Error::Invalid(format!(
                        "method {self}: its prior needs the weights of {PRIOR_NETWORK}, and \
                         none were loaded"
                    ))
                })?;
                Box::new(rollout.with_prior(prior))
            }
            Method::Learned(_) | Method::Windowed { .. } | Method::Trained(_) => {
                networks.policy(self, seed).ok_or_else(|| {
                    Error::Invalid(format!(
                        "method {self} needs its network's weights, and none were loaded for it"
                    ))
                })?
            }
        })
    }
}

impl fmt::Display for Method {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let name = match self {
            Method::Rollout { name, .. } => name.as_str(),
            Method::Learned(n) => n.name(),
            Method::Windowed { network, window } => {
                return write!(f, "{}:window={window}", network.name());
            }
            Method::Trained(label) => label.as_str(),
            other => BASELINES
                .iter()
                .find(|(_, m)| m == other)
                .map_or("?", |(n, _)| *n),
        };
        f.write_str(name)
    }
}

impl FromStr for Method {
    type Err = Error;

    /// A method by its name; the error lists the names there are.
    fn from_str(s: &str) -> Result<Self> {
        if let Some((_, m)) = BASELINES.iter().find(|(n, _)| *n == s) {
            return Ok(m.clone());
        }
        if let Some(n) = Network::ALL.iter().find(|n| n.name() == s) {
            return Ok(Method::Learned(*n));
        }
        if let Some(m) = windowed(s)? {
            return Ok(m);
        }
        if s.starts_with(TRAINED_PREFIX) && s.len() > TRAINED_PREFIX.len() {
            return Ok(Method::Trained(s.to_string()));
        }
        if let Some(options) = RolloutOptions::from_method(s)? {
            return Ok(Method::Rollout {
                name: s.to_string(),
                options,
            });
        }
        Err(Error::Invalid(format!(
            "unknown method {s:?}; known: {} (rollout:w=W:k=K:near=N:it=I:prior=P sets the \
             rollout's effort; a learned method with :window=N reads N segments around the deciding \
             vehicle)",
            Method::names().join(", ")
        )))
    }
}

/// `<network>:window=N`, a learned method on a window ([`Method::Windowed`]); `None` where `s`
/// does not start with a network's name and a colon.
fn windowed(s: &str) -> Result<Option<Method>> {
    let Some((head, knobs)) = s.split_once(':') else {
        return Ok(None);
    };
    let Some(network) = Network::ALL.iter().copied().find(|n| n.name() == head) else {
        return Ok(None);
    };
    let bad = |why: String| Error::Invalid(format!("method {s:?}: {why}"));
    let Some(value) = knobs.strip_prefix("window=") else {
        return Err(bad(format!(
            "{knobs:?} is not window=N; a learned method's one knob is the window it reads"
        )));
    };
    let window: usize = value
        .parse()
        .map_err(|_| bad(format!("window {value:?} is not a whole number")))?;
    if !(MIN_WINDOW..=MAX_WINDOW).contains(&window) {
        return Err(bad(format!(
            "window {window} is outside {MIN_WINDOW}..={MAX_WINDOW} segments"
        )));
    }
    Ok(Some(Method::Windowed { network, window }))
}

impl serde::Serialize for Method {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

impl<'de> serde::Deserialize<'de> for Method {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

/// Where the learned methods' networks come from: a caller that loaded them (`marvin-model`'s
/// `Learned`, the report's pool) builds a learned method's policy for one episode, or says it
/// has none.
pub trait Networks: Sync {
    /// The policy of the learned `method` for one episode, if its weights were loaded.
    fn policy(&self, method: &Method, seed: u64) -> Option<Box<dyn Policy>>;

    /// A rollout's learned prior for one episode ([`PRIOR_NETWORK`]), if its weights were
    /// loaded.
    fn prior(&self, _seed: u64) -> Option<Box<dyn CandidatePrior>> {
        None
    }
}

/// No networks: the methods that need no weights build, a learned one is an error.
#[derive(Debug, Clone, Copy, Default)]
pub struct NoNetworks;

impl Networks for NoNetworks {
    fn policy(&self, _: &Method, _: u64) -> Option<Box<dyn Policy>> {
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_name_parses_back_to_itself() {
        for name in Method::names() {
            let m: Method = name.parse().expect("a known name");
            assert_eq!(m.to_string(), name);
        }
        let r: Method = "rollout:w=4:k=3".parse().expect("rollout with effort");
        assert_eq!(r.to_string(), "rollout:w=4:k=3");
        assert!(matches!(r, Method::Rollout { options, .. } if options.worlds == 4));
        let e = "lkh".parse::<Method>().expect_err("unknown").to_string();
        assert!(
            e.contains("\"lkh\"") && e.contains("replan") && e.contains("marvin-rl"),
            "{e}"
        );
    }

    #[test]
    fn a_window_is_a_learned_methods_one_knob() {
        let m: Method = "marvin-rl:window=100".parse().expect("a windowed network");
        assert_eq!(
            m,
            Method::Windowed {
                network: Network::MarvinRl,
                window: 100
            }
        );
        assert_eq!(m.to_string(), "marvin-rl:window=100");
        assert_eq!(m.network(), Some(Network::MarvinRl));
        assert!(m.is_learned());
        for (bad, says) in [
            ("marvin-rl:window=1", "outside 2..=1000"),
            ("marvin-plan:window=lots", "not a whole number"),
            ("gat:w=4", "is not window=N"),
        ] {
            let e = bad.parse::<Method>().expect_err(bad).to_string();
            assert!(e.contains(bad) && e.contains(says), "{e}");
        }
    }

    #[test]
    fn a_learned_method_without_its_network_says_so() {
        let e = Method::Learned(Network::Gat)
            .build(0, &NoNetworks)
            .err()
            .expect("no network")
            .to_string();
        assert!(e.contains("gat"), "{e}");
        assert_eq!(
            Method::Greedy.build(0, &NoNetworks).expect("builds").name(),
            "greedy"
        );
    }
}
