//! Fuzzes the OSM PBF reader and the segment-graph builder behind it: any bytes must give a graph
//! or an error, never a panic, a hang or unbounded memory.
#![no_main]

use libfuzzer_sys::fuzz_target;
use marvin::graph::{build, road::RoadOptions};
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    let path = Path::new("fuzz.osm.pbf");
    if let Ok((osm, format)) = marvin::osm::read_bytes(path, data) {
        let _ = build(path, &osm, format, RoadOptions::default());
    }
});
