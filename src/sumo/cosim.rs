//! The co-simulation loop: SUMO moves the vehicles, the policy picks targets, [`Env`] keeps the
//! fleet's knowledge.
//!
//! Every step each fleet vehicle's route index is read; each route edge it moved onto since the
//! last step is a pass (several in one step on short edges), and the time between entering an
//! edge and entering the next is its observed traversal time, turned into the congestion feature
//! the policy knows (the inverse of [`slowdown`](crate::traffic::slowdown)). Routes always run a
//! little past the target, so that a vehicle reaching its target is still in the network when it
//! gets its next route in the same step. Travel time is SUMO's clock.

use super::demand::{self, shortest_path, DemandReport};
use super::net::{self, NetReport};
use super::report::{self, AgentSummary, CoveragePoint, Incident, Summary};
use super::{bridge_err, sumo_err, venv_path, ReadMode};
use crate::env::{Env, EpisodeSetup};
use crate::error::Result;
use crate::policy::Policy;
use crate::scenario::{Region, Scenario};
use crate::traffic::{Congestion, MIN_SPEED_FRACTION};
use marvin_bridge::Sumo;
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
            venv: venv_path(&super::project_root()),
            read: ReadMode::Poll,
            time_to_teleport_s: None,
            progress: false,
        }
    }
}

/// Congestion rho whose [`slowdown`](crate::traffic::slowdown) is `factor` (observed / free flow).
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

/// Re-insertions in a row (without driving onto an edge in between) after which an agent is
/// given up.
const MAX_REINSERTS: usize = 10;
/// An added fleet vehicle SUMO has not inserted after this long is added again.
const INSERT_PATIENCE_S: f64 = 200.0;
/// Metres a route runs past its target, so the vehicle cannot arrive before it is re-routed.
const RUN_ON_M: f64 = 150.0;

struct Loop<'a> {
    region: &'a Region,
    out: Vec<Vec<usize>>,
    keys: Vec<String>,
    sumo: Sumo,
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
pub fn run(scenario: &Scenario, policy: &mut dyn Policy, opts: &RunOptions) -> Result<Summary> {
    let wall = Instant::now();
    std::fs::create_dir_all(&opts.out).map_err(|e| crate::Error::io(&opts.out, e))?;
    let install = marvin_bridge::Install::locate(&opts.venv).map_err(bridge_err)?;
    let say = |m: &str| {
        if opts.progress {
            eprintln!("{m}");
        }
    };
    let mut region = scenario.region()?;
    say(&format!(
        "region: {} segments, {} transitions, {:.1} lane-km",
        region.len(),
        region.transitions.len(),
        region.lane_km()
    ));
    // SUMO has no edge that starts and ends at the same junction (closed ways with a single
    // junction): netconvert drops them, so they leave the region before it is built.
    let (trimmed, not_in_sumo) = region.without(|s| s.from_node == s.to_node);
    if !not_in_sumo.is_empty() {
        say(&format!(
            "{} segment(s) cannot be SUMO edges (self-loops) or were cut off with them: {}",
            not_in_sumo.len(),
            not_in_sumo.join(", ")
        ));
        region = trimmed;
    }
    if region.is_empty() {
        return Err(sumo_err("the region has no segments SUMO can represent"));
    }
    let net_dir = opts.out.join("sumo");
    let netrep: NetReport = net::build(&region, &install, &net_dir)?;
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
    say(&format!(
        "netconvert: {} edges, {} connections, {} traffic lights, {} warnings; built/drawn length {:.3}",
        netrep.edges, netrep.connections, netrep.traffic_lights, netrep.warning_count, netrep.length_ratio
    ));
    let t = &scenario.traffic;
    let vph = t.demand.per_hour(region.lane_km())?;
    let rou = net_dir.join("background.rou.xml");
    let demand: DemandReport =
        demand::write(&region, vph, t.seed, t.max_time_s + t.warmup_s, &rou)?;

    let g = region.env_graph();
    let (starts, passes) = scenario.fleet_draws(&region, &g)?;
    let total_passes: u64 = passes.iter().map(|&p| u64::from(p)).sum();
    let setup = EpisodeSetup {
        starts: starts.clone(),
        passes,
        congestion: Congestion::free_flow(g.n),
    };
    let mut env = Env::new(&g, setup)?.with_objective(scenario.fleet.objective);

    let ttt = opts.time_to_teleport_s.unwrap_or(t.time_to_teleport_s);
    let args: Vec<String> = [
        "-n".into(),
        net_dir
            .join("region.net.xml")
            .to_string_lossy()
            .into_owned(),
        "-r".into(),
        rou.to_string_lossy().into_owned(),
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
        opts.out.join("tripinfo.xml").to_string_lossy().into_owned(),
        "--tripinfo-output.write-unfinished".into(),
        "--summary-output".into(),
        opts.out
            .join("sumo-summary.xml")
            .to_string_lossy()
            .into_owned(),
        "--no-step-log".into(),
        "--no-warnings".into(),
        "--duration-log.disable".into(),
        "--error-log".into(),
        opts.out
            .join("sumo-errors.log")
            .to_string_lossy()
            .into_owned(),
    ]
    .into();
    let mut sumo = Sumo::start(&opts.venv, &args, opts.read).map_err(bridge_err)?;
    sumo.add_type("fleet", [230, 30, 30, 255])
        .map_err(bridge_err)?;
    let keys: Vec<String> = region.segments.iter().map(|s| s.key()).collect();
    let out = demand::successors(&region);
    let mut lp = Loop {
        region: &region,
        out,
        keys,
        sumo,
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
    let end_time = lp.sumo.time().unwrap_or(0.0);
    let close = lp.sumo.close().map_err(bridge_err);
    let mut summary = lp.summary(
        scenario, policy, &env, &netrep, &demand, end_time, sim_wall_s, wall,
    );
    summary.not_in_sumo = not_in_sumo;
    if let Err(e) = &result {
        summary.status = "aborted".into();
        summary.statement = format!("SUMO run aborted at t={end_time:.0}s: {e}");
    }
    report::write_all(&opts.out, &summary, &lp.coverage, &region, &env, scenario)?;
    result?;
    close?;
    Ok(summary)
}

impl Loop<'_> {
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
        self.sumo
            .add_vehicle(&vid, &rid, &edges, "fleet", "now")
            .map_err(bridge_err)?;
        if self.sumo.mode() == ReadMode::Subscribe {
            self.sumo.subscribe(&vid).map_err(bridge_err)?;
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

    #[allow(clippy::too_many_arguments)]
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
        // Warm-up: background traffic only.
        let mut now = 0.0;
        while now + 1e-9 < t.warmup_s {
            let rep = self.sumo.step(&[]).map_err(bridge_err)?;
            self.background_teleports += rep.teleport_start.len();
            now = rep.time;
        }
        policy.reset(env)?;
        for (a, &s) in starts.iter().enumerate() {
            self.agents.push(Agent {
                vid: String::new(),
                incarnation: 0,
                start: s,
                route: vec![s],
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
                driven: vec![(now, s)],
            });
            self.done_passes += 1;
            let route = self.decide(env, policy, a, vec![s], now)?;
            if self.agents[a].heading_home && route.len() == 1 {
                // Retired before it left: it stays parked at its start and is never inserted,
                // so it costs nothing, as in the environment.
                let ag = &mut self.agents[a];
                ag.state = State::Home;
                ag.end_time = Some(now);
                continue;
            }
            self.insert(a, route, now)?;
        }
        self.record_coverage(env, now);
        let mut last_flush = now;
        let mut ids: Vec<String> = Vec::new();
        let mut watched: Vec<usize> = Vec::new();
        let mut homing_sent = false;
        loop {
            ids.clear();
            watched.clear();
            for (a, ag) in self.agents.iter().enumerate() {
                if !matches!(ag.state, State::Home | State::Lost) {
                    ids.push(ag.vid.clone());
                    watched.push(a);
                }
            }
            if watched.is_empty() {
                break;
            }
            if now - t.warmup_s > t.max_time_s {
                self.now_incident(
                    now,
                    None,
                    "time_limit",
                    format!("stopped after max_time_s = {}", t.max_time_s),
                );
                break;
            }
            let rep = self.sumo.step(&ids).map_err(bridge_err)?;
            now = rep.time;
            let vid_of: HashMap<&str, usize> = watched
                .iter()
                .map(|&a| (self.agents[a].vid.as_str(), a))
                .collect();
            let mut teleported = Vec::new();
            for v in &rep.teleport_start {
                match vid_of.get(v.as_str()) {
                    Some(&a) => teleported.push(a),
                    None => self.background_teleports += 1,
                }
            }
            let mut collided = Vec::new();
            for v in &rep.colliding {
                if let Some(&a) = vid_of.get(v.as_str()) {
                    collided.push(a);
                }
            }
            let departed: Vec<usize> = rep
                .departed
                .iter()
                .filter_map(|v| vid_of.get(v.as_str()).copied())
                .collect();
            let arrived: Vec<usize> = rep
                .arrived
                .iter()
                .filter_map(|v| vid_of.get(v.as_str()).copied())
                .collect();
            let ended: Vec<usize> = rep
                .teleport_end
                .iter()
                .filter_map(|v| vid_of.get(v.as_str()).copied())
                .collect();
            self.collisions += rep.colliding.len();
            drop(vid_of);
            for a in collided {
                self.now_incident(
                    now,
                    Some(a),
                    "collision",
                    format!("{} collided (SUMO teleports it)", self.agents[a].vid),
                );
            }
            for a in departed {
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
            for a in teleported {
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
                self.advance(env, policy, a, st, now, ended.contains(&a))?;
            }
            for a in arrived {
                self.arrive(env, policy, a, now)?;
            }
            // Watchdogs: insertion that never happens, vehicles that stop moving.
            for a in 0..self.agents.len() {
                let ag = &self.agents[a];
                let waited = now - ag.since;
                if ag.state == State::Pending && waited > INSERT_PATIENCE_S {
                    let vid = ag.vid.clone();
                    let _ = self.sumo.remove_vehicle(&vid);
                    self.now_incident(
                        now,
                        Some(a),
                        "insertion",
                        format!("{vid} not inserted after {waited:.0}s; added again one edge on"),
                    );
                    // The edge is full (a jam): retrying there would fail the same way, so
                    // the vehicle moves on along its route, as a SUMO teleport would.
                    self.reinsert(env, policy, a, now, 1)?;
                } else if matches!(ag.state, State::Driving | State::Homing)
                    && now - ag.last_progress > t.stuck_limit_s
                {
                    let vid = ag.vid.clone();
                    let _ = self.sumo.remove_vehicle(&vid);
                    self.now_incident(
                        now,
                        Some(a),
                        "stuck",
                        format!(
                            "{vid} made no progress for {:.0}s; re-inserted one edge on",
                            now - ag.last_progress
                        ),
                    );
                    self.reinsert(env, policy, a, now, 1)?;
                }
            }
            if env.unmapped_count() == 0 && !homing_sent {
                homing_sent = true;
                self.record_coverage(env, now);
                for a in 0..self.agents.len() {
                    if matches!(self.agents[a].state, State::Driving | State::Teleporting) {
                        self.send_home(env, a, now)?;
                    }
                }
            }
            if now - last_flush >= 300.0 {
                last_flush = now;
                self.record_coverage(env, now);
                if opts.progress {
                    eprintln!(
                        "t={:>6.0}s coverage {:.1}% ({} unmapped), wall {:.1}s",
                        now,
                        100.0 * (1.0 - env.unmapped_count() as f64 / env.graph().n as f64),
                        env.unmapped_count(),
                        wall.elapsed().as_secs_f64()
                    );
                }
                report::write_coverage(&opts.out, &self.coverage)?;
            }
        }
        self.record_coverage(env, now);
        Ok(())
    }

    fn advance(
        &mut self,
        env: &mut Env<'_>,
        policy: &mut dyn Policy,
        a: usize,
        st: Option<marvin_bridge::VehicleState>,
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
        if let Err(e) = self.sumo.set_route(&vid, &edges) {
            let have = self.sumo.route(&vid).unwrap_or_default();
            let road = self.sumo.road_id(&vid).unwrap_or_default();
            let ri = self.sumo.route_index(&vid).unwrap_or(-1);
            return Err(sumo_err(format!(
                "{e}; the vehicle is on {road} (route index {ri} of {have:?}), new route {edges:?}"
            )));
        }
        // SUMO keeps the edges already driven at the head of the replaced route and the route
        // index running on, so the new route is read back rather than assumed to start at 0.
        let have = self.sumo.route(&vid).map_err(bridge_err)?;
        let ri = self.sumo.route_index(&vid).map_err(bridge_err)?;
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
        let road = self.sumo.road_id(&vid).unwrap_or_default();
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

    #[allow(clippy::too_many_arguments)]
    fn summary(
        &self,
        scenario: &Scenario,
        policy: &dyn Policy,
        env: &Env<'_>,
        net: &NetReport,
        demand: &DemandReport,
        end_time: f64,
        sim_wall_s: f64,
        wall: Instant,
    ) -> Summary {
        let n = env.graph().n;
        let agents: Vec<AgentSummary> = self
            .agents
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
            .collect();
        let unmapped: Vec<String> = env.unmapped().map(|v| self.keys[v].clone()).collect();
        let all_home = self.agents.iter().all(|a| a.state == State::Home);
        let (status, statement) = if unmapped.is_empty() && all_home {
            (
                "complete".to_string(),
                format!("all {n} segments mapped; every vehicle back at its start"),
            )
        } else if unmapped.is_empty() {
            let lost = self
                .agents
                .iter()
                .filter(|a| a.state != State::Home)
                .count();
            ("mapped".to_string(), format!("all {n} segments mapped; {lost} vehicle(s) did not get back to their start (see incidents)"))
        } else {
            let active = self
                .agents
                .iter()
                .filter(|a| !matches!(a.state, State::Lost))
                .count();
            (
                "incomplete".to_string(),
                format!(
                    "{} of {n} segments left unmapped: {}",
                    unmapped.len(),
                    if active == 0 {
                        "every fleet vehicle was lost (see incidents)".to_string()
                    } else {
                        "the run hit max_time_s".to_string()
                    }
                ),
            )
        };
        let fleet_s: f64 = agents.iter().map(|a| a.time_s).sum();
        let times: Vec<f64> = agents.iter().map(|a| a.time_s).collect();
        let wall_s = wall.elapsed().as_secs_f64();
        Summary {
            scenario: scenario.name.clone(),
            traffic: "sumo".into(),
            policy: policy.name().to_string(),
            weights: scenario
                .weights_path()
                .ok()
                .flatten()
                .map_or(String::new(), |p| p.display().to_string()),
            seed: scenario.seed,
            status,
            statement,
            segments: n,
            transitions: env.graph().edge_count(),
            coverage: (n - unmapped.len()) as f64 / n as f64,
            unmapped,
            not_in_sumo: Vec::new(),
            passes_needed: self.total_passes,
            passes_made: self.done_passes,
            fleet_cost_h: fleet_s / 3600.0,
            makespan_h: crate::objective::Objective::Makespan.cost(&times) / 3600.0,
            objective: scenario.fleet.objective.name().into(),
            gini: crate::env::gini(&times),
            agents,
            teleports: self.agents.iter().map(|a| a.teleports).sum(),
            background_teleports: self.background_teleports,
            collisions: self.collisions,
            incidents: self.incidents.clone(),
            sim_time_s: end_time,
            warmup_s: scenario.traffic.warmup_s,
            wall_s,
            sim_wall_s,
            real_time_factor: if sim_wall_s > 0.0 {
                end_time / sim_wall_s
            } else {
                0.0
            },
            bridge_s: self.sumo.call_s - self.sumo.sumo_s,
            sumo_step_s: self.sumo.sumo_s,
            bridge_share_of_sumo: if self.sumo.sumo_s > 0.0 {
                (self.sumo.call_s - self.sumo.sumo_s) / self.sumo.sumo_s
            } else {
                0.0
            },
            policy_s: self.policy_s,
            read_mode: format!("{:?}", self.sumo.mode()).to_lowercase(),
            observed_over_free_flow: if self.ff_sum > 0.0 {
                self.obs_sum / self.ff_sum
            } else {
                1.0
            },
            demand: demand.clone(),
            network: net.clone(),
            versions: Some(self.sumo.versions().clone().into()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::traffic::slowdown;

    #[test]
    fn rho_inverts_slowdown() {
        for &r in &[0.0, 0.3, 0.6, 0.8, 0.9] {
            let f = slowdown(r);
            assert!((rho_from_factor(f) - r).abs() < 1e-9, "{r}");
        }
        assert_eq!(rho_from_factor(0.5), 0.0);
        assert!((slowdown(rho_from_factor(10.0)) - 4.0).abs() < 1e-9);
    }
}
