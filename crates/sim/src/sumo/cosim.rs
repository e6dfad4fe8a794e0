//! The co-simulation loop: SUMO moves the vehicles, the policy picks targets, [`Env`] keeps the
//! fleet's knowledge.
//!
//! Every step each fleet vehicle's route index is read; each route edge it moved onto since the
//! last step is a pass (several in one step on short edges), and the time between entering an
//! edge and entering the next is its observed traversal time, turned into the congestion feature
//! the policy knows (the inverse of [`slowdown`](marvin_core::traffic::slowdown)). Routes always run a
//! little past the target, so that a vehicle reaching its target is still in the network when it
//! gets its next route in the same step. Travel time is SUMO's clock.
//!
//! # Vehicles that cannot go on
//!
//! A fleet vehicle SUMO has not inserted after [`INSERT_PATIENCE_S`], or that made no progress
//! for the scenario's `stuck_limit_s`, is at a blocked place: its insertion edge, or the edge it
//! is on and the one it waits to enter. Those edges are reported to the fleet's knowledge as
//! blocked ([`Env::block`]) for a cooldown that starts at [`BLOCKED_FOR_S`] and doubles with
//! each further report of the same edge, up to [`BLOCKED_MAX_S`]: routes go around
//! them ([`Env::believed_time`] adds a large penalty), the policies leave them out of their
//! targets ([`Env::candidates`]), and every other vehicle whose route ahead enters one gets a
//! new route. A vehicle whose target is blocked or lies behind a block (every target left is,
//! or its policy ignores the blocks) is not sent in: it holds, driving on a little where most of
//! the region stays reachable, and chooses again. When the cooldown ends the edges are targets
//! and ways again, so an episode whose last unmapped segments are blocked waits rather than
//! deadlocks.
//!
//! The stuck vehicle itself is first re-routed where it stands, around the blocked edges (when
//! its edge has another way on); if that fails or it is stuck again, it is taken out and added
//! again on the nearest edge (by hops) that is not blocked, that it has not been put on since it
//! last drove, and from which most of the region can be reached without entering a blocked
//! edge; each further attempt tries another such edge, further out. After [`MAX_REINSERTS`]
//! attempts in a row without driving onto an edge it is given up (`lost`) and the fleet goes on
//! without it. Every step is an incident in `summary.json` (`insertion`, `stuck`, `blocked`,
//! `reroute`, `reinsert`, `hold`, `unblocked`, `lost`) with the vehicle, the edges and the
//! action taken.

use super::demand::{self, shortest_path, DemandReport};
use super::net::{self, NetReport};
use super::simulation::{ReadMode, Simulation, StepReport, VehicleState};
use super::travel_time::{self, TravelTimeModel};
use super::{bridge_err, sumo_err};
use crate::scenario::result::{
    self as report, AgentSummary, CoveragePoint, DroppedSegment, Incident, Summary,
};
use crate::scenario::{Expect, PlacedDraw, Region, Scenario};
use marvin_base::error::Result;
use marvin_core::env::{Env, EpisodeSetup};
use marvin_core::policy::Policy;
use marvin_core::traffic::Congestion;
use marvin_graph::picture::Painter;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Options of one co-simulation run beyond the scenario.
#[derive(Debug, Clone)]
pub struct RunOptions {
    /// Result folder.
    pub out: PathBuf,
    /// Virtual environment with SUMO.
    pub venv: PathBuf,
    /// How fleet vehicles are read each step.
    pub read: ReadMode,
    /// Override of the scenario's `time_to_teleport_s` (tests force teleports with it).
    pub time_to_teleport_s: Option<f64>,
    /// Print progress to stderr.
    pub progress: bool,
}

impl RunOptions {
    /// Defaults for a result folder: the venv of the project root, polled reads.
    pub fn new(out: &Path) -> Self {
        RunOptions {
            out: out.to_path_buf(),
            venv: marvin_base::project::venv().path,
            read: ReadMode::Poll,
            time_to_teleport_s: None,
            progress: false,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum State {
    /// Added, waiting for SUMO to insert it.
    Pending,
    /// Exploring: heading for a target.
    Driving,
    /// Inside a SUMO teleport.
    Teleporting,
    /// Driving back to its start.
    Homing,
    /// Back at its start: finished.
    Home,
    /// Given up after too many incidents.
    Lost,
}

struct Agent {
    vid: String,
    incarnation: u32,
    start: usize,
    route: Vec<usize>,
    idx: usize,
    target_idx: usize,
    entered_at: f64,
    state: State,
    since: f64,
    last_progress: f64,
    depart: Option<f64>,
    heading_home: bool,
    end_time: Option<f64>,
    distance_m: f64,
    passes: usize,
    teleports: usize,
    reinserts: usize,
    /// Recovery attempts (re-routes and re-insertions) since the agent last entered an edge by
    /// driving.
    failures: usize,
    /// Edges it was re-inserted on since then: the next attempt tries another.
    tried: Vec<usize>,
    /// Waiting out a block: every target left is blocked, so it drives on a little and asks
    /// again.
    holding: bool,
    driven: Vec<(f64, usize)>,
}

impl Agent {
    /// An agent at its start, not yet in the network.
    fn parked(start: usize, now: f64) -> Agent {
        Agent {
            vid: String::new(),
            incarnation: 0,
            start,
            route: vec![start],
            idx: 0,
            target_idx: 0,
            entered_at: now,
            state: State::Pending,
            since: now,
            last_progress: now,
            depart: None,
            heading_home: false,
            end_time: None,
            distance_m: 0.0,
            passes: 1,
            teleports: 0,
            reinserts: 0,
            failures: 0,
            tried: Vec::new(),
            holding: false,
            driven: vec![(now, start)],
        }
    }
}

/// A step's event lists, as fleet agents.
struct StepEvents {
    teleported: Vec<usize>,
    collided: Vec<usize>,
    departed: Vec<usize>,
    arrived: Vec<usize>,
    teleport_ended: Vec<usize>,
}

/// Simulated seconds between rewrites of `coverage.csv` (and progress lines).
const COVERAGE_FLUSH_S: f64 = 300.0;
/// Recovery attempts in a row (re-routes and re-insertions, without driving onto an edge in
/// between) after which an agent is given up.
const MAX_REINSERTS: usize = 10;
/// How long a segment reported blocked for the first time stays blocked in the fleet's
/// knowledge, seconds; each further report of it doubles the time (a place that stays bad is
/// kept out longer), up to [`BLOCKED_MAX_S`].
const BLOCKED_FOR_S: f64 = 180.0;
/// The longest a report keeps a segment blocked, seconds.
const BLOCKED_MAX_S: f64 = 2880.0;
/// An added fleet vehicle SUMO has not inserted after this long is added again.
const INSERT_PATIENCE_S: f64 = 200.0;
/// Metres a route runs past its target, so the vehicle cannot arrive before it is re-routed.
const RUN_ON_M: f64 = 150.0;

struct Loop<'a, S> {
    region: &'a Region,
    out: Vec<Vec<usize>>,
    keys: Vec<String>,
    sim: S,
    agents: Vec<Agent>,
    incidents: Vec<Incident>,
    coverage: Vec<CoveragePoint>,
    /// The times each segment took the fleet, seconds ([`travel_time::TABLE_FILE`]).
    driven_s: Vec<Vec<f64>>,
    ff_sum: f64,
    obs_sum: f64,
    policy_s: f64,
    total_passes: u64,
    done_passes: u64,
    background_teleports: usize,
    collisions: usize,
    /// Times each segment was reported blocked.
    reports: Vec<u32>,
}

/// Runs a scenario under SUMO and writes its result folder; returns the summary.
#[cfg(feature = "sumo-in-process")]
pub fn run(
    scenario: &Scenario,
    policy: &mut dyn Policy,
    opts: &RunOptions,
    painter: &dyn Painter,
) -> Result<Summary> {
    let wall = Instant::now();
    std::fs::create_dir_all(&opts.out).map_err(|e| crate::Error::io(&opts.out, e))?;
    let install = marvin_bridge::Install::locate(&opts.venv).map_err(super::bridge_err)?;
    let prepared = prepare(scenario, &install, opts)?;
    let args = sumo_args(scenario, opts);
    let sumo =
        marvin_bridge::Sumo::start(&opts.venv, &args, opts.read).map_err(super::bridge_err)?;
    co_simulate(sumo, prepared, scenario, policy, opts, painter, wall)
}

/// Without the `sumo` feature there is no libsumo to run: says how to get it.
#[cfg(not(feature = "sumo-in-process"))]
pub fn run(
    _scenario: &Scenario,
    _policy: &mut dyn Policy,
    _opts: &RunOptions,
    _painter: &dyn Painter,
) -> Result<Summary> {
    Err(super::without_feature())
}

/// What a run needs before the simulator starts: the region SUMO can hold, its network and its
/// background demand.
pub struct Prepared {
    /// The region as SUMO holds it, and its network.
    pub network: Network,
    /// The background demand written for SUMO.
    pub demand: DemandReport,
    /// Background vehicles per hour routed through each segment.
    pub background_vph: Vec<f64>,
    /// The travel-time model the fleet expects its undriven segments by (`expect =
    /// "learned"`), with the file it came from; `None`: free flow.
    pub expect: Option<(PathBuf, TravelTimeModel)>,
}

fn say(opts: &RunOptions, m: &str) {
    if opts.progress {
        marvin_base::progress::note(m);
    }
}

/// The scenario's region as SUMO will hold it, what had to be left out, and the scenario's draw
/// placed on what is left.
pub struct SumoRegion {
    /// The scenario's region without what SUMO cannot represent.
    pub region: Region,
    /// The segments left out, and why.
    pub dropped: Vec<DroppedSegment>,
    /// The draw over the scenario's whole region, placed on `region` by key.
    pub draw: PlacedDraw,
}

/// Why a segment SUMO cannot hold is left out.
const SELF_LOOP: &str = "self-loop: SUMO has no edge that starts and ends at one junction";
/// Why a segment cut off by the self-loops' removal is left out.
const CUT_OFF: &str =
    "cut off from the rest of the region when the self-loops SUMO cannot hold were left out";

/// The scenario's region as SUMO will hold it. The draw is made over the whole region first and
/// placed on what SUMO keeps by key, so a SUMO run draws what a macro run of the scenario draws.
pub fn sumo_region(scenario: &Scenario, opts: &RunOptions) -> Result<SumoRegion> {
    sumo_region_of(scenario, scenario.region()?, opts)
}

/// [`sumo_region`] of the scenario's region `full` already cut out of its network.
pub fn sumo_region_of(scenario: &Scenario, full: Region, opts: &RunOptions) -> Result<SumoRegion> {
    say(
        opts,
        &format!(
            "region: {} segments, {} transitions, {:.1} lane-km",
            full.len(),
            full.transitions.len(),
            full.lane_km()
        ),
    );
    let drawn = scenario.fleet_draw(&full)?;
    // SUMO has no edge that starts and ends at the same junction (closed ways with a single
    // junction): netconvert drops them, so they leave the region before it is built.
    let self_loop = |s: &marvin_graph::graph::Segment| s.from_node == s.to_node;
    let (trimmed, lost) = full.without(self_loop);
    if lost.is_empty() {
        let draw = drawn.onto(&full, &full)?;
        return Ok(SumoRegion {
            region: full,
            dropped: Vec::new(),
            draw,
        });
    }
    say(
        opts,
        &format!(
            "{} segment(s) cannot be SUMO edges (self-loops) or were cut off with them: {}",
            lost.len(),
            lost.join(", ")
        ),
    );
    if trimmed.is_empty() {
        return Err(sumo_err("the region has no segments SUMO can represent"));
    }
    let dropped = lost
        .into_iter()
        .map(|key| {
            let reason = match full.by_key.get(&key) {
                Some(&i) if self_loop(&full.segments[i]) => SELF_LOOP,
                _ => CUT_OFF,
            };
            DroppedSegment {
                key,
                reason: reason.into(),
            }
        })
        .collect();
    let draw = drawn.onto(&full, &trimmed)?;
    for m in &draw.moved {
        say(
            opts,
            &format!(
                "vehicle {}: drawn start {} is not in the SUMO network; it starts on {}",
                m.agent, m.from, m.to
            ),
        );
    }
    Ok(SumoRegion {
        region: trimmed,
        dropped,
        draw,
    })
}

/// The scenario's region as SUMO holds it and the network netconvert built for it.
pub struct Network {
    /// The scenario's region without what SUMO cannot represent, and without the transitions
    /// netconvert dropped.
    pub region: Region,
    /// The segments left out, and why (see [`Summary::dropped_segments`]).
    pub dropped: Vec<DroppedSegment>,
    /// The scenario's draw placed on `region`.
    pub draw: PlacedDraw,
    /// What netconvert built.
    pub net: NetReport,
}

/// Builds the SUMO network of the scenario's region under `opts.out/sumo`.
pub fn build_network(
    scenario: &Scenario,
    install: &marvin_bridge::Install,
    opts: &RunOptions,
) -> Result<Network> {
    let SumoRegion {
        mut region,
        dropped,
        draw,
    } = sumo_region(scenario, opts)?;
    let net_dir = opts.out.join("sumo");
    let netrep: NetReport = net::build(&region, install, &net_dir)?;
    netrep.check(&region)?;
    if !netrep.missing_connections.is_empty() {
        // The check proved the rest strongly connected: route around what netconvert dropped.
        let missing: std::collections::HashSet<&String> =
            netrep.missing_connections.iter().collect();
        let segs = region.segments.clone();
        region.transitions.retain(|&(a, b)| {
            !missing.contains(&format!("{} -> {}", segs[a].key(), segs[b].key()))
        });
    }
    say(
        opts,
        &format!(
            "netconvert: {} edges, {} connections, {} traffic lights, {} warnings; built/drawn length {:.3}",
            netrep.edges, netrep.connections, netrep.traffic_lights, netrep.warning_count, netrep.length_ratio
        ),
    );
    Ok(Network {
        region,
        dropped,
        draw,
        net: netrep,
    })
}

/// Builds the SUMO network and the background demand under `opts.out/sumo`; `demand = "auto"`
/// is calibrated there first, on the scenario's background seed.
pub fn prepare(
    scenario: &Scenario,
    install: &marvin_bridge::Install,
    opts: &RunOptions,
) -> Result<Prepared> {
    let network = build_network(scenario, install, opts)?;
    let region = &network.region;
    let t = &scenario.traffic;
    let (vph, calibration) = if t.demand.is_auto() {
        let cal = super::calibrate::Options::for_scenario(scenario, vec![t.seed]);
        let found = super::calibrate::measure(scenario, region, opts, &cal)?;
        say(
            opts,
            &format!(
                "demand = \"auto\": {:.0} vehicles/h ({:.1} per lane-km)",
                found.vehicles_per_hour, found.per_lane_km
            ),
        );
        (found.vehicles_per_hour, Some(found))
    } else {
        (t.demand.per_hour(region.lane_km())?, None)
    };
    let rou = opts.out.join("sumo").join("background.rou.xml");
    let (mut demand, background_vph) =
        demand::write(region, vph, t.seed, t.max_time_s + t.warmup_s, &rou)?;
    demand.calibration = calibration;
    let expect = match t.expect {
        Expect::FreeFlow => None,
        Expect::Learned => {
            let file = Expect::model_file();
            let model = TravelTimeModel::load(&file)?;
            say(opts, &format!("expected travel times: {}", file.display()));
            Some((file, model))
        }
    };
    Ok(Prepared {
        network,
        demand,
        background_vph,
        expect,
    })
}

/// SUMO's command line (without the program) for a prepared run.
#[cfg(feature = "sumo-in-process")]
fn sumo_args(scenario: &Scenario, opts: &RunOptions) -> Vec<String> {
    let t = &scenario.traffic;
    let path = |p: PathBuf| p.to_string_lossy().into_owned();
    let net_dir = opts.out.join("sumo");
    let ttt = opts.time_to_teleport_s.unwrap_or(t.time_to_teleport_s);
    let mut args = traffic_args(
        &net_dir.join("region.net.xml"),
        &net_dir.join("background.rou.xml"),
        t.step_s,
        t.seed,
        ttt,
        &opts.out.join("sumo-errors.log"),
    );
    args.extend([
        "--tripinfo-output".into(),
        path(opts.out.join("tripinfo.xml")),
        "--tripinfo-output.write-unfinished".into(),
        "--summary-output".into(),
        path(opts.out.join("sumo-summary.xml")),
    ]);
    args
}

/// The part of SUMO's command line that sets how traffic moves, shared by a run and a
/// calibration's short runs so that both see the same traffic: network and routes, step,
/// seed, teleport time, how long a vehicle may wait to be inserted, collisions, logging.
#[cfg(feature = "sumo-in-process")]
pub(super) fn traffic_args(
    net: &Path,
    routes: &Path,
    step_s: f64,
    seed: u64,
    time_to_teleport_s: f64,
    error_log: &Path,
) -> Vec<String> {
    let path = |p: &Path| p.to_string_lossy().into_owned();
    vec![
        "-n".into(),
        path(net),
        "-r".into(),
        path(routes),
        "--step-length".into(),
        format!("{step_s}"),
        "--seed".into(),
        format!("{seed}"),
        "--time-to-teleport".into(),
        format!("{time_to_teleport_s}"),
        "--max-depart-delay".into(),
        format!("{MAX_DEPART_DELAY_S}"),
        "--collision.action".into(),
        "teleport".into(),
        "--no-step-log".into(),
        "--no-warnings".into(),
        "--duration-log.disable".into(),
        "--error-log".into(),
        path(error_log),
    ]
}

/// Seconds a loaded vehicle may wait to be inserted before SUMO drops it (`--max-depart-delay`).
pub const MAX_DEPART_DELAY_S: u32 = 120;

/// Drives a started simulation through the scenario and writes the result folder, also when
/// the run fails part-way (its summary then says `aborted` and holds what was mapped so far).
/// [`run`] calls it with SUMO; any other [`Simulation`] whose edge ids are the region's segment
/// keys can be driven the same way (the unit tests drive a scripted fake).
pub fn co_simulate<S: Simulation>(
    mut sim: S,
    prepared: Prepared,
    scenario: &Scenario,
    policy: &mut dyn Policy,
    opts: &RunOptions,
    painter: &dyn Painter,
    wall: Instant,
) -> Result<Summary> {
    let region = &prepared.network.region;
    // The fleet's graph is timed by what it expects of each segment; what it measures is
    // believed relative to that, never below free flow.
    let features = travel_time::features(region, &prepared.background_vph);
    let g = match &prepared.expect {
        Some((_, model)) => region.env_graph_timed(model.expected_times(region, &features)),
        None => region.env_graph(),
    };
    let starts = prepared.network.draw.starts.clone();
    let passes = prepared.network.draw.passes.clone();
    let total_passes: u64 = passes.iter().map(|&p| u64::from(p)).sum();
    let setup = EpisodeSetup {
        starts: starts.clone(),
        passes,
        congestion: Congestion::free_flow(g.n),
    };
    let mut env = Env::new(&g, setup)?
        .with_objective(scenario.fleet.objective)
        .with_prior(scenario.prior(crate::scenario::Backend::Sumo)?);
    sim.add_type("fleet", [230, 30, 30, 255])
        .map_err(bridge_err)?;
    let mut lp = Loop {
        region,
        out: demand::successors(region),
        keys: region.segments.iter().map(|s| s.key()).collect(),
        sim,
        agents: Vec::new(),
        incidents: Vec::new(),
        coverage: Vec::new(),
        driven_s: vec![Vec::new(); region.len()],
        ff_sum: 0.0,
        obs_sum: 0.0,
        policy_s: 0.0,
        total_passes,
        done_passes: 0,
        background_teleports: 0,
        collisions: 0,
        reports: vec![0; region.len()],
    };
    let sim_wall = Instant::now();
    let result = lp.simulate(scenario, policy, &mut env, &starts, opts, wall);
    let sim_wall_s = sim_wall.elapsed().as_secs_f64();
    let end_time = lp.sim.time().unwrap_or(0.0);
    let close = lp.sim.close().map_err(bridge_err);
    let mut summary = lp.summary(
        scenario, policy, &env, &prepared, end_time, sim_wall_s, wall,
    )?;
    if let Err(e) = &result {
        summary.status = "aborted".into();
        summary.statement = format!("SUMO run aborted at t={end_time:.0}s: {e}");
    }
    travel_time::write_table(&opts.out, region, &features, &lp.driven_s)?;
    report::write_all(
        &opts.out,
        &summary,
        &lp.coverage,
        region,
        &env,
        scenario,
        painter,
    )?;
    result?;
    close?;
    Ok(summary)
}

impl<S: Simulation> Loop<'_, S> {
    fn now_incident(&mut self, time: f64, agent: Option<usize>, kind: &str, detail: String) {
        self.event(time, agent, kind, detail, &[], "");
    }

    /// An incident with the edges it concerns and what was done.
    fn event(
        &mut self,
        time: f64,
        agent: Option<usize>,
        kind: &str,
        detail: String,
        edges: &[usize],
        action: &str,
    ) {
        let edges = self.edges(edges);
        self.incidents.push(Incident {
            time_s: time,
            agent,
            kind: kind.into(),
            detail,
            edges,
            action: action.into(),
        });
    }

    /// Extends `route` from its last edge by a little over [`RUN_ON_M`], along the successors
    /// believed quickest (a blocked one is avoided wherever another exists).
    fn run_on(&self, env: &Env<'_>, route: &mut Vec<usize>) {
        let Some(&from) = route.last() else { return };
        let mut v = from;
        let mut len = 0.0;
        let end = route.len() + 20;
        while len < RUN_ON_M && route.len() < end {
            // The region is strongly connected: every segment has a successor.
            let Some(&u) = self.out[v].iter().min_by(|&&a, &&b| {
                env.believed_time(a)
                    .total_cmp(&env.believed_time(b))
                    .then(a.cmp(&b))
            }) else {
                break;
            };
            route.push(u);
            len += self.region.segments[u].length_m;
            v = u;
        }
    }

    /// A route that reaches `target` from the vehicle's committed prefix, then runs on a little.
    fn plan(
        &self,
        env: &Env<'_>,
        prefix: &[usize],
        target: usize,
        run_on: bool,
    ) -> (Vec<usize>, usize) {
        let last = *prefix.last().unwrap_or(&target);
        let mut route = prefix.to_vec();
        if last != target || prefix.len() == 1 {
            let leave = prefix.len() == 1 && last == target && run_on;
            if let Some(p) = shortest_path(&self.out, last, target, leave, |v| env.believed_time(v))
            {
                route.extend_from_slice(&p[1..]);
            }
        }
        let target_idx = route.len() - 1;
        if run_on {
            self.run_on(env, &mut route);
        }
        (route, target_idx)
    }

    fn edges(&self, route: &[usize]) -> Vec<String> {
        route.iter().map(|&v| self.keys[v].clone()).collect()
    }

    fn decide(
        &mut self,
        env: &mut Env<'_>,
        policy: &mut dyn Policy,
        a: usize,
        prefix: Vec<usize>,
        now: f64,
    ) -> Result<Vec<usize>> {
        let t0 = Instant::now();
        let choice = if env.unmapped_count() == 0 {
            None
        } else {
            policy.act(env, a)?
        };
        self.policy_s += t0.elapsed().as_secs_f64();
        if choice.is_none() && env.unmapped_count() > 0 {
            // The policy retired this vehicle: the fleet's policies must know it is gone (a
            // learned policy never lets the last active vehicle retire).
            env.retire(a);
        }
        let ag = &self.agents[a];
        let mut hold = None;
        let (route, target_idx, state) = match choice {
            Some(target) if !env.is_mapped(target) => {
                let (r, i) = self.plan(env, &prefix, target, true);
                // The run-on counts: it avoids blocked edges wherever it can, so one on it means
                // the target is in a pocket that can only be left through the block.
                let on_the_way = r.get(prefix.len()..).unwrap_or(&[]);
                match on_the_way.iter().find(|&&v| env.is_blocked(v)) {
                    Some(&b) => {
                        // The target is blocked or lies behind a block (every target left
                        // does, or the policy ignored the blocks): the vehicle is not sent
                        // in; it drives on a little, around the blocks, and asks again.
                        hold = Some((target, b));
                        let mut r = self.hold_route(env, &prefix);
                        let i = r.len() - 1;
                        // It chooses again at the end of the hold, still in the network.
                        self.run_on(env, &mut r);
                        (r, i, State::Driving)
                    }
                    None => (r, i, State::Driving),
                }
            }
            _ => {
                let (r, i) = self.plan(env, &prefix, ag.start, false);
                (r, i, State::Homing)
            }
        };
        if let Some((target, b)) = hold.filter(|_| !self.agents[a].holding) {
            let vid = self.name(a);
            let until = env.blocked_until(b).unwrap_or(now);
            let detail = format!(
                "{vid}'s target {} can only be reached through {}, blocked until t={until:.0}s: \
                 it drives on and chooses again",
                self.keys[target], self.keys[b]
            );
            self.event(now, Some(a), "hold", detail, &[target, b], "held");
        }
        let ag = &mut self.agents[a];
        ag.holding = hold.is_some();
        ag.target_idx = target_idx;
        ag.heading_home = state == State::Homing;
        if ag.state != State::Pending {
            ag.state = state;
        }
        Ok(route)
    }

    fn insert(&mut self, a: usize, route: Vec<usize>, now: f64) -> Result<()> {
        let edges = self.edges(&route);
        let ag = &mut self.agents[a];
        ag.incarnation += 1;
        ag.vid = if ag.incarnation == 1 {
            format!("fleet{a}")
        } else {
            format!("fleet{a}.{}", ag.incarnation - 1)
        };
        let rid = format!("r_{}", ag.vid);
        ag.route = route;
        ag.idx = 0;
        ag.since = now;
        ag.last_progress = now;
        ag.entered_at = now;
        ag.state = State::Pending;
        let vid = ag.vid.clone();
        self.sim
            .add_vehicle(&vid, &rid, &edges, "fleet", "now")
            .map_err(bridge_err)?;
        if self.sim.mode() == ReadMode::Subscribe {
            self.sim.subscribe(&vid).map_err(bridge_err)?;
        }
        Ok(())
    }

    fn record_coverage(&mut self, env: &Env<'_>, now: f64) {
        let n = env.graph().n;
        self.coverage.push(CoveragePoint {
            time_s: now,
            mapped: n - env.unmapped_count(),
            coverage: (n - env.unmapped_count()) as f64 / n as f64,
            passes: self.done_passes,
        });
    }

    /// The run after the simulator started: warm-up, the fleet's launch, then one simulator step
    /// at a time until every vehicle is home or lost, or the time limit.
    fn simulate(
        &mut self,
        scenario: &Scenario,
        policy: &mut dyn Policy,
        env: &mut Env<'_>,
        starts: &[usize],
        opts: &RunOptions,
        wall: Instant,
    ) -> Result<()> {
        let t = &scenario.traffic;
        let mut now = self.warm_up(t.warmup_s)?;
        policy.reset(env)?;
        self.launch(env, policy, starts, now)?;
        self.record_coverage(env, now);
        let mut last_flush = now;
        let mut homing_sent = false;
        loop {
            let watched = self.watched();
            if watched.is_empty() {
                break;
            }
            if now - t.warmup_s > t.max_time_s {
                let detail = format!("stopped after max_time_s = {}", t.max_time_s);
                self.now_incident(now, None, "time_limit", detail);
                break;
            }
            let ids: Vec<String> = watched
                .iter()
                .map(|&a| self.agents[a].vid.clone())
                .collect();
            let rep = self.sim.step(&ids).map_err(bridge_err)?;
            now = rep.time;
            self.release(env, now);
            let events = self.events(&rep, &watched);
            self.apply(env, policy, &rep, &watched, events, now)?;
            self.watchdogs(env, policy, now, t.stuck_limit_s)?;
            if env.unmapped_count() == 0 && !homing_sent {
                homing_sent = true;
                self.record_coverage(env, now);
                for a in 0..self.agents.len() {
                    if matches!(self.agents[a].state, State::Driving | State::Teleporting) {
                        self.send_home(env, a, now)?;
                    }
                }
            }
            if now - last_flush >= COVERAGE_FLUSH_S {
                last_flush = now;
                self.flush(env, opts, now, wall)?;
            }
        }
        self.record_coverage(env, now);
        Ok(())
    }

    /// Steps background traffic alone for the warm-up; returns the time after it.
    fn warm_up(&mut self, warmup_s: f64) -> Result<f64> {
        let mut now = 0.0;
        while now + 1e-9 < warmup_s {
            let rep = self.sim.step(&[]).map_err(bridge_err)?;
            self.background_teleports += rep.teleport_start.len();
            now = rep.time;
        }
        Ok(now)
    }

    /// Gives every vehicle its first target and adds it to the network; a vehicle the policy
    /// retires at once stays parked at its start and is never inserted, so it costs nothing,
    /// as in the environment.
    fn launch(
        &mut self,
        env: &mut Env<'_>,
        policy: &mut dyn Policy,
        starts: &[usize],
        now: f64,
    ) -> Result<()> {
        for (a, &s) in starts.iter().enumerate() {
            self.agents.push(Agent::parked(s, now));
            self.done_passes += 1;
            let route = self.decide(env, policy, a, vec![s], now)?;
            if self.agents[a].heading_home && route.len() == 1 {
                let ag = &mut self.agents[a];
                ag.state = State::Home;
                ag.end_time = Some(now);
                continue;
            }
            self.insert(a, route, now)?;
        }
        Ok(())
    }

    /// The agents still in play (neither home nor lost).
    fn watched(&self) -> Vec<usize> {
        (0..self.agents.len())
            .filter(|&a| !matches!(self.agents[a].state, State::Home | State::Lost))
            .collect()
    }

    /// The step's event lists as fleet agents, counting what concerns background traffic.
    fn events(&mut self, rep: &StepReport, watched: &[usize]) -> StepEvents {
        let vid_of: HashMap<&str, usize> = watched
            .iter()
            .map(|&a| (self.agents[a].vid.as_str(), a))
            .collect();
        let fleet = |ids: &[String]| -> Vec<usize> {
            ids.iter()
                .filter_map(|v| vid_of.get(v.as_str()).copied())
                .collect()
        };
        let events = StepEvents {
            teleported: fleet(&rep.teleport_start),
            collided: fleet(&rep.colliding),
            departed: fleet(&rep.departed),
            arrived: fleet(&rep.arrived),
            teleport_ended: fleet(&rep.teleport_end),
        };
        self.background_teleports += rep.teleport_start.len() - events.teleported.len();
        self.collisions += rep.colliding.len();
        events
    }

    /// Acts on a step: records collisions and teleports, starts inserted vehicles, moves every
    /// watched vehicle along its route, and handles arrivals.
    fn apply(
        &mut self,
        env: &mut Env<'_>,
        policy: &mut dyn Policy,
        rep: &StepReport,
        watched: &[usize],
        events: StepEvents,
        now: f64,
    ) -> Result<()> {
        for a in events.collided {
            let detail = format!("{} collided (SUMO teleports it)", self.agents[a].vid);
            self.now_incident(now, Some(a), "collision", detail);
        }
        for a in events.departed {
            let ag = &mut self.agents[a];
            if ag.depart.is_none() {
                ag.depart = Some(now);
            }
            if ag.state == State::Pending {
                ag.state = if ag.heading_home {
                    State::Homing
                } else {
                    State::Driving
                };
                ag.entered_at = now;
                ag.last_progress = now;
            }
        }
        for a in events.teleported {
            let ag = &mut self.agents[a];
            ag.state = State::Teleporting;
            ag.teleports += 1;
            let edge = self.keys[ag.route[ag.idx.min(ag.route.len() - 1)]].clone();
            self.now_incident(
                now,
                Some(a),
                "teleport",
                format!("SUMO teleported it from {edge}"),
            );
        }
        for (k, &a) in watched.iter().enumerate() {
            let st = rep.vehicles.get(k).cloned().flatten();
            let ended = events.teleport_ended.contains(&a);
            self.advance(env, policy, a, st, now, ended)?;
        }
        for a in events.arrived {
            self.arrive(env, policy, a, now)?;
        }
        Ok(())
    }

    /// Insertion that never happens and vehicles that stop moving (see the module doc,
    /// [`Self::unplaced`] and [`Self::unstick`]).
    fn watchdogs(
        &mut self,
        env: &mut Env<'_>,
        policy: &mut dyn Policy,
        now: f64,
        stuck_limit_s: f64,
    ) -> Result<()> {
        for a in 0..self.agents.len() {
            let ag = &self.agents[a];
            let waited = now - ag.since;
            let still = now - ag.last_progress;
            if ag.state == State::Pending && waited > INSERT_PATIENCE_S {
                self.unplaced(env, policy, a, now, waited)?;
            } else if matches!(ag.state, State::Driving | State::Homing) && still > stuck_limit_s {
                self.unstick(env, policy, a, now, still)?;
            }
        }
        Ok(())
    }

    /// The agent's id in incidents (before its first insertion too).
    fn name(&self, a: usize) -> String {
        match self.agents[a].vid.as_str() {
            "" => format!("fleet{a}"),
            v => v.to_string(),
        }
    }

    /// A vehicle SUMO has not inserted for [`INSERT_PATIENCE_S`]: its insertion edge is full or
    /// closed. The edge is reported blocked, and the vehicle is added again on the nearest edge
    /// it has not tried that is not blocked.
    fn unplaced(
        &mut self,
        env: &mut Env<'_>,
        policy: &mut dyn Policy,
        a: usize,
        now: f64,
        waited: f64,
    ) -> Result<()> {
        let ag = &self.agents[a];
        let vid = ag.vid.clone();
        let edge = ag.route[ag.idx.min(ag.route.len() - 1)];
        // The vehicle may already be gone; either way it is added again below.
        let _ = self.sim.remove_vehicle(&vid);
        let detail = format!(
            "{vid} not inserted on {} after {waited:.0}s",
            self.keys[edge]
        );
        self.event(now, Some(a), "insertion", detail, &[edge], "");
        self.report_blocked(env, policy, a, &[edge], now, "insertion onto it failed")?;
        let to = self.alternative(env, a, edge);
        self.reinsert_at(env, policy, a, now, to, edge)
    }

    /// A vehicle that made no progress for `stuck_limit_s`: the edge it is on and the one it
    /// waits to enter are reported blocked. The first attempt re-routes it where it stands,
    /// around them (a new target if its target is one of them); if it is still stuck, or no
    /// route leaves another way, it is taken out and added again on the nearest edge it has not
    /// tried that is not blocked; each further attempt tries another, and after
    /// [`MAX_REINSERTS`] attempts in a row it is given up.
    fn unstick(
        &mut self,
        env: &mut Env<'_>,
        policy: &mut dyn Policy,
        a: usize,
        now: f64,
        still: f64,
    ) -> Result<()> {
        let ag = &self.agents[a];
        let vid = ag.vid.clone();
        let on = ag.route[ag.idx];
        let next = ag.route.get(ag.idx + 1).copied().filter(|&n| n != on);
        let mut place = vec![on];
        place.extend(next);
        let waits = next.map_or(String::new(), |n| {
            format!(", waiting to enter {}", self.keys[n])
        });
        let detail = format!(
            "{vid} made no progress for {still:.0}s on {}{waits}",
            self.keys[on]
        );
        self.event(now, Some(a), "stuck", detail, &place, "");
        self.report_blocked(env, policy, a, &place, now, "a vehicle made no progress")?;
        if self.agents[a].failures == 0 && self.reroute_in_place(env, policy, a, &place, now)? {
            return Ok(());
        }
        let _ = self.sim.remove_vehicle(&vid);
        let to = self.alternative(env, a, on);
        self.reinsert_at(env, policy, a, now, to, on)
    }

    /// Gives a stuck vehicle a new route from where it stands that does not go on into `place`;
    /// false when there is none (it is then re-inserted).
    fn reroute_in_place(
        &mut self,
        env: &mut Env<'_>,
        policy: &mut dyn Policy,
        a: usize,
        place: &[usize],
        now: f64,
    ) -> Result<bool> {
        let vid = self.agents[a].vid.clone();
        let Ok(road) = self.sim.road_id(&vid) else {
            return Ok(false);
        };
        if road.is_empty() {
            return Ok(false);
        }
        let prefix = self.prefix(a, &road);
        if prefix[1..].iter().any(|v| place.contains(v)) {
            // Already inside the junction towards the blocked edge.
            return Ok(false);
        }
        let here = prefix[prefix.len() - 1];
        if self.out[here].iter().all(|v| place.contains(v)) {
            // No other way on from here.
            return Ok(false);
        }
        let route = if self.agents[a].state == State::Homing {
            let start = self.agents[a].start;
            let (r, i) = self.plan(env, &prefix, start, false);
            self.agents[a].target_idx = i;
            r
        } else {
            self.decide(env, policy, a, prefix.clone(), now)?
        };
        let ahead = route.get(prefix.len()).copied();
        if ahead.is_none_or(|v| place.contains(&v)) {
            return Ok(false);
        }
        self.reroute(a, route.clone())?;
        let ag = &mut self.agents[a];
        ag.failures += 1;
        ag.last_progress = now;
        let shown = &route[..route.len().min(prefix.len() + 5)];
        let detail = format!(
            "{vid} re-routed where it stands, around the blocked edges (attempt {} of {MAX_REINSERTS})",
            self.agents[a].failures
        );
        self.event(now, Some(a), "reroute", detail, shown, "rerouted");
        Ok(true)
    }

    /// Where a holding vehicle drives: on from `prefix` for a little over [`RUN_ON_M`], each
    /// step onto a successor that is not blocked and from which most of the region stays
    /// reachable without entering a blocked edge (not into a pocket that only the block
    /// leaves), the one believed quickest; the quickest successor where none is.
    fn hold_route(&self, env: &Env<'_>, prefix: &[usize]) -> Vec<usize> {
        let mut route = prefix.to_vec();
        let open = (0..self.out.len()).filter(|&v| !env.is_blocked(v)).count();
        let mut v = route[route.len() - 1];
        let mut len = 0.0;
        while len < RUN_ON_M && route.len() < prefix.len() + 20 {
            let quickest = |a: &&usize, b: &&usize| {
                env.believed_time(**a)
                    .total_cmp(&env.believed_time(**b))
                    .then(a.cmp(b))
            };
            let safe = self.out[v]
                .iter()
                .filter(|&&u| !env.is_blocked(u) && 2 * self.open_reach(env, u) >= open)
                .min_by(quickest);
            let Some(&u) = safe.or_else(|| self.out[v].iter().min_by(quickest)) else {
                break;
            };
            route.push(u);
            len += self.region.segments[u].length_m;
            v = u;
        }
        route
    }

    /// The edge nearest to `from` (by hops along the region's transitions) that is not blocked
    /// and that the agent has not been re-inserted on since it last drove: where it is added
    /// again. Falls back to `from`'s first successor when every edge was tried or is blocked.
    /// Of those, one from which most of the region can be reached without entering a blocked
    /// edge is preferred (not a pocket behind the block).
    fn alternative(&self, env: &Env<'_>, a: usize, from: usize) -> usize {
        let tried = &self.agents[a].tried;
        let open = (0..self.out.len()).filter(|&v| !env.is_blocked(v)).count();
        let mut seen = vec![false; self.out.len()];
        seen[from] = true;
        let mut queue = std::collections::VecDeque::from([from]);
        let mut first = None;
        while let Some(u) = queue.pop_front() {
            for &w in &self.out[u] {
                if seen[w] {
                    continue;
                }
                seen[w] = true;
                queue.push_back(w);
                if env.is_blocked(w) || tried.contains(&w) {
                    continue;
                }
                if 2 * self.open_reach(env, w) >= open {
                    return w;
                }
                first.get_or_insert(w);
            }
        }
        first.unwrap_or_else(|| self.out[from].first().copied().unwrap_or(from))
    }

    /// How many edges can be reached from `from` (itself included) without entering a blocked
    /// one.
    fn open_reach(&self, env: &Env<'_>, from: usize) -> usize {
        let mut seen = vec![false; self.out.len()];
        seen[from] = true;
        let mut stack = vec![from];
        let mut count = 1;
        while let Some(u) = stack.pop() {
            for &w in &self.out[u] {
                if !seen[w] && !env.is_blocked(w) {
                    seen[w] = true;
                    count += 1;
                    stack.push(w);
                }
            }
        }
        count
    }

    /// Records `place` as blocked in the fleet's knowledge (for [`BLOCKED_FOR_S`], doubled for
    /// each earlier report of the edge, at most [`BLOCKED_MAX_S`]) and steers
    /// the other vehicles whose routes run through it around it.
    fn report_blocked(
        &mut self,
        env: &mut Env<'_>,
        policy: &mut dyn Policy,
        a: usize,
        place: &[usize],
        now: f64,
        why: &str,
    ) -> Result<()> {
        let mut until = now;
        for &v in place {
            let k = self.reports[v].min(16);
            self.reports[v] += 1;
            let t = now + (BLOCKED_FOR_S * f64::from(1u32 << k)).min(BLOCKED_MAX_S);
            env.block(v, t);
            until = until.max(env.blocked_until(v).unwrap_or(t));
        }
        let names: Vec<&str> = place.iter().map(|&v| self.keys[v].as_str()).collect();
        let detail = format!(
            "{} reported blocked until t={until:.0}s ({why}): routes go around and targets \
             there wait meanwhile",
            names.join(", ")
        );
        self.event(now, Some(a), "blocked", detail, place, "reported");
        self.steer_clear(env, policy, a, now)
    }

    /// Re-routes every driving vehicle but `except` whose route ahead (past the edges it is
    /// committed to) enters a blocked segment: around it to the same target, or to a new target
    /// where the target itself is blocked.
    fn steer_clear(
        &mut self,
        env: &mut Env<'_>,
        policy: &mut dyn Policy,
        except: usize,
        now: f64,
    ) -> Result<()> {
        for b in 0..self.agents.len() {
            if b == except || !matches!(self.agents[b].state, State::Driving | State::Homing) {
                continue;
            }
            let vid = self.agents[b].vid.clone();
            let Ok(road) = self.sim.road_id(&vid) else {
                continue;
            };
            if road.is_empty() {
                continue;
            }
            let prefix = self.prefix(b, &road);
            let ag = &self.agents[b];
            let ahead = ag.route.get(ag.idx + prefix.len()..).unwrap_or(&[]);
            let Some(&hit) = ahead.iter().find(|&&v| env.is_blocked(v)) else {
                continue;
            };
            let route = if ag.state == State::Homing {
                let start = ag.start;
                let (r, i) = self.plan(env, &prefix, start, false);
                self.agents[b].target_idx = i;
                r
            } else {
                // A new decision: the target may be blocked, mapped or only reachable through
                // the block (the vehicle then holds).
                self.decide(env, policy, b, prefix.clone(), now)?
            };
            self.reroute(b, route.clone())?;
            let shown = &route[..route.len().min(prefix.len() + 5)];
            let around = route
                .get(prefix.len()..=self.agents[b].target_idx.min(route.len() - 1))
                .unwrap_or(&[])
                .iter()
                .all(|&v| !env.is_blocked(v));
            let how = if around {
                "re-routed around it"
            } else {
                "re-routed, but every way on from here enters a blocked edge"
            };
            let detail = format!(
                "{vid}'s route ran into {}, reported blocked: {how}",
                self.keys[hit]
            );
            self.event(now, Some(b), "reroute", detail, shown, "rerouted");
        }
        Ok(())
    }

    /// Lifts the blocks whose time has come: the segments are targets and ways again.
    fn release(&mut self, env: &mut Env<'_>, now: f64) {
        let freed = env.release_blocks(now);
        if !freed.is_empty() {
            let names: Vec<&str> = freed.iter().map(|&v| self.keys[v].as_str()).collect();
            let detail = format!("{} no longer blocked", names.join(", "));
            self.event(now, None, "unblocked", detail, &freed, "released");
        }
    }

    /// Writes the coverage so far (an aborted run keeps it) and reports progress.
    fn flush(&mut self, env: &Env<'_>, opts: &RunOptions, now: f64, wall: Instant) -> Result<()> {
        self.record_coverage(env, now);
        let n = env.graph().n;
        say(
            opts,
            &format!(
                "t={:>6.0}s coverage {:.1}% ({} unmapped), wall {:.1}s",
                now,
                100.0 * (1.0 - env.unmapped_count() as f64 / n as f64),
                env.unmapped_count(),
                wall.elapsed().as_secs_f64()
            ),
        );
        report::write_coverage(&opts.out, &self.coverage)
    }

    fn advance(
        &mut self,
        env: &mut Env<'_>,
        policy: &mut dyn Policy,
        a: usize,
        st: Option<VehicleState>,
        now: f64,
        teleport_ended: bool,
    ) -> Result<()> {
        let Some(st) = st else { return Ok(()) };
        if st.road.is_empty() || self.agents[a].state == State::Pending {
            return Ok(());
        }
        let ri = usize::try_from(st.route_index).unwrap_or(0);
        let ag = &self.agents[a];
        if ri >= ag.route.len() {
            return Ok(());
        }
        if ag.state == State::Teleporting || teleport_ended {
            // Edges jumped over by a teleport were not driven: no passes, position only.
            let ag = &mut self.agents[a];
            ag.idx = ri;
            ag.entered_at = now;
            ag.last_progress = now;
            let v = ag.route[ri];
            let clock = now - ag.depart.unwrap_or(now);
            ag.state = if ag.heading_home {
                State::Homing
            } else {
                State::Driving
            };
            env.set_position(a, v, clock);
            let homing = ag.heading_home;
            if homing {
                let prefix = self.prefix(a, &st.road);
                let start = self.agents[a].start;
                let (route, idx) = self.plan(env, &prefix, start, false);
                self.agents[a].target_idx = idx;
                self.reroute(a, route)?;
            } else if ri >= self.agents[a].target_idx {
                let prefix = self.prefix(a, &st.road);
                let route = self.decide(env, policy, a, prefix, now)?;
                self.reroute(a, route)?;
            }
            return Ok(());
        }
        if ri <= ag.idx {
            return Ok(());
        }
        let from = ag.idx;
        let span = now - ag.entered_at;
        // Several edges in one step: share the step's time by free-flow time.
        let ffs: Vec<f64> = (from..ri)
            .map(|k| env.graph().free_flow_s[ag.route[k]])
            .collect();
        let ff_total: f64 = ffs.iter().sum::<f64>().max(1e-9);
        let mut t_enter = ag.entered_at;
        for (j, k) in (from + 1..=ri).enumerate() {
            let left = self.agents[a].route[k - 1];
            let dt = span * ffs[j] / ff_total;
            t_enter += dt;
            if self.agents[a].driven.last().map(|d| d.1) == Some(left) {
                // Relative to the segment's time in the fleet's graph, never below free flow.
                let (time, ff) = (
                    env.graph().free_flow_s[left],
                    self.region.segments[left].free_flow_s(),
                );
                env.record_slowdown(left, dt.max(ff) / time);
                self.ff_sum += ff;
                self.obs_sum += dt;
                self.driven_s[left].push(dt);
            }
            let v = self.agents[a].route[k];
            let ag = &mut self.agents[a];
            ag.distance_m += self.region.segments[left].length_m;
            ag.passes += 1;
            ag.driven.push((t_enter, v));
            let clock = t_enter - ag.depart.unwrap_or(t_enter);
            let was_mapped = env.is_mapped(v);
            env.record_pass(a, v, clock);
            self.done_passes += 1;
            if !was_mapped && env.is_mapped(v) {
                self.record_coverage(env, t_enter);
            }
        }
        let ag = &mut self.agents[a];
        ag.idx = ri;
        ag.entered_at = now;
        ag.last_progress = now;
        ag.failures = 0;
        ag.tried.clear();
        if ag.state == State::Driving && ri >= ag.target_idx {
            policy.observe(env, a);
            let prefix = self.prefix(a, &st.road);
            let route = self.decide(env, policy, a, prefix, now)?;
            self.reroute(a, route)?;
        }
        Ok(())
    }

    /// The part of the current route the vehicle is committed to: its edge, and the next one if
    /// it is already inside the junction towards it.
    fn prefix(&self, a: usize, road: &str) -> Vec<usize> {
        let ag = &self.agents[a];
        let mut p = vec![ag.route[ag.idx]];
        if road.starts_with(':') && ag.idx + 1 < ag.route.len() {
            p.push(ag.route[ag.idx + 1]);
        }
        p
    }

    fn reroute(&mut self, a: usize, route: Vec<usize>) -> Result<()> {
        let edges = self.edges(&route);
        let vid = self.agents[a].vid.clone();
        if let Err(e) = self.sim.set_route(&vid, &edges) {
            let have = self.sim.route(&vid).unwrap_or_default();
            let road = self.sim.road_id(&vid).unwrap_or_default();
            let ri = self.sim.route_index(&vid).unwrap_or(-1);
            return Err(sumo_err(format!(
                "{e}; the vehicle is on {road} (route index {ri} of {have:?}), new route {edges:?}"
            )));
        }
        // SUMO keeps the edges already driven at the head of the replaced route and the route
        // index running on, so the new route is read back rather than assumed to start at 0.
        let have = self.sim.route(&vid).map_err(bridge_err)?;
        let ri = self.sim.route_index(&vid).map_err(bridge_err)?;
        let ri = usize::try_from(ri).unwrap_or(0);
        let mut mapped = Vec::with_capacity(have.len());
        for k in &have {
            match self.region.by_key.get(k) {
                Some(&v) => mapped.push(v),
                None => return Err(sumo_err(format!("{vid} has edge {k} outside the region"))),
            }
        }
        let ag = &mut self.agents[a];
        let _ = route;
        ag.target_idx += ri;
        ag.route = mapped;
        ag.idx = ri;
        Ok(())
    }

    fn send_home(&mut self, env: &mut Env<'_>, a: usize, _now: f64) -> Result<()> {
        let vid = self.agents[a].vid.clone();
        let road = self.sim.road_id(&vid).unwrap_or_default();
        let prefix = if self.agents[a].state == State::Teleporting || road.is_empty() {
            vec![self.agents[a].route[self.agents[a].idx]]
        } else {
            self.prefix(a, &road)
        };
        let start = self.agents[a].start;
        let (route, idx) = self.plan(env, &prefix, start, false);
        let ag = &mut self.agents[a];
        ag.target_idx = idx;
        ag.heading_home = true;
        if ag.state != State::Teleporting {
            ag.state = State::Homing;
        }
        if ag.state == State::Teleporting {
            // A teleporting vehicle keeps its route; it is sent home when it reappears.
            return Ok(());
        }
        self.reroute(a, route)
    }

    fn arrive(
        &mut self,
        env: &mut Env<'_>,
        policy: &mut dyn Policy,
        a: usize,
        now: f64,
    ) -> Result<()> {
        let ag = &mut self.agents[a];
        let last = ag.route[ag.route.len() - 1];
        if ag.state == State::Homing && last == ag.start {
            // Finishing the start segment completes the closed tour.
            if ag.driven.last().map(|d| d.1) == Some(last) || ag.idx + 1 >= ag.route.len() {
                ag.distance_m += self.region.segments[last].length_m;
            }
            ag.state = State::Home;
            ag.end_time = Some(now);
            return Ok(());
        }
        let vid = ag.vid.clone();
        let at = ag.route[ag.idx.min(ag.route.len() - 1)];
        self.now_incident(now, Some(a), "removed", format!("{vid} left the network before finishing (arrived early or teleported to its route's end); re-inserted"));
        let to = if env.is_blocked(at) {
            self.alternative(env, a, at)
        } else {
            at
        };
        self.reinsert_at(env, policy, a, now, to, at)
    }

    /// Puts an agent back on the network on edge `v` (it was taken out at `from`), planning
    /// from there; an agent that has needed more than [`MAX_REINSERTS`] attempts in a row is
    /// given up instead.
    fn reinsert_at(
        &mut self,
        env: &mut Env<'_>,
        policy: &mut dyn Policy,
        a: usize,
        now: f64,
        v: usize,
        from: usize,
    ) -> Result<()> {
        let ag = &mut self.agents[a];
        ag.reinserts += 1;
        ag.failures += 1;
        let vid = ag.vid.clone();
        if ag.failures > MAX_REINSERTS {
            ag.state = State::Lost;
            ag.end_time = Some(now);
            env.retire(a);
            let detail = format!("{vid} given up after {MAX_REINSERTS} recovery attempts in a row; the fleet continues without it");
            self.event(now, Some(a), "lost", detail, &[from], "given_up");
            return Ok(());
        }
        ag.tried.push(v);
        let attempt = ag.failures;
        let clock = now - ag.depart.unwrap_or(now);
        env.set_position(a, v, clock);
        let homing = ag.state == State::Homing || env.unmapped_count() == 0;
        let route = if homing {
            let start = ag.start;
            let (r, i) = self.plan(env, &[v], start, false);
            self.agents[a].target_idx = i;
            self.agents[a].heading_home = true;
            r
        } else {
            self.agents[a].state = State::Driving;
            self.decide(env, policy, a, vec![v], now)?
        };
        let detail = format!(
            "{vid} taken out on {} and added again on {} (attempt {attempt} of {MAX_REINSERTS})",
            self.keys[from], self.keys[v]
        );
        self.event(now, Some(a), "reinsert", detail, &[from, v], "reinserted");
        self.insert(a, route, now)
    }

    /// The run's summary: what every run reports ([`Summary::of_run`]), the status as SUMO
    /// left the fleet, and what only a co-simulation measures.
    #[allow(clippy::too_many_arguments)]
    fn summary(
        &self,
        scenario: &Scenario,
        policy: &dyn Policy,
        env: &Env<'_>,
        prepared: &Prepared,
        end_time: f64,
        sim_wall_s: f64,
        wall: Instant,
    ) -> Result<Summary> {
        let agents = self.agent_summaries(end_time);
        let mut s = Summary::of_run(
            scenario,
            "sumo",
            policy.name(),
            env,
            &self.keys,
            &prepared.network.draw,
            agents,
        )?;
        (s.status, s.statement) = self.status(s.segments, s.unmapped.len());
        s.dropped_segments = prepared.network.dropped.clone();
        s.passes_needed = self.total_passes;
        s.passes_made = self.done_passes;
        s.teleports = self.agents.iter().map(|a| a.teleports).sum();
        s.background_teleports = self.background_teleports;
        s.collisions = self.collisions;
        // The starts moved before the run (from `of_run`) come first: incidents in time order.
        s.incidents.extend(self.incidents.iter().cloned());
        s.sim_time_s = end_time;
        s.wall_s = wall.elapsed().as_secs_f64();
        s.sim_wall_s = sim_wall_s;
        s.real_time_factor = if sim_wall_s > 0.0 {
            end_time / sim_wall_s
        } else {
            0.0
        };
        let (call_s, step_s) = self.sim.timings();
        s.bridge_s = call_s - step_s;
        s.sumo_step_s = step_s;
        s.bridge_share_of_sumo = if step_s > 0.0 {
            (call_s - step_s) / step_s
        } else {
            0.0
        };
        s.policy_s = self.policy_s;
        s.read_mode = format!("{:?}", self.sim.mode()).to_lowercase();
        s.observed_over_free_flow = if self.ff_sum > 0.0 {
            self.obs_sum / self.ff_sum
        } else {
            1.0
        };
        s.demand = prepared.demand.clone();
        s.expect = match &prepared.expect {
            Some((file, _)) => format!("learned ({})", file.display()),
            None => "free-flow".into(),
        };
        s.network = prepared.network.net.clone();
        s.versions = self.sim.versions().map(Into::into);
        Ok(s)
    }

    fn agent_summaries(&self, end_time: f64) -> Vec<AgentSummary> {
        self.agents
            .iter()
            .enumerate()
            .map(|(a, ag)| {
                let t_end = ag.end_time.unwrap_or(end_time);
                AgentSummary {
                    agent: a,
                    start: self.keys[ag.start].clone(),
                    status: format!("{:?}", ag.state).to_lowercase(),
                    time_s: ag.depart.map(|d| (t_end - d).max(0.0)).unwrap_or(0.0),
                    distance_m: ag.distance_m,
                    passes: ag.passes,
                    teleports: ag.teleports,
                    reinserts: ag.reinserts,
                    route: ag
                        .driven
                        .iter()
                        .map(|&(_, v)| self.keys[v].clone())
                        .collect(),
                    route_times_s: ag.driven.iter().map(|&(t, _)| t).collect(),
                }
            })
            .collect()
    }

    /// `complete` (all mapped, all home), `mapped` (some vehicle not home) or `incomplete`, and
    /// the sentence that says why.
    fn status(&self, n: usize, unmapped: usize) -> (String, String) {
        let all_home = self.agents.iter().all(|a| a.state == State::Home);
        if unmapped == 0 && all_home {
            (
                "complete".into(),
                format!("all {n} segments mapped; every vehicle back at its start"),
            )
        } else if unmapped == 0 {
            let out = self
                .agents
                .iter()
                .filter(|a| a.state != State::Home)
                .count();
            (
                "mapped".into(),
                format!("all {n} segments mapped; {out} vehicle(s) did not get back to their start (see incidents)"),
            )
        } else {
            let active = self
                .agents
                .iter()
                .filter(|a| !matches!(a.state, State::Lost))
                .count();
            let why = if active == 0 {
                "every fleet vehicle was lost (see incidents)"
            } else {
                "the run hit max_time_s"
            };
            (
                "incomplete".into(),
                format!("{unmapped} of {n} segments left unmapped: {why}"),
            )
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scenario::result::Incident;
    use crate::sumo::fake::{FakeSumo, Script};

    const WARMUP_S: f64 = 20.0;

    /// Runs the shipped Bautzen scenario (47 segments, 2 vehicles) with greedy against the fake,
    /// with `edit` applied to the scenario; returns the run's result and the summary it wrote.
    fn run_fake(
        edit: impl FnOnce(&mut Scenario),
        script: Script,
    ) -> (Result<Summary>, serde_json::Value, tempfile::TempDir) {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../scenarios/bautzen.toml");
        let mut sc = Scenario::load(&path).expect("bautzen scenario");
        sc.traffic.warmup_s = WARMUP_S;
        sc.traffic.step_s = 1.0;
        edit(&mut sc);
        let dir = tempfile::tempdir().expect("tempdir");
        let opts = RunOptions::new(dir.path());
        let SumoRegion {
            region,
            dropped,
            draw,
        } = sumo_region(&sc, &opts).expect("region");
        let edges = region
            .segments
            .iter()
            .map(|s| (s.key(), s.length_m))
            .collect();
        let prepared = Prepared {
            network: Network {
                region,
                dropped,
                draw,
                net: NetReport::default(),
            },
            demand: DemandReport::default(),
            background_vph: Vec::new(),
            expect: None,
        };
        let fake = FakeSumo::new(edges, sc.traffic.step_s, 12.0, script);
        let mut policy = marvin_core::policy::Method::Greedy
            .build(0, &marvin_core::policy::NoNetworks)
            .expect("greedy");
        let res = co_simulate(
            fake,
            prepared,
            &sc,
            policy.as_mut(),
            &opts,
            &marvin_graph::picture::NoPictures,
            Instant::now(),
        );
        let text = std::fs::read_to_string(dir.path().join("summary.json")).expect("summary");
        let json = serde_json::from_str(&text).expect("summary json");
        (res, json, dir)
    }

    fn incidents<'a>(s: &'a Summary, kind: &str) -> Vec<&'a Incident> {
        s.incidents.iter().filter(|i| i.kind == kind).collect()
    }

    #[test]
    fn a_clean_run_maps_everything_and_brings_the_fleet_home() {
        let (res, json, dir) = run_fake(|_| {}, Script::default());
        let s = res.expect("clean run");
        assert_eq!(s.status, "complete", "{}", s.statement);
        assert_eq!(json["status"], "complete");
        assert_eq!(s.coverage, 1.0);
        assert!(s.incidents.is_empty(), "{:?}", s.incidents);
        assert!(
            s.agents.iter().all(|a| a.status == "home"),
            "{:?}",
            s.agents
        );
        assert!(s.passes_made >= s.passes_needed);
        // Every pass is a row of routes.csv, and the coverage curve climbs to 1.
        let routes = std::fs::read_to_string(dir.path().join("routes.csv")).expect("routes");
        let rows: usize = s.agents.iter().map(|a| a.route.len()).sum();
        assert_eq!(routes.lines().count(), rows + 1);
        assert_eq!(rows as u64, s.passes_made);
        let cov = std::fs::read_to_string(dir.path().join("coverage.csv")).expect("coverage");
        assert!(cov.lines().count() > 10, "{cov}");
        assert!(
            cov.lines().last().is_some_and(|l| l.contains(",1.000000,")),
            "{cov}"
        );
        // Each vehicle's time runs from its departure to its return, after the warm-up.
        for a in &s.agents {
            assert!(a.time_s > 0.0 && a.route_times_s[0] >= WARMUP_S, "{a:?}");
        }
    }

    #[test]
    fn a_vehicle_sumo_never_inserts_is_added_again_on_another_edge() {
        let script = Script {
            never_insert: vec!["fleet0".into()],
            ..Script::default()
        };
        let (res, _, _dir) = run_fake(|_| {}, script);
        let s = res.expect("run");
        let ins = incidents(&s, "insertion");
        assert_eq!(ins.len(), 1, "{:?}", s.incidents);
        assert_eq!(ins[0].agent, Some(0));
        assert!(ins[0].time_s > WARMUP_S + INSERT_PATIENCE_S, "{:?}", ins[0]);
        assert_eq!(s.agents[0].reinserts, 1);
        // Its start edge was reported blocked, and it was put back next to it.
        assert_eq!(ins[0].edges, [s.agents[0].start.clone()]);
        let blocked = incidents(&s, "blocked");
        assert_eq!(blocked.len(), 1, "{:?}", s.incidents);
        assert_eq!(blocked[0].edges, ins[0].edges);
        let again = incidents(&s, "reinsert");
        assert_eq!(again.len(), 1, "{:?}", s.incidents);
        assert_eq!(again[0].edges[0], s.agents[0].start);
        assert_ne!(again[0].edges[1], s.agents[0].start);
        assert_eq!(s.status, "complete", "{}", s.statement);
    }

    #[test]
    fn a_stuck_vehicle_is_reinserted_and_the_run_completes() {
        let script = Script {
            freeze: vec![("fleet1".into(), WARMUP_S + 30.0)],
            ..Script::default()
        };
        let (res, _, _dir) = run_fake(|sc| sc.traffic.stuck_limit_s = 60.0, script);
        let s = res.expect("run");
        let stuck = incidents(&s, "stuck");
        assert_eq!(stuck.len(), 1, "{:?}", s.incidents);
        assert_eq!(stuck[0].agent, Some(1));
        // The place was reported, and the vehicle was put back on another edge: its edge has
        // no way on but the one it waited to enter, so re-routing it there was no use.
        let blocked = incidents(&s, "blocked");
        assert_eq!(blocked.len(), 1, "{:?}", s.incidents);
        assert_eq!(blocked[0].edges, stuck[0].edges);
        let again = incidents(&s, "reinsert");
        assert_eq!(again.len(), 1, "{:?}", s.incidents);
        assert_eq!(again[0].action, "reinserted");
        assert_eq!(again[0].edges[0], stuck[0].edges[0]);
        assert!(
            !stuck[0].edges.contains(&again[0].edges[1]),
            "{:?}",
            again[0]
        );
        // It last moved at most a step before it froze, and was caught a limit later.
        let t = stuck[0].time_s;
        assert!(t > WARMUP_S + 89.0 && t < WARMUP_S + 92.0, "{:?}", stuck[0]);
        assert_eq!(s.agents[1].reinserts, 1);
        assert_eq!(s.status, "complete", "{}", s.statement);
    }

    #[test]
    fn a_vehicle_that_leaves_early_is_put_back() {
        let script = Script {
            vanish: vec![("fleet0".into(), WARMUP_S + 25.0)],
            ..Script::default()
        };
        let (res, _, _dir) = run_fake(|_| {}, script);
        let s = res.expect("run");
        let removed = incidents(&s, "removed");
        assert_eq!(removed.len(), 1, "{:?}", s.incidents);
        assert_eq!(removed[0].agent, Some(0));
        assert_eq!(s.agents[0].reinserts, 1);
        assert_eq!(s.status, "complete", "{}", s.statement);
    }

    #[test]
    fn a_vehicle_that_keeps_failing_is_given_up_and_the_fleet_goes_on() {
        let script = Script {
            never_insert: vec!["fleet1*".into()],
            ..Script::default()
        };
        let (res, json, _dir) = run_fake(|_| {}, script);
        let s = res.expect("run");
        assert_eq!(incidents(&s, "insertion").len(), MAX_REINSERTS + 1);
        assert_eq!(incidents(&s, "lost").len(), 1, "{:?}", s.incidents);
        assert_eq!(s.agents[1].status, "lost");
        assert_eq!(s.agents[1].time_s, 0.0, "it never departed");
        assert_eq!(s.agents[0].status, "home");
        assert_eq!(s.coverage, 1.0, "the other vehicle maps the rest");
        assert_eq!(s.status, "mapped", "{}", s.statement);
        assert!(s.statement.contains("did not get back"), "{}", s.statement);
        assert_eq!(json["status"], "mapped");
    }

    /// The edge agent 1 enters sixth in a clean run and when it enters the fifth (simulation
    /// seconds), and agent 0's start edge.
    fn sixth_edge_of_agent_1() -> (String, f64, String) {
        let (res, _, _dir) = run_fake(|_| {}, Script::default());
        let s = res.expect("clean run");
        let a = &s.agents[1];
        (
            a.route[5].clone(),
            a.route_times_s[4],
            s.agents[0].start.clone(),
        )
    }

    #[test]
    fn a_blocked_edge_is_reported_avoided_and_the_fleet_finishes() {
        let (edge, before, start0) = sixth_edge_of_agent_1();
        let stuck_limit = 60.0;
        let block_end = WARMUP_S + 700.0;
        // Agent 1's sixth edge is closed before it gets there, and agent 0's start edge is
        // full when it is first added.
        let script = Script {
            block: vec![
                (edge.clone(), 0.0, block_end),
                (start0.clone(), 0.0, WARMUP_S + 400.0),
            ],
            ..Script::default()
        };
        let (res, json, _dir) = run_fake(|sc| sc.traffic.stuck_limit_s = stuck_limit, script);
        let s = res.expect("run");
        assert_eq!(s.status, "complete", "{}: {:?}", s.statement, s.incidents);
        assert_eq!(s.coverage, 1.0);
        assert!(s.unmapped.is_empty(), "{:?}", s.unmapped);
        assert!(
            s.agents.iter().all(|a| a.status == "home"),
            "{:?}",
            s.agents
        );
        // The closed edge was reported when agent 1, waiting to enter it, had made no progress
        // for the limit.
        let reported = |key: &str| -> Vec<&Incident> {
            incidents(&s, "blocked")
                .into_iter()
                .filter(|i| i.edges.iter().any(|e| e == key) && i.action == "reported")
                .collect()
        };
        let report = reported(&edge);
        assert!(!report.is_empty(), "{:?}", s.incidents);
        let t_report = report[0].time_s;
        assert_eq!(report[0].agent, Some(1));
        assert!(
            t_report >= before + stuck_limit && t_report < before + stuck_limit + 5.0,
            "entered the edge before at {before}, reported {t_report}"
        );
        // Agent 0's start edge was reported when its insertion failed, and it was added again
        // on another edge.
        let failed = incidents(&s, "insertion");
        assert!(
            failed
                .iter()
                .any(|i| i.agent == Some(0) && i.edges == [start0.clone()]),
            "{failed:?}"
        );
        assert!(
            reported(&start0).iter().any(|i| i.agent == Some(0)),
            "{:?}",
            s.incidents
        );
        let reinserts = incidents(&s, "reinsert");
        assert!(
            reinserts
                .iter()
                .any(|i| i.agent == Some(0) && i.edges[0] == start0 && i.edges[1] != start0),
            "{reinserts:?}"
        );
        // Agent 1 got out: re-routed or added again elsewhere, and no vehicle was put on an
        // edge while it was closed.
        let got_out = s.incidents.iter().any(|i| {
            i.agent == Some(1)
                && i.time_s >= t_report
                && ["reroute", "reinsert"].contains(&i.kind.as_str())
        });
        assert!(got_out, "{:?}", s.incidents);
        for i in &reinserts {
            let onto = &i.edges[1];
            assert!(
                !(onto == &edge && i.time_s < block_end
                    || onto == &start0 && i.time_s < WARMUP_S + 400.0),
                "{i:?}"
            );
        }
        // While the fleet knew it blocked (from each report to the release), no vehicle drove
        // into it.
        let released: Vec<f64> = incidents(&s, "unblocked")
            .iter()
            .filter(|i| i.edges.contains(&edge))
            .map(|i| i.time_s)
            .collect();
        let windows: Vec<(f64, f64)> = report
            .iter()
            .map(|r| {
                let end = released.iter().copied().find(|&t| t > r.time_s);
                (r.time_s, end.unwrap_or(f64::INFINITY))
            })
            .collect();
        for a in &s.agents {
            for (e, &t) in a.route.iter().zip(&a.route_times_s) {
                assert!(
                    !(e == &edge && windows.iter().any(|&(from, to)| t > from && t < to)),
                    "agent {} entered {e} at {t}, known blocked {windows:?}",
                    a.agent
                );
            }
        }
        // The script's block outlasts the first cooldown: the edge is tried again, reported
        // again, and kept out longer the second time.
        assert!(windows.len() >= 2, "{windows:?}");
        let first = windows[0].1 - windows[0].0;
        let last = windows[windows.len() - 1];
        assert!(last.1 - last.0 > first, "{windows:?}");
        // The block ends when its cooldown does; the summary carries edges and actions.
        assert!(
            incidents(&s, "unblocked")
                .iter()
                .any(|i| i.edges.contains(&edge)),
            "{:?}",
            s.incidents
        );
        let listed = json["incidents"].as_array().cloned().unwrap_or_default();
        assert!(listed.iter().any(|i| i["kind"] == "blocked"
            && i["action"] == "reported"
            && i["edges"]
                .as_array()
                .is_some_and(|e| e.iter().any(|k| k == edge.as_str()))));
    }

    #[test]
    fn teleported_edges_are_not_passes() {
        let script = Script {
            teleport: vec![("fleet0".into(), WARMUP_S + 15.0)],
            ..Script::default()
        };
        let (res, _, _dir) = run_fake(|_| {}, script);
        let s = res.expect("run");
        assert_eq!(incidents(&s, "teleport").len(), 1, "{:?}", s.incidents);
        assert_eq!(s.teleports, 1);
        assert_eq!(s.agents[0].teleports, 1);
        let a = &s.agents[0];
        assert_eq!(a.passes, a.route.len());
        // The edge jumped over is not a pass: exactly one step of the driven route is not a
        // transition of the region.
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../scenarios/bautzen.toml");
        let sc = Scenario::load(&path).expect("bautzen scenario");
        let region = sc.region().expect("region");
        let keys: Vec<String> = region.segments.iter().map(|s| s.key()).collect();
        let moves: std::collections::HashSet<(&str, &str)> = region
            .transitions
            .iter()
            .map(|&(u, v)| (keys[u].as_str(), keys[v].as_str()))
            .collect();
        let jumps = a
            .route
            .windows(2)
            .filter(|w| !moves.contains(&(w[0].as_str(), w[1].as_str())))
            .count();
        assert_eq!(jumps, 1, "{:?}", a.route);
        assert_eq!(s.status, "complete", "{}", s.statement);
    }

    #[test]
    fn the_time_limit_stops_the_run_as_incomplete() {
        let (res, json, _dir) = run_fake(|sc| sc.traffic.max_time_s = 60.0, Script::default());
        let s = res.expect("run");
        let limit = incidents(&s, "time_limit");
        assert_eq!(limit.len(), 1, "{:?}", s.incidents);
        assert!(limit[0].time_s > WARMUP_S + 60.0 && limit[0].time_s < WARMUP_S + 62.0);
        assert_eq!(s.status, "incomplete");
        assert!(s.statement.contains("max_time_s"), "{}", s.statement);
        assert!(s.coverage > 0.0 && s.coverage < 1.0, "{}", s.coverage);
        assert_eq!(json["status"], "incomplete");
    }

    #[test]
    fn a_failing_step_aborts_and_keeps_what_was_mapped() {
        let script = Script {
            fail_step_at: Some(WARMUP_S + 100.0),
            ..Script::default()
        };
        let (res, json, dir) = run_fake(|_| {}, script);
        let e = res.expect_err("the step fails").to_string();
        assert!(e.contains("scripted failure"), "{e}");
        assert_eq!(json["status"], "aborted");
        let statement = json["statement"].as_str().unwrap_or_default();
        assert!(
            statement.contains("aborted at t=120s") && statement.contains("scripted failure"),
            "{statement}"
        );
        let coverage = json["coverage"].as_f64().unwrap_or(-1.0);
        assert!(coverage > 0.0 && coverage < 1.0, "{coverage}");
        let routes = std::fs::read_to_string(dir.path().join("routes.csv")).expect("routes");
        assert!(routes.lines().count() > 3, "{routes}");
    }
}
