//! Traffic: where the hidden congestion of every segment comes from.
//!
//! [`MacroModel`] is the built-in macroscopic model of docs/design.md §5 (paper §5, "Traffic
//! simulation"): a first-order node flow model in the style of the cell transmission model. Densities start
//! uniform at random in [0, 1]; each of the 10 steps solves one linear program that moves as much
//! traffic as the junctions allow, then updates the densities. The result is the equilibrium
//! congestion the episode is played in; the time to enter a segment is its free-flow time times
//! [`slowdown`]. SUMO stands in for this model through the same [`TrafficModel`] trait.

use good_lp::{constraint, variable, Expression, ProblemVariables, Solution, SolverModel};
use marvin_base::error::{Error, Result};
use marvin_graph::dataset::env_graph::EnvGraph;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// The exponent gamma of v = v_max (1 - rho^gamma) (paper: 3).
pub const GAMMA: i32 = 3;
/// Slowest speed as a fraction of free flow: the slowdown factor is capped at 4.
pub const MIN_SPEED_FRACTION: f64 = 0.25;

/// How much slower than free flow a segment with congestion `rho` is driven: 1 to 4.
pub fn slowdown(rho: f64) -> f64 {
    1.0 / (1.0 - rho.clamp(0.0, 1.0).powi(GAMMA)).max(MIN_SPEED_FRACTION)
}

/// The density whose [`slowdown`] is `factor` (observed / free-flow time, 1 to 4; outside, the
/// nearest end; not a number: free flow): how an expected slowdown is written as a congestion
/// field, and how the co-simulation turns a measured traversal time into the congestion the
/// fleet knows.
pub fn density_of_slowdown(factor: f64) -> f64 {
    if !factor.is_finite() {
        return 0.0;
    }
    let f = factor.clamp(1.0, 1.0 / MIN_SPEED_FRACTION);
    (1.0 - 1.0 / f).cbrt()
}

/// The congestion a traffic model found, with what it took to find it.
#[derive(Debug, Clone, PartialEq)]
pub struct Congestion {
    /// Density rho in [0, 1] per segment.
    pub rho: Vec<f64>,
    /// Total flow moved in each step (lane-metres per second), for diagnostics.
    pub step_flows: Vec<f64>,
}

impl Congestion {
    /// No traffic at all: every segment at free flow.
    pub fn free_flow(n: usize) -> Self {
        Congestion {
            rho: vec![0.0; n],
            step_flows: Vec::new(),
        }
    }

    /// Slowdown factor per segment.
    pub fn factors(&self) -> Vec<f64> {
        self.rho.iter().map(|&r| slowdown(r)).collect()
    }
}

/// The model that draws an episode's hidden congestion, wherever an evaluation, a training run
/// or a macro run names it: none (free flow) or the built-in macroscopic model. SUMO is not one:
/// its congestion is the co-simulation itself, a run backend of whole scenarios
/// (`marvin_sim::scenario::Backend`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum EpisodeTraffic {
    /// No congestion: free flow everywhere.
    None,
    /// The built-in macroscopic node flow model.
    Macro,
}

impl EpisodeTraffic {
    /// The name in files and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            EpisodeTraffic::None => "none",
            EpisodeTraffic::Macro => "macro",
        }
    }

    /// The model that draws an episode's hidden congestion.
    pub fn model(self) -> Box<dyn TrafficModel> {
        match self {
            EpisodeTraffic::None => Box::new(NoTraffic),
            EpisodeTraffic::Macro => Box::new(MacroModel::default()),
        }
    }
}

impl std::fmt::Display for EpisodeTraffic {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for EpisodeTraffic {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "none" => Ok(EpisodeTraffic::None),
            "macro" => Ok(EpisodeTraffic::Macro),
            "sumo" => Err(Error::Invalid(
                "SUMO traffic runs whole scenarios (`marvin run`); dataset episodes take \
                 `none` or `macro`"
                    .into(),
            )),
            o => Err(Error::Invalid(format!(
                "unknown traffic model {o:?}; known: none, macro"
            ))),
        }
    }
}

/// A source of hidden congestion for an episode.
pub trait TrafficModel: Send + Sync {
    /// Short name for reports.
    fn name(&self) -> &'static str;
    /// Draws the congestion of every segment of `g` for one episode.
    fn congestion(&self, g: &EnvGraph, rng: &mut ChaCha8Rng) -> Result<Congestion>;
}

/// No congestion: every segment at free flow (`--traffic none`).
#[derive(Debug, Clone, Copy, Default)]
pub struct NoTraffic;

impl TrafficModel for NoTraffic {
    fn name(&self) -> &'static str {
        "none"
    }
    fn congestion(&self, g: &EnvGraph, _rng: &mut ChaCha8Rng) -> Result<Congestion> {
        Ok(Congestion::free_flow(g.n))
    }
}

/// The macroscopic node flow model (`--traffic macro`).
#[derive(Debug, Clone, Copy)]
pub struct MacroModel {
    /// Number of flow steps from the random start (paper: 10).
    pub steps: usize,
}

impl Default for MacroModel {
    fn default() -> Self {
        MacroModel { steps: 10 }
    }
}

/// The flows of one step: `flows[k]` on the k-th transition in `g.out_edges` order.
#[derive(Debug, Clone, PartialEq)]
pub struct StepFlows {
    /// Flow per transition, lane-metres per second.
    pub flows: Vec<f64>,
    /// Objective value: total flow.
    pub total: f64,
}

/// Capacity of a segment: lanes times speed limit (lane-metres per second), as in the paper.
fn capacity(g: &EnvGraph, v: usize) -> f64 {
    f64::from(g.lanes[v].max(1)) * g.speeds_mps[v]
}

/// Solves one step's LP: maximise the total flow over all transitions subject to
/// - supply: what leaves u is at most its sending flow rho_u * cap_u,
/// - receiving capacity: what enters v is at most (1 - rho_v) * cap_v,
/// - damping: the flow u -> v is at most its turn share of u's sending flow (share in proportion
///   to the receiving capacities of u's successors), so one exit cannot drain a whole road and the
///   densities move smoothly instead of oscillating.
pub fn solve_step(g: &EnvGraph, rho: &[f64]) -> Result<StepFlows> {
    let mut vars = ProblemVariables::new();
    let mut flow_vars = Vec::with_capacity(g.edge_count());
    let mut inflow: Vec<Expression> = vec![Expression::from(0.0); g.n];
    let mut outflow: Vec<Expression> = vec![Expression::from(0.0); g.n];
    let mut bounds = Vec::with_capacity(g.edge_count());
    for u in 0..g.n {
        let send = rho[u] * capacity(g, u);
        let total_cap: f64 = g.out_edges[u].iter().map(|&(v, _)| capacity(g, v)).sum();
        for &(v, _) in &g.out_edges[u] {
            let share = if total_cap > 0.0 {
                capacity(g, v) / total_cap
            } else {
                0.0
            };
            let x = vars.add(variable().min(0.0).max(share * send));
            inflow[v] += x;
            outflow[u] += x;
            flow_vars.push(x);
            bounds.push(share * send);
        }
    }
    let objective: Expression = flow_vars.iter().copied().sum();
    let mut problem = vars.maximise(objective).using(good_lp::microlp);
    for u in 0..g.n {
        let send = rho[u] * capacity(g, u);
        let receive = (1.0 - rho[u]) * capacity(g, u);
        problem = problem.with(constraint!(outflow[u].clone() <= send));
        problem = problem.with(constraint!(inflow[u].clone() <= receive));
    }
    let solution = problem
        .solve()
        .map_err(|e| Error::Invalid(format!("traffic LP could not be solved: {e}")))?;
    let flows: Vec<f64> = flow_vars
        .iter()
        .zip(&bounds)
        .map(|(&x, &b)| solution.value(x).clamp(0.0, b))
        .collect();
    let total = flows.iter().sum();
    Ok(StepFlows { flows, total })
}

impl MacroModel {
    /// Runs the model from given initial densities.
    pub fn run_from(&self, g: &EnvGraph, mut rho: Vec<f64>) -> Result<Congestion> {
        // One step lasts the shortest free-flow time, so no segment can send more than it holds
        // (the CFL condition of the cell transmission model).
        let dt = g
            .free_flow_s
            .iter()
            .copied()
            .fold(f64::INFINITY, f64::min)
            .max(1e-3);
        let mut step_flows = Vec::with_capacity(self.steps);
        for _ in 0..self.steps {
            let step = solve_step(g, &rho)?;
            let mut delta = vec![0.0; g.n];
            let mut k = 0;
            for u in 0..g.n {
                for &(v, _) in &g.out_edges[u] {
                    delta[u] -= step.flows[k];
                    delta[v] += step.flows[k];
                    k += 1;
                }
            }
            for v in 0..g.n {
                let storage = f64::from(g.lanes[v].max(1)) * g.lengths_m[v];
                rho[v] = (rho[v] + dt * delta[v] / storage).clamp(0.0, 1.0);
            }
            step_flows.push(step.total);
        }
        Ok(Congestion { rho, step_flows })
    }
}

impl TrafficModel for MacroModel {
    fn name(&self) -> &'static str {
        "macro"
    }
    fn congestion(&self, g: &EnvGraph, rng: &mut ChaCha8Rng) -> Result<Congestion> {
        let rho: Vec<f64> = (0..g.n).map(|_| rng.random::<f64>()).collect();
        self.run_from(g, rho)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use marvin_graph::dataset::Edge;

    /// Segments of 100 m at 10 m/s with one lane: capacity 10, free-flow time 10 s.
    fn graph(n: usize, edges: &[(u32, u32)]) -> EnvGraph {
        let edges: Vec<Edge> = edges
            .iter()
            .map(|&(from, to)| Edge {
                from,
                to,
                weight_s: 10.0,
            })
            .collect();
        EnvGraph::from_parts(
            n,
            &edges,
            vec![10.0; n],
            vec![100.0; n],
            vec![10.0; n],
            vec![1; n],
            None,
        )
    }

    #[test]
    fn slowdown_is_one_to_four() {
        assert_eq!(slowdown(0.0), 1.0);
        assert!((slowdown(0.5) - 1.0 / 0.875).abs() < 1e-12);
        assert_eq!(slowdown(1.0), 4.0);
        assert_eq!(slowdown(0.95), 4.0);
    }

    #[test]
    fn density_of_slowdown_inverts_slowdown() {
        for f in [1.0, 1.2, 2.0, 3.5, 4.0] {
            assert!((slowdown(density_of_slowdown(f)) - f).abs() < 1e-9, "{f}");
        }
        assert_eq!(density_of_slowdown(0.5), 0.0);
        assert_eq!(slowdown(density_of_slowdown(9.0)), 4.0);
        for &r in &[0.0, 0.3, 0.6, 0.8, 0.9] {
            let f = slowdown(r);
            assert!((density_of_slowdown(f) - r).abs() < 1e-9, "{r}");
        }
        assert!((slowdown(density_of_slowdown(10.0)) - 4.0).abs() < 1e-9);
    }

    #[test]
    fn merge_is_limited_by_the_receiving_segment() {
        // 0 -> 2 and 1 -> 2 (and 2 -> 0, 2 -> 1 to close the graph). Sending 8 and 6, segment 2
        // can take (1 - 0.5) * 10 = 5: the optimum moves exactly 5 into it. Segment 2 sends
        // 0.5 * 10 = 5, split by capacity 2.5 / 2.5 towards 0 and 1, which can receive 2 and 4:
        // 2 + 2.5 = 4.5 more. Total 9.5.
        let g = graph(3, &[(0, 2), (1, 2), (2, 0), (2, 1)]);
        let step = solve_step(&g, &[0.8, 0.6, 0.5]).expect("LP solves");
        assert!(
            (step.flows[0] + step.flows[1] - 5.0).abs() < 1e-6,
            "{step:?}"
        );
        assert!((step.flows[2] - 2.0).abs() < 1e-6, "{step:?}");
        assert!((step.flows[3] - 2.5).abs() < 1e-6, "{step:?}");
        assert!((step.total - 9.5).abs() < 1e-6);
    }

    #[test]
    fn diverge_respects_turn_shares() {
        // 0 -> 1, 0 -> 2 (and back). Segment 0 sends 8, 4 per exit by the turn shares; 1 can
        // receive only 1, 2 can receive 9: flows 1 and 4.
        let g = graph(3, &[(0, 1), (0, 2), (1, 0), (2, 0)]);
        let step = solve_step(&g, &[0.8, 0.9, 0.1]).expect("LP solves");
        assert!((step.flows[0] - 1.0).abs() < 1e-6, "{step:?}");
        assert!((step.flows[1] - 4.0).abs() < 1e-6, "{step:?}");
    }

    #[test]
    fn densities_stay_in_range_and_traffic_is_conserved() {
        let g = graph(4, &[(0, 1), (1, 2), (2, 3), (3, 0), (1, 3), (3, 1)]);
        let rho0 = vec![0.9, 0.1, 0.7, 0.3];
        let out = MacroModel::default()
            .run_from(&g, rho0.clone())
            .expect("runs");
        assert!(out.rho.iter().all(|r| (0.0..=1.0).contains(r)));
        let before: f64 = rho0.iter().sum();
        let after: f64 = out.rho.iter().sum();
        assert!(
            (before - after).abs() < 1e-9,
            "a closed network keeps its vehicles"
        );
        assert_eq!(out.step_flows.len(), 10);
        assert_ne!(out.rho, rho0, "traffic moved");
    }
}
