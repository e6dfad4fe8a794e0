//! The mapping environment on hand-made graphs where the answer is known, and every baseline on
//! real test graphs.

use marvin::dataset::{self, Edge, GenerateParams, Split};
use marvin::env::graph::EnvGraph;
use marvin::env::passes::PassDist;
use marvin::env::{
    gini, Env, EpisodeSetup, Execution, NearestUnmapped, FEATURE_NAMES, FLEET_FEATURES,
    HOME_FEATURES, NODE_FEATURES, PLAN_FEATURES, ROUTE_FEATURES,
};
use marvin::error::Result;
use marvin::eval::{self, EpisodeTraffic, Setting};
use marvin::objective::Objective;
use marvin::policy::{Greedy, Method, Network, NoNetworks, PlanHint, Policy, Replan};
use marvin::traffic::{slowdown, Congestion, MacroModel};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::path::Path;

/// Segments with free-flow times `t`, edges weighted by the time of their target.
fn graph(t: &[f64], edges: &[(u32, u32)]) -> EnvGraph {
    let n = t.len();
    let edges: Vec<Edge> = edges
        .iter()
        .map(|&(from, to)| Edge {
            from,
            to,
            weight_s: t[to as usize],
        })
        .collect();
    EnvGraph::from_parts(
        n,
        &edges,
        t.to_vec(),
        t.iter().map(|x| x * 10.0).collect(),
        vec![10.0; n],
        vec![1; n],
        None,
    )
}

fn setup(starts: &[usize], passes: &[u32], rho: &[f64]) -> EpisodeSetup {
    EpisodeSetup {
        starts: starts.to_vec(),
        passes: passes.to_vec(),
        congestion: Congestion {
            rho: rho.to_vec(),
            step_flows: Vec::new(),
        },
    }
}

const RING: [(u32, u32); 4] = [(0, 1), (1, 2), (2, 3), (3, 0)];

#[test]
fn ring_one_pass_each_costs_one_lap() {
    let g = graph(&[10.0, 20.0, 30.0, 40.0], &RING);
    let env = Env::new(&g, setup(&[0], &[1, 1, 1, 1], &[0.0; 4])).expect("valid");
    let r = env
        .run(&mut Greedy::default(), Execution::Async)
        .expect("runs");
    // 1, 2, 3, then home to 0: one lap.
    assert!((r.cost_h * 3600.0 - 100.0).abs() < 1e-9, "{r:?}");
    assert_eq!(r.routes, vec![vec![0, 1, 2, 3, 0]]);
    assert_eq!(r.decisions, 3);
    assert_eq!(r.gini, 0.0);
}

#[test]
fn passes_are_counted_along_driven_paths() {
    // Segment 3 needs three passes and segment 0 two: the start counts as one pass of 0.
    let g = graph(&[10.0, 20.0, 30.0, 40.0], &RING);
    let env = Env::new(&g, setup(&[0], &[2, 1, 1, 3], &[0.0; 4])).expect("valid");
    let r = env
        .run(&mut Greedy::default(), Execution::Async)
        .expect("runs");
    // Lap 1 maps 1 and 2 and passes 3 once and 0 twice (start + re-entry) -> 0 mapped.
    // Greedy then drives 0 -> 1 -> 2 -> 3 twice more; every pass is counted on the way.
    assert_eq!(r.routes[0], vec![0, 1, 2, 3, 0, 1, 2, 3, 0, 1, 2, 3, 0]);
    assert!((r.cost_h * 3600.0 - 300.0).abs() < 1e-9);
}

#[test]
fn dead_end_line_uses_the_u_turn() {
    // A two-way street A-B-C: 0 = A->B, 1 = B->C, 2 = C->B, 3 = B->A; U-turns at both ends.
    let g = graph(&[5.0, 7.0, 7.0, 5.0], &[(0, 1), (1, 2), (2, 3), (3, 0)]);
    let env = Env::new(&g, setup(&[1], &[1, 1, 1, 1], &[0.0; 4])).expect("valid");
    let r = env
        .run(&mut Greedy::default(), Execution::Async)
        .expect("runs");
    assert_eq!(r.routes[0], vec![1, 2, 3, 0, 1]);
    assert!((r.cost_h * 3600.0 - 24.0).abs() < 1e-9);
}

#[test]
fn congestion_slows_entering_and_is_revealed_by_driving() {
    let g = graph(&[10.0, 10.0, 10.0, 10.0], &RING);
    let rho = [0.0, 0.9, 0.5, 0.0];
    let env = Env::new(&g, setup(&[0], &[1; 4], &rho)).expect("valid");
    assert_eq!(env.observed_congestion(1), None, "unknown until driven");
    assert_eq!(env.observed_congestion(0), Some(0.0), "the start is driven");
    assert_eq!(env.believed_time(1), 10.0);
    let r = env
        .run(&mut Greedy::default(), Execution::Async)
        .expect("runs");
    let expected = 10.0 * (1.0 + slowdown(0.9) + slowdown(0.5) + 1.0);
    assert!((r.cost_h * 3600.0 - expected).abs() < 1e-9);
    assert!((slowdown(0.9) - 1.0 / (1.0 - 0.729)).abs() < 1e-12);
}

/// Records which agent was asked, to check the execution order, and whether it was the one
/// with the lowest clock at that moment; drives to the lowest unmapped.
struct Recorder(Vec<usize>, Vec<bool>);

impl Policy for Recorder {
    fn name(&self) -> &str {
        "recorder"
    }
    fn act(&mut self, env: &Env<'_>, agent: usize) -> Result<Option<usize>> {
        self.0.push(agent);
        let lowest = (0..env.agents()).all(|a| env.clock(a) >= env.clock(agent));
        self.1.push(lowest);
        Ok(env.unmapped().next())
    }
}

#[test]
fn async_order_follows_the_clocks_and_sync_takes_turns() {
    // Two rings joined at nothing: agent 0 lives on a slow ring, agent 1 on a fast one, so in
    // asynchronous mode agent 1 decides several times per decision of agent 0.
    let t = [100.0, 100.0, 100.0, 1.0, 1.0, 1.0];
    let edges = [
        (0, 1),
        (1, 2),
        (2, 0),
        (3, 4),
        (4, 5),
        (5, 3),
        (2, 3),
        (5, 0),
    ];
    let g = graph(&t, &edges);
    let mut rec = Recorder(Vec::new(), Vec::new());
    Env::new(&g, setup(&[0, 3], &[1, 1, 1, 1, 1, 1], &[0.0; 6]))
        .expect("valid")
        .run(&mut rec, Execution::Async)
        .expect("runs");
    // Agent 0 (clock 0) and agent 1 (clock 0) tie: lower index first; then agent 1 is behind.
    assert_eq!(rec.0[0], 0);
    assert_eq!(rec.0[1], 1);
    // Every decision is taken by the agent with the lowest clock.
    assert!(
        rec.1.iter().all(|&l| l),
        "order {:?}, lowest {:?}",
        rec.0,
        rec.1
    );
    let mut rec = Recorder(Vec::new(), Vec::new());
    Env::new(&g, setup(&[0, 3], &[1, 1, 1, 1, 1, 1], &[0.0; 6]))
        .expect("valid")
        .run(&mut rec, Execution::Sync)
        .expect("runs");
    assert!(
        rec.0.windows(2).all(|w| w[0] != w[1]),
        "turns alternate: {:?}",
        rec.0
    );
}

#[test]
fn observation_table_is_scaled_and_written_into_the_callers_buffer() {
    // Ring 0 -> 1 -> 2 -> 3 -> 0 plus 2 -> 0: from 0 the farthest segment is 3 (20 + 30 + 40 s),
    // and the shortest cycle through 0 is 0 -> 1 -> 2 -> 0 (20 + 30 + 10 s).
    let g = graph(
        &[10.0, 20.0, 30.0, 40.0],
        &[(0, 1), (1, 2), (2, 3), (3, 0), (2, 0)],
    );
    assert_eq!(g.cycle_s[0], 60.0);
    let mut env = Env::new(&g, setup(&[0], &[2, 1, 2, 1], &[0.0; 4])).expect("valid");
    let mut buf = vec![0.0f32; g.n * HOME_FEATURES];
    env.observe_into(0, HOME_FEATURES, &mut buf);
    assert_eq!(FEATURE_NAMES[HOME_FEATURES - 1], "home");
    let row = |buf: &[f32], v: usize| buf[v * HOME_FEATURES..(v + 1) * HOME_FEATURES].to_vec();
    assert_eq!(row(&buf, 0)[4], 1.0, "agent here");
    assert_eq!(row(&buf, 1)[4], 0.0);
    assert_eq!(row(&buf, 0)[5], 0.0, "start is explored");
    assert_eq!(row(&buf, 2)[5], 1.0);
    assert_eq!(row(&buf, 0)[6], 1.0, "visited, needs another pass");
    assert_eq!(row(&buf, 3)[7], 1.0, "farthest segment scaled to 1");
    // Choosing the segment one is on drives its shortest cycle, not nothing.
    assert!(
        (row(&buf, 0)[7] - 60.0 / 90.0).abs() < 1e-6,
        "{}",
        row(&buf, 0)[7]
    );
    assert_eq!(row(&buf, 1)[9], 1.0, "successor is adjacent");
    assert_eq!(row(&buf, 3)[9], 0.0, "a predecessor is not");
    assert_eq!(row(&buf, 2)[9], 0.0);
    assert_eq!(row(&buf, 0)[10], 1.0, "home");
    for v in 0..g.n {
        assert!(row(&buf, v).iter().all(|x| (0.0..=1.0).contains(x)));
    }
    // Away from home, the home column still marks the start; "adjacent" follows the agent.
    env.advance(0, Some(2));
    env.observe_into(0, HOME_FEATURES, &mut buf);
    assert_eq!(row(&buf, 2)[4], 1.0);
    assert_eq!(row(&buf, 0)[10], 1.0, "home stays the start");
    assert_eq!(row(&buf, 2)[10], 0.0);
    let adjacent: Vec<usize> = (0..4).filter(|&v| row(&buf, v)[9] == 1.0).collect();
    assert_eq!(adjacent, [0, 3], "the successors of 2");
    // The paper's ten columns are the first ten of the eleven.
    let mut paper = vec![0.0f32; g.n * NODE_FEATURES];
    env.observe_into(0, NODE_FEATURES, &mut paper);
    for v in 0..g.n {
        assert_eq!(
            paper[v * NODE_FEATURES..(v + 1) * NODE_FEATURES],
            row(&buf, v)[..NODE_FEATURES]
        );
    }
}

/// Ring 0 -> 1 -> ... -> 5 -> 0, 10 s each: from segment p, segment v is 10·((v − p) mod 6)
/// away, and a vehicle's own segment a full lap (60 s).
fn ring6() -> EnvGraph {
    let ring: Vec<(u32, u32)> = (0..6).map(|v| (v, (v + 1) % 6)).collect();
    graph(&[10.0; 6], &ring)
}

/// Column `c` of `agent`'s observation with as many columns as `buf` holds per segment.
fn observed(env: &Env, agent: usize, c: usize, buf: &mut [f32]) -> Vec<f32> {
    let n = env.graph().n;
    let f = buf.len() / n;
    env.observe_into(agent, f, buf);
    (0..n).map(|v| buf[v * f + c]).collect()
}

/// The first `fewer` of `wide` observation columns are the observation with `fewer` columns, for
/// every agent and segment.
fn assert_prefix(env: &Env, wide: usize, fewer: usize) {
    let n = env.graph().n;
    let (mut a, mut b) = (vec![0.0f32; n * wide], vec![0.0f32; n * fewer]);
    for agent in 0..env.agents() {
        env.observe_into(agent, wide, &mut a);
        env.observe_into(agent, fewer, &mut b);
        for v in 0..n {
            assert_eq!(a[v * wide..v * wide + fewer], b[v * fewer..(v + 1) * fewer]);
        }
    }
}

/// The `fleet` inputs: "mapped" is what the whole fleet has mapped, which the paper's
/// per-agent columns cannot tell from unexplored, and "nearer_other" marks the segments another
/// working vehicle is strictly nearer to; the first eleven columns are the `home` observation.
#[test]
fn fleet_columns_show_what_the_fleet_mapped_and_who_is_nearer() {
    let g = ring6();
    let mut env = Env::new(&g, setup(&[0, 3], &[1; 6], &[0.0; 6])).expect("valid");
    let f = FLEET_FEATURES;
    assert_eq!(FEATURE_NAMES[11..f], ["mapped", "nearer_other"]);
    let mut buf = vec![0.0f32; g.n * f];
    // Vehicle 1's start is mapped (one pass): unexplored for vehicle 0, but mapped.
    assert_eq!(observed(&env, 0, 5, &mut buf), [0., 1., 1., 1., 1., 1.]);
    assert_eq!(observed(&env, 0, 11, &mut buf), [1., 0., 0., 1., 0., 0.]);
    // Vehicle 1 (on 3) is nearer to 4, 5 and 0 (10, 20, 30 s against 40, 50, 60); vehicle 0
    // is nearer to 1, 2 and to 3, which vehicle 1 would reach only by a lap.
    assert_eq!(observed(&env, 0, 12, &mut buf), [1., 0., 0., 0., 1., 1.]);
    assert_eq!(observed(&env, 1, 12, &mut buf), [0., 1., 1., 1., 0., 0.]);
    // Vehicle 0 maps 1 and 2; vehicle 1 sees them mapped though it never drove there.
    env.advance(0, Some(2));
    assert_eq!(observed(&env, 1, 5, &mut buf), [1., 1., 1., 0., 1., 1.]);
    assert_eq!(observed(&env, 1, 11, &mut buf), [1., 1., 1., 1., 0., 0.]);
    // A retired vehicle is nobody's competitor.
    env.advance(1, None);
    assert_eq!(observed(&env, 0, 12, &mut buf), [0.; 6]);
    // The first eleven columns are the home observation.
    assert_prefix(&env, f, HOME_FEATURES);
}

/// The `route` inputs: "home_distance" is the time from each segment back to the
/// agent's home (0 on home), "next_unmapped" the time from it to the nearest other unmapped
/// segment, each scaled by its maximum; the first thirteen columns are the `fleet` observation.
#[test]
fn route_columns_show_the_way_home_and_the_stragglers() {
    let g = ring6();
    let mut env = Env::new(&g, setup(&[0, 3], &[1; 6], &[0.0; 6])).expect("valid");
    let f = ROUTE_FEATURES;
    assert_eq!(FEATURE_NAMES[13..f], ["home_distance", "next_unmapped"]);
    let mut buf = vec![0.0f32; g.n * f];
    let close = |got: Vec<f32>, want: [f32; 6]| {
        assert!(
            got.iter().zip(want).all(|(g, w)| (g - w).abs() < 1e-6),
            "{got:?} against {want:?}"
        );
    };
    // Back home from v: 0 on home itself, else the way round, scaled by the longest (50 s).
    close(
        observed(&env, 0, 13, &mut buf),
        [0., 1., 0.8, 0.6, 0.4, 0.2],
    );
    close(
        observed(&env, 1, 13, &mut buf),
        [0.6, 0.4, 0.2, 0., 1., 0.8],
    );
    // The starts 0 and 3 are mapped; unmapped 1, 2, 4, 5. From 2 the next unmapped is 4 and
    // from 5 it is 1 (20 s, the longest); from every other segment 10 s.
    close(
        observed(&env, 0, 14, &mut buf),
        [0.5, 0.5, 1., 0.5, 0.5, 1.],
    );
    assert_eq!(env.next_unmapped_s(2), 20.0);
    // Vehicle 0 maps 1 and 2: 4 and 5 are left, and from 5 the other is nearly a lap away.
    env.advance(0, Some(2));
    close(
        observed(&env, 1, 14, &mut buf),
        [0.8, 0.6, 0.4, 0.2, 0.2, 1.],
    );
    // The first thirteen columns are the fleet observation.
    assert_prefix(&env, f, FLEET_FEATURES);
}

/// A window of the graph is observed as if it were the whole graph: its rows in the order
/// given, each scaled column scaled by its maximum over the window, the quantities themselves
/// the whole graph's; the window of every segment in order is the whole observation.
#[test]
fn a_window_is_observed_as_its_own_graph() {
    let g = ring6();
    let mut env = Env::new(&g, setup(&[0, 3], &[1; 6], &[0.0; 6])).expect("valid");
    // Vehicle 0 maps 1 and 2 and stands on 2; 4 and 5 are left.
    env.advance(0, Some(2));
    let all: Vec<usize> = (0..g.n).collect();
    for f in [
        NODE_FEATURES,
        HOME_FEATURES,
        FLEET_FEATURES,
        ROUTE_FEATURES,
        PLAN_FEATURES,
    ] {
        for agent in 0..2 {
            let (mut whole, mut window) = (vec![0.0f32; g.n * f], vec![1.0f32; g.n * f]);
            env.observe_into(agent, f, &mut whole);
            env.observe_window(agent, f, &all, &mut NearestUnmapped::default(), &mut window);
            assert_eq!(whole, window, "{f} columns, agent {agent}");
        }
    }
    let f = ROUTE_FEATURES;
    let nodes = [4, 5, 1, 3];
    let mut buf = vec![0.0f32; nodes.len() * f];
    // A memo kept from before 1 and 2 were mapped gives what a fresh one gives.
    let mut memo = NearestUnmapped::default();
    let fresh = Env::new(&g, setup(&[0, 3], &[1; 6], &[0.0; 6])).expect("valid");
    fresh.observe_window(0, f, &nodes, &mut memo, &mut buf);
    env.observe_window(0, f, &nodes, &mut memo, &mut buf);
    let mut again = buf.clone();
    env.observe_window(0, f, &nodes, &mut NearestUnmapped::default(), &mut again);
    assert_eq!(buf, again);
    let column = |c: usize| -> Vec<f32> { (0..nodes.len()).map(|i| buf[i * f + c]).collect() };
    // From 2: 20, 30, 50 and 10 s, scaled by the window's longest (the whole graph's is the
    // 60 s lap back to 2).
    assert_eq!(column(7), [0.4, 0.6, 1.0, 0.2]);
    // The nearest other unmapped segment, over the whole graph: from 4 it is 5, from 5, 1 and
    // 3 it is 4.
    assert_eq!(column(14), [0.2, 1.0, 0.6, 0.2]);
    // The vehicle is not in the window; 3 is the segment it can enter next.
    assert_eq!(column(4), [0.0; 4]);
    assert_eq!(column(9), [0.0, 0.0, 0.0, 1.0]);
    assert_eq!(column(11), [0.0, 0.0, 1.0, 1.0]);
}

/// The `plan` inputs: "plan_next" marks the re-planner's next target for the agent
/// and "plan_order" its plan from 1 down to 1/m; the environment leaves both zero and the first
/// fifteen columns are the `route` observation.
#[test]
fn plan_columns_show_the_replanners_tour() {
    let g = ring6();
    let env = Env::new(&g, setup(&[0], &[1; 6], &[0.0; 6])).expect("valid");
    let f = PLAN_FEATURES;
    assert_eq!(FEATURE_NAMES.len(), f);
    assert_eq!(FEATURE_NAMES[15..], ["plan_next", "plan_order"]);
    let mut buf = vec![0.0f32; g.n * f];
    assert_eq!(observed(&env, 0, 15, &mut buf), [0.0; 6]);
    assert_prefix(&env, f, ROUTE_FEATURES);
    let mut hint = PlanHint::new(1);
    hint.reset(&env).expect("plans");
    env.observe_into(0, f, &mut buf);
    // From segment 0 the only tour is once round the ring: 1, 2, 3, 4, 5.
    assert_eq!(hint.write(&env, 0, &mut buf).expect("plans"), Some(1));
    let column = |c: usize| -> Vec<f32> { (0..g.n).map(|v| buf[v * f + c]).collect() };
    assert_eq!(column(15), [0., 1., 0., 0., 0., 0.]);
    let order = column(16);
    let want = [0., 1., 0.8, 0.6, 0.4, 0.2];
    assert!(
        order.iter().zip(want).all(|(g, w)| (g - w).abs() < 1e-6),
        "{order:?}"
    );
}

/// The re-planner driven through its hint: every agent takes "plan_next", or retires where the
/// plan has nothing for it.
struct FollowPlan {
    hint: PlanHint,
    obs: Vec<f32>,
}

impl Policy for FollowPlan {
    fn name(&self) -> &str {
        "follow-plan"
    }
    fn reset(&mut self, env: &Env<'_>) -> Result<()> {
        self.obs = vec![0.0; env.graph().n * PLAN_FEATURES];
        self.hint.reset(env)
    }
    fn act(&mut self, env: &Env<'_>, agent: usize) -> Result<Option<usize>> {
        env.observe_into(agent, PLAN_FEATURES, &mut self.obs);
        let planned = self.hint.write(env, agent, &mut self.obs)?;
        let pick = self
            .obs
            .chunks_exact(PLAN_FEATURES)
            .position(|row| row[ROUTE_FEATURES] == 1.0);
        assert_eq!(pick, planned, "plan_next marks the planned target");
        self.hint.chose(agent, pick);
        Ok(pick)
    }
}

/// A network that follows "plan_next" is the re-planner, decision for decision, under every
/// objective and fleet size (real test graphs, traffic on): so what a `plan` network learns is
/// only where to leave the plan.
#[test]
fn following_the_plan_columns_is_replanning() {
    let ds = small_dataset();
    let graphs = eval::select_graphs(&ds, Split::Test, 25).expect("bucket 25");
    let model = MacroModel::default();
    for (e, record) in graphs.iter().enumerate() {
        let g = EnvGraph::from_record(record);
        for (objective, agents) in Objective::ALL.into_iter().zip([1, 2, 3]) {
            let mut rng = ChaCha8Rng::seed_from_u64(e as u64);
            let s = EpisodeSetup::draw(&g, agents, PassDist::Uniform(3), &model, &mut rng)
                .expect("draw");
            let run = |p: &mut dyn Policy| {
                Env::new(&g, s.clone())
                    .expect("valid")
                    .with_objective(objective)
                    .run(p, Execution::Async)
                    .expect("runs")
            };
            let replan = run(&mut Replan::new(9 + e as u64));
            let follow = run(&mut FollowPlan {
                hint: PlanHint::new(9 + e as u64),
                obs: Vec::new(),
            });
            assert_eq!(
                follow.routes, replan.routes,
                "{objective}, {agents} vehicles"
            );
            assert_eq!(follow.cost_h, replan.cost_h);
        }
    }
}

#[test]
fn gini_of_loads() {
    assert_eq!(gini(&[5.0, 5.0]), 0.0);
    assert!((gini(&[0.0, 10.0]) - 0.5).abs() < 1e-12);
    assert_eq!(gini(&[3.0]), 0.0);
}

#[test]
fn bad_fleets_are_refused() {
    let g = graph(&[10.0; 4], &RING);
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let m = MacroModel::default();
    assert!(EpisodeSetup::draw(&g, 0, PassDist::default(), &m, &mut rng).is_err());
    let e = EpisodeSetup::draw(&g, 5, PassDist::default(), &m, &mut rng)
        .expect_err("5 agents on 4 segments");
    assert!(e.to_string().contains("5 agents"), "{e}");
    assert!("lkh9".parse::<Method>().is_err());
    assert!("gamma:2".parse::<PassDist>().is_err());
}

/// A small real dataset: two training cities and a held-out test city.
fn small_dataset() -> dataset::Dataset {
    let dir = tempfile::tempdir().expect("tempdir");
    let nets = Path::new(env!("CARGO_MANIFEST_DIR")).join("networks");
    for c in ["bautzen", "nuremberg-laufamholz", "aberdeen"] {
        std::fs::copy(
            nets.join(format!("{c}.osm.pbf")),
            dir.path().join(format!("{c}.osm.pbf")),
        )
        .expect("copy");
    }
    let params = GenerateParams {
        networks: dir.path().to_path_buf(),
        train_graphs: 10,
        test_cities: vec!["aberdeen".into()],
        test_graphs: 6,
        test_buckets: vec![25, 50],
        seed: 3,
        ..GenerateParams::default()
    };
    dataset::generate(&params, &indicatif::ProgressBar::hidden()).expect("generates")
}

#[test]
fn every_baseline_covers_every_episode_and_the_oracle_is_best() {
    let ds = small_dataset();
    let graphs = eval::select_graphs(&ds, Split::Test, 25).expect("bucket 25");
    let model = MacroModel::default();
    let mut oracle_total = 0.0;
    let mut greedy_total = 0.0;
    for (e, record) in graphs.iter().enumerate() {
        let g = EnvGraph::from_record(record);
        let mut rng = ChaCha8Rng::seed_from_u64(e as u64);
        let s = EpisodeSetup::draw(&g, 2, PassDist::Uniform(3), &model, &mut rng).expect("draw");
        assert!(s.congestion.rho.iter().any(|&r| r > 0.0));
        for method in Method::baselines() {
            let name = method.to_string();
            let name = name.as_str();
            let mut p = method.build(7, &NoNetworks).expect("known");
            let r = Env::new(&g, s.clone())
                .expect("valid")
                .run(p.as_mut(), Execution::Async)
                .unwrap_or_else(|err| panic!("{name}: {err}"));
            // Full coverage: every segment entered at least as often as it needed.
            let mut entered = vec![0u32; g.n];
            for route in &r.routes {
                for &v in route {
                    entered[v] += 1;
                }
            }
            for (v, (&got, &need)) in entered.iter().zip(&s.passes).enumerate() {
                assert!(got >= need, "{name}: segment {v} under-mapped");
            }
            for (a, route) in r.routes.iter().enumerate() {
                assert_eq!(
                    route.first(),
                    route.last(),
                    "{name}: agent {a} returns home"
                );
            }
            match name {
                "oracle" => oracle_total += r.cost_h,
                "greedy" => greedy_total += r.cost_h,
                _ => {}
            }
        }
    }
    assert!(
        oracle_total < greedy_total,
        "oracle {oracle_total} vs greedy {greedy_total}"
    );
}

#[test]
fn eval_reports_every_method_on_the_same_draws() {
    let ds = small_dataset();
    let setting = Setting {
        dataset: "small".into(),
        split: Split::Test,
        max_size: 25,
        agents: 2,
        methods: Method::baselines(),
        passes: "uniform:3".into(),
        traffic: EpisodeTraffic::Macro,
        episodes: Some(4),
        seed: 11,
        objective: Objective::FleetHours,
    };
    let bar = indicatif::ProgressBar::hidden();
    let a = eval::run(&ds, &setting, &bar).expect("runs");
    let b = eval::run(&ds, &setting, &bar).expect("runs");
    assert_eq!(a.methods.len(), Method::baselines().len());
    for (x, y) in a.methods.iter().zip(&b.methods) {
        assert_eq!(
            x.mean_cost_h, y.mean_cost_h,
            "{}: same seed, same costs",
            x.name
        );
        assert_eq!(x.episodes, 4);
    }
    let oracle = &a.methods[0];
    assert_eq!(oracle.gap, Some(0.0));
    assert!(a.methods.iter().all(|m| m.gap.is_some_and(|g| g >= -0.05)));
    let json = serde_json::to_value(&a).expect("serialises");
    assert!(json["setting"]["agents"] == 2);
    for k in [
        "name",
        "mean_cost_h",
        "gap",
        "runtime_ms",
        "ms_per_decision",
        "gini",
        "episodes",
    ] {
        assert!(json["methods"][0].get(k).is_some(), "{k}");
    }
    // Every other method paired with re-planning on the same episodes.
    let replan = a
        .methods
        .iter()
        .find(|m| m.name == eval::PAIRED_REFERENCE.to_string())
        .expect("replan row");
    assert_eq!(a.paired.len(), Method::baselines().len() - 1);
    for p in &a.paired {
        let row = a.methods.iter().find(|m| m.name == p.name).expect("row");
        assert_eq!(p.reference, "replan");
        assert!(p.ci95_h >= 0.0 && p.cheaper + p.tied <= 1.0 + 1e-12);
        // The spread of a difference is at most the sum of the two spreads (Cauchy–Schwarz),
        // so the paired interval is never wider than the two separate ones together.
        assert!(
            p.ci95_h <= row.ci95_h + replan.ci95_h + 1e-12,
            "{}: paired ±{} against ±{} and ±{}",
            p.name,
            p.ci95_h,
            row.ci95_h,
            replan.ci95_h
        );
    }
    let random = a
        .paired
        .iter()
        .find(|p| p.name == "random")
        .expect("random");
    assert!(
        random.mean_diff_h > 0.0 && random.cheaper < 0.5,
        "{random:?}"
    );
    assert!(json["paired"][0].get("mean_diff_h").is_some());
    assert!(a.markdown().contains("Against replan on the same episodes"));
    // The header names the split that ran, not "Test city" whatever it was.
    let mut val = setting.clone();
    val.split = Split::Val;
    val.max_size = 25;
    let v = eval::run(&ds, &val, &bar).expect("runs on the validation split");
    assert!(!v.markdown().contains("Test city") && v.markdown().contains("split Val"));
    // A split is stored city by city: fewer episodes than graphs must reach its far end.
    let picks: Vec<usize> = (0..200)
        .map(|e| eval::episode_graph(e, 200, 2223))
        .collect();
    assert!(picks.windows(2).all(|w| w[0] < w[1]), "distinct, in order");
    assert!(picks[0] == 0 && picks[199] >= 2223 - 2223 / 200 - 1 && picks[199] < 2223);
    let cycle: Vec<usize> = (0..7).map(|e| eval::episode_graph(e, 7, 3)).collect();
    assert_eq!(cycle, [0, 1, 2, 0, 1, 2, 0]);
    let mut unpaired = setting.clone();
    unpaired.methods = vec![Method::Oracle, Method::Greedy];
    let u = eval::run(&ds, &unpaired, &bar).expect("runs");
    assert!(u.paired.is_empty() && !u.markdown().contains("Against"));
    // A method's numbers do not depend on the other methods beside it.
    let mut swapped = setting.clone();
    swapped.methods.reverse();
    let s = eval::run(&ds, &swapped, &bar).expect("runs");
    for x in &a.methods {
        let y = s.methods.iter().find(|m| m.name == x.name).expect("row");
        assert_eq!(x.mean_cost_h, y.mean_cost_h, "{}", x.name);
    }
    let mut bad = setting.clone();
    bad.max_size = 40;
    assert!(eval::run(&ds, &bad, &bar).is_err(), "no bucket of 40");
    bad = setting.clone();
    bad.methods = vec![Method::Oracle, Method::Learned(Network::Gat)];
    assert!(
        eval::run(&ds, &bad, &bar).is_err(),
        "gat without its weights"
    );
    bad = setting;
    bad.agents = 0;
    assert!(eval::run(&ds, &bad, &bar).is_err());
}

/// Every objective on real test graphs, with and without traffic: the oracle is the cheapest
/// method on its own objective (paired with each method on the same episodes); under `paper`
/// every vehicle of every method works (no idle vehicle, load far from the one-vehicle Gini of
/// 0.5), the shipped MARVIN RL included although its retire head was trained to keep vehicles
/// home; under `makespan` the oracle's makespan is below every other method's.
#[test]
fn every_objective_is_won_by_its_oracle() {
    let ds = small_dataset();
    let bar = indicatif::ProgressBar::hidden();
    let models =
        marvin::project::models(Some(&Path::new(env!("CARGO_MANIFEST_DIR")).join("models")));
    let mut methods = Method::baselines();
    methods.push(Method::Learned(Network::MarvinRl));
    let learned =
        marvin::model::Learned::load(&methods, None, (&models, Objective::FleetHours), None, 0)
            .expect("the shipped weights load");
    let factory = |method: &Method, seed: u64| method.build(seed, &learned);
    for objective in Objective::ALL {
        for (traffic, max_size) in [(EpisodeTraffic::Macro, 25), (EpisodeTraffic::None, 50)] {
            let setting = Setting {
                dataset: "small".into(),
                split: Split::Test,
                max_size,
                agents: 2,
                methods: methods
                    .iter()
                    .filter(|m| m.supports(objective))
                    .cloned()
                    .collect(),
                passes: "uniform:3".into(),
                traffic,
                episodes: Some(6),
                seed: 4,
                objective,
            };
            let r = eval::run_with(&ds, &setting, &factory, &bar).expect("runs");
            let what = format!("{objective}, {traffic:?}, n <= {max_size}");
            let row = |m: &str| r.methods.iter().find(|x| x.name == m).expect("row");
            let oracle = row("oracle");
            for m in &r.methods {
                assert!(
                    oracle.mean_cost_h <= m.mean_cost_h + 1e-9,
                    "{what}: oracle {} vs {} {}",
                    oracle.mean_cost_h,
                    m.name,
                    m.mean_cost_h
                );
                let own = match objective {
                    Objective::Makespan => m.mean_makespan_h,
                    _ => m.mean_fleet_hours,
                };
                assert!((own - m.mean_cost_h).abs() < 1e-12, "{what}: {}", m.name);
                if objective == Objective::Paper {
                    assert_eq!(m.idle_episodes, 0, "{what}: {} left a vehicle home", m.name);
                    assert!(
                        m.gini < 0.3 && m.gini_max < 0.45,
                        "{what}: {} Gini {} / {}",
                        m.name,
                        m.gini,
                        m.gini_max
                    );
                }
                if objective == Objective::Makespan && m.name != "oracle" {
                    assert!(
                        oracle.mean_makespan_h < m.mean_makespan_h,
                        "{what}: makespan of {}",
                        m.name
                    );
                }
            }
            let p = r
                .paired
                .iter()
                .find(|p| p.name == "oracle")
                .expect("paired");
            assert!(
                p.mean_diff_h < 0.0,
                "{what}: oracle against re-planning {p:?}"
            );
            assert!(r.markdown().contains(&format!("Objective: {objective}")));
        }
    }
}

/// Retiring is part of the objective: allowed under fleet-hours and makespan (while another
/// agent works); under `paper` only where the balance rule leaves a working vehicle no share
/// (fewer unmapped segments than working vehicles), as for the balanced solvers.
#[test]
fn retiring_follows_the_objective() {
    let g = graph(&[10.0, 10.0, 10.0], &[(0, 1), (1, 2), (2, 0)]);
    let env = |o: Objective| {
        Env::new(&g, setup(&[0, 1], &[1, 1, 1], &[0.0; 3]))
            .expect("valid")
            .with_objective(o)
    };
    // Starting on a segment maps it: one segment is left for two vehicles, so one of them has
    // no share. On the four-segment ring two are left, one for each.
    assert!(marvin::model::may_retire(&env(Objective::Paper), 0));
    let ring = graph(&[10.0; 4], &RING);
    let shared = Env::new(&ring, setup(&[0, 1], &[1; 4], &[0.0; 4]))
        .expect("valid")
        .with_objective(Objective::Paper);
    assert!(!marvin::model::may_retire(&shared, 0));
    assert!(marvin::model::may_retire(&env(Objective::FleetHours), 0));
    assert!(marvin::model::may_retire(&env(Objective::Makespan), 0));
    let r = env(Objective::Makespan)
        .run(&mut Greedy::default(), Execution::Async)
        .expect("runs");
    assert_eq!(r.objective, Objective::Makespan);
    let slowest = r.agent_times_s.iter().copied().fold(0.0, f64::max);
    assert!((r.makespan_h - slowest / 3600.0).abs() < 1e-12);
    assert!((r.objective_cost_h() - r.makespan_h).abs() < 1e-12);
    assert!((r.cost_h - r.agent_times_s.iter().sum::<f64>() / 3600.0).abs() < 1e-12);
}
