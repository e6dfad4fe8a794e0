//! Background demand a region can carry (`demand = "auto"`, `marvin sumo calibrate`): short
//! SUMO runs of the background traffic alone, without the fleet, at rising rates per
//! lane-kilometre; the highest rate at which the region keeps flowing on every seed tried is the
//! region's.
//!
//! A run fills the network for `fill_s` simulated seconds and then measures `window_s`. The
//! region keeps flowing when, in that window,
//! - few vehicles are teleported ([`MAX_TELEPORT_SHARE`] of those inserted, at least
//!   [`MIN_TELEPORTS`] allowed): SUMO teleports a vehicle that has waited `time_to_teleport_s` in a queue, its own
//!   sign of a jam;
//! - nearly every vehicle SUMO loaded got onto the network ([`MAX_NOT_INSERTED_SHARE`]): an
//!   entry blocked by a queue drops vehicles after [`MAX_DEPART_DELAY_S`];
//! - the network does not fill up: the straight line fitted to the vehicles on the network over
//!   the window rises by at most [`MAX_RISE`] of their mean (at least [`MIN_RISE`] vehicles),
//!   plus [`RISE_SLACK`] times its square root. A region in steady flow holds a constant number; a region that jams fills.
//!
//! The window is as long as a run of the scenario (`max_time_s`) because jams start slowly: on
//! the 2,000-segment Monaco region at 20 vehicles/h per lane-km, seed 2, the network held 425
//! vehicles after 30 minutes and 452 after an hour, then 584, 739 and 920 at each further half
//! hour, with almost no teleports (queues creep, so nobody waits `time_to_teleport_s`); a
//! 30-minute window passed it. At 12 per lane-km the same seed flowed for two hours (a rise of
//! 11) and then filled from about 400 vehicles to 1,200 by the eighth hour. A run stops early
//! once its teleports exceed what the whole window may have, or the network holds
//! [`EARLY_FILL`] times what it held in the window's first quarter.
//!
//! Rates start at [`START_RATE`] vehicles/h per lane-km and double until one fails (or reach
//! [`MAX_RATE`]), or halve until one flows; two geometric bisections between the last rate that
//! flowed and the first that did not follow. The short runs use the run's own SUMO command line
//! ([`cosim::traffic_args`]): the scenario's network, step and teleport time.
//!
//! [`cosim::traffic_args`]: super::cosim
//! [`MAX_DEPART_DELAY_S`]: super::cosim::MAX_DEPART_DELAY_S

use crate::scenario::result::{Calibration, CalibrationTrial};
use crate::scenario::{Region, Scenario, DEMAND_LEVELS};
use marvin_base::error::Result;
use marvin_base::fsutil::write_atomic;
use marvin_graph::picture::{Chart, Curve, Painter};
use std::fmt::Write as _;
use std::path::Path;

/// Simulated seconds before the measured window: trips are at most
/// [`MAX_TRIP_S`](super::demand::MAX_TRIP_S) of free-flow driving, so after ten minutes the
/// network holds what it will hold in steady flow.
pub const FILL_S: f64 = 600.0;
/// First rate tried, vehicles per hour per lane-km (half the `light` level).
pub const START_RATE: f64 = 5.0;
/// Highest rate tried, vehicles per hour per lane-km (four times `heavy`).
pub const MAX_RATE: f64 = 160.0;
/// Below this rate the region is said to carry no background traffic.
pub const MIN_RATE: f64 = 0.5;
/// Bisections between the last rate that flowed and the first that did not.
pub const BISECTIONS: usize = 2;
/// Largest share of inserted vehicles that may be teleported. A network in steady flow still
/// has a few: two vehicles that block each other at an awkward junction wait until SUMO
/// teleports one (Monaco at 5 vehicles/h per lane-km, seed 2: 17 teleports of 3,122 vehicles
/// in two hours, with the number on the network flat), so the share is a jam's only where it
/// is large; a slow jam shows in the rise instead.
pub const MAX_TELEPORT_SHARE: f64 = 0.01;
/// Largest share of loaded vehicles that may never be inserted.
pub const MAX_NOT_INSERTED_SHARE: f64 = 0.01;
/// Largest rise over the window of the line fitted to the vehicles on the network, as a share
/// of their mean.
pub const MAX_RISE: f64 = 0.10;
/// Vehicles the rise test allows on top of [`MAX_RISE`]: this many times the square root of the
/// mean (the count of a region in steady flow varies about as a Poisson count does).
pub const RISE_SLACK: f64 = 2.0;
/// The least rise the test allows, vehicles: a small region holding a dozen vehicles may keep a
/// queue of a few more at one junction for hours and still carry a fleet (Moscow's major roads
/// at 8 vehicles/h per lane-km: a rise of about 14 over two hours, and the fleet's runs on
/// seeds 1-3 completed with at most one teleport).
pub const MIN_RISE: f64 = 20.0;
/// A run stops early, jammed, once the network holds this many times what it held in the
/// window's first quarter (plus the slack of the rise test).
pub const EARLY_FILL: f64 = 1.5;
/// Simulated seconds between two counts of the vehicles on the network.
#[cfg(feature = "sumo-in-process")]
const SAMPLE_S: f64 = 30.0;

/// How a calibration runs.
#[derive(Debug, Clone)]
pub struct Options {
    /// Background seeds: a rate flows only if it flows on every one.
    pub seeds: Vec<u64>,
    /// Simulated seconds before the measured window.
    pub fill_s: f64,
    /// Simulated seconds measured.
    pub window_s: f64,
}

impl Options {
    /// The default fill, and a window as long as a run of `scenario` (its `max_time_s`): the
    /// region must keep flowing for as long as the fleet drives in it.
    pub fn for_scenario(scenario: &Scenario, seeds: Vec<u64>) -> Options {
        Options {
            seeds,
            fill_s: FILL_S,
            window_s: scenario.traffic.max_time_s,
        }
    }
}

/// The criteria in words, for the record.
pub fn criteria(o: &Options) -> String {
    format!(
        "after {:.0} s of filling, over {:.0} s: teleports at most {:.1}% of inserted vehicles \
         (at least {MIN_TELEPORTS:.0} allowed), at most {:.0}% of loaded vehicles never inserted, and the line \
         fitted to the vehicles on the network rising by at most {:.0}% of their mean (at \
         least {MIN_RISE:.0} vehicles) plus {RISE_SLACK:.0}·sqrt(mean)",
        o.fill_s,
        o.window_s,
        MAX_TELEPORT_SHARE * 100.0,
        MAX_NOT_INSERTED_SHARE * 100.0,
        MAX_RISE * 100.0
    )
}

/// The rise over the window of the least-squares line through `points` (seconds, vehicles)
/// from `from` to `to`, and the mean of the vehicles there.
pub fn rise(points: &[(f64, f64)], from: f64, to: f64) -> (f64, f64) {
    let p: Vec<(f64, f64)> = points
        .iter()
        .copied()
        .filter(|(t, _)| *t >= from && *t <= to)
        .collect();
    if p.len() < 2 {
        return (0.0, p.first().map_or(0.0, |q| q.1));
    }
    let k = p.len() as f64;
    let mt = p.iter().map(|q| q.0).sum::<f64>() / k;
    let mn = p.iter().map(|q| q.1).sum::<f64>() / k;
    let sxx: f64 = p.iter().map(|q| (q.0 - mt).powi(2)).sum();
    let sxy: f64 = p.iter().map(|q| (q.0 - mt) * (q.1 - mn)).sum();
    let slope = if sxx > 0.0 { sxy / sxx } else { 0.0 };
    (slope * (to - from), mn)
}

/// Teleports allowed whatever the share: a small region's few vehicles can still meet at an
/// awkward junction now and then (Heidelberg's 131 segments at 5 vehicles/h per lane-km, seed 2:
/// 4 teleports of 337 vehicles in six hours, with two or three on the network at a time).
pub const MIN_TELEPORTS: f64 = 5.0;

/// Teleports a window of `departed` inserted vehicles may have.
fn teleport_allowance(departed: f64) -> f64 {
    (MAX_TELEPORT_SHARE * departed).max(MIN_TELEPORTS)
}

/// Judges a trial by the criteria: sets `flows` and `verdict`.
pub fn judge(t: &mut CalibrationTrial) {
    let allowed = teleport_allowance(t.departed as f64);
    let not_inserted_share = if t.loaded > 0 {
        t.not_inserted as f64 / t.loaded as f64
    } else {
        0.0
    };
    let limit =
        (MAX_RISE * t.mean_on_network).max(MIN_RISE) + RISE_SLACK * t.mean_on_network.sqrt();
    let why = if t.teleports as f64 > allowed {
        Some(format!(
            "jams: {} teleports of {} inserted (at most {allowed:.0})",
            t.teleports, t.departed
        ))
    } else if not_inserted_share > MAX_NOT_INSERTED_SHARE {
        Some(format!(
            "entries blocked: {} of {} loaded vehicles never inserted",
            t.not_inserted, t.loaded
        ))
    } else if t.rise > limit {
        Some(format!(
            "fills up: the vehicles on the network rise by {:.0} over the window (mean {:.0}, at most {limit:.0})",
            t.rise, t.mean_on_network
        ))
    } else {
        None
    };
    t.flows = why.is_none();
    t.verdict = why.unwrap_or_else(|| {
        format!(
            "flows: {} teleports of {} inserted, {:.0} vehicles on the network, rising {:+.0}",
            t.teleports, t.departed, t.mean_on_network, t.rise
        )
    });
}

/// A rate rounded for people: two significant digits.
fn round_rate(r: f64) -> f64 {
    if r <= 0.0 {
        return 0.0;
    }
    let scale = 10f64.powf(r.log10().floor() - 1.0);
    (r / scale).round() * scale
}

/// The search over rates (vehicles/h per lane-km): `flows(rate)` runs whatever trials a rate
/// needs. Returns the highest rate that flowed (0 if none did) and whether it is the cap.
pub fn search(max_rate: f64, mut flows: impl FnMut(f64) -> Result<bool>) -> Result<(f64, bool)> {
    let max_rate = max_rate.min(MAX_RATE);
    let mut pass: Option<f64> = None;
    let mut fail: Option<f64> = None;
    let mut r = START_RATE.min(max_rate);
    if flows(r)? {
        pass = Some(r);
        while r < max_rate {
            r = (r * 2.0).min(max_rate);
            if flows(r)? {
                pass = Some(r);
            } else {
                fail = Some(r);
                break;
            }
        }
    } else {
        fail = Some(r);
        loop {
            r /= 2.0;
            if r < MIN_RATE {
                break;
            }
            if flows(r)? {
                pass = Some(r);
                break;
            }
            fail = Some(r);
        }
    }
    if let (Some(mut p), Some(mut f)) = (pass, fail) {
        for _ in 0..BISECTIONS {
            let m = round_rate((p * f).sqrt());
            if m <= p || m >= f {
                break;
            }
            if flows(m)? {
                p = m;
            } else {
                f = m;
            }
        }
        pass = Some(p);
    }
    let found = pass.unwrap_or(0.0);
    Ok((found, pass.is_some() && fail.is_none()))
}

/// The highest named level whose rate is at most `per_lane_km`.
pub fn level_at_or_below(per_lane_km: f64) -> String {
    DEMAND_LEVELS
        .iter()
        .rfind(|(_, k)| *k <= per_lane_km)
        .map_or("none", |(n, _)| n)
        .to_string()
}

/// Calibrates the demand of `region` (the scenario's region as SUMO holds it, its network built
/// under `run.out/sumo`), writing each trial's routes and SUMO's error log under
/// `run.out/sumo/calibrate`.
#[cfg(feature = "sumo-in-process")]
pub fn measure(
    scenario: &Scenario,
    region: &Region,
    run: &super::cosim::RunOptions,
    o: &Options,
) -> Result<Calibration> {
    let dir = run.out.join("sumo").join("calibrate");
    std::fs::create_dir_all(&dir).map_err(|e| crate::Error::io(&dir, e))?;
    let lane_km = region.lane_km();
    let mut trials: Vec<CalibrationTrial> = Vec::new();
    let max_rate = crate::scenario::MAX_DEMAND_VPH / lane_km.max(1e-9);
    let (per_lane_km, at_cap) = search(max_rate, |rate| {
        for &seed in &o.seeds {
            let t = trial(scenario, region, run, o, &dir, rate, seed)?;
            if run.progress {
                marvin_base::progress::note(format!(
                    "calibrate: {rate:.1} vehicles/h per lane-km ({:.0}/h), seed {seed}: {} ({:.0} s)",
                    t.vehicles_per_hour, t.verdict, t.wall_s
                ));
            }
            let flows = t.flows;
            trials.push(t);
            if !flows {
                return Ok(false);
            }
        }
        Ok(true)
    })?;
    Ok(Calibration {
        scenario: scenario.name.clone(),
        segments: region.len(),
        lane_km,
        seeds: o.seeds.clone(),
        fill_s: o.fill_s,
        window_s: o.window_s,
        criteria: criteria(o),
        trials,
        per_lane_km,
        vehicles_per_hour: (per_lane_km * lane_km).round(),
        level: level_at_or_below(per_lane_km),
        at_cap,
    })
}

/// Without the `sumo` feature there is no SUMO to calibrate with.
#[cfg(not(feature = "sumo-in-process"))]
pub fn measure(
    _scenario: &Scenario,
    _region: &Region,
    _run: &super::cosim::RunOptions,
    _o: &Options,
) -> Result<Calibration> {
    Err(super::without_feature())
}

/// The folder `marvin sumo calibrate` writes: what it found, a table, a picture, and the
/// network with each short run's routes.
pub const FOLDER: marvin_base::fsutil::FolderKind = marvin_base::fsutil::FolderKind {
    what: "a demand calibration",
    markers: &[JSON_FILE],
    entries: &[JSON_FILE, "calibration.md", "calibration.png", "sumo"],
};

/// The calibration's record in its folder.
pub const JSON_FILE: &str = "calibration.json";

/// Writes `calibration.json`, `calibration.md` (the trials as a table, with the line to put in
/// the scenario) and `calibration.png` (vehicles on the network over each trial) into `dir`.
pub fn write(dir: &Path, c: &Calibration, file: &Path, painter: &dyn Painter) -> Result<()> {
    let json = serde_json::to_string_pretty(c)
        .map_err(|e| crate::Error::Invalid(format!("calibration.json: {e}")))?;
    let seeds: Vec<String> = c.seeds.iter().map(u64::to_string).collect();
    let mut md = format!(
        "# Background demand of {}\n\nMade by `marvin sumo calibrate {} --seeds {}`: the \
         background traffic alone under SUMO, {} segments, {:.1} lane-km.\n\n",
        c.scenario,
        file.display(),
        seeds.join(","),
        c.segments,
        c.lane_km
    );
    let _ = writeln!(md, "Flowing means: {}.\n", c.criteria);
    let _ = writeln!(
        md,
        "| vehicles/h per lane-km | vehicles/h | seed | inserted | teleports | never inserted | on the network (mean) | rise over the window | verdict | wall s |\n|---:|---:|---:|---:|---:|---:|---:|---:|---|---:|"
    );
    for t in &c.trials {
        let _ = writeln!(
            md,
            "| {:.1} | {:.0} | {} | {} | {} | {} | {:.0} | {:+.0} | {} | {:.0} |",
            t.per_lane_km,
            t.vehicles_per_hour,
            t.seed,
            t.departed,
            t.teleports,
            t.not_inserted,
            t.mean_on_network,
            t.rise,
            t.verdict,
            t.wall_s
        );
    }
    let _ = writeln!(md, "\n{}", found_line(c));
    let chart = Chart {
        title: format!("{}: background vehicles on the network", c.scenario),
        xlabel: "simulated minutes".into(),
        ylabel: "vehicles".into(),
        curves: c
            .trials
            .iter()
            .map(|t| {
                let mark = if t.flows { "flows" } else { "jams" };
                Curve::new(
                    format!("{:.1}/lane-km, seed {} ({mark})", t.per_lane_km, t.seed),
                    t.on_network.iter().map(|&(s, n)| (s / 60.0, n)).collect(),
                )
            })
            .collect(),
        ..Chart::default()
    };
    write_atomic(&dir.join(JSON_FILE), json.as_bytes())?;
    write_atomic(&dir.join("calibration.md"), md.as_bytes())?;
    painter.charts(&dir.join("calibration.png"), (900, 500), &[&chart])
}

/// What was found, as the line a scenario takes.
pub fn found_line(c: &Calibration) -> String {
    if c.per_lane_km <= 0.0 {
        return format!(
            "Even {MIN_RATE} vehicles/h per lane-km jams this region: run it with `demand = \"none\"`."
        );
    }
    let more = if c.at_cap {
        " (the highest rate tried: the region may carry more)"
    } else {
        ""
    };
    format!(
        "Highest rate that flowed: {:.1} vehicles/h per lane-km{more}, {:.0} vehicles/h over the \
         region (at or above the `{}` level). In the scenario: `[traffic] demand = {:.0}`.",
        c.per_lane_km, c.vehicles_per_hour, c.level, c.vehicles_per_hour
    )
}

/// One short run of the background alone at `rate` vehicles/h per lane-km on `seed`. It stops
/// early once the window's teleports exceed what the whole window may have.
#[cfg(feature = "sumo-in-process")]
fn trial(
    scenario: &Scenario,
    region: &Region,
    run: &super::cosim::RunOptions,
    o: &Options,
    dir: &Path,
    rate: f64,
    seed: u64,
) -> Result<CalibrationTrial> {
    use super::{bridge_err, cosim, demand};
    let wall = std::time::Instant::now();
    let vph = rate * region.lane_km();
    let end = o.fill_s + o.window_s;
    let routes = dir.join(format!("seed{seed}-rate{rate}.rou.xml"));
    demand::write(region, vph, seed, end, &routes)?;
    let t = &scenario.traffic;
    let args = cosim::traffic_args(
        &run.out.join("sumo").join("region.net.xml"),
        &routes,
        t.step_s,
        seed,
        run.time_to_teleport_s.unwrap_or(t.time_to_teleport_s),
        &dir.join("sumo-errors.log"),
    );
    let mut sim =
        marvin_bridge::Sumo::start(&run.venv, &args, super::ReadMode::Poll).map_err(bridge_err)?;
    let expected = vph * o.window_s / 3600.0;
    let mut tr = CalibrationTrial {
        per_lane_km: rate,
        vehicles_per_hour: vph,
        seed,
        ..CalibrationTrial::default()
    };
    let (mut loaded, mut departed_all) = (0u64, 0u64);
    let mut next_sample = 0.0;
    let mut now = 0.0;
    while now < end {
        let rep = sim.step(&[]).map_err(bridge_err)?;
        now = rep.time;
        loaded += u64::try_from(rep.loaded).unwrap_or(0);
        departed_all += rep.departed.len() as u64;
        if now > o.fill_s {
            tr.departed += rep.departed.len() as u64;
            tr.teleports += rep.teleport_start.len() as u64;
        }
        // The count changes only when it is sampled, so the fill is judged only then.
        let mut full = false;
        if now >= next_sample {
            let running = sim.vehicle_count().map_err(bridge_err)?;
            tr.on_network.push((now, running as f64));
            next_sample += SAMPLE_S;
            full = filled(&tr.on_network, o);
        }
        if full || tr.teleports as f64 > teleport_allowance(expected) {
            break;
        }
    }
    sim.close().map_err(bridge_err)?;
    tr.simulated_s = now;
    tr.loaded = loaded;
    tr.not_inserted = loaded.saturating_sub(departed_all);
    (tr.rise, tr.mean_on_network) = rise(&tr.on_network, o.fill_s, now);
    if now < end {
        // Stopped early: the rise so far, over the whole window, at the rate it went.
        tr.rise *= o.window_s / (now - o.fill_s).max(SAMPLE_S);
    }
    judge(&mut tr);
    tr.wall_s = wall.elapsed().as_secs_f64();
    Ok(tr)
}

/// Whether the network, in the window's second quarter or later, holds [`EARLY_FILL`] times
/// what it held in the first (the short runs' early stop; without SUMO only the tests use it).
#[cfg_attr(not(feature = "sumo-in-process"), allow(dead_code))]
fn filled(points: &[(f64, f64)], o: &Options) -> bool {
    let q1 = o.fill_s + o.window_s / 4.0;
    let Some(&(t, n)) = points.last() else {
        return false;
    };
    if t < q1 {
        return false;
    }
    let first: Vec<f64> = points
        .iter()
        .filter(|(s, _)| *s >= o.fill_s && *s < q1)
        .map(|q| q.1)
        .collect();
    if first.is_empty() {
        return false;
    }
    let mean = first.iter().sum::<f64>() / first.len() as f64;
    n > EARLY_FILL * mean + RISE_SLACK * mean.sqrt() + MIN_RISE
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The search finds the onset of a region that flows up to a rate, to within the
    /// bisections, and says so when even the first rate jams or the cap flows.
    #[test]
    fn the_search_brackets_the_highest_flowing_rate() {
        let mut tried = Vec::new();
        let (r, cap) = search(1e9, |x| {
            tried.push(x);
            Ok(x <= 31.0)
        })
        .unwrap();
        assert!(!cap);
        // 5, 10, 20, 40 fail; then sqrt(20*40)=28 flows, sqrt(28*40)=33 fails.
        assert_eq!(tried, vec![5.0, 10.0, 20.0, 40.0, 28.0, 33.0]);
        assert_eq!(r, 28.0);
        let (r, cap) = search(1e9, |x| Ok(x <= 1.0)).unwrap();
        assert!(!cap);
        assert!((0.6..=1.0).contains(&r), "{r}");
        let (r, _) = search(1e9, |_| Ok(false)).unwrap();
        assert_eq!(r, 0.0);
        let (r, cap) = search(1e9, |_| Ok(true)).unwrap();
        assert!(cap);
        assert_eq!(r, MAX_RATE);
        // A region whose largest rate is below the first step tries that rate only.
        let (r, cap) = search(3.0, |_| Ok(true)).unwrap();
        assert_eq!((r, cap), (3.0, true));
    }

    fn trial(teleports: u64, departed: u64, mean: f64, rise: f64) -> CalibrationTrial {
        CalibrationTrial {
            departed,
            loaded: departed,
            teleports,
            mean_on_network: mean,
            rise,
            ..CalibrationTrial::default()
        }
    }

    /// Each criterion fails a trial on its own, with the numbers in the verdict.
    #[test]
    fn a_trial_fails_on_jams_blocked_entries_or_a_filling_network() {
        let mut ok = trial(5, 1000, 200.0, 40.0);
        judge(&mut ok);
        assert!(ok.flows, "{}", ok.verdict);
        let mut jam = trial(11, 1000, 200.0, 0.0);
        judge(&mut jam);
        assert!(
            !jam.flows && jam.verdict.contains("11 teleports"),
            "{}",
            jam.verdict
        );
        let mut fills = trial(0, 1000, 200.0, 60.0);
        judge(&mut fills);
        assert!(
            !fills.flows && fills.verdict.contains("fills up"),
            "{}",
            fills.verdict
        );
        let mut blocked = trial(0, 1000, 200.0, 0.0);
        blocked.loaded = 1100;
        blocked.not_inserted = 100;
        judge(&mut blocked);
        assert!(!blocked.flows && blocked.verdict.contains("never inserted"));
    }

    /// The fitted rise reads a steady count as flat and a filling one as its climb; a network
    /// that doubles after the first quarter stops the run.
    #[test]
    fn the_rise_is_the_fitted_climb_over_the_window() {
        let steady: Vec<(f64, f64)> = (0..100)
            .map(|i| {
                (
                    i as f64 * 30.0,
                    400.0 + if i % 2 == 0 { 20.0 } else { -20.0 },
                )
            })
            .collect();
        let (r, m) = rise(&steady, 0.0, 2970.0);
        assert!(r.abs() < 5.0 && (m - 400.0).abs() < 1.0, "{r} {m}");
        let climbing: Vec<(f64, f64)> = (0..100)
            .map(|i| (i as f64 * 30.0, 400.0 + i as f64 * 3.0))
            .collect();
        let (r, _) = rise(&climbing, 0.0, 2970.0);
        assert!((r - 297.0).abs() < 1e-6, "{r}");
        let o = Options {
            seeds: vec![1],
            fill_s: 0.0,
            window_s: 2400.0,
        };
        assert!(!filled(&climbing[..30], &o));
        let mut jam = climbing[..30].to_vec();
        jam.push((900.0, 1000.0));
        assert!(filled(&jam, &o));
    }

    #[test]
    fn levels_and_rounding_read_as_people_expect() {
        assert_eq!(level_at_or_below(28.0), "medium");
        assert_eq!(level_at_or_below(9.0), "none");
        assert_eq!(level_at_or_below(200.0), "heavy");
        assert_eq!(round_rate(28.284), 28.0);
        assert_eq!(round_rate(0.7346), 0.73);
        assert_eq!(round_rate(113.1), 110.0);
    }
}
