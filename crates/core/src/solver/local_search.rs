//! Deterministic best-improvement local search over four neighbourhoods, priced in O(1) per move
//! with per-route prefix sums of the forward and the reversed leg times (costs are asymmetric, so
//! a reversed stretch is priced leg by leg in the other direction, never assumed equal).
//!
//! - 2-opt*: exchange the tails of two routes; each tail keeps its direction and ends at its new
//!   vehicle's depot (multi-depot: a route always returns to its own start).
//! - Or-opt: move a chain of 1–3 consecutive visits to another place in any route, forward or
//!   reversed (this includes the plain relocate move).
//! - Exchange: swap two visits, in the same or different routes.
//! - 2-opt: reverse a stretch of one route.
//! - Re-rooting: read a route as a cycle of sites and open it at its best edge for its own depot
//!   or, exchanging whole routes, for another vehicle's depot. Handing a whole tour to the vehicle
//!   whose start lies on it is one move here but dozens of uphill steps for the other moves.
//!
//! Every move is priced by its change of the search key ([`key_delta`]: the sum, or under
//! `makespan` the largest finishing time plus the tie share of the sum), and under the paper's
//! balance rule the moves that change route lengths are only priced when both new lengths keep
//! the rule (exchange, 2-opt and re-rooting keep the lengths or swap two valid ones).

use super::search::Sol;
use super::{key_delta, Model, TopFinish};

/// Smallest gain (seconds) worth a move: below it a "gain" may be rounding noise, and accepting
/// it could cycle.
const MIN_GAIN: f64 = 1e-7;

/// Prefix sums reused across calls.
#[derive(Debug, Default)]
pub(crate) struct LsBuffers {
    /// `fwd[k][p]`: cost of route k from its depot to position p.
    fwd: Vec<Vec<f64>>,
    /// `bwd[k][p]`: cost of driving route k's first p legs backwards (position p to 0).
    bwd: Vec<Vec<f64>>,
    /// Work done so far by the solve these buffers serve: every scan of a move's neighbourhood
    /// counts the squared number of route positions it looks through (what each scan's pairs of
    /// positions cost), and the search adds its insertions. A count of what was done, not of
    /// time, so that a budget on it gives the same result on any machine and under any load.
    pub(crate) work: u64,
}

impl LsBuffers {
    fn refresh(&mut self, model: &Model, sol: &mut Sol, k: usize) {
        let r = &sol.routes[k];
        let (f, b) = (&mut self.fwd[k], &mut self.bwd[k]);
        f.clear();
        b.clear();
        f.push(0.0);
        b.push(0.0);
        for w in r.windows(2) {
            f.push(f[f.len() - 1] + model.c(w[0], w[1]));
            b.push(b[b.len() - 1] + model.c(w[1], w[0]));
        }
        sol.cost[k] = f[f.len() - 1];
    }

    fn prepare(&mut self, model: &Model, sol: &mut Sol) {
        self.fwd.resize_with(sol.routes.len(), Vec::new);
        self.bwd.resize_with(sol.routes.len(), Vec::new);
        for k in 0..sol.routes.len() {
            self.refresh(model, sol, k);
        }
    }
}

/// Applies improving moves until none is left; returns true if the cost went down.
pub(crate) fn improve(model: &Model, sol: &mut Sol, buf: &mut LsBuffers) -> bool {
    let before = sol.total;
    buf.prepare(model, sol);
    let positions: u64 = sol.routes.iter().map(|r| r.len() as u64).sum();
    let moves: [fn(&Model, &mut Sol, &mut LsBuffers) -> bool; 5] =
        [two_opt_star, or_opt, exchange, two_opt, reroot];
    loop {
        let mut moved = false;
        for m in moves {
            while {
                buf.work += positions * positions;
                m(model, sol, buf)
            } {
                moved = true;
            }
        }
        if !moved {
            break;
        }
    }
    sol.recompute(model);
    sol.total < before
}

/// Cost from `x` through the tail of route `r` after position `j` (kept in its direction) to
/// `depot`; just `x -> depot` when that tail is empty.
#[inline]
fn join(model: &Model, x: u32, r: &[u32], f: &[f64], j: usize, depot: u32) -> f64 {
    let last = r.len() - 2;
    if j < last {
        model.c(x, r[j + 1]) + (f[last] - f[j + 1]) + model.c(r[last], depot)
    } else {
        model.c(x, depot)
    }
}

/// Best tail exchange between two routes.
fn two_opt_star(model: &Model, sol: &mut Sol, buf: &mut LsBuffers) -> bool {
    let v = sol.routes.len();
    let top = TopFinish::new(model, &sol.cost);
    let mut best = (-MIN_GAIN, 0, 0, 0, 0);
    for a in 0..v {
        for b in a + 1..v {
            let (ra, rb) = (&sol.routes[a], &sol.routes[b]);
            let (fa, fb) = (&buf.fwd[a], &buf.fwd[b]);
            let (da, db) = (ra[0], rb[0]);
            let (sa, sb) = (ra.len() - 2, rb.len() - 2);
            for i in 0..ra.len() - 1 {
                for j in 0..rb.len() - 1 {
                    if i == sa && j == sb {
                        continue;
                    }
                    // a keeps its first i sites and takes b's last sb - j; b likewise.
                    if !model.lengths_ok(i + sb - j, j + sa - i) {
                        continue;
                    }
                    let new_a = fa[i] + join(model, ra[i], rb, fb, j, da);
                    let new_b = fb[j] + join(model, rb[j], ra, fa, i, db);
                    let delta = key_delta(model, &top, &sol.cost, (a, new_a), (b, new_b));
                    if delta < best.0 {
                        best = (delta, a, b, i, j);
                    }
                }
            }
        }
    }
    if best.0 >= -MIN_GAIN {
        return false;
    }
    let (_, a, b, i, j) = best;
    let (da, db) = (sol.routes[a][0], sol.routes[b][0]);
    let tail_a: Vec<u32> = sol.routes[a][i + 1..sol.routes[a].len() - 1].to_vec();
    let tail_b: Vec<u32> = sol.routes[b][j + 1..sol.routes[b].len() - 1].to_vec();
    sol.routes[a].truncate(i + 1);
    sol.routes[a].extend_from_slice(&tail_b);
    sol.routes[a].push(da);
    sol.routes[b].truncate(j + 1);
    sol.routes[b].extend_from_slice(&tail_a);
    sol.routes[b].push(db);
    buf.refresh(model, sol, a);
    buf.refresh(model, sol, b);
    sol.total = model.score(&sol.cost);
    true
}

/// Best move of a chain of 1–3 visits to another edge, forward or reversed.
fn or_opt(model: &Model, sol: &mut Sol, buf: &mut LsBuffers) -> bool {
    let v = sol.routes.len();
    let top = TopFinish::new(model, &sol.cost);
    // (delta, from route, chain start, chain length, to route, edge index, reversed)
    let mut best = (-MIN_GAIN, 0, 0, 0, 0, 0, false);
    for a in 0..v {
        let ra = &sol.routes[a];
        let (fa, ba) = (&buf.fwd[a], &buf.bwd[a]);
        let la = ra.len();
        for p in 1..la - 1 {
            for k in 1..=3 {
                let e = p + k - 1;
                if e > la - 2 {
                    break;
                }
                let (first, last, prev, next) = (ra[p], ra[e], ra[p - 1], ra[e + 1]);
                let inner_f = fa[e] - fa[p];
                let inner_b = ba[e] - ba[p];
                let gain =
                    model.c(prev, first) + inner_f + model.c(last, next) - model.c(prev, next);
                // With the triangle inequality no insertion costs less than nothing.
                if gain <= MIN_GAIN {
                    continue;
                }
                for (b, rb) in sol.routes.iter().enumerate() {
                    if b != a && !model.lengths_ok(la - 2 - k, rb.len() - 2 + k) {
                        continue;
                    }
                    // Route a without the chain; `added` is what taking it in costs.
                    let cut_a = sol.cost[a] - gain;
                    let price = |added: f64| {
                        if b == a {
                            let new = cut_a + added;
                            key_delta(model, &top, &sol.cost, (a, new), (a, new))
                        } else {
                            let new_b = sol.cost[b] + added;
                            key_delta(model, &top, &sol.cost, (a, cut_a), (b, new_b))
                        }
                    };
                    for q in 0..rb.len() - 1 {
                        if b == a && q + 1 >= p && q <= e {
                            continue;
                        }
                        let (x, y) = (rb[q], rb[q + 1]);
                        let fwd = model.c(x, first) + inner_f + model.c(last, y) - model.c(x, y);
                        let fwd = price(fwd);
                        if fwd < best.0 {
                            best = (fwd, a, p, k, b, q, false);
                        }
                        if k > 1 {
                            let rev =
                                model.c(x, last) + inner_b + model.c(first, y) - model.c(x, y);
                            let rev = price(rev);
                            if rev < best.0 {
                                best = (rev, a, p, k, b, q, true);
                            }
                        }
                    }
                }
            }
        }
    }
    if best.0 >= -MIN_GAIN {
        return false;
    }
    let (_, a, p, k, b, mut q, reversed) = best;
    let mut chain: Vec<u32> = sol.routes[a].drain(p..p + k).collect();
    if reversed {
        chain.reverse();
    }
    if b == a && q >= p + k {
        q -= k;
    }
    sol.routes[b].splice(q + 1..q + 1, chain);
    buf.refresh(model, sol, a);
    if b != a {
        buf.refresh(model, sol, b);
    }
    sol.total = model.score(&sol.cost);
    true
}

/// Best swap of two visits that are not neighbours in one route (that case is a 2-opt).
fn exchange(model: &Model, sol: &mut Sol, buf: &mut LsBuffers) -> bool {
    let v = sol.routes.len();
    let top = TopFinish::new(model, &sol.cost);
    let mut best = (-MIN_GAIN, 0, 0, 0, 0);
    for a in 0..v {
        let ra = &sol.routes[a];
        for p in 1..ra.len() - 1 {
            let (pu, u, nu) = (ra[p - 1], ra[p], ra[p + 1]);
            let out_u = model.c(pu, u) + model.c(u, nu);
            for (b, rb) in sol.routes.iter().enumerate().skip(a) {
                let from = if b == a { p + 2 } else { 1 };
                for q in from..rb.len().saturating_sub(1) {
                    let (pv, w, nv) = (rb[q - 1], rb[q], rb[q + 1]);
                    let into_a = model.c(pu, w) + model.c(w, nu) - out_u;
                    let into_b = model.c(pv, u) + model.c(u, nv) - model.c(pv, w) - model.c(w, nv);
                    let delta = if b == a {
                        let new = sol.cost[a] + into_a + into_b;
                        key_delta(model, &top, &sol.cost, (a, new), (a, new))
                    } else {
                        let new_a = sol.cost[a] + into_a;
                        let new_b = sol.cost[b] + into_b;
                        key_delta(model, &top, &sol.cost, (a, new_a), (b, new_b))
                    };
                    if delta < best.0 {
                        best = (delta, a, p, b, q);
                    }
                }
            }
        }
    }
    if best.0 >= -MIN_GAIN {
        return false;
    }
    let (_, a, p, b, q) = best;
    let u = sol.routes[a][p];
    sol.routes[a][p] = sol.routes[b][q];
    sol.routes[b][q] = u;
    buf.refresh(model, sol, a);
    if b != a {
        buf.refresh(model, sol, b);
    }
    sol.total = model.score(&sol.cost);
    true
}

/// Best reversal of a stretch within one route.
fn two_opt(model: &Model, sol: &mut Sol, buf: &mut LsBuffers) -> bool {
    let top = TopFinish::new(model, &sol.cost);
    let mut best = (-MIN_GAIN, 0, 0, 0);
    for (a, r) in sol.routes.iter().enumerate() {
        let (f, bw) = (&buf.fwd[a], &buf.bwd[a]);
        let l = r.len();
        for i in 1..l.saturating_sub(2) {
            let (before, first) = (r[i - 1], r[i]);
            let old_in = model.c(before, first);
            for j in i + 1..l - 1 {
                let (last, after) = (r[j], r[j + 1]);
                let delta = model.c(before, last) + (bw[j] - bw[i]) + model.c(first, after)
                    - old_in
                    - (f[j] - f[i])
                    - model.c(last, after);
                let new = sol.cost[a] + delta;
                let delta = key_delta(model, &top, &sol.cost, (a, new), (a, new));
                if delta < best.0 {
                    best = (delta, a, i, j);
                }
            }
        }
    }
    if best.0 >= -MIN_GAIN {
        return false;
    }
    let (_, a, i, j) = best;
    sol.routes[a][i..=j].reverse();
    buf.refresh(model, sol, a);
    sol.total = model.score(&sol.cost);
    true
}

/// Cheapest way to open the cycle of route `r`'s sites for `depot`: (cost, index of the first
/// site after the depot). An empty route costs the drive from the depot's start to its end.
fn best_rooting(model: &Model, r: &[u32], f: &[f64], depot: u32) -> (f64, usize) {
    let m = r.len() - 2;
    match m {
        0 => (model.c(depot, depot), 1),
        1 => (model.c(depot, r[1]) + model.c(r[1], depot), 1),
        _ => {
            // Legs between sites along the route plus the closing leg make the cycle.
            let ring = f[m] - f[1] + model.c(r[m], r[1]);
            let mut best = (f64::INFINITY, 1);
            for i in 1..=m {
                let (x, y) = (r[i], if i == m { r[1] } else { r[i + 1] });
                let c = ring - model.c(x, y) + model.c(x, depot) + model.c(depot, y);
                if c < best.0 {
                    best = (c, if i == m { 1 } else { i + 1 });
                }
            }
            best
        }
    }
}

/// Best re-rooting of one route at its own depot, or exchange of two whole routes (each opened
/// at its best edge for its new depot).
fn reroot(model: &Model, sol: &mut Sol, buf: &mut LsBuffers) -> bool {
    let v = sol.routes.len();
    let top = TopFinish::new(model, &sol.cost);
    // (delta, a, b, first site index of a's cycle for b's depot, and of b's cycle for a's)
    let mut best = (-MIN_GAIN, 0, 0, 0, 0);
    for a in 0..v {
        let ra = &sol.routes[a];
        if ra.len() > 3 {
            let (c, i) = best_rooting(model, ra, &buf.fwd[a], ra[0]);
            let delta = key_delta(model, &top, &sol.cost, (a, c), (a, c));
            if delta < best.0 {
                best = (delta, a, a, i, i);
            }
        }
        for b in a + 1..v {
            let rb = &sol.routes[b];
            if ra.len() == 2 && rb.len() == 2 {
                continue;
            }
            let (ca, ia) = best_rooting(model, ra, &buf.fwd[a], rb[0]);
            let (cb, ib) = best_rooting(model, rb, &buf.fwd[b], ra[0]);
            // a's sites go to b's depot (cost ca) and b's to a's (cost cb).
            let delta = key_delta(model, &top, &sol.cost, (a, cb), (b, ca));
            if delta < best.0 {
                best = (delta, a, b, ia, ib);
            }
        }
    }
    if best.0 >= -MIN_GAIN {
        return false;
    }
    let (_, a, b, ia, ib) = best;
    let opened = |r: &[u32], i: usize, depot: u32| -> Vec<u32> {
        let m = r.len() - 2;
        let mut out = Vec::with_capacity(m + 2);
        out.push(depot);
        out.extend_from_slice(&r[i..=m]);
        out.extend_from_slice(&r[1..i]);
        out.push(depot);
        out
    };
    let (da, db) = (sol.routes[a][0], sol.routes[b][0]);
    let new_b = opened(&sol.routes[a], ia, db);
    let new_a = opened(&sol.routes[b], ib, da);
    sol.routes[a] = new_a;
    sol.routes[b] = new_b;
    buf.refresh(model, sol, a);
    if b != a {
        buf.refresh(model, sol, b);
    }
    sol.total = model.score(&sol.cost);
    true
}
