//! The tour solver against exact optima on small regions of real cities, plus its contracts:
//! objective recomputation, coverage, determinism and input checks.

use marvin::dataset::apsp::{all_pairs, Method};
use marvin::dataset::sampler::{draw, Buffers, CityIndex};
use marvin::dataset::Edge;
use marvin::graph::{import, road::RoadOptions};
use marvin::solver::{
    check_routes, route_cost, shortest_cycles, solve, solve_exact, tour_cost, Instance,
    SolverOptions, Tours, EXACT_MAX_SITES,
};
use marvin::Error;
use nalgebra::DMatrix;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::Path;
use std::time::Duration;

fn city(name: &str) -> CityIndex {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("networks")
        .join(name);
    let g = import(&path, RoadOptions::default()).expect("shipped extract imports");
    CityIndex::new(&g.graph)
}

/// Travel times of a strongly connected region of `min..=max` segments, with random congestion
/// (1x to 4x) so that costs are asymmetric beyond what one-way streets give.
fn region(
    city: &CityIndex,
    min: usize,
    max: usize,
    rng: &mut ChaCha8Rng,
) -> (DMatrix<f64>, Vec<f64>) {
    let mut buf = Buffers::new(city.len());
    let d = (0..1000)
        .find_map(|_| draw(city, min, max, rng, &mut buf))
        .expect("the city has regions of this size");
    let n = d.nodes.len();
    let slow: Vec<f64> = (0..n).map(|_| rng.random_range(1.0..4.0)).collect();
    let mut edges = Vec::new();
    let mut out = vec![Vec::new(); n];
    for (i, &g) in d.nodes.iter().enumerate() {
        for &(t, w) in &city.out[g as usize] {
            if let Ok(j) = d.nodes.binary_search(&t) {
                let weight_s = w * slow[j];
                edges.push(Edge {
                    from: i as u32,
                    to: j as u32,
                    weight_s,
                });
                out[i].push((j, weight_s));
            }
        }
    }
    let cost = all_pairs(n, &edges, Method::Auto).dist;
    let cycle = shortest_cycles(&cost, &out).expect("adjacency matches the matrix");
    (cost, cycle)
}

/// A random small instance: some segments of the region with 1–3 passes each (at most
/// `max_sites` sites), starts drawn among the region's segments, often on a site.
fn small_instance(city: &CityIndex, max_sites: usize, rng: &mut ChaCha8Rng) -> Instance {
    let (cost, cycle) = region(city, 3, 12, rng);
    let n = cycle.len();
    let vehicles = rng.random_range(1..=3.min(n));
    let mut locs: Vec<usize> = (0..n).collect();
    locs.shuffle(rng);
    let starts = locs[..vehicles].to_vec();
    locs.shuffle(rng);
    let mut sites = Vec::new();
    for &l in &locs {
        let passes = rng.random_range(1..=3);
        for _ in 0..passes {
            if sites.len() < max_sites {
                sites.push(l);
            }
        }
    }
    if rng.random_bool(0.5) && sites.len() < max_sites {
        sites.push(starts[0]);
    }
    Instance::new(cost, cycle, starts, sites).expect("well-formed instance")
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-9 * a.abs().max(b.abs()).max(1.0)
}

fn check(inst: &Instance, t: &Tours) {
    check_routes(inst, &t.routes).expect("every site visited exactly once");
    assert!(
        close(tour_cost(inst, &t.routes), t.cost),
        "reported cost is the objective"
    );
}

#[test]
fn heuristic_matches_exact_optimum_on_real_regions() {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let mut count = 0;
    let mut repeated = 0;
    let mut at_start = 0;
    for name in ["bautzen.osm.pbf", "aberdeen.osm.pbf"] {
        let c = city(name);
        for _ in 0..120 {
            let max_sites = rng.random_range(1..=EXACT_MAX_SITES);
            let inst = small_instance(&c, max_sites, &mut rng);
            let mut seen = inst.sites.clone();
            seen.sort_unstable();
            repeated += usize::from(seen.windows(2).any(|w| w[0] == w[1]));
            at_start += usize::from(inst.sites.iter().any(|s| inst.starts.contains(s)));
            let exact = solve_exact(&inst).expect("valid").expect("small enough");
            check(&inst, &exact);
            let opts = SolverOptions::for_size(inst.sites.len()).with_seed(count);
            let heur = solve(&inst, &opts).expect("valid");
            check(&inst, &heur);
            assert!(
                close(heur.cost, exact.cost),
                "{name} instance {count}: heuristic {} vs optimum {} (starts {:?}, sites {:?})",
                heur.cost,
                exact.cost,
                inst.starts,
                inst.sites
            );
            count += 1;
        }
    }
    assert!(count >= 200);
    assert!(
        repeated >= 50,
        "only {repeated} instances with repeated sites"
    );
    assert!(
        at_start >= 50,
        "only {at_start} instances with a site at a start"
    );
}

/// Every assignment of sites to vehicles and every visiting order, for a handful of sites.
fn brute_force(inst: &Instance) -> f64 {
    fn rec(inst: &Instance, left: &mut Vec<usize>, routes: &mut Vec<Vec<usize>>, best: &mut f64) {
        if left.is_empty() {
            *best = best.min(tour_cost(inst, routes));
            return;
        }
        for i in 0..left.len() {
            let s = left.swap_remove(i);
            for k in 0..routes.len() {
                for p in 0..=routes[k].len() {
                    routes[k].insert(p, s);
                    rec(inst, left, routes, best);
                    routes[k].remove(p);
                }
            }
            left.push(s);
            let last = left.len() - 1;
            left.swap(i, last);
        }
    }
    let mut best = f64::INFINITY;
    let mut left: Vec<usize> = (0..inst.sites.len()).collect();
    rec(
        inst,
        &mut left,
        &mut vec![Vec::new(); inst.starts.len()],
        &mut best,
    );
    best
}

#[test]
fn exact_solver_matches_brute_force() {
    let c = city("bautzen.osm.pbf");
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    for i in 0..40 {
        let inst = small_instance(&c, 1 + i % 5, &mut rng);
        let exact = solve_exact(&inst).expect("valid").expect("small");
        check(&inst, &exact);
        let brute = brute_force(&inst);
        assert!(
            close(exact.cost, brute),
            "instance {i}: {} vs {brute}",
            exact.cost
        );
    }
}

#[test]
fn larger_instances_are_covered_and_deterministic() {
    let c = city("aberdeen.osm.pbf");
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    for vehicles in [1, 2, 5] {
        let (cost, cycle) = region(&c, 20, 30, &mut rng);
        let n = cycle.len();
        let mut starts: Vec<usize> = (0..n).collect();
        starts.shuffle(&mut rng);
        starts.truncate(vehicles);
        let sites: Vec<usize> = (0..n)
            .flat_map(|v| std::iter::repeat_n(v, 1 + v % 3))
            .collect();
        let inst = Instance::new(cost, cycle, starts, sites).expect("valid");
        let opts = SolverOptions::for_size(inst.sites.len()).with_seed(5);
        let a = solve(&inst, &opts).expect("valid");
        check(&inst, &a);
        let b = solve(
            &inst,
            &SolverOptions {
                time_limit: Duration::from_secs(600),
                ..opts.clone()
            },
        )
        .expect("valid");
        assert_eq!(a, b, "same seed and budget give the same tours");
        assert!(solve_exact(&inst).expect("valid").is_none());
    }
}

#[test]
fn trivial_instances() {
    let cost = DMatrix::from_row_slice(3, 3, &[0.0, 1.0, 2.0, 2.0, 0.0, 1.0, 1.0, 2.0, 0.0]);
    let cycle = vec![3.0, 3.0, 3.0];
    // No sites: nobody moves.
    let none = Instance::new(cost.clone(), cycle.clone(), vec![0, 1], vec![]).expect("valid");
    let t = solve(&none, &SolverOptions::default()).expect("valid");
    assert_eq!(t.routes, vec![Vec::<usize>::new(), Vec::new()]);
    assert_eq!(t.cost, 0.0);
    assert_eq!(
        solve_exact(&none).expect("valid").map(|t| t.cost),
        Some(0.0)
    );
    // Two passes of the start: leave and come back in twice, then the vehicle is home already.
    let own = Instance::new(cost.clone(), cycle.clone(), vec![2], vec![2, 2]).expect("valid");
    let t = solve(&own, &SolverOptions::default()).expect("valid");
    assert_eq!(t.cost, 6.0);
    assert_eq!(route_cost(&own, 0, &[0]), 3.0);
    // A ring 0 -> 1 -> 2 -> 0 of unit legs: one vehicle drives it once.
    let ring = Instance::new(cost, cycle, vec![0, 2], vec![1, 2, 0]).expect("valid");
    let t = solve(&ring, &SolverOptions::default()).expect("valid");
    check(&ring, &t);
    let exact = solve_exact(&ring).expect("valid").expect("small");
    assert!(close(t.cost, exact.cost));
    const { assert!(EXACT_MAX_SITES >= 9) };
}

#[test]
fn shortest_cycles_take_the_best_way_back() {
    // 0 <-> 1 (weights = time to enter the target), 1 -> 2 -> 0.
    let out = vec![vec![(1, 1.0)], vec![(0, 5.0), (2, 1.0)], vec![(0, 5.0)]];
    let cost = DMatrix::from_row_slice(3, 3, &[0.0, 1.0, 2.0, 5.0, 0.0, 1.0, 5.0, 6.0, 0.0]);
    let c = shortest_cycles(&cost, &out).expect("shapes match");
    assert_eq!(c, vec![6.0, 6.0, 7.0]);
    assert!(matches!(
        shortest_cycles(&cost, &out[..2]),
        Err(Error::Invalid(_))
    ));
    assert!(matches!(
        shortest_cycles(&cost, &[vec![(7, 1.0)], vec![], vec![]]),
        Err(Error::Invalid(_))
    ));
}

#[test]
fn bad_inputs_are_errors() {
    let cost = DMatrix::from_element(2, 2, 1.0);
    let ok = |starts: Vec<usize>, sites: Vec<usize>| Instance {
        cost: cost.clone(),
        cycle: vec![2.0, 2.0],
        starts,
        sites,
    };
    let opts = SolverOptions::default();
    let invalid = |inst: &Instance| {
        let msg = match solve(inst, &opts) {
            Err(Error::Invalid(m)) => m,
            other => panic!("expected Error::Invalid, got {other:?}"),
        };
        assert!(matches!(solve_exact(inst), Err(Error::Invalid(_))));
        msg
    };
    assert!(invalid(&ok(vec![2], vec![0])).contains("start 2"));
    assert!(invalid(&ok(vec![0], vec![5])).contains("site 0"));
    assert!(invalid(&ok(vec![], vec![0])).contains("no vehicle"));
    let mut wrong = ok(vec![0], vec![1]);
    wrong.cycle.pop();
    assert!(invalid(&wrong).contains("cycle"));
    let mut wrong = ok(vec![0], vec![1]);
    wrong.cost = DMatrix::from_element(2, 3, 1.0);
    assert!(invalid(&wrong).contains("square"));
    let mut wrong = ok(vec![0], vec![1]);
    wrong.cost[(0, 1)] = f64::INFINITY;
    assert!(invalid(&wrong).contains("finite"));
    let mut wrong = ok(vec![0], vec![1]);
    wrong.cost[(1, 0)] = f64::NAN;
    assert!(invalid(&wrong).contains("finite"));
    // An unreachable cycle only matters where two visits share the location.
    let mut lone = ok(vec![0], vec![1]);
    lone.cycle[1] = f64::INFINITY;
    assert!(solve(&lone, &opts).is_ok());
    lone.sites.push(1);
    assert!(invalid(&lone).contains("finite"));
    let inst = ok(vec![0], vec![1]);
    assert!(check_routes(&inst, &[vec![1]]).is_err());
    assert!(check_routes(&inst, &[vec![0, 0]]).is_err());
    assert!(check_routes(&inst, &[vec![]]).is_err());
    assert!(check_routes(&inst, &[vec![0], vec![]]).is_err());
    assert!(check_routes(&inst, &[vec![0]]).is_ok());
}
