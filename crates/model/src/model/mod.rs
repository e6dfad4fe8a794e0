//! The MARVIN network of docs/design.md §8 in candle: encoder, K value iterations of pairwise
//! attention fused with the dense adjacency through the MLP g, a 2-layer LSTM over nodes, the masked value
//! decoder, the message head and the attention over the agents' messages.
//!
//! Tensors are batched over graphs padded to the largest n: node tensors are (B, n, ·), pair
//! tensors (B, n, n[, 16]). Padded columns get a −1e9 bias before every softmax, so a padded or
//! forbidden node never receives weight; padded rows compute junk that nothing reads.
//!
//! Choices the paper leaves open, fixed here:
//! - W (edge weights) is divided by the graph's largest edge weight, so it lies in [0, 1] like
//!   the other inputs of g; A is `(D − mean) / std` over all n² entries (population std, 0 → 1).
//! - Q Kᵀ is scaled by 1/√h (h the node width, 16 in the paper) and the message attention by
//!   1/√16 (transformer convention): at initialisation the logits stay O(1).
//! - The LSTM state starts at zero for every decision and carries across the K iterations.
//! - The message is computed from X^(K) of the decision the agent just took.
//! - `Gat`: attention with the binary adjacency (self-loops added) as g's third input and the
//!   softmax restricted to neighbours. `Gvin`: no attention (Q Kᵀ replaced by 0), binary
//!   adjacency, neighbour-restricted softmax, plain residual update without LSTM.

mod fast;
pub mod learned;
mod pairs;
mod policy;
pub mod weights;

pub use fast::{FastGraph, FastModel};
pub use learned::Learned;
pub(crate) use policy::argmax_valid;
pub use policy::{
    choice_flags, may_retire, window_nodes, MarvinPolicy, NetworkPrior, PolicyOptions,
};
pub use weights::{average, load, load_bytes, save, save_bytes, to_bytes};

use candle_core::{DType, Device, Tensor, Var, D};
use marvin_base::error::{Error, Result};
use marvin_core::env::graph::EnvGraph;
use marvin_core::env::{
    FLEET_FEATURES, HOME_FEATURES, NODE_FEATURES, PLAN_FEATURES, PLAN_NEXT, ROUTE_FEATURES,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Width of the node encodings in the paper (and the default).
pub const HIDDEN: usize = 16;
/// The node widths a network may have (`marvin train --hidden`): the paper's 16 and two wider
/// ones. The hand-written inference path has a fixed-size kernel for each.
pub const WIDTHS: [usize; 3] = [16, 32, 64];
/// Most value iterations K a network may run (weights metadata and `--iterations`); the paper
/// sweeps 1–10.
pub const MAX_ITERATIONS: usize = 100;
/// Refuses a K outside 1..=[`MAX_ITERATIONS`]: zero iterations leave the values unset, and a
/// huge K never finishes a decision.
pub fn check_iterations(k: usize) -> Result<()> {
    if (1..=MAX_ITERATIONS).contains(&k) {
        Ok(())
    } else {
        Err(Error::Model {
            message: format!("iterations must be from 1 to {MAX_ITERATIONS}, not {k}"),
        })
    }
}
/// Communication channels per node.
pub const CHANNELS: usize = 16;
/// Hidden width of the pairwise MLP g.
pub const G_HIDDEN: usize = 16;
/// Bias added to forbidden logits before a softmax (exp underflows to exactly 0).
const NEG: f64 = -1e9;
/// Pairs per block of the chunked pairwise step (64 MiB of f32 per 16-wide pair tensor).
pub const PAIRS_PER_BLOCK: usize = 1 << 20;

/// Which network (the ablations of paper Table 1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Variant {
    /// Attention fused with the dense adjacency, LSTM update.
    Marvin,
    /// As Marvin, residual update without the LSTM.
    Nolstm,
    /// Attention on the binary adjacency only.
    Gat,
    /// Graph value iteration: edge-weight kernel on the binary adjacency, no attention.
    Gvin,
}

/// What a `plan` network's `hint.w` is multiplied by on the logits. Adam moves a parameter by
/// about the learning rate per step whatever its gradient; at RL's 5e-5 an unscaled weight
/// would need 10⁵ steps to reach the few units of logit that following a plan takes.
pub const HINT_SCALE: f64 = 300.0;

/// Which observation the network reads (docs/design.md §6).
///
/// All carry the corrected inputs of the original implementation: the distance to the agent's
/// own segment and the diagonal of A are the shortest cycle through it, and "adjacent" marks
/// the segments the agent can enter next.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Inputs {
    /// The paper's ten columns (docs/design.md §6): the exact 26 → 16 encoder, so the original
    /// weights load.
    Paper,
    /// The ten columns plus "home" (1 on the segment the vehicle must return to): 27 → 16.
    Home,
    /// The home columns plus the fleet's: "mapped" (what the whole fleet has mapped, which the
    /// paper's per-agent columns cannot tell from unexplored) and "nearer_other" (another
    /// working vehicle is nearer to the segment): 29 → 16.
    Fleet,
    /// The fleet columns plus route structure: "home_distance" (time from the segment back
    /// home) and "next_unmapped" (time from it to the nearest other unmapped segment): 31 → 16.
    Route,
    /// The route columns plus the re-planning solver's plan for this vehicle, kept beside the
    /// network ([`marvin_core::policy::PlanHint`]): "plan_next" (1 on the plan's next target) and
    /// "plan_order" (falling from 1 on that target to 1/m on the plan's last of m): 33 → 16,
    /// and both added to the logits with two learned weights (`hint.w`).
    /// A network that follows "plan_next" is the re-planner; what it learns is where to leave
    /// the plan. Each decision costs the network plus the re-planner's share.
    Plan,
}

impl Inputs {
    /// Observation columns per node, without the communication channels.
    pub fn features(self) -> usize {
        match self {
            Inputs::Paper => NODE_FEATURES,
            Inputs::Home => HOME_FEATURES,
            Inputs::Fleet => FLEET_FEATURES,
            Inputs::Route => ROUTE_FEATURES,
            Inputs::Plan => PLAN_FEATURES,
        }
    }

    /// What weights files from before the home column read (serde's default).
    fn legacy() -> Self {
        Inputs::Paper
    }
}

marvin_base::from_str_by_name!(Variant, Comm, Inputs);

/// How an agent aggregates the fleet's messages.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Comm {
    /// Attention over agents per node.
    Att,
    /// Mean of the messages.
    Mean,
    /// Element-wise max of the messages.
    Max,
    /// No communication: U = 0.
    None,
}

/// Everything that defines a network's shape; stored with its weights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelConfig {
    /// Network variant.
    pub variant: Variant,
    /// Communication module.
    pub comm: Comm,
    /// Value iterations K used in training (evaluation may run more).
    pub iterations: usize,
    /// Node encoding width h: 16 in the paper, one of [`WIDTHS`].
    pub hidden: usize,
    /// Message channels (16).
    pub channels: usize,
    /// Seed of the initial weights.
    pub seed: u64,
    /// A "retire" action beside the segments: a linear head on the mean of X^(K) whose logit is
    /// appended to the node logits (index n of a padded batch), so that an agent can stay home
    /// when the rest of the fleet covers the work more cheaply. Off in weights files from before
    /// it existed.
    #[serde(default)]
    pub retire: bool,
    /// The observation columns; `paper` in weights files from before the home column.
    #[serde(default = "Inputs::legacy")]
    pub inputs: Inputs,
}

impl ModelConfig {
    /// Observation columns per node this network reads.
    pub fn features(&self) -> usize {
        self.inputs.features()
    }
}

impl Default for ModelConfig {
    fn default() -> Self {
        ModelConfig {
            variant: Variant::Marvin,
            comm: Comm::Att,
            iterations: 5,
            hidden: HIDDEN,
            channels: CHANNELS,
            seed: 0,
            retire: false,
            inputs: Inputs::Home,
        }
    }
}

/// A linear layer x W + b with W stored (in, out).
#[derive(Debug, Clone)]
pub(crate) struct Lin {
    pub(crate) w: Var,
    pub(crate) b: Var,
}

impl Lin {
    /// Applies the layer over the last axis of a tensor of any rank.
    fn fwd(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let dims = x.dims().to_vec();
        let last = dims[dims.len() - 1];
        let rows = x.elem_count() / last.max(1);
        let out = self.w.dims()[1];
        let y = x
            .reshape((rows, last))?
            .matmul(self.w.as_tensor())?
            .broadcast_add(self.b.as_tensor())?;
        let mut shape = dims;
        let k = shape.len() - 1;
        shape[k] = out;
        y.reshape(shape)
    }
}

/// The network's parameters and configuration.
#[derive(Debug, Clone)]
pub struct Marvin {
    /// Shape of the network.
    pub config: ModelConfig,
    pub(crate) enc: Lin,
    pub(crate) q: Lin,
    pub(crate) k: Lin,
    pub(crate) v: Lin,
    pub(crate) g1: Lin,
    pub(crate) g2: Lin,
    pub(crate) g3: Lin,
    pub(crate) lstm: [LstmLayer; 2],
    pub(crate) dec: Lin,
    pub(crate) msg: Lin,
    pub(crate) cq: Lin,
    pub(crate) ck: Lin,
    pub(crate) cv: Lin,
    /// The retire head (h -> 1) when `config.retire`.
    pub(crate) ret: Option<Lin>,
    /// With the `plan` inputs, the weights of "plan_next" and "plan_order" (`hint.w`, times
    /// [`HINT_SCALE`]), added
    /// straight to each segment's logit (and "plan_next"'s to the retire logit where the plan
    /// marks no segment: it sends the agent home): a shortcut around the value iterations, so
    /// that following the plan is one weight away and the rest of the network learns where to
    /// leave it.
    pub(crate) hint: Option<Var>,
    dtype: DType,
    device: Device,
    /// Whether f32 batches use the fused kernel for g (off only to test it against candle).
    fused: bool,
}

/// One LSTM layer: gates = x W_ih + h W_hh + b, gate order i, f, g, o.
#[derive(Debug, Clone)]
pub(crate) struct LstmLayer {
    pub(crate) wih: Var,
    pub(crate) whh: Var,
    pub(crate) b: Var,
}

/// Static per-batch graph tensors: the inputs of g that do not change during an episode.
#[derive(Debug, Clone)]
pub struct GraphBatch {
    /// Graphs in the batch.
    pub b: usize,
    /// Padded node count.
    pub n: usize,
    /// Real node count of each graph.
    pub sizes: Vec<usize>,
    /// W / max W, (B, n, n).
    pub weight: Tensor,
    /// Dense adjacency A (Marvin, NoLstm) or binary adjacency with self-loops (Gat, Gvin).
    pub adj: Tensor,
    /// 0 where node i may attend to j, −1e9 elsewhere, (B, n, n).
    pub pair_bias: Tensor,
    /// W and A stacked as (B, 2, n, n) for the fused f32 kernel; `None` for other dtypes.
    statics: Option<Tensor>,
    /// 1 / (real node count) on each graph's real nodes, 0 on padding, (B, n, 1): the weights
    /// of the mean over nodes that the retire head reads.
    node_mean: Tensor,
}

/// Per-graph model inputs computed once from the static graph (row-major n × n).
#[derive(Debug, Clone)]
pub struct GraphInput {
    /// Nodes.
    pub n: usize,
    /// Edge weights divided by the largest one, 0 where no edge.
    pub weight: Vec<f32>,
    /// (D − mean) / std, D with the shortest cycles on its diagonal ([`EnvGraph::dense_s`]).
    pub dense: Vec<f32>,
    /// 1 where an edge i → j exists or i == j.
    pub binary: Vec<f32>,
}

impl GraphInput {
    /// Derives W, A and the binary adjacency from an environment graph.
    pub fn from_env_graph(g: &EnvGraph) -> Self {
        let all: Vec<usize> = (0..g.n).collect();
        Self::window(g, &all)
    }

    /// W, A and the binary adjacency of a window of `g`: node i is segment `nodes[i]` (distinct
    /// segments). A holds the shortest times through the whole graph between them (the metric
    /// closure; the shortest cycles on its diagonal), normalised over the window; W and the
    /// adjacency keep the transitions between two segments of the window.
    pub fn window(g: &EnvGraph, nodes: &[usize]) -> Self {
        let n = nodes.len();
        let mut local = vec![usize::MAX; g.n];
        for (i, &v) in nodes.iter().enumerate() {
            local[v] = i;
        }
        let local = &local;
        let edges = || {
            nodes.iter().enumerate().flat_map(move |(i, &u)| {
                g.out_edges[u]
                    .iter()
                    .filter(|&&(v, _)| local[v] != usize::MAX)
                    .map(move |&(v, w)| (i, local[v], w))
            })
        };
        let mut weight = vec![0.0f32; n * n];
        let mut binary = vec![0.0f32; n * n];
        let wmax = edges().map(|(_, _, w)| w).fold(0.0f64, f64::max);
        for (i, j, w) in edges() {
            weight[i * n + j] = if wmax > 0.0 { (w / wmax) as f32 } else { 0.0 };
            binary[i * n + j] = 1.0;
        }
        for i in 0..n {
            binary[i * n + i] = 1.0;
        }
        let count = (n * n) as f64;
        // Row-major D with the shortest cycles on the diagonal, as the original code has it.
        let d: Vec<f64> = (0..n * n)
            .map(|k| g.dense_s(nodes[k / n], nodes[k % n]))
            .collect();
        let mean = d.iter().sum::<f64>() / count.max(1.0);
        let var = d.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / count.max(1.0);
        let std = if var > 0.0 { var.sqrt() } else { 1.0 };
        let dense = d.iter().map(|x| ((x - mean) / std) as f32).collect();
        GraphInput {
            n,
            weight,
            dense,
            binary,
        }
    }
}

/// What one forward pass returns.
#[derive(Debug, Clone)]
pub struct Forward {
    /// Final encodings X^(K), (B, n, h).
    pub enc: Tensor,
    /// Masked values (logits), (B, n) or (B, n + 1) with the retire action last: −1e9 where the
    /// choice is not allowed.
    pub logits: Tensor,
}

/// Wraps a candle error as the library's model error.
pub fn model_err(e: candle_core::Error) -> Error {
    Error::Model {
        message: e.to_string(),
    }
}

/// Softmax over the last axis; the max is detached since the softmax does not depend on it.
pub fn softmax_last(x: &Tensor) -> candle_core::Result<Tensor> {
    let m = x.max_keepdim(D::Minus1)?.detach();
    let e = x.broadcast_sub(&m)?.exp()?;
    e.broadcast_div(&e.sum_keepdim(D::Minus1)?)
}

/// Log-softmax over the last axis.
pub fn log_softmax_last(x: &Tensor) -> candle_core::Result<Tensor> {
    let m = x.max_keepdim(D::Minus1)?.detach();
    let d = x.broadcast_sub(&m)?;
    let lse = d.exp()?.sum_keepdim(D::Minus1)?.log()?;
    d.broadcast_sub(&lse)
}

fn sigmoid(x: &Tensor) -> candle_core::Result<Tensor> {
    // Written with primitive ops so that f64 gradient checks run through it too.
    (x.neg()?.exp()? + 1.0)?.recip()
}

impl Marvin {
    /// A freshly initialised network (uniform ±1/√fan_in, seeded by `config.seed`).
    pub fn new(config: ModelConfig, dtype: DType, device: &Device) -> Result<Self> {
        if !WIDTHS.contains(&config.hidden) || config.channels != CHANNELS {
            return Err(Error::Model {
                message: format!(
                    "hidden must be one of {WIDTHS:?} and channels {CHANNELS}, not {} and {}",
                    config.hidden, config.channels
                ),
            });
        }
        check_iterations(config.iterations)?;
        let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
        let mut mk = |rows: usize, cols: usize, fan_in: usize| -> Result<Var> {
            let bound = 1.0 / (fan_in as f64).sqrt();
            let data: Vec<f64> = (0..rows * cols)
                .map(|_| rng.random_range(-bound..bound))
                .collect();
            let t = Tensor::from_vec(data, (rows, cols), device)
                .and_then(|t| t.to_dtype(dtype))
                .map_err(model_err)?;
            Var::from_tensor(&t).map_err(model_err)
        };
        let h = config.hidden;
        let mut lin = |i: usize, o: usize| -> Result<Lin> {
            let w = mk(i, o, i)?;
            let b = mk(1, o, i)?;
            let b = Var::from_tensor(&b.as_tensor().reshape(o).map_err(model_err)?)
                .map_err(model_err)?;
            Ok(Lin { w, b })
        };
        let enc = lin(config.features() + CHANNELS, h)?;
        let q = lin(h, h)?;
        let k = lin(h, h)?;
        let v = lin(h, h)?;
        let g1 = lin(3, G_HIDDEN)?;
        let g2 = lin(G_HIDDEN, G_HIDDEN)?;
        let g3 = lin(G_HIDDEN, 1)?;
        let mut layers = Vec::new();
        for _ in 0..2 {
            let a = lin(h, 4 * h)?;
            let c = lin(h, 4 * h)?;
            layers.push(LstmLayer {
                wih: a.w,
                whh: c.w,
                b: a.b,
            });
        }
        let dec = lin(h, 1)?;
        let msg = lin(h, CHANNELS)?;
        let cq = lin(CHANNELS, CHANNELS)?;
        let ck = lin(CHANNELS, CHANNELS)?;
        let cv = lin(CHANNELS, CHANNELS)?;
        // Drawn last so that the other parameters are the same with or without the head.
        let ret = if config.retire {
            Some(lin(h, 1)?)
        } else {
            None
        };
        // Zero, not drawn: a network starts as the function of the `route` network it is
        // widened from, and the other parameters are the same with or without it.
        let hint = if config.inputs == Inputs::Plan {
            let zero = Tensor::zeros(2, dtype, device).map_err(model_err)?;
            Some(Var::from_tensor(&zero).map_err(model_err)?)
        } else {
            None
        };
        let l1 = layers.pop();
        let l0 = layers.pop();
        let (Some(l0), Some(l1)) = (l0, l1) else {
            unreachable!("two layers were pushed")
        };
        Ok(Marvin {
            config,
            enc,
            q,
            k,
            v,
            g1,
            g2,
            g3,
            lstm: [l0, l1],
            dec,
            msg,
            cq,
            ck,
            cv,
            ret,
            hint,
            dtype,
            device: device.clone(),
            fused: true,
        })
    }

    /// The same network computing g with candle operations even in f32 (the reference the
    /// fused kernel is tested against).
    pub fn without_fused_kernel(mut self) -> Self {
        self.fused = false;
        self
    }

    /// Element type of the parameters.
    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// Device of the parameters.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Every parameter with its stable name (the safetensors keys).
    pub fn named_vars(&self) -> Vec<(String, &Var)> {
        let mut out: Vec<(String, &Var)> = Vec::new();
        for (name, l) in [
            ("enc", &self.enc),
            ("q", &self.q),
            ("k", &self.k),
            ("v", &self.v),
            ("g1", &self.g1),
            ("g2", &self.g2),
            ("g3", &self.g3),
            ("dec", &self.dec),
            ("msg", &self.msg),
            ("cq", &self.cq),
            ("ck", &self.ck),
            ("cv", &self.cv),
        ] {
            out.push((format!("{name}.w"), &l.w));
            out.push((format!("{name}.b"), &l.b));
        }
        for (i, l) in self.lstm.iter().enumerate() {
            out.push((format!("lstm{i}.wih"), &l.wih));
            out.push((format!("lstm{i}.whh"), &l.whh));
            out.push((format!("lstm{i}.b"), &l.b));
        }
        if let Some(l) = &self.ret {
            out.push(("ret.w".into(), &l.w));
            out.push(("ret.b".into(), &l.b));
        }
        if let Some(w) = &self.hint {
            out.push(("hint.w".into(), w));
        }
        out
    }

    /// Copies every parameter of `other` whose name and shape this network shares (fine-tuning
    /// weights trained without the retire head into a network with one); returns how many.
    ///
    /// An encoder that reads fewer columns goes into one that reads more too (`paper` into
    /// any later one of `home`, `fleet`, `route`: each is the one before plus columns): its rows
    /// are copied around the new columns, whose rows are zero, so the widened network computes
    /// the same function as the one it starts from until training moves it.
    pub fn copy_shared(&self, other: &Marvin) -> Result<usize> {
        let theirs: std::collections::HashMap<String, &Var> =
            other.named_vars().into_iter().collect();
        let mut copied = 0;
        for (name, var) in self.named_vars() {
            let Some(src) = theirs.get(&name) else {
                continue;
            };
            let src = src.as_tensor().to_dtype(self.dtype).map_err(model_err)?;
            if src.dims() == var.dims() {
                var.set(&src).map_err(model_err)?;
                copied += 1;
            } else if name == "enc.w" && other.config.features() < self.config.features() {
                let wide = widen_encoder(&src, other.config.features(), self.config.features());
                var.set(&wide.map_err(model_err)?).map_err(model_err)?;
                copied += 1;
            }
        }
        Ok(copied)
    }

    /// Whether the network has the retire action.
    pub fn has_retire(&self) -> bool {
        self.ret.is_some()
    }

    /// The same function in a network of node width `hidden` (Net2Net-style widening, Chen et
    /// al. 2016): every old parameter keeps its place, the new units get fresh weights seeded by
    /// `seed`, and every weight from a new unit into an old one is zero, so nothing old reads
    /// the new units until training moves those weights. Q's new columns are zero too (K's are
    /// not, so their gradient is not), and Q's old block is scaled by √(hidden / h) because the
    /// attention divides by √width. The gates of the LSTM keep their order i, f, g, o.
    pub fn widened(&self, hidden: usize, seed: u64) -> Result<Marvin> {
        let h = self.config.hidden;
        if hidden < h {
            return Err(Error::Model {
                message: format!("a network of width {h} cannot be narrowed to {hidden}"),
            });
        }
        let mut config = self.config.clone();
        config.hidden = hidden;
        config.seed = seed;
        let wide = Marvin::new(config, self.dtype, &self.device)?;
        let old: std::collections::HashMap<String, &Var> = self.named_vars().into_iter().collect();
        let q_scale = (hidden as f64 / h as f64).sqrt();
        for (name, var) in wide.named_vars() {
            let src = old.get(&name).ok_or_else(|| Error::Model {
                message: format!("widening: the narrow network has no parameter {name}"),
            })?;
            let (ins, outs) = widen_axes(&name);
            let is_q = name.starts_with("q.");
            let values = |t: &Tensor| -> Result<Vec<f64>> {
                t.to_dtype(DType::F64)
                    .and_then(|t| t.flatten_all())
                    .and_then(|t| t.to_vec1::<f64>())
                    .map_err(model_err)
            };
            let mut data = values(var.as_tensor())?;
            let before = values(src.as_tensor())?;
            let dims = var.dims().to_vec();
            let (rows, cols, old_rows, old_cols) = match (dims.as_slice(), src.dims()) {
                ([r, c], [or, oc]) => (*r, *c, *or, *oc),
                ([c], [oc]) => (1, *c, 1, *oc),
                _ => {
                    return Err(Error::Model {
                        message: format!("widening: unexpected shape of {name}"),
                    })
                }
            };
            let map_out: Vec<Option<usize>> = (0..cols).map(|o| outs.old(o, h, hidden)).collect();
            for r in 0..rows {
                // Biases are one row of inputs that always exist.
                let old_r = if dims.len() == 1 {
                    Some(0)
                } else {
                    ins.old(r, h, hidden)
                };
                for (c, old_c) in map_out.iter().enumerate() {
                    let at = r * cols + c;
                    data[at] = match (old_r, old_c) {
                        (Some(or), Some(oc)) if or < old_rows && *oc < old_cols => {
                            let v = before[or * old_cols + oc];
                            if is_q {
                                v * q_scale
                            } else {
                                v
                            }
                        }
                        (_, Some(_)) => 0.0,
                        (_, None) if is_q => 0.0,
                        (_, None) => data[at],
                    };
                }
            }
            let t = Tensor::from_vec(data, dims, &self.device)
                .and_then(|t| t.to_dtype(self.dtype))
                .map_err(model_err)?;
            var.set(&t).map_err(model_err)?;
        }
        Ok(wide)
    }

    /// Width of the logits a forward pass returns for a padded node count `n`.
    pub fn choices(&self, n: usize) -> usize {
        n + usize::from(self.has_retire())
    }

    /// Number of scalar parameters.
    pub fn parameter_count(&self) -> usize {
        self.named_vars().iter().map(|(_, v)| v.elem_count()).sum()
    }

    /// Whether the variant uses the binary adjacency instead of the dense matrix.
    fn binary_adjacency(&self) -> bool {
        matches!(self.config.variant, Variant::Gat | Variant::Gvin)
    }

    /// Pads and stacks the static inputs of several graphs into one batch.
    pub fn batch(&self, graphs: &[&GraphInput]) -> Result<GraphBatch> {
        let b = graphs.len();
        let n = graphs.iter().map(|g| g.n).max().unwrap_or(0);
        if b == 0 || n == 0 {
            return Err(Error::Model {
                message: "a batch needs at least one non-empty graph".into(),
            });
        }
        let binary = self.binary_adjacency();
        let mut weight = vec![0.0f32; b * n * n];
        let mut adj = vec![0.0f32; b * n * n];
        let mut bias = vec![NEG as f32; b * n * n];
        for (k, g) in graphs.iter().enumerate() {
            let m = g.n;
            for i in 0..m {
                for j in 0..m {
                    let dst = k * n * n + i * n + j;
                    let src = i * m + j;
                    weight[dst] = g.weight[src];
                    adj[dst] = if binary { g.binary[src] } else { g.dense[src] };
                    if !binary || g.binary[src] > 0.0 {
                        bias[dst] = 0.0;
                    }
                }
            }
        }
        let mk = |v: Vec<f32>| {
            Tensor::from_vec(v, (b, n, n), &self.device)
                .and_then(|t| t.to_dtype(self.dtype))
                .map_err(model_err)
        };
        let (weight, adj) = (mk(weight)?, mk(adj)?);
        let statics = if self.dtype == DType::F32 && self.fused {
            Some(Tensor::stack(&[&weight, &adj], 1).map_err(model_err)?)
        } else {
            None
        };
        let mut mean = vec![0.0f32; b * n];
        for (k, g) in graphs.iter().enumerate() {
            mean[k * n..k * n + g.n].fill(1.0 / g.n as f32);
        }
        let node_mean = Tensor::from_vec(mean, (b, n, 1), &self.device)
            .and_then(|t| t.to_dtype(self.dtype))
            .map_err(model_err)?;
        Ok(GraphBatch {
            b,
            n,
            sizes: graphs.iter().map(|g| g.n).collect(),
            weight,
            adj,
            pair_bias: mk(bias)?,
            statics,
            node_mean,
        })
    }

    /// The static part of g's first layer, W w₁ + A w₂ + b₁, (B, n, n, 16), computed once per
    /// batch of episodes since neither W nor A changes during one. `None` for f32 networks:
    /// their fused kernel needs only W and A, which the batch holds.
    pub fn prepare(&self, gb: &GraphBatch) -> Result<Option<Tensor>> {
        if gb.statics.is_some() {
            return Ok(None);
        }
        self.static_pairs(&gb.weight, &gb.adj)
            .map(Some)
            .map_err(model_err)
    }

    fn static_pairs(&self, weight: &Tensor, adj: &Tensor) -> candle_core::Result<Tensor> {
        let w1 = self.g1.w.as_tensor();
        let ww = w1.narrow(0, 1, 1)?.flatten_all()?;
        let wa = w1.narrow(0, 2, 1)?.flatten_all()?;
        weight
            .unsqueeze(D::Minus1)?
            .broadcast_mul(&ww)?
            .broadcast_add(&adj.unsqueeze(D::Minus1)?.broadcast_mul(&wa)?)?
            .broadcast_add(self.g1.b.as_tensor())
    }

    /// g over every pair, masked and soft-maxed over j: the fused attention rows, (…, n).
    /// `att` is (…, n), `s1` the static first-layer part (…, n, 16), `bias` (…, n).
    pub fn fuse(&self, att: &Tensor, s1: &Tensor, bias: &Tensor) -> candle_core::Result<Tensor> {
        let wt = self.g1.w.as_tensor().narrow(0, 0, 1)?.flatten_all()?;
        let h1 = att
            .unsqueeze(D::Minus1)?
            .broadcast_mul(&wt)?
            .broadcast_add(s1)?
            .relu()?;
        let h2 = self.g2.fwd(&h1)?.relu()?;
        let e = self.g3.fwd(&h2)?.squeeze(D::Minus1)?;
        softmax_last(&(e + bias)?)
    }

    /// fused · V for all rows. f32: g is the fused kernel of [`pairs`], which never builds a
    /// 16-wide pair tensor. Otherwise (f64 gradient checks) g is a chain of candle operations,
    /// in blocks of rows when `s1` is not given (large graphs), so that no (n, n, 16) tensor is
    /// ever held whole.
    fn aggregate(
        &self,
        gb: &GraphBatch,
        s1: Option<&Tensor>,
        q: Option<&Tensor>,
        k: Option<&Tensor>,
        v: &Tensor,
        packed: Option<&Tensor>,
    ) -> candle_core::Result<Tensor> {
        let scale = 1.0 / (self.config.hidden as f64).sqrt();
        let att_rows = |r0: usize, len: usize| -> candle_core::Result<Tensor> {
            match (q, k) {
                (Some(q), Some(k)) => {
                    let qr = q.narrow(1, r0, len)?;
                    qr.matmul(&k.transpose(1, 2)?.contiguous()?)? * scale
                }
                _ => Tensor::zeros((gb.b, len, gb.n), self.dtype, &self.device),
            }
        };
        if let (Some(st), Some(packed)) = (&gb.statics, packed) {
            let att = att_rows(0, gb.n)?.contiguous()?;
            let e = att.apply_op3(st, packed, pairs::PairMlp)?;
            return softmax_last(&(e + &gb.pair_bias)?)?.matmul(v);
        }
        if let Some(s1) = s1 {
            let att = att_rows(0, gb.n)?;
            let fused = self.fuse(&att, s1, &gb.pair_bias)?;
            return fused.matmul(v);
        }
        let rows = (PAIRS_PER_BLOCK / (gb.n * gb.b).max(1)).max(1);
        let mut parts = Vec::new();
        let mut r0 = 0;
        while r0 < gb.n {
            let len = rows.min(gb.n - r0);
            let att = att_rows(r0, len)?;
            let s1 =
                self.static_pairs(&gb.weight.narrow(1, r0, len)?, &gb.adj.narrow(1, r0, len)?)?;
            let fused = self.fuse(&att, &s1, &gb.pair_bias.narrow(1, r0, len)?)?;
            parts.push(fused.matmul(v)?);
            r0 += len;
        }
        Tensor::cat(&parts, 1)
    }

    /// Aggregated messages U for each graph's acting agent: `msgs` is (B, L, n, C), `own` a
    /// one-hot (B, L) of the acting agent. Returns (B, n, C).
    pub fn receive(&self, msgs: &Tensor, own: &Tensor) -> candle_core::Result<Tensor> {
        let (b, l, n, c) = msgs.dims4()?;
        match self.config.comm {
            Comm::None => Tensor::zeros((b, n, c), self.dtype, &self.device),
            Comm::Mean => msgs.mean(1),
            Comm::Max => msgs.max(1),
            Comm::Att => {
                let mine = msgs.broadcast_mul(&own.reshape((b, l, 1, 1))?)?.sum(1)?; // (B, n, C)
                let key = self.ck.fwd(&mine)?; // (B, n, C)
                let qs = self.cq.fwd(msgs)?; // (B, L, n, C)
                let vs = self.cv.fwd(msgs)?;
                let scale = 1.0 / (c as f64).sqrt();
                let scores = (qs.broadcast_mul(&key.unsqueeze(1)?)?.sum(D::Minus1)? * scale)?; // (B, L, n)
                let alpha = softmax_last(&scores.transpose(1, 2)?.contiguous()?)?; // (B, n, L)
                let vs = vs.permute((0, 2, 1, 3))?; // (B, n, L, C)
                vs.broadcast_mul(&alpha.unsqueeze(D::Minus1)?)?.sum(2)
            }
        }
    }

    /// The broadcast message c = tanh(X W_c + b), (B, n, C).
    pub fn message(&self, enc: &Tensor) -> candle_core::Result<Tensor> {
        self.msg.fwd(enc)?.tanh()
    }

    /// One decision for every graph of the batch.
    ///
    /// `x` holds the observations (B, n, 10), `u` the aggregated messages (B, n, 16),
    /// `choice_bias` 0 for selectable nodes and −1e9 elsewhere (B, [`Self::choices`]`(n)`: the
    /// last column is the retire action when the network has one); `s1` the prepared static
    /// pairs, or `None` for the chunked computation. `iterations` overrides K.
    pub fn forward(
        &self,
        gb: &GraphBatch,
        s1: Option<&Tensor>,
        x: &Tensor,
        u: &Tensor,
        choice_bias: &Tensor,
        iterations: Option<usize>,
    ) -> Result<Forward> {
        self.forward_inner(gb, s1, x, u, choice_bias, iterations)
            .map_err(model_err)
    }

    fn forward_inner(
        &self,
        gb: &GraphBatch,
        s1: Option<&Tensor>,
        x: &Tensor,
        u: &Tensor,
        choice_bias: &Tensor,
        iterations: Option<usize>,
    ) -> candle_core::Result<Forward> {
        let (b, n, hw) = (gb.b, gb.n, self.config.hidden);
        let mut h = self.enc.fwd(&Tensor::cat(&[x, u], D::Minus1)?)?;
        let k_iter = iterations.unwrap_or(self.config.iterations).max(1);
        let use_lstm = self.config.variant == Variant::Marvin;
        let attention = self.config.variant != Variant::Gvin;
        let zeros = Tensor::zeros((b * n, hw), self.dtype, &self.device)?;
        let mut state = [
            (zeros.clone(), zeros.clone()),
            (zeros.clone(), zeros.clone()),
        ];
        let packed = match gb.statics {
            Some(_) => Some(pairs::pack(self)?),
            None => None,
        };
        for _ in 0..k_iter {
            let v = self.v.fwd(&h)?;
            let (q, k) = if attention {
                (Some(self.q.fwd(&h)?), Some(self.k.fwd(&h)?))
            } else {
                (None, None)
            };
            let agg = self.aggregate(gb, s1, q.as_ref(), k.as_ref(), &v, packed.as_ref())?;
            let delta = if use_lstm {
                let mut inp = agg.reshape((b * n, hw))?;
                for (layer, st) in self.lstm.iter().zip(state.iter_mut()) {
                    let gates = inp
                        .matmul(layer.wih.as_tensor())?
                        .add(&st.0.matmul(layer.whh.as_tensor())?)?
                        .broadcast_add(layer.b.as_tensor())?;
                    let i = sigmoid(&gates.narrow(1, 0, hw)?)?;
                    let f = sigmoid(&gates.narrow(1, hw, hw)?)?;
                    let g = gates.narrow(1, 2 * hw, hw)?.tanh()?;
                    let o = sigmoid(&gates.narrow(1, 3 * hw, hw)?)?;
                    let c = ((f * &st.1)? + (i * g)?)?;
                    let hh = (o * c.tanh()?)?;
                    *st = (hh.clone(), c);
                    inp = hh;
                }
                inp.reshape((b, n, hw))?
            } else {
                agg
            };
            h = (h + delta)?;
        }
        let mut logits = self.dec.fwd(&h)?.squeeze(D::Minus1)?;
        if let Some(w) = &self.hint {
            let plan = x.narrow(2, PLAN_NEXT, 2)?;
            let shortcut = (plan
                .broadcast_mul(&w.as_tensor().reshape((1, 1, 2))?)?
                .sum(D::Minus1)?
                * HINT_SCALE)?;
            logits = (logits + shortcut)?;
        }
        if let Some(ret) = &self.ret {
            let pooled = h.broadcast_mul(&gb.node_mean)?.sum(1)?; // (B, h)
            let mut retire = ret.fwd(&pooled)?; // (B, 1)
            if let Some(w) = &self.hint {
                // A plan that has no target for the agent sends it home: "plan_next" weighs
                // on the retire logit then.
                let none = (x.narrow(2, PLAN_NEXT, 1)?.sum(1)?.neg()? + 1.0)?; // (B, 1)
                let w0 = (w.as_tensor().narrow(0, 0, 1)? * HINT_SCALE)?;
                retire = (retire + none.broadcast_mul(&w0)?)?;
            }
            logits = Tensor::cat(&[&logits, &retire], 1)?;
        }
        let logits = (logits + choice_bias)?;
        Ok(Forward { enc: h, logits })
    }
}

/// How one axis of a parameter grows when the node width does ([`Marvin::widened`]).
#[derive(Debug, Clone, Copy)]
enum Axis {
    /// Not a node-width axis (observation columns, channels, g's units, one output).
    Fixed,
    /// The node width: index i stays i.
    Node,
    /// Four gate blocks of the node width: b·h + c becomes b·hidden + c.
    Gates,
}

impl Axis {
    /// The old index of new index `i`, or `None` for a new unit.
    fn old(self, i: usize, h: usize, hidden: usize) -> Option<usize> {
        match self {
            Axis::Fixed => Some(i),
            Axis::Node => (i < h).then_some(i),
            Axis::Gates => (i % hidden < h).then_some(i / hidden * h + i % hidden),
        }
    }
}

/// The (input, output) axes of a parameter, by its safetensors name; a bias has the output's.
fn widen_axes(name: &str) -> (Axis, Axis) {
    let layer = name.split('.').next().unwrap_or(name);
    match layer {
        "enc" => (Axis::Fixed, Axis::Node),
        "q" | "k" | "v" => (Axis::Node, Axis::Node),
        "lstm0" | "lstm1" => (Axis::Node, Axis::Gates),
        "dec" | "msg" | "ret" => (Axis::Node, Axis::Fixed),
        _ => (Axis::Fixed, Axis::Fixed),
    }
}

/// An encoder weight that reads `from` columns (from + C, H) as one that reads `to` (to + C,
/// H): zero rows for the new columns, which come after the old ones and before the channels.
fn widen_encoder(w: &Tensor, from: usize, to: usize) -> candle_core::Result<Tensor> {
    let (_, h) = w.dims2()?;
    let zero = Tensor::zeros((to - from, h), w.dtype(), w.device())?;
    Tensor::cat(
        &[&w.narrow(0, 0, from)?, &zero, &w.narrow(0, from, CHANNELS)?],
        0,
    )
}

/// Builds the −1e9 / 0 choice bias from a (B × width) flag list (width = n, or n + 1 with the
/// retire column last).
pub fn choice_bias(
    valid: &[bool],
    b: usize,
    n: usize,
    dtype: DType,
    dev: &Device,
) -> Result<Tensor> {
    let v: Vec<f32> = valid
        .iter()
        .map(|&ok| if ok { 0.0 } else { NEG as f32 })
        .collect();
    Tensor::from_vec(v, (b, n), dev)
        .and_then(|t| t.to_dtype(dtype))
        .map_err(model_err)
}
