//! Section 10: a fleet mapping a whole city region under MARVIN (paper Fig. 1 and the value
//! maps of its appendix): routes coloured by vehicle, and one agent's value function at three
//! moments of the run.

use super::experiments::{self, not_run};
use super::{Ctx, Section};
use crate::env::graph::EnvGraph;
use crate::env::{Env, EpisodeResult, EpisodeSetup, Execution};
use crate::error::Result;
use crate::graph::road::RoadOptions;
use crate::model::{MarvinPolicy, PolicyOptions};
use crate::policy::Policy;
use crate::scenario::{Region, RegionSpec};
use crate::traffic::{MacroModel, TrafficModel};
use crate::viz::map::{render, ImageFormat, Line, MapSpec, Marker, Rgb};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::path::Path;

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
fn vehicle_colors(k: usize) -> Vec<Rgb> {
    (0..k)
        .map(|i| crate::viz::map::distinct_color(i, k))
        .collect()
}

/// Blue (low) to red (high).
fn heat(x: f64) -> Rgb {
    let x = x.clamp(0.0, 1.0);
    Rgb(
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

/// The extract of the whole-city picture's city.
pub(super) fn network_file(cfg: &super::ReportConfig) -> std::path::PathBuf {
    cfg.networks.join(format!("{}.osm.pbf", cfg.city))
}

/// Section 10 of the report.
pub fn section(ctx: &Ctx<'_>) -> Result<Section> {
    let cfg = ctx.cfg;
    let path = network_file(cfg);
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
    let city = CityRegion::draw(ctx, &path)?;
    bar.set_message(format!(
        "{} vehicles on {} segments of {}",
        city.vehicles, city.graph.n, cfg.city
    ));
    let (r, snaps) = run_episode(ctx, &city, mname, &net.model)?;
    bar.finish_and_clear();

    let mut images = vec![draw_routes(ctx, &city, mname, &r)?];
    for (k, s) in snaps.iter().enumerate() {
        images.push(draw_value_map(ctx, &city, k, s)?);
    }
    let data = CityData {
        city: cfg.city.clone(),
        segments: city.graph.n,
        vehicles: city.vehicles,
        method: mname.to_string(),
        cost_h: r.cost_h,
        gini: r.gini,
        decisions: r.decisions,
        snapshots: snaps.iter().map(|s| (s.decision, s.mapped_share)).collect(),
    };
    Ok(experiments::section(
        markdown(ctx, &city, mname, &r, &images),
        images,
        serde_json::to_value(&data).unwrap_or_default(),
    ))
}

/// The region of the city the fleet maps, and the episode it runs there.
struct CityRegion {
    region: Region,
    graph: EnvGraph,
    vehicles: usize,
    setup: EpisodeSetup,
}

impl CityRegion {
    /// Imports the city and grows a compact region of the configured size from a seeded
    /// segment, with seeded starts, uniform:3 passes and macro congestion: one fixed episode,
    /// so that the pictures are the same on every run of the same seed.
    fn draw(ctx: &Ctx<'_>, path: &Path) -> Result<CityRegion> {
        let cfg = ctx.cfg;
        let g = crate::graph::import(path, RoadOptions::default())?;
        let spec = RegionSpec {
            bbox: None,
            segments: Some(ctx.sizes.city_segments),
            seed: Some(cfg.seed.wrapping_add(1)),
            ..RegionSpec::default()
        };
        let region = Region::from_spec(&g, &spec, path)?;
        let graph = region.env_graph();
        let vehicles = ctx.sizes.city_vehicles.min(graph.n);
        let starts = region.starts(&[], vehicles, cfg.seed)?;
        let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0xc17);
        let dist: crate::env::passes::PassDist = "uniform:3".parse()?;
        let passes = (0..graph.n).map(|_| dist.sample(&mut rng)).collect();
        let congestion = MacroModel::default().congestion(&graph, &mut rng)?;
        let setup = EpisodeSetup {
            starts,
            passes,
            congestion,
        };
        Ok(CityRegion {
            region,
            graph,
            vehicles,
            setup,
        })
    }

    /// Segment `i`'s polyline in the region's projection.
    fn geom(&self, i: usize) -> Vec<[f64; 2]> {
        self.region.segments[i]
            .geometry
            .iter()
            .map(|&p| self.region.projection.project(p))
            .collect()
    }
}

/// Runs the episode under the network, snapshotting agent 0's value map when the fleet has
/// mapped nothing yet, a third and two thirds of the region.
fn run_episode(
    ctx: &Ctx<'_>,
    city: &CityRegion,
    mname: &str,
    model: &crate::model::Marvin,
) -> Result<(EpisodeResult, Vec<Snapshot>)> {
    let mut policy = Snapping {
        inner: MarvinPolicy::new(
            model.clone(),
            PolicyOptions {
                name: mname.to_string(),
                seed: ctx.cfg.seed,
                ..PolicyOptions::default()
            },
        ),
        thresholds: vec![1.0, 2.0 / 3.0, 1.0 / 3.0],
        snaps: Vec::new(),
        decisions: 0,
    };
    let r = Env::new(&city.graph, city.setup.clone())?
        .with_objective(ctx.cfg.objective)
        .run(&mut policy, Execution::Async)?;
    Ok((r, policy.snaps))
}

/// The routes picture: every vehicle's route in its colour over the grey region, starts dotted.
/// Returns the file name.
fn draw_routes(ctx: &Ctx<'_>, city: &CityRegion, mname: &str, r: &EpisodeResult) -> Result<String> {
    let cfg = ctx.cfg;
    let n = city.graph.n;
    let colors = vehicle_colors(city.vehicles);
    let mut lines: Vec<Line> = (0..n)
        .map(|i| Line {
            points: city.geom(i),
            color: Rgb(215, 215, 215),
            width: 1,
        })
        .collect();
    for (a, route) in r.routes.iter().enumerate() {
        for &v in route {
            lines.push(Line {
                points: city.geom(v),
                color: colors[a],
                width: 2,
            });
        }
    }
    let markers = city
        .setup
        .starts
        .iter()
        .enumerate()
        .map(|(a, &s)| Marker {
            at: middle(&city.geom(s)),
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
                cfg.city, city.vehicles, mname, n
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
    Ok(routes_png.to_string())
}

/// The `k`-th value-map picture: agent 0's scores over the unmapped segments, scaled to their
/// own range so that the picture shows the ranking the agent acts on. Returns the file name.
fn draw_value_map(ctx: &Ctx<'_>, city: &CityRegion, k: usize, s: &Snapshot) -> Result<String> {
    let n = city.graph.n;
    let open: Vec<f32> = (0..n)
        .filter(|&v| !s.mapped[v])
        .map(|v| s.scores[v])
        .collect();
    let lo = open.iter().copied().fold(f32::INFINITY, f32::min);
    let hi = open.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let span = f64::from((hi - lo).max(1e-6));
    let mut lines = Vec::with_capacity(n);
    for v in 0..n {
        let (color, width) = if s.mapped[v] {
            (Rgb(225, 225, 225), 1)
        } else {
            (heat(f64::from(s.scores[v] - lo) / span), 2)
        };
        lines.push(Line {
            points: city.geom(v),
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
            subtitle:
                "unmapped segments from blue (low) to red (high value), mapped grey, agent black"
                    .into(),
            lines,
            markers: vec![Marker {
                at: middle(&city.geom(s.position)),
                color: Rgb(0, 0, 0),
                radius: 7,
                label: Some("agent 0".into()),
            }],
            legend: vec![
                ("high value".into(), heat(1.0)),
                ("low value".into(), heat(0.0)),
                ("mapped".into(), Rgb(225, 225, 225)),
            ],
            width: 1000,
        },
        &ctx.cfg.out.join(&file),
        ImageFormat::Png,
    )?;
    Ok(file)
}

/// The section's text: what was run, the episode's numbers, then the pictures.
fn markdown(
    ctx: &Ctx<'_>,
    city: &CityRegion,
    mname: &str,
    r: &EpisodeResult,
    images: &[String],
) -> String {
    let cfg = ctx.cfg;
    let mut md = format!(
        "City **{}** (a compact region of {} segments grown from a seeded segment; the paper \
         (their data) used 2426 nodes of Chicago) · {} vehicles · `{mname}`, {} · uniform:3 \
         passes, macro traffic · seed {} · one episode: fleet cost {:.2} h, Gini {:.3}, {} \
         decisions.\n\n",
        cfg.city,
        city.graph.n,
        city.vehicles,
        ctx.pool.origin(mname),
        cfg.seed,
        r.cost_h,
        r.gini,
        r.decisions
    );
    for f in images {
        md.push_str(&format!("![{f}]({f})\n\n"));
    }
    md
}

/// The middle vertex of a projected polyline (a segment's midpoint is projected by the city's
/// projection, which need not be the region's).
fn middle(points: &[[f64; 2]]) -> [f64; 2] {
    points.get(points.len() / 2).copied().unwrap_or([0.0, 0.0])
}
