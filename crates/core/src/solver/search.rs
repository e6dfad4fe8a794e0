//! Ruin and recreate by string removals under simulated annealing (SISR, Christiaens & Vanden
//! Berghe 2020), adapted to several depots, no capacities, and the three objectives (the
//! paper's balance rule limits how far recreate grows a route; makespan prices each insertion by
//! its change of the search key).

use super::local_search::{self, LsBuffers};
use super::{Model, Objective, SolverOptions, TopFinish};
use crate::objective::MAKESPAN_TIE;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::time::Instant;

/// Average number of visits removed per ruin (SISR's c-bar).
const AVG_REMOVED: f64 = 10.0;
/// Longest string removed from one route (SISR's L-max).
const MAX_STRING: f64 = 10.0;
/// Probability of the split-string variant (a preserved middle part) when it fits.
const SPLIT_RATE: f64 = 0.5;
/// Probability of preserving one more visit in a split string.
const SPLIT_GROW: f64 = 0.5;
/// Probability that recreate skips an insertion position.
const BLINK_RATE: f64 = 0.01;
/// Start and end temperatures, as fractions of the constructed solution's average leg: high
/// enough early to cross ridges between routings, low at the end to settle into a local optimum.
const T_START: f64 = 0.05;
/// See [`T_START`].
const T_END: f64 = 0.0005;
/// Neighbours kept per site for the ruin's spatial selection.
const MAX_NEIGHBOURS: usize = 150;
/// Iterations between two looks at the clock (reading it is not free).
const CLOCK_EVERY: usize = 32;

/// A solution in model visits: every route starts and ends with its depot.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Sol {
    /// Per vehicle: depot, sites, depot.
    pub routes: Vec<Vec<u32>>,
    /// Cost of each route.
    pub cost: Vec<f64>,
    /// The search key of the route costs ([`Model::score`]): their sum, or under `makespan`
    /// the largest finishing time plus the tie-breaking share of the sum.
    pub total: f64,
}

impl Sol {
    /// Every vehicle drives straight to its end (stays at home when that is its start).
    pub fn empty(model: &Model) -> Self {
        let mut sol = Sol {
            routes: (0..model.v)
                .map(|k| vec![model.depot(k), model.depot(k)])
                .collect(),
            cost: vec![0.0; model.v],
            total: 0.0,
        };
        sol.recompute(model);
        sol
    }

    /// Recomputes every route cost from scratch, so that incremental deltas never drift.
    pub fn recompute(&mut self, model: &Model) {
        for (c, r) in self.cost.iter_mut().zip(&self.routes) {
            *c = model.route_cost(r);
        }
        self.total = model.score(&self.cost);
    }
}

/// Per-site data shared by all restarts.
struct Context<'a> {
    model: &'a Model,
    /// Sites by increasing distance (min of both directions; 0 at the same location).
    neighbours: Vec<Vec<u32>>,
    /// Cheapest out-and-back time from any depot, for the far / close insertion orders.
    home: Vec<f64>,
    /// Vehicles by increasing cost of a greedy tour that serves every site alone.
    solo: Vec<usize>,
}

impl<'a> Context<'a> {
    fn new(model: &'a Model) -> Self {
        let s = model.s;
        let keep = MAX_NEIGHBOURS.min(s.saturating_sub(1));
        let neighbours = (0..s as u32)
            .map(|a| {
                let mut others: Vec<(f64, u32)> = (0..s as u32)
                    .filter(|&b| b != a)
                    .map(|b| {
                        let key = if model.same_place(a, b) {
                            0.0
                        } else {
                            model.c(a, b).min(model.c(b, a))
                        };
                        (key, b)
                    })
                    .collect();
                others.sort_by(|x, y| x.0.total_cmp(&y.0).then(x.1.cmp(&y.1)));
                others.truncate(keep);
                others.into_iter().map(|(_, b)| b).collect()
            })
            .collect();
        let home: Vec<f64> = (0..s as u32)
            .map(|a| {
                (0..model.v)
                    .map(|k| model.c(model.depot(k), a) + model.c(a, model.depot(k)))
                    .fold(f64::INFINITY, f64::min)
            })
            .collect();
        let mut far_first: Vec<u32> = (0..s as u32).collect();
        far_first.sort_by(|a, b| {
            home[*b as usize]
                .total_cmp(&home[*a as usize])
                .then(a.cmp(b))
        });
        // Single-vehicle starts only make sense where one vehicle may serve everything.
        let solo_vehicles = if model.objective == Objective::FleetHours {
            model.v
        } else {
            0
        };
        let mut solo: Vec<(f64, usize)> = (0..solo_vehicles)
            .map(|k| {
                let mut sol = Sol::empty(model);
                recreate(
                    model,
                    &mut sol,
                    &far_first,
                    Some(k),
                    &mut Blink::never(),
                    None,
                );
                (sol.total, k)
            })
            .collect();
        solo.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        Context {
            model,
            neighbours,
            home,
            solo: solo.into_iter().map(|(_, k)| k).collect(),
        }
    }
}

/// Runs every restart and returns the best routes (depot sentinels included).
pub(crate) fn solve_model(model: &Model, opts: &SolverOptions, deadline: Instant) -> Vec<Vec<u32>> {
    let ctx = Context::new(model);
    let mut ls = LsBuffers::default();
    let mut best: Option<Sol> = None;
    for r in 0..opts.restarts.max(1) {
        if r > 0 && (ls.work >= opts.max_work || Instant::now() >= deadline) {
            break;
        }
        let mut rng = ChaCha8Rng::seed_from_u64(restart_seed(opts.seed, r as u64));
        // Which vehicles serve the sites is the stickiest decision (a whole tour rarely moves
        // to another vehicle step by step), so restarts after the first begin from one
        // vehicle serving everything, the most promising vehicles first.
        let only = (r > 0 && ctx.solo.len() > 1).then(|| ctx.solo[(r - 1) % ctx.solo.len()]);
        let budget = Budget {
            iterations: opts.max_iterations,
            work: opts.max_work,
            deadline,
        };
        let sol = anneal(&ctx, only, &budget, &mut rng, &mut ls);
        if best.as_ref().is_none_or(|b| sol.total < b.total) {
            best = Some(sol);
        }
    }
    match best {
        Some(b) => b.routes,
        None => Sol::empty(model).routes,
    }
}

/// Seed of restart r: splitmix64 of the pair, so that nearby seeds give unrelated streams.
fn restart_seed(seed: u64, r: u64) -> u64 {
    marvin_base::seed::splitmix64(seed ^ r.wrapping_mul(marvin_base::seed::GOLDEN))
}

/// How long a restart may search: `iterations` annealing steps, while the work of the whole
/// solve (`LsBuffers::work`, over all restarts) stays under `work` and the clock before the
/// safety net's `deadline`.
struct Budget {
    iterations: usize,
    work: u64,
    deadline: Instant,
}

/// What recreate's insertion of `sites` sites costs in work: each looks at every position.
fn insertion_work(model: &Model, sites: usize) -> u64 {
    (sites * (model.s + 2 * model.v)) as u64
}

/// One restart: construction (into vehicle `only` if given), local search, then annealed ruin
/// and recreate.
fn anneal(
    ctx: &Context,
    only: Option<usize>,
    budget: &Budget,
    rng: &mut ChaCha8Rng,
    ls: &mut LsBuffers,
) -> Sol {
    let model = ctx.model;
    let mut cur = Sol::empty(model);
    let mut order: Vec<u32> = (0..model.s as u32).collect();
    order.shuffle(rng);
    let mut blink = Blink::new(rng);
    recreate(model, &mut cur, &order, only, &mut blink, Some(rng));
    ls.work += insertion_work(model, order.len());
    cur.recompute(model);
    local_search::improve(model, &mut cur, ls);
    anneal_from(ctx, cur, &mut blink, budget, rng, ls)
}

/// Warm start: the given routes (site indices per vehicle, every site once), improved by local
/// search and then `opts.max_iterations` annealed ruin-and-recreate steps, one restart.
pub(crate) fn improve_routes(
    model: &Model,
    routes: &[Vec<usize>],
    opts: &SolverOptions,
    deadline: Instant,
) -> Vec<Vec<u32>> {
    let ctx = Context::new(model);
    let mut ls = LsBuffers::default();
    let mut rng = ChaCha8Rng::seed_from_u64(restart_seed(opts.seed, 0));
    let mut cur = Sol::empty(model);
    for (k, r) in routes.iter().enumerate().take(model.v) {
        let depot = model.depot(k);
        cur.routes[k] = std::iter::once(depot)
            .chain(r.iter().map(|&x| x as u32))
            .chain(std::iter::once(depot))
            .collect();
    }
    cur.recompute(model);
    local_search::improve(model, &mut cur, &mut ls);
    let mut blink = Blink::new(&mut rng);
    let budget = Budget {
        iterations: opts.max_iterations,
        work: opts.max_work,
        deadline,
    };
    anneal_from(&ctx, cur, &mut blink, &budget, &mut rng, &mut ls).routes
}

/// The annealed ruin-and-recreate loop from a solution already through local search.
fn anneal_from(
    ctx: &Context,
    mut cur: Sol,
    blink: &mut Blink,
    budget: &Budget,
    rng: &mut ChaCha8Rng,
    ls: &mut LsBuffers,
) -> Sol {
    let iterations = budget.iterations;
    let model = ctx.model;
    let avg_leg = (cur.total / (model.s + 1) as f64).max(f64::MIN_POSITIVE);
    let (t0, t1) = (T_START * avg_leg, T_END * avg_leg);
    let mut best = cur.clone();
    let mut cand = cur.clone();
    let mut place = Vec::new();
    locate(&cur, &mut place, model.s);
    let mut removed = Vec::new();
    let mut ruined = vec![false; model.v];
    for it in 0..iterations {
        if it > 0
            && (ls.work >= budget.work
                || (it % CLOCK_EVERY == 0 && Instant::now() >= budget.deadline))
        {
            break;
        }
        let temperature = t0 * (t1 / t0).powf(it as f64 / iterations as f64);
        cand.clone_from(&cur);
        ruin(ctx, &mut cand, &place, &mut ruined, &mut removed, rng);
        sort_for_insertion(ctx, &mut removed, rng);
        recreate(model, &mut cand, &removed, None, blink, Some(rng));
        ls.work += insertion_work(model, removed.len());
        cand.recompute(model);
        // 1 - U lies in (0, 1], so the threshold is finite and never negative.
        let threshold = -temperature * (1.0 - rng.random::<f64>()).ln();
        if cand.total < cur.total + threshold {
            std::mem::swap(&mut cur, &mut cand);
            if cur.total < best.total {
                local_search::improve(model, &mut cur, ls);
                best.clone_from(&cur);
            }
            locate(&cur, &mut place, model.s);
        }
    }
    best
}

/// `place[site]` = (route, position) in `sol`.
fn locate(sol: &Sol, place: &mut Vec<(u32, u32)>, sites: usize) {
    place.clear();
    place.resize(sites, (0, 0));
    for (k, r) in sol.routes.iter().enumerate() {
        for (p, &x) in r.iter().enumerate().take(r.len() - 1).skip(1) {
            place[x as usize] = (k as u32, p as u32);
        }
    }
}

/// Removes strings of visits from routes close to a random seed site; `place` describes `sol`
/// before the call (each route is ruined at most once, so its positions stay valid).
fn ruin(
    ctx: &Context,
    sol: &mut Sol,
    place: &[(u32, u32)],
    ruined: &mut [bool],
    removed: &mut Vec<u32>,
    rng: &mut ChaCha8Rng,
) {
    removed.clear();
    ruined.iter_mut().for_each(|r| *r = false);
    let used = sol.routes.iter().filter(|r| r.len() > 2).count().max(1);
    let avg_len = ctx.model.s as f64 / used as f64;
    let max_string = MAX_STRING.min(avg_len);
    let max_strings = 4.0 * AVG_REMOVED / (1.0 + max_string) - 1.0;
    let strings = (rng.random_range(1.0..max_strings.max(1.0) + 1.0) as usize).max(1);
    let seed = rng.random_range(0..ctx.model.s) as u32;
    let mut done = 0;
    for &site in std::iter::once(&seed).chain(&ctx.neighbours[seed as usize]) {
        if done >= strings {
            break;
        }
        let (k, pos) = place[site as usize];
        let k = k as usize;
        if ruined[k] {
            continue;
        }
        ruined[k] = true;
        done += 1;
        let route = &mut sol.routes[k];
        let len = route.len() - 2;
        let cap = (max_string.min(len as f64)).max(1.0);
        let l = (rng.random_range(1.0..cap + 1.0) as usize).clamp(1, len);
        let pos = pos as usize;
        if l < len && rng.random::<f64>() < SPLIT_RATE {
            let mut keep = 1;
            while l + keep < len && rng.random::<f64>() < SPLIT_GROW {
                keep += 1;
            }
            let window = l + keep;
            let start = string_start(pos, window, len, rng);
            let kept_at = start + rng.random_range(0..=l);
            let mut out = Vec::with_capacity(window);
            for (i, &x) in route[start..start + window].iter().enumerate() {
                let p = start + i;
                if p < kept_at || p >= kept_at + keep {
                    removed.push(x);
                } else {
                    out.push(x);
                }
            }
            route.splice(start..start + window, out);
        } else {
            let start = string_start(pos, l, len, rng);
            removed.extend(route.drain(start..start + l));
        }
    }
}

/// Random first position (1-based among the route's `len` sites) of a string of `l` sites that
/// contains position `pos`.
fn string_start(pos: usize, l: usize, len: usize, rng: &mut ChaCha8Rng) -> usize {
    let lo = pos.saturating_sub(l - 1).max(1);
    let hi = pos.min(len + 1 - l);
    rng.random_range(lo..=hi.max(lo))
}

/// Orders the removed sites: random (4 in 7), farthest from home first (2 in 7), closest first.
fn sort_for_insertion(ctx: &Context, removed: &mut [u32], rng: &mut ChaCha8Rng) {
    match rng.random_range(0..7) {
        0..=3 => removed.shuffle(rng),
        4 | 5 => removed.sort_by(|a, b| {
            ctx.home[*b as usize]
                .total_cmp(&ctx.home[*a as usize])
                .then(a.cmp(b))
        }),
        _ => removed.sort_by(|a, b| {
            ctx.home[*a as usize]
                .total_cmp(&ctx.home[*b as usize])
                .then(a.cmp(b))
        }),
    }
}

/// Skips insertion positions with probability [`BLINK_RATE`]: a geometric countdown to the next
/// skip instead of one random draw per position.
struct Blink {
    left: u64,
}

impl Blink {
    fn new(rng: &mut ChaCha8Rng) -> Self {
        Blink {
            left: Self::draw(rng),
        }
    }

    /// Never skips (deterministic insertion).
    fn never() -> Self {
        Blink { left: u64::MAX }
    }

    fn draw(rng: &mut ChaCha8Rng) -> u64 {
        let u = 1.0 - rng.random::<f64>();
        (u.ln() / (1.0 - BLINK_RATE).ln()) as u64
    }

    /// True when this position is skipped.
    #[inline]
    fn skip(&mut self, rng: &mut Option<&mut ChaCha8Rng>) -> bool {
        if self.left == 0 {
            if let Some(rng) = rng {
                self.left = Self::draw(rng);
            }
            true
        } else {
            self.left -= 1;
            false
        }
    }
}

/// Greedy cheapest insertion of `sites`, in order, into every route or only route `only`, with
/// blinks; each position is priced by its change of the search key, and under the balance rule
/// a route only grows while the others can still reach their share. Route costs are updated
/// incrementally (the caller recomputes them exactly afterwards).
fn recreate(
    model: &Model,
    sol: &mut Sol,
    sites: &[u32],
    only: Option<usize>,
    blink: &mut Blink,
    mut rng: Option<&mut ChaCha8Rng>,
) {
    for &x in sites {
        let top = model.minmax().then(|| TopFinish::new(model, &sol.cost));
        let may_grow = |k: usize, routes: &[Vec<u32>]| match model.balance {
            None => true,
            Some(b) => {
                let full = routes.iter().filter(|r| r.len() - 2 == b.hi).count();
                b.may_grow(routes[k].len() - 2, full)
            }
        };
        // (search-key change, route, position, route-cost change)
        let mut best = (f64::INFINITY, 0usize, 0usize, 0.0);
        for (k, r) in sol.routes.iter().enumerate() {
            if only.is_some_and(|o| o != k) || !may_grow(k, &sol.routes) {
                continue;
            }
            // Under makespan the key of growing route k by `delta` is
            // max(others, finish_k + delta) - old max + ε·delta; the first two terms depend on
            // the route alone.
            let (others, finish, old_max) = match &top {
                Some(t) => (t.max_except(k, k), sol.cost[k] + model.offset[k], t.max()),
                None => (0.0, 0.0, 0.0),
            };
            for (p, w) in r.windows(2).enumerate() {
                if blink.skip(&mut rng) {
                    continue;
                }
                let delta = model.c(w[0], x) + model.c(x, w[1]) - model.c(w[0], w[1]);
                let key = if top.is_some() {
                    others.max(finish + delta) - old_max + MAKESPAN_TIE * delta
                } else {
                    delta
                };
                if key < best.0 {
                    best = (key, k, p + 1, delta);
                }
            }
        }
        if !best.0.is_finite() {
            // Every position blinked (tiny instance): take the first one of the first route
            // that may grow (there always is one while sites are left to insert).
            let k = (0..sol.routes.len())
                .find(|&k| only.is_none_or(|o| o == k) && may_grow(k, &sol.routes))
                .unwrap_or(0);
            let r = &sol.routes[k];
            let delta = model.c(r[0], x) + model.c(x, r[1]) - model.c(r[0], r[1]);
            best = (delta, k, 1, delta);
        }
        let (_, k, p, delta) = best;
        sol.routes[k].insert(p, x);
        sol.cost[k] += delta;
        sol.total = model.score(&sol.cost);
    }
}
