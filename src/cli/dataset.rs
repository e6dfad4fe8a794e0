//! `marvin dataset generate|stats|show|export`.

use anyhow::{bail, Context};
use clap::{Subcommand, ValueEnum};
use marvin::dataset::{self, show, stats, GenerateParams, Split};
use marvin::viz::{map, ExportFormat};
use std::path::PathBuf;
use std::time::Instant;

/// The `marvin dataset` subcommands.
#[derive(Debug, Subcommand)]
pub enum DatasetCmd {
    /// Draw train/val graphs from the training cities and test graphs from held-out cities.
    Generate {
        /// Folder of *.osm.pbf extracts (one city per file; subfolders are ignored).
        #[arg(long, default_value = "networks")]
        networks: PathBuf,
        /// Output folder (train.bin, val.bin, test.bin, manifest.json).
        #[arg(long)]
        out: PathBuf,
        /// Training graphs (validation graphs are drawn on top of these).
        #[arg(long, default_value_t = 20_000)]
        train_graphs: usize,
        /// Smallest training graph, segments.
        #[arg(long, default_value_t = 10)]
        min_size: usize,
        /// Largest training graph, segments.
        #[arg(long, default_value_t = 25)]
        max_size: usize,
        /// Held-out test cities (file stems), comma separated.
        #[arg(long, value_delimiter = ',', default_value = "baltimore")]
        test_cities: Vec<String>,
        /// Test graphs per bucket.
        #[arg(long, default_value_t = 300)]
        test_graphs: usize,
        /// Upper size bounds of the test buckets, comma separated, ascending.
        #[arg(long, value_delimiter = ',', default_value = "25,50,100")]
        test_buckets: Vec<usize>,
        /// Share of the training cities' graphs used for validation.
        #[arg(long, default_value_t = 0.1)]
        val_fraction: f64,
        /// Master seed; the same seed gives byte-identical files.
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// Print graphs and segments per split and city.
    Stats {
        /// Dataset folder.
        dir: PathBuf,
        /// Print JSON instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Draw one graph on its city's map.
    Show {
        /// Dataset folder.
        dir: PathBuf,
        /// Graph id.
        id: u32,
        /// Output picture (.png or .svg).
        #[arg(short, long)]
        out: PathBuf,
        /// Folder of the extracts (default: the one the dataset was generated from).
        #[arg(long)]
        networks: Option<PathBuf>,
        /// City context drawn around the graph, metres beyond its bounding box.
        #[arg(long, default_value_t = 400.0)]
        margin: f64,
        /// Draw the whole city underneath instead of the surroundings only.
        #[arg(long)]
        whole_city: bool,
        /// Picture width in pixels.
        #[arg(long, default_value_t = 1200)]
        width: u32,
    },
    /// Export a dataset for inspection or for the original implementation.
    Export {
        /// Dataset folder.
        dir: PathBuf,
        /// Output layout.
        #[arg(long, value_enum)]
        format: DatasetExport,
        /// Output: a .json file for `json`, a folder for `marvin-ref`.
        #[arg(long)]
        out: PathBuf,
        /// Only this split (json only): train, val or test.
        #[arg(long)]
        split: Option<Split>,
    },
}

/// Export layouts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum DatasetExport {
    /// One JSON document with the header and every graph.
    Json,
    /// OUT/marvin/data/{train,val,test}_graphs/<n>_<id>.json, as the original PyTorch code loads
    /// (keys defined in `marvin::dataset::reference`), and OUT/marvin/data/marvin-ref.json.
    MarvinRef,
}

/// Runs one `marvin dataset` subcommand.
pub fn run(cmd: DatasetCmd) -> anyhow::Result<()> {
    match cmd {
        DatasetCmd::Generate {
            networks,
            out,
            train_graphs,
            min_size,
            max_size,
            test_cities,
            test_graphs,
            test_buckets,
            val_fraction,
            seed,
        } => {
            let params = GenerateParams {
                networks,
                train_graphs,
                min_size,
                max_size,
                test_cities,
                test_graphs,
                test_buckets,
                val_fraction,
                seed,
            };
            generate(&params, &out)
        }
        DatasetCmd::Stats { dir, json } => {
            let ds = dataset::read(&dir)?;
            let st = stats::compute(&ds);
            if json {
                println!("{}", serde_json::to_string_pretty(&st)?);
            } else {
                print!("{}", stats::table(&st));
            }
            Ok(())
        }
        DatasetCmd::Show {
            dir,
            id,
            out,
            networks,
            margin,
            whole_city,
            width,
        } => show_graph(
            &dir,
            id,
            &out,
            networks,
            (!whole_city).then_some(margin),
            width,
        ),
        DatasetCmd::Export {
            dir,
            format,
            out,
            split,
        } => {
            let ds = dataset::read(&dir)?;
            let n = match format {
                DatasetExport::Json => dataset::format::export_json(&ds, split, &out)?,
                DatasetExport::MarvinRef => {
                    if split.is_some() {
                        bail!("--split applies to --format json only");
                    }
                    dataset::reference::export(&ds, &out)?
                }
            };
            eprintln!("wrote {n} graphs to {}", out.display());
            Ok(())
        }
    }
}

/// `marvin dataset generate`: draws the dataset and writes its folder (checked first).
fn generate(params: &GenerateParams, out: &std::path::Path) -> anyhow::Result<()> {
    marvin::fsutil::check_output(out, &dataset::format::FOLDER, &[params.networks.as_path()])?;
    let t = Instant::now();
    let bar = marvin::progress::bar(
        0,
        "{msg:>16} [{bar:40}] {pos}/{len} graphs ({elapsed}, eta {eta})",
    );
    let ds = dataset::generate(params, &bar)?;
    bar.finish_and_clear();
    for w in &ds.header.warnings {
        eprintln!("warning: {w}");
    }
    let generated = t.elapsed();
    let manifest = dataset::write(out, &ds)?;
    let bytes: usize = manifest.files.iter().map(|(_, f)| f.bytes).sum();
    eprintln!(
        "wrote {}: {} train, {} val, {} test graphs ({:.1} MiB) in {:.1} s ({:.1} s sampling \
         and all-pairs times)",
        out.display(),
        ds.header.counts.train,
        ds.header.counts.val,
        ds.header.counts.test,
        bytes as f64 / (1024.0 * 1024.0),
        t.elapsed().as_secs_f64(),
        generated.as_secs_f64()
    );
    Ok(())
}

/// `marvin dataset show`: one graph drawn on its city's map, `margin` metres around it (the
/// whole city when `None`).
fn show_graph(
    dir: &std::path::Path,
    id: u32,
    out: &std::path::Path,
    networks: Option<PathBuf>,
    margin: Option<f64>,
    width: u32,
) -> anyhow::Result<()> {
    let format = match ExportFormat::from_path(out)? {
        ExportFormat::Png => map::ImageFormat::Png,
        ExportFormat::Svg => map::ImageFormat::Svg,
        ExportFormat::Geojson => bail!("{}: show draws .png or .svg", out.display()),
    };
    if let Some(m) = margin.filter(|m| m.is_nan() || *m < 0.0) {
        bail!("--margin must be at least 0 (got {m})");
    }
    let ds = dataset::read(dir)?;
    let Some(g) = ds.get(id) else {
        bail!(
            "{}: no graph {id} (ids run from 0 to {})",
            dir.display(),
            ds.graphs().count().saturating_sub(1)
        );
    };
    let networks = networks.unwrap_or_else(|| ds.header.params.networks.clone());
    let file = networks.join(format!("{}.osm.pbf", g.city));
    let city =
        dataset::City::load(&file).with_context(|| format!("graph {id} comes from {}", g.city))?;
    let spec = show::graph_map(g, &city.graph, margin, width)?;
    map::render(&spec, out, format)?;
    eprintln!(
        "wrote {} (graph {id}: {}, {} segments)",
        out.display(),
        g.city,
        g.len()
    );
    Ok(())
}
