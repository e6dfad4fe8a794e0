//! The co-simulation loop: SUMO moves the vehicles, the policy picks targets, [`Env`] keeps the
//! fleet's knowledge.
//!
//! Every step each fleet vehicle's route index is read; each route edge it moved onto since the
//! last step is a pass (several in one step on short edges), and the time between entering an
//! edge and entering the next is its observed traversal time, turned into the congestion feature
//! the policy knows (the inverse of [`slowdown`](marvin_core::traffic::slowdown)). Routes always run a
//! little past the target, so that a vehicle reaching its target is still in the network when it
//! gets its next route in the same step. Travel time is SUMO's clock.

use super::demand::{self, shortest_path, DemandReport};
use super::net::{self, NetReport};
use super::simulation::{ReadMode, Simulation, StepReport, VehicleState};
use super::{bridge_err, sumo_err};
use crate::scenario::result::{
    self as report, AgentSummary, CoveragePoint, DroppedSegment, Incident, Summary,
};
use crate::scenario::{PlacedDraw, Region, Scenario};
use marvin_base::error::Result;
use marvin_core::env::{Env, EpisodeSetup};
use marvin_core::policy::Policy;
use marvin_core::traffic::{Congestion, MIN_SPEED_FRACTION};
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

/// Congestion rho whose [`slowdown`](marvin_core::traffic::slowdown) is `factor` (observed / free flow).
pub fn rho_from_factor(factor: f64) -> f64 {
    if !factor.is_finite() || factor <= 1.0 {
        return 0.0;
    }
    let f = factor.min(1.0 / MIN_SPEED_FRACTION);
    (1.0 - 1.0 / f).max(0.0).cbrt().min(1.0)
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
    /// Re-insertions since the agent last entered an edge by driving.
    failures: usize,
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
/// Re-insertions in a row (without driving onto an edge in between) after which an agent is
/// given up.
const MAX_REINSERTS: usize = 10;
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
    ff_sum: f64,
    obs_sum: f64,
    policy_s: f64,
    total_passes: u64,
    done_passes: u64,
    background_teleports: usize,
    collisions: usize,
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
    /// The scenario's region without what SUMO cannot represent.
    pub region: Region,
    /// The segments left out, and why (see [`Summary::dropped_segments`]).
    pub dropped: Vec<DroppedSegment>,
    /// The scenario's draw placed on `region`.
    pub draw: PlacedDraw,
    /// What netconvert built.
    pub net: NetReport,
    /// The background demand written for SUMO.
    pub demand: DemandReport,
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
    let full = scenario.region()?;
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

/// Builds the SUMO network and the background demand under `opts.out/sumo`.
pub fn prepare(
    scenario: &Scenario,
    install: &marvin_bridge::Install,
    opts: &RunOptions,
) -> Result<Prepared> {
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
    let t = &scenario.traffic;
    let vph = t.demand.per_hour(region.lane_km())?;
    let rou = net_dir.join("background.rou.xml");
    let demand = demand::write(&region, vph, t.seed, t.max_time_s + t.warmup_s, &rou)?;
    Ok(Prepared {
        region,
        dropped,
        draw,
        net: netrep,
        demand,
    })
}

/// SUMO's command line (without the program) for a prepared run.
#[cfg(feature = "sumo-in-process")]
fn sumo_args(scenario: &Scenario, opts: &RunOptions) -> Vec<String> {
    let t = &scenario.traffic;
    let path = |p: PathBuf| p.to_string_lossy().into_owned();
    let net_dir = opts.out.join("sumo");
    let ttt = opts.time_to_teleport_s.unwrap_or(t.time_to_teleport_s);
    vec![
        "-n".into(),
        path(net_dir.join("region.net.xml")),
        "-r".into(),
        path(net_dir.join("background.rou.xml")),
        "--step-length".into(),
        format!("{}", t.step_s),
        "--seed".into(),
        format!("{}", t.seed),
        "--time-to-teleport".into(),
        format!("{ttt}"),
        "--max-depart-delay".into(),
        "120".into(),
        "--collision.action".into(),
        "teleport".into(),
        "--tripinfo-output".into(),
        path(opts.out.join("tripinfo.xml")),
        "--tripinfo-output.write-unfinished".into(),
        "--summary-output".into(),
        path(opts.out.join("sumo-summary.xml")),
        "--no-step-log".into(),
        "--no-warnings".into(),
        "--duration-log.disable".into(),
        "--error-log".into(),
        path(opts.out.join("sumo-errors.log")),
    ]
}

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
    let region = &prepared.region;
    let g = region.env_graph();
    let starts = prepared.draw.starts.clone();
    let passes = prepared.draw.passes.clone();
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
        ff_sum: 0.0,
        obs_sum: 0.0,
        policy_s: 0.0,
        total_passes,
        done_passes: 0,
        background_teleports: 0,
        collisions: 0,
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
        self.incidents.push(Incident {
            time_s: time,
            agent,
            kind: kind.into(),
            detail,
        });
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
            let mut v = target;
            let mut len = 0.0;
            while len < RUN_ON_M {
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
                if route.len() > target_idx + 20 {
                    break;
                }
            }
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
        let (route, target_idx, state) = match choice {
            Some(target) if !env.is_mapped(target) => {
                let (r, i) = self.plan(env, &prefix, target, true);
                (r, i, State::Driving)
            }
            _ => {
                let (r, i) = self.plan(env, &prefix, ag.start, false);
                (r, i, State::Homing)
            }
        };
        let ag = &mut self.agents[a];
        ag.target_idx = target_idx;
        ag.heading_home = state == State::Homing;
        if ag.state != State::Pending {
            ag.state = state;
        }
        let _ = now;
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

    /// Insertion that never happens and vehicles that stop moving: each is taken out and put
    /// back one edge on. The edge is full (a jam): retrying there would fail the same way, so the
    /// vehicle moves on along its route, as a SUMO teleport would.
    fn watchdogs(
        &mut self,
        env: &mut Env<'_>,
        policy: &mut dyn Policy,
        now: f64,
        stuck_limit_s: f64,
    ) -> Result<()> {
        for a in 0..self.agents.len() {
            let ag = &self.agents[a];
            let vid = ag.vid.clone();
            let waited = now - ag.since;
            let still = now - ag.last_progress;
            let (kind, detail) = if ag.state == State::Pending && waited > INSERT_PATIENCE_S {
                let d = format!("{vid} not inserted after {waited:.0}s; added again one edge on");
                ("insertion", d)
            } else if matches!(ag.state, State::Driving | State::Homing) && still > stuck_limit_s {
                let d = format!("{vid} made no progress for {still:.0}s; re-inserted one edge on");
                ("stuck", d)
            } else {
                continue;
            };
            // The vehicle may already be gone; either way it is added again below.
            let _ = self.sim.remove_vehicle(&vid);
            self.now_incident(now, Some(a), kind, detail);
            self.reinsert(env, policy, a, now, 1)?;
        }
        Ok(())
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
            let ff = env.graph().free_flow_s[left];
            if self.agents[a].driven.last().map(|d| d.1) == Some(left) {
                env.record_congestion(left, rho_from_factor(dt / ff));
                self.ff_sum += ff;
                self.obs_sum += dt;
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
        self.now_incident(now, Some(a), "removed", format!("{vid} left the network before finishing (arrived early or teleported to its route's end); re-inserted"));
        self.reinsert(env, policy, a, now, 0)
    }

    /// Puts an agent back on the network `skip` edges further along its route.
    fn reinsert(
        &mut self,
        env: &mut Env<'_>,
        policy: &mut dyn Policy,
        a: usize,
        now: f64,
        skip: usize,
    ) -> Result<()> {
        let ag = &mut self.agents[a];
        ag.reinserts += 1;
        ag.failures += 1;
        if ag.failures > MAX_REINSERTS {
            ag.state = State::Lost;
            ag.end_time = Some(now);
            env.retire(a);
            let vid = ag.vid.clone();
            self.now_incident(now, Some(a), "lost", format!("{vid} given up after {MAX_REINSERTS} re-insertions in a row; the fleet continues without it"));
            return Ok(());
        }
        let k = (ag.idx + skip).min(ag.route.len() - 1);
        let v = ag.route[k];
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
            &prepared.draw,
            agents,
        )?;
        (s.status, s.statement) = self.status(s.segments, s.unmapped.len());
        s.dropped_segments = prepared.dropped.clone();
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
        s.network = prepared.net.clone();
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
    use marvin_core::traffic::slowdown;

    #[test]
    fn rho_inverts_slowdown() {
        for &r in &[0.0, 0.3, 0.6, 0.8, 0.9] {
            let f = slowdown(r);
            assert!((rho_from_factor(f) - r).abs() < 1e-9, "{r}");
        }
        assert_eq!(rho_from_factor(0.5), 0.0);
        assert!((slowdown(rho_from_factor(10.0)) - 4.0).abs() < 1e-9);
    }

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
            region,
            dropped,
            draw,
            net: NetReport::default(),
            demand: DemandReport::default(),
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
    fn a_vehicle_sumo_never_inserts_is_added_again_one_edge_on() {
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
