//! `marvin run`: run scenario files (SUMO co-simulation or the macroscopic model) into result
//! folders. Several scenarios run as separate processes, since libsumo allows one simulation per
//! process.

use anyhow::Context;
use clap::{Args, ValueEnum};
use marvin::policy::Method;
use marvin::run::{RunOptions, RunResult};
use marvin::scenario::{Backend, Scenario};
use marvin::sumo::ReadMode;
use std::path::PathBuf;
use std::process::Command;

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Read {
    /// One getter per vehicle inside the per-step bridge call.
    Poll,
    /// libsumo subscriptions.
    Subscribe,
}

#[derive(Debug, Args)]
pub struct RunArgs {
    /// Scenario files (`scenarios/<city>.toml`).
    #[arg(required = true)]
    scenarios: Vec<PathBuf>,
    /// Traffic model: sumo, macro or none (default: the scenario's).
    #[arg(long)]
    traffic: Option<Backend>,
    /// Result folder (default: the scenario's `output.dir`, else `runs/<name>`); with several
    /// scenarios, one sub-folder per scenario.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Also print the summary JSON to stdout.
    #[arg(long)]
    json: bool,
    /// Scenarios run at once (separate processes).
    #[arg(long, default_value_t = 1)]
    jobs: usize,
    /// Override the scenario's seed (pass counts, starts, background traffic).
    #[arg(long)]
    seed: Option<u64>,
    /// How fleet vehicles are read from SUMO each step.
    #[arg(long, value_enum, default_value = "poll")]
    read: Read,
    /// Override SUMO's time-to-teleport, seconds.
    #[arg(long)]
    time_to_teleport: Option<f64>,
    /// Override the scenario's objective (`[fleet] objective`): paper, fleet-hours or
    /// makespan.
    #[arg(long)]
    objective: Option<marvin::objective::Objective>,
    /// Override what a SUMO run's fleet expects of the segments it has not driven
    /// (`traffic.expect`): free-flow or learned (the travel-time model in the models folder,
    /// docs/design.md §12).
    #[arg(long)]
    expect: Option<marvin::scenario::Expect>,
    /// Override the scenario's policy (`[policy] name`): a baseline or a learned method, so
    /// that one scenario file runs every method (a learned one on a window of the city with
    /// :window=N, e.g. marvin-rl:window=64, docs/design.md §8).
    #[arg(long)]
    policy: Option<Method>,
    /// Weights file for a learned --policy (relative to the current folder); without it the
    /// method's file for the objective in the models folder (--models).
    #[arg(long)]
    weights: Option<PathBuf>,
    /// Folder of the default weights of a learned policy (default: $MARVIN_MODELS, else
    /// models/ of marvin's project).
    #[arg(long)]
    models: Option<PathBuf>,
    /// Drive the plan in this folder (what `marvin plan` wrote) instead of a policy,
    /// re-planning only where it cannot be followed; the summary's `follow` and follow.csv
    /// say how far traffic moved the run from the plan's times.
    /// The run takes the plan's objective unless --objective is given; a plan made with
    /// --seed is followed with the same --seed.
    #[arg(long, conflicts_with_all = ["policy", "weights"])]
    follow: Option<PathBuf>,
}

/// Loads a scenario with the command line's seed and objective in place of the file's.
fn load_scenario(
    path: &std::path::Path,
    seed: Option<u64>,
    objective: Option<marvin::objective::Objective>,
) -> anyhow::Result<Scenario> {
    let mut sc = Scenario::load(path)?;
    if let Some(s) = seed {
        sc.override_seed(s);
    }
    if let Some(o) = objective {
        sc.fleet.objective = o;
    }
    Ok(sc)
}

pub fn run(a: RunArgs) -> anyhow::Result<()> {
    super::check_jobs(a.jobs)?;
    if a.scenarios.len() > 1 {
        if a.follow.is_some() {
            anyhow::bail!("--follow drives one plan: give one scenario file");
        }
        return run_many(&a);
    }
    let path = &a.scenarios[0];
    let follow = match &a.follow {
        Some(dir) => Some(marvin::scenario::plan::Plan::load(dir)?),
        None => None,
    };
    // A followed plan is judged by its own objective unless the command line says other.
    let objective = a.objective.or(follow.as_ref().map(|(_, p)| p.objective));
    let mut sc = load_scenario(path, a.seed, objective)?;
    if let Some(e) = a.expect {
        sc.traffic.expect = e;
    }
    sc.override_policy(a.policy.as_ref(), a.weights.as_deref())?;
    sc.models.clone_from(&a.models);
    if let Some(t) = a.time_to_teleport {
        marvin::scenario::check_time_to_teleport(t)?;
    }
    let backend = a.traffic.unwrap_or(sc.traffic.model);
    let out = sc.output_dir(a.out.as_deref());
    let opts = RunOptions {
        read: match a.read {
            Read::Poll => ReadMode::Poll,
            Read::Subscribe => ReadMode::Subscribe,
        },
        time_to_teleport_s: a.time_to_teleport,
        progress: !marvin::progress::quiet(),
        follow,
        ..RunOptions::new(&out, &marvin::viz::Plotters)
    };
    let summary = match marvin::run::run(&sc, backend, &opts)
        .with_context(|| format!("running {}", path.display()))?
    {
        RunResult::Ended(summary) => summary,
        RunResult::Aborted(e) => {
            return Err(crate::cli::Unfinished {
                code: marvin::process::EXIT_ABORTED,
                message: format!(
                    "{}: the run aborted: {e}; what was mapped is in {}",
                    path.display(),
                    out.display()
                ),
            }
            .into())
        }
    };
    if a.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        println!(
            "{}: {} — coverage {:.1}%, fleet {:.3} h, makespan {:.3} h ({}), {} teleports, real-time factor {:.0}x; results in {}",
            sc.name,
            summary.statement,
            100.0 * summary.coverage,
            summary.fleet_cost_h,
            summary.makespan_h,
            sc.fleet.objective,
            summary.teleports,
            summary.real_time_factor,
            out.display()
        );
        if let Some(f) = &summary.follow {
            print!("{}", follow_table(f));
        }
    }
    if summary.status != "complete" {
        return Err(crate::cli::Unfinished {
            code: marvin::process::EXIT_UNFINISHED,
            message: format!(
                "{}: the run ended unfinished ({}): {}",
                path.display(),
                summary.status,
                summary.statement
            ),
        }
        .into());
    }
    Ok(())
}

/// The plan beside the run: each vehicle's planned and driven hours, how many decisions left
/// the plan, and how late the segments were mapped.
fn follow_table(f: &marvin::scenario::plan::FollowReport) -> String {
    use std::fmt::Write;
    let mut t = format!(
        "followed {}: {} decisions on the plan, {} re-planned ({} re-plans); {} of {} segments \
         mapped by the planned vehicle\nsegments mapped later than planned by: median {:.0} s, \
         p90 {:.0} s, max {:.0} s\n\n| vehicle | planned h | driven h | change |\n|---|---|---|---|\n",
        f.plan,
        f.followed,
        f.replanned,
        f.replans,
        f.same_vehicle,
        f.segments,
        f.delay_s.median,
        f.delay_s.p90,
        f.delay_s.max
    );
    for v in &f.vehicles {
        let change = if v.planned_s > 0.0 {
            format!("{:+.1}%", 100.0 * (v.driven_s / v.planned_s - 1.0))
        } else {
            "-".into()
        };
        let _ = writeln!(
            t,
            "| {} | {:.3} | {:.3} | {change} |",
            v.agent,
            v.planned_s / 3600.0,
            v.driven_s / 3600.0
        );
    }
    t
}

#[derive(Debug, Args)]
pub struct PlanArgs {
    /// The scenario file.
    scenario: PathBuf,
    /// Plan folder (default: the scenario's result folder with `-plan` after its name).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Override the scenario's seed (its draw of starts and pass counts).
    #[arg(long)]
    seed: Option<u64>,
    /// Override the scenario's objective: paper, fleet-hours or makespan.
    #[arg(long)]
    objective: Option<marvin::objective::Objective>,
    /// Also print the plan's summary JSON to stdout.
    #[arg(long)]
    json: bool,
}

pub fn plan(a: PlanArgs) -> anyhow::Result<()> {
    let sc = load_scenario(&a.scenario, a.seed, a.objective)?;
    let out = match &a.out {
        Some(o) => o.clone(),
        None => sc.sibling_dir("-plan"),
    };
    let summary = marvin::run::plan(&sc, &out, &marvin::viz::Plotters)
        .with_context(|| format!("planning {}", a.scenario.display()))?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
        return Ok(());
    }
    println!(
        "{}: {}; plan in {}\ndrive it with: marvin run {} --follow {}",
        sc.name,
        summary.statement,
        out.display(),
        a.scenario.display(),
        out.display()
    );
    Ok(())
}

/// The result folder of each scenario of a several-scenario run, checked before any starts:
/// two scenarios never share one, and each may be written.
fn check_many_outputs(a: &RunArgs) -> anyhow::Result<()> {
    let mut seen: Vec<(PathBuf, &PathBuf)> = Vec::new();
    for p in &a.scenarios {
        let sc = Scenario::load(p)?;
        let out = match &a.out {
            Some(o) => o.join(out_name(p)),
            None => sc.output_dir(None),
        };
        if let Some((_, first)) = seen.iter().find(|(o, _)| *o == out) {
            anyhow::bail!(
                "{} and {} would both write {}; give the scenario files different names (or \
                 `[output] dir`s), or run them one at a time with their own --out",
                first.display(),
                p.display(),
                out.display()
            );
        }
        marvin::fsutil::check_output(
            &out,
            &marvin::scenario::result::FOLDER,
            &[p.as_path(), sc.network_path().as_path()],
        )?;
        seen.push((out, p));
    }
    Ok(())
}

/// The sub-folder of `--out` that one scenario of a several-scenario run writes.
fn out_name(scenario: &std::path::Path) -> PathBuf {
    scenario.file_stem().map(PathBuf::from).unwrap_or_default()
}

fn run_many(a: &RunArgs) -> anyhow::Result<()> {
    check_many_outputs(a)?;
    let exe = std::env::current_exe().context("finding the marvin binary")?;
    let commands = a
        .scenarios
        .iter()
        .map(|p| child_command(&exe, a, p))
        .collect();
    // Each child's output is printed whole when it ends, so two never interleave.
    let mut failed = Vec::new();
    let mut unfinished = Vec::new();
    marvin::process::pool(commands, a.jobs, |i, out| {
        let p = a.scenarios[i].display().to_string();
        match out {
            Ok(out) => {
                use std::io::Write;
                let _ = std::io::stdout().write_all(&out.stdout);
                let _ = std::io::stderr().write_all(&out.stderr);
                match out.status.code() {
                    Some(0) => {}
                    Some(
                        code @ (marvin::process::EXIT_UNFINISHED | marvin::process::EXIT_ABORTED),
                    ) => unfinished.push((code, p)),
                    _ => failed.push(p),
                }
            }
            Err(e) => {
                eprintln!("{p}: cannot start a run: {e}");
                failed.push(p);
            }
        }
    });
    if !failed.is_empty() {
        anyhow::bail!("{} scenario(s) failed: {}", failed.len(), failed.join(", "));
    }
    if let Some(&(code, _)) = unfinished.iter().max() {
        let names: Vec<&str> = unfinished.iter().map(|(_, p)| p.as_str()).collect();
        return Err(crate::cli::Unfinished {
            code,
            message: format!(
                "{} scenario(s) ended unfinished or aborted: {}",
                names.len(),
                names.join(", ")
            ),
        }
        .into());
    }
    Ok(())
}

/// The `marvin run` command line of one scenario of a `--jobs` run: every option of this one.
fn child_command(exe: &std::path::Path, a: &RunArgs, scenario: &PathBuf) -> Command {
    let mut cmd = Command::new(exe);
    cmd.arg("run").arg(scenario);
    if let Some(t) = a.traffic {
        cmd.arg("--traffic").arg(t.name());
    }
    if let Some(o) = &a.out {
        cmd.arg("--out").arg(o.join(out_name(scenario)));
    }
    if let Some(s) = a.seed {
        cmd.arg("--seed").arg(s.to_string());
    }
    cmd.arg("--read").arg(match a.read {
        Read::Poll => "poll",
        Read::Subscribe => "subscribe",
    });
    if let Some(t) = a.time_to_teleport {
        cmd.arg("--time-to-teleport").arg(t.to_string());
    }
    if let Some(o) = a.objective {
        cmd.arg("--objective").arg(o.name());
    }
    if let Some(e) = a.expect {
        cmd.arg("--expect").arg(e.to_string());
    }
    if let Some(p) = &a.policy {
        cmd.arg("--policy").arg(p.to_string());
    }
    if let Some(w) = &a.weights {
        cmd.arg("--weights").arg(w);
    }
    if let Some(m) = &a.models {
        cmd.arg("--models").arg(m);
    }
    if a.json {
        cmd.arg("--json");
    }
    // Children never print progress: their stderr is shown whole when they end.
    cmd.arg("--quiet");
    cmd
}

#[derive(Debug, Args)]
pub struct CompareArgs {
    /// First result folder (or its summary.json), e.g. the `--traffic macro` run.
    a: PathBuf,
    /// Second result folder, e.g. the `--traffic sumo` run of the same scenario.
    b: PathBuf,
    /// Also write the table to this file: as JSON when it ends in `.json` (and as Markdown
    /// beside it, with `.md`), else as Markdown (and as JSON beside it, with `.json`).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Print JSON instead of the table.
    #[arg(long)]
    json: bool,
}

pub fn compare(a: CompareArgs) -> anyhow::Result<()> {
    let c = marvin::scenario::compare::compare(&a.a, &a.b)?;
    let md = c.markdown();
    let json = serde_json::to_string_pretty(&c)?;
    if let Some(out) = &a.out {
        // The two files never share a name, whatever extension `out` has.
        let (md_path, json_path) = if out.extension().is_some_and(|e| e == "json") {
            (out.with_extension("md"), out.clone())
        } else {
            (out.clone(), out.with_extension("json"))
        };
        marvin::fsutil::write_atomic(&md_path, md.as_bytes())?;
        marvin::fsutil::write_atomic(&json_path, json.as_bytes())?;
    }
    if a.json {
        println!("{json}");
    } else {
        print!("{md}");
    }
    Ok(())
}
