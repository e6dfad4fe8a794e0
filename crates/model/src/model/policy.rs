//! [`MarvinPolicy`]: the network as a fleet [`Policy`], greedy (argmax) or sampling.

use super::fast::{FastGraph, FastModel};
use super::{choice_bias, model_err, GraphBatch, GraphInput, Inputs, Marvin, CHANNELS};
use candle_core::Tensor;
use marvin_base::error::Result;
use marvin_core::env::{Env, NearestUnmapped};
use marvin_core::policy::{
    nearest_unmapped, write_plan, CandidatePrior, FleetPlan, PlanHint, Policy, LOCAL_ABOVE,
    PRIOR_WINDOW,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Graphs above this size use the chunked pairwise step instead of a prepared n × n × 16 tensor.
pub const CHUNK_ABOVE: usize = 256;

/// How a trained network is run.
#[derive(Debug, Clone)]
pub struct PolicyOptions {
    /// Name in reports.
    pub name: String,
    /// Value iterations (default: the trained K).
    pub iterations: Option<usize>,
    /// Sample the target from the softmax instead of taking the argmax.
    pub sample: bool,
    /// Seed of the sampling.
    pub seed: u64,
    /// Use the hand-written f32 path ([`FastModel`]) instead of candle.
    pub fast: bool,
    /// Let the network retire agents (when it has a retire head). Off keeps every vehicle
    /// working: more fleet hours, an earlier finish.
    pub retire: bool,
    /// Read a window of this many segments around the deciding vehicle instead of the whole
    /// graph, with the re-planner's fleet plan outside it ([`window_nodes`]).
    pub window: Option<usize>,
}

impl Default for PolicyOptions {
    fn default() -> Self {
        PolicyOptions {
            name: "marvin".into(),
            iterations: None,
            sample: false,
            seed: 0,
            fast: true,
            retire: true,
            window: None,
        }
    }
}

/// The graph tensors of one input graph: candle's batch (with its prepared pairs where the
/// graph is small enough) or the fast path's graph.
#[derive(Debug)]
struct Prepared {
    gb: Option<GraphBatch>,
    s1: Option<Tensor>,
    fg: Option<FastGraph>,
}

/// Per-episode state: the graph tensors and every agent's latest message.
#[derive(Debug)]
struct Episode {
    n: usize,
    /// The whole graph's tensors; `None` on a window, whose tensors are made per decision.
    graph: Option<Prepared>,
    /// Each agent's latest message over the whole graph (n × C; zero outside the window it
    /// was computed on).
    msgs: Vec<Vec<f32>>,
    pending: Option<(usize, Vec<f32>)>,
    obs: Vec<f32>,
    /// The re-planner's fleet plan that drives everything outside the window.
    fleet: Option<FleetPlan>,
    /// What the window's "next_unmapped" column found so far this episode.
    nearest: NearestUnmapped,
}

/// The MARVIN network deciding for every agent of the fleet (each agent runs its own copy; they
/// share only the broadcast messages).
#[derive(Debug)]
pub struct MarvinPolicy {
    model: Marvin,
    fast: Option<FastModel>,
    opts: PolicyOptions,
    rng: ChaCha8Rng,
    ep: Option<Episode>,
    /// The re-planner's plan, for a network that reads the `plan` inputs.
    hint: Option<PlanHint>,
}

impl MarvinPolicy {
    /// Wraps a network (its parameters are shared, not copied).
    pub fn new(model: Marvin, opts: PolicyOptions) -> Self {
        let rng = ChaCha8Rng::seed_from_u64(opts.seed);
        // An f64 network (gradient checks) stays on the candle path.
        let fast = if opts.fast && model.dtype() == candle_core::DType::F32 {
            FastModel::new(&model).ok()
        } else {
            None
        };
        // On a window the fleet plan writes the plan columns.
        let hint = (model.config.inputs == Inputs::Plan && opts.window.is_none())
            .then(|| PlanHint::new(opts.seed));
        MarvinPolicy {
            model,
            fast,
            opts,
            rng,
            ep: None,
            hint,
        }
    }

    /// The network.
    pub fn model(&self) -> &Marvin {
        &self.model
    }

    /// The open choices of `agent` in the network's logit layout (the retire column, if the
    /// network has one, closed when retiring is switched off).
    fn choices(&self, env: &Env<'_>, agent: usize) -> Vec<bool> {
        let mut flags = choice_flags(env, agent, self.model.has_retire());
        if self.model.has_retire() && !self.opts.retire {
            flags[env.graph().n] = false;
        }
        flags
    }

    /// Scores of every segment for `agent` (masked logits; −1e9 where mapped; with a retire head
    /// one more, the retire action, last) and the message it would broadcast: the whole
    /// graph's network, so a windowed policy (which scores its window inside `act`) has none.
    pub fn scores(&mut self, env: &Env<'_>, agent: usize) -> Result<(Vec<f32>, Vec<f32>)> {
        if let Some(w) = self.opts.window {
            return Err(marvin_base::error::Error::Invalid(format!(
                "{}: a network on a window of {w} segments scores only its window, as it \
                 decides; whole-graph scores need the policy without a window",
                self.opts.name
            )));
        }
        let valid = self.choices(env, agent);
        self.scores_for(env, agent, &valid)
    }

    /// [`Self::scores`] with the open choices already known (always over the whole graph).
    fn scores_for(
        &mut self,
        env: &Env<'_>,
        agent: usize,
        valid: &[bool],
    ) -> Result<(Vec<f32>, Vec<f32>)> {
        if self.ep.as_ref().is_none_or(|ep| ep.graph.is_none()) {
            self.reset_whole(env)?;
        }
        let Some(mut ep) = self.ep.take() else {
            unreachable!("reset creates the episode")
        };
        env.observe_into(agent, self.model.config.features(), &mut ep.obs);
        let hinted = match self.hint.as_mut() {
            Some(hint) => hint.write(env, agent, &mut ep.obs).map(|_| ()),
            None => Ok(()),
        };
        let out = hinted.and_then(|()| {
            let Some(graph) = ep.graph.as_ref() else {
                unreachable!("the whole graph is prepared")
            };
            self.network(graph, ep.n, &ep.obs, &ep.msgs, agent, valid)
        });
        self.ep = Some(ep);
        out
    }

    /// The graph tensors of `input` for whichever path runs the network.
    fn prepare(&self, input: &GraphInput) -> Result<Prepared> {
        Ok(match &self.fast {
            Some(fm) => Prepared {
                gb: None,
                s1: None,
                fg: Some(fm.graph(input)),
            },
            None => {
                let gb = self.model.batch(&[input])?;
                let s1 = if input.n <= CHUNK_ABOVE {
                    self.model.prepare(&gb)?
                } else {
                    None
                };
                Prepared {
                    gb: Some(gb),
                    s1,
                    fg: None,
                }
            }
        })
    }

    /// One forward pass on an n-node graph: masked logits (`valid`, with the retire choice
    /// last where the network has it) and the message `agent` would broadcast, from its
    /// observation `obs` (n rows) and every agent's latest message (n × C each).
    fn network(
        &self,
        graph: &Prepared,
        n: usize,
        obs: &[f32],
        msgs: &[Vec<f32>],
        agent: usize,
        valid: &[bool],
    ) -> Result<(Vec<f32>, Vec<f32>)> {
        let m = &self.model;
        if let (Some(fm), Some(fg)) = (self.fast.as_ref(), graph.fg.as_ref()) {
            let u = fm.receive(msgs, agent, n);
            let (logits, enc) = fm.forward(fg, obs, &u, valid, self.opts.iterations);
            return Ok((logits, fm.message(&enc, n)));
        }
        let Some(gb) = graph.gb.as_ref() else {
            unreachable!("the candle path prepares its batch")
        };
        let dev = m.device().clone();
        let dt = m.dtype();
        let f = m.config.features();
        let x = Tensor::from_slice(obs, (1, n, f), &dev)
            .and_then(|t| t.to_dtype(dt))
            .map_err(model_err)?;
        let l = msgs.len();
        let flat: Vec<f32> = msgs.iter().flatten().copied().collect();
        let msgs = Tensor::from_vec(flat, (1, l, n, CHANNELS), &dev)
            .and_then(|t| t.to_dtype(dt))
            .map_err(model_err)?;
        let mut hot = vec![0.0f32; l];
        hot[agent] = 1.0;
        let own = Tensor::from_vec(hot, (1, l), &dev)
            .and_then(|t| t.to_dtype(dt))
            .map_err(model_err)?;
        let u = m.receive(&msgs, &own).map_err(model_err)?;
        let bias = choice_bias(valid, 1, valid.len(), dt, &dev)?;
        let out = m.forward(gb, graph.s1.as_ref(), &x, &u, &bias, self.opts.iterations)?;
        let logits: Vec<f32> = out
            .logits
            .flatten_all()
            .and_then(|t| t.to_dtype(candle_core::DType::F32))
            .and_then(|t| t.to_vec1())
            .map_err(model_err)?;
        let msg: Vec<f32> = m
            .message(&out.enc)
            .and_then(|t| t.flatten_all())
            .and_then(|t| t.to_dtype(candle_core::DType::F32))
            .and_then(|t| t.to_vec1())
            .map_err(model_err)?;
        Ok((logits, msg))
    }

    /// A new episode on the whole graph.
    fn reset_whole(&mut self, env: &Env<'_>) -> Result<()> {
        let g = env.graph();
        let graph = self.prepare(&GraphInput::from_env_graph(g))?;
        self.ep = Some(Episode {
            n: g.n,
            graph: Some(graph),
            msgs: vec![vec![0.0; g.n * CHANNELS]; env.agents()],
            pending: None,
            obs: vec![0.0; g.n * self.model.config.features()],
            fleet: None,
            nearest: NearestUnmapped::default(),
        });
        if let Some(hint) = self.hint.as_mut() {
            hint.reset(env)?;
        }
        Ok(())
    }

    /// A decision on a window of `size` segments ([`window_nodes`]): the network chooses among
    /// the window's open segments, and the fleet plan, repaired around what changed, goes on
    /// everywhere else. Where the plan has nothing left for the vehicle, it goes home, as
    /// under the re-planner.
    fn act_window(&mut self, env: &Env<'_>, agent: usize, size: usize) -> Result<Option<usize>> {
        if self.ep.as_ref().is_none_or(|ep| ep.fleet.is_none()) {
            self.reset_window(env, true)?;
        }
        let Some(mut ep) = self.ep.take() else {
            unreachable!("reset creates the episode")
        };
        let Some(mut fleet) = ep.fleet.take() else {
            unreachable!("a windowed episode holds its fleet plan")
        };
        let decided = self.choose_in_window(env, agent, size, &mut ep, &mut fleet);
        ep.fleet = Some(fleet);
        self.ep = Some(ep);
        decided
    }

    /// The network's choice on the window around `agent`, handed back to `fleet`.
    fn choose_in_window(
        &mut self,
        env: &Env<'_>,
        agent: usize,
        size: usize,
        ep: &mut Episode,
        fleet: &mut FleetPlan,
    ) -> Result<Option<usize>> {
        let Some(tour) = fleet.tour(env, agent)? else {
            return Ok(None);
        };
        let plan = &*fleet;
        let scored = self.score_window(env, agent, &tour, size, ep, &|v| {
            !plan.spoken_for(env, agent, v)
        })?;
        let Scored {
            nodes,
            scores,
            open,
            broadcast,
        } = scored;
        let w = nodes.len();
        let pick = if self.opts.sample {
            sample_valid(&scores, |i| open[i], &mut self.rng)
        } else {
            argmax_valid(&scores, |i| open[i])
        };
        match pick {
            // The network retires the vehicle: its tour goes back to the fleet's repair.
            Some(i) if i == w => {
                fleet.release(agent);
                ep.msgs[agent] = broadcast;
                Ok(None)
            }
            Some(i) => {
                fleet.assign(env, agent, nodes[i]);
                ep.pending = Some((agent, broadcast));
                Ok(Some(nodes[i]))
            }
            // Nothing in the window is open (the plan's next target always is): follow it.
            None => {
                let next = tour[0];
                fleet.assign(env, agent, next);
                ep.pending = Some((agent, broadcast));
                Ok(Some(next))
            }
        }
    }

    /// The network on the window of `size` segments around `agent` ([`window_nodes`]), whose
    /// tour in the fleet plan is `tour`: its scores of the window's segments (with a retire
    /// head, the retire choice last), which of them are open (unmapped, not avoided, and
    /// allowed by `allowed`), and the message over the whole graph it would broadcast.
    fn score_window(
        &self,
        env: &Env<'_>,
        agent: usize,
        tour: &[usize],
        size: usize,
        ep: &mut Episode,
        allowed: &dyn Fn(usize) -> bool,
    ) -> Result<Scored> {
        let nodes = window_nodes(env, agent, tour, size, |v| !allowed(v));
        let w = nodes.len();
        let row = |v: usize| nodes.binary_search(&v).ok();
        let graph = self.prepare(&GraphInput::window(env.graph(), &nodes))?;
        let f = self.model.config.features();
        let mut obs = vec![0.0f32; w * f];
        env.observe_window(agent, f, &nodes, &mut ep.nearest, &mut obs);
        if self.model.config.inputs == Inputs::Plan {
            write_plan(tour, row, &mut obs);
        }
        let msgs: Vec<Vec<f32>> = ep
            .msgs
            .iter()
            .map(|m| {
                nodes
                    .iter()
                    .flat_map(|&v| m[v * CHANNELS..(v + 1) * CHANNELS].iter().copied())
                    .collect()
            })
            .collect();
        let mut open: Vec<bool> = nodes
            .iter()
            .map(|&v| !env.is_mapped(v) && !env.avoids(v) && allowed(v))
            .collect();
        if self.model.has_retire() {
            open.push(self.opts.retire && may_retire(env, agent));
        }
        let (scores, msg) = self.network(&graph, w, &obs, &msgs, agent, &open)?;
        let mut broadcast = vec![0.0f32; ep.n * CHANNELS];
        for (i, &v) in nodes.iter().enumerate() {
            broadcast[v * CHANNELS..(v + 1) * CHANNELS]
                .copy_from_slice(&msg[i * CHANNELS..(i + 1) * CHANNELS]);
        }
        Ok(Scored {
            nodes,
            scores,
            open,
            broadcast,
        })
    }

    /// A new episode on windows, for a policy whose fleet plan is another's (a rollout's
    /// prior) or its own (`with_fleet`).
    fn reset_window(&mut self, env: &Env<'_>, with_fleet: bool) -> Result<()> {
        let g = env.graph();
        self.ep = Some(Episode {
            n: g.n,
            graph: None,
            msgs: vec![vec![0.0; g.n * CHANNELS]; env.agents()],
            pending: None,
            obs: Vec::new(),
            fleet: if with_fleet {
                Some(FleetPlan::new(env, self.opts.seed)?)
            } else {
                None
            },
            nearest: NearestUnmapped::default(),
        });
        Ok(())
    }

    /// Whether the prior reads a window on `env`'s graph: where it has one and the rollout
    /// keeps a fleet plan (above [`LOCAL_ABOVE`] segments); below, the whole graph.
    fn prior_window(&self, env: &Env<'_>) -> Option<usize> {
        self.opts.window.filter(|_| env.graph().n > LOCAL_ABOVE)
    }
}

/// The network's reading of a window ([`MarvinPolicy::score_window`]).
struct Scored {
    /// The window's segments, by index.
    nodes: Vec<usize>,
    /// A score per segment of `nodes`, the retire choice last where the network has one.
    scores: Vec<f32>,
    /// Which of `scores` are open choices.
    open: Vec<bool>,
    /// The message over the whole graph.
    broadcast: Vec<f32>,
}

/// MARVIN as the rollout's candidate prior (see its [`CandidatePrior`] impl).
#[derive(Debug)]
pub struct NetworkPrior(MarvinPolicy);

impl NetworkPrior {
    /// The network as a prior reading [`PRIOR_WINDOW`] segments on whole cities, running
    /// `iterations` value iterations (default: the trained K).
    pub fn new(model: Marvin, iterations: Option<usize>, seed: u64) -> Self {
        NetworkPrior(MarvinPolicy::new(
            model,
            PolicyOptions {
                name: "prior".into(),
                iterations,
                seed,
                window: Some(PRIOR_WINDOW),
                ..PolicyOptions::default()
            },
        ))
    }
}

/// The `k` open choices of highest score, best first (ties: lowest index); `None` entries of
/// `of` (the retire choice) are left out.
fn top_k(
    scores: &[f32],
    open: impl Fn(usize) -> bool,
    of: impl Fn(usize) -> Option<usize>,
    k: usize,
) -> Vec<usize> {
    let mut ranked: Vec<(usize, usize)> = (0..scores.len())
        .filter(|&i| open(i))
        .filter_map(|i| of(i).map(|v| (i, v)))
        .collect();
    ranked.sort_by(|a, b| scores[b.0].total_cmp(&scores[a.0]).then(a.0.cmp(&b.0)));
    ranked.into_iter().take(k).map(|(_, v)| v).collect()
}

/// MARVIN as the rollout's candidate prior (`rollout:prior=K`): its K highest valued open
/// targets for the deciding vehicle, on a window around it on whole cities (the rollout's
/// fleet plan gives the tour the window reads) and on the whole graph elsewhere. The network
/// never decides: the rollout scores its targets beside its own candidates, and the messages it
/// broadcasts are those of the deciding vehicle's reading, as when it drives.
impl CandidatePrior for NetworkPrior {
    fn reset(&mut self, env: &Env<'_>) -> Result<()> {
        let p = &mut self.0;
        match p.prior_window(env) {
            Some(_) => p.reset_window(env, false),
            None => p.reset_whole(env),
        }
    }

    fn rank(
        &mut self,
        env: &Env<'_>,
        agent: usize,
        tour: &[usize],
        open: &dyn Fn(usize) -> bool,
        k: usize,
    ) -> Result<Vec<usize>> {
        let p = &mut self.0;
        let Some(size) = p.prior_window(env) else {
            let n = env.graph().n;
            let mut valid: Vec<bool> = (0..n).map(|v| !env.is_mapped(v) && open(v)).collect();
            if p.model.has_retire() {
                valid.push(false);
            }
            let (scores, msg) = p.scores_for(env, agent, &valid)?;
            if let Some(ep) = p.ep.as_mut() {
                ep.pending = Some((agent, msg));
            }
            return Ok(top_k(&scores, |v| valid[v], |v| (v < n).then_some(v), k));
        };
        if p.ep.is_none() {
            p.reset_window(env, false)?;
        }
        let Some(mut ep) = p.ep.take() else {
            unreachable!("reset creates the episode")
        };
        let scored = p.score_window(env, agent, tour, size, &mut ep, open);
        let out = scored.map(|s| {
            ep.pending = Some((agent, s.broadcast));
            top_k(&s.scores, |i| s.open[i], |i| s.nodes.get(i).copied(), k)
        });
        p.ep = Some(ep);
        out
    }

    fn observe(&mut self, env: &Env<'_>, agent: usize) {
        self.0.observe(env, agent);
    }
}

/// The segments a window of `size` holds for `agent`, sorted by index (a graph's own order):
/// the segment it is on, the next target of its `tour` (its unmapped targets in the fleet
/// plan's order), its home, the rest of the first half of the window from its tour, and then
/// the unmapped segments nearest to it by believed time that the fleet does not avoid and no
/// other vehicle is on its way to (`spoken_for`), until the window is full.
///
/// The other vehicles' positions are not added: they are mostly far outside a 100-segment
/// window and would stretch its distance columns; the messages and "nearer_other" carry the
/// fleet.
pub fn window_nodes(
    env: &Env<'_>,
    agent: usize,
    tour: &[usize],
    size: usize,
    spoken_for: impl Fn(usize) -> bool,
) -> Vec<usize> {
    let mut nodes = Vec::with_capacity(size);
    let add = |nodes: &mut Vec<usize>, v: usize| {
        if nodes.len() < size && !nodes.contains(&v) {
            nodes.push(v);
        }
    };
    add(&mut nodes, env.position(agent));
    if let Some(&next) = tour.first() {
        add(&mut nodes, next);
    }
    add(&mut nodes, env.start(agent));
    for &v in tour.iter().take(size / 2) {
        add(&mut nodes, v);
    }
    if nodes.len() < size {
        for v in nearest_unmapped(env, agent)
            .into_iter()
            .filter(|&v| !spoken_for(v))
        {
            if nodes.len() == size {
                break;
            }
            add(&mut nodes, v);
        }
    }
    nodes.sort_unstable();
    nodes
}

/// Whether `agent` may retire: only while another agent is still working, so that the fleet
/// never stops with segments unmapped, and only where the episode's objective allows it. Under
/// `paper` that is where the balance rule leaves some working vehicle no share of what remains
/// (fewer unmapped segments than working vehicles), the one case in which the balanced oracle,
/// the re-planner and the rollout planner send a vehicle home too.
pub fn may_retire(env: &Env<'_>, agent: usize) -> bool {
    let working = (0..env.agents()).filter(|&a| !env.is_retired(a)).count();
    let others = (0..env.agents()).any(|a| a != agent && !env.is_retired(a));
    let allowed = env.objective().allows_retire()
        || env
            .objective()
            .balance(env.unmapped_count(), working)
            .is_some_and(|b| b.lo == 0);
    others && allowed
}

/// Which choices are open to `agent`: the segments not yet mapped, then (with a retire head)
/// the retire action.
pub fn choice_flags(env: &Env<'_>, agent: usize, retire: bool) -> Vec<bool> {
    let n = env.graph().n;
    let mut flags: Vec<bool> = (0..n).map(|v| !env.is_mapped(v)).collect();
    if retire {
        flags.push(may_retire(env, agent));
    }
    flags
}

/// Index of the largest score among `valid` ones (ties: lowest index).
pub(crate) fn argmax_valid(scores: &[f32], valid: impl Fn(usize) -> bool) -> Option<usize> {
    let mut best: Option<(usize, f32)> = None;
    for (v, &s) in scores.iter().enumerate() {
        if valid(v) && best.is_none_or(|(_, b)| s > b) {
            best = Some((v, s));
        }
    }
    best.map(|(v, _)| v)
}

/// Draws an index from softmax(scores) restricted to `valid` ones.
pub(crate) fn sample_valid(
    scores: &[f32],
    valid: impl Fn(usize) -> bool,
    rng: &mut ChaCha8Rng,
) -> Option<usize> {
    let mx = scores
        .iter()
        .enumerate()
        .filter(|&(v, _)| valid(v))
        .map(|(_, &s)| s)
        .fold(f32::NEG_INFINITY, f32::max);
    if !mx.is_finite() {
        return None;
    }
    let w: Vec<f64> = scores
        .iter()
        .enumerate()
        .map(|(v, &s)| {
            if valid(v) {
                f64::from(s - mx).exp()
            } else {
                0.0
            }
        })
        .collect();
    let total: f64 = w.iter().sum();
    let mut r = rng.random::<f64>() * total;
    let mut last = None;
    for (v, &p) in w.iter().enumerate() {
        if p > 0.0 {
            last = Some(v);
            if r < p {
                return Some(v);
            }
            r -= p;
        }
    }
    last
}

impl Policy for MarvinPolicy {
    fn name(&self) -> &str {
        &self.opts.name
    }

    fn reset(&mut self, env: &Env<'_>) -> Result<()> {
        if self.opts.window.is_none() {
            return self.reset_whole(env);
        }
        self.reset_window(env, true)
    }

    fn act(&mut self, env: &Env<'_>, agent: usize) -> Result<Option<usize>> {
        if let Some(size) = self.opts.window {
            return self.act_window(env, agent, size);
        }
        let open = self.choices(env, agent);
        let (scores, msg) = self.scores_for(env, agent, &open)?;
        let pick = if self.opts.sample {
            sample_valid(&scores, |v| open[v], &mut self.rng)
        } else {
            argmax_valid(&scores, |v| open[v])
        };
        let n = env.graph().n;
        let pick = pick.filter(|&v| v < n);
        if let Some(hint) = self.hint.as_mut() {
            hint.chose(agent, pick);
        }
        if let Some(ep) = self.ep.as_mut() {
            if pick.is_none() {
                // A retiring agent makes no pass, so observe() is not called for it; it
                // broadcasts now, as in training, and the fleet sees that it left.
                ep.msgs[agent] = msg;
            } else {
                ep.pending = Some((agent, msg));
            }
        }
        Ok(pick)
    }

    fn observe(&mut self, _env: &Env<'_>, agent: usize) {
        if let Some(ep) = self.ep.as_mut() {
            if let Some((a, m)) = ep.pending.take() {
                if a == agent {
                    ep.msgs[a] = m;
                }
            }
        }
    }
}
