//! New scenario files from an extract and a region (`marvin scenario new`): the region is cut
//! and checked the way `marvin run` cuts it, and the file says what each key means, so that an
//! operator goes from their own extract to a run without writing TOML by hand.

use super::{valid_name, Place, Polygon, Region, RegionSpec, Scenario, Start};
use marvin_base::error::{Error, Result};
use marvin_core::objective::Objective;
use marvin_graph::graph::{self, road::RoadOptions};
use std::fmt::Write as _;
use std::path::{Component, Path, PathBuf};

/// What the new scenario holds.
#[derive(Debug, Clone)]
pub struct Draft {
    /// The OSM extract, as given (relative to the current folder or absolute).
    pub network: PathBuf,
    /// The region: `bbox`, `polygon`, or `centre` with `segments`.
    pub region: RegionSpec,
    /// Number of vehicles.
    pub fleet: usize,
    /// Where every vehicle starts, `[lon, lat]`; random distinct starts without one.
    pub depot: Option<[f64; 2]>,
    /// What the run is judged by.
    pub objective: Objective,
    /// The scenario's name (default: the file's stem).
    pub name: Option<String>,
    /// The pass distribution.
    pub passes: String,
}

/// What was written.
#[derive(Debug, Clone)]
pub struct Written {
    /// The scenario's name.
    pub name: String,
    /// Segments of the region.
    pub segments: usize,
    /// The depot's segment key and its distance from the depot point, metres.
    pub depot: Option<(String, f64)>,
    /// The network path as the file gives it.
    pub network: PathBuf,
}

/// Writes a scenario file for `draft` at `out` after checking that it runs: the region is
/// drivable (at least two segments that reach each other) and the depot lies on it. An
/// existing file is replaced only with `force`.
pub fn write(draft: &Draft, out: &Path, force: bool) -> Result<Written> {
    // The file holds coordinates to OSM's 7 decimals: check the region the file will give.
    let draft = &Draft {
        region: rounded(&draft.region),
        depot: draft.depot.map(round_point),
        ..draft.clone()
    };
    if out.is_dir() {
        return Err(Error::Invalid(format!(
            "--out {} is a folder; name the scenario file (e.g. {}/city.toml)",
            out.display(),
            out.display()
        )));
    }
    if out.exists() && !force {
        return Err(Error::Invalid(format!(
            "{} exists; --force replaces it",
            out.display()
        )));
    }
    let name = match &draft.name {
        Some(n) => n.clone(),
        None => out
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default(),
    };
    if !valid_name(&name) {
        return Err(Error::Invalid(format!(
            "the scenario name {name:?} must be 1 to 100 letters, digits, '.', '_' or '-', not \
             starting with '.' (it names the result folder runs/<name>): give --name"
        )));
    }
    draft
        .passes
        .parse::<marvin_core::env::passes::PassDist>()
        .map_err(|e| Error::Invalid(format!("--passes: {e}")))?;
    let g = graph::import(&draft.network, RoadOptions::default())?;
    if let Some(m) = draft
        .region
        .bbox
        .and_then(|b| super::bbox_miss(&g, b, &draft.network))
    {
        return Err(Error::Invalid(format!("--bbox: {m}")));
    }
    let region = Region::from_spec(&g, &draft.region, &draft.network)?;
    if region.len() < 2 {
        return Err(Error::NoRoads {
            path: draft.network.clone(),
            detail: format!(
                "the region's largest strongly connected part is {} segment, which no vehicle \
                 can drive in a loop: widen the region",
                region.len()
            ),
        });
    }
    if draft.fleet == 0 || draft.fleet > super::MAX_FLEET || draft.fleet > region.len() {
        return Err(Error::Invalid(format!(
            "--fleet {}: a fleet needs 1 to {} vehicles here (the region holds {} segments)",
            draft.fleet,
            super::MAX_FLEET.min(region.len()),
            region.len()
        )));
    }
    let depot = match draft.depot {
        Some(p) => {
            let st = Start::from(Place::Point(p));
            let i = region
                .starts(std::slice::from_ref(&st), 1, 0)
                .map_err(|e| Error::Invalid(format!("--depot {},{}: {e}", p[0], p[1])))?[0];
            Some((region.segments[i].key(), region.nearest(p).0))
        }
        None => None,
    };
    let network = network_entry(&draft.network, out)?;
    let text = render(draft, &name, &network, &region, depot.as_ref())?;
    // The file must read back as the scenario it describes: a slip here would only show when
    // the operator runs it.
    let back = Scenario::parse(&text, out)?;
    if back.region != draft.region || back.fleet.size != draft.fleet {
        return Err(Error::Invalid(format!(
            "internal: the scenario written for {} does not read back as itself",
            out.display()
        )));
    }
    marvin_base::fsutil::write_atomic(out, text.as_bytes())?;
    Ok(Written {
        name,
        segments: region.len(),
        depot,
        network,
    })
}

/// The network path the file gives: relative to the scenario file's folder, so that the pair
/// moves together and runs from any folder; absolute where no relative path exists (another
/// drive) or a folder on the way cannot be resolved.
fn network_entry(network: &Path, out: &Path) -> Result<PathBuf> {
    let target = std::fs::canonicalize(network).map_err(|e| Error::io(network, e))?;
    let folder = out
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    std::fs::create_dir_all(folder).map_err(|e| Error::io(folder, e))?;
    let Ok(base) = std::fs::canonicalize(folder) else {
        return Ok(target);
    };
    Ok(relative(&base, &target).unwrap_or(target))
}

/// `target` relative to the folder `base` (both canonical), or `None` where they share no
/// folder but the root: files in unrelated trees do not move together, and an absolute path
/// survives moving the scenario alone.
fn relative(base: &Path, target: &Path) -> Option<PathBuf> {
    let b: Vec<Component<'_>> = base.components().collect();
    let t: Vec<Component<'_>> = target.components().collect();
    let common = b.iter().zip(&t).take_while(|(x, y)| x == y).count();
    let root = usize::from(matches!(b.first(), Some(Component::RootDir)))
        + usize::from(matches!(b.first(), Some(Component::Prefix(_))));
    if common <= root {
        return None;
    }
    let mut rel = PathBuf::new();
    for _ in common..b.len() {
        rel.push("..");
    }
    for c in &t[common..] {
        rel.push(c.as_os_str());
    }
    Some(rel)
}

/// A TOML string.
fn quoted(s: &str) -> String {
    toml::Value::String(s.to_string()).to_string()
}

/// A `[lon, lat]` point as TOML, with the 7 decimals OSM stores (about 1 cm).
fn point(p: [f64; 2]) -> String {
    format!("[{}, {}]", round7(p[0]), round7(p[1]))
}

fn round7(x: f64) -> f64 {
    (x * 1e7).round() / 1e7
}

fn round_point(p: [f64; 2]) -> [f64; 2] {
    [round7(p[0]), round7(p[1])]
}

/// The region spec with every coordinate as the file writes it.
fn rounded(spec: &RegionSpec) -> RegionSpec {
    let ring = |r: &[[f64; 2]]| r.iter().map(|&p| round_point(p)).collect::<Vec<_>>();
    RegionSpec {
        bbox: spec.bbox.map(|b| b.map(round7)),
        centre: spec.centre.map(round_point),
        polygon: spec.polygon.as_ref().map(|p| match p {
            Polygon::Ring(r) => Polygon::Ring(ring(r)),
            Polygon::Rings(rs) => Polygon::Rings(rs.iter().map(|r| ring(r)).collect()),
        }),
        ..spec.clone()
    }
}

/// The polygon as a TOML array, a few points to a line.
fn polygon_value(poly: &Polygon) -> String {
    let ring = |r: &[[f64; 2]], indent: &str| {
        let pts: Vec<String> = r.iter().map(|&p| point(p)).collect();
        let lines: Vec<String> = pts.chunks(4).map(|c| c.join(", ")).collect();
        format!(
            "[\n{indent}  {},\n{indent}]",
            lines.join(&format!(",\n{indent}  "))
        )
    };
    match poly {
        Polygon::Ring(r) => ring(r, ""),
        Polygon::Rings(rs) => {
            let inner: Vec<String> = rs.iter().map(|r| format!("  {}", ring(r, "  "))).collect();
            format!("[\n{},\n]", inner.join(",\n"))
        }
    }
}

/// The scenario file's text: the top-level keys, then one phase per table. Every key comes
/// with a comment saying what it means, so the file reads without the docs.
fn render(
    draft: &Draft,
    name: &str,
    network: &Path,
    region: &Region,
    depot: Option<&(String, f64)>,
) -> Result<String> {
    let net = network.to_str().ok_or_else(|| {
        Error::Invalid(format!(
            "{}: the network's path is not UTF-8, which a scenario file cannot hold",
            network.display()
        ))
    })?;
    let n = region.len();
    let mut t = String::new();
    render_top(&mut t, draft, name, net, n);
    render_region(&mut t, &draft.region, n);
    render_fleet(&mut t, draft, depot);
    render_traffic(&mut t);
    render_policy_and_output(&mut t, name);
    Ok(t)
}

// The phases below write to a String, which cannot fail: their `writeln!` results are ignored.

/// The header comment and the top-level keys: name, network, seed, passes.
fn render_top(w: &mut String, draft: &Draft, name: &str, net: &str, n: usize) {
    let _ = writeln!(
        w,
        "# Scenario {name}, written by `marvin scenario new`: a fleet of {} mapping vehicles\n# \
         over {n} street segments.",
        draft.fleet
    );
    let _ = writeln!(
        w,
        "# Run it from any folder: marvin run FILE --traffic macro (or --traffic sumo)."
    );
    let _ = writeln!(
        w,
        "# Every key, its unit and default: docs/scenarios.md in the marvin repository.\n"
    );
    let _ = writeln!(
        w,
        "# Name in reports, and the default result folder runs/<name> (in the folder marvin \
         runs in)."
    );
    let _ = writeln!(w, "name = {}", quoted(name));
    let _ = writeln!(
        w,
        "# The OpenStreetMap extract, relative to this file's folder."
    );
    let _ = writeln!(w, "network = {}", quoted(net));
    let _ = writeln!(
        w,
        "# Master seed: draws each street's hidden pass count (and anything not seeded below)."
    );
    let _ = writeln!(w, "seed = 1");
    let _ = writeln!(
        w,
        "# Passes a street needs before it counts as mapped, unknown to the fleet until driven: \
         \"only:1\"\n# is every street once; \"uniform:3\" draws 1 to 3 for each street."
    );
    let _ = writeln!(w, "passes = {}\n", quoted(&draft.passes));
}

/// The `[region]` table: the one way `draft` gave the region (bbox, polygon, centre with
/// segments, or none for the whole extract), with the region's segment count `n`.
fn render_region(w: &mut String, r: &RegionSpec, n: usize) {
    let _ = writeln!(w, "[region]");
    if let Some(b) = r.bbox {
        let _ = writeln!(
            w,
            "# Streets whose whole geometry lies in [lon_min, lat_min, lon_max, lat_max], \
             degrees; the\n# region is their largest strongly connected part: {n} segments."
        );
        let _ = writeln!(
            w,
            "bbox = [{}, {}, {}, {}]",
            round7(b[0]),
            round7(b[1]),
            round7(b[2]),
            round7(b[3])
        );
    } else if let Some(p) = &r.polygon {
        let _ = writeln!(
            w,
            "# Streets whose whole geometry lies inside this outline of [lon, lat] points \
             (several rings:\n# inside an odd number of them); the region is their largest \
             strongly connected part: {n} segments."
        );
        let _ = writeln!(w, "polygon = {}", polygon_value(p));
    } else if let (Some(c), Some(k)) = (r.centre, r.segments) {
        let _ = writeln!(
            w,
            "# The segments nearest the centre [lon, lat]: the largest strongly connected part \
             of the\n# nearest ones, taking in more until it holds `segments` ({n} segments)."
        );
        let _ = writeln!(w, "centre = {}", point(c));
        let _ = writeln!(w, "segments = {k}");
    } else {
        let _ = writeln!(
            w,
            "# The whole extract's largest strongly connected part: {n} segments."
        );
    }
    let _ = writeln!(w);
}

/// The `[fleet]` table: size, the depot (with the segment it snapped to) or a note on random
/// starts, and the objective.
fn render_fleet(w: &mut String, draft: &Draft, depot: Option<&(String, f64)>) {
    let _ = writeln!(w, "[fleet]");
    let _ = writeln!(w, "# Number of vehicles.");
    let _ = writeln!(w, "size = {}", draft.fleet);
    match (draft.depot, depot) {
        (Some(p), Some((key, d))) => {
            let _ = writeln!(
                w,
                "# Where every vehicle starts and returns, [lon, lat]: the nearest street of the \
                 region,\n# segment {key} ({d:.0} m away). `starts = [...]` instead gives each \
                 vehicle its own\n# start (a segment key or a [lon, lat] point)."
            );
            let _ = writeln!(w, "depot = {}", point(p));
        }
        _ => {
            let _ = writeln!(
                w,
                "# No depot: each vehicle starts on its own random segment (seeded by fleet.seed). \
                 Give\n# `depot = [lon, lat]` or `starts = [...]` (one key or point per vehicle) \
                 for a real fleet."
            );
        }
    }
    let _ = writeln!(
        w,
        "# What the run is judged by:\n#   \"paper\": {};\n#   \"fleet-hours\": {};\n#   \
         \"makespan\": {}.",
        Objective::Paper.describe(),
        Objective::FleetHours.describe(),
        Objective::Makespan.describe()
    );
    let _ = writeln!(w, "objective = {}\n", quoted(draft.objective.name()));
}

/// The `[traffic]` table, with the defaults `marvin run` uses.
fn render_traffic(w: &mut String) {
    let _ = writeln!(w, "[traffic]");
    let _ = writeln!(
        w,
        "# \"macro\": the built-in macroscopic congestion model; \"sumo\": SUMO co-simulation \
         (`marvin\n# sumo setup`); \"none\": free flow. `marvin run --traffic` overrides it."
    );
    let _ = writeln!(w, "model = \"macro\"");
    let _ = writeln!(
        w,
        "# Background traffic: \"none\", \"light\", \"medium\", \"heavy\" (scaled to the \
         region's\n# lane-kilometres), or vehicles per hour over the region."
    );
    let _ = writeln!(w, "demand = \"medium\"");
    let _ = writeln!(w, "# Seed of the background trips and of SUMO.");
    let _ = writeln!(w, "seed = 1");
    let _ = writeln!(
        w,
        "# Seconds of background traffic before the fleet leaves (SUMO)."
    );
    let _ = writeln!(w, "warmup_s = 300");
    let _ = writeln!(w, "# SUMO's step, seconds.");
    let _ = writeln!(w, "step_s = 1.0");
    let _ = writeln!(
        w,
        "# Simulated seconds after which the run stops, whatever is left unmapped."
    );
    let _ = writeln!(w, "max_time_s = 21600\n");
}

/// The `[policy]` table and the `[output]` table (its `dir` left commented out).
fn render_policy_and_output(w: &mut String, name: &str) {
    let _ = writeln!(w, "[policy]");
    let _ = writeln!(
        w,
        "# How each vehicle picks its next street: \"greedy\" (the nearest unmapped street), \
         \"replan\"\n# (re-plans the fleet's tours as streets turn out mapped), or a learned \
         method such as\n# \"marvin-rl\" (its weights in models/ of the folder marvin runs in)."
    );
    let _ = writeln!(w, "name = \"greedy\"\n");

    let _ = writeln!(w, "[output]");
    let _ = writeln!(
        w,
        "# Result folder, relative to the folder marvin runs in (default runs/<name>); marvin \
         replaces\n# only a folder it wrote itself."
    );
    let _ = writeln!(w, "# dir = {}", quoted(&format!("runs/{name}")));
}

/// The outline in a GeoJSON file: a Polygon or MultiPolygon geometry, a Feature holding one,
/// or a FeatureCollection of them (all their rings together).
pub fn read_geojson_polygon(path: &Path) -> Result<Polygon> {
    let text = marvin_base::fsutil::read_input_text(path)?;
    let doc: serde_json::Value = serde_json::from_str(&text).map_err(|e| {
        Error::Invalid(format!("{}:{}: not GeoJSON: {e}", path.display(), e.line()))
    })?;
    let mut rings = Vec::new();
    collect_rings(&doc, &mut rings)
        .map_err(|m| Error::Invalid(format!("{}: {m}", path.display())))?;
    if rings.is_empty() {
        return Err(Error::Invalid(format!(
            "{}: holds no Polygon or MultiPolygon",
            path.display()
        )));
    }
    let poly = if rings.len() == 1 {
        Polygon::Ring(rings.remove(0))
    } else {
        Polygon::Rings(rings)
    };
    poly.check()
        .map_err(|m| Error::Invalid(format!("{}: {m}", path.display())))?;
    Ok(poly)
}

fn collect_rings(
    v: &serde_json::Value,
    out: &mut Vec<Vec<[f64; 2]>>,
) -> std::result::Result<(), String> {
    let kind = v.get("type").and_then(|t| t.as_str()).unwrap_or("");
    let ring = |r: &serde_json::Value| -> std::result::Result<Vec<[f64; 2]>, String> {
        r.as_array()
            .ok_or("a ring is not an array of positions")?
            .iter()
            .map(|p| match p.as_array().map(|a| a.as_slice()) {
                Some([lon, lat, ..]) => match (lon.as_f64(), lat.as_f64()) {
                    (Some(lon), Some(lat)) => Ok([lon, lat]),
                    _ => Err(format!("position {p} is not [lon, lat]")),
                },
                _ => Err(format!("position {p} is not [lon, lat]")),
            })
            .collect()
    };
    let coords = || {
        v.get("coordinates")
            .and_then(|c| c.as_array())
            .ok_or("a geometry without coordinates")
    };
    match kind {
        "Polygon" => {
            for r in coords()? {
                out.push(ring(r)?);
            }
        }
        "MultiPolygon" => {
            for p in coords()? {
                for r in p
                    .as_array()
                    .ok_or("a MultiPolygon part is not an array of rings")?
                {
                    out.push(ring(r)?);
                }
            }
        }
        "Feature" => {
            if let Some(g) = v.get("geometry") {
                collect_rings(g, out)?;
            }
        }
        "FeatureCollection" => {
            for f in v
                .get("features")
                .and_then(|f| f.as_array())
                .into_iter()
                .flatten()
            {
                collect_rings(f, out)?;
            }
        }
        "GeometryCollection" => {
            for g in v
                .get("geometries")
                .and_then(|f| f.as_array())
                .into_iter()
                .flatten()
            {
                collect_rings(g, out)?;
            }
        }
        // Points and lines enclose nothing: a collection may hold them beside the outline.
        _ => {}
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn relative_paths_climb_to_the_common_folder() {
        let r = relative(Path::new("/a/b/c"), Path::new("/a/x/net.pbf"));
        assert_eq!(r, Some(PathBuf::from("../../x/net.pbf")));
        let r = relative(Path::new("/a"), Path::new("/a/net.pbf"));
        assert_eq!(r, Some(PathBuf::from("net.pbf")));
        // Only the root in common: unrelated trees, the absolute path.
        assert_eq!(
            relative(Path::new("/tmp/x"), Path::new("/work/net.pbf")),
            None
        );
    }

    #[test]
    fn geojson_polygons_and_multipolygons_give_their_rings() {
        let dir = tempfile::tempdir().expect("tempdir");
        let p = dir.path().join("a.geojson");
        let sq = "[[0,0],[1,0],[1,1],[0,1],[0,0]]";
        let text = format!(
            r#"{{"type":"FeatureCollection","features":[{{"type":"Feature","properties":{{}},"geometry":{{"type":"MultiPolygon","coordinates":[[{sq}],[{sq}]]}}}}]}}"#
        );
        std::fs::write(&p, text).expect("write");
        let poly = read_geojson_polygon(&p).expect("reads");
        assert_eq!(poly.rings().len(), 2);
        std::fs::write(&p, r#"{"type":"Point","coordinates":[0,0]}"#).expect("write");
        let e = read_geojson_polygon(&p)
            .expect_err("no polygon")
            .to_string();
        assert!(e.contains("no Polygon"), "{e}");
    }
}
