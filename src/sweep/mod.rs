//! `marvin sweep`: a grid of `marvin eval`, `marvin run` or `marvin train` commands from one
//! sweep file, each cell a process of its own with its own folder, run on this machine
//! (`--engine local`, a process pool) or as Ray tasks on a cluster (`--engine ray`, the driver
//! `scripts/ray_sweep.py`).
//!
//! A sweep file names the kind, the options every cell shares (`[fixed]`), the axes whose
//! product is the grid (`[axes]`, lists), the metric to rank by and the resources a cell needs:
//!
//! ```toml
//! kind = "eval"
//! metric = "mean_cost_h"
//! [resources]
//! num_cpus = 1
//! retries = 2
//! [fixed]
//! dataset = "data/default"
//! episodes = 100
//! [axes]
//! seed = [1, 2, 3]
//! methods = ["greedy", "replan"]
//! ```
//!
//! [`SweepFile::load`] checks the whole grid before anything runs: the metric must be one a cell
//! of the kind records ([`metrics_of`]), no axis may list a value twice and no option may be
//! set in two places (two cells with one folder, or rows labelled with values they did not run
//! with), and errors name the file, the key and its line.
//!
//! Whatever the engine, a cell is one `marvin sweep-cell DIR/cells/<id>` process ([`run_cell`]):
//! it runs the cell's command as its child (logs in the cell folder), reads the metrics the
//! command wrote, and writes `done.json` last, atomically — the cell's complete marker. A cell
//! with that marker is never run again, so nothing a finished cell wrote is overwritten; a cell
//! whose process dies (killed, node lost) has none, and is retried (a training cell from its
//! last checkpoint) or, once the retries are spent, recorded in `failed.json` with the tail of
//! its stderr. The id is a stable hash of the
//! cell's kind and options, so the same cell has the same folder in every sweep that holds it.
//! `done.json` also records checksums of the files the cell read ([`cell_inputs`]: a dataset's
//! manifest, a scenario, its network and weights): a resumed sweep runs a finished cell again
//! when they changed. One runner at a time works in a cell's folder (a [`FolderLock`] on it);
//! another waits for it instead of failing.

pub mod engine;

use crate::error::{Error, Result};
use crate::fsutil::{file_checksum, write_atomic, FolderLock};
use crate::viz::chart::{Chart, Curve, Draw};
use serde::{Deserialize, Serialize};
use serde_json::Value;
use std::collections::{BTreeMap, BTreeSet};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// What the cells run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Kind {
    /// `marvin eval`: one row per method of the cell.
    Eval,
    /// `marvin run SCENARIO`: the scenario is the option `scenario`.
    Run,
    /// `marvin train`: the cell's best validation point.
    Train,
}

impl Kind {
    /// The sub-command a cell of this kind runs.
    pub fn name(self) -> &'static str {
        match self {
            Kind::Eval => "eval",
            Kind::Run => "run",
            Kind::Train => "train",
        }
    }
}

/// What a cell needs of a node.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Resources {
    /// CPUs a cell occupies (Ray's `num_cpus`).
    #[serde(default = "one")]
    pub num_cpus: f64,
    /// GPUs a cell occupies (Ray's `num_gpus`).
    #[serde(default)]
    pub num_gpus: f64,
    /// Times a failed cell is run again before it is recorded as failed.
    #[serde(default = "two")]
    pub retries: u32,
}

fn one() -> f64 {
    1.0
}
fn two() -> u32 {
    2
}

impl Default for Resources {
    fn default() -> Self {
        Resources {
            num_cpus: 1.0,
            num_gpus: 0.0,
            retries: 2,
        }
    }
}

/// An early-stopping scheduler for training sweeps on the Ray engine (`[scheduler]`): Ray
/// Tune's asynchronous successive halving (ASHA). Each training cell reports its validation
/// points as they are written; at every rung (`grace_period` × `reduction_factor`^k epochs) a
/// trial continues only if its metric is within the best 1 / `reduction_factor` of the trials
/// that reached that rung, and is stopped otherwise.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scheduler {
    /// The scheduler: only `"asha"`.
    pub kind: SchedulerKind,
    /// Epochs every trial runs before it may be stopped.
    pub grace_period: u32,
    /// The fraction of trials that go on at each rung is 1 / this.
    #[serde(default = "three")]
    pub reduction_factor: f64,
    /// The last epoch a trial may reach (default: the largest `epochs` of `[fixed]` or `[axes]`).
    #[serde(default)]
    pub max_t: Option<u32>,
}

fn three() -> f64 {
    3.0
}

/// The schedulers [`Scheduler`] knows.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SchedulerKind {
    /// Asynchronous successive halving (Li et al., 2020), `ray.tune.schedulers.ASHAScheduler`.
    Asha,
}

/// The validation columns of a training run's `metrics.csv`: what a training sweep's scheduler
/// can rank trials by while they run.
pub const VALIDATION_METRICS: [&str; 2] = ["val_cost_h", "val_gap"];

/// A parsed sweep file.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SweepFile {
    /// What every cell runs.
    pub kind: Kind,
    /// The metric results are ranked by (a key of the cell's metrics).
    pub metric: String,
    /// Rank the largest metric first (default: the smallest, as for costs).
    #[serde(default)]
    pub maximize: bool,
    /// What a cell needs.
    #[serde(default)]
    pub resources: Resources,
    /// Options of every cell (`key = value` becomes `--key value`; `true` a bare flag; a list is
    /// joined with commas).
    #[serde(default)]
    pub fixed: BTreeMap<String, toml::Value>,
    /// Options that vary: the grid is the product of these lists. A value may be a table of
    /// options that go together (`setting = [{ max_size = 25, agents = 2 }, ...]`).
    #[serde(default)]
    pub axes: BTreeMap<String, Vec<toml::Value>>,
    /// Early stopping of training cells (Ray engine only).
    #[serde(default)]
    pub scheduler: Option<Scheduler>,
    /// The file it was read from, and its text: errors found later name the key's line.
    #[serde(skip)]
    source: (PathBuf, String),
}

/// The stored description of one cell (`cell.json` in its folder).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Cell {
    /// Stable hash of the kind and the options.
    pub id: String,
    /// What it runs.
    pub kind: Kind,
    /// Its options, fixed and varied, as text.
    pub options: BTreeMap<String, String>,
    /// The values of the sweep's axes for this cell (the columns of the results).
    pub axes: BTreeMap<String, String>,
    /// Folder the paths of the options are relative to (the sweep file's working directory).
    pub cwd: PathBuf,
}

fn text(v: &toml::Value) -> String {
    match v {
        toml::Value::String(s) => s.clone(),
        toml::Value::Array(a) => a.iter().map(text).collect::<Vec<_>>().join(","),
        toml::Value::Table(t) => t
            .iter()
            .map(|(k, v)| format!("{k}={}", text(v)))
            .collect::<Vec<_>>()
            .join(" "),
        other => other.to_string(),
    }
}

/// The options one axis value sets: itself under the axis's name, or, for a table (settings
/// that go together, such as `{ max_size = 100, agents = 5 }`), each of its entries.
fn options_of(axis: &str, v: &toml::Value) -> Vec<(String, String)> {
    match v {
        toml::Value::Table(t) => t.iter().map(|(k, v)| (k.clone(), text(v))).collect(),
        _ => vec![(axis.to_string(), text(v))],
    }
}

impl SweepFile {
    /// Reads a sweep file and checks the whole grid before anything runs; errors name the
    /// file, the key and its line.
    pub fn load(path: &Path) -> Result<SweepFile> {
        let text = crate::fsutil::read_input_text(path)?;
        let bad =
            |key: &str, message: String| crate::scenario::key_error(&text, path, key, message);
        let mut s: SweepFile = crate::scenario::parse_toml(&text, path)?;
        s.check_axes(&bad)?;
        s.check_metric(&bad)?;
        s.check_size_and_resources(&bad)?;
        s.check_scheduler(&bad)?;
        s.check_cells_differ(&bad)?;
        s.source = (path.to_path_buf(), text);
        Ok(s)
    }

    /// Every axis has values, each value once, and every option has one place in the file:
    /// a table value sets several options, none of which may be set anywhere else, or the rows
    /// would be labelled with values the cell did not run with. The sweep's own options
    /// (`out`, `json`, `quiet`) are set nowhere.
    fn check_axes(&self, bad: &dyn Fn(&str, String) -> Error) -> Result<()> {
        for (k, v) in &self.axes {
            if v.is_empty() {
                return Err(bad(
                    &format!("axes.{k}"),
                    "an axis needs at least one value".into(),
                ));
            }
            if self.fixed.contains_key(k) {
                return Err(bad(&format!("axes.{k}"), "is also in [fixed]".into()));
            }
        }
        let mut set_by: BTreeMap<&str, String> = BTreeMap::new();
        for k in self.fixed.keys() {
            set_by.insert(k, format!("fixed.{k}"));
        }
        for k in self.axes.keys() {
            set_by.insert(k, format!("axes.{k}"));
        }
        for (k, values) in &self.axes {
            let mut seen = BTreeSet::new();
            for v in values {
                let t = self::text(v);
                if !seen.insert(t.clone()) {
                    return Err(bad(
                        &format!("axes.{k}"),
                        format!("lists {t:?} twice; each value is one cell, and two cells cannot share one folder"),
                    ));
                }
            }
            let mut mine = BTreeSet::new();
            for v in values.iter().filter_map(toml::Value::as_table) {
                for key in v.keys() {
                    if !mine.insert(key.as_str()) {
                        continue;
                    }
                    if let Some(other) = set_by
                        .get(key.as_str())
                        .filter(|o| **o != format!("axes.{k}"))
                    {
                        return Err(bad(
                            &format!("axes.{k}"),
                            format!(
                                "sets the option `{key}`, which {other} sets too; give each option \
                                 one place in the file"
                            ),
                        ));
                    }
                    set_by.insert(key.as_str(), format!("axes.{k}"));
                }
            }
        }
        for (k, from) in &set_by {
            if ["out", "json", "quiet"].contains(k) {
                return Err(bad(
                    from,
                    format!("`{k}` is set by the sweep itself (each cell's own folder)"),
                ));
            }
        }
        Ok(())
    }

    /// The metric is one that cells of the sweep's kind record, and a `run` sweep names its
    /// scenario.
    fn check_metric(&self, bad: &dyn Fn(&str, String) -> Error) -> Result<()> {
        let metrics = metrics_of(self.kind);
        if !metrics.contains(&self.metric) {
            return Err(bad(
                "metric",
                format!(
                    "{:?} is not a metric that `marvin {}` cells record; one of: {}",
                    self.metric,
                    self.kind.name(),
                    metrics.join(", ")
                ),
            ));
        }
        if self.kind == Kind::Run
            && !self.fixed.contains_key("scenario")
            && !self.axes.contains_key("scenario")
        {
            return Err(bad(
                "kind",
                "a `run` sweep needs the option `scenario`".into(),
            ));
        }
        Ok(())
    }

    /// At most [`MAX_CELLS`] cells, and resources a scheduler can give.
    fn check_size_and_resources(&self, bad: &dyn Fn(&str, String) -> Error) -> Result<()> {
        let cells: usize = self.axes.values().map(Vec::len).product();
        if cells > MAX_CELLS {
            return Err(bad("axes", format!("{cells} cells; at most {MAX_CELLS}")));
        }
        if !(self.resources.num_cpus > 0.0 && self.resources.num_gpus >= 0.0) {
            return Err(bad(
                "resources",
                "num_cpus must be positive, num_gpus not negative".into(),
            ));
        }
        Ok(())
    }

    /// Early stopping only for training sweeps ranked by a validation column, with rungs that
    /// fit in the run.
    fn check_scheduler(&self, bad: &dyn Fn(&str, String) -> Error) -> Result<()> {
        let Some(sc) = &self.scheduler else {
            return Ok(());
        };
        if self.kind != Kind::Train {
            return Err(bad(
                "scheduler",
                "early stopping needs validation points: only `train` sweeps take a scheduler"
                    .into(),
            ));
        }
        if !VALIDATION_METRICS.contains(&self.metric.as_str()) {
            return Err(bad(
                "metric",
                format!(
                    "a scheduler ranks trials while they run, by a validation column of \
                     metrics.csv: one of {}",
                    VALIDATION_METRICS.join(", ")
                ),
            ));
        }
        if sc.grace_period == 0 || sc.reduction_factor.is_nan() || sc.reduction_factor <= 1.0 {
            return Err(bad(
                "scheduler",
                "grace_period must be at least 1 and reduction_factor above 1".into(),
            ));
        }
        let Some(max_t) = self.max_t() else {
            return Err(bad(
                "scheduler",
                "needs max_t, or the option `epochs` in [fixed] or [axes]".into(),
            ));
        };
        if max_t < sc.grace_period {
            return Err(bad(
                "scheduler",
                format!(
                    "max_t ({max_t}) is below grace_period ({})",
                    sc.grace_period
                ),
            ));
        }
        Ok(())
    }

    /// No two cells run with the same options: they would share one folder.
    fn check_cells_differ(&self, bad: &dyn Fn(&str, String) -> Error) -> Result<()> {
        let mut ids = BTreeSet::new();
        for c in self.cells(Path::new(".")) {
            if !ids.insert(c.id.clone()) {
                return Err(bad(
                    "axes",
                    format!(
                        "two cells run with the same options ({}); they would share one folder",
                        c.axes
                            .iter()
                            .map(|(k, v)| format!("{k}={v}"))
                            .collect::<Vec<_>>()
                            .join(" ")
                    ),
                ));
            }
        }
        Ok(())
    }

    /// An error about the option `option` of the cells, naming the sweep file and the line of
    /// the key that sets it (`fixed.x`, `axes.x`, or the axis whose tables set it).
    pub fn option_error(&self, option: &str, message: String) -> Error {
        let key = if self.fixed.contains_key(option) {
            format!("fixed.{option}")
        } else if self.axes.contains_key(option) {
            format!("axes.{option}")
        } else if let Some((axis, _)) = self.axes.iter().find(|(_, vs)| {
            vs.iter()
                .any(|v| v.as_table().is_some_and(|t| t.contains_key(option)))
        }) {
            format!("axes.{axis}")
        } else if !self.fixed.is_empty() {
            "fixed".into()
        } else {
            "kind".into()
        };
        let (path, text) = &self.source;
        crate::scenario::key_error(text, path, &key, message)
    }

    /// The scheduler's last epoch: its `max_t`, else the largest `epochs` any cell runs.
    pub fn max_t(&self) -> Option<u32> {
        if let Some(t) = self.scheduler.as_ref().and_then(|s| s.max_t) {
            return Some(t);
        }
        self.fixed
            .get("epochs")
            .into_iter()
            .chain(self.axes.get("epochs").into_iter().flatten())
            .filter_map(toml::Value::as_integer)
            .max()
            .and_then(|e| u32::try_from(e).ok())
    }

    /// Every cell of the grid, in the order of the axes (the last varies fastest).
    pub fn cells(&self, cwd: &Path) -> Vec<Cell> {
        let axes: Vec<(&String, &Vec<toml::Value>)> = self.axes.iter().collect();
        let total: usize = axes.iter().map(|(_, v)| v.len()).product();
        (0..total)
            .map(|mut k| {
                let mut chosen = BTreeMap::new();
                let mut options: BTreeMap<String, String> = self
                    .fixed
                    .iter()
                    .map(|(k, v)| (k.clone(), text(v)))
                    .collect();
                for (name, values) in axes.iter().rev() {
                    let v = &values[k % values.len()];
                    chosen.insert((*name).clone(), text(v));
                    options.extend(options_of(name, v));
                    k /= values.len();
                }
                Cell {
                    id: cell_id(self.kind, &options),
                    kind: self.kind,
                    options,
                    axes: chosen,
                    cwd: cwd.to_path_buf(),
                }
            })
            .collect()
    }
}

/// Largest grid a sweep file may ask for.
pub const MAX_CELLS: usize = 100_000;

/// A sweep's folder: one folder per cell under `cells/`, the tables, and the Ray driver's plan
/// and Ray Tune's own records (`tune/`).
pub const FOLDER: crate::fsutil::FolderKind = crate::fsutil::FolderKind {
    what: "a sweep",
    markers: &["cells", "results.json"],
    entries: &[
        "cells",
        "plan.json",
        "tune",
        "results.md",
        "results.csv",
        "results.json",
        "results.png",
    ],
};

/// The numbers a cell of this kind records, which a sweep can rank by: the fields of an eval
/// method's row, of a run's `summary.json`, and the columns of a training run's `metrics.csv`.
pub fn metrics_of(kind: Kind) -> Vec<String> {
    let numeric_keys = |v: std::result::Result<Value, serde_json::Error>| -> Vec<String> {
        match v {
            Ok(Value::Object(m)) => m
                .into_iter()
                .filter(|(_, x)| x.is_number())
                .map(|(k, _)| k)
                .collect(),
            _ => Vec::new(),
        }
    };
    match kind {
        Kind::Eval => numeric_keys(serde_json::to_value(crate::eval::MethodRow {
            name: String::new(),
            mean_cost_h: 0.0,
            mean_fleet_hours: 0.0,
            mean_makespan_h: 0.0,
            idle_episodes: 0,
            ci95_h: 0.0,
            gap: Some(0.0),
            runtime_ms: 0.0,
            ms_per_decision: 0.0,
            gini: 0.0,
            gini_max: 0.0,
            episodes: 0,
        })),
        Kind::Run => numeric_keys(serde_json::to_value(
            crate::scenario::result::Summary::default(),
        )),
        Kind::Train => crate::train::CSV_HEADER
            .split(',')
            .map(str::to_string)
            .collect(),
    }
}

/// Checksums of the files a cell's command reads, by what they are: every option naming a
/// dataset folder (its `manifest.json`, which holds its files' CRC-32s) or a file (its
/// bytes), a run cell's scenario with its network and weights, and an eval cell's default
/// weights of its learned methods. Paths are relative to the cell's folder of origin.
pub fn cell_inputs(cell: &Cell) -> Result<BTreeMap<String, String>> {
    let mut inputs = BTreeMap::new();
    let at = |v: &str| cell.cwd.join(v);
    for (k, v) in &cell.options {
        if cell.kind == Kind::Run && k == "scenario" {
            let mut sc = crate::scenario::Scenario::load(&at(v))?;
            let weights = cell.options.get("weights").map(|w| at(w));
            let policy = cell
                .options
                .get("policy")
                .map(|p| p.parse::<crate::policy::Method>())
                .transpose()?;
            sc.override_policy(policy.as_ref(), weights.as_deref())?;
            sc.models = cell.options.get("models").map(|m| at(m));
            for (what, sum) in sc.inputs(&cell.cwd)? {
                inputs.insert(format!("scenario {v}: {what}"), sum);
            }
            continue;
        }
        for part in v.split(',') {
            let p = at(part);
            let manifest = p.join(crate::dataset::format::MANIFEST);
            if manifest.is_file() {
                inputs.insert(format!("{k} {part}"), file_checksum(&manifest)?);
            } else if p.is_file() {
                inputs.insert(format!("{k} {part}"), file_checksum(&p)?);
            }
        }
    }
    if cell.kind == Kind::Eval {
        // The folder the cell's `marvin eval` reads: its --models, else the project's.
        let given = cell.options.get("models").map(|m| at(m));
        let models = crate::project::models(given.as_deref()).path;
        let objective = match cell.options.get("objective") {
            Some(o) => o.parse()?,
            None => crate::objective::Objective::Paper,
        };
        let methods = cell
            .options
            .get("methods")
            .map_or("", String::as_str)
            .split(',');
        // A windowed method or a rollout's prior reads its network's weights file.
        let networks = methods
            .filter_map(|m| m.parse::<crate::policy::Method>().ok()?.network())
            .filter(|n| n.shipped());
        for n in networks {
            let w = crate::model::learned::weights_for(&models, n.name(), objective);
            if w.is_file() {
                inputs.insert(format!("weights of {n}"), file_checksum(&w)?);
            }
        }
    }
    Ok(inputs)
}

/// What changed in a finished cell's inputs since it ran, if anything did (one line).
pub fn changed_inputs(cell: &Cell, done: &Done) -> Option<String> {
    match cell_inputs(cell) {
        Err(e) => Some(format!("its inputs cannot be read ({e})")),
        Ok(now) if now == done.inputs => None,
        Ok(now) => {
            let changed: BTreeSet<&String> = now
                .keys()
                .chain(done.inputs.keys())
                .filter(|k| now.get(*k) != done.inputs.get(*k))
                .collect();
            Some(format!(
                "{} changed since it ran",
                changed
                    .into_iter()
                    .map(String::as_str)
                    .collect::<Vec<_>>()
                    .join("; ")
            ))
        }
    }
}

/// Empties a cell's folder (whatever an earlier run of it left) and writes its description
/// again, so that it runs from the start.
pub fn reset_cell(cell: &Cell, out: &Path) -> Result<PathBuf> {
    let dir = cell.dir(out);
    let _lock = FolderLock::take(&dir)?;
    std::fs::remove_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
    prepare_cell(cell, out)
}

/// The stable id of a cell: FNV-1a of its kind and options, as 16 hex digits.
pub fn cell_id(kind: Kind, options: &BTreeMap<String, String>) -> String {
    let mut key = kind.name().to_string();
    for (k, v) in options {
        let _ = write!(key, "\u{1f}{k}\u{1e}{v}");
    }
    format!("{:016x}", crate::dataset::fnv1a(key.bytes()))
}

impl Cell {
    /// The cell's folder in a sweep's output folder.
    pub fn dir(&self, out: &Path) -> PathBuf {
        out.join("cells").join(&self.id)
    }

    /// The `marvin` arguments of the cell's command, its output going to `dir/out`.
    pub fn command_args(&self, dir: &Path) -> Vec<String> {
        let mut a = vec![self.kind.name().to_string()];
        if self.kind == Kind::Run {
            if let Some(s) = self.options.get("scenario") {
                a.push(s.clone());
            }
        }
        for (k, v) in &self.options {
            if self.kind == Kind::Run && k == "scenario" {
                continue;
            }
            let flag = format!("--{}", k.replace('_', "-"));
            match v.as_str() {
                "true" => a.push(flag),
                "false" => {}
                _ => {
                    a.push(flag);
                    a.push(v.clone());
                }
            }
        }
        let out = dir.join("out");
        match self.kind {
            Kind::Eval => {
                a.push("--json".into());
                a.push(out.join("eval.json").display().to_string());
            }
            Kind::Run => {
                a.push("--out".into());
                a.push(out.display().to_string());
                a.push("--quiet".into());
            }
            Kind::Train => {
                a.push("--out".into());
                a.push(out.display().to_string());
            }
        }
        a
    }
}

/// The complete marker of a cell: what it measured, written last.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Done {
    /// The cell.
    pub cell: Cell,
    /// One row of metrics per result the cell produced (an eval cell: one per method).
    pub rows: Vec<BTreeMap<String, Value>>,
    /// Wall time of the command, s.
    pub wall_s: f64,
    /// Which attempt finished it (1 = the first).
    pub attempt: u32,
    /// Stopped by the sweep's scheduler before its last epoch: its rows are the best validation
    /// point it reached.
    #[serde(default)]
    pub stopped_early: bool,
    /// Checksums of the files the cell read ([`cell_inputs`]), taken as it started: a resumed
    /// sweep runs the cell again when they no longer match.
    #[serde(default)]
    pub inputs: BTreeMap<String, String>,
}

/// A cell given up after its retries.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Failed {
    /// The cell.
    pub cell: Cell,
    /// Attempts made at the cell, by every sweep that ran it: the number of the last one.
    pub attempts: u32,
    /// What the last attempt printed last on stderr.
    pub stderr_tail: String,
}

/// Writes a cell's description into its folder, so that `marvin sweep-cell DIR` needs nothing
/// else; a finished cell is left alone.
pub fn prepare_cell(cell: &Cell, out: &Path) -> Result<PathBuf> {
    let dir = cell.dir(out);
    std::fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
    if !dir.join("done.json").exists() {
        write_json(&dir.join("cell.json"), cell)?;
    }
    Ok(dir)
}

fn write_json<T: Serialize>(path: &Path, v: &T) -> Result<()> {
    let json = serde_json::to_vec_pretty(v).map_err(|e| Error::Json {
        path: path.to_path_buf(),
        source: e,
    })?;
    write_atomic(path, &json)
}

fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    serde_json::from_slice(&bytes).map_err(|e| Error::Json {
        path: path.to_path_buf(),
        source: e,
    })
}

/// The cell's complete marker, if it finished.
pub fn done(dir: &Path) -> Option<Done> {
    read_json(&dir.join("done.json")).ok()
}

/// Exit status of `marvin sweep-cell` when the cell's command refused its command line (clap's
/// usage errors exit with 2): running it again cannot help, so engines do not retry it.
pub const EXIT_USAGE: i32 = 2;

/// Why an attempt of a cell did not finish it.
#[derive(Debug, thiserror::Error)]
pub enum AttemptError {
    /// The command refused its arguments: the same command fails the same way every time.
    #[error("{0}")]
    Usage(String),
    /// Anything else (a crash, a kill, a full disk): another attempt may succeed.
    #[error(transparent)]
    Other(#[from] Error),
}

/// One attempt of a cell (the body of `marvin sweep-cell DIR`): runs its command with `exe` as
/// a child (stdout and stderr into the folder, the child's pid in `attempt.pid` while it runs),
/// reads its metrics and writes `done.json`. A cell already done is not run again. While
/// another process runs the cell (a runner whose sweep was killed, or its command), this waits
/// for it to end, and then returns what it finished, if it did.
pub fn run_cell(exe: &Path, dir: &Path) -> std::result::Result<Done, AttemptError> {
    if let Some(d) = done(dir) {
        return Ok(d);
    }
    let _lock = lock_cell(dir)?;
    if let Some(d) = done(dir) {
        return Ok(d);
    }
    let cell: Cell = read_json(&dir.join("cell.json"))?;
    let inputs = cell_inputs(&cell)?;
    let attempt = next_attempt(dir);
    let log = |name: &str| -> Result<std::fs::File> {
        let p = dir.join(format!("{name}-{attempt}.log"));
        std::fs::File::create(&p).map_err(|e| Error::io(&p, e))
    };
    let t0 = std::time::Instant::now();
    // A killed training attempt continues from its last checkpoint; anything else a killed
    // attempt left is partial, and the next attempt starts from a clean folder.
    let resume = cell.kind == Kind::Train && dir.join("out/checkpoint.safetensors").is_file();
    if !resume {
        let _ = std::fs::remove_dir_all(dir.join("out"));
        std::fs::create_dir_all(dir.join("out")).map_err(|e| Error::io(dir, e))?;
    }
    let mut args = cell.command_args(dir);
    if resume {
        args.push("--resume".into());
    }
    let mut cmd = std::process::Command::new(exe);
    cmd.args(args)
        .current_dir(&cell.cwd)
        .stdin(std::process::Stdio::null())
        .stdout(log("stdout")?)
        .stderr(log("stderr")?);
    crate::process::die_with_parent(&mut cmd);
    let mut child = cmd.spawn().map_err(|e| Error::io(exe, e))?;
    write_atomic(&dir.join("attempt.pid"), child.id().to_string().as_bytes())?;
    let status = child.wait().map_err(|e| Error::io(exe, e))?;
    let _ = std::fs::remove_file(dir.join("attempt.pid"));
    // A run that ended unfinished (its time limit) wrote a result like any other.
    let finished =
        status.success() || (cell.kind == Kind::Run && crate::process::run_wrote_result(status));
    if !finished {
        let stderr =
            std::fs::read_to_string(dir.join(format!("stderr-{attempt}.log"))).unwrap_or_default();
        let message = format!(
            "cell {} attempt {attempt}: marvin {} exited with {status}: {}",
            cell.id,
            cell.kind.name(),
            crate::process::last_lines(&stderr, 3).replace('\n', " | ")
        );
        return Err(if status.code() == Some(EXIT_USAGE) {
            AttemptError::Usage(message)
        } else {
            AttemptError::Other(Error::Invalid(message))
        });
    }
    let d = Done {
        rows: metrics(&cell, &dir.join("out"))?,
        wall_s: t0.elapsed().as_secs_f64(),
        attempt,
        stopped_early: false,
        inputs,
        cell,
    };
    write_done(dir, &d)?;
    Ok(d)
}

/// Writes the complete marker, which supersedes a failure recorded earlier: a cell is done or
/// failed, never both.
fn write_done(dir: &Path, d: &Done) -> Result<()> {
    write_json(&dir.join("done.json"), d)?;
    match std::fs::remove_file(dir.join("failed.json")) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(Error::io(dir, e)),
        _ => Ok(()),
    }
}

/// Takes the lock of a cell's folder, waiting while another process works in it: a runner that
/// holds the lock, or a command an earlier runner started that outlived it (its pid is in
/// `attempt.pid`). Waiting, not failing: such a process was started to finish this very cell.
fn lock_cell(dir: &Path) -> Result<FolderLock> {
    let mut told = false;
    loop {
        if let Some(pid) = busy(dir) {
            if !told {
                eprintln!(
                    "{}: another process (pid {pid}) is running this cell; waiting for it to end",
                    dir.display()
                );
                told = true;
            }
            std::thread::sleep(std::time::Duration::from_millis(200));
            continue;
        }
        match FolderLock::take(dir) {
            Ok(lock) => return Ok(lock),
            // Another runner took it in between: wait for that one.
            Err(_) if FolderLock::holder(dir).is_some() => continue,
            Err(e) => return Err(e),
        }
    }
}

/// The pid of a process other than this one working in the cell's folder, if one does: a
/// runner holding its lock, or a command an earlier runner started that outlived it.
pub fn busy(dir: &Path) -> Option<i32> {
    FolderLock::holder(dir).or_else(|| stray_command(dir))
}

/// The pid in the cell's `attempt.pid` if that process still runs the cell's command (its
/// command line names the cell's folder, which a process that took over a reused pid does not).
fn stray_command(dir: &Path) -> Option<i32> {
    let pid = std::fs::read_to_string(dir.join("attempt.pid"))
        .ok()?
        .trim()
        .parse::<i32>()
        .ok()?;
    let id = dir.file_name()?.to_string_lossy().into_owned();
    let names_cell = std::fs::read(format!("/proc/{pid}/cmdline"))
        .map(|c| String::from_utf8_lossy(&c).contains(&id))
        .unwrap_or(true);
    (running(pid) && names_cell).then_some(pid)
}

/// How long [`finish_stopped`] waits for a stopped attempt's command to end by itself.
const STOP_GRACE: std::time::Duration = std::time::Duration::from_secs(20);

/// Records a training cell that the sweep's scheduler stopped. This is the body of
/// `marvin sweep-cell DIR --stopped-early`, which the Ray driver runs on the node where the
/// cell ran. It waits for the stopped attempt's command to end, killing it if it outlives
/// [`STOP_GRACE`], so that nothing writes into the folder afterwards. It then writes
/// `done.json` with the best validation point reached, marked `stopped_early`, which makes
/// `--resume` skip the cell like any finished one. A cell that finished is left as it is.
pub fn finish_stopped(dir: &Path, wall_s: f64) -> Result<Done> {
    if let Some(d) = done(dir) {
        return Ok(d);
    }
    let cell: Cell = read_json(&dir.join("cell.json"))?;
    if cell.kind != Kind::Train {
        return Err(Error::Invalid(format!(
            "cell {}: only a training cell can be stopped early (it is a {} cell)",
            cell.id,
            cell.kind.name()
        )));
    }
    end_attempt(dir);
    // The stopped attempt's runner ends with its command; then the folder is this one's.
    let _lock = lock_cell(dir)?;
    if let Some(d) = done(dir) {
        return Ok(d);
    }
    let mut row = best_validation(&dir.join("out/metrics.csv"))?;
    row.insert("stopped_early".into(), Value::Bool(true));
    let d = Done {
        rows: vec![row],
        wall_s,
        attempt: attempts_made(dir).max(1),
        stopped_early: true,
        inputs: cell_inputs(&cell)?,
        cell,
    };
    write_done(dir, &d)?;
    Ok(d)
}

/// Waits for the command in `attempt.pid` to end, and kills it after [`STOP_GRACE`].
fn end_attempt(dir: &Path) {
    let pid_file = dir.join("attempt.pid");
    let Some(pid) = std::fs::read_to_string(&pid_file)
        .ok()
        .and_then(|t| t.trim().parse::<i32>().ok())
    else {
        return;
    };
    let t0 = std::time::Instant::now();
    while running(pid) {
        if t0.elapsed() > STOP_GRACE {
            // SAFETY: kill(2) on the pid this cell's own attempt recorded.
            unsafe { libc::kill(pid, libc::SIGKILL) };
        }
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    let _ = std::fs::remove_file(pid_file);
}

/// Whether process `pid` still runs (a zombie has ended: it only waits to be reaped).
fn running(pid: i32) -> bool {
    // SAFETY: kill(2) with signal 0 only checks that the process exists.
    if unsafe { libc::kill(pid, 0) } != 0 {
        return false;
    }
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap_or_default();
    // The state follows the command name, which is in parentheses.
    let state = stat
        .rsplit(')')
        .next()
        .and_then(|r| r.split_whitespace().next());
    state != Some("Z")
}

/// Attempts are numbered by the logs already in the folder.
fn next_attempt(dir: &Path) -> u32 {
    (1..)
        .find(|k| !dir.join(format!("stderr-{k}.log")).exists())
        .unwrap_or(1)
}

/// Attempts made at a cell so far, by every sweep that ran it: the number of the last one.
pub fn attempts_made(dir: &Path) -> u32 {
    next_attempt(dir) - 1
}

/// The metric rows a finished command left in `out`.
fn metrics(cell: &Cell, out: &Path) -> Result<Vec<BTreeMap<String, Value>>> {
    let object = |v: Value| -> BTreeMap<String, Value> {
        match v {
            Value::Object(m) => m
                .into_iter()
                .filter(|(_, x)| x.is_number() || x.is_string() || x.is_boolean())
                .collect(),
            _ => BTreeMap::new(),
        }
    };
    match cell.kind {
        Kind::Eval => {
            let v: Value = read_json(&out.join("eval.json"))?;
            let rows = v["methods"].as_array().cloned().unwrap_or_default();
            Ok(rows
                .into_iter()
                .map(|r| {
                    let mut m = object(r);
                    if let Some(name) = m.remove("name") {
                        m.insert("method".into(), name);
                    }
                    m
                })
                .collect())
        }
        Kind::Run => {
            let v: Value = read_json(&out.join("summary.json"))?;
            Ok(vec![object(v)])
        }
        Kind::Train => Ok(vec![best_validation(&out.join("metrics.csv"))?]),
    }
}

/// The row of a training run's `metrics.csv` with the lowest validation cost (the last row if
/// it never validated).
pub fn best_validation(path: &Path) -> Result<BTreeMap<String, Value>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap_or_default().split(',').collect();
    let mut best: Option<(f64, BTreeMap<String, Value>)> = None;
    for line in lines {
        let mut row = BTreeMap::new();
        for (k, v) in header.iter().zip(line.split(',')) {
            let value = v
                .parse::<f64>()
                .ok()
                .and_then(|x| serde_json::Number::from_f64(x).map(Value::Number))
                .unwrap_or_else(|| Value::String(v.to_string()));
            row.insert((*k).to_string(), value);
        }
        let val = row
            .get("val_cost_h")
            .and_then(Value::as_f64)
            .unwrap_or(f64::INFINITY);
        if best.as_ref().is_none_or(|(b, _)| val <= *b) {
            best = Some((val, row));
        }
    }
    best.map(|(_, r)| r)
        .ok_or_else(|| Error::Invalid(format!("{}: no rows", path.display())))
}

/// A sweep's results as they stand: finished rows, failed cells, cells still to run.
#[derive(Debug, Clone, Serialize)]
pub struct Results {
    /// The sweep's metric.
    pub metric: String,
    /// Largest first.
    pub maximize: bool,
    /// The axes (result columns).
    pub axes: Vec<String>,
    /// One row per result of a finished cell, best first.
    pub rows: Vec<ResultRow>,
    /// Cells given up.
    pub failed: Vec<Failed>,
    /// Cells neither finished nor failed.
    pub pending: usize,
}

/// One result of a finished cell.
#[derive(Debug, Clone, Serialize)]
pub struct ResultRow {
    /// Cell id.
    pub cell: String,
    /// The cell's axis values.
    pub axes: BTreeMap<String, String>,
    /// The eval method, for eval cells.
    pub method: Option<String>,
    /// The sweep's metric.
    pub value: f64,
    /// Every metric of the row.
    pub metrics: BTreeMap<String, Value>,
}

/// Reads every cell's folder.
pub fn collect(sweep: &SweepFile, cells: &[Cell], out: &Path) -> Results {
    let mut c = Collector::new(cells.len());
    for i in 0..cells.len() {
        c.refresh(sweep, cells, out, i);
    }
    c.results(sweep)
}

/// What each cell's folder held when last read, so that an engine rewriting the results as
/// cells finish reads only the cell that changed (reading every folder each time is
/// quadratic in the cells).
#[derive(Debug, Clone, Default)]
pub struct Collector {
    cells: Vec<CellState>,
}

#[derive(Debug, Clone, Default)]
enum CellState {
    #[default]
    Pending,
    Done(Vec<ResultRow>),
    Failed(Failed),
}

impl Collector {
    /// Every one of `n` cells pending until read.
    pub fn new(n: usize) -> Self {
        Collector {
            cells: vec![CellState::Pending; n],
        }
    }

    /// Reads cell `i`'s folder again.
    pub fn refresh(&mut self, sweep: &SweepFile, cells: &[Cell], out: &Path, i: usize) {
        let c = &cells[i];
        let dir = c.dir(out);
        self.cells[i] = if let Some(d) = done(&dir) {
            CellState::Done(
                d.rows
                    .into_iter()
                    .map(|m| ResultRow {
                        cell: c.id.clone(),
                        axes: c.axes.clone(),
                        method: m.get("method").and_then(Value::as_str).map(str::to_string),
                        value: m
                            .get(&sweep.metric)
                            .and_then(Value::as_f64)
                            .unwrap_or(f64::NAN),
                        metrics: m,
                    })
                    .collect(),
            )
        } else if let Ok(f) = read_json::<Failed>(&dir.join("failed.json")) {
            CellState::Failed(f)
        } else {
            CellState::Pending
        };
    }

    /// Whether cell `i` was complete when last read.
    pub fn is_done(&self, i: usize) -> bool {
        matches!(self.cells[i], CellState::Done(_))
    }

    /// The results as last read.
    pub fn results(&self, sweep: &SweepFile) -> Results {
        let mut rows = Vec::new();
        let mut failed = Vec::new();
        let mut pending = 0;
        for state in &self.cells {
            match state {
                CellState::Done(r) => rows.extend(r.iter().cloned()),
                CellState::Failed(f) => failed.push(f.clone()),
                CellState::Pending => pending += 1,
            }
        }
        sorted_results(sweep, rows, failed, pending)
    }
}

fn sorted_results(
    sweep: &SweepFile,
    mut rows: Vec<ResultRow>,
    failed: Vec<Failed>,
    pending: usize,
) -> Results {
    let sign = if sweep.maximize { -1.0 } else { 1.0 };
    rows.sort_by(|a, b| {
        let (x, y) = (sign * a.value, sign * b.value);
        x.is_nan()
            .cmp(&y.is_nan())
            .then(x.total_cmp(&y))
            .then(a.cell.cmp(&b.cell))
            .then(a.method.cmp(&b.method))
    });
    Results {
        metric: sweep.metric.clone(),
        maximize: sweep.maximize,
        axes: sweep.axes.keys().cloned().collect(),
        rows,
        failed,
        pending,
    }
}

/// Records a cell given up after its retries, unless it is done after all or another process
/// is running it (then nothing is recorded and this returns false): a cell is done or failed,
/// never both.
pub fn record_failure(cell: &Cell, out: &Path, attempts: u32, stderr_tail: &str) -> Result<bool> {
    let dir = cell.dir(out);
    let _lock = match FolderLock::take(&dir) {
        Ok(l) => l,
        Err(_) if FolderLock::holder(&dir).is_some() => return Ok(false),
        Err(e) => return Err(e),
    };
    if dir.join("done.json").exists() {
        return Ok(false);
    }
    let f = Failed {
        cell: cell.clone(),
        attempts,
        stderr_tail: stderr_tail.to_string(),
    };
    write_json(&dir.join("failed.json"), &f)?;
    Ok(true)
}

impl Results {
    /// The best row (the first after sorting), if any finished.
    pub fn best(&self) -> Option<&ResultRow> {
        self.rows.first().filter(|r| r.value.is_finite())
    }

    /// A row's value of each axis, in the axes' order.
    fn axis_values<'a>(&self, r: &'a ResultRow) -> Vec<&'a str> {
        self.axes
            .iter()
            .map(|a| r.axes.get(a).map_or("", String::as_str))
            .collect()
    }

    /// `results.csv`: axes, method, the metric; identical for the same cells whatever engine
    /// ran them (no timings).
    pub fn csv(&self) -> String {
        let mut csv = format!("cell,{},method,{}\n", self.axes.join(","), self.metric);
        for r in &self.rows {
            let axes = self.axis_values(r);
            let _ = writeln!(
                csv,
                "{},{},{},{}",
                r.cell,
                axes.join(","),
                r.method.as_deref().unwrap_or(""),
                r.value
            );
        }
        csv
    }

    /// `results.md`.
    pub fn markdown(&self) -> String {
        let mut md = format!(
            "{} results ({} first), {} failed, {} pending.\n\n| rank | cell | {} | method | {} |\n|---:|---|{}---|---:|\n",
            self.rows.len(),
            if self.maximize { "largest" } else { "smallest" },
            self.failed.len(),
            self.pending,
            self.axes.join(" | "),
            self.metric,
            "---|".repeat(self.axes.len()),
        );
        for (i, r) in self.rows.iter().enumerate() {
            let axes = self.axis_values(r);
            let _ = writeln!(
                md,
                "| {} | `{}` | {} | {} | {:.6} |",
                i + 1,
                r.cell,
                axes.join(" | "),
                r.method.as_deref().unwrap_or(""),
                r.value
            );
        }
        for r in self
            .rows
            .iter()
            .filter(|r| r.metrics.get("stopped_early") == Some(&Value::Bool(true)))
        {
            let epoch = r
                .metrics
                .get("epoch")
                .and_then(Value::as_f64)
                .unwrap_or(f64::NAN);
            let _ = writeln!(
                md,
                "\nStopped early by the scheduler: `{}` (its best validation point, epoch {epoch}).",
                r.cell
            );
        }
        for f in &self.failed {
            let _ = writeln!(
                md,
                "\nFailed: `{}` after {} attempts: {}",
                f.cell.id,
                f.attempts,
                f.stderr_tail.replace('\n', " ")
            );
        }
        md
    }

    /// The metric of every row in rank order.
    pub fn chart(&self) -> Chart {
        let pts = self
            .rows
            .iter()
            .enumerate()
            .map(|(i, r)| ((i + 1) as f64, r.value))
            .collect();
        Chart {
            dots_only: true,
            ..Chart::new(
                &format!("{} by rank", self.metric),
                "rank",
                &self.metric,
                vec![Curve::new(self.metric.clone(), pts)],
            )
        }
    }

    /// Writes `results.{csv,json,md,png}` into `out`.
    pub fn write(&self, out: &Path) -> Result<()> {
        write_atomic(&out.join("results.csv"), self.csv().as_bytes())?;
        write_atomic(&out.join("results.md"), self.markdown().as_bytes())?;
        write_json(&out.join("results.json"), self)?;
        if !self.rows.is_empty() {
            self.chart()
                .write_png(&out.join("results.png"), (900, 500))?;
        }
        Ok(())
    }
}
