//! Every shipped extract imports into a strongly connected graph that agrees with other tools.

use marvin_graph::graph::road::RoadOptions;
use marvin_graph::graph::{import, RoadGraph};
use petgraph::visit::EdgeRef;
use petgraph::Direction;
use std::collections::VecDeque;
use std::path::{Path, PathBuf};

fn networks() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../networks")
}

fn extracts() -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(networks())
        .expect("networks/ is shipped")
        .chain(std::fs::read_dir(networks().join("xml")).expect("networks/xml is shipped"))
        .map(|e| e.expect("readable entry").path())
        .filter(|p| {
            let n = p.to_string_lossy();
            n.ends_with(".osm.pbf") || n.ends_with(".osm") || n.ends_with(".osm.gz")
        })
        .collect();
    v.sort();
    v
}

/// Nodes reachable from node 0 following edges in one direction (our own BFS, not petgraph's SCC).
fn reach(g: &RoadGraph, dir: Direction) -> usize {
    let n = g.graph.node_count();
    let mut seen = vec![false; n];
    let mut queue = VecDeque::from([petgraph::graph::NodeIndex::new(0)]);
    seen[0] = true;
    let mut count = 1;
    while let Some(v) = queue.pop_front() {
        for e in g.graph.edges_directed(v, dir) {
            let w = if dir == Direction::Outgoing {
                e.target()
            } else {
                e.source()
            };
            if !seen[w.index()] {
                seen[w.index()] = true;
                count += 1;
                queue.push_back(w);
            }
        }
    }
    count
}

#[test]
fn every_extract_imports_strongly_connected() {
    let files = extracts();
    assert_eq!(
        files.len(),
        21,
        "19 PBF extracts and 2 XML ones are shipped"
    );
    for f in files {
        let g = import(&f, RoadOptions::default()).unwrap_or_else(|e| panic!("{e}"));
        let n = g.graph.node_count();
        assert!(n >= 4, "{}: SCC of only {n} segments", f.display());
        assert_eq!(reach(&g, Direction::Outgoing), n, "{}", f.display());
        assert_eq!(reach(&g, Direction::Incoming), n, "{}", f.display());
        let s = &g.stats;
        assert_eq!(s.scc_segments, n);
        assert_eq!(s.scc_segments + g.dropped.len(), s.segments);
        assert!(s.scc_transitions <= s.transitions);
        assert!(s.length_km > 0.0);
        for e in g.graph.edge_references() {
            let w = g.graph[e.target()].free_flow_s();
            assert!((e.weight() - w).abs() < 1e-12 && w > 0.0);
        }
        for seg in g.segments() {
            assert!(seg.geometry.len() >= 2 && seg.speed_mps > 0.0 && seg.lanes >= 1);
        }
    }
}

#[test]
fn clipped_extracts_are_accepted_and_counted() {
    for city in ["helsinki", "paris"] {
        let g = import(
            &networks().join(format!("{city}.osm.pbf")),
            RoadOptions::default(),
        )
        .unwrap_or_else(|e| panic!("{e}"));
        assert!(g.stats.missing_node_refs > 0, "{city} is clipped");
        assert!(g.stats.clipped_ways > 0);
        assert!(
            g.stats.scc_segments > 500,
            "{city}: {}",
            g.stats.scc_segments
        );
    }
}

/// OSMnx 2.1 counts from networks/README.md (drive filter, simplified, largest SCC).
const OSMNX: &[(&str, usize)] = &[
    ("monaco", 3995),
    ("baltimore", 8433),
    ("liechtenstein", 7227),
    ("andorra", 2776),
    ("bayreuth", 2394),
    ("krems", 955),
    ("moscow", 608),
    ("aberdeen", 308),
    ("heidelberg", 218),
    ("new-york", 188),
    ("nuremberg-laufamholz", 102),
    ("bautzen", 50),
];

#[test]
fn scc_sizes_agree_with_osmnx() {
    // OSMnx simplifies the graph of *all* highway ways and filters it to the drive network
    // afterwards, so footway crossings cut its road edges; our option that does the same is
    // what is comparable. Three extracts stay further apart for reasons we can name: OSMnx
    // merges ways that meet end to end at a node of degree two (andorra's mountain roads are
    // cut into many such ways: we are higher), and in the small ones (bautzen, nuremberg)
    // a handful of such joins or crossings is more than 10%.
    let opts = RoadOptions {
        split_at_all_highways: true,
        ..RoadOptions::default()
    };
    let mut report = Vec::new();
    let mut within_10 = 0;
    for &(city, expected) in OSMNX {
        let g = import(&networks().join(format!("{city}.osm.pbf")), opts)
            .unwrap_or_else(|e| panic!("{e}"));
        let ours = g.stats.scc_segments as f64;
        let rel = ours / expected as f64 - 1.0;
        report.push(format!(
            "{city}: ours {ours} osmnx {expected} ({:+.1}%)",
            rel * 100.0
        ));
        let tolerance = match city {
            "andorra" | "bautzen" | "nuremberg-laufamholz" => 0.30,
            _ => 0.10,
        };
        assert!(rel.abs() <= tolerance, "{}", report.join("\n"));
        within_10 += usize::from(rel.abs() <= 0.10);
        // The default (junctions of drivable ways only) can only have fewer cuts.
        let default = import(
            &networks().join(format!("{city}.osm.pbf")),
            RoadOptions::default(),
        )
        .unwrap_or_else(|e| panic!("{e}"));
        assert!(default.stats.segments <= g.stats.segments, "{city}");
    }
    assert!(within_10 >= 9, "{}", report.join("\n"));
    eprintln!("{}", report.join("\n"));
}

fn signature(g: &RoadGraph) -> (Vec<String>, Vec<(String, String)>) {
    let nodes = g
        .segments()
        .map(|s| {
            format!(
                "{} {} {} {:x} {:x} {} {:?} {:?}",
                s.key(),
                s.from_node,
                s.to_node,
                s.length_m.to_bits(),
                s.speed_mps.to_bits(),
                s.lanes,
                s.class,
                s.geometry
            )
        })
        .collect();
    let edges = g
        .graph
        .edge_references()
        .map(|e| (g.graph[e.source()].key(), g.graph[e.target()].key()))
        .collect();
    (nodes, edges)
}

#[test]
fn xml_and_pbf_of_the_same_data_give_the_same_graph() {
    for (xml, pbf) in [
        ("xml/bautzen.osm", "bautzen.osm.pbf"),
        ("xml/aberdeen.osm.gz", "aberdeen.osm.pbf"),
    ] {
        let a =
            import(&networks().join(xml), RoadOptions::default()).unwrap_or_else(|e| panic!("{e}"));
        let b =
            import(&networks().join(pbf), RoadOptions::default()).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(signature(&a), signature(&b), "{xml} vs {pbf}");
        let mut sa = a.stats.clone();
        let mut sb = b.stats.clone();
        sa.file.clear();
        sb.file.clear();
        sa.format.clear();
        sb.format.clear();
        assert_eq!(sa, sb);
    }
}
