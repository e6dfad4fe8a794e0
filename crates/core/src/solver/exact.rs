//! Exact solver for small instances: Held–Karp per vehicle, subset partition across vehicles.
//!
//! For every vehicle k and subset S of sites, `tour[k][S]` is the cheapest tour from k's start
//! through exactly S to k's end (Held–Karp, O(2^n n^2)); then `f[k][S]` = min over T ⊆ S of
//! `f[k-1][S \ T] + tour[k][T]` assigns subsets to vehicles (O(V 3^n)). Sites at the same location
//! are distinct sites to the DP, so repeated passes need no special case. Per objective:
//! - `fleet-hours`: that partition DP;
//! - `paper`: the same with T restricted to ⌊S/L⌋ or ⌈S/L⌉ sites (the count of the larger
//!   share is then forced by the total);
//! - `makespan`: the search key `max + ε·sum` ([`Objective::search_key`]). A min-max partition
//!   DP gives the least makespan M*; the sum-optimal partition whose routes all finish by M
//!   ([`min_sum_within`]) is found for every candidate M (a finishing time of some vehicle and
//!   subset) from M* up to where ε·(sum − least sum) can no longer pay for the extra makespan,
//!   and the best key wins. Exact for the key, not only for the makespan.

use super::{Instance, Model, Objective, Tours};
use crate::objective::MAKESPAN_TIE;
use marvin_base::error::{Error, Result};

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
        return Ok(Some(Tours::of(inst, vec![Vec::new(); v])));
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
        tour[k][0] = model.c(depot, depot);
        for mask in 1..full {
            tour[k][mask] = (0..s)
                .filter(|&j| mask & (1 << j) != 0)
                .map(|j| dk[mask * s + j] + model.c(j as u32, depot))
                .fold(f64::INFINITY, f64::min);
        }
    }

    let fits: Box<dyn Fn(usize) -> bool> = match inst.balance() {
        Some(b) => Box::new(move |sub: usize| (b.lo..=b.hi).contains(&(sub.count_ones() as usize))),
        None => Box::new(|_| true),
    };
    let subsets = match inst.objective {
        Objective::Makespan => best_key_partition(&model, &tour, full)?,
        Objective::Paper | Objective::FleetHours => {
            min_sum_within(&tour, full, &*fits)
                .ok_or_else(|| {
                    Error::Invalid("solver: no partition keeps the balance rule".into())
                })?
                .1
        }
    };
    let routes = subsets
        .iter()
        .enumerate()
        .map(|(k, &sub)| unwind(&model, &dp[k], s, k, sub))
        .collect();
    Ok(Some(Tours::of(inst, routes)))
}

/// The partition (one subset per vehicle, covering all `full - 1` sites) of least sum among those
/// whose every subset passes `fits` and costs less than infinity (callers that bound the routes
/// set the subsets over the bound to infinity): (its sum, the subsets), or `None` when there is
/// none.
fn min_sum_within(
    tour: &[Vec<f64>],
    full: usize,
    fits: &dyn Fn(usize) -> bool,
) -> Option<(f64, Vec<usize>)> {
    let allowed = |k: usize, sub: usize| fits(sub) && tour[k][sub].is_finite();
    // f[mask] for the vehicles so far, and which subset vehicle k took for each mask.
    let mut f: Vec<f64> = (0..full)
        .map(|m| {
            if allowed(0, m) {
                tour[0][m]
            } else {
                f64::INFINITY
            }
        })
        .collect();
    let mut choice = vec![(0..full).collect::<Vec<usize>>()];
    for (k, tk) in tour.iter().enumerate().skip(1) {
        let mut g = vec![f64::INFINITY; full];
        let mut ck = vec![0usize; full];
        for mask in 0..full {
            // sub = 0 (vehicle k stays empty) is tried last.
            let mut best = (f64::INFINITY, 0usize);
            let mut sub = mask;
            loop {
                if allowed(k, sub) {
                    let c = f[mask ^ sub] + tk[sub];
                    if c < best.0 {
                        best = (c, sub);
                    }
                }
                if sub == 0 {
                    break;
                }
                sub = (sub - 1) & mask;
            }
            g[mask] = best.0;
            ck[mask] = best.1;
        }
        f = g;
        choice.push(ck);
    }
    let total = f[full - 1];
    if !total.is_finite() {
        return None;
    }
    let mut subsets = vec![0; tour.len()];
    let mut mask = full - 1;
    for k in (0..tour.len()).rev() {
        let sub = choice[k][mask];
        subsets[k] = sub;
        mask ^= sub;
    }
    Some((total, subsets))
}

/// Least makespan over all partitions (vehicle k's subset finishing at `offset[k] + tour[k]`).
fn min_makespan(model: &Model, tour: &[Vec<f64>], full: usize) -> f64 {
    let finish = |k: usize, sub: usize| model.offset[k] + tour[k][sub];
    let mut f: Vec<f64> = (0..full).map(|m| finish(0, m)).collect();
    for k in 1..tour.len() {
        let mut g = vec![f64::INFINITY; full];
        for (mask, gm) in g.iter_mut().enumerate() {
            let mut sub = mask;
            loop {
                *gm = gm.min(f[mask ^ sub].max(finish(k, sub)));
                if sub == 0 {
                    break;
                }
                sub = (sub - 1) & mask;
            }
        }
        f = g;
    }
    f[full - 1]
}

/// The partition of least search key `max + ε·sum` (see the module doc).
fn best_key_partition(model: &Model, tour: &[Vec<f64>], full: usize) -> Result<Vec<usize>> {
    let m_star = min_makespan(model, tour, full);
    let all = |_: usize| true;
    // Per-vehicle route-cost limits for a makespan bound m: route k may cost m - offset[k].
    let within = |m: f64| {
        let capped: Vec<Vec<f64>> = tour
            .iter()
            .enumerate()
            .map(|(k, tk)| {
                tk.iter()
                    .map(|&c| {
                        if model.offset[k] + c <= m {
                            c
                        } else {
                            f64::INFINITY
                        }
                    })
                    .collect()
            })
            .collect();
        min_sum_within(&capped, full, &all)
    };
    let slack = 1e-9 * m_star.max(1.0);
    let (sum_at_star, mut best) = within(m_star + slack)
        .ok_or_else(|| Error::Invalid("solver: no partition reaches the least makespan".into()))?;
    let least_sum = min_sum_within(tour, full, &all).map_or(sum_at_star, |x| x.0);
    let mut best_key = m_star + MAKESPAN_TIE * sum_at_star;
    // A larger makespan m can only win if ε·(sum_at_star − least_sum) pays for m − M*.
    let upper = m_star + MAKESPAN_TIE * (sum_at_star - least_sum) + slack;
    let mut candidates: Vec<f64> = tour
        .iter()
        .enumerate()
        .flat_map(|(k, tk)| tk.iter().map(move |&c| model.offset[k] + c))
        .filter(|&m| m > m_star + slack && m <= upper)
        .collect();
    candidates.sort_by(f64::total_cmp);
    candidates.dedup();
    for m in candidates {
        if let Some((sum, subsets)) = within(m + slack) {
            let key = m + MAKESPAN_TIE * sum;
            if key < best_key {
                best_key = key;
                best = subsets;
            }
        }
    }
    Ok(best)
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
