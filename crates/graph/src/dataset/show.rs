//! Drawing one dataset graph on its city's map (`marvin dataset show`).

use super::GraphRecord;
use crate::graph::road::HighwayClass;
use crate::graph::{RoadGraph, Segment};
use crate::picture::{class_color, Line, MapSpec, Marker, Rgb};
use marvin_base::error::{Error, Result};
use std::collections::{HashMap, HashSet};

/// Grey of the surrounding city network.
const CONTEXT: Rgb = Rgb(215, 215, 215);
/// Colour of the node dots.
const NODE: Rgb = Rgb(20, 20, 20);
/// Colour of the seed segment's dot.
const SEED: Rgb = Rgb(220, 20, 60);

/// The map of one graph: its segments coloured by class with a dot per node, over the city's SCC
/// in light grey. With `margin_m`, only city segments lying within that many metres of the
/// graph's bounding box are drawn, so that a small graph is not lost in a large city.
pub fn graph_map(
    g: &GraphRecord,
    city: &RoadGraph,
    margin_m: Option<f64>,
    width: u32,
) -> Result<MapSpec> {
    let by_id: HashMap<u32, &Segment> = city.segments().map(|s| (s.id, s)).collect();
    let segs = graph_segments(g, city, &by_id)?;
    let sub_lines: Vec<Line> = segs
        .iter()
        .map(|s| Line {
            points: project(city, s),
            color: class_color(s.class),
            width: 3,
        })
        .collect();
    let (lo, hi) = bounds(&sub_lines);
    let mut lines = context_lines(g, city, margin_m, lo, hi);
    lines.extend(sub_lines);
    // The two directions of a street share a midpoint: push each marker to the right of its
    // driving direction (as traffic drives on the right) so that both dots and labels show.
    let offset = 0.012 * (hi[0] - lo[0]).max(hi[1] - lo[1]).max(1.0);
    let markers = node_markers(g, city, &by_id, offset);
    let bucket = g
        .bucket
        .map(|b| format!(", bucket <= {b}"))
        .unwrap_or_default();
    Ok(MapSpec {
        title: format!("{} graph {} ({}{bucket})", g.city, g.id, g.split.as_str()),
        subtitle: format!(
            "{} segments, {} transitions, {:.2} km; grown from segment {}",
            g.len(),
            g.edges.len(),
            g.lengths_m.iter().sum::<f64>() / 1000.0,
            g.seed_segment
        ),
        lines,
        markers,
        legend: legend(&segs),
        width,
    })
}

/// The graph's segments in the city, in the graph's order. Each must still be the segment the
/// dataset recorded (same id and key): otherwise the map would draw another street.
fn graph_segments<'a>(
    g: &GraphRecord,
    city: &RoadGraph,
    by_id: &HashMap<u32, &'a Segment>,
) -> Result<Vec<&'a Segment>> {
    let mut segs = Vec::with_capacity(g.len());
    for (id, key) in g.segment_ids.iter().zip(&g.segment_keys) {
        match by_id.get(id) {
            Some(s) if s.key() == *key => segs.push(*s),
            _ => {
                return Err(Error::Invalid(format!(
                    "{}: segment {id} ({key}) of graph {} is not in this extract's SCC; the \
                     extract or the importer changed since the dataset was generated",
                    city.stats.file, g.id
                )))
            }
        }
    }
    Ok(segs)
}

/// A segment's geometry in the city's map projection.
fn project(city: &RoadGraph, s: &Segment) -> Vec<[f64; 2]> {
    s.geometry
        .iter()
        .map(|&p| city.projection.project(p))
        .collect()
}

/// The bounding box (lower, upper corner) of the lines' points.
fn bounds(lines: &[Line]) -> ([f64; 2], [f64; 2]) {
    let mut lo = [f64::INFINITY; 2];
    let mut hi = [f64::NEG_INFINITY; 2];
    for p in lines.iter().flat_map(|l| l.points.iter()) {
        for k in 0..2 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    (lo, hi)
}

/// The rest of the city in grey: every segment not in the graph, with `margin_m` only those
/// lying within that many metres of the box `lo`..`hi`.
fn context_lines(
    g: &GraphRecord,
    city: &RoadGraph,
    margin_m: Option<f64>,
    lo: [f64; 2],
    hi: [f64; 2],
) -> Vec<Line> {
    let inside = |pts: &[[f64; 2]]| match margin_m {
        None => true,
        Some(m) => pts
            .iter()
            .all(|p| (0..2).all(|k| p[k] >= lo[k] - m && p[k] <= hi[k] + m)),
    };
    let members: HashSet<u32> = g.segment_ids.iter().copied().collect();
    city.segments()
        .filter(|s| !members.contains(&s.id))
        .map(|s| Line {
            points: project(city, s),
            color: CONTEXT,
            width: 1,
        })
        .filter(|l| inside(&l.points))
        .collect()
}

/// A dot per node (labelled with its index on graphs of at most 30), the seed segment's in its
/// own colour, plus a "seed" dot where the seed segment is not one of the graph's. A node whose
/// street has a twin is pushed `offset` to the right of its driving direction.
fn node_markers(
    g: &GraphRecord,
    city: &RoadGraph,
    by_id: &HashMap<u32, &Segment>,
    offset: f64,
) -> Vec<Marker> {
    let label = g.len() <= 30;
    let mut markers: Vec<Marker> = g
        .positions
        .iter()
        .enumerate()
        .map(|(i, &mid)| {
            let at = match by_id.get(&g.segment_ids[i]) {
                Some(seg) if seg.twin.is_some() => {
                    let (a, b) = (
                        city.projection.project(seg.geometry[0]),
                        city.projection
                            .project(seg.geometry[seg.geometry.len() - 1]),
                    );
                    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
                    let len = dx.hypot(dy).max(1e-9);
                    [mid[0] + offset * dy / len, mid[1] - offset * dx / len]
                }
                _ => mid,
            };
            Marker {
                at,
                color: if g.segment_ids[i] == g.seed_segment {
                    SEED
                } else {
                    NODE
                },
                radius: 3,
                label: label.then(|| i.to_string()),
            }
        })
        .collect();
    if !g.segment_ids.contains(&g.seed_segment) {
        if let Some(s) = by_id.get(&g.seed_segment) {
            markers.push(Marker {
                at: s.midpoint,
                color: SEED,
                radius: 3,
                label: Some("seed".into()),
            });
        }
    }
    markers
}

/// The legend: each road class the graph has, with its segment count, then the seed and the
/// city.
fn legend(segs: &[&Segment]) -> Vec<(String, Rgb)> {
    let mut legend: Vec<(String, Rgb)> = Vec::new();
    for c in HighwayClass::ALL {
        let k = segs.iter().filter(|s| s.class == c).count();
        if k > 0 {
            legend.push((format!("{} ({k})", c.as_str()), class_color(c)));
        }
    }
    legend.push(("seed segment".into(), SEED));
    legend.push(("rest of the city".into(), CONTEXT));
    legend
}
