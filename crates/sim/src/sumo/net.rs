//! The region's segment graph as a SUMO network: plain XML out, netconvert, and a check of what
//! came back.
//!
//! Nodes are the OSM junctions (projected metres, `traffic_light` where OSM tags a signal), edges
//! are our segments named by [`Segment::key`], and every transition is an explicit
//! `<connection>`. netconvert's `--no-turnarounds` is *not* used: it also deletes explicit
//! connections it classifies as turnarounds (the dead-end U-turns our graph allows, and sharp
//! ramp-to-ramp turns), which broke strong connectivity on Bautzen. netconvert's own extra
//! U-turns are harmless (every route SUMO drives is ours) and are listed as extra connections.
//! The built network is then read back and every segment and transition looked up in it.

use super::{sumo_err, tool_output};
use crate::scenario::Region;
use marvin_base::error::{Error, Result};
use marvin_bridge::Install;
use marvin_graph::graph::Segment;
use quick_xml::escape::escape;
use quick_xml::events::Event;
use std::collections::{HashMap, HashSet};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::Command;

pub use crate::scenario::result::NetReport;

/// One edge of a built network.
#[derive(Debug, Clone, PartialEq)]
pub struct NetEdge {
    /// Lanes.
    pub lanes: usize,
    /// Speed of lane 0, m/s.
    pub speed: f64,
    /// Length of lane 0, m.
    pub length: f64,
}

/// The parts of a `.net.xml` the check needs.
#[derive(Debug, Clone, Default)]
pub struct BuiltNet {
    /// Normal edges by id.
    pub edges: HashMap<String, NetEdge>,
    /// Edge-level connections (from, to).
    pub connections: HashSet<(String, String)>,
    /// Junctions of type traffic_light.
    pub traffic_lights: usize,
}

fn node_id(osm: i64) -> String {
    format!("n{osm}")
}

/// Writes `<prefix>.nod.xml`, `.edg.xml` and `.con.xml`; returns their paths.
pub fn write_plain(region: &Region, dir: &Path) -> Result<[PathBuf; 3]> {
    let p = &region.projection;
    let mut coords: HashMap<i64, [f64; 2]> = HashMap::new();
    for s in &region.segments {
        if let (Some(a), Some(b)) = (s.geometry.first(), s.geometry.last()) {
            coords.entry(s.from_node).or_insert_with(|| p.project(*a));
            coords.entry(s.to_node).or_insert_with(|| p.project(*b));
        }
    }
    let mut ids: Vec<&i64> = coords.keys().collect();
    ids.sort_unstable();
    let mut nod = String::from("<nodes>\n");
    for id in ids {
        let [x, y] = coords[id];
        let kind = if region.signal_nodes.contains(id) {
            " type=\"traffic_light\""
        } else {
            ""
        };
        let _ = writeln!(
            nod,
            "  <node id=\"{}\" x=\"{x:.2}\" y=\"{y:.2}\"{kind}/>",
            node_id(*id)
        );
    }
    nod.push_str("</nodes>\n");

    let mut edg = String::from("<edges>\n");
    for s in &region.segments {
        let shape: Vec<String> = s
            .geometry
            .iter()
            .map(|&q| {
                let [x, y] = p.project(q);
                format!("{x:.2},{y:.2}")
            })
            .collect();
        let _ = writeln!(
            edg,
            "  <edge id=\"{}\" from=\"{}\" to=\"{}\" numLanes=\"{}\" speed=\"{:.2}\" priority=\"{}\" shape=\"{}\"{}/>",
            escape(s.key()),
            node_id(s.from_node),
            node_id(s.to_node),
            s.lanes.max(1),
            s.speed_mps,
            super::travel_time::class_priority(s.class),
            shape.join(" "),
            s.name
                .as_deref()
                .map(|n| format!(" name=\"{}\"", escape(n)))
                .unwrap_or_default(),
        );
    }
    edg.push_str("</edges>\n");

    let mut con = String::from("<connections>\n");
    for &(a, b) in &region.transitions {
        let _ = writeln!(
            con,
            "  <connection from=\"{}\" to=\"{}\"/>",
            escape(region.segments[a].key()),
            escape(region.segments[b].key())
        );
    }
    con.push_str("</connections>\n");

    let paths = [
        dir.join("region.nod.xml"),
        dir.join("region.edg.xml"),
        dir.join("region.con.xml"),
    ];
    for (path, text) in paths.iter().zip([nod, edg, con]) {
        marvin_base::fsutil::write_atomic(path, text.as_bytes())?;
    }
    Ok(paths)
}

/// Writes the plain files, runs netconvert and checks the result.
pub fn build(region: &Region, install: &Install, dir: &Path) -> Result<NetReport> {
    let [nod, edg, con] = write_plain(region, dir)?;
    let net = dir.join("region.net.xml");
    let log = dir.join("netconvert.log");
    let out = Command::new(install.binary("netconvert"))
        .env("SUMO_HOME", &install.sumo_home)
        .arg("--node-files")
        .arg(&nod)
        .arg("--edge-files")
        .arg(&edg)
        .arg("--connection-files")
        .arg(&con)
        .args([
            "--offset.disable-normalization",
            "true",
            "--geometry.remove",
            "false",
            "--junctions.join",
            "false",
            "--tls.default-type",
            "static",
        ])
        .arg("--output-file")
        .arg(&net)
        .arg("--log")
        .arg(&log)
        .output()
        .map_err(|e| Error::Sumo {
            message: format!("cannot run {}: {e}", install.binary("netconvert").display()),
        })?;
    if !out.status.success() {
        return Err(Error::Sumo {
            message: format!("netconvert failed ({}): {}", out.status, tool_output(&out)),
        });
    }
    let text = std::fs::read_to_string(&log).unwrap_or_default();
    let warnings: Vec<String> = text
        .lines()
        .filter(|l| l.starts_with("Warning"))
        .map(str::to_string)
        .collect();
    let built = read_net(&net)?;
    let mut rep = verify(region, &built);
    rep.net_file = net;
    rep.warning_count = warnings.len();
    rep.warnings = warnings.into_iter().take(20).collect();
    Ok(rep)
}

/// Reads edges, lanes, connections and traffic lights of a `.net.xml`.
pub fn read_net(path: &Path) -> Result<BuiltNet> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    let mut r = quick_xml::Reader::from_str(&text);
    let mut net = BuiltNet::default();
    let mut current: Option<String> = None;
    loop {
        let ev = r
            .read_event()
            .map_err(|e| sumo_err(format!("{}: {e}", path.display())))?;
        match ev {
            Event::Start(ref e) | Event::Empty(ref e) => {
                let attr = |k: &str| -> Option<String> {
                    e.attributes()
                        .flatten()
                        .find(|a| a.key.as_ref() == k)
                        .and_then(|a| {
                            let raw: &str = &a.value;
                            quick_xml::escape::unescape(raw)
                                .ok()
                                .map(|v| v.into_owned())
                        })
                };
                match e.name().as_ref() {
                    "edge" => {
                        current = None;
                        if attr("function").is_none() {
                            if let Some(id) = attr("id") {
                                net.edges.insert(
                                    id.clone(),
                                    NetEdge {
                                        lanes: 0,
                                        speed: 0.0,
                                        length: 0.0,
                                    },
                                );
                                current = Some(id);
                            }
                        }
                    }
                    "lane" => {
                        if let Some(id) = &current {
                            if let Some(edge) = net.edges.get_mut(id) {
                                if edge.lanes == 0 {
                                    edge.speed =
                                        attr("speed").and_then(|v| v.parse().ok()).unwrap_or(0.0);
                                    edge.length =
                                        attr("length").and_then(|v| v.parse().ok()).unwrap_or(0.0);
                                }
                                edge.lanes += 1;
                            }
                        }
                    }
                    "connection" => {
                        if let (Some(f), Some(t)) = (attr("from"), attr("to")) {
                            if !f.starts_with(':') {
                                net.connections.insert((f, t));
                            }
                        }
                    }
                    "junction" if attr("type").as_deref() == Some("traffic_light") => {
                        net.traffic_lights += 1;
                    }
                    _ => {}
                }
            }
            Event::End(ref e) if e.name().as_ref() == "edge" => current = None,
            Event::Eof => break,
            _ => {}
        }
    }
    Ok(net)
}

/// Compares a built network with the region it was made from.
pub fn verify(region: &Region, net: &BuiltNet) -> NetReport {
    let keys: Vec<String> = region.segments.iter().map(Segment::key).collect();
    let mut rep = NetReport {
        segments: keys.len(),
        transitions: region.transitions.len(),
        edges: net.edges.len(),
        connections: net.connections.len(),
        traffic_lights: net.traffic_lights,
        ..NetReport::default()
    };
    let (mut built_len, mut drawn_len) = (0.0, 0.0);
    for (s, k) in region.segments.iter().zip(&keys) {
        match net.edges.get(k) {
            None => rep.missing_edges.push(k.clone()),
            Some(e) => {
                built_len += e.length;
                drawn_len += s.length_m;
                if e.lanes != usize::from(s.lanes.max(1)) || (e.speed - s.speed_mps).abs() > 0.05 {
                    rep.changed.push(format!(
                        "{k}: lanes {} -> {}, speed {:.2} -> {:.2}",
                        s.lanes, e.lanes, s.speed_mps, e.speed
                    ));
                }
            }
        }
    }
    rep.length_ratio = if drawn_len > 0.0 {
        built_len / drawn_len
    } else {
        1.0
    };
    let mut ours = HashSet::new();
    for &(a, b) in &region.transitions {
        let pair = (keys[a].clone(), keys[b].clone());
        if !net.connections.contains(&pair) {
            rep.missing_connections
                .push(format!("{} -> {}", pair.0, pair.1));
        }
        ours.insert(pair);
    }
    let mut extra: Vec<String> = net
        .connections
        .iter()
        .filter(|p| !ours.contains(*p))
        .map(|(a, b)| format!("{a} -> {b}"))
        .collect();
    extra.sort();
    rep.extra_connections = extra;
    rep
}

impl NetReport {
    /// Fails if what netconvert dropped could leave a fleet vehicle stuck or a segment unmappable.
    ///
    /// Any dropped segment is unmappable; a dropped transition is tolerated only if the graph of
    /// the surviving transitions is still strongly connected (the fleet routes around it).
    pub fn check(&self, region: &Region) -> Result<()> {
        if !self.missing_edges.is_empty() {
            return Err(Error::Sumo {
                message: format!(
                    "netconvert dropped {} of {} segments (e.g. {}); they could never be mapped",
                    self.missing_edges.len(),
                    self.segments,
                    self.missing_edges
                        .iter()
                        .take(5)
                        .cloned()
                        .collect::<Vec<_>>()
                        .join(", ")
                ),
            });
        }
        if self.missing_connections.is_empty() {
            return Ok(());
        }
        let missing: HashSet<&str> = self
            .missing_connections
            .iter()
            .map(String::as_str)
            .collect();
        let mut g = petgraph::graph::DiGraph::<(), ()>::new();
        let nodes: Vec<_> = (0..region.len()).map(|_| g.add_node(())).collect();
        for &(a, b) in &region.transitions {
            let name = format!(
                "{} -> {}",
                region.segments[a].key(),
                region.segments[b].key()
            );
            if !missing.contains(name.as_str()) {
                g.add_edge(nodes[a], nodes[b], ());
            }
        }
        let comps = petgraph::algo::kosaraju_scc(&g);
        if comps.len() > 1 {
            return Err(Error::Sumo {
                message: format!(
                    "netconvert dropped {} transitions (e.g. {}), which splits the region into {} strongly connected parts: the fleet could get stuck",
                    self.missing_connections.len(),
                    self.missing_connections
                        .iter()
                        .take(5)
                        .cloned()
                        .collect::<Vec<_>>()
                        .join(", "),
                    comps.len()
                ),
            });
        }
        Ok(())
    }
}
