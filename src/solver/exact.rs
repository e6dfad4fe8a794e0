//! Exact solver for small instances: Held–Karp per vehicle, subset partition across vehicles.
//!
//! For every vehicle k and subset S of sites, `tour[k][S]` is the cheapest closed tour from k's
//! start through exactly S (Held–Karp, O(2^n n^2)); then `f[k][S]` = min over T ⊆ S of
//! `f[k-1][S \ T] + tour[k][T]` assigns subsets to vehicles (O(V 3^n)). Sites at the same location
//! are distinct sites to the DP, so repeated passes need no special case.

use super::{Instance, Model, Tours};
use crate::error::Result;

/// Largest number of sites [`solve_exact`] accepts (3^12 subset pairs per vehicle).
pub const EXACT_MAX_SITES: usize = 12;

/// Optimal tours, or `None` above [`EXACT_MAX_SITES`] sites.
pub fn solve_exact(inst: &Instance) -> Result<Option<Tours>> {
    inst.validate()?;
    let s = inst.sites.len();
    if s > EXACT_MAX_SITES {
        return Ok(None);
    }
    let model = Model::new(inst)?;
    let v = model.v;
    if s == 0 {
        return Ok(Some(Tours {
            routes: vec![Vec::new(); v],
            cost: 0.0,
        }));
    }
    let full = 1usize << s;
    // dp[k][mask * s + j]: cheapest path from k's depot through `mask`, ending at site j.
    let mut dp = vec![vec![f64::INFINITY; full * s]; v];
    let mut tour = vec![vec![f64::INFINITY; full]; v];
    for k in 0..v {
        let depot = model.depot(k);
        let dk = &mut dp[k];
        for j in 0..s {
            dk[(1 << j) * s + j] = model.c(depot, j as u32);
        }
        for mask in 1..full {
            for j in 0..s {
                let here = dk[mask * s + j];
                if mask & (1 << j) == 0 || !here.is_finite() {
                    continue;
                }
                for t in 0..s {
                    if mask & (1 << t) != 0 {
                        continue;
                    }
                    let next = (mask | (1 << t)) * s + t;
                    let c = here + model.c(j as u32, t as u32);
                    if c < dk[next] {
                        dk[next] = c;
                    }
                }
            }
        }
        tour[k][0] = 0.0;
        for mask in 1..full {
            tour[k][mask] = (0..s)
                .filter(|&j| mask & (1 << j) != 0)
                .map(|j| dk[mask * s + j] + model.c(j as u32, depot))
                .fold(f64::INFINITY, f64::min);
        }
    }

    // f[mask] for the vehicles so far, and which subset vehicle k took for each mask.
    let mut f = tour[0].clone();
    let mut choice = vec![(0..full).collect::<Vec<usize>>()];
    for tk in tour.iter().skip(1) {
        let mut g = vec![f64::INFINITY; full];
        let mut ck = vec![0usize; full];
        for mask in 0..full {
            let mut best = (f[mask], 0usize);
            let mut sub = mask;
            while sub > 0 {
                let c = f[mask ^ sub] + tk[sub];
                if c < best.0 {
                    best = (c, sub);
                }
                sub = (sub - 1) & mask;
            }
            g[mask] = best.0;
            ck[mask] = best.1;
        }
        f = g;
        choice.push(ck);
    }

    let mut routes = vec![Vec::new(); v];
    let mut mask = full - 1;
    for k in (0..v).rev() {
        let sub = choice[k][mask];
        routes[k] = unwind(&model, &dp[k], s, k, sub);
        mask ^= sub;
    }
    let cost = super::tour_cost(inst, &routes);
    Ok(Some(Tours { routes, cost }))
}

/// The order of vehicle k's optimal tour through `sub`, recovered by walking the DP backwards.
fn unwind(model: &Model, dk: &[f64], s: usize, k: usize, sub: usize) -> Vec<usize> {
    let depot = model.depot(k);
    let mut order = Vec::new();
    if sub == 0 {
        return order;
    }
    let argmin = |mask: usize, to: u32| {
        (0..s)
            .filter(|&j| mask & (1 << j) != 0 && dk[mask * s + j].is_finite())
            .map(|j| (dk[mask * s + j] + model.c(j as u32, to), j))
            .fold(
                (f64::INFINITY, usize::MAX),
                |a, b| if b.0 < a.0 { b } else { a },
            )
            .1
    };
    let mut last = argmin(sub, depot);
    let mut mask = sub;
    while last != usize::MAX {
        order.push(last);
        mask &= !(1 << last);
        if mask == 0 {
            break;
        }
        last = argmin(mask, last as u32);
    }
    order.reverse();
    order
}
