//! The road model and segment rules on small hand-written OSM XML fixtures.

use marvin_graph::graph::road::RoadOptions;
use marvin_graph::graph::{import, RoadGraph, Segment};
use petgraph::graph::NodeIndex;
use std::path::Path;

fn load(name: &str, opts: RoadOptions) -> RoadGraph {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../tests/fixtures")
        .join(name);
    import(&path, opts).unwrap_or_else(|e| panic!("{name}: {e}"))
}

fn all_segments(g: &RoadGraph) -> Vec<&Segment> {
    g.segments().chain(g.dropped.iter()).collect()
}

fn node(g: &RoadGraph, way: i64, piece: u32, forward: bool) -> NodeIndex {
    g.graph
        .node_indices()
        .find(|&i| {
            let s = &g.graph[i];
            s.way_id == way && s.piece == piece && s.forward == forward
        })
        .unwrap_or_else(|| panic!("segment {way}/{piece}/{forward} not in the SCC"))
}

fn edge(g: &RoadGraph, a: (i64, u32, bool), b: (i64, u32, bool)) -> bool {
    g.graph
        .find_edge(node(g, a.0, a.1, a.2), node(g, b.0, b.1, b.2))
        .is_some()
}

#[test]
fn oneway_both_directions_and_uturn_only_at_dead_ends() {
    let g = load("oneway.osm", RoadOptions::default());
    let dirs = |way: i64| -> Vec<bool> {
        let mut d: Vec<bool> = all_segments(&g)
            .iter()
            .filter(|s| s.way_id == way)
            .map(|s| s.forward)
            .collect();
        d.sort();
        d
    };
    assert_eq!(
        dirs(20),
        vec![true],
        "oneway=yes keeps only the drawn direction"
    );
    assert_eq!(
        dirs(21),
        vec![false],
        "oneway=-1 keeps only the reverse direction"
    );
    assert_eq!(dirs(22), vec![false, true]);
    assert_eq!(dirs(23), vec![false, true], "oneway=no is two-way");
    // The one-way loop A->B->C->D->A is the SCC; the reverse halves of C-D and D-A can be
    // entered only by a U-turn at a node that has another exit, which is forbidden.
    let mut scc: Vec<String> = g.segments().map(Segment::key).collect();
    scc.sort();
    assert_eq!(scc, vec!["20_0f", "21_0b", "22_0f", "23_0f"]);
    let mut dropped: Vec<String> = g.dropped.iter().map(Segment::key).collect();
    dropped.sort();
    assert_eq!(dropped, vec!["22_0b", "23_0b"]);
    assert!(edge(&g, (20, 0, true), (21, 0, false)));
    assert_eq!(g.stats.scc_segments, 4);
    assert_eq!(g.stats.scc_transitions, 4);
}

#[test]
fn roundabout_is_one_way_and_dead_ends_allow_uturns() {
    let g = load("roundabout.osm", RoadOptions::default());
    let ring: Vec<&Segment> = all_segments(&g)
        .into_iter()
        .filter(|s| s.way_id == 30)
        .collect();
    assert_eq!(
        ring.len(),
        2,
        "closed roundabout cut at its two arms, one direction each"
    );
    assert!(ring.iter().all(|s| s.forward));
    assert_eq!(g.stats.scc_segments, 10, "every segment is reachable");
    // Dead ends: U-turn onto the twin.
    assert!(edge(&g, (31, 0, false), (31, 0, true)));
    assert!(edge(&g, (32, 1, true), (32, 1, false)));
    assert!(edge(&g, (33, 0, true), (33, 0, false)));
    // Not a dead end: no U-turn.
    assert!(!edge(&g, (32, 0, true), (32, 0, false)));
    assert!(!edge(&g, (31, 0, true), (31, 0, false)));
    // Into and around the roundabout.
    assert!(edge(&g, (31, 0, true), (30, 0, true)));
    assert!(edge(&g, (30, 0, true), (30, 1, true)));
    assert!(edge(&g, (30, 0, true), (32, 0, true)));
    assert!(edge(&g, (30, 1, true), (31, 0, false)));
}

#[test]
fn turn_restrictions_no_left_turn_and_only_straight_on() {
    let g = load("cross.osm", RoadOptions::default());
    assert_eq!(g.stats.scc_segments, 8);
    // Inbound arms: south = 11 forward, east = 12 backward, west = 13 forward, north = 10 backward.
    // Outbound arms: north = 10 forward, south = 11 backward, east = 12 forward, west = 13 backward.
    let south_in = (11, 0, true);
    let east_in = (12, 0, false);
    let west_in = (13, 0, true);
    let (north_out, south_out, east_out, west_out) =
        ((10, 0, true), (11, 0, false), (12, 0, true), (13, 0, false));
    // no_left_turn from south into west.
    assert!(!edge(&g, south_in, west_out));
    assert!(edge(&g, south_in, north_out));
    assert!(edge(&g, south_in, east_out));
    // only_straight_on from east: west only.
    assert!(edge(&g, east_in, west_out));
    assert!(!edge(&g, east_in, north_out));
    assert!(!edge(&g, east_in, south_out));
    // Unrestricted arm: all three exits, no U-turn.
    assert!(edge(&g, west_in, north_out));
    assert!(edge(&g, west_in, south_out));
    assert!(edge(&g, west_in, east_out));
    assert!(!edge(&g, west_in, west_out));
    assert_eq!(g.stats.turn_restrictions_applied, 2);
    // The via-way relation is counted; the bicycle-only one does not concern cars at all.
    assert_eq!(g.stats.turn_restrictions_skipped, 1);
    assert_eq!(
        g.stats.turn_restrictions_skipped_by_reason.get("via_way"),
        Some(&1)
    );
    assert_eq!(g.stats.transitions_forbidden, 3);
}

#[test]
fn clipped_ways_are_split_at_missing_nodes() {
    let g = load("clipped.osm", RoadOptions::default());
    assert_eq!(g.stats.missing_node_refs, 3);
    assert_eq!(g.stats.clipped_ways, 2);
    let mut pieces: Vec<(i64, i64)> = all_segments(&g)
        .iter()
        .filter(|s| s.forward)
        .map(|s| (s.from_node, s.to_node))
        .collect();
    pieces.sort();
    assert_eq!(
        pieces,
        vec![(1, 2), (3, 4)],
        "no segment bridges the missing node"
    );
    assert_eq!(g.stats.scc_segments, 2);
    assert_eq!(g.dropped.len(), 2);
}

#[test]
fn maxspeed_lanes_and_access_tags() {
    let g = load("tags.osm", RoadOptions::default());
    let segs = all_segments(&g);
    let kmh = |way: i64, forward: bool| -> f64 {
        segs.iter()
            .find(|s| s.way_id == way && s.forward == forward)
            .map(|s| s.speed_mps * 3.6)
            .unwrap_or_else(|| panic!("way {way} forward={forward} missing"))
    };
    let close = |a: f64, b: f64| (a - b).abs() < 0.01;
    assert!(close(kmh(501, true), 50.0));
    assert!(close(kmh(502, true), 48.28));
    assert!(close(kmh(503, true), 18.52));
    assert!(close(kmh(504, true), 50.0));
    assert!(close(kmh(505, true), 130.0));
    assert!(close(kmh(506, true), 7.0));
    assert!(close(kmh(507, true), 30.0));
    assert!(close(kmh(508, true), 60.0));
    assert!(close(kmh(509, true), 96.56));
    assert!(close(kmh(510, true), 90.0), "trunk default");
    assert!(close(kmh(512, true), 70.0), "maxspeed:forward");
    assert!(close(kmh(512, false), 50.0));
    assert!(close(kmh(519, false), 80.0));
    let ways: std::collections::BTreeSet<i64> = segs.iter().map(|s| s.way_id).collect();
    for excluded in [513, 514, 515, 516, 518] {
        assert!(
            !ways.contains(&excluded),
            "way {excluded} must not be drivable"
        );
    }
    assert!(ways.contains(&517), "motor_vehicle=yes overrides access=no");
    assert!(
        !segs.iter().any(|s| s.way_id == 505 && !s.forward),
        "motorways are one-way"
    );
    assert!(
        !segs.iter().any(|s| s.way_id == 519 && s.forward),
        "oneway=reverse"
    );
    let lanes = |way: i64, forward: bool| {
        segs.iter()
            .find(|s| s.way_id == way && s.forward == forward)
            .map(|s| s.lanes)
    };
    assert_eq!(lanes(511, true), Some(2));
    assert_eq!(lanes(511, false), Some(2));
    assert_eq!(lanes(512, true), Some(3));
    assert_eq!(lanes(512, false), Some(1));
    assert_eq!(lanes(501, true), Some(1));

    let with_service = load(
        "tags.osm",
        RoadOptions {
            include_service: true,
            ..RoadOptions::default()
        },
    );
    assert!(all_segments(&with_service).iter().any(|s| s.way_id == 515));
}
