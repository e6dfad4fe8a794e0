//! The dataset experiments of the report (Table 1, Table 3, the agents and K sweeps, load
//! balance, runtime) and the dispatch to the others.

use super::{paper, Ctx, Section};
use crate::dataset::Split;
use crate::env::{Env, EpisodeSetup, Execution};
use crate::error::{Error, Result};
use crate::eval::{self, EpisodeTraffic, MethodRow, Setting};
use crate::model::{Marvin, ModelConfig};
use crate::objective::Objective;
use crate::policy::{Method, NoNetworks};
use crate::viz::chart::{Chart, Curve, Draw};
use indicatif::ProgressBar;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::time::Instant;

/// Size of the report's charts, pixels.
pub(super) const CHART_SIZE: (u32, u32) = (900, 520);

/// The four settings of Table 1: (label, size bound, agents).
pub const SETTINGS: [(&str, usize, usize); 4] = [
    ("n ≤ 25, 1 agent", 25, 1),
    ("n ≤ 25, 2 agents", 25, 2),
    ("n ≤ 50, 2 agents", 50, 2),
    ("n ≤ 100, 5 agents", 100, 5),
];

/// Methods of Table 1, in the paper's order.
pub const TABLE1_METHODS: [&str; 11] = [
    "oracle",
    "random",
    "greedy",
    "replan-rounds",
    "replan",
    "replan-expected",
    "rollout",
    "gvin",
    "gat",
    "marvin-il",
    "marvin-rl",
];

/// One evaluation of the report: the eval report, or why there is none, and the methods that
/// could not run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Evaluated {
    /// Setting label.
    pub label: String,
    /// The evaluation, if it ran.
    pub report: Option<eval::Report>,
    /// Why it did not run.
    pub skipped: Option<String>,
    /// Methods without a row and why.
    pub missing: Vec<(String, String)>,
}

impl Evaluated {
    /// The row of a method.
    pub fn row(&self, name: &str) -> Option<&MethodRow> {
        self.report
            .as_ref()
            .and_then(|r| r.methods.iter().find(|m| m.name == name))
    }

    /// Episodes run ("–" if none).
    pub fn episodes(&self) -> String {
        self.report
            .as_ref()
            .and_then(|r| r.methods.first())
            .map_or("–".into(), |m| m.episodes.to_string())
    }
}

/// Options of one evaluation.
pub struct EvalSpec<'m> {
    /// Label.
    pub label: String,
    /// Test bucket bound.
    pub max_size: usize,
    /// Fleet size.
    pub agents: usize,
    /// Methods (baselines or pool names).
    pub methods: &'m [&'m str],
    /// Pass distribution.
    pub passes: String,
    /// Episodes (`None`: one per graph).
    pub episodes: Option<usize>,
    /// Value iterations override of the learned methods.
    pub iterations: Option<usize>,
    /// What the methods are judged by.
    pub objective: Objective,
    /// The learned methods, if not the report's own pool.
    pub pool: Option<&'m super::Pool>,
}

/// Runs one evaluation on the test split; a missing bucket or a fleet too large for the graphs
/// is recorded as skipped, not an error, so one absent bucket does not sink the report.
pub fn evaluate(ctx: &Ctx<'_>, spec: &EvalSpec<'_>, bar: &ProgressBar) -> Result<Evaluated> {
    let pool = spec.pool.unwrap_or(&ctx.pool);
    let mut missing = Vec::new();
    let mut methods = Vec::new();
    for &m in spec.methods {
        let method: Method = m.parse()?;
        if !method.supports(spec.objective) {
            missing.push((m.to_string(), format!("not under {}", spec.objective)));
        } else if !method.is_learned() || pool.nets.contains_key(m) {
            methods.push(method);
        } else {
            let why = pool
                .why_missing(m)
                .unwrap_or_else(|| format!("no weights for {m}"));
            missing.push((m.to_string(), why));
        }
    }
    let mut out = Evaluated {
        label: spec.label.clone(),
        report: None,
        skipped: None,
        missing,
    };
    if methods.is_empty() {
        out.skipped = Some("none of its methods has weights".into());
        return Ok(out);
    }
    let graphs = match eval::select_graphs(ctx.ds, Split::Test, spec.max_size) {
        Ok(g) => g,
        Err(Error::Invalid(m)) => {
            out.skipped = Some(m);
            return Ok(out);
        }
        Err(e) => return Err(e),
    };
    let smallest = graphs.iter().map(|g| g.len()).min().unwrap_or(0);
    if smallest < spec.agents {
        out.skipped = Some(format!(
            "{} agents do not fit the smallest graph of the bucket ({smallest} segments)",
            spec.agents
        ));
        return Ok(out);
    }
    let setting = Setting {
        dataset: ctx.cfg.dataset.display().to_string(),
        split: Split::Test,
        max_size: spec.max_size,
        agents: spec.agents,
        methods,
        passes: spec.passes.clone(),
        traffic: EpisodeTraffic::Macro,
        episodes: spec.episodes,
        seed: ctx.cfg.seed,
        objective: spec.objective,
    };
    let factory = |method: &Method, seed: u64| pool.policy(method, seed, spec.iterations);
    bar.set_message(spec.label.clone());
    out.report = Some(eval::run_with(ctx.ds, &setting, &factory, bar)?);
    Ok(out)
}

/// The objective of a Table 1 experiment id (`None` for the other experiments).
pub fn table1_objective(id: &str) -> Option<Objective> {
    match id {
        "table1" => Some(Objective::Paper),
        "table1-fleet-hours" => Some(Objective::FleetHours),
        "table1-makespan" => Some(Objective::Makespan),
        _ => None,
    }
}

/// Runs experiment `id`; `done` holds the sections finished before it.
pub fn run_one(ctx: &Ctx<'_>, id: &str, done: &[Section]) -> Result<Section> {
    match id {
        "table1" | "table1-fleet-hours" | "table1-makespan" => {
            table1(ctx, table1_objective(id).unwrap_or_default())
        }
        "table3" => table3(ctx),
        "agents" => agents(ctx),
        "iterations" => iterations(ctx),
        "comm" => super::variants::comm(ctx),
        "accuracy" => super::variants::accuracy(ctx),
        "tsp" => super::tsp::section(ctx),
        "gini" => gini(ctx, done),
        "runtime" => runtime(ctx),
        "city" => super::city::section(ctx),
        "rollout" => super::rollout::section_rollout(ctx),
        other => Err(Error::Invalid(format!("unknown experiment {other:?}"))),
    }
}

/// An empty section with a body.
pub fn section(markdown: String, images: Vec<String>, data: serde_json::Value) -> Section {
    Section {
        id: String::new(),
        title: String::new(),
        fingerprint: String::new(),
        not_run: None,
        markdown,
        images,
        data,
        seconds: 0.0,
    }
}

/// A section that says why it was not run.
pub fn not_run(why: String) -> Section {
    Section {
        not_run: Some(why),
        ..section(String::new(), Vec::new(), serde_json::Value::Null)
    }
}

fn to_json<T: Serialize>(v: &T) -> serde_json::Value {
    serde_json::to_value(v).unwrap_or(serde_json::Value::Null)
}

fn display_name(m: &str) -> String {
    match m {
        "replan-rounds" => "re-planning in rounds (paper: LKH3)".into(),
        "replan" => "re-planning when a vehicle is done (ours)".into(),
        "replan-expected" => "re-planning, expected costs".into(),
        "rollout" => "rollout on sampled worlds".into(),
        "marvin-il" => "MARVIN IL".into(),
        "marvin-rl" => "MARVIN RL".into(),
        "gvin" => "GVIN".into(),
        "gat" => "GAT".into(),
        m if m.starts_with("trained-") => format!("{} (report-trained)", &m[8..]),
        m => m.to_string(),
    }
}

fn graphs_line(e: &Evaluated) -> String {
    match &e.report {
        Some(r) => format!(
            "{} test graphs ({:.1} segments on average), passes {}, traffic {:?}",
            r.graphs, r.mean_segments, r.setting.passes, r.setting.traffic
        ),
        None => String::new(),
    }
}

/// Table 1 under one objective; the paper's columns stand only beside `paper`, the protocol
/// its numbers were measured under.
fn table1(ctx: &Ctx<'_>, objective: Objective) -> Result<Section> {
    let bar = ctx.bar("table 1");
    let mut all = Vec::new();
    let with_paper = objective == Objective::Paper;
    // Each objective's own weights where they exist (models/<objective>/).
    let own = &ctx.table1_pools[&objective];
    let mut md = table1_intro(objective, own);
    for (k, &(label, max_size, agents)) in SETTINGS.iter().enumerate() {
        let e = evaluate(
            ctx,
            &EvalSpec {
                label: label.into(),
                max_size,
                agents,
                methods: &TABLE1_METHODS,
                passes: "uniform:3".into(),
                episodes: ctx.sizes.episodes,
                iterations: None,
                objective,
                pool: Some(own),
            },
            &bar,
        )?;
        md.push_str(&table1_setting(ctx, &e, label, k, with_paper));
        all.push(e);
    }
    Ok(section(md, Vec::new(), to_json(&all)))
}

/// The objective, what its cost measures, and where each learned network came from.
fn table1_intro(objective: Objective, own: &super::Pool) -> String {
    format!(
        "Objective **{objective}**: {}. Cost is {}; every row also gives fleet-hours and \
         makespan. Learned methods: {}.\n\n",
        objective.describe(),
        match objective {
            Objective::Makespan => "the time until the last vehicle is home",
            _ => "the fleet's total travel time",
        },
        super::TABLE1_LEARNED
            .iter()
            .map(|m| format!("{} {}", display_name(m), own.origin(m)))
            .collect::<Vec<_>>()
            .join("; ")
    )
}

/// One setting (the `k`th of [`SETTINGS`]): its heading and caption, then the table with
/// the paper's columns where the objective is the paper's, then the paired differences.
fn table1_setting(ctx: &Ctx<'_>, e: &Evaluated, label: &str, k: usize, with_paper: bool) -> String {
    let mut md = format!("### {label}\n\n");
    md.push_str(&format!("{}\n\n", ctx.caption(&e.episodes())));
    if let Some(why) = &e.skipped {
        md.push_str(&format!("**Not run:** {why}\n\n"));
    } else {
        md.push_str(&format!("{}.\n\n", graphs_line(e)));
    }
    md.push_str(
        "| method | cost (h) | ± 95% CI | gap | fleet-hours | makespan (h) | Gini | runtime (ms) | episodes |",
    );
    if with_paper {
        md.push_str(&format!(
            " {0} cost | {0} gap | {0} runtime |",
            paper::LABEL
        ));
    }
    md.push('\n');
    md.push_str("|---|---|---|---|---|---|---|---|---|");
    md.push_str(if with_paper { "---|---|---|\n" } else { "\n" });
    for m in TABLE1_METHODS {
        md.push_str(&table1_row(e, m, k, with_paper));
    }
    md.push_str(&table1_paired(e));
    md.push('\n');
    md
}

/// A method's row: our numbers (or why it has none), then the paper's for setting `k`.
fn table1_row(e: &Evaluated, m: &str, k: usize, with_paper: bool) -> String {
    let ours = match (e.row(m), e.missing.iter().find(|x| x.0 == m)) {
        (Some(r), _) => format!(
            "{:.3} | {:.3} | {} | {:.3} | {:.3} | {:.3} | {:.2} | {}",
            r.mean_cost_h,
            r.ci95_h,
            r.gap.map_or("–".into(), |g| format!("{:.1}%", g * 100.0)),
            r.mean_fleet_hours,
            r.mean_makespan_h,
            r.gini,
            r.runtime_ms,
            r.episodes
        ),
        (None, Some((_, why))) => format!("{why} | – | – | – | – | – | – | –"),
        (None, None) => "not run | – | – | – | – | – | – | –".into(),
    };
    let mut md = format!("| {} | {ours} |", display_name(m));
    if with_paper {
        let p = paper::table1(m).map(|t| t[k]);
        let pcols = p.map_or("– | – | –".into(), |(c, g, r)| {
            format!("{c:.2} | {g:.1}% | {r}")
        });
        md.push_str(&format!(" {pcols} |"));
    }
    md.push('\n');
    md
}

/// The paired differences against re-planning, as shares of its mean cost, on one line
/// under the table (random left out: its gap says enough); nothing where it did not run.
fn table1_paired(e: &Evaluated) -> String {
    let mut md = String::new();
    let Some(r) = &e.report else {
        return md;
    };
    let parts: Vec<String> = r
        .paired
        .iter()
        .filter_map(|p| {
            let base = e.row(&p.reference).map_or(0.0, |m| m.mean_cost_h);
            (base > 0.0 && p.name != "random").then(|| {
                format!(
                    "{} {:+.1}% ± {:.1} against re-planning (paired)",
                    display_name(&p.name),
                    p.mean_diff_h / base * 100.0,
                    p.ci95_h / base * 100.0
                )
            })
        })
        .collect();
    if !parts.is_empty() {
        md.push_str(&format!("\n{}", parts.join(" · ")));
    }
    md.push('\n');
    md
}

fn table3(ctx: &Ctx<'_>) -> Result<Section> {
    let bar = ctx.bar("table 3");
    let methods = ["oracle", "replan", "marvin-rl", "marvin-il"];
    let mut all = Vec::new();
    for p in &ctx.sizes.passes {
        all.push(evaluate(
            ctx,
            &EvalSpec {
                label: p.clone(),
                max_size: 25,
                agents: 2,
                methods: &methods,
                passes: p.clone(),
                episodes: Some(ctx.sizes.sweep_episodes),
                iterations: None,
                objective: ctx.cfg.objective,
                pool: None,
            },
            &bar,
        )?);
    }
    let eps = all.first().map_or("–".into(), Evaluated::episodes);
    let mut md = format!(
        "{} · n ≤ 25, 2 agents, cost in hours (± 95% CI); every distribution at test time only, \
         the networks were trained on uniform:3.\n\n",
        ctx.caption(&format!("{eps} per distribution"))
    );
    md.push_str(&format!(
        "| passes | oracle | re-planning | MARVIN RL | MARVIN IL | {0} oracle | {0} LKH3 | {0} RL | {0} IL |\n",
        paper::LABEL
    ));
    md.push_str("|---|---|---|---|---|---|---|---|---|\n");
    for e in &all {
        let cells: Vec<String> = methods
            .iter()
            .map(|m| match (e.row(m), &e.skipped) {
                (Some(r), _) => format!("{:.3} ± {:.3}", r.mean_cost_h, r.ci95_h),
                (None, Some(why)) => format!("not run: {why}"),
                (None, None) => ctx.pool.why_missing(m).unwrap_or_else(|| "not run".into()),
            })
            .collect();
        let p = paper::table3(&e.label).map_or("– | – | – | –".into(), |t| {
            t.map(|x| format!("{x:.2}")).join(" | ")
        });
        md.push_str(&format!("| {} | {} | {p} |\n", e.label, cells.join(" | ")));
    }
    Ok(section(md, Vec::new(), to_json(&all)))
}

/// MARVIN methods of a sweep: the shipped ones, plus the report-trained one when no shipped
/// MARVIN exists (so that a quick report still draws a learned curve, labelled as such).
fn marvin_methods(ctx: &Ctx<'_>) -> Vec<&'static str> {
    let mut m = vec!["marvin-rl", "marvin-il"];
    if !m.iter().any(|n| ctx.pool.nets.contains_key(*n))
        && ctx.pool.nets.contains_key("trained-marvin")
    {
        m.push("trained-marvin");
    }
    m
}

/// One sweep: evaluations over x values, a table and a plot.
struct Sweep {
    x_name: &'static str,
    xs: Vec<usize>,
    evals: Vec<Evaluated>,
}

fn sweep_markdown(ctx: &Ctx<'_>, s: &Sweep, methods: &[&str], plot: &str, what: &str) -> String {
    let eps = s.evals.first().map_or("–".into(), Evaluated::episodes);
    let mut md = format!("{} · {what}\n\n", ctx.caption(&format!("{eps} per point")));
    md.push_str(&format!("![{}]({plot})\n\n", s.x_name));
    md.push_str(&format!("| {} |", s.x_name));
    for m in methods {
        md.push_str(&format!(" {} |", display_name(m)));
    }
    md.push('\n');
    md.push_str(&format!("|---|{}\n", "---|".repeat(methods.len())));
    for (x, e) in s.xs.iter().zip(&s.evals) {
        md.push_str(&format!("| {x} |"));
        for m in methods {
            let cell = match (e.row(m), &e.skipped) {
                (Some(r), _) => format!("{:.3} ± {:.3}", r.mean_cost_h, r.ci95_h),
                (None, Some(why)) => format!("not run: {why}"),
                (None, None) => ctx.pool.why_missing(m).unwrap_or_else(|| "not run".into()),
            };
            md.push_str(&format!(" {cell} |"));
        }
        md.push('\n');
    }
    md
}

fn curves(s: &Sweep, methods: &[&str]) -> Vec<Curve> {
    methods
        .iter()
        .filter_map(|m| {
            let pts: Vec<(f64, f64)> =
                s.xs.iter()
                    .zip(&s.evals)
                    .filter_map(|(&x, e)| e.row(m).map(|r| (x as f64, r.mean_cost_h)))
                    .collect();
            (!pts.is_empty()).then(|| Curve::new(display_name(m), pts))
        })
        .collect()
}

/// One sweep point per x (n ≤ 25, uniform:3 passes, the sweep's episode count), drawn to
/// `plot` and tabulated: the shared body of the agents and K sweeps.
#[allow(clippy::too_many_arguments)]
fn sweep_section(
    ctx: &Ctx<'_>,
    bar: &ProgressBar,
    (x_name, xs): (&'static str, &[usize]),
    methods: &[&str],
    point: impl Fn(usize) -> (String, usize, Option<usize>),
    (plot, title, xlabel): (&str, &str, &str),
    what: &str,
) -> Result<Section> {
    let mut s = Sweep {
        x_name,
        xs: xs.to_vec(),
        evals: Vec::new(),
    };
    for &x in xs {
        let (label, agents, iterations) = point(x);
        s.evals.push(evaluate(
            ctx,
            &EvalSpec {
                label,
                max_size: 25,
                agents,
                methods,
                passes: "uniform:3".into(),
                episodes: Some(ctx.sizes.sweep_episodes),
                iterations,
                objective: ctx.cfg.objective,
                pool: None,
            },
            bar,
        )?);
    }
    let chart = Chart {
        markers: true,
        ..Chart::new(title, xlabel, "fleet cost (h)", curves(&s, methods))
    };
    chart.write_png(&ctx.cfg.out.join(plot), CHART_SIZE)?;
    let md = sweep_markdown(ctx, &s, methods, plot, what);
    Ok(section(md, vec![plot.into()], to_json(&s.evals)))
}

fn agents(ctx: &Ctx<'_>) -> Result<Section> {
    let bar = ctx.bar("agents");
    let mut methods = vec!["replan"];
    methods.extend(marvin_methods(ctx));
    sweep_section(
        ctx,
        &bar,
        ("agents", &ctx.sizes.agents),
        &methods,
        |k| (format!("{k} agents"), k, None),
        (
            "agents.png",
            &format!(
                "fleet cost against fleet size (n ≤ 25, {})",
                ctx.test_cities
            ),
            "agents",
        ),
        "n ≤ 25, uniform:3 passes, fleet cost in hours (± 95% CI). The paper (their data) \
         reports MARVIN RL's cost rising only marginally with the fleet and staying below LKH3.",
    )
}

fn iterations(ctx: &Ctx<'_>) -> Result<Section> {
    let bar = ctx.bar("K sweep");
    let mut methods = marvin_methods(ctx);
    methods.push("gvin");
    if !ctx.pool.nets.contains_key("gvin") && ctx.pool.nets.contains_key("trained-gvin") {
        methods.push("trained-gvin");
    }
    sweep_section(
        ctx,
        &bar,
        ("K", &ctx.sizes.iterations),
        &methods,
        |k| (format!("K = {k}"), 2, Some(k)),
        (
            "iterations.png",
            "fleet cost against value iterations K at evaluation (n ≤ 25, 2 agents)",
            "value iterations K",
        ),
        "n ≤ 25, 2 agents; the networks were trained with K = 5. The paper (their data) finds \
         MARVIN improving up to K = 10.",
    )
}

fn gini(ctx: &Ctx<'_>, done: &[Section]) -> Result<Section> {
    let Some(t1) = done
        .iter()
        .find(|s| s.id == "table1" && s.not_run.is_none())
    else {
        return Ok(not_run("Table 1 was not run".into()));
    };
    let evals: Vec<Evaluated> = serde_json::from_value(t1.data.clone())
        .map_err(|e| Error::Invalid(format!("table1.json does not hold Table 1 results: {e}")))?;
    let Some(e) = evals.iter().find(|e| e.label == SETTINGS[1].0) else {
        return Ok(not_run("Table 1 has no n ≤ 25 / 2 agents setting".into()));
    };
    let mut md = format!(
        "{} · n ≤ 25, 2 agents (the episodes of Table 1). Gini coefficient of the two agents' \
         travel times: 0 is a perfectly even split, 0.5 one agent doing everything (the \
         min-sum oracle often leaves a vehicle at home: an idle vehicle costs nothing).\n\n",
        ctx.caption(&e.episodes())
    );
    if let Some(why) = &e.skipped {
        md.push_str(&format!("**Not run:** {why}\n\n"));
    }
    md.push_str(&format!(
        "| method | Gini mean | Gini max | episodes | {0} mean | {0} max |\n|---|---|---|---|---|---|\n",
        paper::LABEL
    ));
    for m in TABLE1_METHODS {
        let p = if m.starts_with("marvin") {
            format!("{} | {}", paper::GINI.0, paper::GINI.1)
        } else {
            "– | –".into()
        };
        let ours = match e.row(m) {
            Some(r) => format!("{:.3} | {:.3} | {}", r.gini, r.gini_max, r.episodes),
            None => format!(
                "{} | – | –",
                ctx.pool.why_missing(m).unwrap_or_else(|| "not run".into())
            ),
        };
        md.push_str(&format!("| {} | {ours} | {p} |\n", display_name(m)));
    }
    let rows: Vec<&MethodRow> = TABLE1_METHODS.iter().filter_map(|m| e.row(m)).collect();
    Ok(section(md, Vec::new(), to_json(&rows)))
}

#[derive(Debug, Clone, Serialize, Deserialize)]
struct RuntimePoint {
    n: usize,
    method: String,
    runtime_ms: f64,
    cost_h: f64,
    episodes: usize,
}

/// Runtime against graph size: re-planning and MARVIN on synthetic graphs of each size,
/// timed per whole episode, then the chart and the table.
fn runtime(ctx: &Ctx<'_>) -> Result<Section> {
    let bar = ctx.bar("runtime");
    let (mname, model, origin) = runtime_model(ctx)?;
    let passes: crate::env::passes::PassDist = "uniform:3".parse()?;
    let traffic = EpisodeTraffic::Macro.model();
    let sizes = &ctx.sizes.runtime_sizes;
    bar.set_length((sizes.len() * ctx.sizes.runtime_episodes) as u64);
    let mut points = Vec::new();
    for &n in sizes {
        let acc = runtime_size(ctx, n, &model, &mname, passes, traffic.as_ref(), &bar)?;
        let m = ctx.sizes.runtime_episodes.max(1) as f64;
        for (k, name) in ["re-planning", mname.as_str()].iter().enumerate() {
            points.push(RuntimePoint {
                n,
                method: (*name).to_string(),
                runtime_ms: acc[k].0 / m,
                cost_h: acc[k].1 / m,
                episodes: ctx.sizes.runtime_episodes,
            });
        }
    }
    bar.finish_and_clear();
    let plot = "runtime.png";
    draw_runtime_chart(ctx, &points, &mname, plot)?;
    let md = runtime_markdown(ctx, &points, &mname, &origin, plot);
    Ok(section(md, vec![plot.into()], to_json(&points)))
}

/// The MARVIN network to time, its name and origin. Runtime does not depend on the weights'
/// values, so an untrained network is a fair stand-in when no trained one exists (and is
/// labelled so).
fn runtime_model(ctx: &Ctx<'_>) -> Result<(String, Marvin, String)> {
    Ok(match ctx.pool.best_marvin() {
        Some((name, net)) => (name.to_string(), net.model.clone(), ctx.pool.origin(name)),
        None => (
            "marvin (untrained)".to_string(),
            Marvin::new(
                ModelConfig::default(),
                candle_core::DType::F32,
                &candle_core::Device::Cpu,
            )?,
            "untrained weights (runtime does not depend on the weights' values)".to_string(),
        ),
    })
}

/// Sums of (episode ms, cost h) over the episodes of size `n`, for re-planning (0) and
/// MARVIN (1), both on the same graph and draw of each episode.
fn runtime_size(
    ctx: &Ctx<'_>,
    n: usize,
    model: &Marvin,
    mname: &str,
    passes: crate::env::passes::PassDist,
    traffic: &dyn crate::traffic::TrafficModel,
    bar: &ProgressBar,
) -> Result<[(f64, f64); 2]> {
    let mut acc = [(0.0, 0.0); 2];
    for e in 0..ctx.sizes.runtime_episodes {
        let seed = ctx.cfg.seed ^ ((n as u64) << 20) ^ e as u64;
        let g = crate::env::graph::synthetic(n, seed);
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed);
        let setup = EpisodeSetup::draw(&g, 2, passes, traffic, &mut rng)?;
        for (k, acc) in acc.iter_mut().enumerate() {
            let mut p: Box<dyn crate::policy::Policy> = if k == 0 {
                Method::Replan.build(seed, &NoNetworks)?
            } else {
                Box::new(crate::model::MarvinPolicy::new(
                    model.clone(),
                    crate::model::PolicyOptions {
                        name: mname.to_string(),
                        seed,
                        ..Default::default()
                    },
                ))
            };
            let t = Instant::now();
            let r = Env::new(&g, setup.clone())?
                .with_objective(ctx.cfg.objective)
                .run(p.as_mut(), Execution::Async)?;
            acc.0 += t.elapsed().as_secs_f64() * 1e3;
            acc.1 += r.cost_h;
        }
        bar.inc(1);
    }
    Ok(acc)
}

/// Runtime per episode against segments, one curve per method, on a log scale.
fn draw_runtime_chart(
    ctx: &Ctx<'_>,
    points: &[RuntimePoint],
    mname: &str,
    plot: &str,
) -> Result<()> {
    let cs: Vec<Curve> = ["re-planning", mname]
        .iter()
        .map(|name| {
            let pts = points
                .iter()
                .filter(|p| p.method == *name)
                .map(|p| (p.n as f64, p.runtime_ms))
                .collect();
            Curve::new(*name, pts)
        })
        .collect();
    let chart = Chart {
        log_y: true,
        markers: true,
        ..Chart::new(
            "runtime per episode against graph size (2 agents)",
            "segments",
            "ms per episode (log)",
            cs,
        )
    };
    chart.write_png(&ctx.cfg.out.join(plot), CHART_SIZE)
}

/// The setting and what is timed, the chart, and one row per size and method.
fn runtime_markdown(
    ctx: &Ctx<'_>,
    points: &[RuntimePoint],
    mname: &str,
    origin: &str,
    plot: &str,
) -> String {
    let mut md = format!(
        "Synthetic ring-with-chords street graphs (not the test city), 2 agents, uniform:3 \
         passes, macro traffic · episodes: {} per size · seed {} · MARVIN: `{mname}`, {origin}. \
         Wall-clock time of a whole episode (all decisions, planning included) on this \
         machine's {} rayon threads; the paper (their data) finds MARVIN much faster than LKH3 \
         above 100 nodes.\n\n![runtime]({plot})\n\n",
        ctx.sizes.runtime_episodes,
        ctx.cfg.seed,
        rayon::current_num_threads()
    );
    md.push_str("| segments | method | runtime (ms) | cost (h) |\n|---|---|---|---|\n");
    for p in points {
        md.push_str(&format!(
            "| {} | {} | {:.1} | {:.3} |\n",
            p.n, p.method, p.runtime_ms, p.cost_h
        ));
    }
    md
}
