//! Datasets of small strongly connected road graphs drawn from many cities (docs/design.md §3;
//! paper §5 and Table 4).
//!
//! # What is generated
//! Every `*.osm.pbf` directly inside the networks folder is a city (name = file stem before
//! `.osm.pbf`; subfolders such as `xml/` are ignored). Each is imported once with the default
//! [`RoadOptions`] and its largest SCC is shared by all draws. The test cities (default
//! `baltimore`) are held out; all other cities are training cities.
//!
//! - **train / val**: `ceil(train_graphs / (1 - val_fraction))` graphs of `min_size..=max_size`
//!   segments are drawn from the training cities, allocated in proportion to each city's SCC size
//!   (a city that runs out of distinct subgraphs passes its shortfall to the others); a seeded
//!   random `val_fraction` of them becomes the validation split, the rest (`train_graphs`) the
//!   training split.
//! - **test**: for every bucket bound b (default 25, 50, 100), `test_graphs` graphs with sizes in
//!   `(previous bound, b]` (the first bucket starts at `min_size`) from the test cities, allocated
//!   the same way. Each test graph records its bucket.
//!
//! One draw ([`sampler::draw`]) grows a region breadth-first from a random seed segment and keeps
//! the largest SCC of the induced subgraph if its size is in range. A graph whose sorted segment
//! set was already accepted in its city is rejected. Attempts are bounded by
//! [`MAX_ATTEMPTS_PER_GRAPH`] times each city's quota, and the outcome says how many graphs could
//! be drawn.
//!
//! Determinism: attempt k of city c in stream s uses its own `ChaCha8Rng` seeded from
//! (seed, c, s, k); attempts run in parallel but are accepted in index order, so the same seed
//! gives byte-identical files whatever the number of threads.
//!
//! # Per graph ([`GraphRecord`])
//! Nodes are the kept segments in ascending segment order; node i is `segment_ids[i]`.
//! Stored: city, seed segment, segment ids and keys, lengths, speeds, free-flow times, lanes,
//! projected midpoints (metres, the city's own projection) and lon/lat midpoints, the induced
//! edges with their weights (free-flow seconds of the target), the all-pairs shortest times
//! `dist_s` and the `next_hop` matrix ([`apsp`]), the shortest cycle through each segment
//! `cycle_s`, the dense matrix `dense_norm` = (D − mean) / std over all n² entries of D, which
//! is `dist_s` with `cycle_s` on its diagonal as in the original implementation
//! (docs/design.md §8; std 0 is replaced by 1), and the static node features of
//! docs/design.md §6.
//!
//! # Files ([`format`](mod@format))
//! `DIR/train.bin`, `DIR/val.bin`, `DIR/test.bin` and `DIR/manifest.json`; see [`format`](mod@format) for
//! the layout, and [`reference`](mod@reference) for the export to the original implementation's JSON layout.

pub mod apsp;
pub mod env_graph;
pub mod format;
pub mod reference;
pub mod sampler;
pub mod show;
pub mod stats;

use crate::graph::geo::polyline_midpoint;
use crate::graph::road::RoadOptions;
use crate::graph::{self, RoadGraph};
use indicatif::ProgressBar;
use marvin_base::error::{Error, Result};
use nalgebra::DMatrix;
use petgraph::graph::NodeIndex;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use sampler::{Buffers, CityIndex};
use serde::{Deserialize, Serialize};
use std::collections::HashSet;
use std::path::{Path, PathBuf};

pub use format::{identity, read, read_split, write, FORMAT_VERSION, MAGIC};

/// Attempts allowed per wanted graph and city before the city counts as exhausted.
pub const MAX_ATTEMPTS_PER_GRAPH: u64 = 50;

/// Number of static node features per node (docs/design.md §6).
pub const STATIC_FEATURES: usize = 4;

/// Names of the static feature columns, in order.
pub const STATIC_FEATURE_NAMES: [&str; STATIC_FEATURES] = [
    "in_weight_sum_s",
    "out_weight_sum_s",
    "in_degree",
    "out_degree",
];

/// The three splits of a dataset.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    /// Training graphs.
    Train,
    /// Validation graphs (same cities as training).
    Val,
    /// Test graphs (held-out cities).
    Test,
}

marvin_base::from_str_by_name!(Split);

impl Split {
    /// All splits in file order.
    pub const ALL: [Split; 3] = [Split::Train, Split::Val, Split::Test];

    /// Lower-case name, as in file names.
    pub fn as_str(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Val => "val",
            Split::Test => "test",
        }
    }
}

/// One directed edge of a dataset graph, in local node indices.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Edge {
    /// Source node.
    pub from: u32,
    /// Target node.
    pub to: u32,
    /// Free-flow seconds to drive the target.
    pub weight_s: f64,
}

/// How a dataset is generated; stored in every file's header.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GenerateParams {
    /// Folder of `*.osm.pbf` extracts.
    pub networks: PathBuf,
    /// Training graphs wanted (validation graphs come on top).
    pub train_graphs: usize,
    /// Smallest training graph, segments.
    pub min_size: usize,
    /// Largest training graph, segments.
    pub max_size: usize,
    /// Held-out cities (file stems).
    pub test_cities: Vec<String>,
    /// Test graphs wanted per bucket.
    pub test_graphs: usize,
    /// Upper size bounds of the test buckets, ascending.
    pub test_buckets: Vec<usize>,
    /// Share of the training cities' graphs that goes to validation.
    pub val_fraction: f64,
    /// Master seed.
    pub seed: u64,
}

impl Default for GenerateParams {
    fn default() -> Self {
        GenerateParams {
            networks: PathBuf::from("networks"),
            train_graphs: 20_000,
            min_size: 10,
            max_size: 25,
            test_cities: vec!["baltimore".into()],
            test_graphs: 300,
            test_buckets: vec![25, 50, 100],
            val_fraction: 0.1,
            seed: 0,
        }
    }
}

impl GenerateParams {
    /// Checks the values that do not need the extracts.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::Invalid(m));
        if self.min_size < 2 {
            return bad(format!(
                "--min-size must be at least 2 (got {})",
                self.min_size
            ));
        }
        if self.min_size > self.max_size {
            return bad(format!(
                "--min-size {} is larger than --max-size {}",
                self.min_size, self.max_size
            ));
        }
        if self.train_graphs == 0 {
            return bad("--train-graphs must be at least 1".into());
        }
        if self.test_graphs == 0 {
            return bad("--test-graphs must be at least 1".into());
        }
        if self.test_cities.is_empty() {
            return bad("--test-cities needs at least one city".into());
        }
        if self.test_buckets.is_empty() || self.test_buckets.contains(&0) {
            return bad("--test-buckets needs sizes of at least 1 segment".into());
        }
        if self.test_buckets.windows(2).any(|w| w[0] >= w[1]) {
            return bad(format!(
                "--test-buckets must be strictly increasing (got {:?})",
                self.test_buckets
            ));
        }
        if !(0.0..1.0).contains(&self.val_fraction) {
            return bad(format!(
                "--val-fraction must be in [0, 1) (got {})",
                self.val_fraction
            ));
        }
        Ok(())
    }

    /// Size ranges of the test buckets: `(previous bound, bound]`, the first starting at
    /// `min_size` (or at the bound itself if that is smaller).
    pub fn bucket_ranges(&self) -> Vec<(usize, usize)> {
        let mut lo = self.min_size;
        self.test_buckets
            .iter()
            .map(|&b| {
                let r = (lo.min(b), b);
                lo = b + 1;
                r
            })
            .collect()
    }
}

/// What a city is used for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Role {
    /// Training and validation graphs.
    Train,
    /// Test graphs.
    Test,
}

/// One city of the dataset and what it gave.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CityInfo {
    /// File stem.
    pub name: String,
    /// Extract the city was read from.
    pub file: String,
    /// Training or test city.
    pub role: Role,
    /// Segments in the city's largest SCC.
    pub scc_segments: usize,
    /// Sampling attempts made in this city.
    pub attempts: u64,
    /// Graphs in the train split.
    pub train: usize,
    /// Graphs in the val split.
    pub val: usize,
    /// Graphs in the test split.
    pub test: usize,
}

/// Graphs per split.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Counts {
    /// Training graphs.
    pub train: usize,
    /// Validation graphs.
    pub val: usize,
    /// Test graphs.
    pub test: usize,
}

impl Counts {
    /// Graphs of one split.
    pub fn get(&self, s: Split) -> usize {
        match s {
            Split::Train => self.train,
            Split::Val => self.val,
            Split::Test => self.test,
        }
    }
}

/// The generation record carried by every dataset file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Header {
    /// Binary format version ([`FORMAT_VERSION`]).
    pub format_version: u32,
    /// Version of marvin that generated the data.
    pub marvin_version: String,
    /// Parameters of the generation.
    pub params: GenerateParams,
    /// Every city found, in name order.
    pub cities: Vec<CityInfo>,
    /// Graphs per split.
    pub counts: Counts,
    /// Shortfalls and skipped cities noticed during generation.
    pub warnings: Vec<String>,
}

/// One dataset graph: a strongly connected subgraph of a city's segment graph.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GraphRecord {
    /// Dataset-wide id (train first, then val, then test).
    pub id: u32,
    /// Split the graph belongs to.
    pub split: Split,
    /// City (file stem).
    pub city: String,
    /// Upper size bound of the test bucket; `None` outside the test split.
    pub bucket: Option<u32>,
    /// Index of the sampling attempt that produced it (per city and stream).
    pub attempt: u64,
    /// `Segment::id` of the segment the region grew from (may lie outside the kept graph).
    pub seed_segment: u32,
    /// Number of nodes.
    pub n: u32,
    /// `Segment::id` of each node, ascending.
    pub segment_ids: Vec<u32>,
    /// `Segment::key()` of each node (`<way>_<piece><f|b>`).
    pub segment_keys: Vec<String>,
    /// Segment lengths, metres.
    pub lengths_m: Vec<f64>,
    /// Free-flow speeds, m/s.
    pub speeds_mps: Vec<f64>,
    /// Free-flow time to drive each segment, seconds (t_v).
    pub free_flow_s: Vec<f64>,
    /// Lanes in the driving direction (the traffic model's capacities).
    pub lanes: Vec<u8>,
    /// Midpoints in the city's projected metres (for drawing).
    pub positions: Vec<[f64; 2]>,
    /// Midpoints as (lon, lat) degrees.
    pub lonlat: Vec<[f64; 2]>,
    /// Induced edges, sorted by (from, to).
    pub edges: Vec<Edge>,
    /// All-pairs shortest free-flow times, seconds (0 on the diagonal: the empty path, which
    /// the driving between segments needs).
    #[serde(with = "format::matrix")]
    pub dist_s: DMatrix<f64>,
    /// Shortest free-flow cycle through each segment, seconds: the diagonal of D, the time that
    /// choosing the segment one is on costs ([`crate::dataset::apsp::shortest_cycles`]).
    pub cycle_s: Vec<f64>,
    /// `next_hop[(i, j)]`: node after i on a shortest path to j (i itself when i == j).
    #[serde(with = "format::matrix")]
    pub next_hop: DMatrix<u32>,
    /// Mean of all n² entries of D (`dist_s` with `cycle_s` on its diagonal).
    pub dense_mean: f64,
    /// Population standard deviation of all n² entries of D (1 when it is 0).
    pub dense_std: f64,
    /// A = (D - mean) / std, the network's dense input.
    #[serde(with = "format::matrix")]
    pub dense_norm: DMatrix<f64>,
    /// n x 4 static node features, unscaled: [`STATIC_FEATURE_NAMES`].
    #[serde(with = "format::matrix")]
    pub features: DMatrix<f64>,
}

impl GraphRecord {
    /// Number of nodes.
    pub fn len(&self) -> usize {
        self.n as usize
    }

    /// True for a graph without nodes (never generated).
    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// Edge-weight matrix W: free-flow seconds of the target, 0 where there is no edge.
    pub fn weight_matrix(&self) -> DMatrix<f64> {
        let n = self.len();
        let mut w = DMatrix::zeros(n, n);
        for e in &self.edges {
            w[(e.from as usize, e.to as usize)] = e.weight_s;
        }
        w
    }

    /// Binary adjacency: 1 where an edge i -> j exists.
    pub fn adjacency(&self) -> DMatrix<f64> {
        let n = self.len();
        let mut a = DMatrix::zeros(n, n);
        for e in &self.edges {
            a[(e.from as usize, e.to as usize)] = 1.0;
        }
        a
    }

    /// Metres driven along the stored shortest-time paths: the lengths of every segment entered
    /// after i up to and including j.
    pub fn path_length_matrix(&self) -> DMatrix<f64> {
        let n = self.len();
        DMatrix::from_fn(n, n, |i, j| match apsp::path(&self.next_hop, i, j) {
            // Folded from +0.0: an empty f64 `sum()` is -0.0, which JSON would show as "-0.0".
            Some(p) => p[1..].iter().fold(0.0, |acc, &v| acc + self.lengths_m[v]),
            None => f64::INFINITY,
        })
    }
}

/// A whole dataset in memory.
#[derive(Debug, Clone, PartialEq)]
pub struct Dataset {
    /// Generation record.
    pub header: Header,
    /// Training graphs.
    pub train: Vec<GraphRecord>,
    /// Validation graphs.
    pub val: Vec<GraphRecord>,
    /// Test graphs.
    pub test: Vec<GraphRecord>,
}

impl Dataset {
    /// Graphs of one split.
    pub fn split(&self, s: Split) -> &[GraphRecord] {
        match s {
            Split::Train => &self.train,
            Split::Val => &self.val,
            Split::Test => &self.test,
        }
    }

    /// Every graph, train then val then test.
    pub fn graphs(&self) -> impl Iterator<Item = &GraphRecord> {
        self.train.iter().chain(&self.val).chain(&self.test)
    }

    /// The graph with a dataset id.
    pub fn get(&self, id: u32) -> Option<&GraphRecord> {
        self.graphs().find(|g| g.id == id)
    }
}

/// A city loaded for sampling.
pub struct City {
    /// File stem.
    pub name: String,
    /// Extract path.
    pub file: PathBuf,
    /// Imported segment graph (largest SCC).
    pub graph: RoadGraph,
    /// Adjacency lists for the sampler.
    pub index: CityIndex,
}

impl City {
    /// Imports one extract with the dataset's road options.
    pub fn load(file: &Path) -> Result<City> {
        let graph = graph::import(file, RoadOptions::default())?;
        let index = CityIndex::new(&graph.graph);
        Ok(City {
            name: city_name(file).unwrap_or_default(),
            file: file.to_path_buf(),
            graph,
            index,
        })
    }
}

/// City name of an extract path: the file name before `.osm.pbf`.
pub fn city_name(file: &Path) -> Option<String> {
    file.file_name()?
        .to_str()?
        .strip_suffix(".osm.pbf")
        .map(str::to_string)
}

/// The `*.osm.pbf` files directly inside a networks folder, sorted by name.
pub fn city_files(networks: &Path) -> Result<Vec<PathBuf>> {
    let entries = std::fs::read_dir(networks).map_err(|e| Error::io(networks, e))?;
    let mut files = Vec::new();
    for e in entries {
        let p = e.map_err(|e| Error::io(networks, e))?.path();
        if p.is_file() && city_name(&p).is_some_and(|n| !n.is_empty()) {
            files.push(p);
        }
    }
    files.sort();
    if files.is_empty() {
        return Err(Error::Invalid(format!(
            "{}: no *.osm.pbf extracts in this folder (subfolders are not searched)",
            networks.display()
        )));
    }
    Ok(files)
}

/// A candidate accepted by the sampler, before its matrices are computed.
#[derive(Debug, Clone)]
struct Candidate {
    attempt: u64,
    seed: u32,
    nodes: Vec<u32>,
}

/// What one stream drew from a set of cities.
struct Drawn {
    per_city: Vec<Vec<Candidate>>,
    attempts: Vec<u64>,
}

/// Mixes 64 bits (splitmix64 finaliser).
fn mix(z: u64) -> u64 {
    marvin_base::seed::splitmix64(z.wrapping_add(marvin_base::seed::GOLDEN))
}

/// FNV-1a of a byte stream: a name's hash that is stable across Rust releases (std's hashers
/// make no such promise), for seeds derived from names.
pub fn fnv1a(bytes: impl IntoIterator<Item = u8>) -> u64 {
    bytes.into_iter().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3)
    })
}

/// Seed of one attempt's RNG, from the names.
fn attempt_seed(master: u64, city: &str, stream: &str, attempt: u64) -> u64 {
    let h = fnv1a(city.bytes().chain([0xff]).chain(stream.bytes()));
    mix(mix(h ^ mix(master)) ^ attempt)
}

/// Splits `total` in proportion to `weights` (largest remainder, ties to the lower index).
fn allocate(total: usize, weights: &[usize]) -> Vec<usize> {
    let sum: usize = weights.iter().sum();
    if sum == 0 {
        return vec![0; weights.len()];
    }
    let mut out: Vec<usize> = weights.iter().map(|&w| total * w / sum).collect();
    let mut rest: Vec<(usize, usize)> = weights
        .iter()
        .enumerate()
        .map(|(i, &w)| (total * w % sum, i))
        .collect();
    rest.sort_by(|a, b| b.0.cmp(&a.0).then(a.1.cmp(&b.1)));
    let left = total - out.iter().sum::<usize>();
    for &(_, i) in rest.iter().take(left) {
        out[i] += 1;
    }
    out
}

/// Draws `total` distinct graphs of `min..=max` nodes over `cities` in one named stream.
fn draw_set(
    cities: &[&City],
    total: usize,
    (min, max): (usize, usize),
    stream: &str,
    seed: u64,
    progress: &ProgressBar,
) -> Drawn {
    let weights: Vec<usize> = cities
        .iter()
        .map(|c| {
            if c.index.len() >= min {
                c.index.len()
            } else {
                0
            }
        })
        .collect();
    let mut quota = allocate(total, &weights);
    let mut exhausted: Vec<bool> = weights.iter().map(|&w| w == 0).collect();
    let mut per_city: Vec<Vec<Candidate>> = vec![Vec::new(); cities.len()];
    let mut seen: Vec<HashSet<Vec<u32>>> = vec![HashSet::new(); cities.len()];
    let mut next: Vec<u64> = vec![0; cities.len()];
    loop {
        for (ci, city) in cities.iter().enumerate() {
            if exhausted[ci] {
                continue;
            }
            let cap = MAX_ATTEMPTS_PER_GRAPH * quota[ci] as u64;
            while per_city[ci].len() < quota[ci] && next[ci] < cap {
                let want = (quota[ci] - per_city[ci].len()) as u64;
                let end = (next[ci] + (2 * want).clamp(32, 8192)).min(cap);
                let start = next[ci];
                let results: Vec<Option<sampler::Draw>> = (start..end)
                    .into_par_iter()
                    .map_init(
                        || Buffers::new(city.index.len()),
                        |buf, a| {
                            let mut rng = ChaCha8Rng::seed_from_u64(attempt_seed(
                                seed, &city.name, stream, a,
                            ));
                            sampler::draw(&city.index, min, max, &mut rng, buf)
                        },
                    )
                    .collect();
                for (k, r) in results.into_iter().enumerate() {
                    if per_city[ci].len() >= quota[ci] {
                        break;
                    }
                    next[ci] = start + k as u64 + 1;
                    if let Some(d) = r {
                        if seen[ci].insert(d.nodes.clone()) {
                            per_city[ci].push(Candidate {
                                attempt: next[ci] - 1,
                                seed: d.seed,
                                nodes: d.nodes,
                            });
                            progress.inc(1);
                        }
                    }
                }
            }
            if per_city[ci].len() < quota[ci] {
                exhausted[ci] = true;
                quota[ci] = per_city[ci].len();
            }
        }
        let got: usize = per_city.iter().map(Vec::len).sum();
        if got >= total {
            break;
        }
        let open: Vec<usize> = weights
            .iter()
            .zip(&exhausted)
            .map(|(&w, &x)| if x { 0 } else { w })
            .collect();
        if open.iter().all(|&w| w == 0) {
            break;
        }
        for (q, extra) in quota.iter_mut().zip(allocate(total - got, &open)) {
            *q += extra;
        }
    }
    Drawn {
        per_city,
        attempts: next,
    }
}

/// Computes everything stored for one accepted candidate.
fn build_record(
    city: &City,
    cand: &Candidate,
    id: u32,
    split: Split,
    bucket: Option<u32>,
) -> GraphRecord {
    let g = &city.graph.graph;
    let nodes = &cand.nodes;
    let n = nodes.len();
    let mut edges = Vec::new();
    for (li, &u) in nodes.iter().enumerate() {
        for &(v, w) in &city.index.out[u as usize] {
            if let Ok(lj) = nodes.binary_search(&v) {
                edges.push(Edge {
                    from: li as u32,
                    to: lj as u32,
                    weight_s: w,
                });
            }
        }
    }
    edges.sort_by_key(|e| (e.from, e.to));
    let ap = apsp::all_pairs(n, &edges, apsp::Method::Auto);
    let mut out = vec![Vec::new(); n];
    for e in &edges {
        out[e.from as usize].push((e.to as usize, e.weight_s));
    }
    // Accepted candidates are strongly connected, so every cycle is finite.
    let cycle_s = crate::dataset::apsp::shortest_cycles(&ap.dist, &out)
        .expect("the adjacency lists are built for the n segments of the matrix");
    let mut dense = ap.dist.clone();
    dense.set_diagonal(&nalgebra::DVector::from_column_slice(&cycle_s));
    let cells = (n * n) as f64;
    let mean = dense.iter().sum::<f64>() / cells;
    let var = dense.iter().map(|d| (d - mean) * (d - mean)).sum::<f64>() / cells;
    let std = if var.sqrt() > 0.0 { var.sqrt() } else { 1.0 };
    let dense_norm = dense.map(|d| (d - mean) / std);
    let mut features = DMatrix::zeros(n, STATIC_FEATURES);
    for e in &edges {
        let (a, b) = (e.from as usize, e.to as usize);
        features[(b, 0)] += e.weight_s;
        features[(a, 1)] += e.weight_s;
        features[(b, 2)] += 1.0;
        features[(a, 3)] += 1.0;
    }
    let segs: Vec<_> = nodes
        .iter()
        .map(|&u| &g[NodeIndex::new(u as usize)])
        .collect();
    GraphRecord {
        id,
        split,
        city: city.name.clone(),
        bucket,
        attempt: cand.attempt,
        seed_segment: g[NodeIndex::new(cand.seed as usize)].id,
        n: n as u32,
        segment_ids: segs.iter().map(|s| s.id).collect(),
        segment_keys: segs.iter().map(|s| s.key()).collect(),
        lengths_m: segs.iter().map(|s| s.length_m).collect(),
        speeds_mps: segs.iter().map(|s| s.speed_mps).collect(),
        free_flow_s: segs.iter().map(|s| s.free_flow_s()).collect(),
        lanes: segs.iter().map(|s| s.lanes).collect(),
        positions: segs.iter().map(|s| s.midpoint).collect(),
        lonlat: segs
            .iter()
            .map(|s| polyline_midpoint(&s.geometry))
            .collect(),
        edges,
        dist_s: ap.dist,
        cycle_s,
        next_hop: ap.next_hop,
        dense_mean: mean,
        dense_std: std,
        dense_norm,
        features,
    }
}

/// Generates a dataset from the extracts in `params.networks`. `progress` counts accepted graphs
/// (its length is set here); pass `ProgressBar::hidden()` for none.
pub fn generate(params: &GenerateParams, progress: &ProgressBar) -> Result<Dataset> {
    params.validate()?;
    let cities = load_cities(params)?;
    let roles = Roles::split(params, &cities)?;
    let mut warnings = roles.small_city_warnings(params);
    let pool_target = pool_target(params);
    progress.set_length((pool_target + params.test_graphs * params.test_buckets.len()) as u64);
    progress.set_message("sampling");
    let pool = draw_pool(params, &roles, pool_target, progress, &mut warnings)?;
    let tests = draw_tests(params, &roles, progress, &mut warnings)?;
    let jobs = record_jobs(params, &roles, &pool, pool_target, &tests);
    let records = build_records(&jobs, progress);
    let mut ds = assemble(params, records, warnings);
    ds.header.cities = cities
        .iter()
        .map(|c| city_info(c, &roles, &pool, &tests, &ds))
        .collect();
    Ok(ds)
}

/// Imports every extract of the networks folder (in parallel), after checking that the test
/// cities are among them, so that a misspelt name fails before minutes of importing.
fn load_cities(params: &GenerateParams) -> Result<Vec<City>> {
    let files = city_files(&params.networks)?;
    let names: Vec<String> = files.iter().filter_map(|f| city_name(f)).collect();
    for t in &params.test_cities {
        if !names.contains(t) {
            return Err(Error::Invalid(format!(
                "unknown test city '{t}': {} has {}",
                params.networks.display(),
                names.join(", ")
            )));
        }
    }
    files
        .par_iter()
        .map(|f| City::load(f))
        .collect::<Result<_>>()
}

/// The cities by role, each in name order (the order of the sampling streams).
struct Roles<'c> {
    train: Vec<&'c City>,
    test: Vec<&'c City>,
}

impl<'c> Roles<'c> {
    /// Splits the cities into held-out test cities and the training cities, of which there must
    /// be at least one.
    fn split(params: &GenerateParams, cities: &'c [City]) -> Result<Roles<'c>> {
        let (test, train): (Vec<&City>, Vec<&City>) = cities
            .iter()
            .partition(|c| params.test_cities.contains(&c.name));
        if train.is_empty() {
            return Err(Error::Invalid(format!(
                "every city in {} is a test city; no city is left for training",
                params.networks.display()
            )));
        }
        Ok(Roles { train, test })
    }

    /// Warns of training cities too small to give any graph, which would otherwise silently
    /// contribute nothing.
    fn small_city_warnings(&self, params: &GenerateParams) -> Vec<String> {
        self.train
            .iter()
            .filter(|c| c.index.len() < params.min_size)
            .map(|c| {
                format!(
                    "{}: largest SCC has {} segments, fewer than --min-size {}; it gives no graphs",
                    c.name,
                    c.index.len(),
                    params.min_size
                )
            })
            .collect()
    }

    /// Whether a city is held out for testing.
    fn is_test(&self, c: &City) -> bool {
        self.test.iter().any(|t| t.name == c.name)
    }
}

/// Graphs of the train+val pool: enough that `train_graphs` remain after the validation share.
fn pool_target(params: &GenerateParams) -> usize {
    // The small slack keeps e.g. 20000 / 0.8 from rounding up to 25001.
    let pool_target =
        ((params.train_graphs as f64 / (1.0 - params.val_fraction)) - 1e-6).ceil() as usize;
    pool_target.max(params.train_graphs)
}

/// Each city with the size of its largest SCC, for errors that say why nothing could be drawn.
fn describe(set: &[&City]) -> String {
    set.iter()
        .map(|c| format!("{} {}", c.name, c.index.len()))
        .collect::<Vec<_>>()
        .join(", ")
}

/// Draws the train+val pool from the training cities. Nothing drawn is an error (no training
/// city has graphs of those sizes); a shortfall is a warning.
fn draw_pool(
    params: &GenerateParams,
    roles: &Roles<'_>,
    pool_target: usize,
    progress: &ProgressBar,
    warnings: &mut Vec<String>,
) -> Result<Drawn> {
    let range = (params.min_size, params.max_size);
    let pool = draw_set(
        &roles.train,
        pool_target,
        range,
        "train",
        params.seed,
        progress,
    );
    let drawn: usize = pool.per_city.iter().map(Vec::len).sum();
    if drawn == 0 {
        return Err(Error::Invalid(format!(
            "no training city can give strongly connected graphs of {}..={} segments: 0 of {} drawn \
             in {} attempts (largest SCC per city: {})",
            range.0,
            range.1,
            pool_target,
            pool.attempts.iter().sum::<u64>(),
            describe(&roles.train)
        )));
    }
    if drawn < pool_target {
        warnings.push(format!(
            "train+val: only {drawn} of {pool_target} graphs of {}..={} segments could be drawn \
             from the training cities",
            range.0, range.1
        ));
    }
    Ok(pool)
}

/// Draws each test bucket from the test cities, in its own stream, with the bucket's bound.
/// An empty bucket is an error, a shortfall a warning.
fn draw_tests(
    params: &GenerateParams,
    roles: &Roles<'_>,
    progress: &ProgressBar,
    warnings: &mut Vec<String>,
) -> Result<Vec<(usize, Drawn)>> {
    let mut tests = Vec::new();
    for (&(lo, hi), &bound) in params.bucket_ranges().iter().zip(&params.test_buckets) {
        let d = draw_set(
            &roles.test,
            params.test_graphs,
            (lo, hi),
            &format!("test-{bound}"),
            params.seed,
            progress,
        );
        let got: usize = d.per_city.iter().map(Vec::len).sum();
        if got == 0 {
            return Err(Error::Invalid(format!(
                "test bucket {lo}..={hi} segments: 0 of {} graphs drawn in {} attempts from the test \
                 cities (largest SCC per city: {})",
                params.test_graphs,
                d.attempts.iter().sum::<u64>(),
                describe(&roles.test)
            )));
        }
        if got < params.test_graphs {
            warnings.push(format!(
                "test bucket {lo}..={hi}: only {got} of {} graphs could be drawn",
                params.test_graphs
            ));
        }
        tests.push((bound, d));
    }
    Ok(tests)
}

/// One graph to build: its city, the accepted candidate, its split and its test bucket.
type Job<'a> = (&'a City, &'a Candidate, Split, Option<u32>);

/// Every graph to build, in dataset id order: train, then val, then test. Validation is a
/// seeded random subset of the pool, so that every training city contributes roughly its share.
fn record_jobs<'a>(
    params: &GenerateParams,
    roles: &Roles<'a>,
    pool: &'a Drawn,
    pool_target: usize,
    tests: &'a [(usize, Drawn)],
) -> Vec<Job<'a>> {
    let flat: Vec<(usize, &Candidate)> = pool
        .per_city
        .iter()
        .enumerate()
        .flat_map(|(ci, v)| v.iter().map(move |c| (ci, c)))
        .collect();
    // With the full pool drawn, train keeps exactly the requested count; after a shortfall both
    // splits shrink in proportion.
    let n_val = if flat.len() >= pool_target {
        flat.len() - params.train_graphs
    } else {
        ((flat.len() as f64) * params.val_fraction).round() as usize
    };
    let mut order: Vec<usize> = (0..flat.len()).collect();
    order.shuffle(&mut ChaCha8Rng::seed_from_u64(attempt_seed(
        params.seed,
        "",
        "val",
        0,
    )));
    let mut is_val = vec![false; flat.len()];
    for &k in order.iter().take(n_val) {
        is_val[k] = true;
    }
    let mut jobs: Vec<Job<'a>> = Vec::new();
    for want_val in [false, true] {
        for (k, &(ci, c)) in flat.iter().enumerate() {
            if is_val[k] == want_val {
                let split = if want_val { Split::Val } else { Split::Train };
                jobs.push((roles.train[ci], c, split, None));
            }
        }
    }
    for (bound, d) in tests {
        for (ci, v) in d.per_city.iter().enumerate() {
            for c in v {
                jobs.push((roles.test[ci], c, Split::Test, Some(*bound as u32)));
            }
        }
    }
    jobs
}

/// Computes every graph's matrices in parallel (the slow part), ids in job order.
fn build_records(jobs: &[Job<'_>], progress: &ProgressBar) -> Vec<GraphRecord> {
    progress.set_position(0);
    progress.set_length(jobs.len() as u64);
    progress.set_message("all-pairs times");
    jobs.par_iter()
        .enumerate()
        .map(|(id, &(city, cand, split, bucket))| {
            let r = build_record(city, cand, id as u32, split, bucket);
            progress.inc(1);
            r
        })
        .collect()
}

/// The dataset of the built graphs, sorted into their splits, with a header still without its
/// cities.
fn assemble(params: &GenerateParams, records: Vec<GraphRecord>, warnings: Vec<String>) -> Dataset {
    let mut ds = Dataset {
        header: Header {
            format_version: FORMAT_VERSION,
            marvin_version: env!("CARGO_PKG_VERSION").to_string(),
            params: params.clone(),
            cities: Vec::new(),
            counts: Counts::default(),
            warnings,
        },
        train: Vec::new(),
        val: Vec::new(),
        test: Vec::new(),
    };
    for r in records {
        match r.split {
            Split::Train => ds.train.push(r),
            Split::Val => ds.val.push(r),
            Split::Test => ds.test.push(r),
        }
    }
    ds.header.counts = Counts {
        train: ds.train.len(),
        val: ds.val.len(),
        test: ds.test.len(),
    };
    ds
}

/// What one city was used for and gave: its attempts over every stream it was drawn in, and
/// its graphs per split.
fn city_info(
    c: &City,
    roles: &Roles<'_>,
    pool: &Drawn,
    tests: &[(usize, Drawn)],
    ds: &Dataset,
) -> CityInfo {
    let test = roles.is_test(c);
    let attempts = if test {
        let i = roles.test.iter().position(|t| t.name == c.name);
        tests
            .iter()
            .map(|(_, d)| i.map_or(0, |i| d.attempts[i]))
            .sum()
    } else {
        let i = roles.train.iter().position(|t| t.name == c.name);
        i.map_or(0, |i| pool.attempts[i])
    };
    let count = |s: &[GraphRecord]| s.iter().filter(|g| g.city == c.name).count();
    CityInfo {
        name: c.name.clone(),
        file: c.file.display().to_string(),
        role: if test { Role::Test } else { Role::Train },
        scc_segments: c.index.len(),
        attempts,
        train: count(&ds.train),
        val: count(&ds.val),
        test: count(&ds.test),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn allocation_is_proportional_and_exact() {
        assert_eq!(allocate(10, &[1, 1, 2]), vec![3, 2, 5]);
        assert_eq!(allocate(7, &[0, 5, 0]), vec![0, 7, 0]);
        assert_eq!(allocate(3, &[0, 0]), vec![0, 0]);
        assert_eq!(allocate(100, &[3, 3, 3]).iter().sum::<usize>(), 100);
    }

    #[test]
    fn bucket_ranges_follow_the_bounds() {
        let p = GenerateParams::default();
        assert_eq!(p.bucket_ranges(), vec![(10, 25), (26, 50), (51, 100)]);
    }

    #[test]
    fn attempt_seeds_differ_by_every_input() {
        let a = attempt_seed(0, "bautzen", "train", 0);
        assert_ne!(a, attempt_seed(1, "bautzen", "train", 0));
        assert_ne!(a, attempt_seed(0, "aberdeen", "train", 0));
        assert_ne!(a, attempt_seed(0, "bautzen", "test-25", 0));
        assert_ne!(a, attempt_seed(0, "bautzen", "train", 1));
    }
}
