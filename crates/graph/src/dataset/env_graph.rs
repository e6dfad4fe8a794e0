//! The static road graph an episode runs on, in the shape the environment's hot loop wants.

use crate::dataset::{apsp, Edge, GraphRecord};
use nalgebra::DMatrix;

/// A strongly connected segment graph with adjacency lists and free-flow all-pairs times.
#[derive(Debug, Clone)]
pub struct EnvGraph {
    /// Number of segments.
    pub n: usize,
    /// Successors of each segment with the free-flow time to enter them.
    pub out_edges: Vec<Vec<(usize, f64)>>,
    /// Predecessors of each segment.
    pub in_edges: Vec<Vec<usize>>,
    /// Free-flow time to drive each segment, seconds (t_v).
    pub free_flow_s: Vec<f64>,
    /// Segment lengths, metres.
    pub lengths_m: Vec<f64>,
    /// Free-flow speeds, m/s.
    pub speeds_mps: Vec<f64>,
    /// Lanes per segment (1 where unknown).
    pub lanes: Vec<u8>,
    /// All-pairs shortest free-flow times, seconds (0 on the diagonal: the empty path).
    pub dist_s: DMatrix<f64>,
    /// Shortest free-flow cycle through each segment, seconds: leave it and enter it again,
    /// which is what choosing the segment one is on costs (the diagonal of D the network reads).
    pub cycle_s: Vec<f64>,
    /// Static node features of docs/design.md §6 (in/out weight sums, in/out degrees),
    /// unscaled, n x 4.
    pub static_features: DMatrix<f64>,
}

impl EnvGraph {
    /// Builds the environment graph of a dataset record.
    pub fn from_record(g: &GraphRecord) -> Self {
        Self::from_parts(
            g.len(),
            &g.edges,
            g.free_flow_s.clone(),
            g.lengths_m.clone(),
            g.speeds_mps.clone(),
            g.lanes.clone(),
            Some(g.dist_s.clone()),
        )
    }

    /// Builds from edges and per-segment attributes; computes all-pairs times and shortest
    /// cycles if not given.
    pub fn from_parts(
        n: usize,
        edges: &[Edge],
        free_flow_s: Vec<f64>,
        lengths_m: Vec<f64>,
        speeds_mps: Vec<f64>,
        lanes: Vec<u8>,
        dist_s: Option<DMatrix<f64>>,
    ) -> Self {
        let mut out_edges = vec![Vec::new(); n];
        let mut in_edges = vec![Vec::new(); n];
        for e in edges {
            out_edges[e.from as usize].push((e.to as usize, e.weight_s));
            in_edges[e.to as usize].push(e.from as usize);
        }
        let dist_s = dist_s.unwrap_or_else(|| apsp::all_pairs(n, edges, apsp::Method::Auto).dist);
        // O(edges) from D; cheaper to recompute than to trust a stored copy.
        let cycle_s = crate::dataset::apsp::shortest_cycles(&dist_s, &out_edges)
            .expect("the adjacency lists are built for the n segments of the matrix");
        let mut static_features = DMatrix::zeros(n, 4);
        for (v, outs) in out_edges.iter().enumerate() {
            static_features[(v, 1)] = outs.iter().map(|&(_, w)| w).sum();
            static_features[(v, 3)] = outs.len() as f64;
        }
        for (v, ins) in in_edges.iter().enumerate() {
            // Edge u -> v weighs the time to drive v, the same for every predecessor.
            static_features[(v, 0)] = ins.len() as f64 * free_flow_s[v];
            static_features[(v, 2)] = ins.len() as f64;
        }
        let lanes = if lanes.len() == n { lanes } else { vec![1; n] };
        EnvGraph {
            n,
            out_edges,
            in_edges,
            free_flow_s,
            lengths_m,
            speeds_mps,
            lanes,
            dist_s,
            cycle_s,
            static_features,
        }
    }

    /// Entry (i, j) of D as the network reads it: the shortest time from i to j, and the
    /// shortest cycle on the diagonal (0 for a segment on no cycle, which a strongly connected
    /// graph of more than one segment does not have).
    pub fn dense_s(&self, i: usize, j: usize) -> f64 {
        if i == j {
            Some(self.cycle_s[i])
                .filter(|c| c.is_finite())
                .unwrap_or(0.0)
        } else {
            self.dist_s[(i, j)]
        }
    }

    /// Number of directed transitions.
    pub fn edge_count(&self) -> usize {
        self.out_edges.iter().map(Vec::len).sum()
    }
}

/// A strongly connected synthetic street graph of `n` segments: a two-way ring with one random
/// chord per segment, free-flow times 5–60 s (the shape the speed benchmarks time).
pub fn synthetic(n: usize, seed: u64) -> EnvGraph {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let t: Vec<f64> = (0..n).map(|_| rng.random_range(5.0..60.0)).collect();
    let mut edges = Vec::new();
    for i in 0..n {
        let mut succ = vec![(i + 1) % n, (i + n - 1) % n, rng.random_range(0..n)];
        succ.sort_unstable();
        succ.dedup();
        for j in succ.into_iter().filter(|&j| j != i) {
            edges.push(crate::dataset::Edge {
                from: i as u32,
                to: j as u32,
                weight_s: t[j],
            });
        }
    }
    EnvGraph::from_parts(
        n,
        &edges,
        t,
        vec![100.0; n],
        vec![10.0; n],
        vec![1; n],
        None,
    )
}
