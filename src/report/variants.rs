//! The network variants of the ablations: the communication modules (attention, mean, max,
//! none) and the value-iteration designs (GVIN, GAT, no LSTM, full) of paper Table 6.
//!
//! Shipped weights are used when a whole group is shipped; otherwise, with `--train-epochs N`,
//! the report trains every variant of the group by imitation (same data, seed and budget, so
//! the comparison inside the group is fair) into `OUT/trained/` and labels them report-trained.

use super::experiments::{evaluate, not_run, section, EvalSpec, Evaluated};
use super::{paper, Ctx, Pool, ReportConfig, Section};
use crate::dataset::{GraphRecord, Split};
use crate::env::graph::EnvGraph;
use crate::env::{Env, Execution};
use crate::error::Result;
use crate::eval::EpisodeTraffic;
use crate::model::{Comm, MarvinPolicy, ModelConfig, PolicyOptions, Variant};
use crate::policy::Policy;
use crate::train::{self, cache, Mode, TrainConfig};
use indicatif::ProgressBar;
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;
use std::path::PathBuf;

/// One variant: report name, network shape, and the shipped method name holding its weights.
struct Spec {
    name: &'static str,
    variant: Variant,
    comm: Comm,
    shipped: &'static str,
}

const COMM: [Spec; 4] = [
    Spec {
        name: "marvin",
        variant: Variant::Marvin,
        comm: Comm::Att,
        shipped: "marvin-il",
    },
    Spec {
        name: "comm-mean",
        variant: Variant::Marvin,
        comm: Comm::Mean,
        shipped: "comm-mean",
    },
    Spec {
        name: "comm-max",
        variant: Variant::Marvin,
        comm: Comm::Max,
        shipped: "comm-max",
    },
    Spec {
        name: "comm-none",
        variant: Variant::Marvin,
        comm: Comm::None,
        shipped: "comm-none",
    },
];

const VI: [Spec; 4] = [
    Spec {
        name: "gvin",
        variant: Variant::Gvin,
        comm: Comm::Att,
        shipped: "gvin",
    },
    Spec {
        name: "gat",
        variant: Variant::Gat,
        comm: Comm::Att,
        shipped: "gat",
    },
    Spec {
        name: "nolstm",
        variant: Variant::Nolstm,
        comm: Comm::Att,
        shipped: "nolstm",
    },
    Spec {
        name: "marvin",
        variant: Variant::Marvin,
        comm: Comm::Att,
        shipped: "marvin-il",
    },
];

/// Where the report trains a variant: one folder per dataset (by its identity), so that
/// weights trained on a dataset since regenerated are never taken for the current one's.
fn trained_dir(cfg: &ReportConfig, name: &str, dataset: &str) -> PathBuf {
    let dataset = dataset.strip_prefix("crc32:").unwrap_or(dataset);
    cfg.out
        .join("trained")
        .join(format!("{name}-e{}-d{dataset}", cfg.train_epochs))
}

/// Loads the shipped variant weights and trains the missing groups (`--train-epochs`).
pub fn prepare(cfg: &ReportConfig, pool: &mut Pool, bar: &ProgressBar) -> Result<()> {
    for s in COMM.iter().chain(VI.iter()) {
        pool.add(
            s.shipped,
            &crate::model::learned::default_weights(&cfg.models, s.shipped),
            false,
        )?;
    }
    if cfg.train_epochs == 0 {
        return Ok(());
    }
    let mut todo: Vec<&Spec> = Vec::new();
    for group in [&COMM, &VI] {
        if group.iter().any(|s| !pool.nets.contains_key(s.shipped)) {
            for s in group.iter() {
                if !todo.iter().any(|t| t.name == s.name) {
                    todo.push(s);
                }
            }
        }
    }
    let dataset = crate::dataset::identity(&cfg.dataset)?;
    for s in todo {
        let dir = trained_dir(cfg, s.name, &dataset);
        let best = dir.join("best.safetensors");
        if !best.exists() {
            bar.set_message(format!("training {} ({} epochs)", s.name, cfg.train_epochs));
            let tc = TrainConfig {
                mode: Mode::Il,
                dataset: cfg.dataset.clone(),
                out: dir.clone(),
                epochs: cfg.train_epochs,
                batch: if cfg.quick { 4 } else { 50 },
                agents: 2,
                model: ModelConfig {
                    variant: s.variant,
                    comm: s.comm,
                    seed: cfg.seed,
                    // As the shipped MARVIN weights are trained (models/README.md).
                    retire: true,
                    ..ModelConfig::default()
                },
                seed: cfg.seed,
                val_episodes: 0,
                checkpoint_every: cfg.train_epochs.clamp(1, 50),
                train_graphs: Some(if cfg.quick { 8 } else { 2000 }),
                objective: cfg.objective,
                ..TrainConfig::default()
            };
            // A checkpoint left by an interrupted report is continued, not restarted.
            train::train(
                &tc,
                train::Launch::ResumeOrStart,
                &ProgressBar::hidden(),
                &crate::viz::Plotters,
            )?;
        }
        pool.add(&format!("trained-{}", s.name), &best, true)?;
    }
    Ok(())
}

/// The pool names of a group: all shipped if all are, else all report-trained if all are,
/// else whatever each variant has.
fn members(pool: &Pool, group: &[Spec]) -> Vec<(String, String)> {
    let shipped = group.iter().all(|s| pool.nets.contains_key(s.shipped));
    let trained = group
        .iter()
        .all(|s| pool.nets.contains_key(&format!("trained-{}", s.name)));
    group
        .iter()
        .map(|s| {
            let t = format!("trained-{}", s.name);
            let name = if shipped {
                s.shipped.to_string()
            } else if trained || pool.nets.contains_key(&t) {
                t
            } else {
                s.shipped.to_string()
            };
            (s.name.to_string(), name)
        })
        .collect()
}

/// Section 5: fleet cost with each communication module.
pub fn comm(ctx: &Ctx<'_>) -> Result<Section> {
    let m = members(&ctx.pool, &COMM);
    if m.iter().all(|(_, n)| !ctx.pool.nets.contains_key(n)) {
        return Ok(not_run(format!(
            "no weights for any communication variant ({}); pass --train-epochs N to train them",
            m.iter()
                .map(|(_, n)| ctx.pool.why_missing(n).unwrap_or_else(|| n.clone()))
                .collect::<Vec<_>>()
                .join("; ")
        )));
    }
    let mut names: Vec<&str> = vec!["oracle"];
    names.extend(m.iter().map(|(_, n)| n.as_str()));
    let bar = ctx.bar("comm");
    let e: Evaluated = evaluate(
        ctx,
        &EvalSpec {
            label: "n ≤ 25, 2 agents".into(),
            max_size: 25,
            agents: 2,
            methods: &names,
            passes: "uniform:3".into(),
            episodes: Some(ctx.sizes.sweep_episodes),
            iterations: None,
            objective: ctx.cfg.objective,
            pool: None,
        },
        &bar,
    )?;
    let mut md = format!(
        "{} · n ≤ 25, 2 agents, uniform:3 passes.\n\n",
        ctx.caption(&e.episodes())
    );
    if let Some(why) = &e.skipped {
        md.push_str(&format!("**Not run:** {why}\n\n"));
    }
    md.push_str("| communication | weights | cost (h) | ± 95% CI | gap to oracle |\n|---|---|---|---|---|\n");
    let label = |v: &str| match v {
        "marvin" => "attention (MARVIN)",
        "comm-mean" => "mean",
        "comm-max" => "max",
        _ => "none",
    };
    for (v, n) in &m {
        let cells = match e.row(n) {
            Some(r) => format!(
                "{:.3} | {:.3} | {}",
                r.mean_cost_h,
                r.ci95_h,
                r.gap.map_or("–".into(), |g| format!("{:.1}%", g * 100.0))
            ),
            None => "– | – | –".into(),
        };
        md.push_str(&format!(
            "| {} | {} | {cells} |\n",
            label(v),
            ctx.pool.origin(n)
        ));
    }
    md.push_str(
        "\nThe paper (their data, Fig. 3d) finds attention best, ahead of mean, max and no \
         communication.\n",
    );
    if ctx.pool.nets.get(&m[0].1).is_some_and(|n| n.report_trained) {
        md.push_str(&format!(
            "\nAll four were **trained by the report** ({} epochs of imitation on a subset): a \
             smoke test of the pipeline, not a finding.\n",
            ctx.cfg.train_epochs
        ));
    }
    Ok(section(
        md,
        Vec::new(),
        serde_json::to_value(&e).unwrap_or_default(),
    ))
}

/// Teacher forcing with the oracle's tours, counting how often the network's argmax agrees.
struct Forced {
    inner: MarvinPolicy,
    teacher: Vec<VecDeque<usize>>,
    hits: usize,
    total: usize,
}

impl Policy for Forced {
    fn name(&self) -> &str {
        "forced"
    }
    fn reset(&mut self, env: &Env<'_>) -> Result<()> {
        self.inner.reset(env)
    }
    fn act(&mut self, env: &Env<'_>, agent: usize) -> Result<Option<usize>> {
        let target = self
            .teacher
            .get_mut(agent)
            .and_then(|q| crate::policy::next_unmapped(env, q));
        let Some(t) = target else {
            // The teacher's tour is done: the agent retires, as in imitation training.
            return Ok(None);
        };
        // The network decides (and prepares its message) on the teacher's state.
        let pred = self.inner.act(env, agent)?;
        self.total += 1;
        if pred == Some(t) {
            self.hits += 1;
        }
        Ok(Some(t))
    }
    fn observe(&mut self, env: &Env<'_>, agent: usize) {
        self.inner.observe(env, agent);
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
struct AccuracyRow {
    variant: String,
    method: String,
    accuracy: Option<f64>,
    decisions: usize,
}

/// Section 6: action-prediction accuracy of the value-iteration designs on held-out graphs.
pub fn accuracy(ctx: &Ctx<'_>) -> Result<Section> {
    let m = members(&ctx.pool, &VI);
    if m.iter().all(|(_, n)| !ctx.pool.nets.contains_key(n)) {
        return Ok(not_run(
            "no weights for any value-iteration variant (gvin, gat, nolstm, marvin-il); pass \
             --train-epochs N to train them"
                .into(),
        ));
    }
    let (split, graphs) = accuracy_graphs(ctx);
    let solved = solve_oracle(ctx, &graphs)?;
    let envs: Vec<EnvGraph> = graphs.iter().map(|g| EnvGraph::from_record(g)).collect();
    let mut rows = Vec::new();
    for (v, n) in &m {
        rows.push(accuracy_row(ctx, v, n, &envs, &solved)?);
    }
    let md = accuracy_markdown(ctx, &rows, graphs.len(), split);
    Ok(section(
        md,
        Vec::new(),
        serde_json::to_value(&rows).unwrap_or_default(),
    ))
}

/// The graphs to score on: validation graphs are unseen in training; tiny datasets may have
/// none, then test ones. At most `accuracy_graphs` of them, of 2 to 25 segments.
fn accuracy_graphs<'d>(ctx: &Ctx<'d>) -> (Split, Vec<&'d GraphRecord>) {
    let (split, graphs) = if ctx.ds.split(Split::Val).is_empty() {
        (Split::Test, ctx.ds.split(Split::Test))
    } else {
        (Split::Val, ctx.ds.split(Split::Val))
    };
    let graphs: Vec<_> = graphs
        .iter()
        .filter(|g| g.len() <= 25 && g.len() >= 2)
        .take(ctx.sizes.accuracy_graphs)
        .collect();
    (split, graphs)
}

/// The oracle's solution of each graph (2 agents, uniform:3 passes), whose tours the
/// networks are held to.
fn solve_oracle(ctx: &Ctx<'_>, graphs: &[&GraphRecord]) -> Result<Vec<cache::Solved>> {
    let passes = "uniform:3".parse()?;
    let bar = ctx.bar("accuracy");
    bar.set_length(graphs.len() as u64);
    let mut solved = Vec::new();
    for (i, g) in graphs.iter().enumerate() {
        solved.push(cache::solve_instance(
            g,
            2,
            passes,
            (EpisodeTraffic::Macro, ctx.cfg.objective),
            train::mix(ctx.cfg.seed, 0xacc, 0),
            i,
        )?);
        bar.inc(1);
    }
    bar.finish_and_clear();
    Ok(solved)
}

/// Variant `v`'s share of decisions that match the oracle over all graphs, the oracle's tours
/// forced; no accuracy where method `n` has no weights.
fn accuracy_row(
    ctx: &Ctx<'_>,
    v: &str,
    n: &str,
    envs: &[EnvGraph],
    solved: &[cache::Solved],
) -> Result<AccuracyRow> {
    let Some(net) = ctx.pool.nets.get(n) else {
        return Ok(AccuracyRow {
            variant: v.to_string(),
            method: n.to_string(),
            accuracy: None,
            decisions: 0,
        });
    };
    let (mut hits, mut total) = (0, 0);
    for (g, s) in envs.iter().zip(solved) {
        let mut p = Forced {
            inner: MarvinPolicy::new(net.model.clone(), PolicyOptions::default()),
            teacher: s.teacher().into_iter().map(VecDeque::from).collect(),
            hits: 0,
            total: 0,
        };
        Env::new(g, s.setup())?
            .with_objective(ctx.cfg.objective)
            .run(&mut p, Execution::Sync)?;
        hits += p.hits;
        total += p.total;
    }
    Ok(AccuracyRow {
        variant: v.to_string(),
        method: n.to_string(),
        accuracy: (total > 0).then(|| hits as f64 / total as f64),
        decisions: total,
    })
}

/// What is measured, then one row per variant with its parts, its weights' origin and the
/// paper's figure.
fn accuracy_markdown(ctx: &Ctx<'_>, rows: &[AccuracyRow], n_graphs: usize, split: Split) -> String {
    let mut md = format!(
        "{} · {} {:?} graphs of the dataset (n ≤ 25), 2 agents, uniform:3 passes: the share \
         of decisions where the network's argmax equals the oracle's next target, with the \
         oracle's tours forced (synchronous execution, as in imitation training).\n\n",
        ctx.caption(&format!("{n_graphs} graphs")),
        n_graphs,
        split
    );
    md.push_str(&format!(
        "| variant | attention | dense adj. | LSTM | weights | accuracy | decisions | {} |\n|---|---|---|---|---|---|---|---|\n",
        paper::LABEL
    ));
    for r in rows {
        let (a, d, l) = match r.variant.as_str() {
            "gvin" => ("", "", ""),
            "gat" => ("✓", "", ""),
            "nolstm" => ("✓", "✓", ""),
            _ => ("✓", "✓", "✓"),
        };
        md.push_str(&format!(
            "| {} | {a} | {d} | {l} | {} | {} | {} | {} |\n",
            r.variant,
            ctx.pool.origin(&r.method),
            r.accuracy
                .map_or("–".into(), |x| format!("{:.1}%", x * 100.0)),
            r.decisions,
            paper::table6(&r.variant).map_or("–".into(), |x| format!("{x}%"))
        ));
    }
    md
}
