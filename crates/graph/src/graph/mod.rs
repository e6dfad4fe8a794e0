//! The directed segment graph of docs/design.md §2, built from an OSM extract.
//!
//! Pipeline: classify ways ([`road`]) -> cut them at junctions and at missing node references
//! -> one directed segment per open direction of each piece -> legal transitions (no U-turn onto
//! the twin except at dead ends, turn restrictions applied) -> largest strongly connected
//! component (petgraph), with everything dropped kept for drawing and counted.

pub mod geo;
pub mod restrictions;
pub mod road;

use crate::osm::{self, Format, OsmData};
use geo::{polyline_length_m, polyline_midpoint, Projection};
use marvin_base::error::{Error, Result};
use petgraph::graph::{DiGraph, NodeIndex};
use road::{classify, HighwayClass, RoadOptions};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap, HashSet};
use std::path::Path;

/// Segments shorter than this are lengthened to it, so every transition costs some time.
pub const MIN_SEGMENT_LENGTH_M: f64 = 0.5;

/// One directed street segment: a node of the segment graph.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Segment {
    /// Index among all segments of this import (stable for the same file and options).
    pub id: u32,
    /// OSM way the segment lies on.
    pub way_id: i64,
    /// Index of the piece along the way (pieces are cut at junctions).
    pub piece: u32,
    /// True if driven along the way's node order.
    pub forward: bool,
    /// OSM node where the segment begins.
    pub from_node: i64,
    /// OSM node where the segment ends.
    pub to_node: i64,
    /// Length along the geometry, metres.
    pub length_m: f64,
    /// Free-flow speed, m/s.
    pub speed_mps: f64,
    /// Lanes in this direction.
    pub lanes: u8,
    /// Highway class.
    pub class: HighwayClass,
    /// Street name, if tagged.
    pub name: Option<String>,
    /// Geometry in driving order, (lon, lat) degrees.
    pub geometry: Vec<[f64; 2]>,
    /// Halfway point along the geometry, projected metres (for drawing).
    pub midpoint: [f64; 2],
    /// The same piece driven the other way, if that direction is open.
    pub twin: Option<u32>,
}

impl Segment {
    /// Free-flow time to drive this segment, seconds (the weight of every edge into it).
    pub fn free_flow_s(&self) -> f64 {
        self.length_m / self.speed_mps
    }

    /// A stable, readable id: `<way>_<piece><f|b>`; SUMO edges are named by it.
    pub fn key(&self) -> String {
        format!(
            "{}_{}{}",
            self.way_id,
            self.piece,
            if self.forward { 'f' } else { 'b' }
        )
    }
}

/// What an import found, dropped and applied: the JSON of `marvin graph info`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ImportStats {
    /// File the graph was read from.
    pub file: String,
    /// Detected container format.
    pub format: String,
    /// Nodes in the file.
    pub nodes: usize,
    /// Ways of any kind in the file.
    pub ways: usize,
    /// Ways a car may drive.
    pub drivable_ways: usize,
    /// Junctions (segment end points).
    pub junctions: usize,
    /// Directed segments before the SCC is taken.
    pub segments: usize,
    /// Transitions before the SCC is taken.
    pub transitions: usize,
    /// Segments in the largest strongly connected component.
    pub scc_segments: usize,
    /// Transitions inside the largest strongly connected component.
    pub scc_transitions: usize,
    /// Strongly connected components found.
    pub components: usize,
    /// Total length of the SCC's directed segments, km (a two-way street counts twice).
    pub length_km: f64,
    /// Way node references whose node is not in the file (clipped extracts).
    pub missing_node_refs: usize,
    /// Ways cut at least once because of missing nodes.
    pub clipped_ways: usize,
    /// Turn-restriction relations applied.
    pub turn_restrictions_applied: usize,
    /// Turn-restriction relations that concern cars but could not be applied.
    pub turn_restrictions_skipped: usize,
    /// Why the skipped ones were skipped.
    pub turn_restrictions_skipped_by_reason: BTreeMap<String, usize>,
    /// Transitions removed by turn restrictions.
    pub transitions_forbidden: usize,
    /// Segments per highway class in the SCC.
    pub scc_segments_by_class: BTreeMap<String, usize>,
}

/// The segment graph of an extract: the routable SCC plus what was dropped around it.
#[derive(Debug, Clone)]
pub struct RoadGraph {
    /// The largest strongly connected component; edge weight = free-flow seconds of the target.
    pub graph: DiGraph<Segment, f64>,
    /// Segments outside the SCC (drawn in grey).
    pub dropped: Vec<Segment>,
    /// Projection used for midpoints and drawings.
    pub projection: Projection,
    /// OSM nodes tagged as traffic signals that are junctions of the SCC.
    pub signal_nodes: Vec<i64>,
    /// Counts of what the import found.
    pub stats: ImportStats,
}

impl RoadGraph {
    /// Segments of the SCC in index order.
    pub fn segments(&self) -> impl Iterator<Item = &Segment> {
        self.graph.node_weights()
    }
}

/// Reads an extract and builds its segment graph.
pub fn import(path: &Path, opts: RoadOptions) -> Result<RoadGraph> {
    let (data, format) = osm::read(path)?;
    build(path, &data, format, opts)
}

/// Directed pieces before transitions: the intermediate state of [`build`].
struct Pieces {
    segments: Vec<Segment>,
    missing_refs: usize,
    clipped_ways: usize,
    drivable_ways: usize,
    junctions: usize,
}

/// Builds the segment graph from parsed OSM data: pieces cut at junctions, the transitions
/// between them that turn restrictions allow, and the largest strongly connected component of
/// those (a region a vehicle can drive all of and get back from).
pub fn build(path: &Path, data: &OsmData, format: Format, opts: RoadOptions) -> Result<RoadGraph> {
    let pieces = cut_pieces(data, opts);
    if pieces.segments.is_empty() {
        return Err(Error::NoRoads {
            path: path.to_path_buf(),
            detail: format!(
                "{} ways, {} with a highway tag, {} drivable by car",
                data.way_count,
                data.ways.len(),
                pieces.drivable_ways
            ),
        });
    }
    let segments = pieces.segments;
    let rules = restrictions::collect(data, &segments);
    let (edges, forbidden_count) = transitions(&segments, &rules);
    let scc = largest_scc(&segments, &edges);
    let projection = Projection::centred_on(segments.iter().flat_map(|s| s.geometry.iter()));
    let (graph, dropped, scc_nodes) = keep_scc(segments, &edges, &scc, &projection);
    let mut by_class = BTreeMap::new();
    for s in graph.node_weights() {
        *by_class.entry(s.class.as_str().to_string()).or_insert(0) += 1;
    }
    let stats = ImportStats {
        file: path.display().to_string(),
        format: format!("{format:?}").to_lowercase(),
        nodes: data.nodes.len(),
        ways: data.way_count,
        drivable_ways: pieces.drivable_ways,
        junctions: pieces.junctions,
        segments: scc.all_segments,
        transitions: scc.all_transitions,
        scc_segments: graph.node_count(),
        scc_transitions: graph.edge_count(),
        components: scc.components,
        length_km: graph.node_weights().map(|s| s.length_m).sum::<f64>() / 1000.0,
        missing_node_refs: pieces.missing_refs,
        clipped_ways: pieces.clipped_ways,
        turn_restrictions_applied: rules.applied,
        turn_restrictions_skipped: rules.skipped.values().sum(),
        turn_restrictions_skipped_by_reason: rules.skipped.clone(),
        transitions_forbidden: forbidden_count,
        scc_segments_by_class: by_class,
    };
    let signal_nodes = data
        .signals
        .iter()
        .copied()
        .filter(|n| scc_nodes.contains(n))
        .collect();
    Ok(RoadGraph {
        graph,
        dropped,
        projection,
        signal_nodes,
        stats,
    })
}

/// Every transition `(a, b)`: segment `b` starts where `a` ends. A U-turn onto `a`'s twin is
/// left out unless it is the only way on (a dead end), and so is any turn `rules` forbid;
/// returns the transitions in segment order and how many the rules forbade.
fn transitions(segments: &[Segment], rules: &restrictions::Rules) -> (Vec<(u32, u32)>, usize) {
    let mut starts: HashMap<i64, Vec<u32>> = HashMap::new();
    for s in segments {
        starts.entry(s.from_node).or_default().push(s.id);
    }
    let mut forbidden_count = 0usize;
    let mut edges = Vec::new();
    for a in segments {
        let Some(next) = starts.get(&a.to_node) else {
            continue;
        };
        let dead_end = next.iter().all(|&b| Some(b) == a.twin);
        for &b in next {
            if Some(b) == a.twin && !dead_end {
                continue;
            }
            if !rules.allows(a.id, b) {
                forbidden_count += 1;
                continue;
            }
            edges.push((a.id, b));
        }
    }
    (edges, forbidden_count)
}

/// The largest strongly connected component of the full segment graph, and that graph's size.
struct Scc {
    /// Each segment's index in the component's graph; `None` outside it.
    in_scc: Vec<Option<NodeIndex>>,
    /// Segments in the component.
    len: usize,
    /// Strongly connected components of the full graph.
    components: usize,
    /// Segments of the full graph.
    all_segments: usize,
    /// Transitions of the full graph.
    all_transitions: usize,
}

/// Finds the largest strongly connected component of all `segments` joined by `edges`.
fn largest_scc(segments: &[Segment], edges: &[(u32, u32)]) -> Scc {
    let mut full: DiGraph<(), f64> = DiGraph::with_capacity(segments.len(), segments.len() * 3);
    for _ in segments {
        full.add_node(());
    }
    for &(a, b) in edges {
        full.add_edge(
            NodeIndex::new(a as usize),
            NodeIndex::new(b as usize),
            segments[b as usize].free_flow_s(),
        );
    }

    let components = petgraph::algo::kosaraju_scc(&full);
    let n_components = components.len();
    // Largest component; ties go to the one holding the lowest segment id, so that the result
    // does not depend on the algorithm's visiting order.
    let best = components
        .into_iter()
        .map(|mut c| {
            c.sort_unstable();
            c
        })
        .max_by(|x, y| x.len().cmp(&y.len()).then(y[0].cmp(&x[0])))
        .unwrap_or_default();
    let mut in_scc = vec![None; segments.len()];
    for (new, old) in best.iter().enumerate() {
        in_scc[old.index()] = Some(NodeIndex::new(new));
    }
    Scc {
        in_scc,
        len: best.len(),
        components: n_components,
        all_segments: full.node_count(),
        all_transitions: full.edge_count(),
    }
}

/// Moves the component's segments (midpoints projected) and its transitions into the routing
/// graph, the rest into the dropped list; also returns the OSM nodes the component touches.
fn keep_scc(
    segments: Vec<Segment>,
    edges: &[(u32, u32)],
    scc: &Scc,
    projection: &Projection,
) -> (DiGraph<Segment, f64>, Vec<Segment>, HashSet<i64>) {
    let in_scc = &scc.in_scc;
    let mut graph = DiGraph::with_capacity(scc.len, edges.len());
    let mut dropped = Vec::new();
    let mut scc_nodes = HashSet::new();
    for mut s in segments {
        s.midpoint = projection.project(s.midpoint);
        if in_scc[s.id as usize].is_some() {
            scc_nodes.insert(s.from_node);
            scc_nodes.insert(s.to_node);
            graph.add_node(s);
        } else {
            dropped.push(s);
        }
    }
    for &(a, b) in edges {
        if let (Some(na), Some(nb)) = (in_scc[a as usize], in_scc[b as usize]) {
            let w = graph[nb].free_flow_s();
            graph.add_edge(na, nb, w);
        }
    }
    (graph, dropped, scc_nodes)
}

/// Cuts drivable ways into pieces at junctions and at missing nodes; makes the directed segments.
fn cut_pieces(data: &OsmData, opts: RoadOptions) -> Pieces {
    let runs = present_runs(data, opts);
    let junctions = Junctions::find(data, &runs.ways, opts);
    let segments = directed_segments(data, &runs.ways, &junctions);
    Pieces {
        segments,
        missing_refs: runs.missing_refs,
        clipped_ways: runs.clipped_ways,
        drivable_ways: runs.ways.len(),
        junctions: junctions.count(),
    }
}

/// A drivable way and its runs of consecutive present nodes (at least two each).
struct WayRuns<'d> {
    way: &'d osm::Way,
    info: road::RoadInfo,
    runs: Vec<Vec<i64>>,
}

/// Every drivable way's runs, and what the extract's clipping cost.
struct Runs<'d> {
    ways: Vec<WayRuns<'d>>,
    missing_refs: usize,
    clipped_ways: usize,
}

/// Classifies every way and splits the drivable ones where they reference nodes the extract does
/// not hold (a clipped extract), since no geometry can be drawn through a missing node. Repeated
/// consecutive references are dropped.
fn present_runs(data: &OsmData, opts: RoadOptions) -> Runs<'_> {
    let mut out = Runs {
        ways: Vec::new(),
        missing_refs: 0,
        clipped_ways: 0,
    };
    for way in &data.ways {
        let Some(info) = classify(way, opts) else {
            continue;
        };
        let mut runs = Vec::new();
        let mut cur: Vec<i64> = Vec::new();
        let mut clipped = false;
        for &r in &way.refs {
            if !data.nodes.contains_key(&r) {
                out.missing_refs += 1;
                clipped = true;
                if cur.len() >= 2 {
                    runs.push(std::mem::take(&mut cur));
                }
                cur.clear();
                continue;
            }
            if cur.last() != Some(&r) {
                cur.push(r);
            }
        }
        if cur.len() >= 2 {
            runs.push(cur);
        }
        out.clipped_ways += usize::from(clipped);
        out.ways.push(WayRuns { way, info, runs });
    }
    out
}

/// Where ways are cut into pieces: a node is a junction if two or more drivable way positions
/// use it, or if it ends a run.
struct Junctions {
    uses: HashMap<i64, u32>,
    ends: HashSet<i64>,
}

impl Junctions {
    /// Counts the uses of every node of the runs (and, with `split_at_all_highways`, of the
    /// non-drivable highway ways that touch them).
    fn find(data: &OsmData, ways: &[WayRuns<'_>], opts: RoadOptions) -> Junctions {
        let mut uses: HashMap<i64, u32> = HashMap::new();
        let mut ends: HashSet<i64> = HashSet::new();
        for w in ways {
            for run in &w.runs {
                for &n in run {
                    *uses.entry(n).or_insert(0) += 1;
                }
                ends.insert(run[0]);
                ends.insert(run[run.len() - 1]);
            }
        }
        if opts.split_at_all_highways {
            // Count each non-drivable highway way once per node, so that a footway crossing a road
            // makes that node a junction.
            let drivable: HashSet<i64> = ways.iter().map(|w| w.way.id).collect();
            for w in data.ways.iter().filter(|w| !drivable.contains(&w.id)) {
                let mut seen = HashSet::new();
                for &n in &w.refs {
                    if seen.insert(n) {
                        if let Some(c) = uses.get_mut(&n) {
                            *c += 1;
                        }
                    }
                }
            }
        }
        Junctions { uses, ends }
    }

    /// Whether pieces end at node `n`.
    fn contains(&self, n: i64) -> bool {
        self.ends.contains(&n) || self.uses.get(&n).is_some_and(|&c| c >= 2)
    }

    /// Junctions among the drivable nodes.
    fn count(&self) -> usize {
        self.uses.keys().filter(|&&n| self.contains(n)).count()
    }
}

/// Cuts every run at its junctions and makes one segment per open direction of each piece, in
/// way order (so that segment ids are stable for the same file and options).
fn directed_segments(data: &OsmData, ways: &[WayRuns<'_>], junctions: &Junctions) -> Vec<Segment> {
    let coord = |n: i64| {
        data.nodes
            .get(&n)
            .map_or([0.0, 0.0], |c| [c.lon_deg(), c.lat_deg()])
    };
    let mut segments: Vec<Segment> = Vec::new();
    for w in ways {
        let name = w
            .way
            .tag("name")
            .or_else(|| w.way.tag("ref"))
            .map(str::to_string);
        let mut piece = 0u32;
        for run in &w.runs {
            for nodes in cut_at(run, junctions) {
                let geometry: Vec<[f64; 2]> = nodes.iter().map(|&n| coord(n)).collect();
                let p = Piece {
                    way: w,
                    piece,
                    name: &name,
                    nodes,
                    length_m: polyline_length_m(&geometry).max(MIN_SEGMENT_LENGTH_M),
                    geometry,
                };
                push_piece(&mut segments, &p);
                piece += 1;
            }
        }
    }
    segments
}

/// The pieces of a run: from junction to junction (the run's ends count as junctions).
fn cut_at<'r>(run: &'r [i64], junctions: &Junctions) -> Vec<&'r [i64]> {
    let mut pieces = Vec::new();
    let mut start = 0;
    for i in 1..run.len() {
        if i + 1 < run.len() && !junctions.contains(run[i]) {
            continue;
        }
        pieces.push(&run[start..=i]);
        start = i;
    }
    pieces
}

/// One piece of a way, before it is made into directed segments.
struct Piece<'a> {
    way: &'a WayRuns<'a>,
    piece: u32,
    name: &'a Option<String>,
    nodes: &'a [i64],
    length_m: f64,
    geometry: Vec<[f64; 2]>,
}

/// Adds the piece's forward and backward segments (those its way allows), each other's twins.
fn push_piece(segments: &mut Vec<Segment>, p: &Piece<'_>) {
    let directions = p.way.info.directions;
    let mut add = |forward: bool| {
        let id = segments.len() as u32;
        segments.push(directed(p, id, forward));
        id
    };
    let f = directions.forward.then(|| add(true));
    let b = directions.backward.then(|| add(false));
    if let (Some(f), Some(b)) = (f, b) {
        segments[f as usize].twin = Some(b);
        segments[b as usize].twin = Some(f);
    }
}

/// The segment of a piece driven along (`forward`) or against its way.
fn directed(p: &Piece<'_>, id: u32, forward: bool) -> Segment {
    let info = &p.way.info;
    let (first, last) = (p.nodes[0], p.nodes[p.nodes.len() - 1]);
    let mut g = p.geometry.clone();
    if !forward {
        g.reverse();
    }
    Segment {
        id,
        way_id: p.way.way.id,
        piece: p.piece,
        forward,
        from_node: if forward { first } else { last },
        to_node: if forward { last } else { first },
        length_m: p.length_m,
        speed_mps: if forward {
            info.speed_forward
        } else {
            info.speed_backward
        },
        lanes: if forward {
            info.lanes_forward
        } else {
            info.lanes_backward
        },
        class: info.class,
        name: p.name.clone(),
        midpoint: polyline_midpoint(&g),
        geometry: g,
        twin: None,
    }
}
