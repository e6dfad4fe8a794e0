//! A SUMO co-simulation stepped from Python, one decision at a time: the engine of
//! `marvin.env(scenario=FILE, traffic="sumo")`.
//!
//! The co-simulation drives its policy (it asks `Policy::act` when a vehicle reaches its
//! target), so control is inverted: `start` runs `marvin_sim::run::run_with_policy` on a
//! background thread with a [`ChannelPolicy`] whose `act` sends the decision (the observation's
//! arrays) to this object and blocks until `send` gives the action back. `wait` releases the GIL
//! while it waits: the bridge's libsumo calls on the background thread take the GIL per call
//! (`Python::attach`), so the two threads take turns on it and never wait on each other.
//!
//! libsumo holds one simulation per process: `start` takes the process's SUMO slot (the one
//! `run_scenario` takes) and the run keeps it until it ends; `stop` aborts a run still going
//! (its policy's next `act` fails, the run writes its folder as aborted) and joins the thread.

use crate::episode::{adjacency_matrix, cost_s, distance_matrix, mask_into, FEATURES};
use crate::error::{invalid, Error, Result};
use crate::run::SumoSlot;
use marvin_core::env::{Env, Policy};
use marvin_graph::picture::NoPictures;
use marvin_model::model::may_retire;
use marvin_sim::run::{RunOptions, RunResult};
use marvin_sim::scenario::{Backend, Scenario};
use marvin_sim::sumo::ReadMode;
use pyo3::prelude::*;
use pyo3::types::PyBytes;
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::mpsc::{channel, Receiver, Sender};
use std::thread::JoinHandle;

/// What the run tells the environment.
enum ToEnv {
    /// The run started: the graph.
    Started {
        n: usize,
        agents: usize,
        distance: Vec<f32>,
        adjacency: Vec<u8>,
    },
    /// A vehicle must decide.
    Decide(Decision),
    /// The action a method advises (or why it could not).
    Advice(std::result::Result<i64, String>),
    /// The run ended: the summary as JSON, the folder, the error of an aborted run.
    End(std::result::Result<(String, PathBuf, Option<String>), String>),
}

/// One decision: every vehicle's features and state, the deciding one's mask.
struct Decision {
    agent: usize,
    decisions: usize,
    features: Vec<f32>,
    mask: Vec<u8>,
    positions: Vec<usize>,
    clocks: Vec<f64>,
    retired: Vec<bool>,
    coverage: f64,
    cost_s: f64,
}

/// What the environment tells the run.
enum ToRun {
    /// The deciding vehicle's action (a segment, or n to retire; checked against the mask).
    Act(i64),
    /// Ask method `name` of `marvin run --policy` for the deciding vehicle's action.
    Advise {
        name: String,
        weights: Option<PathBuf>,
        models: Option<PathBuf>,
    },
    /// Stop the run.
    Abort,
}

/// The run's policy: asks the environment over the channels.
struct ChannelPolicy {
    tx: Sender<ToEnv>,
    rx: Receiver<ToRun>,
    scenario: Scenario,
    decisions: usize,
    /// Methods asked for advice, built at their first decision and told of every later one.
    advisors: BTreeMap<String, Box<dyn Policy>>,
}

fn stopped() -> marvin_base::error::Error {
    marvin_base::error::Error::Invalid("the environment stopped the run (reset or close)".into())
}

impl ChannelPolicy {
    fn advise(
        &mut self,
        env: &Env<'_>,
        agent: usize,
        name: String,
        weights: Option<PathBuf>,
        models: Option<PathBuf>,
    ) -> marvin_base::error::Result<Option<usize>> {
        let key = format!(
            "{name}|{}|{}",
            weights
                .as_deref()
                .map(|p| p.display().to_string())
                .unwrap_or_default(),
            models
                .as_deref()
                .map(|p| p.display().to_string())
                .unwrap_or_default()
        );
        if !self.advisors.contains_key(&key) {
            let m: marvin_core::policy::Method = name.parse()?;
            let mut sc = self.scenario.clone();
            sc.override_policy(Some(&m), weights.as_deref())?;
            if models.is_some() {
                sc.models = models;
            }
            let mut p = sc.policy()?;
            if p.full_information() {
                return Err(marvin_base::error::Error::Invalid(format!(
                    "method {name} knows the hidden state and changes how vehicles are routed: \
                     run it with marvin.run_scenario(..., policy=\"{name}\")"
                )));
            }
            p.reset(env)?;
            self.advisors.insert(key.clone(), p);
        }
        match self.advisors.get_mut(&key) {
            Some(p) => p.act(env, agent),
            None => Err(stopped()),
        }
    }
}

impl Policy for ChannelPolicy {
    fn name(&self) -> &str {
        "python"
    }

    fn reset(&mut self, env: &Env<'_>) -> marvin_base::error::Result<()> {
        let g = env.graph();
        self.decisions = 0;
        self.advisors.clear();
        let started = ToEnv::Started {
            n: g.n,
            agents: env.agents(),
            distance: distance_matrix(g),
            adjacency: adjacency_matrix(g),
        };
        self.tx.send(started).map_err(|_| stopped())
    }

    fn act(&mut self, env: &Env<'_>, agent: usize) -> marvin_base::error::Result<Option<usize>> {
        let n = env.graph().n;
        let agents = env.agents();
        let mut features = vec![0f32; agents * n * FEATURES];
        for (a, chunk) in features.chunks_mut(n * FEATURES).enumerate() {
            env.observe_into(a, FEATURES, chunk);
        }
        let mut mask = vec![0u8; n + 1];
        mask_into(env, agent, false, &mut mask);
        self.decisions += 1;
        let d = Decision {
            agent,
            decisions: self.decisions,
            features,
            positions: (0..agents).map(|a| env.position(a)).collect(),
            clocks: (0..agents).map(|a| env.clock(a)).collect(),
            retired: (0..agents).map(|a| env.is_retired(a)).collect(),
            coverage: 1.0 - env.unmapped_count() as f64 / n as f64,
            cost_s: cost_s(env, env.objective()),
            mask,
        };
        self.tx.send(ToEnv::Decide(d)).map_err(|_| stopped())?;
        loop {
            match self.rx.recv() {
                Ok(ToRun::Act(a)) => {
                    return match usize::try_from(a) {
                        Ok(v) if v < n && !env.is_mapped(v) => Ok(Some(v)),
                        Ok(v) if v == n && may_retire(env, agent) => Ok(None),
                        _ => Err(marvin_base::error::Error::Invalid(format!(
                            "action {a} of vehicle {agent}: the action mask forbids it"
                        ))),
                    }
                }
                Ok(ToRun::Advise {
                    name,
                    weights,
                    models,
                }) => {
                    let r = self.advise(env, agent, name, weights, models);
                    // The advice goes back as a decision of the same vehicle, unchanged.
                    let back = match r {
                        Ok(t) => Ok(t.unwrap_or(n) as i64),
                        Err(e) => Err(e.to_string()),
                    };
                    self.tx.send(ToEnv::Advice(back)).map_err(|_| stopped())?;
                }
                Ok(ToRun::Abort) | Err(_) => return Err(stopped()),
            }
        }
    }

    fn observe(&mut self, env: &Env<'_>, agent: usize) {
        for p in self.advisors.values_mut() {
            p.observe(env, agent);
        }
    }
}

/// A SUMO co-simulation of a scenario file, stepped from Python (`marvin/sumo.py`).
#[pyclass(module = "marvin._marvin", unsendable)]
pub struct SumoRun {
    scenario: PathBuf,
    out: Option<PathBuf>,
    venv: Option<PathBuf>,
    tx: Option<Sender<ToRun>>,
    rx: Option<Receiver<ToEnv>>,
    thread: Option<JoinHandle<()>>,
    /// The decision being waited on (vehicle, decisions so far): its vehicle may be advised.
    pending: Option<(usize, usize)>,
}

/// What `wait` returns to Python: `("start", n, agents, features, distance, adjacency)`,
/// `("decide", agent, decisions, features, mask, positions, clocks, retired, coverage,
/// cost_s)` or `("end", summary, out, aborted)`.
type Message = Py<PyAny>;

#[pymethods]
impl SumoRun {
    #[new]
    #[pyo3(signature = (scenario, out=None, venv=None))]
    fn new(scenario: PathBuf, out: Option<PathBuf>, venv: Option<PathBuf>) -> Result<Self> {
        // Fail now on a bad file.
        Scenario::load(&scenario)?;
        Ok(SumoRun {
            scenario,
            out,
            venv,
            tx: None,
            rx: None,
            thread: None,
            pending: None,
        })
    }

    /// Starts a run (stopping one still going first) with seed `seed` (default: the file's).
    #[pyo3(signature = (seed=None))]
    fn start(&mut self, py: Python<'_>, seed: Option<u64>) -> Result<()> {
        self.stop(py);
        let mut sc = Scenario::load(&self.scenario)?;
        if let Some(s) = seed {
            sc.override_seed(s);
        }
        let out = sc.output_dir(self.out.as_deref());
        let venv = match &self.venv {
            Some(v) => v.clone(),
            None => crate::run::default_venv(py),
        };
        let slot = SumoSlot::take()?;
        let (to_env, from_run) = channel();
        let (to_run, from_env) = channel();
        let thread = std::thread::Builder::new()
            .name("marvin-sumo".into())
            .spawn(move || {
                let _slot = slot;
                let opts = RunOptions {
                    venv: Some(venv),
                    setup_with: None,
                    read: ReadMode::Poll,
                    ..RunOptions::new(&out, &NoPictures)
                };
                let mut p = ChannelPolicy {
                    tx: to_env.clone(),
                    rx: from_env,
                    scenario: sc.clone(),
                    decisions: 0,
                    advisors: BTreeMap::new(),
                };
                let r = marvin_sim::run::run_with_policy(&sc, Backend::Sumo, &mut p, &opts);
                let end = match r {
                    Ok(RunResult::Ended(s)) => serde_json::to_string(&s)
                        .map(|t| (t, out.clone(), None))
                        .map_err(|e| format!("the summary as JSON: {e}")),
                    Ok(RunResult::Aborted(e)) => std::fs::read_to_string(out.join("summary.json"))
                        .map(|t| {
                            let m = format!(
                                "the run aborted: {e}; what was mapped is in {}",
                                out.display()
                            );
                            (t, out.clone(), Some(m))
                        })
                        .map_err(|io| format!("the run aborted: {e} (its summary: {io})")),
                    Err(e) => Err(e.to_string()),
                };
                let _ = to_env.send(ToEnv::End(end));
            })
            .map_err(|e| invalid(format!("could not start the SUMO thread: {e}")))?;
        self.tx = Some(to_run);
        self.rx = Some(from_run);
        self.thread = Some(thread);
        self.pending = None;
        Ok(())
    }

    /// Waits (without the GIL) for the run's next message.
    fn wait(&mut self, py: Python<'_>) -> PyResult<Message> {
        let msg = self.recv(py)?;
        self.message(py, msg)
    }

    /// Sends the deciding vehicle's action and waits for the next message.
    fn send(&mut self, py: Python<'_>, action: i64) -> PyResult<Message> {
        self.post(ToRun::Act(action))?;
        self.pending = None;
        self.wait(py)
    }

    /// The action method `name` (as `marvin run --policy NAME`) takes for the deciding vehicle;
    /// the run still waits for `send`.
    #[pyo3(signature = (name, agent, decisions, weights=None, models=None))]
    fn advise(
        &mut self,
        py: Python<'_>,
        name: String,
        agent: usize,
        decisions: usize,
        weights: Option<PathBuf>,
        models: Option<PathBuf>,
    ) -> Result<i64> {
        match self.pending {
            None => return Err(Error::Action("no vehicle is deciding now".into())),
            Some((a, d)) if (a, d) != (agent, decisions) => {
                return Err(Error::Action(format!(
                    "the observation is stale: it is vehicle {agent}'s after {decisions} \
                     decisions, vehicle {a} decides after {d}"
                )))
            }
            Some(_) => {}
        }
        self.post(ToRun::Advise {
            name,
            weights,
            models,
        })?;
        match self.recv(py)? {
            ToEnv::Advice(r) => r.map_err(invalid),
            _ => Err(invalid("the SUMO run answered out of turn")),
        }
    }

    /// Stops a run still going (it ends as aborted) and waits for its thread.
    fn stop(&mut self, py: Python<'_>) {
        if let Some(tx) = self.tx.take() {
            let _ = tx.send(ToRun::Abort);
        }
        let rx = self.rx.take();
        let thread = self.thread.take();
        if thread
            .as_ref()
            .is_some_and(|t| t.thread().id() == std::thread::current().id())
        {
            // Called from the run's own thread (a finalizer the garbage collector ran during a
            // bridge call): the run sees the closed channels at its next decision and stops.
            self.pending = None;
            return;
        }
        py.detach(move || {
            // Drain so the thread never blocks on a send, then join it.
            if let Some(rx) = rx {
                while rx.recv().is_ok() {}
            }
            if let Some(t) = thread {
                let _ = t.join();
            }
        });
        self.pending = None;
    }

    /// True while a run is going.
    #[getter]
    fn running(&self) -> bool {
        self.thread.is_some()
    }
}

impl SumoRun {
    fn post(&mut self, m: ToRun) -> Result<()> {
        let Some(tx) = &self.tx else {
            return Err(Error::Finished("no SUMO run is going; call reset()".into()));
        };
        tx.send(m)
            .map_err(|_| invalid("the SUMO run stopped (its thread ended)"))
    }

    fn recv(&mut self, py: Python<'_>) -> Result<ToEnv> {
        let Some(rx) = self.rx.take() else {
            return Err(Error::Finished("no SUMO run is going; call reset()".into()));
        };
        let (rx, msg) = py.detach(move || {
            let m = rx.recv();
            (rx, m)
        });
        self.rx = Some(rx);
        match msg {
            Ok(m) => Ok(m),
            Err(_) => {
                // The thread ended without a word: it panicked.
                self.finish(py);
                Err(invalid(
                    "the SUMO run stopped unexpectedly (its thread ended without a result)",
                ))
            }
        }
    }

    fn finish(&mut self, py: Python<'_>) {
        self.tx = None;
        self.rx = None;
        if let Some(t) = self.thread.take() {
            if t.thread().id() == std::thread::current().id() {
                return;
            }
            py.detach(move || {
                let _ = t.join();
            });
        }
        self.pending = None;
    }

    fn message(&mut self, py: Python<'_>, msg: ToEnv) -> PyResult<Message> {
        let f32s = |xs: &[f32]| crate::episode::f32_bytes(py, xs);
        Ok(match msg {
            ToEnv::Started {
                n,
                agents,
                distance,
                adjacency,
            } => (
                "start",
                n,
                agents,
                FEATURES,
                f32s(&distance),
                PyBytes::new(py, &adjacency),
            )
                .into_pyobject(py)?
                .into_any()
                .unbind(),
            ToEnv::Decide(d) => {
                self.pending = Some((d.agent, d.decisions));
                (
                    "decide",
                    d.agent,
                    d.decisions,
                    f32s(&d.features),
                    PyBytes::new(py, &d.mask),
                    d.positions,
                    d.clocks,
                    d.retired,
                    d.coverage,
                    d.cost_s,
                )
                    .into_pyobject(py)?
                    .into_any()
                    .unbind()
            }
            ToEnv::Advice(_) => return Err(invalid("the SUMO run answered out of turn").into()),
            ToEnv::End(r) => {
                self.finish(py);
                let (summary, out, aborted) = r.map_err(invalid)?;
                ("end", summary, out, aborted)
                    .into_pyobject(py)?
                    .into_any()
                    .unbind()
            }
        })
    }
}
