//! GeoJSON export of a segment graph: one LineString feature per directed segment.

use crate::error::{Error, Result};
use crate::fsutil::write_atomic;
use crate::graph::{RoadGraph, Segment};
use serde_json::{json, Value};
use std::path::Path;

fn feature(s: &Segment, in_scc: bool) -> Value {
    json!({
        "type": "Feature",
        "geometry": { "type": "LineString", "coordinates": s.geometry },
        "properties": {
            "id": s.key(),
            "segment": s.id,
            "way_id": s.way_id,
            "direction": if s.forward { "forward" } else { "backward" },
            "highway": s.class.as_str(),
            "name": s.name,
            "length_m": (s.length_m * 100.0).round() / 100.0,
            "speed_kmh": (s.speed_mps * 3.6 * 10.0).round() / 10.0,
            "lanes": s.lanes,
            "free_flow_s": (s.free_flow_s() * 100.0).round() / 100.0,
            "in_scc": in_scc,
        }
    })
}

/// The graph as a GeoJSON FeatureCollection (SCC segments first, then the dropped ones).
pub fn to_geojson(g: &RoadGraph) -> Value {
    let features: Vec<Value> = g
        .segments()
        .map(|s| feature(s, true))
        .chain(g.dropped.iter().map(|s| feature(s, false)))
        .collect();
    json!({ "type": "FeatureCollection", "features": features })
}

/// Writes the GeoJSON of a graph atomically.
pub fn write(g: &RoadGraph, path: &Path) -> Result<()> {
    let bytes = serde_json::to_vec(&to_geojson(g)).map_err(|source| Error::Json {
        path: path.to_path_buf(),
        source,
    })?;
    write_atomic(path, &bytes)
}
