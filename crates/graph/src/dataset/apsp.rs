//! All-pairs shortest travel times and next hops of a small directed graph, and the Dijkstra
//! search ([`dijkstra`]) that every shortest-path search in marvin shares.
//!
//! The time from i to j is the sum of the weights of the edges on the path, and an edge weight is
//! the time to drive its target, so it counts every segment entered after i up to and including j;
//! `dist[(i, i)] = 0`. Floyd–Warshall is used up to [`FLOYD_WARSHALL_MAX_N`] nodes (cache friendly
//! and branch-light on tiny graphs), Dijkstra from every source in parallel above (O(n m log n)
//! beats O(n³) on sparse road graphs). Both give the same times up to floating-point rounding;
//! when several shortest paths tie, their next hops may differ.

use super::Edge;
use nalgebra::DMatrix;
use rayon::prelude::*;
use std::cmp::Ordering;
use std::collections::BinaryHeap;

/// Largest graph solved by Floyd–Warshall under [`Method::Auto`].
pub const FLOYD_WARSHALL_MAX_N: usize = 150;

/// Next-hop entry of a pair with no path (never present in a strongly connected graph).
pub const NO_PATH: u32 = u32::MAX;

/// Which algorithm computes the matrices.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Method {
    /// Floyd–Warshall up to [`FLOYD_WARSHALL_MAX_N`] nodes, parallel Dijkstra above.
    Auto,
    /// Always Floyd–Warshall.
    FloydWarshall,
    /// Always Dijkstra from every source (in parallel).
    Dijkstra,
}

/// All-pairs shortest travel times and the matching next-hop matrix.
#[derive(Debug, Clone, PartialEq)]
pub struct AllPairs {
    /// `dist[(i, j)]`: shortest time from i to j, seconds (infinite when unreachable).
    pub dist: DMatrix<f64>,
    /// `next_hop[(i, j)]`: the node after i on a shortest path to j; i when i == j;
    /// [`NO_PATH`] when unreachable.
    pub next_hop: DMatrix<u32>,
}

/// Computes all-pairs shortest times over `edges` of a graph with `n` nodes.
pub fn all_pairs(n: usize, edges: &[Edge], method: Method) -> AllPairs {
    let use_fw = match method {
        Method::Auto => n <= FLOYD_WARSHALL_MAX_N,
        Method::FloydWarshall => true,
        Method::Dijkstra => false,
    };
    let (dist, next) = if use_fw {
        floyd_warshall(n, edges)
    } else {
        dijkstra_all(n, edges)
    };
    AllPairs {
        dist: DMatrix::from_row_slice(n, n, &dist),
        next_hop: DMatrix::from_row_slice(n, n, &next),
    }
}

/// The nodes of the shortest path from i to j (both included), by following next hops.
pub fn path(next_hop: &DMatrix<u32>, i: usize, j: usize) -> Option<Vec<usize>> {
    let n = next_hop.nrows();
    let mut out = vec![i];
    let mut cur = i;
    while cur != j {
        let nx = next_hop[(cur, j)];
        // A corrupt matrix could cycle; a simple path never has more than n nodes.
        if nx == NO_PATH || nx as usize >= n || out.len() > n {
            return None;
        }
        cur = nx as usize;
        out.push(cur);
    }
    Some(out)
}

/// Row-major (dist, next) by Floyd–Warshall.
fn floyd_warshall(n: usize, edges: &[Edge]) -> (Vec<f64>, Vec<u32>) {
    let mut d = vec![f64::INFINITY; n * n];
    let mut nx = vec![NO_PATH; n * n];
    for i in 0..n {
        d[i * n + i] = 0.0;
        nx[i * n + i] = i as u32;
    }
    for e in edges {
        let (a, b) = (e.from as usize, e.to as usize);
        if e.weight_s < d[a * n + b] {
            d[a * n + b] = e.weight_s;
            nx[a * n + b] = e.to;
        }
    }
    let mut row_k = vec![0.0; n];
    for k in 0..n {
        // Row k does not change during pass k (d[k][k] = 0), so a copy lets rows be borrowed apart.
        row_k.copy_from_slice(&d[k * n..(k + 1) * n]);
        for i in 0..n {
            let dik = d[i * n + k];
            if !dik.is_finite() || i == k {
                continue;
            }
            let nik = nx[i * n + k];
            let (di, ni) = (&mut d[i * n..(i + 1) * n], &mut nx[i * n..(i + 1) * n]);
            for j in 0..n {
                let c = dik + row_k[j];
                if c < di[j] {
                    di[j] = c;
                    ni[j] = nik;
                }
            }
        }
    }
    (d, nx)
}

/// Dijkstra heap entry (time, node) ordered so that the smallest time, then the smallest node,
/// pops first from a `BinaryHeap`; shared by every shortest-path search in marvin.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HeapEntry<N>(pub f64, pub N);

impl<N: Ord> Eq for HeapEntry<N> {}

impl<N: Ord> Ord for HeapEntry<N> {
    fn cmp(&self, other: &Self) -> Ordering {
        other.0.total_cmp(&self.0).then(other.1.cmp(&self.1))
    }
}

impl<N: Ord> PartialOrd for HeapEntry<N> {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}

/// Dijkstra's search, the one copy every shortest-path search in marvin runs (all pairs here,
/// the environment's drives and distances, SUMO's background routes).
///
/// `sources` are (node, distance, via) pairs to start from; `edges(v)` lists v's successors with
/// the cost of the step; `reached(u, via)` is told each time u's distance improves, coming from
/// `via` (a source's own `via` for a source), so that a caller keeps predecessors, first hops or
/// nothing. `dist` must hold infinity wherever the search may go; the search stops when `stop`
/// is settled. `heap` is the caller's, so that repeated searches allocate nothing.
pub fn dijkstra<I>(
    dist: &mut [f64],
    heap: &mut BinaryHeap<HeapEntry<usize>>,
    sources: impl IntoIterator<Item = (usize, f64, usize)>,
    edges: impl Fn(usize) -> I,
    stop: Option<usize>,
    mut reached: impl FnMut(usize, usize),
) where
    I: IntoIterator<Item = (usize, f64)>,
{
    heap.clear();
    for (v, d, via) in sources {
        if d < dist[v] {
            dist[v] = d;
            reached(v, via);
            heap.push(HeapEntry(d, v));
        }
    }
    while let Some(HeapEntry(d, v)) = heap.pop() {
        // Entries are pushed only on a strict improvement, so a stale one has a larger time.
        if d > dist[v] {
            continue;
        }
        if Some(v) == stop {
            break;
        }
        for (u, w) in edges(v) {
            let nd = d + w;
            if nd < dist[u] {
                dist[u] = nd;
                reached(u, v);
                heap.push(HeapEntry(nd, u));
            }
        }
    }
}

/// Row-major (dist, next) by Dijkstra from every source, rows in parallel.
fn dijkstra_all(n: usize, edges: &[Edge]) -> (Vec<f64>, Vec<u32>) {
    // Compressed adjacency: the hot loop reads contiguous memory.
    let mut start = vec![0usize; n + 1];
    for e in edges {
        start[e.from as usize + 1] += 1;
    }
    for i in 0..n {
        start[i + 1] += start[i];
    }
    let mut fill = start.clone();
    let mut adj = vec![(0u32, 0.0f64); edges.len()];
    for e in edges {
        adj[fill[e.from as usize]] = (e.to, e.weight_s);
        fill[e.from as usize] += 1;
    }
    let rows: Vec<(Vec<f64>, Vec<u32>)> = (0..n)
        .into_par_iter()
        .map(|s| {
            let mut dist = vec![f64::INFINITY; n];
            let mut first = vec![NO_PATH; n];
            let mut heap = BinaryHeap::new();
            let edges = |u: usize| {
                adj[start[u]..start[u + 1]]
                    .iter()
                    .map(|&(v, w)| (v as usize, w))
            };
            // The first hop of a path from s: the node itself next to s, else its via's.
            let reached = |v: usize, via: usize| {
                first[v] = if via == s { v as u32 } else { first[via] };
            };
            dijkstra(&mut dist, &mut heap, [(s, 0.0, s)], edges, None, reached);
            (dist, first)
        })
        .collect();
    let mut d = Vec::with_capacity(n * n);
    let mut nx = Vec::with_capacity(n * n);
    for (dr, nr) in rows {
        d.extend(dr);
        nx.extend(nr);
    }
    (d, nx)
}

/// Shortest cycle through every location: `cycle[v]` = min over out-edges v -> u of
/// (w(v -> u) + cost[(u, v)]), where w is the time to enter u; infinite when v has no way back.
pub fn shortest_cycles(
    cost: &DMatrix<f64>,
    out_edges: &[Vec<(usize, f64)>],
) -> marvin_base::error::Result<Vec<f64>> {
    Ok(shortest_cycle_hops(cost, out_edges)?
        .into_iter()
        .map(|(c, _)| c)
        .collect())
}

/// [`shortest_cycles`] with the first hop of each cycle: `(cycle[v], u)` for the out-edge v -> u
/// that attains the minimum (the first such edge in `out_edges[v]` on ties; `v` for a self-loop);
/// `(infinity, None)` when v has no way back. Following shortest paths from u back to v closes
/// the cycle.
pub fn shortest_cycle_hops(
    cost: &DMatrix<f64>,
    out_edges: &[Vec<(usize, f64)>],
) -> marvin_base::error::Result<Vec<(f64, Option<usize>)>> {
    let n = cost.nrows();
    if cost.ncols() != n || out_edges.len() != n {
        return Err(marvin_base::error::Error::Invalid(format!(
            "shortest_cycles: cost matrix is {}x{} but there are {} adjacency lists",
            n,
            cost.ncols(),
            out_edges.len()
        )));
    }
    let mut out = vec![(f64::INFINITY, None); n];
    for (v, edges) in out_edges.iter().enumerate() {
        for &(u, w) in edges {
            if u >= n {
                return Err(marvin_base::error::Error::Invalid(format!(
                    "shortest_cycles: edge {v} -> {u} leaves the {n} locations"
                )));
            }
            // A self-loop has cost[(v, v)] = 0 and is a cycle of its own weight.
            let back = if u == v { 0.0 } else { cost[(u, v)] };
            if w + back < out[v].0 {
                out[v] = (w + back, Some(u));
            }
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn e(from: u32, to: u32, weight_s: f64) -> Edge {
        Edge { from, to, weight_s }
    }

    #[test]
    fn ring_with_shortcut() {
        // 0 -> 1 -> 2 -> 3 -> 0, plus a slow shortcut 0 -> 2.
        let edges = [
            e(0, 1, 1.0),
            e(1, 2, 2.0),
            e(2, 3, 3.0),
            e(3, 0, 4.0),
            e(0, 2, 5.0),
        ];
        for m in [Method::FloydWarshall, Method::Dijkstra] {
            let ap = all_pairs(4, &edges, m);
            assert_eq!(ap.dist[(0, 2)], 3.0);
            assert_eq!(ap.dist[(2, 1)], 8.0);
            assert_eq!(ap.dist[(1, 1)], 0.0);
            assert_eq!(ap.next_hop[(0, 2)], 1);
            assert_eq!(ap.next_hop[(3, 3)], 3);
            assert_eq!(path(&ap.next_hop, 2, 1), Some(vec![2, 3, 0, 1]));
        }
    }

    #[test]
    fn unreachable_pairs_are_marked() {
        let ap = all_pairs(2, &[e(0, 1, 1.0)], Method::Auto);
        assert!(ap.dist[(1, 0)].is_infinite());
        assert_eq!(ap.next_hop[(1, 0)], NO_PATH);
        assert_eq!(path(&ap.next_hop, 1, 0), None);
    }
}
