//! Drawing one strongly connected subgraph of a city: grow a compact region breadth-first from a
//! random seed segment, keep the largest strongly connected component of the induced subgraph.
//!
//! Everything here works on plain adjacency lists built once per city ([`CityIndex`]) and on
//! per-thread [`Buffers`] reused across attempts, because the generator runs tens of thousands of
//! attempts and petgraph's edge iterators and fresh allocations would dominate.

use crate::graph::Segment;
use petgraph::graph::DiGraph;
use petgraph::visit::EdgeRef;
use rand::seq::SliceRandom;
use rand::Rng;
use std::collections::VecDeque;

/// Adjacency lists of a city's segment graph, indexed by petgraph node index.
#[derive(Debug, Clone)]
pub struct CityIndex {
    /// Out-neighbours with the edge weight (free-flow seconds of the target).
    pub out: Vec<Vec<(u32, f64)>>,
    /// Neighbours in either direction, sorted and deduplicated: the street network the region
    /// grows over, so that a one-way street does not stop the growth.
    pub undirected: Vec<Vec<u32>>,
}

impl CityIndex {
    /// Builds the lists from a segment graph.
    pub fn new(g: &DiGraph<Segment, f64>) -> Self {
        let n = g.node_count();
        let mut out = vec![Vec::new(); n];
        let mut undirected = vec![Vec::new(); n];
        for e in g.edge_references() {
            let (a, b) = (e.source().index(), e.target().index());
            out[a].push((b as u32, *e.weight()));
            undirected[a].push(b as u32);
            undirected[b].push(a as u32);
        }
        for l in &mut out {
            l.sort_by_key(|&(v, _)| v);
        }
        for l in &mut undirected {
            l.sort_unstable();
            l.dedup();
        }
        CityIndex { out, undirected }
    }

    /// Number of segments.
    pub fn len(&self) -> usize {
        self.out.len()
    }

    /// True for a graph without segments.
    pub fn is_empty(&self) -> bool {
        self.out.is_empty()
    }
}

/// Scratch space of one worker thread, sized for one city.
#[derive(Debug)]
pub struct Buffers {
    stamp: Vec<u32>,
    local: Vec<u32>,
    generation: u32,
    queue: VecDeque<u32>,
    region: Vec<u32>,
    neighbours: Vec<u32>,
    csr_start: Vec<usize>,
    csr: Vec<u32>,
    index: Vec<u32>,
    low: Vec<u32>,
    on_stack: Vec<bool>,
    stack: Vec<u32>,
    calls: Vec<(u32, usize)>,
    best: Vec<u32>,
    component: Vec<u32>,
}

impl Buffers {
    /// Buffers for a city of `n` segments.
    pub fn new(n: usize) -> Self {
        Buffers {
            stamp: vec![0; n],
            local: vec![0; n],
            generation: 0,
            queue: VecDeque::new(),
            region: Vec::new(),
            neighbours: Vec::new(),
            csr_start: Vec::new(),
            csr: Vec::new(),
            index: Vec::new(),
            low: Vec::new(),
            on_stack: Vec::new(),
            stack: Vec::new(),
            calls: Vec::new(),
            best: Vec::new(),
            component: Vec::new(),
        }
    }

    fn next_generation(&mut self) {
        self.generation = self.generation.wrapping_add(1);
        if self.generation == 0 {
            // Wrapped around: old stamps could look current, so clear them once.
            self.stamp.iter_mut().for_each(|s| *s = 0);
            self.generation = 1;
        }
    }
}

/// The next node to expand is picked at random among this many at the front of the queue: still
/// breadth-first in spirit (compact regions), but nearby seeds give more distinct subgraphs
/// (about 10-30% more in Monaco, Andorra and Aberdeen than strict FIFO order).
const FRONT_CHOICE: usize = 3;

/// One accepted draw: where it grew from and which segments it kept.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Draw {
    /// Node index the region grew from (it may fall outside the kept component).
    pub seed: u32,
    /// Node indices of the kept strongly connected component, ascending.
    pub nodes: Vec<u32>,
}

/// Regions never grow past this many times the largest wanted size: past it, a component in range
/// is very unlikely and the attempt is abandoned.
const REGION_CAP_FACTOR: usize = 4;

/// One attempt: a strongly connected subgraph with `min..=max` nodes, or `None`.
pub fn draw(
    city: &CityIndex,
    min: usize,
    max: usize,
    rng: &mut impl Rng,
    buf: &mut Buffers,
) -> Option<Draw> {
    let n = city.len();
    if n < min || min == 0 || min > max {
        return None;
    }
    let seed = rng.random_range(0..n) as u32;
    let target = rng.random_range(min..=max);
    let cap = (REGION_CAP_FACTOR * max + 8).min(n);

    buf.next_generation();
    let generation = buf.generation;
    buf.queue.clear();
    buf.region.clear();
    buf.stamp[seed as usize] = generation;
    buf.local[seed as usize] = 0;
    buf.region.push(seed);
    buf.queue.push_back(seed);

    let mut grow_to = target;
    let mut kept: Option<Vec<u32>> = None;
    loop {
        grow(city, buf, grow_to.min(cap), rng);
        let size = largest_scc(city, buf);
        if (min..=max).contains(&size) {
            kept = Some(buf.best.clone());
        }
        let exhausted = buf.queue.is_empty() || buf.region.len() >= cap;
        if size >= target || size > max || exhausted {
            break;
        }
        // Steps of at least an eighth of the region bound the SCC recomputations per attempt to a
        // few dozen, even for large wanted sizes.
        grow_to = buf.region.len() + (target - size).max(buf.region.len() / 8).max(1);
    }
    let mut nodes: Vec<u32> = kept?.iter().map(|&l| buf.region[l as usize]).collect();
    nodes.sort_unstable();
    Some(Draw { seed, nodes })
}

/// Breadth-first growth until the region holds `until` nodes or the frontier is empty; the
/// expanded node and the order of its neighbours are random so that regions of one seed vary.
fn grow(city: &CityIndex, buf: &mut Buffers, until: usize, rng: &mut impl Rng) {
    let generation = buf.generation;
    while buf.region.len() < until {
        if buf.queue.is_empty() {
            return;
        }
        let k = rng.random_range(0..buf.queue.len().min(FRONT_CHOICE));
        let Some(u) = buf.queue.swap_remove_front(k) else {
            return;
        };
        buf.neighbours.clear();
        buf.neighbours
            .extend_from_slice(&city.undirected[u as usize]);
        buf.neighbours.shuffle(rng);
        for &v in &buf.neighbours {
            if buf.stamp[v as usize] != generation {
                buf.stamp[v as usize] = generation;
                buf.local[v as usize] = buf.region.len() as u32;
                buf.region.push(v);
                buf.queue.push_back(v);
            }
        }
    }
}

/// Largest strongly connected component of the region's induced subgraph (iterative Tarjan),
/// left in `buf.best` as local indices; returns its size. Ties go to the component holding the
/// lowest local index, i.e. the one found closest to the seed.
fn largest_scc(city: &CityIndex, buf: &mut Buffers) -> usize {
    let generation = buf.generation;
    let r = buf.region.len();
    buf.csr_start.clear();
    buf.csr.clear();
    buf.csr_start.push(0);
    for &g in &buf.region {
        for &(v, _) in &city.out[g as usize] {
            if buf.stamp[v as usize] == generation {
                buf.csr.push(buf.local[v as usize]);
            }
        }
        buf.csr_start.push(buf.csr.len());
    }
    const UNSEEN: u32 = u32::MAX;
    buf.index.clear();
    buf.index.resize(r, UNSEEN);
    buf.low.clear();
    buf.low.resize(r, 0);
    buf.on_stack.clear();
    buf.on_stack.resize(r, false);
    buf.stack.clear();
    buf.best.clear();
    let mut best_min = u32::MAX;
    let mut counter = 0u32;
    for s in 0..r {
        if buf.index[s] != UNSEEN {
            continue;
        }
        buf.calls.clear();
        buf.calls.push((s as u32, buf.csr_start[s]));
        buf.index[s] = counter;
        buf.low[s] = counter;
        counter += 1;
        buf.stack.push(s as u32);
        buf.on_stack[s] = true;
        while let Some(&(v, pos)) = buf.calls.last() {
            let v = v as usize;
            if pos < buf.csr_start[v + 1] {
                if let Some(top) = buf.calls.last_mut() {
                    top.1 += 1;
                }
                let w = buf.csr[pos] as usize;
                if buf.index[w] == UNSEEN {
                    buf.index[w] = counter;
                    buf.low[w] = counter;
                    counter += 1;
                    buf.stack.push(w as u32);
                    buf.on_stack[w] = true;
                    buf.calls.push((w as u32, buf.csr_start[w]));
                } else if buf.on_stack[w] {
                    buf.low[v] = buf.low[v].min(buf.index[w]);
                }
                continue;
            }
            buf.calls.pop();
            if let Some(&(p, _)) = buf.calls.last() {
                let p = p as usize;
                buf.low[p] = buf.low[p].min(buf.low[v]);
            }
            if buf.low[v] == buf.index[v] {
                buf.component.clear();
                while let Some(w) = buf.stack.pop() {
                    buf.on_stack[w as usize] = false;
                    buf.component.push(w);
                    if w as usize == v {
                        break;
                    }
                }
                let cmin = buf.component.iter().copied().min().unwrap_or(u32::MAX);
                let better = buf.component.len() > buf.best.len()
                    || (buf.component.len() == buf.best.len() && cmin < best_min);
                if better {
                    std::mem::swap(&mut buf.best, &mut buf.component);
                    best_min = cmin;
                }
            }
        }
    }
    buf.best.len()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn index(n: usize, edges: &[(u32, u32)]) -> CityIndex {
        let mut out = vec![Vec::new(); n];
        let mut undirected = vec![Vec::new(); n];
        for &(a, b) in edges {
            out[a as usize].push((b, 1.0));
            undirected[a as usize].push(b);
            undirected[b as usize].push(a);
        }
        for l in &mut undirected {
            l.sort_unstable();
            l.dedup();
        }
        CityIndex { out, undirected }
    }

    #[test]
    fn keeps_the_cycle_not_the_tail() {
        // A 5-cycle 0..4 with a one-way tail 4 -> 5 -> 6.
        let c = index(7, &[(0, 1), (1, 2), (2, 3), (3, 4), (4, 0), (4, 5), (5, 6)]);
        let mut buf = Buffers::new(7);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut found = 0;
        for _ in 0..50 {
            if let Some(d) = draw(&c, 3, 5, &mut rng, &mut buf) {
                assert_eq!(d.nodes, vec![0, 1, 2, 3, 4]);
                found += 1;
            }
        }
        assert!(found > 0);
    }

    #[test]
    fn impossible_sizes_give_none() {
        let c = index(3, &[(0, 1), (1, 2), (2, 0)]);
        let mut buf = Buffers::new(3);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        assert_eq!(draw(&c, 4, 10, &mut rng, &mut buf), None);
        assert_eq!(draw(&c, 2, 2, &mut rng, &mut buf), None);
    }
}
