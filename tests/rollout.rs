//! The rollout planner and the expected-cost re-planner (docs/design.md §7): they never read the
//! hidden state, and with every sampled world equal to the truth the rollout makes the
//! full-information choice.

mod common;

use marvin::dataset::{self, Split};
use marvin::env::graph::EnvGraph;
use marvin::env::passes::PassDist;
use marvin::env::{Env, EpisodeSetup, Execution, Prior};
use marvin::error::Result;
use marvin::objective::Objective;
use marvin::policy::{oracle_instance, Method, NoNetworks, Policy};
use marvin::solver::{self, solve_exact};
use marvin::traffic::{EpisodeTraffic, MacroModel, NoTraffic};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The policy of a method that needs no weights, by name.
fn baseline(name: &str, seed: u64) -> Result<Box<dyn Policy>> {
    name.parse::<Method>()?.build(seed, &NoNetworks)
}

/// The graphs of a tiny dataset (at most 14 segments).
fn tiny_graphs() -> Vec<EnvGraph> {
    let dir = tempfile::tempdir().expect("tempdir");
    let nets = dir.path().join("nets");
    std::fs::create_dir_all(&nets).expect("mkdir");
    let out = dir.path().join("data");
    common::tiny_dataset(&nets, &out);
    let ds = dataset::read(&out).expect("dataset");
    ds.split(Split::Train)
        .iter()
        .map(EnvGraph::from_record)
        .collect()
}

/// Records the targets a policy chose, in order.
struct Recorder<'p> {
    inner: &'p mut dyn Policy,
    chosen: Vec<(usize, Option<usize>)>,
    stop_after: usize,
}

impl Policy for Recorder<'_> {
    fn name(&self) -> &str {
        self.inner.name()
    }
    fn reset(&mut self, env: &Env<'_>) -> Result<()> {
        self.inner.reset(env)
    }
    fn act(&mut self, env: &Env<'_>, agent: usize) -> Result<Option<usize>> {
        if self.chosen.len() >= self.stop_after {
            return Err(marvin::error::Error::Invalid("recorded enough".into()));
        }
        let a = self.inner.act(env, agent)?;
        self.chosen.push((agent, a));
        Ok(a)
    }
}

/// The first decision of `name` on an episode.
fn first_decision(
    g: &EnvGraph,
    setup: &EpisodeSetup,
    name: &str,
    objective: Objective,
) -> Option<usize> {
    let mut p = baseline(name, 7).expect("method");
    let mut rec = Recorder {
        inner: p.as_mut(),
        chosen: Vec::new(),
        stop_after: 1,
    };
    let env = Env::new(g, setup.clone())
        .expect("valid")
        .with_objective(objective)
        .with_prior(Prior::default());
    let _ = env.run_partial(&mut rec, Execution::Async);
    assert_eq!(rec.chosen.len(), 1, "{name} made its first decision");
    rec.chosen[0].1
}

#[test]
fn never_reads_the_hidden_state() {
    // Two episodes that agree on everything the fleet has seen at the start (the start
    // segments: their congestion, and whether their one pass mapped them) and differ in every
    // other segment's passes and congestion: the first decision must be the same.
    let graphs = tiny_graphs();
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let traffic = MacroModel::default();
    let mut compared = 0;
    for g in graphs.iter().take(6) {
        let a = EpisodeSetup::draw(g, 2, PassDist::default(), &traffic, &mut rng).expect("draw");
        let mut b = a.clone();
        for v in (0..g.n).filter(|v| !a.starts.contains(v)) {
            b.passes[v] = 1 + (a.passes[v] % 3);
            b.congestion.rho[v] = rng.random_range(0.0..1.0);
        }
        assert_ne!(a, b);
        for objective in Objective::ALL {
            for name in ["rollout", "replan-expected"] {
                assert_eq!(
                    first_decision(g, &a, name, objective),
                    first_decision(g, &b, name, objective),
                    "{name} under {objective} on a {}-segment graph",
                    g.n
                );
                compared += 1;
            }
        }
    }
    assert_eq!(compared, 36);
}

#[test]
fn challenges_the_fleet_plan_on_large_graphs_without_reading_the_hidden_state() {
    // Above LOCAL_ABOVE segments the rollout challenges the fleet's plan (and with `fleet=0`
    // plans over the agent's nearest unmapped segments); the same check as above, on a
    // synthetic street graph of 220 segments.
    let g = marvin::env::graph::synthetic(220, 3);
    assert!(g.n > marvin::policy::LOCAL_ABOVE);
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let a = EpisodeSetup::draw(&g, 3, PassDist::default(), &NoTraffic, &mut rng).expect("draw");
    let mut b = a.clone();
    for v in (0..g.n).filter(|v| !a.starts.contains(v)) {
        b.passes[v] = 1 + (a.passes[v] % 3);
        b.congestion.rho[v] = rng.random_range(0.0..1.0);
    }
    for (objective, name) in Objective::ALL
        .into_iter()
        .flat_map(|o| [(o, "rollout"), (o, "rollout:fleet=0")])
    {
        let first = first_decision(&g, &a, name, objective);
        assert_eq!(
            first,
            first_decision(&g, &b, name, objective),
            "{name} under {objective}"
        );
        let v = first.expect("a target: the last working vehicle never retires");
        // At the start only a start segment with a one-pass count is mapped.
        let mapped = a.starts.contains(&v) && a.passes[v] == 1;
        assert!(v < g.n && !mapped, "{v} is not an unmapped segment");
    }
}

#[test]
fn with_worlds_equal_to_the_truth_the_first_move_is_optimal() {
    // Deterministic passes and no traffic: every sampled world is the real episode, so the
    // rollout's first move must start an optimal plan (ties between equally good moves are
    // fine). Checked against the exact solver on graphs of at most 13 segments. Not under
    // `paper`: its balance rule counts planned sites, and segments mapped on the way to a
    // target leave the plan, so the balanced optimum from the next state is another problem
    // (the principle of optimality does not hold for it).
    let graphs = tiny_graphs();
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let prior = Prior {
        passes: PassDist::Only(1),
        traffic: EpisodeTraffic::None,
    };
    let mut checked = 0;
    for g in graphs.iter().filter(|g| g.n <= 13).take(8) {
        let setup = EpisodeSetup::draw(g, 2, prior.passes, &NoTraffic, &mut rng).expect("draw");
        for objective in [Objective::FleetHours, Objective::Makespan] {
            let env = Env::new(g, setup.clone())
                .expect("valid")
                .with_objective(objective)
                .with_prior(prior);
            let optimum = |env: &Env<'_>| -> f64 {
                let inst = oracle_instance(env).expect("instance");
                let tours = solve_exact(&inst).expect("valid").expect("small enough");
                let times = solver::finish_times(&inst, &tours.routes);
                objective.cost(&times)
            };
            let best = optimum(&env);
            let mut p = baseline("rollout", 3).expect("rollout");
            p.reset(&env).expect("reset");
            let agent = env.next_agent().expect("an agent");
            let first = p.act(&env, agent).expect("acts");
            let mut after = env.clone();
            after.advance(agent, first);
            let reached = optimum(&after);
            assert!(
                (reached - best).abs() < 1e-6,
                "under {objective}: after the rollout's first move {first:?} the best cost is \
                 {reached:.3} s, the optimum is {best:.3} s"
            );
            checked += 1;
        }
    }
    assert!(checked >= 12, "{checked} instances checked");
}

#[test]
fn the_whole_episode_matches_the_oracle_when_worlds_are_the_truth() {
    let graphs = tiny_graphs();
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let prior = Prior {
        passes: PassDist::Only(2),
        traffic: EpisodeTraffic::None,
    };
    for g in graphs.iter().take(4) {
        let setup = EpisodeSetup::draw(g, 2, prior.passes, &NoTraffic, &mut rng).expect("draw");
        let run = |name: &str| {
            let mut p = baseline(name, 1).expect("method");
            Env::new(g, setup.clone())
                .expect("valid")
                .with_objective(Objective::FleetHours)
                .with_prior(prior)
                .run(p.as_mut(), Execution::Async)
                .expect("runs")
                .objective_cost_h()
        };
        let (rollout, oracle) = (run("rollout"), run("oracle"));
        assert!(
            rollout <= oracle * 1.001 + 1e-9,
            "rollout {rollout:.5} h against the oracle's {oracle:.5} h on {} segments",
            g.n
        );
    }
}

#[test]
fn method_names_set_the_effort_and_bad_ones_say_what_is_wrong() {
    "rollout:w=4:k=2:near=0:it=10"
        .parse::<Method>()
        .expect("valid spec");
    let p = baseline("rollout:w=2:close=makespan", 0).expect("valid");
    assert_eq!(p.name(), "rollout:w=2:close=makespan");
    for (bad, says) in [
        ("rollout:w=0", "from 1 to 1024"),
        ("rollout:worlds=3", "KEY=COUNT"),
        ("rollout:k=0:near=0", "at least 1"),
        ("rollout:close=min-max", "unknown objective"),
        ("rolloutx", "unknown method"),
    ] {
        let e = baseline(bad, 0).map(|_| ()).expect_err(bad).to_string();
        assert!(e.contains(says), "{bad}: {e}");
    }
}
