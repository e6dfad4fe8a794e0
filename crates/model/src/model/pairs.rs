//! The pairwise MLP g (3 → 16 → 16 → 1, ReLU) as one fused kernel, shared by the hand-written
//! inference path and by training, where it is a candle custom op with a hand-written backward.
//!
//! Why: g runs on every (i, j) pair of every graph, K times per decision. As a chain of candle
//! operations it materialises several (B, n, n, 16) tensors per iteration and keeps them all
//! for the backward pass; fused, it reads three numbers per pair, writes one, keeps nothing and
//! recomputes the hidden layers in the backward pass. The 16-wide hidden layers are fixed-size
//! arrays so that the compiler keeps them in vector registers; on x86-64 with AVX2 + FMA (checked
//! at run time) the same code is compiled a second time with those instructions.

// The kernels index several arrays by the same hidden unit; iterator chains would hide that.
#![allow(clippy::needless_range_loop)]

use super::{Marvin, G_HIDDEN};
use candle_core::{CpuStorage, CustomOp3, DType, Layout, Shape, Storage, Tensor};
use rayon::prelude::*;

const H: usize = G_HIDDEN;
/// Length of the packed parameter vector: g1 rows for att, W, A (3 × 16), b1, W2 (16 × 16), b2,
/// w3, b3.
pub const PACKED_LEN: usize = 4 * H + H * H + H + H + 1;

/// g's parameters as fixed-size arrays.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct PairParams {
    t: [f32; H],
    w: [f32; H],
    a: [f32; H],
    b1: [f32; H],
    w2: [[f32; H]; H],
    b2: [f32; H],
    w3: [f32; H],
    b3: f32,
}

fn arr(s: &[f32]) -> [f32; H] {
    let mut out = [0.0; H];
    out.copy_from_slice(&s[..H]);
    out
}

impl PairParams {
    /// All zeros (a gradient accumulator).
    pub(crate) fn zero() -> Self {
        PairParams {
            t: [0.0; H],
            w: [0.0; H],
            a: [0.0; H],
            b1: [0.0; H],
            w2: [[0.0; H]; H],
            b2: [0.0; H],
            w3: [0.0; H],
            b3: 0.0,
        }
    }

    /// Unpacks the [`PACKED_LEN`] vector built by [`pack`].
    pub(crate) fn from_packed(p: &[f32]) -> Self {
        let mut w2 = [[0.0; H]; H];
        for c in 0..H {
            for o in 0..H {
                w2[c][o] = p[4 * H + c * H + o];
            }
        }
        let r = 4 * H + H * H;
        PairParams {
            t: arr(&p[0..]),
            w: arr(&p[H..]),
            a: arr(&p[2 * H..]),
            b1: arr(&p[3 * H..]),
            w2,
            b2: arr(&p[r..]),
            w3: arr(&p[r + H..]),
            b3: p[r + 2 * H],
        }
    }

    /// The packed vector (the layout of [`pack`]).
    pub(crate) fn to_packed(&self) -> Vec<f32> {
        let mut p = Vec::with_capacity(PACKED_LEN);
        p.extend_from_slice(&self.t);
        p.extend_from_slice(&self.w);
        p.extend_from_slice(&self.a);
        p.extend_from_slice(&self.b1);
        for row in &self.w2 {
            p.extend_from_slice(row);
        }
        p.extend_from_slice(&self.b2);
        p.extend_from_slice(&self.w3);
        p.push(self.b3);
        p
    }

    fn add(&mut self, o: &Self) {
        let add = |x: &mut [f32; H], y: &[f32; H]| x.iter_mut().zip(y).for_each(|(a, b)| *a += b);
        add(&mut self.t, &o.t);
        add(&mut self.w, &o.w);
        add(&mut self.a, &o.a);
        add(&mut self.b1, &o.b1);
        for (x, y) in self.w2.iter_mut().zip(&o.w2) {
            add(x, y);
        }
        add(&mut self.b2, &o.b2);
        add(&mut self.w3, &o.w3);
        self.b3 += o.b3;
    }
}

/// g's parameters of a network as one (PACKED_LEN,) tensor, differentiable with respect to them.
pub(crate) fn pack(m: &Marvin) -> candle_core::Result<Tensor> {
    Tensor::cat(
        &[
            m.g1.w.as_tensor().flatten_all()?,
            m.g1.b.as_tensor().flatten_all()?,
            m.g2.w.as_tensor().flatten_all()?,
            m.g2.b.as_tensor().flatten_all()?,
            m.g3.w.as_tensor().flatten_all()?,
            m.g3.b.as_tensor().flatten_all()?,
        ],
        0,
    )
}

/// g's parameters of a network, read out once for inference.
pub(crate) fn params(m: &Marvin) -> candle_core::Result<PairParams> {
    let v: Vec<f32> = pack(m)?.to_dtype(DType::F32)?.to_vec1()?;
    Ok(PairParams::from_packed(&v))
}

#[inline(always)]
fn madd<const FMA: bool>(a: f32, b: f32, c: f32) -> f32 {
    if FMA {
        a.mul_add(b, c)
    } else {
        a * b + c
    }
}

/// Pairs computed together: one vector register of f32 lanes (AVX2). The loops below run over
/// lanes innermost with the weights as broadcast scalars, so that each line is one vector FMA
/// and nothing needs a horizontal sum.
const L: usize = 8;
type Lanes = [f32; L];

/// Loads up to L values of a row starting at `j0` (the tail padded with zeros).
#[inline(always)]
fn load(x: &[f32], j0: usize) -> Lanes {
    let mut out = [0.0; L];
    let m = (x.len() - j0).min(L);
    out[..m].copy_from_slice(&x[j0..j0 + m]);
    out
}

/// z1 (first-layer pre-activations) of L pairs.
#[inline(always)]
fn layer1<const FMA: bool>(p: &PairParams, att: &Lanes, w: &Lanes, a: &Lanes) -> [Lanes; H] {
    let mut z1 = [[0.0f32; L]; H];
    for c in 0..H {
        for l in 0..L {
            z1[c][l] = madd::<FMA>(
                att[l],
                p.t[c],
                madd::<FMA>(w[l], p.w[c], madd::<FMA>(a[l], p.a[c], p.b1[c])),
            );
        }
    }
    z1
}

/// z2 (second-layer pre-activations) of L pairs from z1.
#[inline(always)]
fn layer2<const FMA: bool>(p: &PairParams, z1: &[Lanes; H]) -> [Lanes; H] {
    let mut z2 = [[0.0f32; L]; H];
    for o in 0..H {
        z2[o] = [p.b2[o]; L];
    }
    for c in 0..H {
        let mut h = z1[c];
        for x in h.iter_mut() {
            *x = x.max(0.0);
        }
        for o in 0..H {
            let wv = p.w2[c][o];
            for l in 0..L {
                z2[o][l] = madd::<FMA>(h[l], wv, z2[o][l]);
            }
        }
    }
    z2
}

#[inline(always)]
fn score_row_impl<const FMA: bool>(
    p: &PairParams,
    att: &[f32],
    w: &[f32],
    a: &[f32],
    out: &mut [f32],
) {
    let n = out.len();
    let mut j0 = 0;
    while j0 < n {
        let z1 = layer1::<FMA>(p, &load(att, j0), &load(w, j0), &load(a, j0));
        let z2 = layer2::<FMA>(p, &z1);
        let mut s = [p.b3; L];
        for o in 0..H {
            for l in 0..L {
                s[l] = madd::<FMA>(z2[o][l].max(0.0), p.w3[o], s[l]);
            }
        }
        let m = (n - j0).min(L);
        out[j0..j0 + m].copy_from_slice(&s[..m]);
        j0 += L;
    }
}

/// Lane-wise gradient accumulators of g's parameters, summed over lanes once at the end.
#[derive(Debug, Clone)]
pub(crate) struct GradAcc {
    t: [Lanes; H],
    w: [Lanes; H],
    a: [Lanes; H],
    b1: [Lanes; H],
    w2: [[Lanes; H]; H],
    b2: [Lanes; H],
    w3: [Lanes; H],
    b3: Lanes,
}

impl GradAcc {
    fn zero() -> Self {
        GradAcc {
            t: [[0.0; L]; H],
            w: [[0.0; L]; H],
            a: [[0.0; L]; H],
            b1: [[0.0; L]; H],
            w2: [[[0.0; L]; H]; H],
            b2: [[0.0; L]; H],
            w3: [[0.0; L]; H],
            b3: [0.0; L],
        }
    }

    fn into_params(self) -> PairParams {
        let sum = |x: &Lanes| x.iter().sum::<f32>();
        let vec = |x: &[Lanes; H]| {
            let mut out = [0.0; H];
            for (o, v) in out.iter_mut().zip(x) {
                *o = sum(v);
            }
            out
        };
        let mut w2 = [[0.0; H]; H];
        for (row, src) in w2.iter_mut().zip(&self.w2) {
            *row = vec(src);
        }
        PairParams {
            t: vec(&self.t),
            w: vec(&self.w),
            a: vec(&self.a),
            b1: vec(&self.b1),
            w2,
            b2: vec(&self.b2),
            w3: vec(&self.w3),
            b3: sum(&self.b3),
        }
    }
}

/// Accumulates the parameter gradient of one row into `acc` and writes d loss / d att.
#[inline(always)]
fn grad_row_impl<const FMA: bool>(
    p: &PairParams,
    att: &[f32],
    w: &[f32],
    a: &[f32],
    grad: &[f32],
    grad_att: &mut [f32],
    acc: &mut GradAcc,
) {
    let n = grad.len();
    let mut j0 = 0;
    while j0 < n {
        let m = (n - j0).min(L);
        let g = load(grad, j0);
        if g.iter().all(|&x| x == 0.0) {
            // Masked and padded pairs: the softmax gives them exactly zero gradient.
            grad_att[j0..j0 + m].iter_mut().for_each(|x| *x = 0.0);
            j0 += L;
            continue;
        }
        let (ta, tw, tv) = (load(att, j0), load(w, j0), load(a, j0));
        let z1 = layer1::<FMA>(p, &ta, &tw, &tv);
        let z2 = layer2::<FMA>(p, &z1);
        let mut dz2 = [[0.0f32; L]; H];
        for o in 0..H {
            for l in 0..L {
                let h2 = z2[o][l].max(0.0);
                acc.w3[o][l] = madd::<FMA>(g[l], h2, acc.w3[o][l]);
                dz2[o][l] = if z2[o][l] > 0.0 { g[l] * p.w3[o] } else { 0.0 };
                acc.b2[o][l] += dz2[o][l];
            }
        }
        for l in 0..L {
            acc.b3[l] += g[l];
        }
        let mut ga = [0.0f32; L];
        for c in 0..H {
            let mut dh1 = [0.0f32; L];
            for o in 0..H {
                let wv = p.w2[c][o];
                for l in 0..L {
                    dh1[l] = madd::<FMA>(dz2[o][l], wv, dh1[l]);
                }
            }
            let mut h1 = z1[c];
            for x in h1.iter_mut() {
                *x = x.max(0.0);
            }
            for o in 0..H {
                for l in 0..L {
                    acc.w2[c][o][l] = madd::<FMA>(h1[l], dz2[o][l], acc.w2[c][o][l]);
                }
            }
            for l in 0..L {
                let d = if z1[c][l] > 0.0 { dh1[l] } else { 0.0 };
                acc.t[c][l] = madd::<FMA>(d, ta[l], acc.t[c][l]);
                acc.w[c][l] = madd::<FMA>(d, tw[l], acc.w[c][l]);
                acc.a[c][l] = madd::<FMA>(d, tv[l], acc.a[c][l]);
                acc.b1[c][l] += d;
                ga[l] = madd::<FMA>(d, p.t[c], ga[l]);
            }
        }
        grad_att[j0..j0 + m].copy_from_slice(&ga[..m]);
        j0 += L;
    }
}

/// exp(x) in f32 to about 2 ulp (Cephes' polynomial on [−ln2/2, ln2/2] and an exponent built
/// from bits): branch-free, so that loops over it vectorise, unlike calls into libm.
#[inline(always)]
pub(crate) fn fast_exp(x: f32) -> f32 {
    // 1.5 · 2²³: adding it rounds to an integer held in the low mantissa bits, which become
    // the exponent without a float-to-int conversion (whose saturation checks stop
    // vectorisation).
    const MAGIC: f32 = 12_582_912.0;
    let x = x.clamp(-87.0, 88.0);
    let t = x * std::f32::consts::LOG2_E + MAGIC;
    let k = t - MAGIC;
    let r = x - k * 0.693_359_4 + k * 2.121_944_4e-4;
    let mut p = 1.987_569_1e-4f32;
    p = p * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 1.666_666_5e-1;
    p = p * r + 0.5;
    let y = p * r * r + r + 1.0;
    let bits = t.to_bits().wrapping_sub(0x4B40_0000).wrapping_add(127) << 23;
    y * f32::from_bits(bits)
}

/// tanh through [`fast_exp`] (absolute error about 1e-7).
#[inline(always)]
pub(crate) fn fast_tanh(x: f32) -> f32 {
    1.0 - 2.0 / (fast_exp(2.0 * x) + 1.0)
}

/// The logistic function through [`fast_exp`].
#[inline(always)]
pub(crate) fn fast_sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + fast_exp(-x))
}

/// Whether the AVX2 + FMA kernels can run on this CPU (std caches the answer).
#[cfg(target_arch = "x86_64")]
pub(crate) fn has_fma() -> bool {
    std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
}

/// relu(z1) of 8 pairs (att, W, A in `va`, `vw`, `vv`) into `h1`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
fn layer1_fma(
    p: &PairParams,
    va: std::arch::x86_64::__m256,
    vw: std::arch::x86_64::__m256,
    vv: std::arch::x86_64::__m256,
    h1: &mut [Lanes; H],
) {
    use std::arch::x86_64::*;
    let zero = _mm256_setzero_ps();
    for c in 0..H {
        let z = _mm256_fmadd_ps(
            va,
            _mm256_set1_ps(p.t[c]),
            _mm256_fmadd_ps(
                vw,
                _mm256_set1_ps(p.w[c]),
                _mm256_fmadd_ps(vv, _mm256_set1_ps(p.a[c]), _mm256_set1_ps(p.b1[c])),
            ),
        );
        // SAFETY: h1[c] is a [f32; 8], exactly one register wide.
        unsafe { _mm256_storeu_ps(h1[c].as_mut_ptr(), _mm256_max_ps(z, zero)) };
    }
}

/// z2 (pre-activation) of outputs o0..o0 + 8 for 8 pairs from their relu(z1).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
fn layer2_half_fma(p: &PairParams, h1: &[Lanes; H], o0: usize) -> [std::arch::x86_64::__m256; 8] {
    use std::arch::x86_64::*;
    let mut acc = [_mm256_setzero_ps(); 8];
    for (k, r) in acc.iter_mut().enumerate() {
        *r = _mm256_set1_ps(p.b2[o0 + k]);
    }
    for c in 0..H {
        // SAFETY: h1[c] is a [f32; 8], exactly one register wide.
        let h = unsafe { _mm256_loadu_ps(h1[c].as_ptr()) };
        let row = &p.w2[c];
        for (k, r) in acc.iter_mut().enumerate() {
            *r = _mm256_fmadd_ps(h, _mm256_set1_ps(row[o0 + k]), *r);
        }
    }
    acc
}

/// g over one row with AVX2 + FMA intrinsics: 8 pairs per register, weights broadcast from
/// memory (load ports, not shuffles), the 16 second-layer outputs in two halves of 8
/// accumulators so that everything stays in the 16 vector registers.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn score_row_fma(p: &PairParams, att: &[f32], w: &[f32], a: &[f32], out: &mut [f32]) {
    use std::arch::x86_64::*;
    let n = out.len();
    let mut j0 = 0;
    let mut h1 = [[0.0f32; L]; H];
    while j0 < n {
        let (ta, tw, tv) = (load(att, j0), load(w, j0), load(a, j0));
        let m = (n - j0).min(L);
        // SAFETY (all loads and stores below): every pointer is to a local [f32; 8] or to a
        // fixed-size array of PairParams indexed within its bounds.
        unsafe {
            let va = _mm256_loadu_ps(ta.as_ptr());
            let vw = _mm256_loadu_ps(tw.as_ptr());
            let vv = _mm256_loadu_ps(tv.as_ptr());
            let zero = _mm256_setzero_ps();
            layer1_fma(p, va, vw, vv, &mut h1);
            let mut s = _mm256_set1_ps(p.b3);
            for half in 0..2 {
                let o0 = half * 8;
                let acc = layer2_half_fma(p, &h1, o0);
                for (k, r) in acc.iter().enumerate() {
                    s = _mm256_fmadd_ps(_mm256_max_ps(*r, zero), _mm256_set1_ps(p.w3[o0 + k]), s);
                }
            }
            let mut res = [0.0f32; L];
            _mm256_storeu_ps(res.as_mut_ptr(), s);
            out[j0..j0 + m].copy_from_slice(&res[..m]);
        }
        j0 += L;
    }
}

/// Per-task state of the backward pass: the lane-wise accumulators and, for the row being
/// processed, relu(z1) and dz2 of every group of L pairs.
#[derive(Debug, Clone)]
pub(crate) struct GradScratch {
    acc: GradAcc,
    h1: Vec<[Lanes; H]>,
    dz2: Vec<[Lanes; H]>,
}

impl GradScratch {
    fn new() -> Self {
        GradScratch {
            acc: GradAcc::zero(),
            h1: Vec::new(),
            dz2: Vec::new(),
        }
    }
}

/// The backward pass of one row with AVX2 + FMA intrinsics, in two phases: per group of 8
/// pairs everything but W2's gradient; then W2's gradient Σ_j relu(z1)_c · dz2_o as register
/// accumulators over the row's groups, so that its 256 sums are not loaded and stored per pair.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn grad_row_fma(
    p: &PairParams,
    att: &[f32],
    w: &[f32],
    a: &[f32],
    grad: &[f32],
    grad_att: &mut [f32],
    s: &mut GradScratch,
) {
    use std::arch::x86_64::*;
    let n = grad.len();
    let groups = n.div_ceil(L);
    if s.h1.len() < groups {
        s.h1.resize(groups, [[0.0; L]; H]);
        s.dz2.resize(groups, [[0.0; L]; H]);
    }
    let acc = &mut s.acc;
    let mut active = 0;
    // SAFETY (every load and store in this function): pointers are to [f32; 8] lanes of local
    // arrays, of `s`, or of the accumulators, all indexed within their fixed sizes.
    unsafe {
        let zero = _mm256_setzero_ps();
        let ld = |x: &Lanes| _mm256_loadu_ps(x.as_ptr());
        for grp in 0..groups {
            let j0 = grp * L;
            let m = (n - j0).min(L);
            let g = load(grad, j0);
            if g.iter().all(|&x| x == 0.0) {
                // Masked and padded pairs: the softmax gives them exactly zero gradient.
                grad_att[j0..j0 + m].iter_mut().for_each(|x| *x = 0.0);
                continue;
            }
            let (ta, tw, tv) = (load(att, j0), load(w, j0), load(a, j0));
            let (vg, va, vw, vv) = (ld(&g), ld(&ta), ld(&tw), ld(&tv));
            let h1 = &mut s.h1[active];
            layer1_fma(p, va, vw, vv, h1);
            _mm256_storeu_ps(acc.b3.as_mut_ptr(), _mm256_add_ps(ld(&acc.b3), vg));
            let dz2 = &mut s.dz2[active];
            for half in 0..2 {
                let o0 = half * 8;
                let z2 = layer2_half_fma(p, h1, o0);
                for (k, &z) in z2.iter().enumerate() {
                    let o = o0 + k;
                    let h2 = _mm256_max_ps(z, zero);
                    let w3 = _mm256_fmadd_ps(vg, h2, ld(&acc.w3[o]));
                    _mm256_storeu_ps(acc.w3[o].as_mut_ptr(), w3);
                    let mask = _mm256_cmp_ps::<_CMP_GT_OQ>(z, zero);
                    let d = _mm256_and_ps(mask, _mm256_mul_ps(vg, _mm256_set1_ps(p.w3[o])));
                    _mm256_storeu_ps(dz2[o].as_mut_ptr(), d);
                    _mm256_storeu_ps(acc.b2[o].as_mut_ptr(), _mm256_add_ps(ld(&acc.b2[o]), d));
                }
            }
            let mut dh1 = [zero; H];
            for half in 0..2 {
                let o0 = half * 8;
                let mut d = [zero; 8];
                for (k, r) in d.iter_mut().enumerate() {
                    *r = ld(&dz2[o0 + k]);
                }
                for (c, t) in dh1.iter_mut().enumerate() {
                    let row = &p.w2[c];
                    for (k, &dk) in d.iter().enumerate() {
                        *t = _mm256_fmadd_ps(dk, _mm256_set1_ps(row[o0 + k]), *t);
                    }
                }
            }
            let mut ga = zero;
            for c in 0..H {
                let mask = _mm256_cmp_ps::<_CMP_GT_OQ>(ld(&h1[c]), zero);
                let d = _mm256_and_ps(mask, dh1[c]);
                _mm256_storeu_ps(acc.t[c].as_mut_ptr(), _mm256_fmadd_ps(d, va, ld(&acc.t[c])));
                _mm256_storeu_ps(acc.w[c].as_mut_ptr(), _mm256_fmadd_ps(d, vw, ld(&acc.w[c])));
                _mm256_storeu_ps(acc.a[c].as_mut_ptr(), _mm256_fmadd_ps(d, vv, ld(&acc.a[c])));
                _mm256_storeu_ps(acc.b1[c].as_mut_ptr(), _mm256_add_ps(ld(&acc.b1[c]), d));
                ga = _mm256_fmadd_ps(d, _mm256_set1_ps(p.t[c]), ga);
            }
            let mut out = [0.0f32; L];
            _mm256_storeu_ps(out.as_mut_ptr(), ga);
            grad_att[j0..j0 + m].copy_from_slice(&out[..m]);
            active += 1;
        }
        for c in 0..H {
            for half in 0..2 {
                let o0 = half * 8;
                let mut r = [zero; 8];
                for grp in 0..active {
                    let h = ld(&s.h1[grp][c]);
                    let dz = &s.dz2[grp];
                    for (k, rk) in r.iter_mut().enumerate() {
                        *rk = _mm256_fmadd_ps(h, ld(&dz[o0 + k]), *rk);
                    }
                }
                for (k, rk) in r.iter().enumerate() {
                    let cell = &mut acc.w2[c][o0 + k];
                    _mm256_storeu_ps(cell.as_mut_ptr(), _mm256_add_ps(ld(cell), *rk));
                }
            }
        }
    }
}

/// g(att[j], w[j], a[j]) for one row of pairs.
pub(crate) fn score_row(p: &PairParams, att: &[f32], w: &[f32], a: &[f32], out: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if has_fma() {
        // SAFETY: the CPU was just checked to support AVX2 and FMA.
        return unsafe { score_row_fma(p, att, w, a, out) };
    }
    score_row_impl::<false>(p, att, w, a, out)
}

fn grad_row(
    p: &PairParams,
    att: &[f32],
    w: &[f32],
    a: &[f32],
    grad: &[f32],
    grad_att: &mut [f32],
    s: &mut GradScratch,
) {
    #[cfg(target_arch = "x86_64")]
    if has_fma() {
        // SAFETY: the CPU was just checked to support AVX2 and FMA.
        return unsafe { grad_row_fma(p, att, w, a, grad, grad_att, s) };
    }
    grad_row_impl::<false>(p, att, w, a, grad, grad_att, &mut s.acc)
}

/// Scratch of one row of the pairwise step.
#[derive(Debug, Default)]
pub(crate) struct RowBuf {
    att: Vec<f32>,
    w: Vec<f32>,
    a: Vec<f32>,
    e: Vec<f32>,
}

/// The inputs of one row i of the inference pairwise step.
pub(crate) struct Row<'a> {
    /// Q of node i (the node width h).
    pub q: &'a [f32],
    /// Kᵀ (h × n), or `None` without attention (GVIN).
    pub kt: Option<&'a [f32]>,
    /// V (n × h).
    pub v: &'a [f32],
    /// Row i of W (n).
    pub w: &'a [f32],
    /// Row i of A (n).
    pub a: &'a [f32],
    /// The columns i attends to, or `None` for all of them.
    pub cols: Option<&'a [u32]>,
    /// 1/√h.
    pub scale: f32,
}

#[inline(always)]
fn attend_row_impl<const FMA: bool, const VW: usize>(
    p: &PairParams,
    r: &Row<'_>,
    buf: &mut RowBuf,
    out: &mut [f32],
) {
    let n = r.w.len();
    let m = r.cols.map_or(n, <[u32]>::len);
    for b in [&mut buf.att, &mut buf.e] {
        b.resize(m, 0.0);
    }
    let (w, a) = match r.cols {
        None => {
            buf.att.iter_mut().for_each(|x| *x = 0.0);
            if let Some(kt) = r.kt {
                for (c, &qc) in r.q.iter().enumerate() {
                    let qc = qc * r.scale;
                    for (x, &k) in buf.att.iter_mut().zip(&kt[c * n..(c + 1) * n]) {
                        *x = madd::<FMA>(qc, k, *x);
                    }
                }
            }
            (r.w, r.a)
        }
        Some(cols) => {
            buf.w.resize(m, 0.0);
            buf.a.resize(m, 0.0);
            for (t, &j) in cols.iter().enumerate() {
                let j = j as usize;
                buf.w[t] = r.w[j];
                buf.a[t] = r.a[j];
                buf.att[t] = match r.kt {
                    Some(kt) => {
                        let mut s = 0.0;
                        for (c, &qc) in r.q.iter().enumerate() {
                            s = madd::<FMA>(qc, kt[c * n + j], s);
                        }
                        s * r.scale
                    }
                    None => 0.0,
                };
            }
            (&buf.w[..], &buf.a[..])
        }
    };
    score_row(p, &buf.att, w, a, &mut buf.e);
    // Max and sum in L independent lanes: a single running value is a dependency chain
    // that the compiler may not reorder, so it would stay scalar.
    let mut lanes = [f32::NEG_INFINITY; L];
    for chunk in buf.e.chunks(L) {
        for (l, &x) in lanes.iter_mut().zip(chunk) {
            *l = l.max(x);
        }
    }
    let mx = lanes.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    for e in buf.e.iter_mut() {
        *e = fast_exp(*e - mx);
    }
    let mut sums = [0.0f32; L];
    for chunk in buf.e.chunks(L) {
        for (l, &x) in sums.iter_mut().zip(chunk) {
            *l += x;
        }
    }
    let tot: f32 = sums.iter().sum();
    let inv = 1.0 / tot;
    let mut acc = [0.0f32; VW];
    for (t, &e) in buf.e.iter().enumerate() {
        let j = r.cols.map_or(t, |c| c[t] as usize);
        let pj = e * inv;
        for (o, &vv) in acc.iter_mut().zip(&r.v[j * VW..(j + 1) * VW]) {
            *o = madd::<FMA>(pj, vv, *o);
        }
    }
    out[..VW].copy_from_slice(&acc);
}

/// [`attend_row_impl`] for the node width `out.len()` (one of [`super::WIDTHS`]), so that the
/// accumulator of the V sum has a size known at compile time.
#[inline(always)]
fn attend_row_width<const FMA: bool>(
    p: &PairParams,
    r: &Row<'_>,
    buf: &mut RowBuf,
    out: &mut [f32],
) {
    match out.len() {
        16 => attend_row_impl::<FMA, 16>(p, r, buf, out),
        32 => attend_row_impl::<FMA, 32>(p, r, buf, out),
        64 => attend_row_impl::<FMA, 64>(p, r, buf, out),
        w => unreachable!("node width {w} is refused when the network is built"),
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn attend_row_fma(p: &PairParams, r: &Row<'_>, buf: &mut RowBuf, out: &mut [f32]) {
    attend_row_width::<true>(p, r, buf, out)
}

/// One row of the inference pairwise step: softmax_j(g(q·k_j, W_ij, A_ij)) · V into `out`
/// (the node width).
pub(crate) fn attend_row(p: &PairParams, r: &Row<'_>, buf: &mut RowBuf, out: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if has_fma() {
        // SAFETY: the CPU was just checked to support AVX2 and FMA.
        return unsafe { attend_row_fma(p, r, buf, out) };
    }
    attend_row_width::<false>(p, r, buf, out)
}

/// Rows handed to one rayon task: enough work to amortise the task, enough tasks to balance.
fn rows_per_task(n: usize) -> usize {
    (4096 / n.max(1)).clamp(1, 256)
}

/// The fused g over a batch: `att` (…, n, n), `statics` (…, 2, n, n) holding W and A of each
/// graph, `packed` (PACKED_LEN,). Output: g's score per pair, shaped like `att`.
#[derive(Debug, Clone, Copy)]
pub(crate) struct PairMlp;

fn contiguous<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> candle_core::Result<&'a [f32]> {
    let (a, b) = l
        .contiguous_offsets()
        .ok_or_else(|| candle_core::Error::Msg(format!("pair-mlp: {what} is not contiguous")))?;
    Ok(&s.as_slice::<f32>()?[a..b])
}

/// Row `row` (graph row / n, node row % n) of W and of A in a (B, 2, n, n) statics buffer.
fn statics_row(st: &[f32], n: usize, row: usize) -> (&[f32], &[f32]) {
    let (g, i) = (row / n, row % n);
    let base = g * 2 * n * n + i * n;
    (&st[base..][..n], &st[base + n * n..][..n])
}

fn cpu_slice<'a>(s: &'a Storage, l: &Layout, what: &str) -> candle_core::Result<&'a [f32]> {
    match s {
        Storage::Cpu(c) => contiguous(c, l, what),
        _ => Err(candle_core::Error::Msg(
            "pair-mlp: only the CPU backend is implemented".into(),
        )),
    }
}

fn rows_of(l: &Layout) -> candle_core::Result<(usize, usize)> {
    let dims = l.dims();
    match dims {
        [b, n, m] if n == m => Ok((*b, *n)),
        _ => Err(candle_core::Error::Msg(format!(
            "pair-mlp: att must be (B, n, n), got {dims:?}"
        ))),
    }
}

impl CustomOp3 for PairMlp {
    fn name(&self) -> &'static str {
        "pair-mlp"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (b, n) = rows_of(l1)?;
        let att = contiguous(s1, l1, "att")?;
        let st = contiguous(s2, l2, "statics")?;
        let p = PairParams::from_packed(contiguous(s3, l3, "params")?);
        if st.len() != 2 * b * n * n {
            return Err(candle_core::Error::Msg("pair-mlp: statics shape".into()));
        }
        let mut out = vec![0.0f32; b * n * n];
        let rows = rows_per_task(n);
        out.par_chunks_mut(n * rows)
            .enumerate()
            .for_each(|(t, chunk)| {
                for (r, orow) in chunk.chunks_mut(n).enumerate() {
                    let row = t * rows + r;
                    let (w, a) = statics_row(st, n, row);
                    score_row(&p, &att[row * n..][..n], w, a, orow);
                }
            });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        att: &Tensor,
        statics: &Tensor,
        packed: &Tensor,
        _res: &Tensor,
        grad_res: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (b, n, _) = att.dims3()?;
        // Read the inputs in place: the statics are the same for every iteration and decision
        // of a batch, and copying them out for each backward step would be most of its I/O.
        let grad_res = grad_res.contiguous()?;
        let (sa, la) = att.storage_and_layout();
        let (ss, ls) = statics.storage_and_layout();
        let (sg, lg) = grad_res.storage_and_layout();
        let attv = cpu_slice(&sa, la, "att")?;
        let st = cpu_slice(&ss, ls, "statics")?;
        let gr = cpu_slice(&sg, lg, "gradient")?;
        let p = PairParams::from_packed(&packed.to_vec1::<f32>()?);
        let mut gatt = vec![0.0f32; b * n * n];
        let rows = rows_per_task(n);
        // One partial sum per fixed chunk of rows, added up in chunk order: rayon's fold and
        // reduce would split the work by what the threads steal, and float sums in a
        // different order would make training (and resuming it) differ from run to run.
        let parts: Vec<PairParams> = gatt
            .par_chunks_mut(n * rows)
            .enumerate()
            .map(|(t, chunk)| {
                let mut acc = GradScratch::new();
                for (r, grow) in chunk.chunks_mut(n).enumerate() {
                    let row = t * rows + r;
                    let (w, a) = statics_row(st, n, row);
                    let lo = row * n;
                    grad_row(&p, &attv[lo..lo + n], w, a, &gr[lo..lo + n], grow, &mut acc);
                }
                acc.acc.into_params()
            })
            .collect();
        let mut acc = PairParams::zero();
        for part in &parts {
            acc.add(part);
        }
        let dev = att.device();
        let gatt = Tensor::from_vec(gatt, (b, n, n), dev)?;
        let gp = Tensor::from_vec(acc.to_packed(), PACKED_LEN, dev)?;
        Ok((Some(gatt), None, Some(gp)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params_seeded(seed: u64) -> Vec<f32> {
        use rand::{Rng, SeedableRng};
        let mut r = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..PACKED_LEN).map(|_| r.random_range(-0.6..0.6)).collect()
    }

    #[test]
    fn fast_functions_match_libm() {
        // Below −87 exp is clamped (a softmax weight under 1e-37 is zero for every purpose).
        for k in -1933..=1955 {
            let x = k as f32 * 0.045;
            let (e, ee) = (fast_exp(x), x.exp());
            assert!((e - ee).abs() <= 4e-7 * ee, "exp({x}): {e} vs {ee}");
            assert!((fast_tanh(x) - x.tanh()).abs() < 3e-7, "tanh({x})");
            let s = 1.0 / (1.0 + (-x).exp());
            assert!((fast_sigmoid(x) - s).abs() < 3e-7, "sigmoid({x})");
        }
        assert_eq!(fast_exp(-1e9), fast_exp(-87.0));
        assert!(fast_exp(-1e9) < 1e-37);
    }

    #[test]
    fn fma_and_plain_gradients_agree() {
        let p = PairParams::from_packed(&params_seeded(4));
        let n = 29;
        let f = |k: usize, s: f32| ((k as f32) * s).sin();
        let att: Vec<f32> = (0..n).map(|k| f(k, 0.7)).collect();
        let w: Vec<f32> = (0..n).map(|k| f(k, 0.3).abs()).collect();
        let a: Vec<f32> = (0..n).map(|k| f(k, 1.1) * 1.5).collect();
        // Zero gradient on a whole group of 8 and on single pairs, as masking produces.
        let g: Vec<f32> = (0..n)
            .map(|k| {
                if (8..16).contains(&k) || k % 5 == 0 {
                    0.0
                } else {
                    f(k, 0.9)
                }
            })
            .collect();
        let mut s = GradScratch::new();
        let mut ga = vec![0.0; n];
        grad_row(&p, &att, &w, &a, &g, &mut ga, &mut s);
        let mut acc = GradAcc::zero();
        let mut gb = vec![0.0; n];
        grad_row_impl::<false>(&p, &att, &w, &a, &g, &mut gb, &mut acc);
        for (x, y) in ga.iter().zip(&gb) {
            assert!((x - y).abs() < 1e-5 * (1.0 + y.abs()), "d att {x} vs {y}");
        }
        let (u, v) = (
            s.acc.into_params().to_packed(),
            acc.into_params().to_packed(),
        );
        for (k, (x, y)) in u.iter().zip(&v).enumerate() {
            assert!(
                (x - y).abs() < 1e-4 * (1.0 + y.abs()),
                "param {k}: {x} vs {y}"
            );
        }
        assert!(v.iter().any(|x| x.abs() > 1e-3));
    }

    #[test]
    fn packing_round_trips() {
        let v = params_seeded(1);
        assert_eq!(PairParams::from_packed(&v).to_packed(), v);
    }

    #[test]
    fn fma_and_plain_kernels_agree() {
        let p = PairParams::from_packed(&params_seeded(2));
        let att: Vec<f32> = (0..37).map(|k| (k as f32 * 0.37).sin()).collect();
        let w: Vec<f32> = (0..37).map(|k| (k as f32 * 0.11).cos().abs()).collect();
        let a: Vec<f32> = (0..37).map(|k| (k as f32 * 0.23).sin() * 2.0).collect();
        let mut x = vec![0.0; 37];
        let mut y = vec![0.0; 37];
        score_row(&p, &att, &w, &a, &mut x);
        score_row_impl::<false>(&p, &att, &w, &a, &mut y);
        for (u, v) in x.iter().zip(&y) {
            assert!((u - v).abs() < 1e-5, "{u} vs {v}");
        }
    }

    #[test]
    fn gradient_matches_finite_differences() {
        // f64 central differences of the plain kernel, evaluated in f64 through f32 inputs with
        // a wide step: a check of the hand-written backward formulas, not of rounding.
        let packed = params_seeded(3);
        let p = PairParams::from_packed(&packed);
        let att = [0.7f32, -0.4, 1.3, 0.05, -1.1];
        let w = [0.2f32, 0.0, 0.9, 0.5, 0.3];
        let a = [-0.3f32, 1.2, 0.4, -0.8, 0.0];
        let g = [1.0f32, -0.5, 0.25, 2.0, 0.7];
        let loss = |pp: &[f32], at: &[f32]| -> f64 {
            let q = PairParams::from_packed(pp);
            let mut e = [0.0f32; 5];
            score_row_impl::<false>(&q, at, &w, &a, &mut e);
            e.iter().zip(&g).map(|(x, y)| f64::from(*x * *y)).sum()
        };
        let mut gatt = [0.0f32; 5];
        let mut acc = GradAcc::zero();
        grad_row_impl::<false>(&p, &att, &w, &a, &g, &mut gatt, &mut acc);
        let analytic = acc.into_params().to_packed();
        let eps = 1e-2f32;
        let mut checked = 0;
        for k in 0..PACKED_LEN {
            let mut up = packed.clone();
            up[k] += eps;
            let mut dn = packed.clone();
            dn[k] -= eps;
            let fd = (loss(&up, &att) - loss(&dn, &att)) / (2.0 * f64::from(eps));
            let an = f64::from(analytic[k]);
            // A ReLU kink inside ±eps makes the difference meaningless for that entry.
            if (fd - an).abs() > 1e-2 * (1.0 + an.abs()) {
                let mut up2 = packed.clone();
                up2[k] += eps / 10.0;
                let mut dn2 = packed.clone();
                dn2[k] -= eps / 10.0;
                let fd2 = (loss(&up2, &att) - loss(&dn2, &att)) / (0.2 * f64::from(eps));
                assert!(
                    (fd2 - an).abs() < 2e-2 * (1.0 + an.abs()),
                    "param {k}: analytic {an}, finite difference {fd} / {fd2}"
                );
            }
            checked += 1;
        }
        assert_eq!(checked, PACKED_LEN);
        for j in 0..5 {
            let mut up = att;
            up[j] += eps;
            let mut dn = att;
            dn[j] -= eps;
            let fd = (loss(&packed, &up) - loss(&packed, &dn)) / (2.0 * f64::from(eps));
            let an = f64::from(gatt[j]);
            assert!(
                (fd - an).abs() < 1e-2 * (1.0 + an.abs()),
                "att {j}: analytic {an}, finite difference {fd}"
            );
        }
        assert!(analytic.iter().any(|x| x.abs() > 1e-3), "gradient is zero");
    }
}
