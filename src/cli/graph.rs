//! `marvin graph info|export`.

use anyhow::Context;
use clap::{Args, Subcommand};
use marvin::graph::{self, road::RoadOptions};
use marvin::viz::{self, map, ExportFormat};
use std::path::PathBuf;

#[derive(Debug, Subcommand)]
pub enum GraphCmd {
    /// Import an extract and print what it holds.
    Info {
        /// OSM extract (.osm.pbf, .osm, .osm.gz).
        file: PathBuf,
        /// Print JSON instead of a table.
        #[arg(long)]
        json: bool,
        #[command(flatten)]
        road: RoadArgs,
    },
    /// Export the segment graph as GeoJSON or as a drawn map.
    Export {
        /// OSM extract (.osm.pbf, .osm, .osm.gz).
        file: PathBuf,
        /// Output format: geojson, svg or png (default: from the output's extension).
        #[arg(long)]
        format: Option<ExportFormat>,
        /// Output file.
        #[arg(short, long)]
        out: PathBuf,
        /// Width of a drawn map in pixels.
        #[arg(long, default_value_t = 1600)]
        width: u32,
        #[command(flatten)]
        road: RoadArgs,
    },
}

/// Road-model switches shared by the graph commands.
#[derive(Debug, Args)]
pub struct RoadArgs {
    /// Also drive highway=service ways.
    #[arg(long)]
    include_service: bool,
    /// Also cut roads where footways, paths and other highway ways meet them (OSMnx-like).
    #[arg(long)]
    split_at_all_highways: bool,
}

impl RoadArgs {
    fn options(&self) -> RoadOptions {
        RoadOptions {
            include_service: self.include_service,
            split_at_all_highways: self.split_at_all_highways,
        }
    }
}

pub fn run(cmd: GraphCmd) -> anyhow::Result<()> {
    match cmd {
        GraphCmd::Info { file, json, road } => info(&file, json, &road),
        GraphCmd::Export {
            file,
            format,
            out,
            width,
            road,
        } => export(&file, format, &out, width, &road),
    }
}

/// `marvin graph info`: the import's counts, as a table or JSON.
fn info(file: &std::path::Path, json: bool, road: &RoadArgs) -> anyhow::Result<()> {
    let t = std::time::Instant::now();
    let g = graph::import(file, road.options())?;
    let elapsed = t.elapsed();
    let s = &g.stats;
    if json {
        println!("{}", serde_json::to_string_pretty(s)?);
        return Ok(());
    }
    println!(
        "{} ({}, imported in {:.0} ms)",
        s.file,
        s.format,
        elapsed.as_secs_f64() * 1e3
    );
    let rows: [(&str, String); 12] = [
        ("nodes", s.nodes.to_string()),
        ("ways", s.ways.to_string()),
        ("drivable ways", s.drivable_ways.to_string()),
        ("junctions", s.junctions.to_string()),
        ("segments", s.segments.to_string()),
        ("transitions", s.transitions.to_string()),
        (
            "largest SCC",
            format!(
                "{} segments, {} transitions, {:.2} km (of {} components)",
                s.scc_segments, s.scc_transitions, s.length_km, s.components
            ),
        ),
        (
            "dropped segments",
            (s.segments - s.scc_segments).to_string(),
        ),
        (
            "missing node refs",
            format!(
                "{} (in {} clipped ways)",
                s.missing_node_refs, s.clipped_ways
            ),
        ),
        (
            "turn restrictions",
            format!("{} applied", s.turn_restrictions_applied),
        ),
        (
            "  skipped",
            if s.turn_restrictions_skipped == 0 {
                "0".into()
            } else {
                let why: Vec<String> = s
                    .turn_restrictions_skipped_by_reason
                    .iter()
                    .map(|(k, v)| format!("{k}: {v}"))
                    .collect();
                format!("{} ({})", s.turn_restrictions_skipped, why.join(", "))
            },
        ),
        (
            "  transitions forbidden",
            s.transitions_forbidden.to_string(),
        ),
    ];
    for (k, v) in rows {
        println!("  {k:<24} {v}");
    }
    println!("  segments by class:");
    for (k, v) in &s.scc_segments_by_class {
        println!("    {k:<22} {v}");
    }
    Ok(())
}

/// `marvin graph export`: GeoJSON of every segment, or a drawn map.
fn export(
    file: &std::path::Path,
    format: Option<ExportFormat>,
    out: &std::path::Path,
    width: u32,
    road: &RoadArgs,
) -> anyhow::Result<()> {
    let format = match format {
        Some(f) => f,
        None => ExportFormat::from_path(out)?,
    };
    let g = graph::import(file, road.options())?;
    match format {
        ExportFormat::Geojson => viz::geojson::write(&g, out)?,
        ExportFormat::Svg => map::render(&map::network_map(&g, width), out, map::ImageFormat::Svg)?,
        ExportFormat::Png => map::render(&map::network_map(&g, width), out, map::ImageFormat::Png)?,
    }
    if out.as_os_str() == "-" {
        return Ok(());
    }
    let size = std::fs::metadata(out)
        .with_context(|| format!("{}: written but cannot be read back", out.display()))?
        .len();
    eprintln!(
        "wrote {} ({} segments in the SCC, {} dropped, {} KiB)",
        out.display(),
        g.stats.scc_segments,
        g.dropped.len(),
        size / 1024
    );
    Ok(())
}
