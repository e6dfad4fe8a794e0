//! `marvin bench`: the speed targets, measured on this machine (release build).

use anyhow::{bail, Context};
use clap::Subcommand;
use marvin::graph::{self, road::RoadOptions};
use marvin::policy::Method;
use std::path::PathBuf;
use std::time::Instant;

#[derive(Debug, Subcommand)]
pub enum BenchCmd {
    /// Import every extract in a folder (PBF and XML) to its SCC graph; median of N runs.
    Import {
        /// Folder of extracts (searched one level deep, so `networks/xml/` is included).
        #[arg(long, default_value = "networks")]
        networks: PathBuf,
        /// Runs per file.
        #[arg(long, default_value_t = 5)]
        repeat: usize,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// Tour solver: default-budget runs against the best of long runs, on regions of a city.
    Solver {
        /// City extract the regions are drawn from.
        #[arg(long, default_value = "networks/monaco.osm.pbf")]
        network: PathBuf,
        /// Instances per (segments, vehicles) cell.
        #[arg(long, default_value_t = 5)]
        instances: usize,
        /// Seed of the instance draws.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Reference runs use this many times the default iteration budget.
        #[arg(long, default_value_t = 20)]
        reference_factor: usize,
        /// Reference runs (seeds) per instance.
        #[arg(long, default_value_t = 3)]
        reference_seeds: usize,
        /// The objective the instances are solved under: fleet-hours, paper or makespan.
        #[arg(long, default_value = "fleet-hours")]
        objective: marvin::objective::Objective,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// MARVIN network: inference ms per decision by graph size, and training graphs per second.
    Model(super::train::BenchModelArgs),
    /// Scenarios × policies × traffic models × seeds, each a `marvin run` of its own (in
    /// parallel processes); writes results.{md,csv,json,png} into --out.
    Scenarios(ScenariosArgs),
}

/// Every OSM extract in a folder and its direct subfolders, sorted.
pub fn extracts(dir: &std::path::Path) -> anyhow::Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    let mut dirs = vec![(dir.to_path_buf(), 0)];
    while let Some((d, depth)) = dirs.pop() {
        for e in std::fs::read_dir(&d).with_context(|| format!("{}: cannot list", d.display()))? {
            let p = e?.path();
            let name = p
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default();
            if p.is_dir() && depth == 0 {
                dirs.push((p, 1));
            } else if name.ends_with(".osm.pbf")
                || name.ends_with(".osm")
                || name.ends_with(".osm.gz")
            {
                out.push(p);
            }
        }
    }
    out.sort();
    Ok(out)
}

pub fn run(cmd: BenchCmd) -> anyhow::Result<()> {
    match cmd {
        BenchCmd::Model(a) => super::train::bench_model(a),
        BenchCmd::Scenarios(a) => scenarios(a),
        BenchCmd::Solver {
            network,
            instances,
            seed,
            reference_factor,
            reference_seeds,
            objective,
            json,
        } => bench_solver(
            marvin::solver::QualityOptions {
                network,
                instances,
                seed,
                reference_factor,
                reference_seeds,
                objective,
                ..Default::default()
            },
            json,
        ),
        BenchCmd::Import {
            networks,
            repeat,
            json,
        } => {
            if repeat == 0 {
                bail!("--repeat must be at least 1");
            }
            if cfg!(debug_assertions) {
                eprintln!("warning: this is a debug build; run `cargo run --release -- bench ...` for real numbers");
            }
            let files = extracts(&networks)?;
            if files.is_empty() {
                bail!("{}: no .osm.pbf, .osm or .osm.gz files", networks.display());
            }
            let bar =
                marvin::progress::bar((files.len() * repeat) as u64, "{bar:40} {pos}/{len} {msg}");
            let mut rows = Vec::new();
            for f in &files {
                bar.set_message(f.display().to_string());
                let bytes = std::fs::metadata(f)?.len();
                let mut times = Vec::with_capacity(repeat);
                let mut scc = 0;
                for _ in 0..repeat {
                    let t = Instant::now();
                    let g = graph::import(f, RoadOptions::default())?;
                    times.push(t.elapsed().as_secs_f64() * 1e3);
                    scc = g.stats.scc_segments;
                    bar.inc(1);
                }
                times.sort_by(f64::total_cmp);
                rows.push(serde_json::json!({
                    "file": f.display().to_string(),
                    "bytes": bytes,
                    "scc_segments": scc,
                    "median_ms": times[times.len() / 2],
                    "min_ms": times[0],
                    "max_ms": times[times.len() - 1],
                }));
            }
            bar.finish_and_clear();
            let threads = rayon::current_num_threads();
            if json {
                println!(
                    "{}",
                    serde_json::to_string_pretty(
                        &serde_json::json!({"threads": threads, "repeat": repeat, "results": rows})
                    )?
                );
            } else {
                println!("import to SCC graph, median of {repeat} runs, {threads} threads");
                println!(
                    "{:<44} {:>9} {:>8} {:>10} {:>10}",
                    "file", "bytes", "scc", "median ms", "max ms"
                );
                for r in &rows {
                    println!(
                        "{:<44} {:>9} {:>8} {:>10.1} {:>10.1}",
                        r["file"].as_str().unwrap_or(""),
                        r["bytes"].as_u64().unwrap_or(0),
                        r["scc_segments"].as_u64().unwrap_or(0),
                        r["median_ms"].as_f64().unwrap_or(0.0),
                        r["max_ms"].as_f64().unwrap_or(0.0)
                    );
                }
            }
            Ok(())
        }
    }
}

/// `marvin bench solver`: the quality report of [`marvin::solver::quality_report`].
fn bench_solver(opts: marvin::solver::QualityOptions, json: bool) -> anyhow::Result<()> {
    if cfg!(debug_assertions) {
        eprintln!("warning: this is a debug build; run `cargo run --release -- bench ...` for real numbers");
    }
    let cells = opts.sizes.len() * opts.fleets.len() * opts.instances;
    let bar = marvin::progress::bar(cells as u64, "{bar:40} {pos}/{len} instances");
    let report = marvin::solver::quality_report(&opts, Some(&bar))?;
    bar.finish_and_clear();
    if json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(());
    }
    println!(
        "tour solver on {} (seed {}, objective {}): default options vs best of {} runs at {}x the budget",
        report.network, report.seed, report.objective, report.reference_seeds, report.reference_factor
    );
    println!(
        "{:>8} {:>8} {:>5} {:>7} {:>9} {:>9} {:>9} {:>9} {:>8} {:>10}",
        "segments",
        "vehicles",
        "inst",
        "sites",
        "mean ms",
        "max ms",
        "mean gap",
        "max gap",
        "matched",
        "ref ms"
    );
    for r in &report.rows {
        println!(
            "{:>8} {:>8} {:>5} {:>7.1} {:>9.1} {:>9.1} {:>8.3}% {:>8.3}% {:>7.0}% {:>10.0}",
            r.segments,
            r.vehicles,
            r.instances,
            r.mean_sites,
            r.mean_ms,
            r.max_ms,
            100.0 * r.mean_gap,
            100.0 * r.max_gap,
            100.0 * r.matched,
            r.reference_ms
        );
    }
    Ok(())
}

#[derive(Debug, clap::Args)]
pub struct ScenariosArgs {
    /// Scenario files.
    #[arg(long, num_args = 1.., default_value = "scenarios/*.toml")]
    scenarios: Vec<String>,
    /// Policies (as `marvin run --policy`).
    #[arg(long, value_delimiter = ',', default_value = "greedy,replan,marvin-rl")]
    policies: Vec<Method>,
    /// Traffic models: sumo, macro or both.
    #[arg(long, default_value = "both")]
    traffic: String,
    /// Seeds; each overrides the scenario's seed (starts, pass counts, background traffic).
    #[arg(long, value_delimiter = ',', default_value = "1,2,3")]
    seeds: Vec<u64>,
    /// The objective every run is judged by, in place of each scenario's `[fleet] objective`:
    /// paper, fleet-hours or makespan.
    #[arg(long)]
    objective: Option<marvin::objective::Objective>,
    /// What every SUMO run expects of the segments its fleet has not driven, in place of
    /// each scenario's `traffic.expect`: free-flow or learned (docs/design.md §12).
    #[arg(long)]
    expect: Option<marvin::scenario::Expect>,
    /// Runs at once (separate processes).
    #[arg(long, default_value_t = 2)]
    jobs: usize,
    /// Output folder: cells/<scenario>/<policy>-<traffic>-s<seed>/ and results.*; cells that
    /// already finished there are not run again.
    #[arg(long, default_value = "runs/bench-scenarios")]
    out: PathBuf,
}

/// `marvin bench scenarios`.
fn scenarios(a: ScenariosArgs) -> anyhow::Result<()> {
    super::check_jobs(a.jobs)?;
    use marvin::scenario::bench::{table, Grid};
    use marvin::scenario::Backend;
    let traffic = match a.traffic.as_str() {
        "both" => vec![Backend::MACRO, Backend::Sumo],
        t => vec![t.parse::<Backend>()?],
    };
    let grid = Grid {
        scenarios: expand(&a.scenarios)?,
        policies: a.policies,
        traffic,
        seeds: a.seeds,
        objective: a.objective,
        expect: a.expect,
    };
    let inputs: Vec<&std::path::Path> = grid.scenarios.iter().map(|p| p.as_path()).collect();
    marvin::fsutil::check_output(&a.out, &marvin::scenario::bench::FOLDER, &inputs)?;
    let cells = grid.cells(&a.out)?;
    let exe = std::env::current_exe().context("finding the marvin binary")?;
    for c in &cells {
        if let Some(why) = c.changed_inputs() {
            eprintln!("{}: {why}; running it again", c.dir.display());
        }
    }
    let todo: Vec<usize> = (0..cells.len())
        .filter(|&i| cells[i].finished().is_none())
        .collect();
    marvin::progress::note(format!(
        "{} cells, {} already finished in {}; running {} with {} at a time",
        cells.len(),
        cells.len() - todo.len(),
        a.out.display(),
        todo.len(),
        a.jobs
    ));
    let bar = marvin::progress::bar(
        todo.len() as u64,
        "{bar:40} {pos}/{len} cells {elapsed} (eta {eta}) {msg}",
    );
    let commands = todo
        .iter()
        .map(|&i| {
            let mut c = std::process::Command::new(&exe);
            c.args(cells[i].args());
            c
        })
        .collect();
    let mut failed = Vec::new();
    marvin::process::pool(commands, a.jobs, |k, out| {
        let cell = &cells[todo[k]];
        bar.inc(1);
        bar.set_message(format!(
            "{} {} {}",
            cell.scenario, cell.policy, cell.traffic
        ));
        let why = match out {
            // An unfinished run (time limit) is a result of the grid, not a failure.
            Ok(o) if marvin::process::run_wrote_result(o.status) => None,
            Ok(o) => Some(format!(
                "{}: {}",
                o.status,
                marvin::process::stderr_tail(&o, 3)
            )),
            Err(e) => Some(format!("cannot start: {e}")),
        };
        if let Some(why) = why {
            bar.suspend(|| eprintln!("{}: {why}", cell.dir.display()));
            failed.push((cell.dir.clone(), why));
        }
    });
    bar.finish_and_clear();
    let t = table(cells, failed);
    t.write(&a.out, &marvin::viz::Plotters)?;
    print!("{}", t.markdown());
    marvin::progress::note(format!("results in {}", a.out.join("results.md").display()));
    if !t.failed.is_empty() {
        bail!("{} cell(s) failed (listed in results.md)", t.failed.len());
    }
    Ok(())
}

/// Expands `*` patterns in file names (one level, in the pattern's folder), so that the
/// default works without a shell.
fn expand(patterns: &[String]) -> anyhow::Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for p in patterns {
        let path = PathBuf::from(p);
        let name = path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let Some((pre, post)) = name.split_once('*') else {
            out.push(path);
            continue;
        };
        let dir = path
            .parent()
            .filter(|d| !d.as_os_str().is_empty())
            .unwrap_or(std::path::Path::new("."));
        let mut found: Vec<PathBuf> = std::fs::read_dir(dir)
            .with_context(|| format!("{}: cannot list", dir.display()))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|f| {
                f.file_name()
                    .map(|n| n.to_string_lossy().into_owned())
                    .is_some_and(|n| {
                        n.starts_with(pre) && n.ends_with(post) && n.len() >= pre.len() + post.len()
                    })
            })
            .collect();
        found.sort();
        if found.is_empty() {
            bail!("{p}: no file matches");
        }
        out.extend(found);
    }
    Ok(out)
}
