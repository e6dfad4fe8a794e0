//! The toy TSP of paper Table 5: 25 uniform points in the unit square, one agent.
//!
//! The environment charges the time of the segment entered, not of the edge, so a complete
//! graph of points would make every visiting order cost the same. The network still reads the
//! geometry from its inputs (edge weights W and the dense distance matrix A, both Euclidean
//! here), and with equal node times every drive is the direct edge, so the environment's route
//! is exactly the visiting order; the tour length is then measured in the plane. A unit of
//! length is one "hour" in the tables, like the paper's cost column.

use super::experiments::{self, not_run};
use super::{paper, Ctx, Section};
use crate::dataset::Edge;
use crate::env::graph::EnvGraph;
use crate::env::{Env, EpisodeSetup, Execution};
use crate::error::Result;
use crate::model::{Marvin, MarvinPolicy, PolicyOptions};
use crate::solver::{self, Instance, SolverOptions};
use crate::traffic::Congestion;
use nalgebra::DMatrix;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::time::Instant;

/// Points per instance.
pub const POINTS: usize = 25;

/// `n` uniform points in the unit square.
pub fn points(n: usize, seed: u64) -> Vec<[f64; 2]> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|_| [rng.random::<f64>(), rng.random::<f64>()])
        .collect()
}

/// Euclidean distances.
pub fn distances(p: &[[f64; 2]]) -> DMatrix<f64> {
    DMatrix::from_fn(p.len(), p.len(), |i, j| {
        ((p[i][0] - p[j][0]).powi(2) + (p[i][1] - p[j][1]).powi(2)).sqrt()
    })
}

/// Length of the closed tour through `order` (back to its first point).
pub fn tour_length(d: &DMatrix<f64>, order: &[usize]) -> f64 {
    if order.len() < 2 {
        return 0.0;
    }
    let mut s: f64 = order.windows(2).map(|w| d[(w[0], w[1])]).sum();
    s += d[(order[order.len() - 1], order[0])];
    s
}

/// Nearest neighbour from `start`.
pub fn nearest_neighbour(d: &DMatrix<f64>, start: usize) -> Vec<usize> {
    let n = d.nrows();
    let mut seen = vec![false; n];
    let mut order = vec![start];
    seen[start] = true;
    let mut cur = start;
    for _ in 1..n {
        let next = (0..n)
            .filter(|&v| !seen[v])
            .min_by(|&a, &b| d[(cur, a)].total_cmp(&d[(cur, b)]));
        let Some(next) = next else { break };
        seen[next] = true;
        order.push(next);
        cur = next;
    }
    order
}

/// Which point an insertion heuristic adds next.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Insertion {
    /// A random remaining point.
    Random,
    /// The remaining point closest to the tour.
    Nearest,
    /// The remaining point farthest from the tour.
    Farthest,
}

/// Insertion heuristic: grow a tour from point 0, adding the chosen point at its cheapest
/// position.
pub fn insertion(d: &DMatrix<f64>, rule: Insertion, seed: u64) -> Vec<usize> {
    let n = d.nrows();
    if n == 0 {
        return Vec::new();
    }
    let mut tour = vec![0usize];
    let mut rest: Vec<usize> = (1..n).collect();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rest.shuffle(&mut rng);
    // Distance of each remaining point to the tour, kept up to date as points are added.
    let mut to_tour: Vec<f64> = (0..n).map(|v| d[(0, v)]).collect();
    while !rest.is_empty() {
        let pick = match rule {
            Insertion::Random => rest.len() - 1,
            Insertion::Nearest => (0..rest.len())
                .min_by(|&a, &b| to_tour[rest[a]].total_cmp(&to_tour[rest[b]]))
                .unwrap_or(0),
            Insertion::Farthest => (0..rest.len())
                .max_by(|&a, &b| to_tour[rest[a]].total_cmp(&to_tour[rest[b]]))
                .unwrap_or(0),
        };
        let v = rest.swap_remove(pick);
        let m = tour.len();
        let best = (0..m)
            .min_by(|&i, &j| {
                let c = |i: usize| {
                    let (a, b) = (tour[i], tour[(i + 1) % m]);
                    d[(a, v)] + d[(v, b)] - d[(a, b)]
                };
                c(i).total_cmp(&c(j))
            })
            .unwrap_or(0);
        tour.insert(best + 1, v);
        for &u in &rest {
            to_tour[u] = to_tour[u].min(d[(v, u)]);
        }
    }
    tour
}

/// The best tour the oracle solver finds (multi-restart ruin-and-recreate).
pub fn optimum(d: &DMatrix<f64>, seed: u64) -> Result<(Vec<usize>, f64)> {
    let n = d.nrows();
    // No two sites share a location, so the shortest-cycle times are never read.
    let inst = Instance::new(d.clone(), vec![1e9; n], vec![0], (1..n).collect())?;
    let mut opts = SolverOptions::for_size(n).with_seed(seed);
    opts.restarts = 10;
    opts.max_iterations = 20_000;
    let t = solver::solve(&inst, &opts)?;
    let mut order = vec![0];
    order.extend(t.routes[0].iter().map(|&s| inst.sites[s]));
    Ok((order, t.cost))
}

/// The complete graph of the points as an environment graph: Euclidean edge weights (scaled
/// to seconds, one unit = one hour), equal node times.
pub fn env_graph(d: &DMatrix<f64>) -> EnvGraph {
    let n = d.nrows();
    let mut edges = Vec::new();
    for i in 0..n {
        for j in 0..n {
            if i != j {
                edges.push(Edge {
                    from: i as u32,
                    to: j as u32,
                    weight_s: d[(i, j)] * 3600.0,
                });
            }
        }
    }
    let dist = DMatrix::from_fn(n, n, |i, j| d[(i, j)] * 3600.0);
    EnvGraph::from_parts(
        n,
        &edges,
        vec![1.0; n],
        vec![1.0; n],
        vec![1.0; n],
        vec![1; n],
        Some(dist),
    )
}

/// One rollout of the network from `start`: greedy, or sampled with `seed`.
pub fn rollout(
    model: &Marvin,
    g: &EnvGraph,
    d: &DMatrix<f64>,
    start: usize,
    sample: Option<u64>,
) -> Result<(Vec<usize>, f64)> {
    let setup = EpisodeSetup {
        starts: vec![start],
        passes: vec![1; g.n],
        congestion: Congestion::free_flow(g.n),
    };
    let mut p = MarvinPolicy::new(
        model.clone(),
        PolicyOptions {
            name: "marvin".into(),
            sample: sample.is_some(),
            seed: sample.unwrap_or(0),
            ..PolicyOptions::default()
        },
    );
    let r = Env::new(g, setup)?.run(&mut p, Execution::Async)?;
    // Every drive is one direct edge (equal node times), so the route is the visiting order;
    // the first visit of each point is kept in case a tie ever routes through another point.
    let mut seen = vec![false; g.n];
    let order: Vec<usize> = r.routes[0]
        .iter()
        .copied()
        .filter(|&v| !std::mem::replace(&mut seen[v], true))
        .collect();
    let len = tour_length(d, &order);
    Ok((order, len))
}

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
struct Row {
    method: String,
    cost: f64,
    gap: f64,
    runtime_ms: f64,
}

/// Section 7 of the report: run every method on each instance, average, and set the means
/// beside the paper's table.
pub fn section(ctx: &Ctx<'_>) -> Result<Section> {
    let n_inst = ctx.sizes.tsp_instances;
    if n_inst == 0 {
        return Ok(not_run("no instances requested".into()));
    }
    let net = ctx.pool.best_marvin();
    let bar = ctx.bar("toy TSP");
    bar.set_length(n_inst as u64);
    let names = method_names(ctx, net.is_some());
    let mut sums = vec![(0.0f64, 0.0f64); names.len()];
    for i in 0..n_inst {
        run_instance(ctx, net.map(|(_, n)| &n.model), i, &mut sums)?;
        bar.inc(1);
    }
    bar.finish_and_clear();
    let rows = mean_rows(&names, &sums, n_inst);
    let mut md = intro(ctx, net.map(|(n, _)| n), n_inst);
    md.push_str(&table(&rows));
    if net.is_none() {
        md.push_str(&format!(
            "\nMARVIN rows not run: {}.\n",
            ctx.pool
                .why_missing("marvin-rl")
                .unwrap_or_else(|| "no MARVIN weights".into())
        ));
    }
    Ok(experiments::section(
        md,
        Vec::new(),
        serde_json::to_value(&rows).unwrap_or_default(),
    ))
}

/// The rows of the table, in the order [`run_instance`] fills them: the oracle, the three
/// insertions, nearest neighbour, then the MARVIN variants where there are weights.
fn method_names(ctx: &Ctx<'_>, with_marvin: bool) -> Vec<String> {
    let mut names: Vec<String> = [
        "Oracle solver (best of 10 restarts)",
        "Random insertion",
        "Nearest insertion",
        "Farthest insertion",
        "Nearest neighbour",
    ]
    .map(String::from)
    .to_vec();
    if with_marvin {
        names.push("MARVIN".into());
        names.push("MARVIN (SS)".into());
        names.push(format!(
            "MARVIN (SS + SP, {} samples)",
            ctx.sizes.tsp_samples
        ));
    }
    names
}

/// Solves instance `i` with every method, adding each tour length and runtime (ms) to its
/// row of `sums`.
fn run_instance(
    ctx: &Ctx<'_>,
    model: Option<&Marvin>,
    i: usize,
    sums: &mut [(f64, f64)],
) -> Result<()> {
    let seed = crate::train::mix(ctx.cfg.seed, 0x75b, i as u64);
    let p = points(POINTS, seed);
    let d = distances(&p);
    let mut add = |k: usize, t: Instant, len: f64| {
        sums[k].0 += len;
        sums[k].1 += t.elapsed().as_secs_f64() * 1e3;
    };
    let t = Instant::now();
    let (_, opt) = optimum(&d, seed)?;
    add(0, t, opt);
    for (k, rule) in [Insertion::Random, Insertion::Nearest, Insertion::Farthest]
        .into_iter()
        .enumerate()
    {
        let t = Instant::now();
        let tour = insertion(&d, rule, seed);
        add(1 + k, t, tour_length(&d, &tour));
    }
    let t = Instant::now();
    let nn = nearest_neighbour(&d, 0);
    add(4, t, tour_length(&d, &nn));
    if let Some(model) = model {
        let g = env_graph(&d);
        let t = Instant::now();
        let (_, greedy) = rollout(model, &g, &d, 0, None)?;
        add(5, t, greedy);
        // Self-start: a closed tour does not depend on where it starts, so the agent may
        // pick its start; we let it try every start greedily and keep the shortest tour.
        let t_ss = Instant::now();
        let mut best = f64::INFINITY;
        for s in 0..POINTS {
            best = best.min(rollout(model, &g, &d, s, None)?.1);
        }
        add(6, t_ss, best);
        // Sampling on top: sampled rollouts spread over the starts, best tour kept (its
        // runtime includes the self-start rollouts it builds on).
        let mut best_sp = best;
        for k in 0..ctx.sizes.tsp_samples {
            let s = rollout(
                model,
                &g,
                &d,
                k % POINTS,
                Some(crate::train::mix(seed, k as u64, 0x5a)),
            )?;
            best_sp = best_sp.min(s.1);
        }
        add(7, t_ss, best_sp);
    }
    Ok(())
}

/// Means over the instances; the gap is against the oracle's mean (the first row).
fn mean_rows(names: &[String], sums: &[(f64, f64)], n_inst: usize) -> Vec<Row> {
    let m = n_inst as f64;
    let opt = sums[0].0 / m;
    names
        .iter()
        .zip(sums)
        .map(|(name, s)| Row {
            method: name.clone(),
            cost: s.0 / m,
            gap: s.0 / m / opt - 1.0,
            runtime_ms: s.1 / m,
        })
        .collect()
}

/// The setting, the network used (`net`, by name) and what each method means.
fn intro(ctx: &Ctx<'_>, net: Option<&str>, n_inst: usize) -> String {
    format!(
        "Synthetic instances (not the test city): {POINTS} uniform points in the unit square, \
         one agent, complete graph · instances: {n_inst} · seed {} · cost = tour length. \
         MARVIN: {}. The reference is the oracle solver's best of 10 restarts (a strong \
         heuristic, optimal in practice at this size; the exact solver stops at {} sites). \
         Self-start (SS) = greedy rollouts from every start, shortest kept; SS + SP adds the \
         best of the sampled rollouts.\n\n",
        ctx.cfg.seed,
        net.map_or("no weights".into(), |n| format!(
            "`{n}`, {}",
            ctx.pool.origin(n)
        )),
        solver::EXACT_MAX_SITES
    )
}

/// Our rows beside the paper's: the paper names the oracle Concorde and drops the sample
/// count, so each row is matched on its name up to those.
fn table(rows: &[Row]) -> String {
    let mut md = format!(
        "| method | cost | gap | runtime (ms) | {0} cost | {0} gap | {0} runtime (ms) |\n|---|---|---|---|---|---|---|\n",
        paper::LABEL
    );
    for r in rows {
        let key = r.method.split(" (best").next().unwrap_or(&r.method);
        let key = if key.starts_with("MARVIN (SS + SP") {
            "MARVIN (SS + SP)"
        } else if key.starts_with("Oracle") {
            "Concorde (oracle)"
        } else {
            key
        };
        let p = paper::TABLE5
            .iter()
            .find(|x| x.0 == key)
            .map_or("– | – | –".into(), |x| {
                format!("{:.2} | {:.2}% | {}", x.1, x.2, x.3)
            });
        md.push_str(&format!(
            "| {} | {:.3} | {:.2}% | {:.2} | {p} |\n",
            r.method,
            r.cost,
            r.gap * 100.0,
            r.runtime_ms
        ));
    }
    md
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn heuristics_give_valid_tours_no_shorter_than_the_optimum() {
        let p = points(POINTS, 3);
        let d = distances(&p);
        let (opt_tour, opt) = optimum(&d, 1).unwrap();
        assert!((tour_length(&d, &opt_tour) - opt).abs() < 1e-9);
        for t in [
            nearest_neighbour(&d, 0),
            insertion(&d, Insertion::Random, 1),
            insertion(&d, Insertion::Nearest, 1),
            insertion(&d, Insertion::Farthest, 1),
        ] {
            let mut s = t.clone();
            s.sort_unstable();
            assert_eq!(s, (0..POINTS).collect::<Vec<_>>());
            assert!(tour_length(&d, &t) >= opt - 1e-9);
        }
    }
}
