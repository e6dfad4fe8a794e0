//! Section 10: a fleet mapping a whole city region under MARVIN (paper Fig. 1 and the value
//! maps of its appendix): routes coloured by vehicle, and one agent's value function at three
//! moments of the run.

use super::experiments::{self, not_run};
use super::{Ctx, Section};
use crate::env::{Env, EpisodeSetup, Execution};
use crate::error::Result;
use crate::graph::road::RoadOptions;
use crate::model::{MarvinPolicy, PolicyOptions};
use crate::policy::Policy;
use crate::scenario::{Region, RegionSpec};
use crate::traffic::{MacroModel, TrafficModel};
use crate::viz::map::{render, ImageFormat, Line, MapSpec, Marker};
use plotters::style::RGBColor;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// What agent 0 saw at one moment: its scores and which segments were mapped.
struct Snapshot {
    decision: usize,
    mapped_share: f64,
    scores: Vec<f32>,
    mapped: Vec<bool>,
    position: usize,
}

/// MARVIN with snapshots of agent 0's value map when the unmapped share first falls to each
/// threshold.
struct Snapping {
    inner: MarvinPolicy,
    thresholds: Vec<f64>,
    snaps: Vec<Snapshot>,
    decisions: usize,
}

impl Policy for Snapping {
    fn name(&self) -> &str {
        self.inner.name()
    }
    fn reset(&mut self, env: &Env<'_>) -> Result<()> {
        self.inner.reset(env)
    }
    fn act(&mut self, env: &Env<'_>, agent: usize) -> Result<Option<usize>> {
        self.decisions += 1;
        let n = env.graph().n;
        let unmapped = env.unmapped_count() as f64 / n as f64;
        if agent == 0 && self.thresholds.first().is_some_and(|&t| unmapped <= t) {
            self.thresholds.remove(0);
            let (scores, _) = self.inner.scores(env, 0)?;
            self.snaps.push(Snapshot {
                decision: self.decisions,
                mapped_share: 1.0 - unmapped,
                scores,
                mapped: (0..n).map(|v| env.is_mapped(v)).collect(),
                position: env.position(0),
            });
        }
        self.inner.act(env, agent)
    }
    fn observe(&mut self, env: &Env<'_>, agent: usize) {
        self.inner.observe(env, agent);
    }
}

/// Distinct colours for `k` vehicles.
fn vehicle_colors(k: usize) -> Vec<RGBColor> {
    (0..k)
        .map(|i| crate::viz::map::distinct_color(i, k))
        .collect()
}

/// Blue (low) to red (high).
fn heat(x: f64) -> RGBColor {
    let x = x.clamp(0.0, 1.0);
    RGBColor(
        (40.0 + 215.0 * x) as u8,
        (60.0 + 80.0 * (1.0 - (2.0 * x - 1.0).abs())) as u8,
        (220.0 * (1.0 - x)) as u8,
    )
}

#[derive(Debug, Clone, Serialize, Deserialize)]
struct CityData {
    city: String,
    segments: usize,
    vehicles: usize,
    method: String,
    cost_h: f64,
    gini: f64,
    decisions: usize,
    snapshots: Vec<(usize, f64)>,
}

/// Section 10 of the report.
pub fn section(ctx: &Ctx<'_>) -> Result<Section> {
    let cfg = ctx.cfg;
    let path = cfg.networks.join(format!("{}.osm.pbf", cfg.city));
    if !path.exists() {
        return Ok(not_run(format!("no city extract {}", path.display())));
    }
    let Some((mname, net)) = ctx.pool.best_marvin() else {
        return Ok(not_run(format!(
            "no MARVIN weights ({}), and none trained by the report",
            ctx.pool
                .why_missing("marvin-rl")
                .unwrap_or_else(|| "marvin-rl".into())
        )));
    };
    let bar = ctx.bar("city");
    bar.set_message(format!("importing {}", cfg.city));
    let g = crate::graph::import(&path, RoadOptions::default())?;
    let spec = RegionSpec {
        bbox: None,
        segments: Some(ctx.sizes.city_segments),
        seed: Some(cfg.seed.wrapping_add(1)),
    };
    let region = Region::from_spec(&g, &spec, &path)?;
    let eg = region.env_graph();
    let vehicles = ctx.sizes.city_vehicles.min(eg.n);
    let starts = region.starts(&[], vehicles, cfg.seed)?;
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0xc17);
    let dist: crate::env::passes::PassDist = "uniform:3".parse()?;
    let passes = (0..eg.n).map(|_| dist.sample(&mut rng)).collect();
    let congestion = MacroModel::default().congestion(&eg, &mut rng)?;
    let setup = EpisodeSetup {
        starts: starts.clone(),
        passes,
        congestion,
    };
    bar.set_message(format!(
        "{} vehicles on {} segments of {}",
        vehicles, eg.n, cfg.city
    ));
    let mut policy = Snapping {
        inner: MarvinPolicy::new(
            net.model.clone(),
            PolicyOptions {
                name: mname.to_string(),
                seed: cfg.seed,
                ..PolicyOptions::default()
            },
        ),
        thresholds: vec![1.0, 2.0 / 3.0, 1.0 / 3.0],
        snaps: Vec::new(),
        decisions: 0,
    };
    let r = Env::new(&eg, setup)?
        .with_objective(ctx.cfg.objective)
        .run(&mut policy, Execution::Async)?;
    bar.finish_and_clear();

    let geom = |i: usize| -> Vec<[f64; 2]> {
        region.segments[i]
            .geometry
            .iter()
            .map(|&p| region.projection.project(p))
            .collect()
    };
    let base = |c: RGBColor| -> Vec<Line> {
        (0..eg.n)
            .map(|i| Line {
                points: geom(i),
                color: c,
                width: 1,
            })
            .collect()
    };
    let colors = vehicle_colors(vehicles);
    let mut lines = base(RGBColor(215, 215, 215));
    for (a, route) in r.routes.iter().enumerate() {
        for &v in route {
            lines.push(Line {
                points: geom(v),
                color: colors[a],
                width: 2,
            });
        }
    }
    let markers = starts
        .iter()
        .enumerate()
        .map(|(a, &s)| Marker {
            at: middle(&geom(s)),
            color: colors[a],
            radius: 5,
            label: None,
        })
        .collect();
    let routes_png = "city-routes.png";
    render(
        &MapSpec {
            title: format!(
                "{}: {} vehicles under {} ({} segments)",
                cfg.city, vehicles, mname, eg.n
            ),
            subtitle: format!(
                "routes coloured by vehicle, starts dotted · fleet cost {:.2} h · Gini {:.3} · seed {}",
                r.cost_h, r.gini, cfg.seed
            ),
            lines,
            markers,
            legend: Vec::new(),
            width: 1400,
        },
        &cfg.out.join(routes_png),
        ImageFormat::Png,
    )?;
    let mut images = vec![routes_png.to_string()];
    for (k, s) in policy.snaps.iter().enumerate() {
        let open: Vec<f32> = (0..eg.n)
            .filter(|&v| !s.mapped[v])
            .map(|v| s.scores[v])
            .collect();
        let lo = open.iter().copied().fold(f32::INFINITY, f32::min);
        let hi = open.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let span = f64::from((hi - lo).max(1e-6));
        let mut lines = Vec::with_capacity(eg.n);
        for v in 0..eg.n {
            let (color, width) = if s.mapped[v] {
                (RGBColor(225, 225, 225), 1)
            } else {
                (heat(f64::from(s.scores[v] - lo) / span), 2)
            };
            lines.push(Line {
                points: geom(v),
                color,
                width,
            });
        }
        let file = format!("city-value-{}.png", k + 1);
        render(
            &MapSpec {
                title: format!(
                    "value map of agent 0 at decision {} ({:.0}% mapped)",
                    s.decision,
                    s.mapped_share * 100.0
                ),
                subtitle: "unmapped segments from blue (low) to red (high value), mapped grey, agent black"
                    .into(),
                lines,
                markers: vec![Marker {
                    at: middle(&geom(s.position)),
                    color: RGBColor(0, 0, 0),
                    radius: 7,
                    label: Some("agent 0".into()),
                }],
                legend: vec![
                    ("high value".into(), heat(1.0)),
                    ("low value".into(), heat(0.0)),
                    ("mapped".into(), RGBColor(225, 225, 225)),
                ],
                width: 1000,
            },
            &cfg.out.join(&file),
            ImageFormat::Png,
        )?;
        images.push(file);
    }
    let data = CityData {
        city: cfg.city.clone(),
        segments: eg.n,
        vehicles,
        method: mname.to_string(),
        cost_h: r.cost_h,
        gini: r.gini,
        decisions: r.decisions,
        snapshots: policy
            .snaps
            .iter()
            .map(|s| (s.decision, s.mapped_share))
            .collect(),
    };
    let mut md = format!(
        "City **{}** (a compact region of {} segments grown from a seeded segment; the paper \
         (their data) used 2426 nodes of Chicago) · {} vehicles · `{mname}`, {} · uniform:3 \
         passes, macro traffic · seed {} · one episode: fleet cost {:.2} h, Gini {:.3}, {} \
         decisions.\n\n",
        cfg.city,
        eg.n,
        vehicles,
        ctx.pool.origin(mname),
        cfg.seed,
        r.cost_h,
        r.gini,
        r.decisions
    );
    for f in &images {
        md.push_str(&format!("![{f}]({f})\n\n"));
    }
    Ok(experiments::section(
        md,
        images,
        serde_json::to_value(&data).unwrap_or_default(),
    ))
}

/// The middle vertex of a projected polyline (a segment's midpoint is projected by the city's
/// projection, which need not be the region's).
fn middle(points: &[[f64; 2]]) -> [f64; 2] {
    points.get(points.len() / 2).copied().unwrap_or([0.0, 0.0])
}
