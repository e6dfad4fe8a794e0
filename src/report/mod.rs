//! `marvin report`: the paper's evaluation suite (docs/design.md §10) on our test city in one
//! command.
//!
//! Each experiment is a [`Section`] written to `OUT/<id>.json` as soon as it is finished; a
//! rerun with the same settings on the same inputs (the dataset's manifest, the weights files
//! and the city's network, by their checksums) loads it instead of running it again, so an
//! interrupted report resumes where it stopped; a section whose inputs changed runs again. `OUT/report.md` and
//! `OUT/report.html` (images inline) are assembled from the sections at the end of every run.
//!
//! Learned methods use the shipped weights (`models/<name>.safetensors`); a method without its
//! file is listed as such in every table, never dropped and never replaced. The ablation and
//! accuracy experiments need variants the project does not ship; with `--train-epochs N` (the
//! default under `--quick`) the report trains the missing ones itself by imitation into
//! `OUT/trained/` and labels them as report-trained.

mod city;
mod experiments;
pub mod html;
pub mod paper;
mod rollout;
pub mod tsp;
mod variants;

use crate::dataset::{Dataset, Split};
use crate::error::{Error, Result};
use crate::fsutil::write_atomic;
use crate::model::{self, Marvin, MarvinPolicy, PolicyOptions};
use crate::objective::Objective;
use crate::policy::{Method, NoNetworks, Policy};
use indicatif::ProgressBar;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Everything `marvin report` is asked for.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReportConfig {
    /// Dataset folder (its test split is the test city).
    pub dataset: PathBuf,
    /// Folder of the shipped weights.
    pub models: PathBuf,
    /// Report folder.
    pub out: PathBuf,
    /// Reduced suite for CI.
    pub quick: bool,
    /// Master seed of every draw.
    pub seed: u64,
    /// Epochs of imitation for variants without weights (0: do not train, report them missing).
    pub train_epochs: usize,
    /// Folder of the city extracts (the whole-city picture).
    pub networks: PathBuf,
    /// City of the whole-city picture (file stem in `networks`).
    pub city: String,
    /// Segments of the whole-city region (`None`: the mode's default).
    pub city_segments: Option<usize>,
    /// Run only these experiments (ids); empty: all.
    pub only: Vec<String>,
    /// The objective of every experiment but the Table 1 variants of the other two objectives
    /// (reports configured before objectives existed were `fleet-hours`).
    #[serde(default = "legacy_objective")]
    pub objective: Objective,
}

fn legacy_objective() -> Objective {
    Objective::FleetHours
}

/// How large each experiment is: the full suite or the CI one.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Sizes {
    /// Episodes per Table 1 setting (`None`: one per test graph of the bucket).
    pub episodes: Option<usize>,
    /// Episodes of the other dataset experiments.
    pub sweep_episodes: usize,
    /// Pass distributions of Table 3.
    pub passes: Vec<String>,
    /// Fleet sizes of the agents sweep.
    pub agents: Vec<usize>,
    /// Value iterations of the K sweep.
    pub iterations: Vec<usize>,
    /// Toy TSP instances.
    pub tsp_instances: usize,
    /// Samples of the sampling variant.
    pub tsp_samples: usize,
    /// Graph sizes of the runtime sweep.
    pub runtime_sizes: Vec<usize>,
    /// Episodes per size of the runtime sweep.
    pub runtime_episodes: usize,
    /// Validation graphs of the accuracy experiment.
    pub accuracy_graphs: usize,
    /// Vehicles of the whole-city picture.
    pub city_vehicles: usize,
    /// Segments of the whole-city region.
    pub city_segments: usize,
}

impl Sizes {
    /// The full suite, or the reduced one for CI.
    pub fn new(quick: bool) -> Self {
        if quick {
            Sizes {
                episodes: Some(3),
                sweep_episodes: 2,
                passes: vec!["uniform:3".into(), "2or4".into(), "exp:2".into()],
                agents: vec![1, 2, 3],
                iterations: vec![1, 5],
                tsp_instances: 2,
                tsp_samples: 16,
                runtime_sizes: vec![10, 20, 40],
                runtime_episodes: 1,
                accuracy_graphs: 3,
                city_vehicles: 5,
                city_segments: 120,
            }
        } else {
            Sizes {
                episodes: None,
                sweep_episodes: 100,
                passes: [
                    "uniform:3",
                    "uniform:5",
                    "uniform:10",
                    "tgauss",
                    "2or4",
                    "only:3",
                    "exp:2",
                ]
                .map(String::from)
                .to_vec(),
                agents: (1..=9).collect(),
                iterations: vec![1, 2, 3, 5, 7, 10],
                tsp_instances: 20,
                tsp_samples: 1280,
                runtime_sizes: vec![25, 50, 100, 200],
                runtime_episodes: 3,
                accuracy_graphs: 50,
                city_vehicles: 20,
                city_segments: 1000,
            }
        }
    }
}

/// The experiments, in report order: (id, title).
pub const EXPERIMENTS: [(&str, &str); 13] = [
    (
        "table1",
        "1. Table 1: methods in the four settings (the paper's protocol)",
    ),
    ("table1-fleet-hours", "1b. Table 1 under fleet-hours"),
    ("table1-makespan", "1c. Table 1 under makespan"),
    ("table3", "2. Table 3: pass distributions"),
    ("agents", "3. Cost against the number of agents"),
    ("iterations", "4. Cost against value iterations K"),
    ("comm", "5. Communication ablation"),
    ("accuracy", "6. Action-prediction accuracy (Table 6)"),
    ("tsp", "7. Toy TSP (Table 5)"),
    ("gini", "8. Load balance (Gini)"),
    ("runtime", "9. Runtime against graph size"),
    ("city", "10. A whole city under MARVIN"),
    (
        "rollout",
        "11. Rollout planning: quality against effort, time per decision",
    ),
];

/// One finished (or deliberately skipped) experiment, as stored in `OUT/<id>.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Section {
    /// Experiment id.
    pub id: String,
    /// Heading.
    pub title: String,
    /// What produced it (settings, weights available); a mismatch means run again.
    pub fingerprint: String,
    /// `None` if it ran; otherwise why it did not.
    pub not_run: Option<String>,
    /// Body in Markdown (images referenced by file name in `OUT`).
    pub markdown: String,
    /// Image files in `OUT`.
    pub images: Vec<String>,
    /// The numbers behind the body.
    pub data: serde_json::Value,
    /// Wall-clock seconds it took.
    pub seconds: f64,
}

/// A learned network available to the report, with where it came from.
#[derive(Debug, Clone)]
pub struct Net {
    /// The network.
    pub model: Marvin,
    /// Weights file.
    pub path: PathBuf,
    /// True if the report trained it (`--train-epochs`), false for shipped weights.
    pub report_trained: bool,
    /// The objective it was trained for.
    pub trained: Objective,
}

/// The learned methods of the report: what was loaded, and what is missing.
#[derive(Debug, Clone, Default)]
pub struct Pool {
    /// Loaded networks by method name.
    pub nets: BTreeMap<String, Net>,
    /// Methods without weights, with the file that was looked for.
    pub missing: BTreeMap<String, PathBuf>,
}

impl Pool {
    /// Loads `name` from `path` if the file exists, else records it as missing.
    pub fn add(&mut self, name: &str, path: &Path, report_trained: bool) -> Result<()> {
        if path.exists() {
            let (model, meta) = model::load(path)?;
            model::learned::check_variant(name, &model, path)?;
            self.nets.insert(
                name.to_string(),
                Net {
                    model,
                    path: path.to_path_buf(),
                    report_trained,
                    trained: model::learned::trained_objective(&meta),
                },
            );
            self.missing.remove(name);
        } else if !self.nets.contains_key(name) {
            self.missing.insert(name.to_string(), path.to_path_buf());
        }
        Ok(())
    }

    /// The policy of a method (baseline or loaded network) for one episode.
    pub fn policy(
        &self,
        method: &Method,
        seed: u64,
        iterations: Option<usize>,
    ) -> Result<Box<dyn Policy>> {
        let name = method.to_string();
        match self.nets.get(&name) {
            Some(n) => Ok(Box::new(MarvinPolicy::new(
                n.model.clone(),
                PolicyOptions {
                    name: name.to_string(),
                    iterations,
                    seed,
                    ..PolicyOptions::default()
                },
            ))),
            None => method.build(seed, &NoNetworks),
        }
    }

    /// Why a method has no row, if it has none: "no weights file (models/x.safetensors)".
    pub fn why_missing(&self, name: &str) -> Option<String> {
        self.missing
            .get(name)
            .map(|p| format!("no weights file ({})", p.display()))
    }

    /// The best MARVIN network there is: RL, IL, then the report-trained one.
    pub fn best_marvin(&self) -> Option<(&str, &Net)> {
        ["marvin-rl", "marvin-il", "trained-marvin"]
            .into_iter()
            .find_map(|n| self.nets.get_key_value(n).map(|(k, v)| (k.as_str(), v)))
    }

    /// A short description of a network's origin for table captions.
    pub fn origin(&self, name: &str) -> String {
        match self.nets.get(name) {
            Some(n) if n.report_trained => {
                format!(
                    "**report-trained** ({}, trained for {})",
                    n.path.display(),
                    n.trained
                )
            }
            Some(n) => format!(
                "shipped weights ({}, trained for {})",
                n.path.display(),
                n.trained
            ),
            None => self.why_missing(name).unwrap_or_else(|| "baseline".into()),
        }
    }
}

/// Shared state of one report run.
pub struct Ctx<'a> {
    /// The configuration.
    pub cfg: &'a ReportConfig,
    /// Experiment sizes.
    pub sizes: Sizes,
    /// The dataset.
    pub ds: &'a Dataset,
    /// Test cities of the dataset.
    pub test_cities: String,
    /// Learned methods.
    pub pool: Pool,
    /// The Table 1 networks of each objective ([`table1_pool`]), loaded once.
    pub table1_pools: BTreeMap<Objective, Pool>,
}

impl Ctx<'_> {
    /// The line every table starts with: city, episodes, seed, mode.
    pub fn caption(&self, episodes: &str) -> String {
        format!(
            "Test city: **{}** · episodes: {} · seed {} · {} suite",
            self.test_cities,
            episodes,
            self.cfg.seed,
            if self.cfg.quick { "quick (CI)" } else { "full" }
        )
    }

    /// A progress bar for one experiment.
    pub fn bar(&self, what: &str) -> crate::progress::Bar {
        let bar = crate::progress::bar(0, "{prefix:>12} {bar:30} {pos}/{len} {msg} ({elapsed})");
        bar.set_prefix(what.to_string());
        bar
    }
}

/// What a finished run did, for the CLI to print.
#[derive(Debug, Clone)]
pub struct Outcome {
    /// Experiments run this time.
    pub ran: Vec<String>,
    /// Experiments loaded from an earlier run.
    pub resumed: Vec<String>,
    /// Experiments run again because what they read changed since they ran: (id, what).
    pub rerun: Vec<(String, String)>,
    /// Path of report.md.
    pub markdown: PathBuf,
    /// Path of report.html.
    pub html: PathBuf,
    /// Seconds in total.
    pub seconds: f64,
}

/// The learned methods of Table 1 and their shipped files.
pub const TABLE1_LEARNED: [&str; 4] = ["gvin", "gat", "marvin-il", "marvin-rl"];

fn json_err(path: &Path, e: serde_json::Error) -> Error {
    Error::Json {
        path: path.to_path_buf(),
        source: e,
    }
}

/// A report folder: the report, one JSON per experiment, its charts and the networks it trained.
pub const FOLDER: crate::fsutil::FolderKind = crate::fsutil::FolderKind {
    what: "a report",
    markers: &["report.md", "*.json"],
    entries: &["report.md", "report.html", "*.json", "*.png", "trained"],
};

/// Runs (or resumes) the report and writes `report.md`, `report.html` and one JSON per
/// experiment into `cfg.out`.
pub fn run(cfg: &ReportConfig, overall: &ProgressBar) -> Result<Outcome> {
    let start = Instant::now();
    check_only(cfg)?;
    let ds = open(cfg)?;
    let ctx = context(cfg, &ds, overall)?;
    let mut tally = Tally::default();
    let sections = run_sections(&ctx, overall, &mut tally)?;
    let (markdown, html) = write_report(&ctx, &sections, start.elapsed().as_secs_f64())?;
    Ok(Outcome {
        ran: tally.ran,
        resumed: tally.resumed,
        rerun: tally.rerun,
        markdown,
        html,
        seconds: start.elapsed().as_secs_f64(),
    })
}

/// Rejects an unknown `--only` id before anything is read or written.
fn check_only(cfg: &ReportConfig) -> Result<()> {
    for id in &cfg.only {
        if !EXPERIMENTS.iter().any(|(e, _)| e == id) {
            return Err(Error::Invalid(format!(
                "unknown experiment {id:?}; known: {}",
                EXPERIMENTS.map(|e| e.0).join(", ")
            )));
        }
    }
    Ok(())
}

/// Makes sure the output folder may be written (it is a report folder, or new, and not one
/// of the inputs), creates it, and reads the dataset, which must have test graphs.
fn open(cfg: &ReportConfig) -> Result<Dataset> {
    crate::fsutil::check_output(
        &cfg.out,
        &FOLDER,
        &[cfg.dataset.as_path(), cfg.models.as_path()],
    )?;
    std::fs::create_dir_all(&cfg.out).map_err(|e| Error::io(&cfg.out, e))?;
    let ds = crate::dataset::read(&cfg.dataset)?;
    if ds.split(Split::Test).is_empty() {
        return Err(Error::Invalid(format!(
            "the dataset {} has no test graphs",
            cfg.dataset.display()
        )));
    }
    Ok(ds)
}

/// What every experiment reads: sizes, test cities, the Table 1 networks of each objective
/// and the pool of learned methods (the variants prepared, trained if not shipped).
fn context<'a>(cfg: &'a ReportConfig, ds: &'a Dataset, overall: &ProgressBar) -> Result<Ctx<'a>> {
    let mut sizes = Sizes::new(cfg.quick);
    if let Some(s) = cfg.city_segments {
        sizes.city_segments = s;
    }
    let mut cities: Vec<String> = ds
        .split(Split::Test)
        .iter()
        .map(|g| g.city.clone())
        .collect();
    cities.sort();
    cities.dedup();
    let mut table1_pools = BTreeMap::new();
    for o in Objective::ALL {
        table1_pools.insert(o, table1_pool(cfg, o)?);
    }
    let mut pool = table1_pools[&cfg.objective].clone();
    // Variants for the ablation and accuracy experiments: shipped, else report-trained.
    variants::prepare(cfg, &mut pool, overall)?;
    Ok(Ctx {
        cfg,
        sizes,
        ds,
        test_cities: cities.join(", "),
        pool,
        table1_pools,
    })
}

/// Which experiments ran, resumed or ran again, for the [`Outcome`].
#[derive(Default)]
struct Tally {
    ran: Vec<String>,
    resumed: Vec<String>,
    rerun: Vec<(String, String)>,
}

/// Every experiment in order, each run, resumed or marked not selected; an experiment sees
/// the sections before it.
fn run_sections(ctx: &Ctx<'_>, overall: &ProgressBar, tally: &mut Tally) -> Result<Vec<Section>> {
    let mut sections: Vec<Section> = Vec::new();
    overall.set_length(EXPERIMENTS.len() as u64);
    for (id, title) in EXPERIMENTS {
        overall.set_message(title.to_string());
        let section = run_section(ctx, id, title, &sections, overall, tally)?;
        sections.push(section);
        overall.inc(1);
    }
    overall.finish_and_clear();
    Ok(sections)
}

/// One experiment: its stored JSON is reused while its fingerprint holds; otherwise, if
/// selected, it runs (saying what changed, if it had run before) and its JSON is written
/// at once, so that an interrupted report resumes from there.
fn run_section(
    ctx: &Ctx<'_>,
    id: &str,
    title: &str,
    done: &[Section],
    overall: &ProgressBar,
    tally: &mut Tally,
) -> Result<Section> {
    let cfg = ctx.cfg;
    let path = cfg.out.join(format!("{id}.json"));
    let fingerprint = fingerprint(ctx, id)?;
    let stored: Option<Section> = std::fs::read(&path)
        .ok()
        .and_then(|b| serde_json::from_slice(&b).ok());
    let selected = cfg.only.is_empty() || cfg.only.iter().any(|o| o == id);
    if let Some(s) = stored
        .as_ref()
        .filter(|s| selected && s.fingerprint != fingerprint)
    {
        let what = changed(&s.fingerprint, &fingerprint);
        overall.suspend(|| eprintln!("{id}: {what} changed since it ran; running it again"));
        tally.rerun.push((id.to_string(), what));
    }
    Ok(match stored {
        Some(s) if s.fingerprint == fingerprint => {
            tally.resumed.push(id.to_string());
            s
        }
        _ if !selected => Section {
            id: id.into(),
            title: title.into(),
            fingerprint: String::new(),
            not_run: Some("not selected (--only)".into()),
            markdown: String::new(),
            images: Vec::new(),
            data: serde_json::Value::Null,
            seconds: 0.0,
        },
        _ => {
            let t = Instant::now();
            let mut s = experiments::run_one(ctx, id, done)?;
            s.id = id.into();
            s.title = title.into();
            s.fingerprint = fingerprint;
            s.seconds = t.elapsed().as_secs_f64();
            let bytes = serde_json::to_vec_pretty(&s).map_err(|e| json_err(&path, e))?;
            write_atomic(&path, &bytes)?;
            tally.ran.push(id.to_string());
            s
        }
    })
}

/// Writes `report.md` and its HTML page; returns their paths.
fn write_report(ctx: &Ctx<'_>, sections: &[Section], seconds: f64) -> Result<(PathBuf, PathBuf)> {
    let cfg = ctx.cfg;
    let md = assemble(ctx, sections, seconds);
    let md_path = cfg.out.join("report.md");
    write_atomic(&md_path, md.as_bytes())?;
    let html_path = cfg.out.join("report.html");
    let html = html::html_page("marvin evaluation report", &md, &cfg.out);
    write_atomic(&html_path, html.as_bytes())?;
    Ok((md_path, html_path))
}

/// The Table 1 networks for an objective: `models/<objective>/<name>.safetensors` where it
/// exists, else the fleet-hours files ([`model::learned::weights_for`]).
fn table1_pool(cfg: &ReportConfig, objective: Objective) -> Result<Pool> {
    let mut pool = Pool::default();
    for name in TABLE1_LEARNED {
        let path = model::learned::weights_for(&cfg.models, name, objective);
        pool.add(name, &path, false)?;
    }
    Ok(pool)
}

/// What decides whether a stored section is still valid: the settings that matter and what
/// it read, by content: the dataset's manifest (which holds its files' CRC-32s), the weights
/// files it could see (a weights file appearing later reruns the tables it feeds) and, for the
/// whole-city picture, the city's network.
fn fingerprint(ctx: &Ctx<'_>, id: &str) -> Result<String> {
    // The Table 1 variants read their own objective's weights.
    let own = experiments::table1_objective(id).map(|o| &ctx.table1_pools[&o]);
    let mut nets = Vec::new();
    for (k, n) in &own.unwrap_or(&ctx.pool).nets {
        nets.push(format!(
            "{k}@{}:{}",
            n.path.display(),
            crate::fsutil::file_checksum(&n.path)?
        ));
    }
    let city = if id == "city" {
        let network = city::network_file(ctx.cfg);
        let sum = if network.is_file() {
            crate::fsutil::file_checksum(&network)?
        } else {
            "missing".into()
        };
        format!("{}:{}:{sum}", ctx.cfg.city, ctx.sizes.city_segments)
    } else {
        String::new()
    };
    let manifest = ctx.cfg.dataset.join(crate::dataset::format::MANIFEST);
    Ok(serde_json::json!({
        "version": 3,
        "id": id,
        "objective": ctx.cfg.objective,
        "dataset": ctx.cfg.dataset,
        "dataset_manifest": crate::fsutil::file_checksum(&manifest)?,
        "quick": ctx.cfg.quick,
        "seed": ctx.cfg.seed,
        "sizes": ctx.sizes,
        "nets": nets,
        "city": city,
    })
    .to_string())
}

/// Which parts of two fingerprints differ ("dataset_manifest, nets"), for the line that says
/// why a section runs again.
fn changed(was: &str, now: &str) -> String {
    let parse = |s: &str| -> BTreeMap<String, serde_json::Value> {
        serde_json::from_str(s).unwrap_or_default()
    };
    let (was, now) = (parse(was), parse(now));
    let keys: Vec<&str> = now
        .keys()
        .chain(was.keys())
        .filter(|k| was.get(*k) != now.get(*k))
        .map(String::as_str)
        .collect::<std::collections::BTreeSet<_>>()
        .into_iter()
        .collect();
    if keys.is_empty() {
        "its settings".into()
    } else {
        keys.join(", ")
    }
}

fn assemble(ctx: &Ctx<'_>, sections: &[Section], seconds: f64) -> String {
    let mut md = String::from("# marvin evaluation report\n\n");
    md.push_str(&format!(
        "Dataset `{}` · test city **{}** · seed {} · {} suite · this run took {:.0} s \
         (resumed experiments count with the time they took when they ran).\n\n",
        ctx.cfg.dataset.display(),
        ctx.test_cities,
        ctx.cfg.seed,
        if ctx.cfg.quick {
            "quick (CI: few episodes, small sizes, report-trained tiny networks)"
        } else {
            "full"
        },
        seconds
    ));
    md.push_str(&format!(
        "Columns marked **{}** are the numbers printed in the ICML 2020 paper, measured on the \
         authors' cities, data and hardware: for orientation only, not comparable one to one.\n\n",
        paper::LABEL
    ));
    md.push_str("Learned methods:\n\n");
    for name in TABLE1_LEARNED {
        md.push_str(&format!("- `{name}`: {}\n", ctx.pool.origin(name)));
    }
    md.push('\n');
    for s in sections {
        md.push_str(&format!("## {}\n\n", s.title));
        if let Some(why) = &s.not_run {
            md.push_str(&format!("**Not run:** {why}\n\n"));
        }
        md.push_str(&s.markdown);
        if !s.markdown.ends_with('\n') {
            md.push('\n');
        }
        if s.not_run.is_none() {
            md.push_str(&format!("\n*({:.1} s)*\n\n", s.seconds));
        }
    }
    md
}
