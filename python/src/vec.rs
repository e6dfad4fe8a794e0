//! Many episodes stepped at once ([`VecCore`]): one action per episode in, padded arrays out, the
//! stepping and the observations computed in Rust with the GIL released, so that a Python policy
//! pays one call per batch instead of one per decision. An episode that ends starts the next one
//! of its slot (episode `e + n_envs`, cycling over the setting's episodes).
//!
//! [`run_rust`] drives the same episodes with a method entirely in Rust (`Env::run`): the rate a
//! Python policy is compared with.

use crate::data::Draw;
use crate::episode::{build_policy, check_action, cost_s, mask_into, FEATURES};
use crate::error::{invalid, Error, Result};
use marvin_core::env::{Env, Execution};
use marvin_core::eval;
use pyo3::prelude::*;
use pyo3::types::PyBytes;
use std::path::PathBuf;
use std::time::Instant;

/// One slot: the episode it is playing.
struct Slot {
    env: Env<'static>,
    episode: usize,
}

/// The arrays of one batch, filled in Rust and handed to Python as bytes.
#[derive(Default)]
struct Batch {
    features: Vec<f32>,
    mask: Vec<u8>,
    agent: Vec<i64>,
    position: Vec<i64>,
    n: Vec<i64>,
    reward: Vec<f64>,
    done: Vec<u8>,
    cost: Vec<f64>,
}

/// Many episodes of one setting, stepped together.
#[pyclass(module = "marvin._marvin")]
pub struct VecCore {
    draw: Draw,
    slots: Vec<Slot>,
    width: usize,
    decisions: u64,
    finished: u64,
}

impl VecCore {
    /// Observations of every slot's deciding vehicle into `b` (rewards and ends left as set).
    fn observe_all(&self, b: &mut Batch) {
        let (w, f) = (self.width, FEATURES);
        b.features.clear();
        b.features.resize(self.slots.len() * w * f, 0.0);
        b.mask.clear();
        b.mask.resize(self.slots.len() * (w + 1), 0);
        b.agent.clear();
        b.position.clear();
        b.n.clear();
        let mut buf = Vec::new();
        for (i, s) in self.slots.iter().enumerate() {
            let n = s.env.graph().n;
            let agent = s.env.next_agent().unwrap_or(0);
            buf.resize(n * f, 0.0);
            s.env.observe_into(agent, f, &mut buf);
            b.features[i * w * f..i * w * f + n * f].copy_from_slice(&buf);
            let row = &mut b.mask[i * (w + 1)..(i + 1) * (w + 1)];
            let mut m = vec![0u8; n + 1];
            mask_into(&s.env, agent, false, &mut m);
            row[..n].copy_from_slice(&m[..n]);
            row[w] = m[n];
            b.agent.push(agent as i64);
            b.position.push(s.env.position(agent) as i64);
            b.n.push(n as i64);
        }
    }

    /// One decision in every slot: `actions[i]` is a segment of slot i's graph, or the padded
    /// width to retire.
    fn step_all(&mut self, actions: &[i64]) -> Result<Batch> {
        let mut b = Batch::default();
        // Check every action first, so that a bad one leaves the batch untouched.
        let mut targets = Vec::with_capacity(actions.len());
        for (i, (s, &a)) in self.slots.iter().zip(actions).enumerate() {
            let agent = s.env.next_agent().unwrap_or(0);
            let n = s.env.graph().n as i64;
            let a = if a == self.width as i64 { n } else { a };
            let t = check_action(&s.env, agent, a)
                .map_err(|e| Error::Action(format!("environment {i}: {e}")))?;
            targets.push((agent, t));
        }
        for (i, (agent, t)) in targets.into_iter().enumerate() {
            let objective = self.draw.objective;
            let s = &mut self.slots[i];
            let before = cost_s(&s.env, objective);
            s.env.advance(agent, t);
            self.decisions += 1;
            if s.env.unmapped_count() == 0 {
                let r = s.env.clone().finish();
                b.reward
                    .push(-(objective.cost(&r.agent_times_s) - before) / 3600.0);
                b.done.push(1);
                b.cost.push(r.objective_cost_h());
                self.finished += 1;
                let e = (s.episode + self.slots.len()) % self.draw.episodes;
                self.slots[i] = Slot {
                    env: self.draw.env(e)?,
                    episode: e,
                };
            } else {
                b.reward
                    .push(-(cost_s(&s.env, objective) - before) / 3600.0);
                b.done.push(0);
                b.cost.push(f64::NAN);
            }
        }
        self.observe_all(&mut b);
        Ok(b)
    }
}

/// The batch as a tuple of bytes and lists for the Python side.
type Out<'py> = (
    Bound<'py, PyBytes>,
    Bound<'py, PyBytes>,
    Vec<i64>,
    Vec<i64>,
    Vec<i64>,
    Vec<f64>,
    Vec<u8>,
    Vec<f64>,
);

fn out(py: Python<'_>, b: Batch) -> Out<'_> {
    (
        crate::episode::f32_bytes(py, &b.features),
        PyBytes::new(py, &b.mask),
        b.agent,
        b.position,
        b.n,
        b.reward,
        b.done,
        b.cost,
    )
}

#[pymethods]
impl VecCore {
    /// `n_envs` episodes of the setting, slot i starting at episode `episode + i`.
    #[new]
    #[pyo3(signature = (n_envs, dataset, split, max_size, agents, episode, episodes, objective, traffic, passes, seed))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        n_envs: usize,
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
        if n_envs == 0 {
            return Err(invalid("n_envs must be at least 1"));
        }
        let draw = Draw::new(
            &dataset, split, max_size, agents, episodes, objective, traffic, passes, seed,
        )?;
        let slots = (0..n_envs)
            .map(|i| {
                let e = (episode + i) % draw.episodes;
                Ok(Slot {
                    env: draw.env(e)?,
                    episode: e,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(VecCore {
            width: draw.max_segments(),
            draw,
            slots,
            decisions: 0,
            finished: 0,
        })
    }

    /// Padded width: segments of the largest graph of the setting.
    #[getter]
    fn width(&self) -> usize {
        self.width
    }

    /// Node feature columns.
    #[getter]
    fn features(&self) -> usize {
        FEATURES
    }

    /// Decisions stepped so far, over all slots.
    #[getter]
    fn decisions(&self) -> u64 {
        self.decisions
    }

    /// Episodes finished so far.
    #[getter]
    fn finished(&self) -> u64 {
        self.finished
    }

    /// The episode each slot is playing.
    fn episodes(&self) -> Vec<usize> {
        self.slots.iter().map(|s| s.episode).collect()
    }

    /// The current observations (rewards 0, nothing done).
    fn observe<'py>(&self, py: Python<'py>) -> Out<'py> {
        let mut b = Batch {
            reward: vec![0.0; self.slots.len()],
            done: vec![0; self.slots.len()],
            cost: vec![f64::NAN; self.slots.len()],
            ..Batch::default()
        };
        self.observe_all(&mut b);
        out(py, b)
    }

    /// One decision in every slot, computed with the GIL released.
    fn step<'py>(&mut self, py: Python<'py>, actions: Vec<i64>) -> Result<Out<'py>> {
        if actions.len() != self.slots.len() {
            return Err(Error::Action(format!(
                "{} actions for {} environments",
                actions.len(),
                self.slots.len()
            )));
        }
        let b = py.detach(|| self.step_all(&actions))?;
        Ok(out(py, b))
    }
}

/// Runs `count` episodes of the setting (from `episode`, cycling) with method `name` in Rust
/// (`Env::run`, as `marvin eval`), the GIL released; returns (decisions, seconds, mean cost in
/// hours).
#[pyfunction]
#[pyo3(signature = (name, count, dataset, split, max_size, agents, episode, episodes, objective, traffic, passes, seed))]
#[allow(clippy::too_many_arguments)]
pub fn run_rust(
    py: Python<'_>,
    name: &str,
    count: usize,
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
) -> Result<(usize, f64, f64)> {
    let method: marvin_core::policy::Method = name.parse()?;
    if method.is_learned() {
        return Err(invalid(format!(
            "run_rust takes the baselines only; {name} needs weights"
        )));
    }
    let draw = Draw::new(
        &dataset, split, max_size, agents, episodes, objective, traffic, passes, seed,
    )?;
    py.detach(|| {
        let envs = (0..count)
            .map(|k| {
                let e = (episode + k) % draw.episodes;
                Ok((e, draw.env(e)?))
            })
            .collect::<Result<Vec<_>>>()?;
        let t = Instant::now();
        let (mut decisions, mut cost) = (0, 0.0);
        for (e, env) in envs {
            let mut p = build_policy(&method, None, eval::method_seed(draw.seed, e, name))?;
            let r = env.run(p.as_mut(), Execution::Async)?;
            decisions += r.decisions;
            cost += r.objective_cost_h();
        }
        Ok((
            decisions,
            t.elapsed().as_secs_f64(),
            cost / count.max(1) as f64,
        ))
    })
}
