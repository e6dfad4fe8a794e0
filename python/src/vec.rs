//! Many episodes stepped at once ([`VecCore`]): one action per episode in, padded arrays out.
//! The arrays live in Rust ([`RawBuf`]) and numpy reads them in place; a step writes them anew
//! (only the observation parts asked for), with the GIL released and the slots stepped in
//! parallel on a rayon pool, so a Python policy pays one call per batch and no copies. An
//! episode that ends starts the next one of its slot (episode `e + n_envs`, cycling over the
//! setting's episodes); the initial state of each episode is drawn once and kept, so cycling
//! over a split does not redraw its hidden state.
//!
//! [`run_rust`] drives the same episodes with a method entirely in Rust (`Env::run`): the rate a
//! Python policy is compared with.

use crate::buf::RawBuf;
use crate::data::Draw;
use crate::episode::{build_policy, check_action, mask_into, FEATURES};
use crate::error::{invalid, Error, Result};
use marvin_core::env::{Env, Execution};
use marvin_core::eval;
use marvin_core::objective::Objective;
use pyo3::prelude::*;
use rayon::prelude::*;
use std::collections::HashMap;
use std::path::PathBuf;
use std::time::Instant;

/// Segments of initial states kept over all episodes of a [`VecCore`]: beyond it an episode's
/// state is drawn again each time it comes round.
const CACHE_SEGMENTS: usize = 1 << 21;

/// The observation parts a batch can carry (the scalars are always written).
const PARTS: [&str; 6] = [
    "features",
    "action_mask",
    "believed_distance",
    "agent",
    "position",
    "n",
];

/// Which of the costly parts to compute.
#[derive(Debug, Clone, Copy)]
struct Parts {
    features: bool,
    mask: bool,
    believed: bool,
}

/// One slot: the episode it is playing, its scratch space and its last step's scalars.
struct Slot {
    env: Env<'static>,
    episode: usize,
    /// The decision checked for the next step: (vehicle, target or retire).
    pending: (usize, Option<usize>),
    dist: Vec<f64>,
    clocks: Vec<f64>,
    agent: usize,
    reward: f64,
    done: bool,
    cost_h: f64,
    /// The slot started an episode whose state was drawn, not taken from the cache.
    drawn: bool,
    error: Option<Error>,
}

impl Slot {
    fn new(env: Env<'static>, episode: usize) -> Self {
        Slot {
            env,
            episode,
            pending: (0, None),
            dist: Vec::new(),
            clocks: Vec::new(),
            agent: 0,
            reward: 0.0,
            done: false,
            cost_h: f64::NAN,
            drawn: false,
            error: None,
        }
    }

    fn cost_s(&mut self, objective: Objective) -> f64 {
        self.clocks.clear();
        self.clocks
            .extend((0..self.env.agents()).map(|a| self.env.clock(a)));
        objective.cost(&self.clocks)
    }

    /// Executes the pending decision; an ended episode is replaced by `next`'s.
    fn step(&mut self, draw: &Draw, cache: &HashMap<usize, Env<'static>>, next: usize) {
        let (agent, target) = self.pending;
        let before = self.cost_s(draw.objective);
        self.env.advance(agent, target);
        self.drawn = false;
        if self.env.unmapped_count() > 0 {
            self.reward = -(self.cost_s(draw.objective) - before) / 3600.0;
            self.done = false;
            self.cost_h = f64::NAN;
            return;
        }
        let fresh = match cache.get(&next) {
            Some(env) => env.clone(),
            None => match draw.env(next) {
                Ok(env) => {
                    self.drawn = true;
                    env
                }
                Err(e) => {
                    self.error = Some(e);
                    return;
                }
            },
        };
        let r = std::mem::replace(&mut self.env, fresh).finish();
        self.episode = next;
        self.reward = -(draw.objective.cost(&r.agent_times_s) - before) / 3600.0;
        self.done = true;
        self.cost_h = r.objective_cost_h();
    }

    /// The deciding vehicle's observation into this slot's rows of the batch.
    fn observe(&mut self, parts: Parts, f: &mut [f32], m: &mut [u8], d: &mut [f64]) {
        let n = self.env.graph().n;
        let w = d.len();
        self.agent = self.env.next_agent().unwrap_or(0);
        if parts.features {
            self.env
                .observe_into(self.agent, FEATURES, &mut f[..n * FEATURES]);
            f[n * FEATURES..].fill(0.0);
        }
        if parts.mask {
            mask_into(&self.env, self.agent, false, &mut m[..n + 1]);
            let retire = m[n];
            m[n..w].fill(0);
            m[w] = retire;
        }
        if parts.believed {
            self.env.believed_distances(self.agent, &mut self.dist);
            for (cell, &x) in d.iter_mut().zip(&self.dist) {
                *cell = x;
            }
            d[n..].fill(f64::INFINITY);
        }
    }
}

/// The arrays a batch is written into, one row per slot.
struct Buffers {
    features: RawBuf<f32>,
    mask: RawBuf<u8>,
    believed: RawBuf<f64>,
    agent: RawBuf<i64>,
    position: RawBuf<i64>,
    n: RawBuf<i64>,
    reward: RawBuf<f64>,
    done: RawBuf<u8>,
    cost: RawBuf<f64>,
    actions: RawBuf<i64>,
}

impl Buffers {
    fn new(b: usize, w: usize) -> Self {
        Buffers {
            features: RawBuf::new(b * w * FEATURES, 0.0),
            mask: RawBuf::new(b * (w + 1), 0),
            believed: RawBuf::new(b * w, f64::INFINITY),
            agent: RawBuf::new(b, 0),
            position: RawBuf::new(b, 0),
            n: RawBuf::new(b, 0),
            reward: RawBuf::new(b, 0.0),
            done: RawBuf::new(b, 0),
            cost: RawBuf::new(b, f64::NAN),
            actions: RawBuf::new(b, 0),
        }
    }
}

/// Many episodes of one setting, stepped together.
#[pyclass(module = "marvin._marvin")]
pub struct VecCore {
    draw: Draw,
    slots: Vec<Slot>,
    cache: HashMap<usize, Env<'static>>,
    cached_segments: usize,
    width: usize,
    parts: Parts,
    bufs: Buffers,
    /// `None`: the slots are stepped one after another on the calling thread.
    pool: Option<rayon::ThreadPool>,
    decisions: u64,
    finished: u64,
}

impl VecCore {
    fn keep(&mut self, e: usize, env: &Env<'static>) {
        let n = env.graph().n;
        if self.cached_segments + n <= CACHE_SEGMENTS && !self.cache.contains_key(&e) {
            self.cache.insert(e, env.clone());
            self.cached_segments += n;
        }
    }

    /// Steps the slots (when `step`) and writes their observations, in parallel when a pool is
    /// set; then the scalars, the counters and the cache.
    fn pass(&mut self, step: bool) -> Result<()> {
        let (w, parts, k) = (self.width, self.parts, self.slots.len());
        let (draw, cache) = (&self.draw, &self.cache);
        let op = |s: &mut Slot, f: &mut [f32], m: &mut [u8], d: &mut [f64]| {
            if step {
                s.step(draw, cache, (s.episode + k) % draw.episodes);
            }
            if s.error.is_none() {
                s.observe(parts, f, m, d);
            }
        };
        let b = &mut self.bufs;
        let (fs, ms, ds) = (b.features.as_mut(), b.mask.as_mut(), b.believed.as_mut());
        match &self.pool {
            Some(pool) => pool.install(|| {
                self.slots
                    .par_iter_mut()
                    .zip(fs.par_chunks_mut(w * FEATURES))
                    .zip(ms.par_chunks_mut(w + 1))
                    .zip(ds.par_chunks_mut(w))
                    .for_each(|(((s, f), m), d)| op(s, f, m, d));
            }),
            None => self
                .slots
                .iter_mut()
                .zip(fs.chunks_mut(w * FEATURES))
                .zip(ms.chunks_mut(w + 1))
                .zip(ds.chunks_mut(w))
                .for_each(|(((s, f), m), d)| op(s, f, m, d)),
        }
        let mut error = None;
        let mut fresh = Vec::new();
        for (i, s) in self.slots.iter_mut().enumerate() {
            if let Some(e) = s.error.take() {
                error.get_or_insert(e);
                continue;
            }
            b.agent.as_mut()[i] = s.agent as i64;
            b.position.as_mut()[i] = s.env.position(s.agent) as i64;
            b.n.as_mut()[i] = s.env.graph().n as i64;
            if step {
                b.reward.as_mut()[i] = s.reward;
                b.done.as_mut()[i] = u8::from(s.done);
                b.cost.as_mut()[i] = s.cost_h;
                self.decisions += 1;
                self.finished += u64::from(s.done);
                if s.drawn {
                    fresh.push(i);
                }
            } else {
                b.reward.as_mut()[i] = 0.0;
                b.done.as_mut()[i] = 0;
                b.cost.as_mut()[i] = f64::NAN;
            }
        }
        for i in fresh {
            let (e, env) = (self.slots[i].episode, self.slots[i].env.clone());
            self.keep(e, &env);
        }
        error.map_or(Ok(()), Err)
    }

    /// Checks every slot's action (from the actions buffer) before any is executed, so that a
    /// bad one leaves the batch untouched.
    fn check(&mut self) -> Result<()> {
        let w = self.width as i64;
        let actions = self.bufs.actions.as_ref();
        for (i, (s, &a)) in self.slots.iter_mut().zip(actions).enumerate() {
            let agent = s.env.next_agent().unwrap_or(0);
            let n = s.env.graph().n as i64;
            let a = if a == w { n } else { a };
            let t = check_action(&s.env, agent, a)
                .map_err(|e| Error::Action(format!("environment {i}: {e}")))?;
            s.pending = (agent, t);
        }
        Ok(())
    }
}

/// An array for numpy: (address, shape, typestr, writable).
type View = (usize, Vec<usize>, &'static str, bool);

#[pymethods]
impl VecCore {
    /// `n_envs` episodes of the setting, slot i starting at episode `episode + i`; `observe`
    /// names the parts to compute; `threads` the rayon threads (1: none, on the calling thread;
    /// `None`: rayon's default, `RAYON_NUM_THREADS` or one per core).
    #[new]
    #[pyo3(signature = (n_envs, dataset, split, max_size, agents, episode, episodes, objective, traffic, passes, seed, observe, threads))]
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
        observe: Vec<String>,
        threads: Option<usize>,
    ) -> Result<Self> {
        if n_envs == 0 {
            return Err(invalid("n_envs must be at least 1"));
        }
        if let Some(p) = observe.iter().find(|p| !PARTS.contains(&p.as_str())) {
            return Err(invalid(format!(
                "unknown observation part {p:?}; known: {}",
                PARTS.join(", ")
            )));
        }
        let has = |p: &str| observe.iter().any(|q| q == p);
        let parts = Parts {
            features: has("features"),
            mask: has("action_mask"),
            believed: has("believed_distance"),
        };
        let pool = match threads {
            Some(0) => return Err(invalid("threads must be at least 1 (or None)")),
            Some(1) => None,
            t => Some(
                rayon::ThreadPoolBuilder::new()
                    .num_threads(t.unwrap_or(0))
                    .build()
                    .map_err(|e| invalid(format!("cannot start the thread pool: {e}")))?,
            ),
        };
        let draw = Draw::new(
            &dataset, split, max_size, agents, episodes, objective, traffic, passes, seed,
        )?;
        let width = draw.max_segments().max(1);
        let mut core = VecCore {
            width,
            bufs: Buffers::new(n_envs, width),
            slots: Vec::with_capacity(n_envs),
            cache: HashMap::new(),
            cached_segments: 0,
            parts,
            pool,
            decisions: 0,
            finished: 0,
            draw,
        };
        for i in 0..n_envs {
            let e = (episode + i) % core.draw.episodes;
            let env = match core.cache.get(&e) {
                Some(env) => env.clone(),
                None => core.draw.env(e)?,
            };
            core.keep(e, &env);
            core.slots.push(Slot::new(env, e));
        }
        core.pass(false)?;
        Ok(core)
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

    /// Episodes of the setting.
    #[getter]
    fn setting_episodes(&self) -> usize {
        self.draw.episodes
    }

    /// The episode each slot is playing.
    fn episodes(&self) -> Vec<usize> {
        self.slots.iter().map(|s| s.episode).collect()
    }

    /// The arrays by name, for numpy: address, shape, typestr, writable. Valid while this
    /// object lives; every step rewrites them.
    fn buffers(&self) -> Vec<(&'static str, View)> {
        let (b, w, x) = (self.slots.len(), self.width, &self.bufs);
        vec![
            (
                "features",
                (x.features.addr(), vec![b, w, FEATURES], "<f4", false),
            ),
            ("action_mask", (x.mask.addr(), vec![b, w + 1], "|i1", false)),
            (
                "believed_distance",
                (x.believed.addr(), vec![b, w], "<f8", false),
            ),
            ("agent", (x.agent.addr(), vec![b], "<i8", false)),
            ("position", (x.position.addr(), vec![b], "<i8", false)),
            ("n", (x.n.addr(), vec![b], "<i8", false)),
            ("reward", (x.reward.addr(), vec![b], "<f8", false)),
            ("done", (x.done.addr(), vec![b], "|b1", false)),
            ("cost_h", (x.cost.addr(), vec![b], "<f8", false)),
            ("actions", (x.actions.addr(), vec![b], "<i8", true)),
        ]
    }

    /// Rewrites the current observations (rewards 0, nothing done).
    fn observe(&mut self, py: Python<'_>) -> Result<()> {
        py.detach(|| self.pass(false))
    }

    /// One decision in every slot, the actions read from the actions buffer (a segment of the
    /// slot's graph, or the padded width to retire); computed with the GIL released.
    fn step(&mut self, py: Python<'_>) -> Result<()> {
        py.detach(|| {
            self.check()?;
            self.pass(true)
        })
    }
}

/// Runs `count` episodes of the setting (from `episode`, cycling) with method `name` in Rust
/// (`Env::run`, as `marvin eval`), the GIL released; the episodes' states are drawn before the
/// clock starts. Returns (decisions, seconds, mean cost in hours).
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
        let mut drawn: HashMap<usize, Env<'static>> = HashMap::new();
        let mut envs = Vec::with_capacity(count);
        for k in 0..count {
            let e = (episode + k) % draw.episodes;
            let env = match drawn.entry(e) {
                std::collections::hash_map::Entry::Occupied(o) => o.into_mut(),
                std::collections::hash_map::Entry::Vacant(v) => v.insert(draw.env(e)?),
            };
            envs.push((e, env.clone()));
        }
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
