//! [`MarvinPolicy`]: the network as a fleet [`Policy`], greedy (argmax) or sampling.

use super::fast::{FastGraph, FastModel};
use super::{choice_bias, model_err, GraphBatch, GraphInput, Inputs, Marvin, CHANNELS};
use candle_core::Tensor;
use marvin_base::error::Result;
use marvin_core::env::Env;
use marvin_core::policy::{PlanHint, Policy};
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
        }
    }
}

/// Per-episode state: the graph tensors and every agent's latest message.
#[derive(Debug)]
struct Episode {
    n: usize,
    gb: Option<GraphBatch>,
    s1: Option<Tensor>,
    fg: Option<FastGraph>,
    msgs: Vec<Vec<f32>>,
    pending: Option<(usize, Vec<f32>)>,
    obs: Vec<f32>,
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
        let hint = (model.config.inputs == Inputs::Plan).then(|| PlanHint::new(opts.seed));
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
    /// one more, the retire action, last) and the message it would broadcast.
    pub fn scores(&mut self, env: &Env<'_>, agent: usize) -> Result<(Vec<f32>, Vec<f32>)> {
        let valid = self.choices(env, agent);
        self.scores_for(env, agent, &valid)
    }

    /// [`Self::scores`] with the open choices already known.
    fn scores_for(
        &mut self,
        env: &Env<'_>,
        agent: usize,
        valid: &[bool],
    ) -> Result<(Vec<f32>, Vec<f32>)> {
        if self.ep.is_none() {
            self.reset(env)?;
        }
        let m = &self.model;
        let Some(ep) = self.ep.as_mut() else {
            unreachable!("reset creates the episode")
        };
        let n = ep.n;
        env.observe_into(agent, m.config.features(), &mut ep.obs);
        if let Some(hint) = self.hint.as_mut() {
            hint.write(env, agent, &mut ep.obs)?;
        }
        if let (Some(fm), Some(fg)) = (self.fast.as_ref(), ep.fg.as_ref()) {
            let u = fm.receive(&ep.msgs, agent, n);
            let (logits, enc) = fm.forward(fg, &ep.obs, &u, valid, self.opts.iterations);
            return Ok((logits, fm.message(&enc, n)));
        }
        let Some(gb) = ep.gb.as_ref() else {
            unreachable!("the candle path prepares its batch")
        };
        let dev = m.device().clone();
        let dt = m.dtype();
        let f = m.config.features();
        let x = Tensor::from_slice(&ep.obs, (1, n, f), &dev)
            .and_then(|t| t.to_dtype(dt))
            .map_err(model_err)?;
        let l = ep.msgs.len();
        let flat: Vec<f32> = ep.msgs.iter().flatten().copied().collect();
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
        let out = m.forward(gb, ep.s1.as_ref(), &x, &u, &bias, self.opts.iterations)?;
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
        let g = env.graph();
        let input = GraphInput::from_env_graph(g);
        let (gb, s1, fg) = match &self.fast {
            Some(fm) => (None, None, Some(fm.graph(&input))),
            None => {
                let gb = self.model.batch(&[&input])?;
                let s1 = if g.n <= CHUNK_ABOVE {
                    self.model.prepare(&gb)?
                } else {
                    None
                };
                (Some(gb), s1, None)
            }
        };
        self.ep = Some(Episode {
            n: g.n,
            gb,
            s1,
            fg,
            msgs: vec![vec![0.0; g.n * CHANNELS]; env.agents()],
            pending: None,
            obs: vec![0.0; g.n * self.model.config.features()],
        });
        if let Some(hint) = self.hint.as_mut() {
            hint.reset(env)?;
        }
        Ok(())
    }

    fn act(&mut self, env: &Env<'_>, agent: usize) -> Result<Option<usize>> {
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
