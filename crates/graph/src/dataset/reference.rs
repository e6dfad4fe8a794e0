//! Export in the layout the original PyTorch implementation of MARVIN (uber-research/MARVIN)
//! loads.
//!
//! `marvin dataset export DIR --format marvin-ref --out OUT` writes
//! `OUT/marvin/data/{train,val,test}_graphs/<n>_<id>.json`, one JSON object per graph (n = number
//! of segments, id = dataset id), and last `OUT/marvin/data/marvin-ref.json` =
//! `{"format": "marvin-ref", "version": REF_VERSION, "graphs": count}` ([`REF_VERSION`]; it sits
//! outside the `*_graphs` folders because the original loader parses every file name in them as
//! `<n>_...`). Matrices are nested lists, row i = from node i; node i is the dataset graph's
//! node i (segments in ascending segment-id order).
//!
//! # What the original code reads
//!
//! The original's loader (`marvin/graph_gen/generate.py`, `DataGenerator._load_dataset` and
//! `DataGenerator.get_graph`) turns every key but `points` into a `torch.tensor` (lists of floats
//! become float32, lists of integers int64) and keeps only files whose `<n>` satisfies
//! `min_size < n < max_size` (strictly). Its keys are the attributes of `ProcessedGraph`
//! (`marvin/models/general.py`, `ProcessedGraph.__init__`), which derives all of them from one
//! sparse weight matrix `W` (0 = no edge):
//!
//! ```text
//! adj               = W / W.max()
//! transition_matrix = (adj > 0).float()
//! dense             = optimized.fw(adj)        (n <= 100; Floyd–Warshall keeping the diagonal)
//! pred              = optimized.fw_pred(adj)
//! actual_distance   = dense * W.max()
//! dense_norm        = (dense - dense.mean()) / (1e-5 + dense.std())   (torch std: unbiased)
//! ```
//!
//! `optimized.fw` (`marvin/utils/utils.py`, class `optimized`) is the authors' own C++
//! Floyd–Warshall, written "so that the distance from each node to itself is also calculated":
//! its diagonal is the shortest cycle, not 0 (above 100 nodes `ProcessedGraph` falls back to
//! scipy's `floyd_warshall`, whose diagonal is 0 and whose predecessor diagonal is -9999).
//!
//! How those keys are consumed (`marvin/trainers/generic.py`, `Trainer.get_static_features`,
//! `get_dynamic_features`, `validation_stats`; `marvin/trainers/IL.py` and `RL.py`, `run_batch`;
//! `marvin/models/marvin.py`, `NoLSTM.transition_matrix` / `dense_matrix`;
//! `marvin/models/other.py`, `GATNet.transition_matrix`, `GVIN.forward`;
//! `marvin/traffic_simulation/traffic_sim.py`, `perform_timestep`):
//!
//! - `adj` is the network's W input (`LearnedDistance(x, adj, dense_norm)`, GVIN's kernel), the
//!   static features (degrees from `adj > 0`, weight sums from `adj.sum(0)` / `adj.sum(1)`), the
//!   agent-adjacency feature `adj[pos] > 0`, the traffic simulation's transition matrix, and the
//!   oracle's cost matrix: `solution_matrix = adj * actual_distance.max() / dense.max()`
//!   ("normalize the cost to the original street lengths"), Floyd–Warshall'd and handed to
//!   LKH-3 (`optimized.LKH`).
//! - `transition_matrix` (0/1) is GATNet's attention mask (0 -> -inf).
//! - `dense[pos]` is a node feature (scaled by its column maximum, so only ratios matter).
//! - `dense_norm` is the network's dense-distance input.
//! - `pred` and `actual_distance` drive the agents: a chosen target `a` is reached by repeated
//!   `next = pred[pos, a]`, charging `actual_distance[pos, next]` per hop (divided by the traffic
//!   factor), and at least one hop is made even when `a == pos` (so re-entering one's own segment
//!   goes round a cycle). The agents' cost is compared with the oracle's (`relative performance`
//!   = oracle / agents), so `actual_distance` must be in the units of `solution_matrix`, that is
//!   of W: `actual_distance.max() / dense.max()` has to equal `W.max()`.
//!
//! # What we write
//!
//! W is the dataset's edge-weight matrix ([`GraphRecord::weight_matrix`]): `W[i][j]` = free-flow
//! seconds to drive segment j when coming from i (the time our environment charges), 0 where
//! there is no transition i -> j. All times are therefore free-flow seconds (the original's
//! comment speaks of street lengths; its arithmetic only needs one unit throughout).
//! `D` = shortest free-flow times ([`GraphRecord::dist_s`]) with the diagonal replaced by the
//! shortest cycle through each segment (`min over i -> u of W[i][u] + D[u][i]`, where a
//! self-loop i -> i, which some segments have, is a cycle of its own weight;
//! [`super::apsp::shortest_cycle_hops`], the cycle the environment drives when an agent
//! re-enters its own segment).
//!
//! | key | shape, type | definition |
//! |---|---|---|
//! | `points` | n x 2 floats | segment midpoints, projected metres (x east, y north) in the city's local projection; the original only saves them for drawing |
//! | `speeds` | n floats | free-flow speed of each segment, m/s; the original reads no speeds |
//! | `adj` | n x n floats | `W / max(W)`: in (0, 1] where the transition i -> j exists, the largest weight is 1, else 0 |
//! | `transition_matrix` | n x n floats | `adj > 0`: 1.0 where the transition i -> j exists, else 0.0 |
//! | `norm_trans` | n x n floats | W with each row divided by its sum (rows sum to 1). Ours, kept for inspection: the original reads no such key |
//! | `pred` | n x n integers | next hop: the node after i on a shortest path i -> j; on the diagonal the first node after i on its shortest cycle (i itself for a self-loop; follow it from i until back at i) |
//! | `dense` | n x n floats | `D / max(W)`: shortest times in units of the largest edge weight, diagonal = shortest cycle (never 0) |
//! | `actual_distance` | n x n floats | `D` = `dense * max(W)`: free-flow seconds of those paths and cycles (the time of every segment entered after i up to and including j) |
//! | `dense_norm` | n x n floats | `(dense - mean) / (1e-5 + std)`, mean and unbiased (n² - 1) standard deviation over all n² entries of `dense`, diagonal included |
//!
//! Direction: in the original the row is the origin wherever costs are computed (its
//! Floyd–Warshall, `pred[pos, target]`, `actual_distance[pos, next]`), so we write row i = from i.
//! Some of its comments read the other way (`adj.sum(0)` is called "output edges", and
//! `perform_timestep` normalises columns as if column j were j's outflow); those are the
//! original's own and apply to whatever it is given.
//!
//! Version 1 (before [`REF_VERSION`] 2; it wrote no version file) had `adj` and
//! `transition_matrix` swapped, `dense` in seconds with a 0 diagonal, `actual_distance` in metres,
//! `pred[i][i] = i` and `dense_norm` copied from the dataset (0 diagonal, population std).

use super::env_graph::EnvGraph;
use super::{Dataset, GraphRecord, Split};
use marvin_base::error::{Error, Result};
use marvin_base::fsutil::write_atomic;
use nalgebra::DMatrix;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Version of the export layout, written to `OUT/marvin/data/marvin-ref.json`.
pub const REF_VERSION: u32 = 2;

/// One graph in the reference layout (see the module documentation for each key).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RefGraph {
    /// Projected midpoints, metres.
    pub points: Vec<[f64; 2]>,
    /// Free-flow speeds, m/s.
    pub speeds: Vec<f64>,
    /// W / max(W).
    pub adj: Vec<Vec<f64>>,
    /// Binary adjacency (1 where i -> j exists).
    pub transition_matrix: Vec<Vec<f64>>,
    /// Row-normalised W (ours; not read by the original).
    pub norm_trans: Vec<Vec<f64>>,
    /// Next-hop matrix; the diagonal holds the first hop of the shortest cycle.
    pub pred: Vec<Vec<u32>>,
    /// D / max(W), diagonal = shortest cycle.
    pub dense: Vec<Vec<f64>>,
    /// D, free-flow seconds (= dense * max(W)).
    pub actual_distance: Vec<Vec<f64>>,
    /// (dense - mean) / (1e-5 + unbiased std).
    pub dense_norm: Vec<Vec<f64>>,
}

/// Contents of `OUT/marvin/data/marvin-ref.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RefManifest {
    /// Always `marvin-ref`.
    pub format: String,
    /// [`REF_VERSION`] of the writer.
    pub version: u32,
    /// Graphs written.
    pub graphs: usize,
}

fn rows<T: nalgebra::Scalar + Copy>(m: &DMatrix<T>) -> Vec<Vec<T>> {
    (0..m.nrows())
        .map(|i| m.row(i).iter().copied().collect())
        .collect()
}

impl RefGraph {
    /// Converts one dataset graph.
    pub fn from_record(g: &GraphRecord) -> Result<RefGraph> {
        let n = g.len();
        let w = g.weight_matrix();
        let max_w = w.max();
        if !(max_w > 0.0 && max_w.is_finite()) {
            return Err(Error::Invalid(format!(
                "graph {}: largest edge weight is {max_w}; the reference layout divides by it",
                g.id
            )));
        }
        let mut norm = w.clone();
        for mut row in norm.row_iter_mut() {
            let s: f64 = row.sum();
            if s > 0.0 {
                row /= s;
            }
        }
        let env = EnvGraph::from_record(g);
        let cycles = super::apsp::shortest_cycle_hops(&g.dist_s, &env.out_edges)?;
        let mut d = g.dist_s.clone();
        let mut pred = g.next_hop.clone();
        for (v, &(c, hop)) in cycles.iter().enumerate() {
            let Some(u) = hop else {
                return Err(Error::Invalid(format!(
                    "graph {}: segment {v} lies on no cycle",
                    g.id
                )));
            };
            d[(v, v)] = c;
            pred[(v, v)] = u as u32;
        }
        let dense = &d / max_w;
        let count = (n * n) as f64;
        let mean = dense.sum() / count;
        let var = if n * n > 1 {
            dense.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (count - 1.0)
        } else {
            0.0
        };
        let dense_norm = dense.map(|x| (x - mean) / (1e-5 + var.sqrt()));
        Ok(RefGraph {
            points: g.positions.clone(),
            speeds: g.speeds_mps.clone(),
            adj: rows(&(&w / max_w)),
            transition_matrix: rows(&g.adjacency()),
            norm_trans: rows(&norm),
            pred: rows(&pred),
            dense: rows(&dense),
            actual_distance: rows(&d),
            dense_norm: rows(&dense_norm),
        })
    }
}

/// Folder of one split inside the export root.
pub fn split_dir(out: &Path, split: Split) -> PathBuf {
    out.join("marvin")
        .join("data")
        .join(format!("{}_graphs", split.as_str()))
}

/// File of one graph inside the export root.
pub fn graph_file(out: &Path, g: &GraphRecord) -> PathBuf {
    split_dir(out, g.split).join(format!("{}_{}.json", g.n, g.id))
}

/// The version file inside the export root.
pub fn manifest_file(out: &Path) -> PathBuf {
    out.join("marvin").join("data").join("marvin-ref.json")
}

/// Writes every graph of the dataset in the reference layout, then the version file; returns
/// how many graphs were written.
pub fn export(ds: &Dataset, out: &Path) -> Result<usize> {
    for s in Split::ALL {
        let d = split_dir(out, s);
        std::fs::create_dir_all(&d).map_err(|e| Error::io(&d, e))?;
    }
    let graphs: Vec<&GraphRecord> = ds.graphs().collect();
    graphs.par_iter().try_for_each(|g| {
        let path = graph_file(out, g);
        let json =
            serde_json::to_vec(&RefGraph::from_record(g)?).map_err(|source| Error::Json {
                path: path.clone(),
                source,
            })?;
        write_atomic(&path, &json)
    })?;
    let path = manifest_file(out);
    let manifest = RefManifest {
        format: "marvin-ref".into(),
        version: REF_VERSION,
        graphs: graphs.len(),
    };
    let json = serde_json::to_vec_pretty(&manifest).map_err(|source| Error::Json {
        path: path.clone(),
        source,
    })?;
    write_atomic(&path, &json)?;
    Ok(graphs.len())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::{apsp, Edge};

    /// 0 -> 1 -> 2 -> 0 and 1 -> 0, free-flow times 10, 20, 40 s.
    fn triangle() -> GraphRecord {
        let t = [10.0, 20.0, 40.0];
        let edges: Vec<Edge> = [(0, 1), (1, 0), (1, 2), (2, 0)]
            .into_iter()
            .map(|(from, to)| Edge {
                from,
                to,
                weight_s: t[to as usize],
            })
            .collect();
        let ap = apsp::all_pairs(3, &edges, apsp::Method::FloydWarshall);
        GraphRecord {
            id: 5,
            split: Split::Train,
            city: "hand".into(),
            bucket: None,
            attempt: 0,
            seed_segment: 0,
            n: 3,
            segment_ids: vec![0, 1, 2],
            segment_keys: vec!["0_0f".into(), "1_0f".into(), "2_0f".into()],
            lengths_m: vec![100.0, 200.0, 400.0],
            speeds_mps: vec![10.0; 3],
            free_flow_s: t.to_vec(),
            lanes: vec![1; 3],
            positions: vec![[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]],
            lonlat: vec![[0.0, 0.0]; 3],
            edges,
            dist_s: ap.dist,
            cycle_s: vec![0.0; 3],
            next_hop: ap.next_hop,
            dense_mean: 0.0,
            dense_std: 1.0,
            dense_norm: DMatrix::zeros(3, 3),
            features: DMatrix::zeros(3, 4),
        }
    }

    fn assert_rows(got: &[Vec<f64>], want: [[f64; 3]; 3], what: &str) {
        for (i, (g, w)) in got.iter().zip(want).enumerate() {
            for (j, (a, b)) in g.iter().zip(w).enumerate() {
                assert!((a - b).abs() < 1e-12, "{what}[{i}][{j}] = {a}, want {b}");
            }
        }
    }

    #[test]
    fn fields_follow_processed_graph() {
        let r = RefGraph::from_record(&triangle()).expect("converts");
        // max(W) = 40 s.
        assert_rows(
            &r.adj,
            [[0.0, 0.5, 0.0], [0.25, 0.0, 1.0], [0.25, 0.0, 0.0]],
            "adj",
        );
        assert_rows(
            &r.transition_matrix,
            [[0.0, 1.0, 0.0], [1.0, 0.0, 1.0], [1.0, 0.0, 0.0]],
            "transition_matrix",
        );
        // Cycles: 0 -> 1 -> 0 = 30 s, 1 -> 0 -> 1 = 30 s, 2 -> 0 -> 1 -> 2 = 70 s.
        assert_rows(
            &r.actual_distance,
            [[30.0, 20.0, 60.0], [10.0, 30.0, 40.0], [10.0, 30.0, 70.0]],
            "actual_distance",
        );
        assert_rows(
            &r.dense,
            [[0.75, 0.5, 1.5], [0.25, 0.75, 1.0], [0.25, 0.75, 1.75]],
            "dense",
        );
        assert_eq!(r.pred, vec![vec![1, 1, 1], vec![0, 0, 2], vec![0, 0, 0]]);
        // torch: (dense - dense.mean()) / (1e-5 + dense.std()), unbiased std.
        assert_rows(
            &r.dense_norm,
            [
                [
                    -0.16168727949685727,
                    -0.6467491179874288,
                    1.2934982359748575,
                ],
                [
                    -1.1318109564780006,
                    -0.16168727949685727,
                    0.32337455899371437,
                ],
                [
                    -1.1318109564780006,
                    -0.16168727949685727,
                    1.7785600744654293,
                ],
            ],
            "dense_norm",
        );
        assert_rows(
            &r.norm_trans,
            [[0.0, 1.0, 0.0], [0.2, 0.0, 0.8], [1.0, 0.0, 0.0]],
            "norm_trans",
        );
    }

    #[test]
    fn a_graph_without_edges_is_refused() {
        let mut g = triangle();
        g.edges.clear();
        assert!(RefGraph::from_record(&g).is_err());
    }
}
