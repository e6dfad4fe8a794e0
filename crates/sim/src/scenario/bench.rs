//! `marvin bench scenarios`: scenarios × policies × traffic models × seeds, each cell one
//! `marvin run` process with its own result folder, and one table of what they did.
//!
//! Cells run in parallel processes ([`marvin_base::process::pool`]; libsumo holds one simulation per
//! process). A cell whose folder already holds a finished summary is not run again, so an
//! interrupted grid resumes; an aborted or failed cell is run again. The table groups the seeds
//! of each (scenario, policy, traffic) and compares, per scenario and traffic model, the policies
//! on the scenario's objective, and per policy the two traffic models (how much a policy judged
//! in the macroscopic model loses in microscopic traffic).

use super::{Backend, Expect, Scenario};
use marvin_base::error::{Error, Result};
use marvin_base::fsutil::write_atomic;
use marvin_core::objective::Objective;
use marvin_core::policy::Method;
use marvin_graph::picture::{Chart, Curve, Painter};
use serde::Serialize;
use serde_json::Value;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// A `bench scenarios` folder: one run folder per cell under `cells/`, and the tables.
pub const FOLDER: marvin_base::fsutil::FolderKind = marvin_base::fsutil::FolderKind {
    what: "a bench scenarios",
    markers: &["cells", "results.json"],
    entries: &[
        "cells",
        "results.md",
        "results.csv",
        "results.json",
        "results.png",
    ],
};

/// What to run.
#[derive(Debug, Clone)]
pub struct Grid {
    /// Scenario files.
    pub scenarios: Vec<PathBuf>,
    /// Policies (as `marvin run --policy`).
    pub policies: Vec<Method>,
    /// Traffic models.
    pub traffic: Vec<Backend>,
    /// Seeds (each overrides the scenario's seed: pass counts, starts, background traffic).
    pub seeds: Vec<u64>,
    /// The objective every run is judged by, in place of each scenario's own.
    pub objective: Option<Objective>,
    /// What every SUMO run expects of undriven segments, in place of each scenario's own.
    pub expect: Option<Expect>,
}

/// One run of the grid.
#[derive(Debug, Clone, Serialize)]
pub struct Cell {
    /// Scenario name.
    pub scenario: String,
    /// Scenario file.
    pub file: PathBuf,
    /// The objective the scenario is judged by.
    pub objective: Objective,
    /// Policy.
    pub policy: String,
    /// Traffic model.
    pub traffic: Backend,
    /// What a SUMO run expects of undriven segments.
    pub expect: Expect,
    /// Seed.
    pub seed: u64,
    /// Result folder of the run.
    pub dir: PathBuf,
    /// Checksums of the files the run reads ([`Scenario::inputs`]); a finished run that read
    /// other ones is out of date and runs again.
    pub inputs: BTreeMap<String, String>,
}

impl Grid {
    /// Every cell, in scenario, policy, traffic, seed order; folders under `out/cells/`.
    pub fn cells(&self, out: &Path) -> Result<Vec<Cell>> {
        if self.policies.is_empty() {
            return Err(Error::Invalid("no policies given".into()));
        }
        let mut cells = Vec::new();
        for file in &self.scenarios {
            let sc = Scenario::load(file)?;
            for policy in &self.policies {
                let mut as_run = sc.clone();
                as_run.override_policy(Some(policy), None)?;
                // The run is judged by the bench's objective, and a learned policy reads that
                // objective's weights: the inputs are those of the run as it will be made.
                if let Some(o) = self.objective {
                    as_run.fleet.objective = o;
                }
                if let Some(e) = self.expect {
                    as_run.traffic.expect = e;
                }
                let inputs = as_run.inputs(Path::new(""))?;
                for &traffic in &self.traffic {
                    for &seed in &self.seeds {
                        // A method's knobs are written with ':' (`rollout:w=4`), which
                        // SUMO cannot have in a log path.
                        let folder = policy.to_string().replace(':', "_");
                        let dir = out
                            .join("cells")
                            .join(&sc.name)
                            .join(format!("{folder}-{traffic}-s{seed}"));
                        cells.push(Cell {
                            scenario: sc.name.clone(),
                            file: file.clone(),
                            objective: as_run.fleet.objective,
                            policy: policy.to_string(),
                            traffic,
                            expect: as_run.traffic.expect,
                            seed,
                            dir,
                            inputs: inputs.clone(),
                        });
                    }
                }
            }
        }
        Ok(cells)
    }
}

impl Cell {
    /// The `marvin` arguments that run this cell.
    pub fn args(&self) -> Vec<std::ffi::OsString> {
        let mut a: Vec<std::ffi::OsString> = vec!["run".into(), self.file.clone().into()];
        for (k, v) in [
            ("--policy", self.policy.clone()),
            ("--traffic", self.traffic.name().to_string()),
            ("--seed", self.seed.to_string()),
            ("--objective", self.objective.name().to_string()),
            ("--expect", self.expect.to_string()),
        ] {
            a.push(k.into());
            a.push(v.into());
        }
        a.push("--out".into());
        a.push(self.dir.clone().into());
        a.push("--quiet".into());
        a
    }

    /// The cell's summary, if its run finished (any status but `aborted`) on the inputs the
    /// cell reads now.
    pub fn finished(&self) -> Option<Value> {
        self.summary().filter(|v| self.changed(v).is_none())
    }

    /// What changed since the cell's run finished, if it finished on other inputs (one line).
    pub fn changed_inputs(&self) -> Option<String> {
        self.summary().and_then(|v| self.changed(&v))
    }

    fn summary(&self) -> Option<Value> {
        let text = std::fs::read_to_string(self.dir.join("summary.json")).ok()?;
        let v: Value = serde_json::from_str(&text).ok()?;
        (v["status"].as_str().is_some_and(|s| s != "aborted")).then_some(v)
    }

    fn changed(&self, summary: &Value) -> Option<String> {
        let ran: BTreeMap<String, String> =
            serde_json::from_value(summary["inputs"].clone()).unwrap_or_default();
        if ran == self.inputs {
            return None;
        }
        let what: Vec<&str> = self
            .inputs
            .keys()
            .chain(ran.keys())
            .filter(|k| self.inputs.get(*k) != ran.get(*k))
            .map(String::as_str)
            .collect::<std::collections::BTreeSet<_>>()
            .into_iter()
            .collect();
        Some(format!(
            "its {} changed since it ran",
            if what.is_empty() {
                "inputs".to_string()
            } else {
                what.join(", ")
            }
        ))
    }
}

/// Mean and sample standard deviation of a metric over the seeds that have it.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct Stat {
    /// Mean.
    pub mean: f64,
    /// Sample standard deviation (0 for one seed).
    pub sd: f64,
}

impl Stat {
    fn of(xs: &[f64]) -> Stat {
        if xs.is_empty() {
            return Stat {
                mean: f64::NAN,
                sd: f64::NAN,
            };
        }
        let n = xs.len() as f64;
        let mean = xs.iter().sum::<f64>() / n;
        let var = if xs.len() > 1 {
            xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0)
        } else {
            0.0
        };
        Stat {
            mean,
            sd: var.sqrt(),
        }
    }

    fn show(self, digits: usize) -> String {
        if self.mean.is_nan() {
            "—".into()
        } else if self.sd > 0.0 {
            format!("{:.digits$} ± {:.digits$}", self.mean, self.sd)
        } else {
            format!("{:.digits$}", self.mean)
        }
    }
}

/// The seeds of one (scenario, policy, traffic).
#[derive(Debug, Clone, Serialize)]
pub struct Group {
    /// Scenario.
    pub scenario: String,
    /// Its objective.
    pub objective: Objective,
    /// Segments of the region the runs mapped.
    pub segments: usize,
    /// Policy.
    pub policy: String,
    /// Traffic model.
    pub traffic: Backend,
    /// Seeds of the grid.
    pub seeds: usize,
    /// Seeds whose run finished.
    pub finished: usize,
    /// Seeds with status `complete` (all mapped, every vehicle home).
    pub complete: usize,
    /// Fraction of segments mapped.
    pub coverage: Stat,
    /// Fleet-hours.
    pub fleet_h: Stat,
    /// Hours until the last vehicle was home.
    pub makespan_h: Stat,
    /// The cost on the scenario's objective, hours.
    pub cost_h: Stat,
    /// Teleports of fleet vehicles.
    pub teleports: Stat,
    /// Observed over free-flow traversal time.
    pub observed_over_free_flow: Stat,
    /// Simulated seconds per wall second.
    pub real_time_factor: Stat,
    /// Wall time of the run, s.
    pub wall_s: Stat,
    /// Wall time spent in the policy, s.
    pub policy_s: Stat,
    /// The cost of each seed (NaN where the run did not finish), in the grid's seed order.
    pub per_seed_cost_h: Vec<f64>,
}

/// The whole table.
#[derive(Debug, Clone, Serialize)]
pub struct Table {
    /// Every cell.
    pub cells: Vec<Cell>,
    /// Cells that failed, with the tail of their error output.
    pub failed: Vec<(PathBuf, String)>,
    /// One row per (scenario, policy, traffic).
    pub groups: Vec<Group>,
}

fn num(v: &Value, key: &str) -> Option<f64> {
    v[key].as_f64()
}

/// (scenario, policy, traffic): the seeds of one group.
type GroupKey = (String, String, Backend);
/// A cell and its summary, if it finished.
type Run<'a> = (&'a Cell, Option<Value>);

/// Groups the finished cells' summaries.
pub fn table(cells: Vec<Cell>, failed: Vec<(PathBuf, String)>) -> Table {
    let mut order: Vec<GroupKey> = Vec::new();
    let mut by: BTreeMap<GroupKey, Vec<Run<'_>>> = BTreeMap::new();
    for c in &cells {
        let key = (c.scenario.clone(), c.policy.clone(), c.traffic);
        if !by.contains_key(&key) {
            order.push(key.clone());
        }
        by.entry(key).or_default().push((c, c.finished()));
    }
    let groups = order
        .into_iter()
        .map(|key| group(&key, &by[&key]))
        .collect();
    Table {
        cells,
        failed,
        groups,
    }
}

fn group(key: &GroupKey, runs: &[Run<'_>]) -> Group {
    let done: Vec<&Value> = runs.iter().filter_map(|(_, v)| v.as_ref()).collect();
    let stat = |k: &str| Stat::of(&done.iter().filter_map(|v| num(v, k)).collect::<Vec<_>>());
    let objective = runs[0].0.objective;
    let cost_key = match objective {
        Objective::Makespan => "makespan_h",
        _ => "fleet_cost_h",
    };
    Group {
        scenario: key.0.clone(),
        objective,
        segments: done
            .iter()
            .find_map(|v| v["segments"].as_u64())
            .unwrap_or(0) as usize,
        policy: key.1.clone(),
        traffic: key.2,
        seeds: runs.len(),
        finished: done.len(),
        complete: done
            .iter()
            .filter(|v| v["status"].as_str() == Some("complete"))
            .count(),
        coverage: stat("coverage"),
        fleet_h: stat("fleet_cost_h"),
        makespan_h: stat("makespan_h"),
        cost_h: stat(cost_key),
        teleports: stat("teleports"),
        observed_over_free_flow: stat("observed_over_free_flow"),
        real_time_factor: stat("real_time_factor"),
        wall_s: stat("wall_s"),
        policy_s: stat("policy_s"),
        per_seed_cost_h: runs
            .iter()
            .map(|(_, v)| {
                v.as_ref()
                    .and_then(|v| num(v, cost_key))
                    .unwrap_or(f64::NAN)
            })
            .collect(),
    }
}

/// Whether `p` names a learned policy (whose weights decide how it does).
fn learned(p: &str) -> bool {
    p.parse::<Method>().is_ok_and(|m| m.is_learned())
}

impl Table {
    fn find(&self, scenario: &str, policy: &str, traffic: Backend) -> Option<&Group> {
        self.groups
            .iter()
            .find(|g| g.scenario == scenario && g.policy == policy && g.traffic == traffic)
    }

    fn scenarios(&self) -> Vec<&str> {
        let mut out: Vec<&str> = Vec::new();
        for g in &self.groups {
            if !out.contains(&g.scenario.as_str()) {
                out.push(&g.scenario);
            }
        }
        out
    }

    /// Per scenario and traffic model: the best baseline on the scenario's objective, and how
    /// each learned policy does against it, seed by seed (the same seed is the same starts,
    /// passes and background traffic for every policy). Only runs that completed are compared:
    /// the cost of a run cut off by its time limit says nothing about the policy.
    pub fn verdicts(&self) -> Vec<Verdict> {
        let mut out = Vec::new();
        for s in self.scenarios() {
            for g in self
                .groups
                .iter()
                .filter(|g| g.scenario == s && learned(&g.policy))
            {
                let baselines = self
                    .groups
                    .iter()
                    .filter(|b| b.scenario == s && b.traffic == g.traffic && !learned(&b.policy));
                let Some(best) = baselines
                    .filter(|b| b.complete == b.seeds)
                    .min_by(|a, b| a.cost_h.mean.total_cmp(&b.cost_h.mean))
                else {
                    continue;
                };
                let diffs: Vec<f64> = g
                    .per_seed_cost_h
                    .iter()
                    .zip(&best.per_seed_cost_h)
                    .map(|(a, b)| a - b)
                    .filter(|d| d.is_finite())
                    .collect();
                let d = Stat::of(&diffs);
                out.push(Verdict {
                    scenario: s.to_string(),
                    traffic: g.traffic,
                    policy: g.policy.clone(),
                    best_baseline: best.policy.clone(),
                    difference_h: d,
                    relative: d.mean / best.cost_h.mean,
                    // A tie is not a win: a learned policy that only equals the baseline
                    // (as `marvin-plan` can) is no reason to choose it.
                    wins: g.complete == g.seeds && d.mean < 0.0,
                });
            }
        }
        out
    }

    /// Per scenario and policy: SUMO's cost over the macroscopic model's, minus one.
    pub fn macro_vs_sumo(&self) -> Vec<(String, String, f64)> {
        let mut out = Vec::new();
        for g in self.groups.iter().filter(|g| g.traffic == Backend::Sumo) {
            if let Some(m) = self.find(&g.scenario, &g.policy, Backend::MACRO) {
                out.push((
                    g.scenario.clone(),
                    g.policy.clone(),
                    g.cost_h.mean / m.cost_h.mean - 1.0,
                ));
            }
        }
        out
    }

    /// The table as Markdown: the grid, the verdicts and the macro-vs-SUMO differences.
    pub fn markdown(&self) -> String {
        let mut md = String::from(
            "| scenario | segments | objective | policy | traffic | finished | complete | coverage % | fleet h | makespan h | teleports | observed / free flow | real-time factor | wall s | policy s |\n|---|---:|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n",
        );
        for g in &self.groups {
            let pct = Stat {
                mean: 100.0 * g.coverage.mean,
                sd: 100.0 * g.coverage.sd,
            };
            let _ = writeln!(
                md,
                "| {} | {} | {} | {} | {} | {}/{} | {}/{} | {} | {} | {} | {} | {} | {} | {} | {} |",
                g.scenario,
                g.segments,
                g.objective,
                g.policy,
                g.traffic,
                g.finished,
                g.seeds,
                g.complete,
                g.seeds,
                pct.show(1),
                g.fleet_h.show(3),
                g.makespan_h.show(3),
                g.teleports.show(1),
                g.observed_over_free_flow.show(2),
                g.real_time_factor.show(0),
                g.wall_s.show(1),
                g.policy_s.show(2),
            );
        }
        let verdicts = self.verdicts();
        if !verdicts.is_empty() {
            md.push_str(
                "\nLearned policies against the best baseline of the same scenario and traffic \
                 model, on the scenario's objective, seed by seed (negative: the learned policy \
                 is cheaper):\n\n| scenario | traffic | policy | best baseline | difference h | relative | wins |\n|---|---|---|---|---:|---:|---|\n",
            );
            for v in &verdicts {
                let _ = writeln!(
                    md,
                    "| {} | {} | {} | {} | {} | {:+.1}% | {} |",
                    v.scenario,
                    v.traffic,
                    v.policy,
                    v.best_baseline,
                    v.difference_h.show(3),
                    100.0 * v.relative,
                    if v.wins { "yes" } else { "no" }
                );
            }
        }
        let judged: Vec<(&str, Backend)> = verdicts
            .iter()
            .map(|v| (v.scenario.as_str(), v.traffic))
            .collect();
        let mut unjudged: Vec<String> = Vec::new();
        for g in &self.groups {
            let key = format!("{} ({})", g.scenario, g.traffic);
            if learned(&g.policy)
                && !judged.contains(&(g.scenario.as_str(), g.traffic))
                && !unjudged.contains(&key)
            {
                unjudged.push(key);
            }
        }
        if !unjudged.is_empty() {
            let _ = writeln!(
                md,
                "\nNot judged, no baseline completed every seed: {}.",
                unjudged.join(", ")
            );
        }
        let mvs = self.macro_vs_sumo();
        if !mvs.is_empty() {
            md.push_str(
                "\nCost under SUMO against the macroscopic model, same scenario, policy and \
                 seeds:\n\n| scenario | policy | SUMO / macro − 1 |\n|---|---|---:|\n",
            );
            for (s, p, d) in &mvs {
                let _ = writeln!(md, "| {s} | {p} | {:+.1}% |", 100.0 * d);
            }
        }
        if !self.failed.is_empty() {
            md.push_str("\nFailed cells:\n\n");
            for (dir, why) in &self.failed {
                let _ = writeln!(md, "- `{}`: {}", dir.display(), why.replace('\n', " "));
            }
        }
        md
    }

    /// One CSV row per group.
    pub fn csv(&self) -> String {
        let mut csv = String::from(
            "scenario,segments,objective,policy,traffic,seeds,finished,complete,coverage,fleet_h,fleet_h_sd,makespan_h,makespan_h_sd,cost_h,cost_h_sd,teleports,observed_over_free_flow,real_time_factor,wall_s,policy_s\n",
        );
        for g in &self.groups {
            let _ = writeln!(
                csv,
                "{},{},{},{},{},{},{},{},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.3},{:.4},{:.1},{:.2},{:.3}",
                g.scenario,
                g.segments,
                g.objective,
                g.policy,
                g.traffic,
                g.seeds,
                g.finished,
                g.complete,
                g.coverage.mean,
                g.fleet_h.mean,
                g.fleet_h.sd,
                g.makespan_h.mean,
                g.makespan_h.sd,
                g.cost_h.mean,
                g.cost_h.sd,
                g.teleports.mean,
                g.observed_over_free_flow.mean,
                g.real_time_factor.mean,
                g.wall_s.mean,
                g.policy_s.mean,
            );
        }
        csv
    }

    /// Each policy's cost on the scenario's objective relative to the first policy of the grid,
    /// per scenario (x: the scenario's position in the Markdown table) and traffic model.
    pub fn chart(&self) -> Chart {
        let scenarios = self.scenarios();
        let reference = self
            .groups
            .first()
            .map(|g| g.policy.clone())
            .unwrap_or_default();
        let mut curves = Vec::new();
        let mut keys: Vec<(String, Backend)> = Vec::new();
        for g in &self.groups {
            if !keys.contains(&(g.policy.clone(), g.traffic)) {
                keys.push((g.policy.clone(), g.traffic));
            }
        }
        for (policy, traffic) in keys {
            let pts = scenarios
                .iter()
                .enumerate()
                .filter_map(|(i, s)| {
                    let g = self.find(s, &policy, traffic)?;
                    let r = self.find(s, &reference, traffic)?;
                    Some(((i + 1) as f64, 100.0 * g.cost_h.mean / r.cost_h.mean))
                })
                .collect();
            curves.push(Curve::new(format!("{policy} ({traffic})"), pts));
        }
        Chart {
            dots_only: true,
            ..Chart::new(
                &format!("cost on each scenario's objective, % of {reference}"),
                &format!("scenario ({})", scenarios.join(", ")),
                &format!("% of {reference}"),
                curves,
            )
        }
    }

    /// Writes `results.md`, `results.csv`, `results.json` and `results.png` into `out`
    /// (a [`FOLDER`]).
    pub fn write(&self, out: &Path, painter: &dyn Painter) -> Result<()> {
        std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
        write_atomic(&out.join("results.md"), self.markdown().as_bytes())?;
        write_atomic(&out.join("results.csv"), self.csv().as_bytes())?;
        let path = out.join("results.json");
        let json = serde_json::to_vec_pretty(&serde_json::json!({
            "groups": self.groups,
            "verdicts": self.verdicts(),
            "macro_vs_sumo": self.macro_vs_sumo(),
            "cells": self.cells,
            "failed": self.failed,
        }))
        .map_err(|e| Error::Json {
            path: path.clone(),
            source: e,
        })?;
        write_atomic(&path, &json)?;
        painter.charts(&out.join("results.png"), (1000, 560), &[&self.chart()])
    }
}

/// A learned policy against the best baseline of one scenario and traffic model.
#[derive(Debug, Clone, Serialize)]
pub struct Verdict {
    /// Scenario.
    pub scenario: String,
    /// Traffic model.
    pub traffic: Backend,
    /// The learned policy.
    pub policy: String,
    /// The cheapest baseline on the objective (mean over seeds).
    pub best_baseline: String,
    /// Learned minus baseline cost, seed by seed, hours.
    pub difference_h: Stat,
    /// The mean difference over the baseline's mean cost.
    pub relative: f64,
    /// Every seed of the learned policy completed and the mean difference is negative.
    pub wins: bool,
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A group of three seeds of the krems scenario under SUMO, all complete, with these costs
    /// (fleet-hours: the numbers of `marvin bench scenarios --scenarios scenarios/krems.toml
    /// --policies replan,marvin-plan --traffic sumo --seeds 1,2,3` in
    /// docs/bench-krems-plan/results.md).
    fn krems(policy: &str, costs: [f64; 3], complete: usize) -> Group {
        let zero = Stat::default();
        Group {
            scenario: "krems".into(),
            objective: Objective::FleetHours,
            segments: 403,
            policy: policy.into(),
            traffic: Backend::Sumo,
            seeds: 3,
            finished: 3,
            complete,
            coverage: zero,
            fleet_h: Stat::of(&costs),
            makespan_h: zero,
            cost_h: Stat::of(&costs),
            teleports: zero,
            observed_over_free_flow: zero,
            real_time_factor: zero,
            wall_s: zero,
            policy_s: zero,
            per_seed_cost_h: costs.to_vec(),
        }
    }

    fn wins(learned: Group) -> bool {
        let replan = krems("replan", [4.602, 4.416, 5.792], 3);
        let table = Table {
            cells: Vec::new(),
            failed: Vec::new(),
            groups: vec![replan, learned],
        };
        let v = table.verdicts();
        assert_eq!(v.len(), 1);
        assert_eq!(v[0].best_baseline, "replan");
        v[0].wins
    }

    /// `marvin-plan` drove exactly the re-planner's routes on all three seeds: a tie, not a
    /// win. Cheaper on average wins; cheaper but cut off on one seed does not.
    #[test]
    fn a_tie_with_the_best_baseline_is_not_a_win() {
        assert!(!wins(krems("marvin-plan", [4.602, 4.416, 5.792], 3)));
        assert!(wins(krems("marvin-plan", [4.5, 4.416, 5.792], 3)));
        assert!(!wins(krems("marvin-plan", [4.5, 4.416, 5.792], 2)));
        assert!(!wins(krems("marvin-plan", [4.7, 4.416, 5.792], 3)));
    }

    /// `--objective` judges every cell by one objective and passes it to each run; without it
    /// each cell keeps its scenario's.
    #[test]
    fn an_objective_given_to_the_grid_reaches_every_cell_and_its_run() {
        let file = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../scenarios/bautzen.toml");
        let own = Scenario::load(&file).expect("scenario").fleet.objective;
        let mut grid = Grid {
            scenarios: vec![file],
            policies: vec!["greedy".parse().expect("method")],
            traffic: vec![Backend::MACRO],
            seeds: vec![1, 2],
            objective: None,
            expect: None,
        };
        let out = Path::new("unused");
        // The value after `--objective` in a cell's run arguments.
        let passed = |c: &Cell| -> Option<String> {
            let a: Vec<String> = c
                .args()
                .iter()
                .map(|a| a.to_string_lossy().into_owned())
                .collect();
            let k = a.iter().position(|x| x == "--objective")?;
            a.get(k + 1).cloned()
        };
        for c in grid.cells(out).expect("cells") {
            assert_eq!(c.objective, own);
            assert_eq!(passed(&c).as_deref(), Some(own.name()));
        }
        let other = if own == Objective::Makespan {
            Objective::Paper
        } else {
            Objective::Makespan
        };
        grid.objective = Some(other);
        let cells = grid.cells(out).expect("cells");
        assert_eq!(cells.len(), 2);
        for c in &cells {
            assert_eq!(c.objective, other);
            assert_eq!(passed(c).as_deref(), Some(other.name()));
        }
        // A learned policy's cell records the weights its run reads, the bench objective's
        // file (else every finished cell would look out of date on a rerun), and its folder
        // has no ':' (which SUMO cannot have in a log path).
        grid.policies = vec!["marvin-rl:window=64".parse().expect("method")];
        grid.objective = Some(Objective::Makespan);
        let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models");
        let want =
            marvin_base::fsutil::file_checksum(&models.join("makespan/marvin-rl.safetensors"))
                .expect("shipped weights");
        for c in grid.cells(out).expect("cells") {
            assert_eq!(c.inputs.get("weights"), Some(&want));
            assert!(
                c.dir.ends_with("marvin-rl_window=64-macro-s1")
                    || c.dir.ends_with("marvin-rl_window=64-macro-s2"),
                "{}",
                c.dir.display()
            );
        }
    }
}
