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
//! Whatever the engine, a cell is one `marvin sweep-cell DIR/cells/<id>` process ([`run_cell`]):
//! it runs the cell's command as its child (logs in the cell folder), reads the metrics the
//! command wrote, and writes `done.json` last, atomically — the cell's complete marker. A cell
//! with that marker is never run again, so nothing a finished cell wrote is overwritten; a cell
//! whose process dies (killed, node lost) has none, and is retried (a training cell from its
//! last checkpoint) or, once the retries are spent, recorded in `failed.json` with the tail of
//! its stderr. The id is a stable hash of the
//! cell's kind and options, so the same cell has the same folder in every sweep that holds it.

use crate::error::{Error, Result};
use crate::fsutil::write_atomic;
use crate::viz::chart::{Chart, Curve};
use serde::{Deserialize, Serialize};
use serde_json::Value;
use std::collections::BTreeMap;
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
    fn name(self) -> &'static str {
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
    /// Reads a sweep file; errors name the file, the key and its line.
    pub fn load(path: &Path) -> Result<SweepFile> {
        let text = crate::fsutil::read_input_text(path)?;
        let bad =
            |key: &str, message: String| crate::scenario::key_error(&text, path, key, message);
        let s: SweepFile = crate::scenario::parse_toml(&text, path)?;
        for (k, v) in &s.axes {
            if v.is_empty() {
                return Err(bad(
                    &format!("axes.{k}"),
                    "an axis needs at least one value".into(),
                ));
            }
            if s.fixed.contains_key(k) {
                return Err(bad(&format!("axes.{k}"), "is also in [fixed]".into()));
            }
        }
        for k in s.fixed.keys().chain(s.axes.keys()) {
            if ["out", "json", "quiet"].contains(&k.as_str()) {
                return Err(bad(
                    k,
                    "is set by the sweep itself (each cell's own folder)".into(),
                ));
            }
        }
        if s.kind == Kind::Run
            && !s.fixed.contains_key("scenario")
            && !s.axes.contains_key("scenario")
        {
            return Err(bad(
                "kind",
                "a `run` sweep needs the option `scenario`".into(),
            ));
        }
        let cells: usize = s.axes.values().map(Vec::len).product();
        if cells > MAX_CELLS {
            return Err(bad("axes", format!("{cells} cells; at most {MAX_CELLS}")));
        }
        if !(s.resources.num_cpus > 0.0 && s.resources.num_gpus >= 0.0) {
            return Err(bad(
                "resources",
                "num_cpus must be positive, num_gpus not negative".into(),
            ));
        }
        if let Some(sc) = &s.scheduler {
            if s.kind != Kind::Train {
                return Err(bad(
                    "scheduler",
                    "early stopping needs validation points: only `train` sweeps take a scheduler"
                        .into(),
                ));
            }
            if !VALIDATION_METRICS.contains(&s.metric.as_str()) {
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
            let Some(max_t) = s.max_t() else {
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
        }
        Ok(s)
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

/// A sweep's folder: one folder per cell under `cells/`, the tables, and the Ray driver's plan.
pub const FOLDER: crate::fsutil::FolderKind = crate::fsutil::FolderKind {
    what: "a sweep",
    markers: &["cells", "results.json"],
    entries: &[
        "cells",
        "plan.json",
        "results.md",
        "results.csv",
        "results.json",
        "results.png",
    ],
};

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
}

/// A cell given up after its retries.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Failed {
    /// The cell.
    pub cell: Cell,
    /// Attempts made.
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

/// One attempt of a cell (the body of `marvin sweep-cell DIR`): runs its command with `exe` as
/// a child (stdout and stderr into the folder, the child's pid in `attempt.pid` while it runs),
/// reads its metrics and writes `done.json`. A cell already done is not run again.
pub fn run_cell(exe: &Path, dir: &Path) -> Result<Done> {
    if let Some(d) = done(dir) {
        return Ok(d);
    }
    let cell: Cell = read_json(&dir.join("cell.json"))?;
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
    die_with_parent(&mut cmd);
    let mut child = cmd.spawn().map_err(|e| Error::io(exe, e))?;
    write_atomic(&dir.join("attempt.pid"), child.id().to_string().as_bytes())?;
    let status = child.wait().map_err(|e| Error::io(exe, e))?;
    let _ = std::fs::remove_file(dir.join("attempt.pid"));
    if !status.success() {
        let stderr =
            std::fs::read_to_string(dir.join(format!("stderr-{attempt}.log"))).unwrap_or_default();
        return Err(Error::Invalid(format!(
            "cell {} attempt {attempt}: marvin {} exited with {status}: {}",
            cell.id,
            cell.kind.name(),
            crate::process::last_lines(&stderr, 3).replace('\n', " | ")
        )));
    }
    let d = Done {
        rows: metrics(&cell, &dir.join("out"))?,
        wall_s: t0.elapsed().as_secs_f64(),
        attempt,
        stopped_early: false,
        cell,
    };
    write_json(&dir.join("done.json"), &d)?;
    Ok(d)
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
    let mut row = best_validation(&dir.join("out/metrics.csv"))?;
    row.insert("stopped_early".into(), Value::Bool(true));
    let d = Done {
        rows: vec![row],
        wall_s,
        attempt: next_attempt(dir).saturating_sub(1).max(1),
        stopped_early: true,
        cell,
    };
    write_json(&dir.join("done.json"), &d)?;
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

/// Makes the cell's command die with this process: when an engine stops a cell (Ray cancels or
/// kills a task, a user kills `marvin sweep-cell`), its command does not run on as an orphan.
#[cfg(target_os = "linux")]
fn die_with_parent(cmd: &mut std::process::Command) {
    use std::os::unix::process::CommandExt;
    // SAFETY: prctl(PR_SET_PDEATHSIG) is async-signal-safe and touches no memory of the parent.
    unsafe {
        cmd.pre_exec(|| {
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL) == 0 {
                Ok(())
            } else {
                Err(std::io::Error::last_os_error())
            }
        });
    }
}

/// Elsewhere a stopped cell's command may run on until it ends.
#[cfg(not(target_os = "linux"))]
fn die_with_parent(_cmd: &mut std::process::Command) {}

/// Attempts are numbered by the logs already in the folder.
fn next_attempt(dir: &Path) -> u32 {
    (1..)
        .find(|k| !dir.join(format!("stderr-{k}.log")).exists())
        .unwrap_or(1)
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

/// Records a cell given up after its retries.
pub fn record_failure(cell: &Cell, out: &Path, attempts: u32, stderr_tail: &str) -> Result<()> {
    let f = Failed {
        cell: cell.clone(),
        attempts,
        stderr_tail: stderr_tail.to_string(),
    };
    write_json(&cell.dir(out).join("failed.json"), &f)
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
