//! The result folder of a run, whichever traffic model ran it: `summary.json`, `routes.csv`, the
//! route files for drivers and GIS tools (`routes.geojson`, `routes.gpx`, `legs.csv`, see
//! [`super::routes`]), `coverage.csv` and `coverage.png`, `map.png`; SUMO's own `tripinfo.xml` and `sumo-summary.xml` sit beside them.
//! Every file is written atomically, and the coverage CSV is rewritten as the run goes, so an
//! aborted run still leaves what it had simulated.

use crate::scenario::{PlacedDraw, Region, Scenario};
use marvin_base::error::{Error, Result};
use marvin_base::fsutil::write_atomic;
use marvin_core::env::Env;
use marvin_core::objective::Objective;
use marvin_graph::picture::{self as map, ImageFormat, Line, MapSpec, Marker, Painter};
use marvin_graph::picture::{Chart, Curve, Rgb};
use serde::Serialize;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// The background demand written for SUMO (`sumo::demand`).
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct DemandReport {
    /// Vehicles per hour over the region.
    pub vehicles_per_hour: f64,
    /// Distinct routes (one flow each).
    pub routes: usize,
    /// Mean route length, metres.
    pub mean_route_m: f64,
    /// How `demand = "auto"` found the rate (absent for a level or a number).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub calibration: Option<Calibration>,
}

/// What a calibration of the background demand found (`demand = "auto"`, `marvin sumo
/// calibrate`; see `sumo::calibrate`).
#[derive(Debug, Clone, Default, Serialize, serde::Deserialize)]
pub struct Calibration {
    /// Scenario name.
    pub scenario: String,
    /// Segments SUMO holds.
    pub segments: usize,
    /// Lane-kilometres of the region SUMO holds (rates per lane-km scale with it).
    pub lane_km: f64,
    /// Background seeds every rate was tried on (a rate counts as flowing only on all).
    pub seeds: Vec<u64>,
    /// Simulated seconds before the measured window (the network fills up).
    pub fill_s: f64,
    /// Simulated seconds measured.
    pub window_s: f64,
    /// What "flowing" means, in words.
    pub criteria: String,
    /// Every short run, in the order run.
    pub trials: Vec<CalibrationTrial>,
    /// The highest rate that kept flowing, vehicles per hour per lane-km (0: none did).
    pub per_lane_km: f64,
    /// The same over the region, vehicles per hour (what a scenario's `demand` takes).
    pub vehicles_per_hour: f64,
    /// The highest named level at or below it (`none` when even `light` is too much).
    pub level: String,
    /// The rate that flowed is the highest tried, so the region may carry more.
    pub at_cap: bool,
}

/// One short run of the background traffic alone, at one rate and seed.
#[derive(Debug, Clone, Default, Serialize, serde::Deserialize)]
pub struct CalibrationTrial {
    /// Vehicles per hour per lane-km.
    pub per_lane_km: f64,
    /// Vehicles per hour over the region.
    pub vehicles_per_hour: f64,
    /// Background seed.
    pub seed: u64,
    /// Simulated seconds run (less than fill + window where a jam ended it early).
    pub simulated_s: f64,
    /// Vehicles inserted in the measured window.
    pub departed: u64,
    /// Teleports in the measured window (SUMO's sign of a jam).
    pub teleports: u64,
    /// Vehicles SUMO loaded but never inserted (dropped after the depart delay, or still
    /// waiting at the end), over the whole run.
    pub not_inserted: u64,
    /// Vehicles loaded over the whole run.
    pub loaded: u64,
    /// Mean vehicles on the network over the window.
    pub mean_on_network: f64,
    /// Rise over the window of the straight line fitted to the vehicles on the network.
    pub rise: f64,
    /// Whether the region kept flowing.
    pub flows: bool,
    /// `flows`, or the criterion it failed, with the numbers.
    pub verdict: String,
    /// Vehicles on the network over time, (seconds, vehicles), for the picture.
    pub on_network: Vec<(f64, f64)>,
    /// Wall seconds of the run.
    pub wall_s: f64,
}

/// What the SUMO network built for a region (`sumo::net`) holds and how it differs from the segment graph.
#[derive(Debug, Clone, Default, Serialize)]
pub struct NetReport {
    /// The built `.net.xml`.
    pub net_file: PathBuf,
    /// Segments written.
    pub segments: usize,
    /// Transitions written.
    pub transitions: usize,
    /// Edges in the built network (internal junction edges excluded).
    pub edges: usize,
    /// Edge-level connections in the built network.
    pub connections: usize,
    /// Segments netconvert dropped.
    pub missing_edges: Vec<String>,
    /// Transitions netconvert dropped, `from -> to`.
    pub missing_connections: Vec<String>,
    /// Connections netconvert added that are not transitions.
    pub extra_connections: Vec<String>,
    /// Segments whose lane count or speed changed.
    pub changed: Vec<String>,
    /// Built edge length / drawn length, over all segments (junction areas shorten edges).
    pub length_ratio: f64,
    /// Traffic-light junctions in the built network.
    pub traffic_lights: usize,
    /// Lines of netconvert's warnings (first few).
    pub warnings: Vec<String>,
    /// Total number of netconvert warnings.
    pub warning_count: usize,
}

/// One fleet vehicle in the summary.
#[derive(Debug, Clone, Serialize)]
pub struct AgentSummary {
    /// Agent index.
    pub agent: usize,
    /// Start segment key.
    pub start: String,
    /// `home`, `lost`, `driving`, ... at the end of the run.
    pub status: String,
    /// Travel time from insertion to the return to its start (or to the end of the run), s.
    pub time_s: f64,
    /// Distance driven, metres (lengths of our segments).
    pub distance_m: f64,
    /// Segments entered, the start included.
    pub passes: usize,
    /// SUMO teleports of this vehicle.
    pub teleports: usize,
    /// Times it was put back into the network.
    pub reinserts: usize,
    /// Segment keys in the order entered.
    pub route: Vec<String>,
    /// SUMO time of each entry, s.
    pub route_times_s: Vec<f64>,
}

/// A segment of the scenario's region that a run left out.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DroppedSegment {
    /// Segment key.
    pub key: String,
    /// Why it was left out.
    pub reason: String,
}

/// One noteworthy event.
#[derive(Debug, Clone, Serialize)]
pub struct Incident {
    /// SUMO time, s.
    pub time_s: f64,
    /// Agent concerned, if any.
    pub agent: Option<usize>,
    /// `teleport`, `collision`, `removed`, `stuck`, `insertion`, `blocked`, `unblocked`,
    /// `reroute`, `reinsert`, `hold`, `lost`, `time_limit`, `start_moved`.
    pub kind: String,
    /// What happened and what was done.
    pub detail: String,
    /// The edges concerned (segment keys): those reported blocked, or the route or insertion
    /// edge a vehicle was given; empty where none is.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub edges: Vec<String>,
    /// What the co-simulation did about it (`reported`, `released`, `rerouted`, `reinserted`,
    /// `held`, `given_up`); empty for events it only records.
    #[serde(skip_serializing_if = "String::is_empty")]
    pub action: String,
}

/// Coverage at one moment.
#[derive(Debug, Clone, Serialize)]
pub struct CoveragePoint {
    /// SUMO time, s.
    pub time_s: f64,
    /// Segments fully mapped.
    pub mapped: usize,
    /// Fraction mapped.
    pub coverage: f64,
    /// Passes made so far.
    pub passes: u64,
}

/// Versions of the SUMO side, for the record.
#[derive(Debug, Clone, Serialize)]
pub struct VersionInfo {
    /// libsumo package version.
    pub libsumo: String,
    /// SUMO's version string.
    pub sumo: String,
    /// Embedded Python.
    pub python: String,
}

impl From<marvin_bridge::Versions> for VersionInfo {
    fn from(v: marvin_bridge::Versions) -> Self {
        VersionInfo {
            libsumo: v.libsumo,
            sumo: v.sumo,
            python: v.python,
        }
    }
}

/// `summary.json`.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Summary {
    /// Scenario name.
    pub scenario: String,
    /// `sumo`, `macro` or `none`.
    pub traffic: String,
    /// Policy name.
    pub policy: String,
    /// The weights file the policy ran with (empty for a baseline).
    #[serde(default)]
    pub weights: String,
    /// Checksums of the files the run read ([`Scenario::inputs`]): what decides whether a
    /// finished run still answers for its scenario (`marvin bench scenarios` resumes by them).
    pub inputs: BTreeMap<String, String>,
    /// Scenario seed.
    pub seed: u64,
    /// `complete`, `mapped`, `incomplete`, `aborted`.
    pub status: String,
    /// One sentence: what was achieved, and what is left and why.
    pub statement: String,
    /// Segments in the region.
    pub segments: usize,
    /// Transitions in the region.
    pub transitions: usize,
    /// Fraction of segments fully mapped.
    pub coverage: f64,
    /// Keys of the segments left unmapped.
    pub unmapped: Vec<String>,
    /// Segments of the scenario's region the traffic model left out (SUMO cannot represent
    /// self-loops, and removing them can cut others off), and why: they are neither started on
    /// nor work left for the fleet.
    pub dropped_segments: Vec<DroppedSegment>,
    /// Start segment of each vehicle as the run placed it (a drawn start on a dropped segment
    /// moves to the nearest kept one: a `start_moved` incident says so).
    pub starts: Vec<String>,
    /// The hidden pass count of every segment of the scenario's region, dropped segments
    /// included: the draw, by key, the same for every traffic model of one scenario.
    pub passes: BTreeMap<String, u32>,
    /// Passes the hidden pass counts required.
    pub passes_needed: u64,
    /// Passes made.
    pub passes_made: u64,
    /// Sum of the agents' travel times (fleet-hours), hours.
    pub fleet_cost_h: f64,
    /// Time until the last vehicle was home (or stopped), hours.
    #[serde(default)]
    pub makespan_h: f64,
    /// The objective the scenario is judged by.
    #[serde(default)]
    pub objective: String,
    /// Gini coefficient of the agents' times.
    pub gini: f64,
    /// Per-agent results.
    pub agents: Vec<AgentSummary>,
    /// Teleports of fleet vehicles.
    pub teleports: usize,
    /// Teleports of background vehicles.
    pub background_teleports: usize,
    /// Vehicles involved in collisions (all).
    pub collisions: usize,
    /// Incidents in time order.
    pub incidents: Vec<Incident>,
    /// SUMO time at the end, s (warm-up included).
    pub sim_time_s: f64,
    /// Warm-up, s.
    pub warmup_s: f64,
    /// Wall time of the whole run, s.
    pub wall_s: f64,
    /// Wall time of the simulation loop, s.
    pub sim_wall_s: f64,
    /// Simulated seconds per wall second of the loop.
    pub real_time_factor: f64,
    /// Seconds spent in the bridge beyond SUMO's own stepping.
    pub bridge_s: f64,
    /// Seconds SUMO spent stepping.
    pub sumo_step_s: f64,
    /// `bridge_s / sumo_step_s`.
    pub bridge_share_of_sumo: f64,
    /// Seconds spent in the policy.
    pub policy_s: f64,
    /// How fleet vehicles were read (`poll` or `subscribe`).
    pub read_mode: String,
    /// Fleet's observed traversal time over free-flow time (1 = no congestion).
    pub observed_over_free_flow: f64,
    /// Under SUMO, what the fleet expected of the segments it had not driven: `free-flow`, or
    /// `learned (<model file>)`.
    #[serde(skip_serializing_if = "String::is_empty")]
    pub expect: String,
    /// Background demand.
    pub demand: DemandReport,
    /// What netconvert built.
    pub network: NetReport,
    /// SUMO versions.
    pub versions: Option<VersionInfo>,
    /// How far a run that followed a plan (`marvin run --follow`) went from it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub follow: Option<super::plan::FollowReport>,
}

impl Summary {
    /// What every run's summary says, whichever traffic model ran it: the scenario, the policy,
    /// what the fleet mapped (from `env`'s knowledge at the end) and what its agents cost. The
    /// caller sets the status, the statement and what only its traffic model measures.
    pub fn of_run(
        scenario: &Scenario,
        traffic: &str,
        policy: &str,
        env: &Env<'_>,
        keys: &[String],
        placed: &PlacedDraw,
        agents: Vec<AgentSummary>,
    ) -> Result<Summary> {
        let n = env.graph().n;
        let unmapped: Vec<String> = env.unmapped().map(|v| keys[v].clone()).collect();
        let times: Vec<f64> = agents.iter().map(|a| a.time_s).collect();
        Ok(Summary {
            scenario: scenario.name.clone(),
            traffic: traffic.into(),
            policy: policy.into(),
            weights: scenario
                .weights_path()?
                .map_or(String::new(), |p| p.display().to_string()),
            // A scenario parsed from text has no file to checksum: no inputs, never current.
            inputs: scenario.inputs(Path::new("")).unwrap_or_default(),
            seed: scenario.seed,
            segments: n,
            transitions: env.graph().edge_count(),
            coverage: (n - unmapped.len()) as f64 / n as f64,
            unmapped,
            fleet_cost_h: Objective::FleetHours.cost(&times) / 3600.0,
            makespan_h: Objective::Makespan.cost(&times) / 3600.0,
            objective: scenario.fleet.objective.name().into(),
            gini: marvin_core::env::gini(&times),
            warmup_s: scenario.traffic.warmup_s,
            agents,
            starts: placed.starts.iter().map(|&v| keys[v].clone()).collect(),
            passes: placed.draw.passes.clone(),
            incidents: placed
                .moved
                .iter()
                .map(|m| Incident {
                    edges: Vec::new(),
                    action: String::new(),
                    time_s: 0.0,
                    agent: Some(m.agent),
                    kind: "start_moved".into(),
                    detail: format!(
                        "drawn start {} is not in the run's network; starts on {}, the nearest \
                         segment it holds ({:.0} s of free-flow driving away)",
                        m.from, m.to, m.away_s
                    ),
                })
                .collect(),
            ..Summary::default()
        })
    }
}

/// Rewrites `coverage.csv`.
pub fn write_coverage(dir: &Path, pts: &[CoveragePoint]) -> Result<()> {
    let mut csv = String::from("time_s,mapped,coverage,passes\n");
    for p in pts {
        let _ = writeln!(
            csv,
            "{:.1},{},{:.6},{}",
            p.time_s, p.mapped, p.coverage, p.passes
        );
    }
    write_atomic(&dir.join("coverage.csv"), csv.as_bytes())
}

/// Draws coverage over time as a PNG.
pub fn plot_coverage(
    painter: &dyn Painter,
    path: &Path,
    pts: &[CoveragePoint],
    title: &str,
) -> Result<()> {
    let t0 = pts.first().map_or(0.0, |p| p.time_s);
    let curve = pts
        .iter()
        .map(|p| ((p.time_s - t0) / 60.0, 100.0 * p.coverage))
        .collect();
    let chart = Chart {
        y_range: Some((0.0, 100.0)),
        ..Chart::new(
            title,
            "minutes since the fleet started",
            "segments mapped, %",
            vec![Curve::new("coverage", curve).colored(Rgb(30, 90, 200))],
        )
    };
    painter.charts(path, (900, 500), &[&chart])
}

/// A distinct colour per vehicle (the shared palette of every picture).
pub fn vehicle_color(i: usize) -> Rgb {
    map::distinct_color(i, 10)
}

/// What the route map says under its title: how to read order and direction.
pub const ROUTES_MAP_KEY: &str = "shade = order in which each vehicle first drove a street \
                                  (light = first, dark = last); arrows point the way driven; dots \
                                  mark the starts";

/// The map of the routes: the rest of the city in faint grey, the region in light grey, each
/// vehicle's driven segments in its colour. Every segment is drawn a little to the right of its
/// centre line, so the two directions of a street are two lines and two vehicles on the same
/// street in opposite directions are both visible; vehicles on the same street in the same
/// direction are drawn side by side. Order and direction are drawn too, so that
/// a route can be followed on the picture: the colour runs from a light tint of the vehicle's
/// colour at its start to a dark shade at its end (a segment driven more than once is shaded by
/// its first pass), and an arrowhead at the middle of each segment long enough to hold one points the
/// way it was driven.
pub fn routes_map(region: &Region, routes: &[Vec<usize>], title: &str) -> MapSpec {
    let p = &region.projection;
    let proj = |s: &marvin_graph::graph::Segment| -> Vec<[f64; 2]> {
        s.geometry.iter().map(|&q| p.project(q)).collect()
    };
    let drawn: Vec<Vec<[f64; 2]>> = region.segments.iter().map(proj).collect();
    let (lo, hi) =
        marvin_graph::graph::geo::bbox(drawn.iter().flatten()).unwrap_or(([0.0; 2], [1.0; 2]));
    // One pixel of a 1400-pixel-wide map, in metres.
    let px = (hi[0] - lo[0]).max(hi[1] - lo[1]).max(1.0) / 1400.0;
    let right: Vec<Vec<[f64; 2]>> = drawn.iter().map(|l| offset_right(l, 3.0 * px)).collect();
    // The city around the region, within a fifth of its size beyond its edges.
    let pad = [0.2 * (hi[0] - lo[0]), 0.2 * (hi[1] - lo[1])];
    let near = |pts: &[[f64; 2]]| {
        pts.iter()
            .all(|q| (0..2).all(|k| q[k] >= lo[k] - pad[k] && q[k] <= hi[k] + pad[k]))
    };
    let mut lines: Vec<Line> = region
        .outside
        .iter()
        .map(proj)
        .filter(|pts| near(pts))
        .map(|points| Line {
            points,
            color: Rgb(232, 232, 232),
            width: 2,
        })
        .collect();
    lines.extend(right.iter().map(|points| Line {
        points: points.clone(),
        color: Rgb(200, 200, 200),
        width: 3,
    }));
    let mut arrows = Vec::new();
    let mut markers = Vec::new();
    let mut legend = Vec::new();
    for (i, r) in routes.iter().enumerate() {
        // Vehicles in three lanes side by side (3, 6 and 9 pixels right of the centre line), so
        // that two vehicles on one street are two parallel lines, neither hiding the other.
        let lane = 3.0 * (1 + i % 3) as f64 * px;
        let moved: std::collections::HashMap<usize, Vec<[f64; 2]>> = r
            .iter()
            .map(|&v| (v, offset_right(&drawn[v], lane)))
            .collect();
        // A segment driven more than once is shaded by its first pass, and the shades run by
        // the order in which segments were first driven: that order is what the picture can
        // tell (shading by the time of the last pass would paint a route that covers every
        // street three times in its last shade, by the time of the first pass mostly in the
        // first, as most streets are first reached early).
        let mut seen = std::collections::HashSet::new();
        let first: Vec<usize> = r.iter().copied().filter(|&v| seen.insert(v)).collect();
        let last = first.len().saturating_sub(1).max(1) as f64;
        for (k, &v) in first.iter().enumerate() {
            let color = ramp(vehicle_color(i), k as f64 / last);
            lines.push(Line {
                points: moved[&v].clone(),
                color,
                width: 3,
            });
            if let Some(head) = arrowhead(&moved[&v], 7.0 * px) {
                arrows.push(Line {
                    points: head,
                    color: shade(color, 0.8),
                    width: 2,
                });
            }
        }
        if let Some(&s) = r.first() {
            markers.push(Marker {
                at: moved[&s][0],
                color: vehicle_color(i),
                radius: 6,
                label: Some(format!("{i}")),
            });
        }
        legend.push((
            format!(
                "vehicle {i} ({} segment{} entered)",
                r.len(),
                if r.len() == 1 { "" } else { "s" }
            ),
            vehicle_color(i),
        ));
    }
    // Arrowheads above every line, so a later vehicle's segment does not hide the direction.
    lines.extend(arrows);
    MapSpec {
        title: title.to_string(),
        subtitle: format!("{} segments; {ROUTES_MAP_KEY}", region.len()),
        lines,
        markers,
        legend,
        width: 1400,
    }
}

/// A vehicle's colour at fraction `t` of its route: a light tint at 0, the colour itself near
/// the middle, a dark shade at 1.
fn ramp(c: Rgb, t: f64) -> Rgb {
    let t = t.clamp(0.0, 1.0);
    let light = |x: u8| f64::from(x) + 0.6 * (255.0 - f64::from(x));
    // Not darker than half: the darkest shades of two vehicles must still differ in hue.
    let dark = |x: u8| 0.5 * f64::from(x);
    let mix = |x: u8| (light(x) + t * (dark(x) - light(x))).round() as u8;
    Rgb(mix(c.0), mix(c.1), mix(c.2))
}

/// `c` with each channel times `f`.
fn shade(c: Rgb, f: f64) -> Rgb {
    let m = |x: u8| (f64::from(x) * f).round() as u8;
    Rgb(m(c.0), m(c.1), m(c.2))
}

/// An arrowhead `size` metres long at the middle of a polyline, pointing along it: the two
/// barbs and the tip as one polyline; `None` where the polyline is too short to hold one
/// clear of its ends.
fn arrowhead(pts: &[[f64; 2]], size: f64) -> Option<Vec<[f64; 2]>> {
    let seg_len = |w: &[[f64; 2]]| (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]);
    let total: f64 = pts.windows(2).map(seg_len).sum();
    if total < 3.0 * size {
        return None;
    }
    // The tip sits half an arrow beyond the middle, so the head is centred on the segment.
    let mut left = (total + size) / 2.0;
    for w in pts.windows(2) {
        let l = seg_len(w);
        if left <= l && l > 0.0 {
            let d = [(w[1][0] - w[0][0]) / l, (w[1][1] - w[0][1]) / l];
            let tip = [w[0][0] + d[0] * left, w[0][1] + d[1] * left];
            let back = [tip[0] - d[0] * size, tip[1] - d[1] * size];
            let (nx, ny) = (-d[1] * 0.6 * size, d[0] * 0.6 * size);
            return Some(vec![
                [back[0] + nx, back[1] + ny],
                tip,
                [back[0] - nx, back[1] - ny],
            ]);
        }
        left -= l;
    }
    None
}

/// A polyline moved `d` metres to the right of its direction of travel (each vertex along the
/// normal of the polyline around it).
fn offset_right(pts: &[[f64; 2]], d: f64) -> Vec<[f64; 2]> {
    let n = pts.len();
    (0..n)
        .map(|i| {
            let a = pts[i.saturating_sub(1)];
            let b = pts[(i + 1).min(n - 1)];
            let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
            let len = dx.hypot(dy);
            if len < 1e-9 {
                return pts[i];
            }
            [pts[i][0] + d * dy / len, pts[i][1] - d * dx / len]
        })
        .collect()
}

/// Writes the summary JSON alone.
pub fn write_summary(dir: &Path, s: &Summary) -> Result<()> {
    let path = dir.join("summary.json");
    let json = serde_json::to_vec_pretty(s).map_err(|e| Error::Json {
        path: path.clone(),
        source: e,
    })?;
    write_atomic(&path, &json)
}

/// What a SUMO run's fleet drove, segment by segment (`sumo::travel_time`'s table).
pub const TRAVEL_TIMES_FILE: &str = "travel-times.csv";

/// A run's result folder: what [`write_all`] and the SUMO co-simulation write there.
pub const FOLDER: marvin_base::fsutil::FolderKind = marvin_base::fsutil::FolderKind {
    what: "a run result",
    markers: &["summary.json"],
    entries: &[
        "summary.json",
        "routes.csv",
        "routes.geojson",
        "routes.gpx",
        "legs.csv",
        super::plan::PLAN_FILE,
        super::plan::FOLLOW_FILE,
        "coverage.csv",
        "coverage.png",
        "map.png",
        "tripinfo.xml",
        "sumo-summary.xml",
        "sumo-errors.log",
        TRAVEL_TIMES_FILE,
        "sumo",
    ],
};

/// Writes every file of the result folder, the summary last: a folder with a summary holds
/// every other file too, so a write that fails part-way (a full disk) leaves no summary and
/// the previous result stands.
pub fn write_all(
    dir: &Path,
    s: &Summary,
    coverage: &[CoveragePoint],
    region: &Region,
    env: &Env<'_>,
    scenario: &Scenario,
    painter: &dyn Painter,
) -> Result<()> {
    write_coverage(dir, coverage)?;
    let mut csv = String::from("agent,order,time_s,segment\n");
    for a in &s.agents {
        for (k, (seg, t)) in a.route.iter().zip(&a.route_times_s).enumerate() {
            let _ = writeln!(csv, "{},{k},{t:.1},{seg}", a.agent);
        }
    }
    write_atomic(&dir.join("routes.csv"), csv.as_bytes())?;
    super::routes::write(dir, s, region, scenario.fleet.start_time()?)?;
    let title = format!(
        "{} ({} traffic, {}): coverage {:.1}%",
        scenario.name,
        s.traffic,
        s.policy,
        100.0 * s.coverage
    );
    plot_coverage(painter, &dir.join("coverage.png"), coverage, &title)?;
    let mut spec = routes_map(region, env.routes(), &title);
    spec.subtitle = format!(
        "{} segments, fleet {:.2} h, makespan {:.2} h, {} teleports; {ROUTES_MAP_KEY}",
        region.len(),
        s.fleet_cost_h,
        s.makespan_h,
        s.teleports
    );
    painter.map(&spec, &dir.join("map.png"), ImageFormat::Png)?;
    write_summary(dir, s)
}

#[cfg(test)]
mod tests {
    use super::{arrowhead, offset_right, ramp, Rgb};

    /// The ramp runs from light to dark, so the order of a route can be read off its shade.
    #[test]
    fn the_ramp_darkens_along_the_route() {
        let c = Rgb(228, 26, 28);
        let sum = |c: Rgb| u32::from(c.0) + u32::from(c.1) + u32::from(c.2);
        let shades: Vec<u32> = (0..=4).map(|k| sum(ramp(c, f64::from(k) / 4.0))).collect();
        assert!(shades.windows(2).all(|w| w[0] > w[1]), "{shades:?}");
    }

    /// The arrowhead's tip points the way the polyline runs; short polylines get none.
    #[test]
    fn arrowheads_point_along_the_segment() {
        let head = arrowhead(&[[0.0, 0.0], [100.0, 0.0]], 10.0).expect("room for a head");
        assert_eq!(head[1], [55.0, 0.0], "tip");
        assert!(
            head[0][0] < head[1][0] && head[2][0] < head[1][0],
            "{head:?}"
        );
        let back = arrowhead(&[[100.0, 0.0], [0.0, 0.0]], 10.0).expect("room for a head");
        assert!(back[0][0] > back[1][0], "{back:?}");
        assert!(arrowhead(&[[0.0, 0.0], [20.0, 0.0]], 10.0).is_none());
    }

    /// Eastbound is moved south, westbound north: the two directions of a street part.
    #[test]
    fn the_two_directions_of_a_street_part() {
        let east = offset_right(&[[0.0, 0.0], [10.0, 0.0]], 2.0);
        let west = offset_right(&[[10.0, 0.0], [0.0, 0.0]], 2.0);
        assert_eq!(east, vec![[0.0, -2.0], [10.0, -2.0]]);
        assert_eq!(west, vec![[10.0, 2.0], [0.0, 2.0]]);
    }
}
