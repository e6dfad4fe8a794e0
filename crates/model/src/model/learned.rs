//! The learned methods of `marvin eval`: names, default weights files, and the policies built
//! from them (greedy, or best of N sampled rollouts).

use super::{MarvinPolicy, NetworkPrior, PolicyOptions};
use marvin_base::error::{Error, Result};
use marvin_core::env::{Env, Execution};
use marvin_core::objective::Objective;
use marvin_core::policy::{CandidatePrior, Method, Network, Networks, Policy, PRIOR_NETWORK};
use std::collections::{HashMap, VecDeque};
use std::path::{Path, PathBuf};

/// Most sampled rollouts per episode (`--sample`): each one is a whole episode.
pub const MAX_SAMPLES: usize = 10_000;

/// Default weights file of a learned method: `models/<name>.safetensors` (`marvin` has none;
/// it is the method name for `--weights FILE`). These files were trained for `fleet-hours`.
pub fn default_weights(models_dir: &Path, name: &str) -> PathBuf {
    models_dir.join(format!("{name}.safetensors"))
}

/// Where a learned method's weights for one objective go: `models/<objective>/<name>.safetensors`.
fn objective_weights(models_dir: &Path, name: &str, objective: Objective) -> PathBuf {
    models_dir
        .join(objective.name())
        .join(format!("{name}.safetensors"))
}

/// The weights file of a learned method for an objective: [`objective_weights`] where that file
/// exists, else [`default_weights`].
pub fn weights_for(models_dir: &Path, name: &str, objective: Objective) -> PathBuf {
    let own = objective_weights(models_dir, name, objective);
    if own.is_file() {
        own
    } else {
        default_weights(models_dir, name)
    }
}

/// The error of a learned method without weights for `objective` in `models`: the files looked
/// for, in order, where the folder came from, and how to get weights.
pub fn missing_weights(
    name: &str,
    objective: Objective,
    models: &marvin_base::project::Located,
) -> Error {
    let own = objective_weights(&models.path, name, objective);
    Error::Invalid(format!(
        "{name} has no weights for objective {o}: looked for {}, then {} (models folder {models}); \
         name another models folder with --models DIR or ${}, give a weights file with \
         --weights FILE, or train one (`marvin train --mode rl --objective {o} --dataset DIR \
         --out RUN`) and copy RUN/best.safetensors to {}",
        own.display(),
        default_weights(&models.path, name).display(),
        marvin_base::project::MODELS_VAR,
        own.display(),
        o = objective.name(),
    ))
}

/// Checks that a learned method's weights are the network its name promises (`gvin` and `gat`
/// their variants, `marvin-il`/`marvin-rl` MARVIN, `marvin-plan` MARVIN reading the `plan`
/// inputs); `marvin` takes any file.
pub fn check_variant(name: &str, model: &super::Marvin, path: &Path) -> Result<()> {
    use super::Variant;
    let want = match name {
        "gvin" => Variant::Gvin,
        "gat" => Variant::Gat,
        "marvin-il" | "marvin-rl" | "marvin-plan" => Variant::Marvin,
        _ => return Ok(()),
    };
    if name == "marvin-plan" && model.config.inputs != super::Inputs::Plan {
        return Err(Error::Invalid(format!(
            "{}: method marvin-plan needs a network that reads the plan inputs, but this one \
             reads the {} inputs; use `marvin` with --weights for it",
            path.display(),
            marvin_base::names::name(&model.config.inputs)
        )));
    }
    if model.config.variant == want {
        Ok(())
    } else {
        Err(Error::Invalid(format!(
            "{}: method {name} needs {want:?} weights, but the file holds a {:?} network; use \
             the method of that variant, or `marvin` with --weights for any file",
            path.display(),
            model.config.variant
        )))
    }
}

/// Metadata key of the objective a weights file was trained for.
pub const OBJECTIVE_KEY: &str = "objective";

/// The objective a weights file was trained for, from its metadata: files written before
/// objectives existed carry none and were trained for `fleet-hours`.
pub fn trained_objective(meta: &HashMap<String, String>) -> Objective {
    meta.get(OBJECTIVE_KEY)
        .and_then(|o| o.parse().ok())
        .unwrap_or(Objective::FleetHours)
}

/// Networks loaded once for an evaluation, with how to run them.
#[derive(Debug, Clone)]
pub struct Learned {
    models: HashMap<Network, super::Marvin>,
    /// The objective each network was trained for.
    pub trained: HashMap<Network, Objective>,
    /// Value iterations override.
    pub iterations: Option<usize>,
    /// Best of this many sampled rollouts instead of greedy decoding (0 or 1: greedy).
    pub samples: usize,
}

impl Learned {
    /// Loads the weights of every learned method in `methods`: `weights` for `marvin`, the
    /// file for `objective` in `models_dir` for the others ([`weights_for`]).
    pub fn load(
        methods: &[Method],
        weights: Option<&Path>,
        (models_dir, objective): (&marvin_base::project::Located, Objective),
        iterations: Option<usize>,
        samples: usize,
    ) -> Result<Self> {
        let mut models = HashMap::new();
        let mut trained = HashMap::new();
        for net in methods.iter().filter_map(Method::network) {
            let m = net.name();
            let path = match (net, weights) {
                (Network::Marvin, Some(p)) => p.to_path_buf(),
                (Network::Marvin, None) => {
                    return Err(Error::Invalid("method marvin needs --weights FILE".into()))
                }
                (_, _) => {
                    let name = m;
                    let path = weights_for(&models_dir.path, name, objective);
                    if !path.is_file() {
                        return Err(missing_weights(name, objective, models_dir));
                    }
                    path
                }
            };
            let (model, meta) = super::load(&path)?;
            check_variant(m, &model, &path)?;
            models.insert(net, model);
            trained.insert(net, trained_objective(&meta));
        }
        if let Some(k) = iterations.filter(|k| !(1..=super::MAX_ITERATIONS).contains(k)) {
            return Err(Error::Invalid(format!(
                "--iterations {k}: must be from 1 to {}",
                super::MAX_ITERATIONS
            )));
        }
        if samples > MAX_SAMPLES {
            return Err(Error::Invalid(format!(
                "--sample {samples}: at most {MAX_SAMPLES} rollouts per episode"
            )));
        }
        Ok(Learned {
            models,
            trained,
            iterations,
            samples,
        })
    }

    /// The policy of a loaded network for one episode, or `None` if it was not loaded; with a
    /// `window` it reads that many segments around the deciding vehicle
    /// ([`super::policy::window_nodes`]).
    pub fn policy(
        &self,
        network: Network,
        window: Option<usize>,
        seed: u64,
    ) -> Option<Box<dyn Policy>> {
        let model = self.models.get(&network)?;
        let name = match window {
            Some(w) => Method::Windowed { network, window: w }.to_string(),
            None => network.name().to_string(),
        };
        let opts = PolicyOptions {
            name,
            iterations: self.iterations,
            sample: false,
            seed,
            window,
            ..PolicyOptions::default()
        };
        if self.samples > 1 {
            Some(Box::new(BestOfSamples::new(
                MarvinPolicy::new(
                    model.clone(),
                    PolicyOptions {
                        sample: true,
                        ..opts
                    },
                ),
                self.samples,
            )))
        } else {
            Some(Box::new(MarvinPolicy::new(model.clone(), opts)))
        }
    }
}

impl Networks for Learned {
    fn policy(&self, method: &Method, seed: u64) -> Option<Box<dyn Policy>> {
        Learned::policy(self, method.network()?, method.window(), seed)
    }

    fn prior(&self, seed: u64) -> Option<Box<dyn CandidatePrior>> {
        let model = self.models.get(&PRIOR_NETWORK)?;
        Some(Box::new(NetworkPrior::new(
            model.clone(),
            self.iterations,
            seed,
        )))
    }
}

/// Records the decisions of a policy (`None`: the agent retired).
struct Recorder<'p> {
    inner: &'p mut MarvinPolicy,
    log: Vec<VecDeque<Option<usize>>>,
}

impl Policy for Recorder<'_> {
    fn name(&self) -> &str {
        self.inner.name()
    }
    fn reset(&mut self, env: &Env<'_>) -> Result<()> {
        self.log = vec![VecDeque::new(); env.agents()];
        self.inner.reset(env)
    }
    fn act(&mut self, env: &Env<'_>, agent: usize) -> Result<Option<usize>> {
        let a = self.inner.act(env, agent)?;
        self.log[agent].push_back(a);
        Ok(a)
    }
    fn observe(&mut self, env: &Env<'_>, agent: usize) {
        self.inner.observe(env, agent);
    }
}

/// The sampling variant: N sampled rollouts are simulated on copies of the episode and the
/// cheapest one is driven. The copies carry the hidden state, so like the paper's sampling
/// variant (its TSP table) this is a best-of-N bound, not a deployable partial-information policy.
pub struct BestOfSamples {
    inner: MarvinPolicy,
    samples: usize,
    plan: Vec<VecDeque<Option<usize>>>,
}

impl BestOfSamples {
    /// Best of `samples` rollouts of a sampling policy.
    pub fn new(inner: MarvinPolicy, samples: usize) -> Self {
        BestOfSamples {
            inner,
            samples,
            plan: Vec::new(),
        }
    }
}

impl Policy for BestOfSamples {
    fn name(&self) -> &str {
        self.inner.name()
    }
    fn reset(&mut self, env: &Env<'_>) -> Result<()> {
        let mut best: Option<(f64, Vec<VecDeque<Option<usize>>>)> = None;
        for _ in 0..self.samples.max(1) {
            let mut rec = Recorder {
                inner: &mut self.inner,
                log: Vec::new(),
            };
            let r = env.clone().run(&mut rec, Execution::Async)?;
            let cost = r.objective_cost_h();
            if best.as_ref().is_none_or(|(c, _)| cost < *c) {
                best = Some((cost, rec.log));
            }
        }
        self.plan = best.map(|b| b.1).unwrap_or_default();
        self.inner.reset(env)
    }
    fn act(&mut self, env: &Env<'_>, agent: usize) -> Result<Option<usize>> {
        while let Some(d) = self.plan.get_mut(agent).and_then(VecDeque::pop_front) {
            match d {
                Some(v) if env.is_mapped(v) => {}
                // A retirement is replayed too: the network would otherwise be asked again.
                d => return Ok(d),
            }
        }
        // The replay ran out (it cannot on the same draws): finish greedily by the network.
        self.inner.act(env, agent)
    }
    fn observe(&mut self, env: &Env<'_>, agent: usize) {
        self.inner.observe(env, agent);
    }
}
