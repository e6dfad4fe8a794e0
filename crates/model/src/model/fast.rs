//! A hand-written f32 inference path for one graph, with the trained weights of a [`Marvin`].
//!
//! candle spends a few microseconds per operation whatever its size, and one decision is about
//! 150 operations: at n = 25 that overhead alone is several times the whole arithmetic. Here
//! the pairwise step runs row by row (g evaluated on the fly from W, A and Q·K, so memory stays
//! O(n·h) beyond the n × n inputs), rows in parallel with rayon. The math is the same as
//! [`Marvin::forward`]; a test holds the two to 1e-4.
//! Each node width of [`super::WIDTHS`] has its own monomorphised body (`forward_body`), so the
//! LSTM gates and accumulators are fixed-size arrays.

use super::pairs::{self, fast_sigmoid, fast_tanh, PairParams, RowBuf};
use super::{Comm, Marvin, Variant, CHANNELS};
use marvin_base::error::Result;
use marvin_core::env::PLAN_NEXT;
use rayon::prelude::*;

/// Dense weights of one linear layer, row-major (in, out).
#[derive(Debug, Clone)]
struct FLin {
    w: Vec<f32>,
    b: Vec<f32>,
    i: usize,
    o: usize,
}

impl FLin {
    fn from(l: &super::Lin) -> Result<Self> {
        let dims = l.w.dims();
        let w =
            l.w.as_tensor()
                .to_dtype(candle_core::DType::F32)
                .and_then(|t| t.flatten_all())
                .and_then(|t| t.to_vec1())
                .map_err(super::model_err)?;
        let b =
            l.b.as_tensor()
                .to_dtype(candle_core::DType::F32)
                .and_then(|t| t.flatten_all())
                .and_then(|t| t.to_vec1())
                .map_err(super::model_err)?;
        Ok(FLin {
            w,
            b,
            i: dims[0],
            o: dims[1],
        })
    }

    /// acc += x W for an output width known at compile time: the accumulator lives in vector
    /// registers for the whole row instead of being reloaded for every input.
    #[inline(always)]
    fn row_acc<const O: usize>(&self, x: &[f32], acc: &mut [f32; O]) {
        for (k, &xk) in x.iter().enumerate().take(self.i) {
            let w = &self.w[k * O..(k + 1) * O];
            for (a, &wo) in acc.iter_mut().zip(w) {
                *a += xk * wo;
            }
        }
    }

    #[inline(always)]
    fn row_fixed<const O: usize>(&self, x: &[f32], y: &mut [f32]) {
        let mut acc = [0.0f32; O];
        acc.copy_from_slice(&self.b[..O]);
        self.row_acc(x, &mut acc);
        y[..O].copy_from_slice(&acc);
    }

    /// y = x W + b for one row.
    #[inline(always)]
    fn row(&self, x: &[f32], y: &mut [f32]) {
        match self.o {
            16 => self.row_fixed::<16>(x, y),
            32 => self.row_fixed::<32>(x, y),
            64 => self.row_fixed::<64>(x, y),
            1 => self.row_fixed::<1>(x, y),
            _ => {
                y.copy_from_slice(&self.b);
                for (k, &xk) in x.iter().enumerate().take(self.i) {
                    let w = &self.w[k * self.o..(k + 1) * self.o];
                    for (yo, &wo) in y.iter_mut().zip(w) {
                        *yo += xk * wo;
                    }
                }
            }
        }
    }

    /// Row-wise over a (rows, in) matrix.
    #[inline(always)]
    fn rows(&self, x: &[f32], rows: usize) -> Vec<f32> {
        let mut y = vec![0.0f32; rows * self.o];
        for r in 0..rows {
            self.row(
                &x[r * self.i..(r + 1) * self.i],
                &mut y[r * self.o..(r + 1) * self.o],
            );
        }
        y
    }
}

/// The network's weights as plain arrays, for fast single-graph inference.
#[derive(Debug, Clone)]
pub struct FastModel {
    variant: Variant,
    comm: Comm,
    iterations: usize,
    /// Observation columns per node.
    features: usize,
    /// Node width h.
    hidden: usize,
    enc: FLin,
    q: FLin,
    k: FLin,
    v: FLin,
    pair: PairParams,
    lstm: [(FLin, FLin); 2],
    dec: FLin,
    msg: FLin,
    cq: FLin,
    ck: FLin,
    cv: FLin,
    ret: Option<FLin>,
    /// Weights of the two `plan` columns on the logits (`Marvin::hint`).
    hint: Option<[f32; 2]>,
}

/// Static per-graph inputs: W / max W, A (or binary adjacency), and which pairs attend.
#[derive(Debug, Clone)]
pub struct FastGraph {
    n: usize,
    weight: Vec<f32>,
    adj: Vec<f32>,
    /// Neighbours (self included) of each node for the binary-adjacency variants; `None`: all.
    nbrs: Option<Vec<Vec<u32>>>,
}

/// Below this many nodes one decision runs on the calling thread: rayon's hand-off would cost
/// more than the rows it spreads.
const PARALLEL_FROM: usize = 160;

impl FastModel {
    /// Copies the weights out of a network.
    pub fn new(m: &Marvin) -> Result<Self> {
        let mk = |l: &super::Lin| FLin::from(l);
        let lstm_layer = |l: &super::LstmLayer| -> Result<(FLin, FLin)> {
            let a = FLin::from(&super::Lin {
                w: l.wih.clone(),
                b: l.b.clone(),
            })?;
            let mut c = FLin::from(&super::Lin {
                w: l.whh.clone(),
                b: l.b.clone(),
            })?;
            c.b.iter_mut().for_each(|x| *x = 0.0);
            Ok((a, c))
        };
        Ok(FastModel {
            variant: m.config.variant,
            comm: m.config.comm,
            iterations: m.config.iterations,
            features: m.config.features(),
            hidden: m.config.hidden,
            enc: mk(&m.enc)?,
            q: mk(&m.q)?,
            k: mk(&m.k)?,
            v: mk(&m.v)?,
            pair: pairs::params(m).map_err(super::model_err)?,
            lstm: [lstm_layer(&m.lstm[0])?, lstm_layer(&m.lstm[1])?],
            dec: mk(&m.dec)?,
            msg: mk(&m.msg)?,
            cq: mk(&m.cq)?,
            ck: mk(&m.ck)?,
            cv: mk(&m.cv)?,
            ret: m.ret.as_ref().map(mk).transpose()?,
            hint: m
                .hint
                .as_ref()
                .map(|w| -> Result<[f32; 2]> {
                    let v = w
                        .as_tensor()
                        .to_dtype(candle_core::DType::F32)
                        .and_then(|t| t.to_vec1::<f32>())
                        .map_err(super::model_err)?;
                    let scale = super::HINT_SCALE as f32;
                    Ok([v[0] * scale, v[1] * scale])
                })
                .transpose()?,
        })
    }

    /// The static inputs of one graph.
    pub fn graph(&self, input: &super::GraphInput) -> FastGraph {
        let binary = matches!(self.variant, Variant::Gat | Variant::Gvin);
        FastGraph {
            n: input.n,
            weight: input.weight.clone(),
            adj: if binary {
                input.binary.clone()
            } else {
                input.dense.clone()
            },
            nbrs: binary.then(|| {
                (0..input.n)
                    .map(|i| {
                        (0..input.n as u32)
                            .filter(|&j| input.binary[i * input.n + j as usize] > 0.0)
                            .collect()
                    })
                    .collect()
            }),
        }
    }

    /// Aggregated messages for agent `own`: `msgs[a]` is agent a's latest message (n × C).
    pub fn receive(&self, msgs: &[Vec<f32>], own: usize, n: usize) -> Vec<f32> {
        let c = CHANNELS;
        let mut u = vec![0.0f32; n * c];
        let l = msgs.len();
        match self.comm {
            Comm::None => {}
            Comm::Mean => {
                for m in msgs {
                    for (x, y) in u.iter_mut().zip(m) {
                        *x += y / l as f32;
                    }
                }
            }
            Comm::Max => {
                u.copy_from_slice(&msgs[0]);
                for m in &msgs[1..] {
                    for (x, &y) in u.iter_mut().zip(m) {
                        *x = x.max(y);
                    }
                }
            }
            Comm::Att => {
                let scale = 1.0 / (c as f32).sqrt();
                let mut key = vec![0.0f32; c];
                let mut q = vec![0.0f32; c];
                let mut vals = vec![0.0f32; l * c];
                let mut s = vec![0.0f32; l];
                for v in 0..n {
                    self.ck.row(&msgs[own][v * c..(v + 1) * c], &mut key);
                    for (a, m) in msgs.iter().enumerate() {
                        let row = &m[v * c..(v + 1) * c];
                        self.cq.row(row, &mut q);
                        s[a] = q.iter().zip(&key).map(|(x, y)| x * y).sum::<f32>() * scale;
                        self.cv.row(row, &mut vals[a * c..(a + 1) * c]);
                    }
                    let mx = s.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                    let mut tot = 0.0;
                    for x in s.iter_mut() {
                        *x = (*x - mx).exp();
                        tot += *x;
                    }
                    let out = &mut u[v * c..(v + 1) * c];
                    for a in 0..l {
                        let w = s[a] / tot;
                        for (o, &x) in out.iter_mut().zip(&vals[a * c..(a + 1) * c]) {
                            *o += w * x;
                        }
                    }
                }
            }
        }
        u
    }

    /// One decision: masked logits (−1e9 where `valid` is false) and the final encodings X^(K).
    /// With a retire head the logits (and `valid`) have n + 1 entries, the retire action last.
    pub fn forward(
        &self,
        g: &FastGraph,
        x: &[f32],
        u: &[f32],
        valid: &[bool],
        iterations: Option<usize>,
    ) -> (Vec<f32>, Vec<f32>) {
        #[cfg(target_arch = "x86_64")]
        if pairs::has_fma() {
            // SAFETY: the CPU was just checked to support AVX2 and FMA.
            return unsafe { self.forward_fma(g, x, u, valid, iterations) };
        }
        self.forward_impl(g, x, u, valid, iterations)
    }

    /// [`Self::forward`] compiled with AVX2 + FMA, so that the small dense layers and the LSTM
    /// vectorise too.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    fn forward_fma(
        &self,
        g: &FastGraph,
        x: &[f32],
        u: &[f32],
        valid: &[bool],
        iterations: Option<usize>,
    ) -> (Vec<f32>, Vec<f32>) {
        self.forward_impl(g, x, u, valid, iterations)
    }

    /// [`Self::forward_body`] for this network's node width (one of [`super::WIDTHS`]): the LSTM
    /// gates and the pooled mean are fixed-size arrays, so that they stay in registers.
    #[inline(always)]
    fn forward_impl(
        &self,
        g: &FastGraph,
        x: &[f32],
        u: &[f32],
        valid: &[bool],
        iterations: Option<usize>,
    ) -> (Vec<f32>, Vec<f32>) {
        match self.hidden {
            16 => self.forward_body::<16, 64>(g, x, u, valid, iterations),
            32 => self.forward_body::<32, 128>(g, x, u, valid, iterations),
            64 => self.forward_body::<64, 256>(g, x, u, valid, iterations),
            h => unreachable!("node width {h} is refused when the network is built"),
        }
    }

    /// One decision with node width `H` and LSTM gate width `G` = 4 `H`: encode the inputs,
    /// run the message-passing iterations (attention, then the LSTM for Marvin, each added to
    /// the encodings), then read the logits out. The phases are `#[inline(always)]` so that
    /// they compile inside [`Self::forward_fma`]'s AVX2 + FMA context, as one body did.
    #[inline(always)]
    fn forward_body<const H: usize, const G: usize>(
        &self,
        g: &FastGraph,
        x: &[f32],
        u: &[f32],
        valid: &[bool],
        iterations: Option<usize>,
    ) -> (Vec<f32>, Vec<f32>) {
        let n = g.n;
        let h_ = H;
        let mut h = self.encode(x, u, n);
        let mut st = [
            (vec![0.0f32; n * h_], vec![0.0f32; n * h_]),
            (vec![0.0f32; n * h_], vec![0.0f32; n * h_]),
        ];
        let attention = self.variant != Variant::Gvin;
        let scale = 1.0 / (h_ as f32).sqrt();
        for _ in 0..iterations.unwrap_or(self.iterations).max(1) {
            let agg = self.aggregate::<H>(g, &h, attention, scale);
            if self.variant == Variant::Marvin {
                let inp = self.lstm_step::<H, G>(agg, &mut st, n);
                for (a, b) in h.iter_mut().zip(&inp) {
                    *a += b;
                }
            } else {
                for (a, b) in h.iter_mut().zip(&agg) {
                    *a += b;
                }
            }
        }
        let logits = self.read_out::<H>(&h, x, valid, n);
        (logits, h)
    }

    /// The first encodings X^(0): each node's features `x` and channels `u` side by side,
    /// through the encoder layer.
    #[inline(always)]
    fn encode(&self, x: &[f32], u: &[f32], n: usize) -> Vec<f32> {
        let f = self.features;
        let mut inp = vec![0.0f32; n * (f + CHANNELS)];
        for v in 0..n {
            let row = &mut inp[v * (f + CHANNELS)..(v + 1) * (f + CHANNELS)];
            row[..f].copy_from_slice(&x[v * f..(v + 1) * f]);
            row[f..].copy_from_slice(&u[v * CHANNELS..(v + 1) * CHANNELS]);
        }
        self.enc.rows(&inp, n)
    }

    /// One iteration's aggregated messages, n × `H`: every node attends over its neighbours'
    /// values (weighted by the pair scores; dot-product attention unless `attention` is off, as
    /// for GVIN). Rows run in parallel blocks from [`PARALLEL_FROM`] nodes on.
    #[inline(always)]
    fn aggregate<const H: usize>(
        &self,
        g: &FastGraph,
        h: &[f32],
        attention: bool,
        scale: f32,
    ) -> Vec<f32> {
        let n = g.n;
        let h_ = H;
        let q = self.q.rows(h, n);
        let k = self.k.rows(h, n);
        let v = self.v.rows(h, n);
        let mut agg = vec![0.0f32; n * h_];
        let mut kt = vec![0.0f32; h_ * n];
        for j in 0..n {
            for c in 0..h_ {
                kt[c * n + j] = k[j * h_ + c];
            }
        }
        let row = |i: usize, orow: &mut [f32], buf: &mut RowBuf| {
            let r = pairs::Row {
                q: &q[i * h_..(i + 1) * h_],
                kt: attention.then_some(&kt[..]),
                v: &v,
                w: &g.weight[i * n..(i + 1) * n],
                a: &g.adj[i * n..(i + 1) * n],
                cols: g.nbrs.as_ref().map(|nb| &nb[i][..]),
                scale,
            };
            pairs::attend_row(&self.pair, &r, buf, orow);
        };
        if n < PARALLEL_FROM {
            let mut buf = RowBuf::default();
            for (i, orow) in agg.chunks_mut(h_).enumerate() {
                row(i, orow, &mut buf);
            }
        } else {
            let block = (16384 / n).clamp(1, 64);
            agg.par_chunks_mut(h_ * block).enumerate().for_each_init(
                RowBuf::default,
                |buf, (bi, out)| {
                    for (r, orow) in out.chunks_mut(h_).enumerate() {
                        row(bi * block + r, orow, buf);
                    }
                },
            );
        }
        agg
    }

    /// Marvin's two stacked LSTM layers over the aggregated messages `agg`, updating the
    /// hidden and cell states `st` in place; returns the top layer's hidden state.
    #[inline(always)]
    fn lstm_step<const H: usize, const G: usize>(
        &self,
        agg: Vec<f32>,
        st: &mut [(Vec<f32>, Vec<f32>); 2],
        n: usize,
    ) -> Vec<f32> {
        let h_ = H;
        let mut inp = agg;
        for (layer, (hs, cs)) in self.lstm.iter().zip(st.iter_mut()) {
            for node in 0..n {
                // Gates = b + x W_ih + h W_hh in one register-resident accumulator.
                let mut z = [0.0f32; G];
                z.copy_from_slice(&layer.0.b);
                layer.0.row_acc(&inp[node * h_..(node + 1) * h_], &mut z);
                layer.1.row_acc(&hs[node * h_..(node + 1) * h_], &mut z);
                let cs = &mut cs[node * h_..(node + 1) * h_];
                let hs = &mut hs[node * h_..(node + 1) * h_];
                for c in 0..H {
                    let ig = fast_sigmoid(z[c]);
                    let fg = fast_sigmoid(z[H + c]);
                    let gg = fast_tanh(z[2 * H + c]);
                    let og = fast_sigmoid(z[3 * H + c]);
                    let cc = fg * cs[c] + ig * gg;
                    cs[c] = cc;
                    hs[c] = og * fast_tanh(cc);
                }
            }
            inp = hs.clone();
        }
        inp
    }

    /// The masked logits from the final encodings `h`: the decoder, the plan hint, the retire
    /// action (last) where the network has one, and −1e9 wherever `valid` is false.
    #[inline(always)]
    fn read_out<const H: usize>(&self, h: &[f32], x: &[f32], valid: &[bool], n: usize) -> Vec<f32> {
        let f = self.features;
        let mut logits = self.dec.rows(h, n);
        if let Some(w) = self.hint {
            for (l, row) in logits.iter_mut().zip(x.chunks_exact(f)) {
                *l += w[0] * row[PLAN_NEXT] + w[1] * row[PLAN_NEXT + 1];
            }
        }
        if let Some(ret) = &self.ret {
            logits.push(self.retire_logit::<H>(ret, h, x, n));
        }
        for (l, &ok) in logits.iter_mut().zip(valid) {
            if !ok {
                *l = -1e9;
            }
        }
        logits
    }

    /// The retire action's logit: the retire head on the mean encoding, plus the hint's share
    /// for the plan sending no vehicle anywhere.
    #[inline(always)]
    fn retire_logit<const H: usize>(&self, ret: &FLin, h: &[f32], x: &[f32], n: usize) -> f32 {
        let f = self.features;
        let h_ = H;
        let mut mean = [0.0f32; H];
        for row in h.chunks_exact(h_) {
            for (m, &x) in mean.iter_mut().zip(row) {
                *m += x;
            }
        }
        mean.iter_mut().for_each(|m| *m /= n.max(1) as f32);
        let mut r = [0.0f32];
        ret.row(&mean, &mut r);
        if let Some(w) = self.hint {
            let planned: f32 = x.chunks_exact(f).map(|row| row[PLAN_NEXT]).sum();
            r[0] += w[0] * (1.0 - planned);
        }
        r[0]
    }

    /// The broadcast message tanh(X W_c + b), n × C.
    pub fn message(&self, enc: &[f32], n: usize) -> Vec<f32> {
        let mut m = self.msg.rows(enc, n);
        m.iter_mut().for_each(|x| *x = fast_tanh(*x));
        m
    }
}
