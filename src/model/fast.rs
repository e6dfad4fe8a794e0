//! A hand-written f32 inference path for one graph, with the trained weights of a [`Marvin`].
//!
//! candle spends a few microseconds per operation whatever its size, and one decision is about
//! 150 operations: at n = 25 that overhead alone is several times the whole arithmetic. Here
//! the pairwise step runs row by row (g evaluated on the fly from W, A and Q·K, so memory stays
//! O(n·16) beyond the n × n inputs), rows in parallel with rayon. The math is the same as
//! [`Marvin::forward`]; a test holds the two to 1e-4.

use super::{Comm, Marvin, Variant, CHANNELS, G_HIDDEN, HIDDEN};
use crate::env::NODE_FEATURES;
use crate::error::Result;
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

    /// y = x W + b for one row.
    #[inline]
    fn row(&self, x: &[f32], y: &mut [f32]) {
        y.copy_from_slice(&self.b);
        for (k, &xk) in x.iter().enumerate().take(self.i) {
            let w = &self.w[k * self.o..(k + 1) * self.o];
            for (yo, &wo) in y.iter_mut().zip(w) {
                *yo += xk * wo;
            }
        }
    }

    /// Row-wise over a (rows, in) matrix.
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
    enc: FLin,
    q: FLin,
    k: FLin,
    v: FLin,
    g1: FLin,
    g2: FLin,
    g3: FLin,
    lstm: [(FLin, FLin); 2],
    dec: FLin,
    msg: FLin,
    cq: FLin,
    ck: FLin,
    cv: FLin,
}

/// Static per-graph inputs: W / max W, A (or binary adjacency), and the allowed pairs.
#[derive(Debug, Clone)]
pub struct FastGraph {
    n: usize,
    weight: Vec<f32>,
    adj: Vec<f32>,
    allowed: Vec<bool>,
}

fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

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
            enc: mk(&m.enc)?,
            q: mk(&m.q)?,
            k: mk(&m.k)?,
            v: mk(&m.v)?,
            g1: mk(&m.g1)?,
            g2: mk(&m.g2)?,
            g3: mk(&m.g3)?,
            lstm: [lstm_layer(&m.lstm[0])?, lstm_layer(&m.lstm[1])?],
            dec: mk(&m.dec)?,
            msg: mk(&m.msg)?,
            cq: mk(&m.cq)?,
            ck: mk(&m.ck)?,
            cv: mk(&m.cv)?,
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
            allowed: if binary {
                input.binary.iter().map(|&b| b > 0.0).collect()
            } else {
                vec![true; input.n * input.n]
            },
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
    pub fn forward(
        &self,
        g: &FastGraph,
        x: &[f32],
        u: &[f32],
        valid: &[bool],
        iterations: Option<usize>,
    ) -> (Vec<f32>, Vec<f32>) {
        let n = g.n;
        let h_ = HIDDEN;
        let mut inp = vec![0.0f32; n * (NODE_FEATURES + CHANNELS)];
        for v in 0..n {
            let row =
                &mut inp[v * (NODE_FEATURES + CHANNELS)..(v + 1) * (NODE_FEATURES + CHANNELS)];
            row[..NODE_FEATURES].copy_from_slice(&x[v * NODE_FEATURES..(v + 1) * NODE_FEATURES]);
            row[NODE_FEATURES..].copy_from_slice(&u[v * CHANNELS..(v + 1) * CHANNELS]);
        }
        let mut h = self.enc.rows(&inp, n);
        let mut st = [
            (vec![0.0f32; n * h_], vec![0.0f32; n * h_]),
            (vec![0.0f32; n * h_], vec![0.0f32; n * h_]),
        ];
        let attention = self.variant != Variant::Gvin;
        let scale = 1.0 / (h_ as f32).sqrt();
        let w1t: Vec<f32> = self.g1.w[0..G_HIDDEN].to_vec();
        let w1w: Vec<f32> = self.g1.w[G_HIDDEN..2 * G_HIDDEN].to_vec();
        let w1a: Vec<f32> = self.g1.w[2 * G_HIDDEN..3 * G_HIDDEN].to_vec();
        for _ in 0..iterations.unwrap_or(self.iterations).max(1) {
            let q = self.q.rows(&h, n);
            let k = self.k.rows(&h, n);
            let v = self.v.rows(&h, n);
            let mut agg = vec![0.0f32; n * h_];
            let block = 8usize;
            agg.par_chunks_mut(h_ * block)
                .enumerate()
                .for_each(|(bi, out)| {
                    let mut e = vec![0.0f32; n];
                    let mut h1 = [0.0f32; G_HIDDEN];
                    let mut h2 = [0.0f32; G_HIDDEN];
                    for (r, orow) in out.chunks_mut(h_).enumerate() {
                        let i = bi * block + r;
                        let qi = &q[i * h_..(i + 1) * h_];
                        let mut mx = f32::NEG_INFINITY;
                        for j in 0..n {
                            if !g.allowed[i * n + j] {
                                e[j] = f32::NEG_INFINITY;
                                continue;
                            }
                            let att = if attention {
                                qi.iter()
                                    .zip(&k[j * h_..(j + 1) * h_])
                                    .map(|(a, b)| a * b)
                                    .sum::<f32>()
                                    * scale
                            } else {
                                0.0
                            };
                            let w = g.weight[i * n + j];
                            let a = g.adj[i * n + j];
                            for c in 0..G_HIDDEN {
                                h1[c] = (att * w1t[c] + w * w1w[c] + a * w1a[c] + self.g1.b[c])
                                    .max(0.0);
                            }
                            h2.copy_from_slice(&self.g2.b);
                            for (c, &x1) in h1.iter().enumerate() {
                                if x1 == 0.0 {
                                    continue;
                                }
                                let wr = &self.g2.w[c * G_HIDDEN..(c + 1) * G_HIDDEN];
                                for (o, &wv) in h2.iter_mut().zip(wr) {
                                    *o += x1 * wv;
                                }
                            }
                            let mut s = self.g3.b[0];
                            for (&h, &w) in h2.iter().zip(&self.g3.w[..G_HIDDEN]) {
                                s += h.max(0.0) * w;
                            }
                            e[j] = s;
                            mx = mx.max(s);
                        }
                        let mut tot = 0.0f32;
                        for ej in e.iter_mut() {
                            *ej = if ej.is_finite() {
                                (*ej - mx).exp()
                            } else {
                                0.0
                            };
                            tot += *ej;
                        }
                        orow.iter_mut().for_each(|x| *x = 0.0);
                        for j in 0..n {
                            let p = e[j] / tot;
                            if p == 0.0 {
                                continue;
                            }
                            for (o, &vv) in orow.iter_mut().zip(&v[j * h_..(j + 1) * h_]) {
                                *o += p * vv;
                            }
                        }
                    }
                });
            if self.variant == Variant::Marvin {
                let mut inp = agg;
                for (layer, (hs, cs)) in self.lstm.iter().zip(st.iter_mut()) {
                    let gi = layer.0.rows(&inp, n);
                    let gh = layer.1.rows(hs, n);
                    for node in 0..n {
                        let gi = &gi[node * 4 * h_..(node + 1) * 4 * h_];
                        let gh = &gh[node * 4 * h_..(node + 1) * 4 * h_];
                        for c in 0..h_ {
                            let ig = sigmoid(gi[c] + gh[c]);
                            let fg = sigmoid(gi[h_ + c] + gh[h_ + c]);
                            let gg = (gi[2 * h_ + c] + gh[2 * h_ + c]).tanh();
                            let og = sigmoid(gi[3 * h_ + c] + gh[3 * h_ + c]);
                            let cc = fg * cs[node * h_ + c] + ig * gg;
                            cs[node * h_ + c] = cc;
                            hs[node * h_ + c] = og * cc.tanh();
                        }
                    }
                    inp = hs.clone();
                }
                for (a, b) in h.iter_mut().zip(&inp) {
                    *a += b;
                }
            } else {
                for (a, b) in h.iter_mut().zip(&agg) {
                    *a += b;
                }
            }
        }
        let mut logits = self.dec.rows(&h, n);
        for (l, &ok) in logits.iter_mut().zip(valid) {
            if !ok {
                *l = -1e9;
            }
        }
        (logits, h)
    }

    /// The broadcast message tanh(X W_c + b), n × C.
    pub fn message(&self, enc: &[f32], n: usize) -> Vec<f32> {
        let mut m = self.msg.rows(enc, n);
        m.iter_mut().for_each(|x| *x = x.tanh());
        m
    }
}
