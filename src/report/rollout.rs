//! Report section 11: the rollout planner against the re-planner — its quality against its
//! effort (worlds W, candidates k, solver iterations) and its time per decision against graph
//! size.

use super::experiments::{evaluate, not_run, section, EvalSpec, Evaluated, CHART_SIZE};
use super::{Ctx, Section};
use crate::error::Result;
use crate::eval;
use crate::viz::chart::{Chart, Curve, Draw};
use indicatif::ProgressBar;

/// Worlds of the W sweep; `rollout` alone is the default (8).
const WORLDS: [usize; 5] = [1, 2, 4, 8, 16];

/// The other effort variants, beside the defaults (k = 3, near = 1, it = 100).
const VARIANTS: [&str; 4] = [
    "rollout:k=1:near=0",
    "rollout:k=5:near=2",
    "rollout:it=0",
    "rollout:it=300",
];

/// The settings of the time-per-decision curve: (label, size bound, agents).
const SIZES: [(&str, usize, usize); 3] = [
    ("n ≤ 25, 2 agents", 25, 2),
    ("n ≤ 50, 2 agents", 50, 2),
    ("n ≤ 100, 5 agents", 100, 5),
];

fn worlds_method(w: usize) -> String {
    if w == 8 {
        "rollout".into()
    } else {
        format!("rollout:w={w}")
    }
}

/// Paired difference against re-planning, as a share of re-planning's mean cost.
fn paired_pct(e: &Evaluated, method: &str) -> Option<(f64, f64)> {
    let r = e.report.as_ref()?;
    let base = r.methods.iter().find(|m| m.name == "replan")?.mean_cost_h;
    let p = r.paired.iter().find(|p| p.name == method)?;
    (base > 0.0).then(|| (p.mean_diff_h / base * 100.0, p.ci95_h / base * 100.0))
}

/// The section: evaluate the effort sweep and the timing buckets, draw both charts, then
/// write the Markdown tables.
pub fn section_rollout(ctx: &Ctx<'_>) -> Result<Section> {
    let bar = ctx.bar("rollout");
    let effort = evaluate_effort(ctx, &bar)?;
    let Some(report) = &effort.report else {
        return Ok(not_run(
            effort
                .skipped
                .clone()
                .unwrap_or_else(|| "no evaluation".into()),
        ));
    };
    let sizes = evaluate_sizes(ctx, &bar)?;
    bar.finish_and_clear();

    let quality = "rollout-worlds.png";
    draw_worlds_chart(ctx, &effort, quality)?;
    let speed = "rollout-time.png";
    draw_time_chart(ctx, &sizes, speed)?;

    let mut md = intro(ctx, &effort, quality);
    md.push_str(&effort_table(&effort, report));
    md.push_str(&sizes_table(&sizes, speed));
    let data = serde_json::json!({ "effort": effort, "sizes": sizes });
    Ok(section(md, vec![quality.into(), speed.into()], data))
}

/// The methods of the timing curve: the two re-planners and the default rollout.
const TIMING_METHODS: [&str; 3] = ["replan", "replan-expected", "rollout"];

/// The effort sweep: both re-planners, every world count and every effort variant, on the
/// small setting, so that each is paired with re-planning on the same episodes.
fn evaluate_effort(ctx: &Ctx<'_>, bar: &ProgressBar) -> Result<Evaluated> {
    let mut names: Vec<String> = vec!["replan".into(), "replan-expected".into()];
    names.extend(WORLDS.iter().map(|&w| worlds_method(w)));
    names.extend(VARIANTS.iter().map(|v| v.to_string()));
    let methods: Vec<&str> = names.iter().map(String::as_str).collect();
    evaluate(
        ctx,
        &EvalSpec {
            label: "n ≤ 25, 2 agents".into(),
            max_size: 25,
            agents: 2,
            methods: &methods,
            passes: "uniform:3".into(),
            episodes: Some(ctx.sizes.sweep_episodes),
            iterations: None,
            objective: ctx.cfg.objective,
            pool: None,
        },
        bar,
    )
}

/// One evaluation per size bucket of [`SIZES`], for the time per decision against graph size.
fn evaluate_sizes(ctx: &Ctx<'_>, bar: &ProgressBar) -> Result<Vec<Evaluated>> {
    let mut sizes = Vec::new();
    for (label, max_size, agents) in SIZES {
        sizes.push(evaluate(
            ctx,
            &EvalSpec {
                label: label.into(),
                max_size,
                agents,
                methods: &TIMING_METHODS,
                passes: "uniform:3".into(),
                episodes: Some(ctx.sizes.runtime_episodes),
                iterations: None,
                objective: ctx.cfg.objective,
                pool: None,
            },
            bar,
        )?);
    }
    Ok(sizes)
}

/// Cost against re-planning by worlds per decision, with expected-cost re-planning as a flat
/// line for scale.
fn draw_worlds_chart(ctx: &Ctx<'_>, effort: &Evaluated, file: &str) -> Result<()> {
    let pts: Vec<(f64, f64)> = WORLDS
        .iter()
        .filter_map(|&w| paired_pct(effort, &worlds_method(w)).map(|(d, _)| (w as f64, d)))
        .collect();
    let mut curves = vec![Curve::new("rollout (k = 3, 100 iterations)", pts)];
    if let Some((d, _)) = paired_pct(effort, "replan-expected") {
        let flat = WORLDS.iter().map(|&w| (w as f64, d)).collect();
        curves.push(Curve::new("re-planning, expected costs", flat));
    }
    Chart {
        markers: true,
        ..Chart::new(
            "cost against re-planning, paired, by worlds per decision (n ≤ 25, 2 agents)",
            "worlds W",
            "% against re-planning",
            curves,
        )
    }
    .write_png(&ctx.cfg.out.join(file), CHART_SIZE)
}

/// Time per decision against the mean segments of each size bucket, on a log scale (floored
/// at a microsecond so that the log stays finite).
fn draw_time_chart(ctx: &Ctx<'_>, sizes: &[Evaluated], file: &str) -> Result<()> {
    let speed_curves: Vec<Curve> = TIMING_METHODS
        .iter()
        .map(|&m| {
            let pts = sizes
                .iter()
                .filter_map(|e| {
                    let r = e.report.as_ref()?;
                    let row = r.methods.iter().find(|x| x.name == m)?;
                    Some((r.mean_segments, row.ms_per_decision.max(1e-3)))
                })
                .collect();
            Curve::new(m, pts)
        })
        .collect();
    Chart {
        log_y: true,
        markers: true,
        ..Chart::new(
            "time per decision against graph size",
            "segments (mean of the bucket)",
            "ms per decision (log)",
            speed_curves,
        )
    }
    .write_png(&ctx.cfg.out.join(file), CHART_SIZE)
}

/// What the rollout planner does and how it is measured, followed by the worlds chart.
fn intro(ctx: &Ctx<'_>, effort: &Evaluated, quality: &str) -> String {
    format!(
        "{} · n ≤ 25, 2 agents, uniform:3 passes, macro traffic, objective {}. The rollout \
         planner samples W worlds from the posterior of what the fleet has not seen, scores \
         its candidates (the worlds' own first moves, at most k, plus the nearest unmapped \
         segment) by a short solver run on each world's remainder, and picks the cheapest mean. \
         Its closing solve takes the place of a rollout horizon: every candidate is followed \
         by the whole remainder. Paired with re-planning on the same episodes; time per \
         decision is wall-clock over all decisions, with episodes running in parallel on this \
         machine's {} rayon threads.\n\n![worlds]({quality})\n\n",
        ctx.caption(&effort.episodes()),
        ctx.cfg.objective,
        rayon::current_num_threads()
    )
}

/// The paired difference and its interval as a cell, or a dash where there is none.
fn paired_cell(e: &Evaluated, method: &str) -> String {
    match paired_pct(e, method) {
        Some((d, ci)) => format!("{d:+.1}% ± {ci:.1}"),
        None => "–".into(),
    }
}

/// One row per method of the effort sweep: cost, paired difference, time per decision.
fn effort_table(effort: &Evaluated, report: &eval::Report) -> String {
    let mut md = String::from(
        "| method | cost (h) | against re-planning | ms / decision |\n|---|---|---|---|\n",
    );
    for row in &report.methods {
        let paired = paired_cell(effort, &row.name);
        md.push_str(&format!(
            "| `{}` | {:.3} ± {:.3} | {paired} | {:.2} |\n",
            row.name, row.mean_cost_h, row.ci95_h, row.ms_per_decision
        ));
    }
    md
}

/// The time chart and one row per size bucket and method; a bucket not run says why.
fn sizes_table(sizes: &[Evaluated], speed: &str) -> String {
    let mut md = format!(
        "\n![time per decision]({speed})\n\n| setting | segments | method | ms / decision | \
         against re-planning | episodes |\n|---|---|---|---|---|---|\n"
    );
    for e in sizes {
        let Some(r) = &e.report else {
            md.push_str(&format!(
                "| {} | – | – | not run: {} | – | – |\n",
                e.label,
                e.skipped.as_deref().unwrap_or("no evaluation")
            ));
            continue;
        };
        for row in &r.methods {
            let paired = paired_cell(e, &row.name);
            md.push_str(&format!(
                "| {} | {:.1} | `{}` | {:.2} | {paired} | {} |\n",
                e.label, r.mean_segments, row.name, row.ms_per_decision, row.episodes
            ));
        }
    }
    md
}
