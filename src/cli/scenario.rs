//! `marvin scenario new`: a scenario file for an operator's own extract, region and fleet.

use clap::{ArgGroup, Args, Subcommand};
use marvin::objective::Objective;
use marvin::scenario::new::{self, Draft};
use marvin::scenario::RegionSpec;
use std::path::PathBuf;

#[derive(Debug, Subcommand)]
pub enum ScenarioCmd {
    /// Write a commented scenario file for an extract, a region and a fleet, checked to run.
    New(NewArgs),
}

#[derive(Debug, Args)]
#[command(group(ArgGroup::new("region").required(true).args(["bbox", "centre", "polygon"])))]
pub struct NewArgs {
    /// OSM extract (.osm.pbf, .osm, .osm.gz).
    extract: PathBuf,
    /// Region: streets inside lon_min,lat_min,lon_max,lat_max (degrees).
    #[arg(long, value_parser = parse_bbox, allow_hyphen_values = true)]
    bbox: Option<[f64; 4]>,
    /// Region: the --segments streets nearest lon,lat.
    #[arg(long, value_parser = parse_point, requires = "segments", allow_hyphen_values = true)]
    centre: Option<[f64; 2]>,
    /// Segments of a --centre region.
    #[arg(long, requires = "centre")]
    segments: Option<usize>,
    /// Region: streets inside a GeoJSON Polygon or MultiPolygon (the outline is copied into
    /// the scenario file).
    #[arg(long)]
    polygon: Option<PathBuf>,
    /// Number of vehicles.
    #[arg(long)]
    fleet: usize,
    /// Where every vehicle starts and returns: lon,lat (snapped to the nearest street of the
    /// region); without it, random distinct starts.
    #[arg(long, value_parser = parse_point, allow_hyphen_values = true)]
    depot: Option<[f64; 2]>,
    /// What the run is judged by: paper, fleet-hours or makespan.
    #[arg(long, default_value = "paper")]
    objective: Objective,
    /// Passes each street needs: only:1 (every street once), uniform:3, ...
    #[arg(long, default_value = "only:1")]
    passes: String,
    /// Scenario name (default: the file's stem).
    #[arg(long)]
    name: Option<String>,
    /// The scenario file to write.
    #[arg(long)]
    out: PathBuf,
    /// Replace an existing file.
    #[arg(long)]
    force: bool,
}

fn numbers<const N: usize>(s: &str, what: &str) -> Result<[f64; N], String> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    if parts.len() != N {
        return Err(format!("expected {what}, got {s:?}"));
    }
    let mut out = [0.0; N];
    for (o, p) in out.iter_mut().zip(&parts) {
        *o = p
            .parse::<f64>()
            .ok()
            .filter(|x| x.is_finite())
            .ok_or_else(|| format!("{p:?} is not a number (expected {what})"))?;
    }
    Ok(out)
}

fn parse_point(s: &str) -> Result<[f64; 2], String> {
    let p = numbers::<2>(s, "lon,lat")?;
    if !(-180.0..=180.0).contains(&p[0]) || !(-90.0..=90.0).contains(&p[1]) {
        return Err(format!("{s:?} is not lon,lat (lon -180..180, lat -90..90)"));
    }
    Ok(p)
}

fn parse_bbox(s: &str) -> Result<[f64; 4], String> {
    let b = numbers::<4>(s, "lon_min,lat_min,lon_max,lat_max")?;
    if !(b[0] < b[2] && b[1] < b[3]) {
        return Err(format!(
            "{s:?} is not lon_min,lat_min,lon_max,lat_max (each minimum below its maximum)"
        ));
    }
    Ok(b)
}

pub fn run(cmd: ScenarioCmd) -> anyhow::Result<()> {
    match cmd {
        ScenarioCmd::New(a) => run_new(a),
    }
}

fn run_new(a: NewArgs) -> anyhow::Result<()> {
    let polygon = match &a.polygon {
        Some(p) => Some(new::read_geojson_polygon(p)?),
        None => None,
    };
    if a.segments == Some(0) {
        anyhow::bail!("--segments must be at least 1");
    }
    let region = RegionSpec {
        bbox: a.bbox,
        segments: a.segments,
        centre: a.centre,
        polygon,
        ..RegionSpec::default()
    };
    let draft = Draft {
        network: a.extract,
        region,
        fleet: a.fleet,
        depot: a.depot,
        objective: a.objective,
        name: a.name,
        passes: a.passes,
    };
    let w = new::write(&draft, &a.out, a.force)?;
    let depot = match &w.depot {
        Some((key, d)) => format!(", every vehicle from segment {key} ({d:.0} m from the depot)"),
        None => ", random starts".into(),
    };
    println!(
        "wrote {}: scenario {}, {} vehicles over {} strongly connected segments{depot}; network {}",
        a.out.display(),
        w.name,
        draft.fleet,
        w.segments,
        w.network.display()
    );
    println!("run it: marvin run {} --traffic macro", a.out.display());
    Ok(())
}
