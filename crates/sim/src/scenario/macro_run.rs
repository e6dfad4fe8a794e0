//! A scenario under the built-in macroscopic traffic model: the same region and the same draw
//! (starts and pass counts by segment key, [`Scenario::fleet_draw`]) as the SUMO run of the same
//! seed, so the two summaries are comparable.

use super::result::{self, AgentSummary, CoveragePoint, Summary};
use super::{PlacedDraw, Region, Scenario};
use crate::scenario::Backend;
use marvin_base::error::Result;
use marvin_core::env::graph::EnvGraph;
use marvin_core::env::{Env, EpisodeResult, EpisodeSetup, Execution};
use marvin_core::policy::Policy;
use marvin_core::traffic::EpisodeTraffic;
use marvin_graph::picture::Painter;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::path::Path;
use std::time::Instant;

/// Runs a scenario in the built-in episode simulation, its congestion from `traffic` (`macro`,
/// or `none` for free flow), and writes the same result folder as a SUMO run.
pub fn run_macro(
    scenario: &Scenario,
    traffic: EpisodeTraffic,
    policy: &mut dyn Policy,
    out: &Path,
    painter: &dyn Painter,
) -> Result<Summary> {
    let wall = Instant::now();
    let region = scenario.region()?;
    let g = region.env_graph();
    // The macro model holds the whole region: the draw places on it as drawn.
    let placed = scenario.fleet_draw(&region)?.onto(&region, &region)?;
    let env = episode(scenario, traffic, &g, &placed)?;
    let drive = Drive {
        region: &region,
        placed: &placed,
        traffic: traffic.name(),
        wall,
    };
    drive_episode(scenario, env, &drive, policy, out, painter)
}

/// What an episode of a scenario is driven on, and what its summary calls the traffic.
pub(crate) struct Drive<'a> {
    /// The scenario's region (the episode's graph is its `env_graph`).
    pub region: &'a Region,
    /// The draw placed on it.
    pub placed: &'a PlacedDraw,
    /// The summary's `traffic`.
    pub traffic: &'a str,
    /// When the run started.
    pub wall: Instant,
}

/// Drives `env` (an episode of the scenario on `d.region`) with `policy` to its end and writes
/// the result folder into `out`: what a macro run and a plan share.
pub(crate) fn drive_episode(
    scenario: &Scenario,
    env: Env<'_>,
    d: &Drive<'_>,
    policy: &mut dyn Policy,
    out: &Path,
    painter: &dyn Painter,
) -> Result<Summary> {
    let (region, placed) = (d.region, d.placed);
    let n = env.graph().n;
    let t0 = Instant::now();
    // A policy that fails part-way still leaves a result folder with what was mapped.
    let (res, failure) = env.clone().run_partial(policy, Execution::Async);
    let policy_s = t0.elapsed().as_secs_f64();
    let keys: Vec<String> = region.segments.iter().map(|s| s.key()).collect();
    let agents = agent_summaries(&res, region, &keys, &placed.starts, failure.is_some());
    let coverage = coverage_curve(&res, &env.hidden().passes, n);
    let mut env_done = env;
    for (a, r) in res.routes.iter().enumerate() {
        for &v in &r[1..] {
            env_done.record_pass(a, v, 0.0);
        }
    }
    // The fleet works in parallel, so the simulated span is the longest agent's time.
    let span_s = res.agent_times_s.iter().copied().fold(0.0f64, f64::max);
    let wall_s = d.wall.elapsed().as_secs_f64();
    let (status, statement) = status_line(&env_done, failure.as_ref(), scenario.traffic.max_time_s);
    let mut summary = Summary::of_run(
        scenario,
        d.traffic,
        policy.name(),
        &env_done,
        &keys,
        placed,
        agents,
    )?;
    summary.status = status.into();
    summary.statement = statement;
    summary.passes_needed = placed.passes.iter().map(|&p| u64::from(p)).sum();
    summary.passes_made = (res.segments_driven + placed.starts.len()) as u64;
    summary.sim_time_s = span_s;
    summary.warmup_s = 0.0;
    summary.wall_s = wall_s;
    summary.sim_wall_s = wall_s;
    summary.real_time_factor = span_s / wall_s.max(1e-9);
    summary.policy_s = policy_s;
    summary.observed_over_free_flow = observed_over_free_flow(&res, &env_done);
    std::fs::create_dir_all(out).map_err(|e| crate::Error::io(out, e))?;
    result::write_all(
        out, &summary, &coverage, region, &env_done, scenario, painter,
    )?;
    match failure {
        Some(e) => Err(e),
        None => Ok(summary),
    }
}

/// The episode of a macro run: the placed draw's starts and pass counts, congestion drawn from
/// `traffic` with the scenario's traffic seed, under the scenario's objective and time limit.
pub fn episode<'g>(
    scenario: &Scenario,
    traffic: EpisodeTraffic,
    g: &'g EnvGraph,
    placed: &PlacedDraw,
) -> Result<Env<'g>> {
    let mut trng = ChaCha8Rng::seed_from_u64(scenario.traffic.seed);
    let setup = EpisodeSetup {
        starts: placed.starts.clone(),
        passes: placed.passes.clone(),
        congestion: traffic.model().congestion(g, &mut trng)?,
    };
    Ok(Env::new(g, setup)?
        .with_objective(scenario.fleet.objective)
        .with_prior(scenario.prior(Backend::Episode(traffic))?)
        .with_time_limit(scenario.traffic.max_time_s))
}

/// Each vehicle's part of the summary: where it started, how it ended, what it drove.
fn agent_summaries(
    res: &EpisodeResult,
    region: &Region,
    keys: &[String],
    starts: &[usize],
    aborted: bool,
) -> Vec<AgentSummary> {
    res.routes
        .iter()
        .enumerate()
        .map(|(a, r)| AgentSummary {
            agent: a,
            start: keys[starts[a]].clone(),
            status: if res.stopped[a] {
                "out at the time limit"
            } else if aborted {
                "out when the run aborted"
            } else {
                "home"
            }
            .into(),
            time_s: res.agent_times_s[a],
            distance_m: r[1..].iter().map(|&v| region.segments[v].length_m).sum(),
            passes: r.len(),
            teleports: 0,
            reinserts: 0,
            route: r.iter().map(|&v| keys[v].clone()).collect(),
            route_times_s: res.route_times_s[a].clone(),
        })
        .collect()
}

/// The run's status and the sentence that says it: aborted, complete, or stopped by the time
/// limit with segments unmapped.
fn status_line(
    env_done: &Env<'_>,
    failure: Option<&crate::Error>,
    max_time_s: f64,
) -> (&'static str, String) {
    let n = env_done.graph().n;
    let unmapped = env_done.unmapped_count();
    if let Some(e) = failure {
        (
            "aborted",
            format!("macro run aborted with {unmapped} of {n} segments unmapped: {e}"),
        )
    } else if unmapped == 0 {
        (
            "complete",
            format!("all {n} segments mapped; every vehicle back at its start"),
        )
    } else {
        (
            "incomplete",
            format!(
                "{unmapped} of {n} segments left unmapped: the run hit max_time_s ({max_time_s} s)"
            ),
        )
    }
}

/// The coverage curve of a finished episode: every pass in time order (the starts at 0), a
/// point each time a segment becomes mapped, as the SUMO run records it live.
fn coverage_curve(
    res: &marvin_core::env::EpisodeResult,
    passes: &[u32],
    n: usize,
) -> Vec<CoveragePoint> {
    let mut events: Vec<(f64, usize)> = res
        .routes
        .iter()
        .zip(&res.route_times_s)
        .flat_map(|(r, t)| t.iter().copied().zip(r.iter().copied()))
        .collect();
    events.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    let mut left = passes.to_vec();
    let mut mapped = 0usize;
    let mut out = vec![CoveragePoint {
        time_s: 0.0,
        mapped: 0,
        coverage: 0.0,
        passes: 0,
    }];
    for (k, (t, v)) in events.into_iter().enumerate() {
        if left[v] == 0 {
            continue;
        }
        left[v] -= 1;
        if left[v] == 0 {
            mapped += 1;
            out.push(CoveragePoint {
                time_s: t,
                mapped,
                coverage: mapped as f64 / n.max(1) as f64,
                passes: k as u64 + 1,
            });
        }
    }
    out
}

/// The fleet's traversal time over its free-flow time along the routes driven.
fn observed_over_free_flow(res: &marvin_core::env::EpisodeResult, env: &Env<'_>) -> f64 {
    let f = env.hidden().congestion.factors();
    let ff = &env.graph().free_flow_s;
    let (mut observed, mut free) = (0.0, 0.0);
    for r in &res.routes {
        for &v in &r[1..] {
            observed += ff[v] * f[v];
            free += ff[v];
        }
    }
    if free > 0.0 {
        observed / free
    } else {
        1.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use marvin_base::error::Error;
    use marvin_core::env::Env;

    /// Greedy for `left` decisions, then an error, as a policy that breaks mid-run.
    struct Breaks {
        inner: Box<dyn Policy>,
        left: usize,
    }

    impl Policy for Breaks {
        fn name(&self) -> &str {
            "breaks"
        }
        fn reset(&mut self, env: &Env<'_>) -> Result<()> {
            self.inner.reset(env)
        }
        fn act(&mut self, env: &Env<'_>, agent: usize) -> Result<Option<usize>> {
            if self.left == 0 {
                return Err(Error::Model {
                    message: "the network failed".into(),
                });
            }
            self.left -= 1;
            self.inner.act(env, agent)
        }
    }

    /// A policy that fails mid-run leaves a result folder that says `aborted`, with the passes
    /// made so far in its routes and coverage, not nothing.
    #[test]
    fn a_policy_failing_mid_run_leaves_an_aborted_folder_with_what_was_mapped() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../scenarios/bautzen.toml");
        let sc = Scenario::load(&path).expect("bautzen scenario");
        let mut policy = Breaks {
            inner: marvin_core::policy::Method::Greedy
                .build(0, &marvin_core::policy::NoNetworks)
                .expect("greedy"),
            left: 15,
        };
        let dir = tempfile::tempdir().expect("tempdir");
        let e = run_macro(
            &sc,
            EpisodeTraffic::Macro,
            &mut policy,
            dir.path(),
            &marvin_graph::picture::NoPictures,
        )
        .expect_err("the policy fails");
        assert!(e.to_string().contains("the network failed"), "{e}");
        let text = std::fs::read_to_string(dir.path().join("summary.json")).expect("summary");
        let s: serde_json::Value = serde_json::from_str(&text).expect("json");
        assert_eq!(s["status"], "aborted");
        assert!(s["statement"]
            .as_str()
            .is_some_and(|t| t.contains("the network failed")));
        let coverage = s["coverage"].as_f64().expect("coverage");
        assert!(coverage > 0.0 && coverage < 1.0, "{coverage}");
        let routes = std::fs::read_to_string(dir.path().join("routes.csv")).expect("routes");
        assert!(routes.lines().count() > 15, "{routes}");
    }
}
