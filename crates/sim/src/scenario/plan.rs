//! Plan, then check: `marvin plan` solves the fleet's routes before anyone drives, with the pass
//! counts known (the scenario's draw; a fleet that must drive each street once says
//! `passes = "only:1"`) and the traffic expected from the scenario's traffic prior (the mean
//! slowdown of a few drawn congestion fields, free flow under `none`), under the scenario's
//! objective. The plan folder is a result folder like a run's (routes.geojson, routes.gpx,
//! legs.csv, the map) with `plan.json`, the routes by segment key with their planned times.
//!
//! `marvin run --follow PLAN` drives that plan on any backend ([`marvin_core::policy::Follow`])
//! and a [`FollowReport`] in the run's summary (and `follow.csv`, one row per segment) says how
//! far traffic moved it from the plan: each vehicle's planned and driven time, when each segment
//! was planned to be mapped and when it was, and how many decisions left the plan.

use super::result::Summary;
use super::routes;
use super::{Region, Scenario};
use crate::scenario::macro_run::{drive_episode, Drive};
use marvin_base::error::{Error, Result};
use marvin_base::fsutil::write_atomic;
use marvin_core::env::{Env, EpisodeSetup};
use marvin_core::objective::Objective;
use marvin_core::policy::{FollowStats, Oracle};
use marvin_core::traffic::{density_of_slowdown, Congestion};
use marvin_graph::picture::Painter;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, VecDeque};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// The plan's file in its folder.
pub const PLAN_FILE: &str = "plan.json";
/// The per-segment comparison of a followed run, in its result folder.
pub const FOLLOW_FILE: &str = "follow.csv";

/// `plan.json`: what a plan was made for, and each vehicle's route.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Plan {
    /// The scenario's name.
    pub scenario: String,
    /// The scenario's seed (its draw of starts and pass counts).
    pub seed: u64,
    /// The objective the plan was solved under.
    pub objective: Objective,
    /// The traffic the plan expected (`expected macro`, or `free flow`).
    pub traffic: String,
    /// Checksums of the scenario file and its network when the plan was made.
    pub inputs: BTreeMap<String, String>,
    /// Each vehicle's planned route.
    pub vehicles: Vec<PlannedRoute>,
}

/// One vehicle's planned route.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlannedRoute {
    /// The vehicle.
    pub agent: usize,
    /// Its start (and home) segment.
    pub start: String,
    /// Every segment it is to drive after its start, in order, home included.
    pub route: Vec<String>,
    /// When it is planned to reach the end of each, seconds since the fleet starts.
    pub times_s: Vec<f64>,
    /// Its planned time, seconds.
    pub time_s: f64,
}

/// Makes the plan of `scenario` into `out` (a folder being written): the result folder of the
/// planned episode and `plan.json`, the summary last.
pub fn make(scenario: &Scenario, out: &Path, painter: &dyn Painter) -> Result<(Summary, Plan)> {
    let wall = Instant::now();
    let region = scenario.region()?;
    let g = region.env_graph();
    let placed = scenario.fleet_draw(&region)?.onto(&region, &region)?;
    let prior = scenario.prior(scenario.traffic.model)?;
    let slowdown = prior.mean_slowdown(&g, scenario.traffic.seed)?;
    let traffic = match prior.traffic {
        marvin_core::traffic::EpisodeTraffic::None => "free flow".to_string(),
        t => format!("expected {t}"),
    };
    let setup = EpisodeSetup {
        starts: placed.starts.clone(),
        passes: placed.passes.clone(),
        congestion: Congestion {
            rho: slowdown.into_iter().map(density_of_slowdown).collect(),
            step_flows: Vec::new(),
        },
    };
    // No time limit: a plan longer than the scenario's `max_time_s` is still the plan, and
    // its statement says so.
    let env = Env::new(&g, setup)?
        .with_objective(scenario.fleet.objective)
        .with_prior(prior);
    let drive = Drive {
        region: &region,
        placed: &placed,
        traffic: "plan",
        wall,
    };
    marvin_base::progress::note(format!(
        "planning {} segments ({} passes) for {} vehicles under {}",
        region.len(),
        placed.passes.iter().map(|&p| u64::from(p)).sum::<u64>(),
        placed.starts.len(),
        scenario.fleet.objective
    ));
    let mut oracle = Oracle::new(scenario.seed);
    let mut summary = drive_episode(scenario, env, &drive, &mut oracle, out, painter)?;
    summary.policy = format!(
        "plan ({} with the pass counts known)",
        scenario.fleet.objective
    );
    summary.statement = plan_statement(scenario, &summary, &traffic);
    let plan = Plan {
        scenario: scenario.name.clone(),
        seed: scenario.seed,
        objective: scenario.fleet.objective,
        traffic,
        // The run's summary already holds the checksums of what was read.
        inputs: summary
            .inputs
            .iter()
            .filter(|(k, _)| PLAN_INPUTS.contains(&k.as_str()))
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect(),
        vehicles: summary
            .agents
            .iter()
            .map(|a| PlannedRoute {
                agent: a.agent,
                start: a.start.clone(),
                route: a.route.iter().skip(1).cloned().collect(),
                times_s: a.route_times_s.iter().skip(1).copied().collect(),
                time_s: a.time_s,
            })
            .collect(),
    };
    let text = serde_json::to_string_pretty(&plan)
        .map_err(|e| Error::Invalid(format!("writing {PLAN_FILE}: {e}")))?;
    write_atomic(&out.join(PLAN_FILE), text.as_bytes())?;
    super::result::write_summary(out, &summary)?;
    Ok((summary, plan))
}

fn plan_statement(scenario: &Scenario, s: &Summary, traffic: &str) -> String {
    let mut t = format!(
        "planned: all {} segments ({} passes) at {traffic} traffic; fleet {:.2} h, last vehicle \
         home after {:.2} h",
        s.segments, s.passes_needed, s.fleet_cost_h, s.makespan_h
    );
    let limit_h = scenario.traffic.max_time_s / 3600.0;
    if s.makespan_h > limit_h {
        let _ = write!(
            t,
            "; longer than the scenario's max_time_s ({limit_h:.2} h): a run of it stops first"
        );
    }
    t
}

/// The inputs whose checksums a plan keeps: what it was made from.
const PLAN_INPUTS: [&str; 2] = ["scenario", "network"];

/// The checksums a plan keeps of what it was made from: the scenario file and its network.
fn plan_inputs(scenario: &Scenario) -> Result<BTreeMap<String, String>> {
    let cwd = std::env::current_dir().map_err(|e| Error::io(Path::new("."), e))?;
    let mut inputs = scenario.inputs(&cwd)?;
    inputs.retain(|k, _| PLAN_INPUTS.contains(&k.as_str()));
    Ok(inputs)
}

impl Plan {
    /// The plan in `path`: a plan folder, or its `plan.json`.
    pub fn load(path: &Path) -> Result<(PathBuf, Plan)> {
        let file = if path.is_dir() {
            path.join(PLAN_FILE)
        } else {
            path.to_path_buf()
        };
        if !file.is_file() {
            return Err(Error::Invalid(format!(
                "{}: no {PLAN_FILE} there; a plan folder is what `marvin plan SCENARIO --out \
                 DIR` writes",
                path.display()
            )));
        }
        let text = marvin_base::fsutil::read_input(&file)?;
        let plan: Plan = serde_json::from_slice(&text).map_err(|e| {
            Error::Invalid(format!(
                "{}:{}:{}: not a plan: {e}",
                file.display(),
                e.line(),
                e.column()
            ))
        })?;
        Ok((file, plan))
    }

    /// Whether the plan was made for `scenario` as it is now: the same name, seed, objective,
    /// fleet and files; an error names what differs.
    pub fn check(&self, scenario: &Scenario, file: &Path) -> Result<()> {
        let differs = |what: &str, plan: String, now: String| {
            Err(Error::Invalid(format!(
                "{}: the plan was made for {what} {plan}, and {} has {now}; make the plan again \
                 with `marvin plan {}`",
                file.display(),
                scenario.file.display(),
                scenario.file.display()
            )))
        };
        if self.scenario != scenario.name {
            return differs("scenario", self.scenario.clone(), scenario.name.clone());
        }
        if self.seed != scenario.seed {
            return differs(
                "seed",
                format!("{} (run it with --seed {})", self.seed, self.seed),
                format!("seed {}", scenario.seed),
            );
        }
        if self.objective != scenario.fleet.objective {
            return differs(
                "objective",
                self.objective.to_string(),
                format!("objective {}", scenario.fleet.objective),
            );
        }
        if self.vehicles.len() != scenario.fleet.size {
            return differs(
                "a fleet of",
                format!("{} vehicles", self.vehicles.len()),
                format!("{}", scenario.fleet.size),
            );
        }
        let now = plan_inputs(scenario)?;
        for (key, sum) in &self.inputs {
            if now.get(key) != Some(sum) {
                return differs(
                    &format!("the {key} file with checksum"),
                    sum.clone(),
                    format!(
                        "a {key} file with checksum {}",
                        now.get(key).map_or("none", |s| s.as_str())
                    ),
                );
            }
        }
        Ok(())
    }

    /// Each vehicle's route as segment indices of `region` (the region a backend holds); the
    /// planned segments that region left out are passed over.
    pub fn queues(&self, region: &Region) -> Vec<VecDeque<usize>> {
        self.vehicles
            .iter()
            .map(|v| {
                v.route
                    .iter()
                    .filter_map(|k| region.by_key.get(k).copied())
                    .collect()
            })
            .collect()
    }
}

/// How far a followed run went from its plan (`summary.json`'s `follow`).
#[derive(Debug, Clone, Default, Serialize)]
pub struct FollowReport {
    /// The plan followed.
    pub plan: String,
    /// Decisions that took the next planned segment.
    pub followed: usize,
    /// Decisions that took a segment of a re-plan, where the plan could not be followed.
    pub replanned: usize,
    /// Re-plans made.
    pub replans: usize,
    /// Each vehicle's planned and driven time.
    pub vehicles: Vec<VehicleTimes>,
    /// Planned segments the run mapped.
    pub segments: usize,
    /// Of them, mapped by the vehicle the plan gave them.
    pub same_vehicle: usize,
    /// How much later than planned the segments were mapped, seconds (negative: earlier).
    pub delay_s: DelayStats,
}

/// One vehicle of a [`FollowReport`].
#[derive(Debug, Clone, Default, Serialize)]
pub struct VehicleTimes {
    /// The vehicle.
    pub agent: usize,
    /// Its planned time, seconds.
    pub planned_s: f64,
    /// Its time in the run, seconds.
    pub driven_s: f64,
}

/// The distribution of the segments' mapping delays.
#[derive(Debug, Clone, Default, Serialize)]
pub struct DelayStats {
    /// Mean.
    pub mean: f64,
    /// Median.
    pub median: f64,
    /// 90th percentile.
    pub p90: f64,
    /// Largest.
    pub max: f64,
}

/// Every pass of a run's vehicles: when it ended, by whom, on which segment of `region`.
fn run_passes(s: &Summary, region: &Region) -> Result<Vec<(f64, usize, usize)>> {
    let mut passes = Vec::new();
    for a in &s.agents {
        let steps = routes::steps(a, region, &s.traffic, s.warmup_s)?;
        for (k, st) in steps.iter().enumerate() {
            // The start counts as a pass; a segment the run ended inside does not.
            if k == 0 || st.driven_m > 0.0 {
                passes.push((st.exit_s, a.agent, st.seg));
            }
        }
    }
    Ok(passes)
}

/// Every pass of a plan's vehicles, as [`run_passes`] gives a run's.
fn plan_passes(plan: &Plan, region: &Region) -> Vec<(f64, usize, usize)> {
    let at = |k: &String| region.by_key.get(k).copied();
    plan.vehicles
        .iter()
        .flat_map(|v| {
            let start = at(&v.start).map(|s| (0.0, v.agent, s));
            let route = v
                .route
                .iter()
                .zip(&v.times_s)
                .filter_map(move |(k, &t)| at(k).map(|s| (t, v.agent, s)));
            start.into_iter().chain(route)
        })
        .collect()
}

/// When and by whom each segment was mapped (its last needed pass, `needed` by key) given every
/// pass made.
fn mapped_at(
    mut passes: Vec<(f64, usize, usize)>,
    needed: &BTreeMap<String, u32>,
    region: &Region,
) -> BTreeMap<String, (usize, f64)> {
    passes.sort_by(|x, y| x.0.total_cmp(&y.0).then(x.1.cmp(&y.1)));
    let mut left: Vec<u32> = region
        .segments
        .iter()
        .map(|seg| needed.get(&seg.key()).copied().unwrap_or(1))
        .collect();
    let mut out = BTreeMap::new();
    for (t, agent, v) in passes {
        if left[v] == 0 {
            continue;
        }
        left[v] -= 1;
        if left[v] == 0 {
            out.insert(region.segments[v].key(), (agent, t));
        }
    }
    out
}

/// The value at quantile `q` of sorted `xs` (nearest rank).
fn quantile(xs: &[f64], q: f64) -> f64 {
    if xs.is_empty() {
        return 0.0;
    }
    let k = ((q * xs.len() as f64).ceil() as usize).clamp(1, xs.len());
    xs[k - 1]
}

/// Compares a run that followed a plan with the plan: the report, and `follow.csv`'s text (one
/// row per planned segment: who was to map it and when, who did and when). `region` is the
/// scenario's whole region.
pub fn follow_report(
    plan_dir: &Path,
    plan: &Plan,
    run: &Summary,
    stats: FollowStats,
    region: &Region,
) -> Result<(FollowReport, String)> {
    let was = mapped_at(plan_passes(plan, region), &run.passes, region);
    let is = mapped_at(run_passes(run, region)?, &run.passes, region);
    let mut csv = String::from("segment,street,planned_agent,planned_s,agent,mapped_s,delay_s\n");
    let mut delays = Vec::new();
    let mut same = 0usize;
    for (key, &(pa, pt)) in &was {
        let street = region
            .by_key
            .get(key)
            .and_then(|&i| region.segments[i].name.clone())
            .unwrap_or_default()
            .replace(['"', ','], " ");
        match is.get(key) {
            Some(&(a, t)) => {
                delays.push(t - pt);
                same += usize::from(a == pa);
                let _ = writeln!(csv, "{key},{street},{pa},{pt:.1},{a},{t:.1},{:.1}", t - pt);
            }
            None => {
                let _ = writeln!(csv, "{key},{street},{pa},{pt:.1},,,");
            }
        }
    }
    let mean = delays.iter().sum::<f64>() / delays.len().max(1) as f64;
    delays.sort_by(f64::total_cmp);
    let delay_s = DelayStats {
        mean,
        median: quantile(&delays, 0.5),
        p90: quantile(&delays, 0.9),
        max: delays.last().copied().unwrap_or(0.0),
    };
    let vehicles = plan
        .vehicles
        .iter()
        .zip(&run.agents)
        .map(|(p, r)| VehicleTimes {
            agent: p.agent,
            planned_s: p.time_s,
            driven_s: r.time_s,
        })
        .collect();
    let report = FollowReport {
        plan: plan_dir.display().to_string(),
        followed: stats.followed,
        replanned: stats.replanned,
        replans: stats.plans,
        vehicles,
        segments: delays.len(),
        same_vehicle: same,
        delay_s,
    };
    Ok((report, csv))
}
