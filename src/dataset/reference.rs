//! Export in the layout the original PyTorch implementation of MARVIN loads.
//!
//! `marvin dataset export DIR --format marvin-ref --out OUT` writes
//! `OUT/marvin/data/{train,val,test}_graphs/<n>_<id>.json`, one JSON object per graph (n = number
//! of segments, id = dataset id). Matrices are nested lists, row i = from node i; node i is the
//! dataset graph's node i (segments in ascending segment-id order). Keys:
//!
//! | key | shape | what it holds |
//! |---|---|---|
//! | `points` | n x 2 | segment midpoints, projected metres (x east, y north) in the city's local projection |
//! | `speeds` | n | free-flow speed of each segment, m/s |
//! | `adj` | n x n | binary adjacency: 1 where the transition i -> j exists, else 0 |
//! | `transition_matrix` | n x n | edge weights W: free-flow seconds to drive j when coming from i, 0 where no edge |
//! | `norm_trans` | n x n | W with each row divided by its sum (rows sum to 1; a row without edges stays 0) |
//! | `pred` | n x n | next hop: the node after i on a shortest path i -> j; i itself when i == j (follow it from i until j to rebuild the path) |
//! | `dense` | n x n | all-pairs shortest free-flow times D, seconds; `D[i][i] = 0` |
//! | `actual_distance` | n x n | metres driven along those shortest-time paths (lengths of every segment entered after i up to and including j) |
//! | `dense_norm` | n x n | (D - mean) / std over all n² entries of D (std 0 replaced by 1) |

use super::{Dataset, GraphRecord, Split};
use crate::error::{Error, Result};
use crate::fsutil::write_atomic;
use nalgebra::DMatrix;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// One graph in the reference layout (see the module documentation for each key).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RefGraph {
    /// Projected midpoints, metres.
    pub points: Vec<[f64; 2]>,
    /// Free-flow speeds, m/s.
    pub speeds: Vec<f64>,
    /// Binary adjacency.
    pub adj: Vec<Vec<f64>>,
    /// Edge-weight matrix (0 where no edge).
    pub transition_matrix: Vec<Vec<f64>>,
    /// Row-normalised edge-weight matrix.
    pub norm_trans: Vec<Vec<f64>>,
    /// Next-hop matrix.
    pub pred: Vec<Vec<u32>>,
    /// All-pairs shortest times, seconds.
    pub dense: Vec<Vec<f64>>,
    /// All-pairs metres along the shortest-time paths.
    pub actual_distance: Vec<Vec<f64>>,
    /// Normalised dense matrix.
    pub dense_norm: Vec<Vec<f64>>,
}

fn rows<T: nalgebra::Scalar + Copy>(m: &DMatrix<T>) -> Vec<Vec<T>> {
    (0..m.nrows())
        .map(|i| m.row(i).iter().copied().collect())
        .collect()
}

impl RefGraph {
    /// Converts one dataset graph.
    pub fn from_record(g: &GraphRecord) -> RefGraph {
        let w = g.weight_matrix();
        let mut norm = w.clone();
        for mut row in norm.row_iter_mut() {
            let s: f64 = row.sum();
            if s > 0.0 {
                row /= s;
            }
        }
        RefGraph {
            points: g.positions.clone(),
            speeds: g.speeds_mps.clone(),
            adj: rows(&g.adjacency()),
            transition_matrix: rows(&w),
            norm_trans: rows(&norm),
            pred: rows(&g.next_hop),
            dense: rows(&g.dist_s),
            actual_distance: rows(&g.path_length_matrix()),
            dense_norm: rows(&g.dense_norm),
        }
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

/// Writes every graph of the dataset in the reference layout; returns how many were written.
pub fn export(ds: &Dataset, out: &Path) -> Result<usize> {
    for s in Split::ALL {
        let d = split_dir(out, s);
        std::fs::create_dir_all(&d).map_err(|e| Error::io(&d, e))?;
    }
    let graphs: Vec<&GraphRecord> = ds.graphs().collect();
    graphs.par_iter().try_for_each(|g| {
        let path = graph_file(out, g);
        let json = serde_json::to_vec(&RefGraph::from_record(g)).map_err(|source| Error::Json {
            path: path.clone(),
            source,
        })?;
        write_atomic(&path, &json)
    })?;
    Ok(graphs.len())
}
