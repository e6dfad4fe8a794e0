//! One episode stepped one decision at a time ([`Episode`]), and the methods of `marvin eval` as
//! policies that decide in it ([`RustPolicy`]).
//!
//! A step executes one decision whole, as `Env::run` does: the deciding vehicle (the working one
//! with the lowest clock, asynchronous execution as in `marvin eval`) drives the believed shortest
//! path to its target, or retires. When the last segment is mapped every vehicle drives home and
//! the episode's outcome is fixed. The reward of a step is minus what it added to the objective's
//! cost, hours; the last step's includes the return home, so the rewards of an episode sum to
//! minus its cost.
//!
//! A policy acts on the episode itself, not on a copy of the observation: the re-planner and the
//! learned methods keep state between decisions, so a policy bound to an episode is told of every
//! decision in it (`Policy::observe`), whoever took it, as in `Env::run`.

use crate::data::Draw;
use crate::error::{invalid, Error, Result};
use marvin_core::env::{Env, EpisodeResult, Policy, FEATURE_NAMES, ROUTE_FEATURES};
use marvin_core::eval;
use marvin_core::objective::Objective;
use marvin_core::policy::{Method, NoNetworks};
use marvin_graph::dataset::env_graph::EnvGraph;
use marvin_model::model::{may_retire, Learned};
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict};
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};

/// Columns of an observation's node features: the environment's own columns (the `route`
/// inputs; the plan's two are the re-planner's, not the environment's).
pub const FEATURES: usize = ROUTE_FEATURES;

/// Ids of episodes, so that a policy knows when it is asked about a new one.
static NEXT_ID: AtomicU64 = AtomicU64::new(1);

/// The names of the node feature columns, in order.
#[pyfunction]
pub fn feature_names() -> Vec<&'static str> {
    FEATURE_NAMES[..FEATURES].to_vec()
}

/// The method names `marvin eval` knows: the baselines, then the learned methods.
#[pyfunction]
pub fn methods() -> Vec<&'static str> {
    Method::names()
}

/// Objective cost of the fleet's clocks, seconds.
pub fn cost_s(env: &Env<'_>, objective: Objective) -> f64 {
    let clocks: Vec<f64> = (0..env.agents()).map(|a| env.clock(a)).collect();
    objective.cost(&clocks)
}

/// What `agent` may do now: `n` flags for the segments (not yet mapped), then retire.
pub fn mask_into(env: &Env<'_>, agent: usize, done: bool, out: &mut [u8]) {
    let n = env.graph().n;
    if done || env.is_retired(agent) {
        out.fill(0);
        return;
    }
    for (v, m) in out.iter_mut().take(n).enumerate() {
        *m = u8::from(!env.is_mapped(v));
    }
    out[n] = u8::from(may_retire(env, agent));
}

/// Checks that `action` is open to `agent` in `env` and turns it into a target (`None`:
/// retire).
pub fn check_action(env: &Env<'_>, agent: usize, action: i64) -> Result<Option<usize>> {
    let n = env.graph().n;
    match env.next_agent() {
        Some(a) if a == agent => {}
        Some(a) => {
            return Err(Error::Action(format!(
                "vehicle {agent} is not the one deciding; vehicle {a} is (the working vehicle \
                 with the lowest clock)"
            )))
        }
        None => return Err(Error::Finished("every vehicle has retired".into())),
    }
    let Ok(action) = usize::try_from(action) else {
        return Err(Error::Action(format!(
            "action {action} is outside Discrete({}): 0..{n} are segments, {n} is retire",
            n + 1
        )));
    };
    if action < n {
        if env.is_mapped(action) {
            return Err(Error::Action(format!(
                "segment {action} is already mapped: the action mask forbids it"
            )));
        }
        Ok(Some(action))
    } else if action == n {
        if may_retire(env, agent) {
            Ok(None)
        } else {
            Err(Error::Action(format!(
                "vehicle {agent} may not retire now (action {n}): the {} objective allows it \
                 only while another vehicle works{}",
                env.objective(),
                if env.objective().allows_retire() {
                    ""
                } else {
                    " and the balance rule leaves it no share"
                }
            )))
        }
    } else {
        Err(Error::Action(format!(
            "action {action} is outside Discrete({}): 0..{n} are segments, {n} is retire",
            n + 1
        )))
    }
}

/// One episode of a `marvin eval` setting, stepped from Python.
#[pyclass(module = "marvin._marvin")]
pub struct Episode {
    env: Env<'static>,
    g: &'static EnvGraph,
    result: Option<EpisodeResult>,
    id: u64,
    episode: usize,
    seed: u64,
    objective: Objective,
    watchers: Vec<Py<RustPolicy>>,
}

impl Episode {
    fn finished(&self) -> Error {
        Error::Finished(
            "the episode has ended (every segment is mapped); call reset() for another".into(),
        )
    }
}

#[pymethods]
impl Episode {
    /// Episode `episode` of the setting, with the hidden draws `marvin eval` gives it.
    #[new]
    #[pyo3(signature = (dataset, split, max_size, agents, episode, episodes, objective, traffic, passes, seed))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        dataset: PathBuf,
        split: &str,
        max_size: usize,
        agents: usize,
        episode: usize,
        episodes: Option<usize>,
        objective: &str,
        traffic: &str,
        passes: &str,
        seed: u64,
    ) -> Result<Self> {
        let draw = Draw::new(
            &dataset, split, max_size, agents, episodes, objective, traffic, passes, seed,
        )?;
        let env = draw.env(episode)?;
        Ok(Episode {
            g: env.graph(),
            env,
            result: None,
            id: NEXT_ID.fetch_add(1, Ordering::Relaxed),
            episode,
            seed,
            objective: draw.objective,
            watchers: Vec::new(),
        })
    }

    /// The episode of scenario file `path` under `traffic` (`macro` or `none`), as `marvin run
    /// --traffic macro|none` runs it.
    #[staticmethod]
    fn scenario(path: PathBuf, traffic: &str) -> Result<Self> {
        let s = crate::data::scenario(&path, traffic)?;
        let env = s.env.clone();
        Ok(Episode {
            g: env.graph(),
            objective: env.objective(),
            env,
            result: None,
            id: NEXT_ID.fetch_add(1, Ordering::Relaxed),
            episode: 0,
            seed: s.seed,
            watchers: Vec::new(),
        })
    }

    /// Segments of the graph.
    #[getter]
    fn n(&self) -> usize {
        self.g.n
    }

    /// Vehicles.
    #[getter]
    fn agents(&self) -> usize {
        self.env.agents()
    }

    /// Node feature columns.
    #[getter]
    fn features(&self) -> usize {
        FEATURES
    }

    /// Index of the episode in its setting.
    #[getter]
    fn episode(&self) -> usize {
        self.episode
    }

    /// Unique id of this episode object.
    #[getter]
    fn id(&self) -> u64 {
        self.id
    }

    /// Decisions taken so far.
    #[getter]
    fn decisions(&self) -> usize {
        self.decisions_taken()
    }

    /// Whether every segment is mapped (and the fleet home).
    #[getter]
    fn done(&self) -> bool {
        self.result.is_some()
    }

    /// Share of the segments fully mapped.
    #[getter]
    fn coverage(&self) -> f64 {
        1.0 - self.env.unmapped_count() as f64 / self.g.n as f64
    }

    /// The vehicle that decides next (`None` once the episode has ended).
    fn next_agent(&self) -> Option<usize> {
        if self.result.is_some() {
            None
        } else {
            self.env.next_agent()
        }
    }

    /// Segment a vehicle is on.
    fn position(&self, agent: usize) -> Result<usize> {
        self.check_agent(agent)?;
        Ok(self.env.position(agent))
    }

    /// A vehicle's travel time so far, seconds.
    fn clock(&self, agent: usize) -> Result<f64> {
        self.check_agent(agent)?;
        Ok(self.env.clock(agent))
    }

    /// Whether a vehicle has retired.
    fn is_retired(&self, agent: usize) -> Result<bool> {
        self.check_agent(agent)?;
        Ok(self.env.is_retired(agent))
    }

    /// A vehicle's node features: n rows of `features` float32 columns, row-major, native
    /// byte order (`Env::observe_into`).
    fn observe<'py>(&self, py: Python<'py>, agent: usize) -> Result<Bound<'py, PyBytes>> {
        self.check_agent(agent)?;
        let mut buf = vec![0f32; self.g.n * FEATURES];
        self.env.observe_into(agent, FEATURES, &mut buf);
        Ok(f32_bytes(py, &buf))
    }

    /// A vehicle's action mask: n + 1 bytes (the segments, then retire).
    fn mask<'py>(&self, py: Python<'py>, agent: usize) -> Result<Bound<'py, PyBytes>> {
        self.check_agent(agent)?;
        let mut out = vec![0u8; self.g.n + 1];
        mask_into(&self.env, agent, self.result.is_some(), &mut out);
        Ok(PyBytes::new(py, &out))
    }

    /// Free-flow shortest times D between segments, seconds: n × n float32, row i = from i.
    fn distance<'py>(&self, py: Python<'py>) -> Bound<'py, PyBytes> {
        f32_bytes(py, &distance_matrix(self.g))
    }

    /// Adjacency: n × n bytes, 1 where segment j can be entered from the end of segment i.
    fn adjacency<'py>(&self, py: Python<'py>) -> Bound<'py, PyBytes> {
        PyBytes::new(py, &adjacency_matrix(self.g))
    }

    /// Executes `agent`'s decision `action` (a segment, or n to retire); returns the reward,
    /// minus the hours it added to the objective's cost (the last one's includes the return).
    fn step(&mut self, py: Python<'_>, agent: usize, action: i64) -> Result<f64> {
        if self.result.is_some() {
            return Err(self.finished());
        }
        self.check_agent(agent)?;
        let target = check_action(&self.env, agent, action)?;
        let before = cost_s(&self.env, self.objective);
        self.env.advance(agent, target);
        if target.is_some() {
            self.watchers
                .retain(|w| w.bind(py).try_borrow().is_ok_and(|p| p.bound == self.id));
            for w in &self.watchers {
                if let Ok(mut p) = w.bind(py).try_borrow_mut() {
                    if let Some(inner) = p.inner.as_mut() {
                        inner.observe(&self.env, agent);
                    }
                }
            }
        }
        let after = if self.env.unmapped_count() == 0 {
            let r = self.env.clone().finish();
            let c = self.objective.cost(&r.agent_times_s);
            self.result = Some(r);
            c
        } else {
            cost_s(&self.env, self.objective)
        };
        Ok(-(after - before) / 3600.0)
    }

    /// The outcome once the episode has ended (`None` before): costs in hours, the agents'
    /// times in seconds, the routes.
    fn result<'py>(&self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyDict>>> {
        let Some(r) = &self.result else {
            return Ok(None);
        };
        let d = PyDict::new(py);
        d.set_item("objective", r.objective.name())?;
        d.set_item("cost_h", r.objective_cost_h())?;
        d.set_item("fleet_hours", r.cost_h)?;
        d.set_item("makespan_h", r.makespan_h)?;
        d.set_item("agent_times_s", r.agent_times_s.clone())?;
        d.set_item("gini", r.gini)?;
        d.set_item("decisions", r.decisions)?;
        d.set_item("segments_driven", r.segments_driven)?;
        d.set_item("routes", r.routes.clone())?;
        Ok(Some(d))
    }
}

impl Episode {
    fn check_agent(&self, agent: usize) -> Result<()> {
        if agent < self.env.agents() {
            Ok(())
        } else {
            Err(invalid(format!(
                "vehicle {agent} is not in the fleet of {}",
                self.env.agents()
            )))
        }
    }

    fn decisions_taken(&self) -> usize {
        self.env.decisions()
    }
}

/// The graph's free-flow shortest times between segments as an n × n row-major float32
/// matrix (row i = from i): what every environment hands Python as `distance`.
pub fn distance_matrix(g: &EnvGraph) -> Vec<f32> {
    let n = g.n;
    (0..n * n)
        .map(|k| g.dist_s[(k / n, k % n)] as f32)
        .collect()
}

/// The graph's adjacency as n × n row-major bytes, 1 where segment j can be entered from the
/// end of segment i: what every environment hands Python as `adjacency`.
pub fn adjacency_matrix(g: &EnvGraph) -> Vec<u8> {
    let n = g.n;
    let mut a = vec![0u8; n * n];
    for (i, out) in g.out_edges.iter().enumerate() {
        for &(j, _) in out {
            a[i * n + j] = 1;
        }
    }
    a
}

/// `xs` as native-order bytes.
pub fn f32_bytes<'py>(py: Python<'py>, xs: &[f32]) -> Bound<'py, PyBytes> {
    let mut b = Vec::with_capacity(xs.len() * 4);
    for x in xs {
        b.extend_from_slice(&x.to_ne_bytes());
    }
    PyBytes::new(py, &b)
}

/// The policy of method `name` for one episode, seeded as `marvin eval` seeds it: the one place
/// where a method name becomes a policy. A learned method takes its network from `learned`.
pub fn build_policy(
    method: &Method,
    learned: Option<&Learned>,
    seed: u64,
) -> Result<Box<dyn Policy>> {
    let built = match learned {
        Some(l) => method.build(seed, l),
        None => method.build(seed, &NoNetworks),
    };
    Ok(built?)
}

/// A method of `marvin eval` deciding in episodes stepped from Python. It binds to an episode
/// the first time it is asked about it (built for that episode's seed, then reset), and from
/// then on hears of every decision taken there.
#[pyclass(module = "marvin._marvin", unsendable)]
pub struct RustPolicy {
    method: Method,
    learned: Option<Learned>,
    inner: Option<Box<dyn Policy>>,
    bound: u64,
}

#[pymethods]
impl RustPolicy {
    /// Method `name`; a learned one reads its weights from `models` (default: the project's
    /// models folder or $MARVIN_MODELS) for `objective`, or from `weights` (needed by `marvin`).
    #[new]
    #[pyo3(signature = (name, models = None, weights = None, objective = "paper"))]
    fn new(
        name: &str,
        models: Option<PathBuf>,
        weights: Option<PathBuf>,
        objective: &str,
    ) -> Result<Self> {
        let method: Method = name.parse()?;
        let objective: Objective = objective.parse()?;
        let learned = if method.is_learned() {
            let models = marvin_base::project::models(models.as_deref());
            Some(Learned::load(
                std::slice::from_ref(&method),
                weights.as_deref(),
                (&models, objective),
                None,
                0,
            )?)
        } else {
            None
        };
        // Fail now, not at the first decision.
        build_policy(&method, learned.as_ref(), 0)?;
        Ok(RustPolicy {
            method,
            learned,
            inner: None,
            bound: 0,
        })
    }

    /// The method's name.
    #[getter]
    fn name(&self) -> String {
        self.method.to_string()
    }

    /// The decision of `agent` in `episode` after `decisions` decisions (a stale observation is
    /// refused): a segment, or n to retire.
    fn act(
        slf: &Bound<'_, Self>,
        episode: &Bound<'_, Episode>,
        agent: usize,
        decisions: usize,
    ) -> Result<usize> {
        let ep = episode.borrow();
        if ep.result.is_some() {
            return Err(ep.finished());
        }
        ep.check_agent(agent)?;
        if ep.decisions_taken() != decisions {
            return Err(Error::Action(format!(
                "the observation is stale: it was taken after {decisions} decisions, the episode \
                 has taken {}",
                ep.decisions_taken()
            )));
        }
        if ep.env.next_agent() != Some(agent) {
            return Err(Error::Action(format!(
                "vehicle {agent} is not the one deciding now"
            )));
        }
        let (id, seed, e) = (ep.id, ep.seed, ep.episode);
        let mut me = slf.borrow_mut();
        if me.bound != id {
            let seed = eval::method_seed(seed, e, &me.method.to_string());
            let mut p = build_policy(&me.method, me.learned.as_ref(), seed)?;
            p.reset(&ep.env)?;
            me.inner = Some(p);
            me.bound = id;
            drop(ep);
            episode.borrow_mut().watchers.push(slf.clone().unbind());
        } else {
            drop(ep);
        }
        let ep = episode.borrow();
        let n = ep.g.n;
        let Some(inner) = me.inner.as_mut() else {
            return Err(invalid("the policy was not built"));
        };
        Ok(inner.act(&ep.env, agent)?.unwrap_or(n))
    }
}
