//! The tour solver against exact optima on small regions of real cities, plus its contracts:
//! objective recomputation, coverage, determinism and input checks.

use marvin::dataset::apsp::{all_pairs, Method};
use marvin::dataset::sampler::{draw, Buffers, CityIndex};
use marvin::dataset::Edge;
use marvin::graph::{import, road::RoadOptions};
use marvin::objective::{Balance, Objective};
use marvin::solver::{
    check_routes, finish_times, makespan, objective_cost, route_cost, shortest_cycles, solve,
    solve_exact, tour_cost, Instance, SolverOptions, Tours, EXACT_MAX_SITES,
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
    check_routes(inst, &t.routes).expect("every site visited exactly once, balance kept");
    assert!(
        close(tour_cost(inst, &t.routes), t.cost),
        "reported cost is the sum"
    );
    assert!(
        close(makespan(inst, &t.routes), t.makespan),
        "reported makespan is the largest finishing time"
    );
}

/// The solver's search key of a solution (what both solvers minimise).
fn key(inst: &Instance, t: &Tours) -> f64 {
    let times: Vec<f64> = finish_times(inst, &t.routes);
    match inst.objective {
        // The sums leave out the constant time already spent.
        Objective::Makespan => inst.objective.search_key(&times),
        _ => tour_cost(inst, &t.routes),
    }
}

/// `paper` and `makespan` against the exact solver: the heuristic's search key equals the
/// optimum's, and under `paper` every route has its balanced share. Instances have two or three
/// vehicles; under `makespan` the vehicles also end elsewhere than they start and have time
/// already spent, as they do when the re-planner plans mid-episode.
#[test]
fn heuristic_matches_exact_optimum_for_every_objective() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let c = city("bautzen.osm.pbf");
    for objective in [Objective::Paper, Objective::Makespan] {
        let mut count = 0u64;
        let mut spread = 0;
        while count < 60 {
            let max_sites = rng.random_range(3..=10);
            let mut inst = small_instance(&c, max_sites, &mut rng);
            let n = inst.n_locations();
            if inst.starts.len() < 2 || inst.sites.len() < inst.starts.len() {
                continue;
            }
            inst = inst.with_objective(objective);
            if objective == Objective::Makespan && rng.random_bool(0.5) {
                let ends = (0..inst.starts.len())
                    .map(|_| rng.random_range(0..n))
                    .collect();
                let offsets = (0..inst.starts.len())
                    .map(|_| rng.random_range(0.0..120.0))
                    .collect();
                inst = inst.with_ends(ends).expect("in range");
                inst = inst.with_offsets(offsets).expect("finite");
            }
            let exact = solve_exact(&inst).expect("valid").expect("small enough");
            check(&inst, &exact);
            let opts = SolverOptions::for_instance(&inst).with_seed(count);
            let heur = solve(&inst, &opts).expect("valid");
            check(&inst, &heur);
            assert!(
                close(key(&inst, &heur), key(&inst, &exact)),
                "{objective} instance {count}: heuristic {} vs optimum {} (starts {:?}, sites {:?})",
                key(&inst, &heur),
                key(&inst, &exact),
                inst.starts,
                inst.sites
            );
            if objective == Objective::Paper {
                let b = Balance::new(inst.sites.len(), inst.starts.len());
                let lengths: Vec<usize> = heur.routes.iter().map(Vec::len).collect();
                assert!(b.holds(&lengths), "{lengths:?}");
            }
            let own = match objective {
                Objective::Makespan => heur.makespan,
                _ => heur.cost,
            };
            assert!(close(objective_cost(&inst, &heur.routes), own));
            spread += usize::from(heur.routes.iter().all(|r| !r.is_empty()));
            count += 1;
        }
        assert!(
            spread >= 30,
            "{objective}: only {spread} solutions use every vehicle"
        );
    }
}

/// Each objective's optimum is the cheapest of the three optima under that objective.
#[test]
fn each_objective_is_optimal_on_its_own_cost() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let c = city("aberdeen.osm.pbf");
    let mut tested = 0;
    while tested < 30 {
        let inst = small_instance(&c, 9, &mut rng);
        if inst.starts.len() < 2 || inst.sites.len() < 4 {
            continue;
        }
        let solved: Vec<(Objective, Instance, Tours)> = Objective::ALL
            .into_iter()
            .map(|o| {
                let i = inst.clone().with_objective(o);
                let t = solve_exact(&i).expect("valid").expect("small");
                (o, i, t)
            })
            .collect();
        for (o, i, t) in &solved {
            for (_, _, other) in &solved {
                if *o == Objective::Paper {
                    // The others need not keep the balance rule.
                    continue;
                }
                assert!(objective_cost(i, &t.routes) <= objective_cost(i, &other.routes) + 1e-6);
            }
        }
        // The unconstrained sum is a lower bound of the balanced one.
        assert!(solved[1].2.cost <= solved[0].2.cost + 1e-6);
        tested += 1;
    }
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

/// A work budget that binds before the iterations end stops the search at the same point on
/// every run, whatever the clock: a whole city's solve (where the work budget binds) is
/// repeatable. More work never finds worse tours than the same seed with less.
#[test]
fn a_binding_work_budget_gives_the_same_tours_on_every_run() {
    let c = city("aberdeen.osm.pbf");
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    let (cost, cycle) = region(&c, 40, 60, &mut rng);
    let n = cycle.len();
    let sites: Vec<usize> = (0..n)
        .flat_map(|v| std::iter::repeat_n(v, 1 + v % 2))
        .collect();
    let inst = Instance::new(cost, cycle, vec![0, n / 2], sites).expect("valid");
    let full = SolverOptions::for_size(inst.sites.len()).with_seed(2);
    // The construction and its local search alone, then a few hundred iterations' worth.
    let tight = |work: u64| SolverOptions {
        max_work: work,
        ..full.clone()
    };
    let first = solve(&inst, &tight(1)).expect("valid");
    check(&inst, &first);
    let some = tight(200 * (inst.sites.len() as u64 + 4).pow(2));
    let a = solve(&inst, &some).expect("valid");
    let b = solve(
        &inst,
        &SolverOptions {
            time_limit: Duration::from_secs(600),
            ..some.clone()
        },
    )
    .expect("valid");
    assert_eq!(a, b, "the same work gives the same tours");
    let all = solve(&inst, &full).expect("valid");
    assert!(
        a.cost <= first.cost + 1e-9,
        "{} after {}",
        a.cost,
        first.cost
    );
    assert!(all.cost <= a.cost + 1e-9, "{} after {}", all.cost, a.cost);
    assert_ne!(first, all, "the budget bound: the full search went further");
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
        ends: starts.clone(),
        offsets: vec![0.0; starts.len()],
        starts,
        sites,
        objective: Objective::FleetHours,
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
    let mut wrong = ok(vec![0], vec![1]);
    wrong.ends = vec![3];
    assert!(invalid(&wrong).contains("end 3"));
    let mut wrong = ok(vec![0], vec![1]);
    wrong.offsets = vec![f64::NAN];
    assert!(invalid(&wrong).contains("spent"));
    let mut wrong = ok(vec![0], vec![1]);
    wrong.offsets.clear();
    assert!(invalid(&wrong).contains("offsets"));
    // The balance rule is part of a solution's validity under `paper`.
    let paper = ok(vec![0, 1], vec![0, 1, 1]).with_objective(Objective::Paper);
    assert!(check_routes(&paper, &[vec![0, 1, 2], vec![]]).is_err());
    assert!(check_routes(&paper, &[vec![0, 1], vec![2]]).is_ok());
}

/// The solver against PyVRP (`scripts/pyvrp_check.py`, installed into `.venv` from
/// `bridge/requirements.txt`), a well-kept public VRP solver, on real-city instances of 10–40
/// sites with two or three vehicles: min-sum (`fleet-hours`), and the paper's balance where the
/// vehicles divide the sites evenly (PyVRP's capacity then forces equal shares; it has no lower
/// bound on a route's load and no min-max objective, so `makespan` and uneven shares cannot be
/// put to it). Both answers are priced by marvin's `tour_cost`; ours may not be more than 0.5%
/// dearer on any instance. PyVRP works in integer milliseconds, which bounds how close the two
/// can come.
#[test]
fn solver_agrees_with_pyvrp() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let python = root.join(".venv/bin/python");
    assert!(
        python.exists(),
        "{} is missing: run scripts/setup-sumo.sh (it installs PyVRP too)",
        python.display()
    );
    let mut rng = ChaCha8Rng::seed_from_u64(23);
    let c = city("bautzen.osm.pbf");
    let mut instances = Vec::new();
    while instances.len() < 40 {
        let (cost, cycle) = region(&c, 10, 30, &mut rng);
        let n = cycle.len();
        let vehicles = rng.random_range(2..=3);
        let mut locs: Vec<usize> = (0..n).collect();
        locs.shuffle(&mut rng);
        let starts = locs[..vehicles].to_vec();
        let mut sites: Vec<usize> = Vec::new();
        for l in 0..n {
            for _ in 0..rng.random_range(1..=2) {
                sites.push(l);
            }
        }
        sites.truncate(40);
        let balanced = instances.len() % 2 == 1;
        if balanced {
            sites.truncate(sites.len() / vehicles * vehicles);
        }
        let objective = if balanced {
            Objective::Paper
        } else {
            Objective::FleetHours
        };
        let inst = Instance::new(cost, cycle, starts, sites)
            .expect("valid")
            .with_objective(objective);
        instances.push(inst);
    }
    let json: Vec<serde_json::Value> = instances
        .iter()
        .map(|i| {
            let cost: Vec<Vec<f64>> = (0..i.n_locations())
                .map(|a| (0..i.n_locations()).map(|b| i.cost[(a, b)]).collect())
                .collect();
            serde_json::json!({
                "cost": cost, "cycle": i.cycle, "starts": i.starts, "sites": i.sites,
                "balanced": i.objective == Objective::Paper,
            })
        })
        .collect();
    let dir = tempfile::tempdir().expect("tempdir");
    let (input, output) = (dir.path().join("in.json"), dir.path().join("out.json"));
    std::fs::write(&input, serde_json::to_vec(&json).expect("json")).expect("write");
    let status = std::process::Command::new(&python)
        .arg(root.join("scripts/pyvrp_check.py"))
        .args([&input, &output])
        .status()
        .expect("python runs");
    assert!(status.success(), "pyvrp_check.py failed");
    let theirs: Vec<Vec<Vec<usize>>> =
        serde_json::from_slice(&std::fs::read(&output).expect("output")).expect("routes");
    let mut gaps = Vec::new();
    for (k, (inst, routes)) in instances.iter().zip(&theirs).enumerate() {
        check_routes(inst, routes).expect("PyVRP visits every site once, balance kept");
        let pyvrp = tour_cost(inst, routes);
        let ours = solve(inst, &SolverOptions::for_size(inst.sites.len())).expect("solves");
        check(inst, &ours);
        let gap = ours.cost / pyvrp - 1.0;
        assert!(
            gap <= 0.005,
            "instance {k} ({}): ours {:.1} s, PyVRP {pyvrp:.1} s",
            inst.objective,
            ours.cost
        );
        gaps.push(gap);
    }
    let mean = gaps.iter().sum::<f64>() / gaps.len() as f64;
    let worst = gaps.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let best = gaps.iter().copied().fold(f64::INFINITY, f64::min);
    println!(
        "ours against PyVRP over {} instances: mean {:+.3}%, range {:+.3}% .. {:+.3}%",
        gaps.len(),
        mean * 100.0,
        best * 100.0,
        worst * 100.0
    );
}

/// The warm start the rollout planner closes its candidates with: from a poor valid solution
/// (every site on the first vehicle, in the given order) `improve` returns a valid solution no
/// worse than its start, and reaches the exact optimum on small instances; a start that breaks
/// the balance rule or misses a site is an error, not a silent fix.
#[test]
fn improve_starts_from_given_routes() {
    let city = city("bautzen.osm.pbf");
    let mut rng = ChaCha8Rng::seed_from_u64(21);
    let mut checked = 0;
    for count in 0..40u64 {
        let inst =
            small_instance(&city, EXACT_MAX_SITES, &mut rng).with_objective(Objective::FleetHours);
        if inst.sites.is_empty() {
            continue;
        }
        let mut start = vec![Vec::new(); inst.starts.len()];
        start[0] = (0..inst.sites.len()).collect();
        let before = tour_cost(&inst, &start);
        let opts = SolverOptions {
            max_iterations: 300,
            restarts: 1,
            ..SolverOptions::for_instance(&inst).with_seed(count)
        };
        let t = marvin::solver::improve(&inst, &start, &opts).expect("valid start");
        check(&inst, &t);
        assert!(t.cost <= before + 1e-9, "improved {} from {before}", t.cost);
        let exact = solve_exact(&inst).expect("valid").expect("small enough");
        assert!(
            close(t.cost, exact.cost),
            "{count}: {} vs optimum {}",
            t.cost,
            exact.cost
        );
        checked += 1;
    }
    assert!(checked >= 30, "{checked} instances");

    let inst = small_instance(&city, EXACT_MAX_SITES, &mut rng);
    let mut missing = vec![Vec::new(); inst.starts.len()];
    missing[0] = (1..inst.sites.len()).collect();
    let e = marvin::solver::improve(&inst, &missing, &SolverOptions::default()).unwrap_err();
    assert!(e.to_string().contains("never visited"), "{e}");
    let paper = loop {
        let i = small_instance(&city, EXACT_MAX_SITES, &mut rng).with_objective(Objective::Paper);
        if i.starts.len() >= 2 && i.sites.len() >= 4 {
            break i;
        }
    };
    let mut lopsided = vec![Vec::new(); paper.starts.len()];
    lopsided[0] = (0..paper.sites.len()).collect();
    let e = marvin::solver::improve(&paper, &lopsided, &SolverOptions::default()).unwrap_err();
    assert!(e.to_string().contains("balance rule"), "{e}");
}
