//! The route files of a result folder, for the people who drive the routes and the tools they
//! plan with: `routes.geojson` (one feature per vehicle, for GIS tools), `routes.gpx` (one
//! timestamped track per vehicle, for navigation devices) and `legs.csv` (the streets to
//! follow, one row per street-level leg).
//!
//! Every time in these files counts from the moment the fleet starts: under SUMO that is the
//! end of the warm-up (`routes.csv` and `summary.json` keep SUMO's own clock, warm-up
//! included), under the built-in models it is 0. The GPX tracks and the legs put the
//! scenario's `[fleet] start_time` on that moment.

use super::result::{AgentSummary, Summary};
use super::Region;
use marvin_base::error::{Error, Result};
use marvin_base::fsutil::write_atomic;
use marvin_graph::graph::geo::haversine_m;
use marvin_graph::graph::Segment;
use serde_json::json;
use std::path::Path;
use time::format_description::well_known::Rfc3339;
use time::OffsetDateTime;

/// One segment of a vehicle's route as the route files tell it.
#[derive(Debug, Clone, PartialEq)]
pub struct Step {
    /// Local index of the segment in the region.
    pub seg: usize,
    /// When the vehicle entered it, seconds since the fleet started.
    pub entry_s: f64,
    /// When it left it (reached its end), seconds since the fleet started.
    pub exit_s: f64,
    /// Metres of it driven: its length, or 0 where the vehicle did not drive it (the start
    /// segment of a built-in model, the segment a SUMO vehicle was on when the run ended).
    pub driven_m: f64,
}

/// A vehicle's route as steps, from its summary. `routes.csv` times mean different things per
/// traffic model, and this is where they are made one: the built-in models place a vehicle at
/// the end of its start segment at time 0 and record the time each later segment was
/// finished; SUMO records the time each segment was entered, warm-up included, and a vehicle
/// that got home finished its start segment at the end of its time.
pub fn steps(a: &AgentSummary, region: &Region, traffic: &str, warmup_s: f64) -> Result<Vec<Step>> {
    let segs: Vec<usize> = a
        .route
        .iter()
        .map(|k| {
            region.by_key.get(k).copied().ok_or_else(|| {
                Error::Invalid(format!(
                    "vehicle {}: segment {k:?} of its route is not in the region",
                    a.agent
                ))
            })
        })
        .collect::<Result<_>>()?;
    let t = &a.route_times_s;
    let n = segs.len().min(t.len());
    let len = |v: usize| region.segments[v].length_m;
    let mut out = Vec::with_capacity(n);
    if traffic == "sumo" {
        let rel = |x: f64| (x - warmup_s).max(0.0);
        for k in 0..n {
            let entry = rel(t[k]);
            let (exit, driven) = if k + 1 < n {
                (rel(t[k + 1]).max(entry), len(segs[k]))
            } else if a.status == "home" {
                // The vehicle's time runs from its insertion to the end of its start segment.
                (rel(t[0] + a.time_s).max(entry), len(segs[k]))
            } else {
                (entry, 0.0)
            };
            out.push(Step {
                seg: segs[k],
                entry_s: entry,
                exit_s: exit,
                driven_m: driven,
            });
        }
    } else {
        for k in 0..n {
            let exit = t[k].max(0.0);
            let (entry, driven) = if k == 0 {
                (exit, 0.0)
            } else {
                (t[k - 1].max(0.0), len(segs[k]))
            };
            out.push(Step {
                seg: segs[k],
                entry_s: entry,
                exit_s: exit.max(entry),
                driven_m: driven,
            });
        }
    }
    Ok(out)
}

/// The drawn lines of a route: each segment's geometry in driving order, joined where one
/// segment ends where the next begins; a gap (a SUMO teleport) starts a new line.
pub fn route_lines(steps: &[Step], segments: &[Segment]) -> Vec<Vec<[f64; 2]>> {
    let mut parts: Vec<Vec<[f64; 2]>> = Vec::new();
    for s in steps {
        let g = &segments[s.seg].geometry;
        match parts.last_mut() {
            Some(line) if line.last() == g.first() => line.extend_from_slice(&g[1..]),
            _ => parts.push(g.clone()),
        }
    }
    parts
}

/// Street-level legs: consecutive segments of one street (the same name, or the same OSM way
/// where unnamed) as one instruction.
#[derive(Debug, Clone, PartialEq)]
pub struct Leg {
    /// Street name; empty where the way has none.
    pub street: String,
    /// Steps of the route in the leg, `first..last` inclusive.
    pub first: usize,
    /// Last step of the leg.
    pub last: usize,
    /// Metres driven on the leg.
    pub distance_m: f64,
    /// Entry into its first segment, seconds since the fleet started.
    pub start_s: f64,
    /// Exit from its last segment minus its start, seconds.
    pub duration_s: f64,
}

/// Merges a route's steps into legs.
pub fn legs(steps: &[Step], segments: &[Segment]) -> Vec<Leg> {
    let mut out: Vec<Leg> = Vec::new();
    for (k, s) in steps.iter().enumerate() {
        let seg = &segments[s.seg];
        let same = out.last().is_some_and(|l| {
            let prev = &segments[steps[l.last].seg];
            prev.way_id == seg.way_id || (seg.name.is_some() && prev.name == seg.name)
        });
        if same {
            if let Some(l) = out.last_mut() {
                l.last = k;
                l.distance_m += s.driven_m;
                l.duration_s = s.exit_s - l.start_s;
            }
        } else {
            out.push(Leg {
                street: seg.name.clone().unwrap_or_default(),
                first: k,
                last: k,
                distance_m: s.driven_m,
                start_s: s.entry_s,
                duration_s: s.exit_s - s.entry_s,
            });
        }
    }
    out
}

/// `t0` plus `s` seconds, to the millisecond (what GPS devices keep).
fn at(t0: OffsetDateTime, s: f64) -> OffsetDateTime {
    t0 + time::Duration::milliseconds((s * 1000.0).round() as i64)
}

fn rfc3339(t: OffsetDateTime) -> String {
    // Formatting a valid date in RFC 3339 fails only for years beyond 9999.
    t.format(&Rfc3339).unwrap_or_default()
}

/// The three route files of a result folder, written atomically; the caller writes the
/// summary after them.
pub fn write(dir: &Path, s: &Summary, region: &Region, t0: OffsetDateTime) -> Result<()> {
    let routes: Vec<Vec<Step>> = s
        .agents
        .iter()
        .map(|a| steps(a, region, &s.traffic, s.warmup_s))
        .collect::<Result<_>>()?;
    write_geojson(&dir.join("routes.geojson"), s, region, &routes, t0)?;
    write_gpx(&dir.join("routes.gpx"), s, region, &routes, t0)?;
    write_legs(&dir.join("legs.csv"), s, region, &routes, t0)
}

fn write_geojson(
    path: &Path,
    s: &Summary,
    region: &Region,
    routes: &[Vec<Step>],
    t0: OffsetDateTime,
) -> Result<()> {
    let segs = &region.segments;
    let features = s.agents.iter().zip(routes).map(|(a, r)| {
        let lines = route_lines(r, segs);
        let geometry = match lines.len() {
            1 => geojson::Geometry::new_line_string(lines.into_iter().flatten()),
            _ => geojson::Geometry::new_multi_line_string(lines),
        };
        let round = |x: f64| (x * 10.0).round() / 10.0;
        let props = json!({
            "vehicle": a.agent,
            "start": a.start,
            "status": a.status,
            "segments": a.route,
            "entry_s": r.iter().map(|x| round(x.entry_s)).collect::<Vec<_>>(),
            "exit_s": r.iter().map(|x| round(x.exit_s)).collect::<Vec<_>>(),
            "street_names": r.iter().map(|x| segs[x.seg].name.clone()).collect::<Vec<_>>(),
            "way_ids": r.iter().map(|x| segs[x.seg].way_id).collect::<Vec<_>>(),
            "distance_m": round(r.iter().map(|x| x.driven_m).sum::<f64>()),
            "duration_s": round(r.last().map_or(0.0, |x| x.exit_s) - r.first().map_or(0.0, |x| x.entry_s)),
            "start_time": rfc3339(at(t0, r.first().map_or(0.0, |x| x.entry_s))),
            "end_time": rfc3339(at(t0, r.last().map_or(0.0, |x| x.exit_s))),
        });
        geojson::Feature {
            geometry: Some(geometry),
            properties: props.as_object().cloned(),
            ..geojson::Feature::default()
        }
    });
    let mut fc = geojson::FeatureCollection::new(features);
    let mut about = geojson::JsonObject::new();
    about.insert("scenario".into(), json!(s.scenario));
    about.insert("traffic".into(), json!(s.traffic));
    about.insert("fleet_start_time".into(), json!(rfc3339(t0)));
    about.insert(
        "times".into(),
        json!("entry_s and exit_s are seconds since the fleet started (SUMO's warm-up excluded)"),
    );
    fc.foreign_members = Some(about);
    let bytes = serde_json::to_vec(&fc).map_err(|source| Error::Json {
        path: path.to_path_buf(),
        source,
    })?;
    write_atomic(path, &bytes)
}

fn write_gpx(
    path: &Path,
    s: &Summary,
    region: &Region,
    routes: &[Vec<Step>],
    t0: OffsetDateTime,
) -> Result<()> {
    let segs = &region.segments;
    let tracks = s
        .agents
        .iter()
        .zip(routes)
        .map(|(a, r)| {
            let mut points: Vec<gpx::Waypoint> = Vec::new();
            let mut last: Option<[f64; 2]> = None;
            for step in r {
                let g = &segs[step.seg].geometry;
                let total: f64 = g.windows(2).map(|w| haversine_m(w[0], w[1])).sum();
                let mut along = 0.0;
                for (j, &p) in g.iter().enumerate() {
                    if j > 0 {
                        along += haversine_m(g[j - 1], p);
                    }
                    // A segment's first point is the previous one's last: written once.
                    if last == Some(p) {
                        continue;
                    }
                    let f = if total > 0.0 { along / total } else { 1.0 };
                    let t = step.entry_s + f * (step.exit_s - step.entry_s);
                    let mut w = gpx::Waypoint::new(geo_types::Point::new(p[0], p[1]));
                    w.time = Some(at(t0, t).into());
                    points.push(w);
                    last = Some(p);
                }
            }
            let mut track = gpx::Track::new();
            track.name = Some(format!("vehicle {}", a.agent));
            track.description = Some(format!("starts on {}", a.start));
            track.segments = vec![gpx::TrackSegment { points }];
            track
        })
        .collect();
    let doc = gpx::Gpx {
        version: gpx::GpxVersion::Gpx11,
        creator: Some("marvin".into()),
        tracks,
        ..gpx::Gpx::default()
    };
    let mut bytes = Vec::new();
    gpx::write(&doc, &mut bytes).map_err(|e| Error::Export {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    write_atomic(path, &bytes)
}

fn write_legs(
    path: &Path,
    s: &Summary,
    region: &Region,
    routes: &[Vec<Step>],
    t0: OffsetDateTime,
) -> Result<()> {
    let segs = &region.segments;
    let err = |e: csv::Error| Error::Export {
        path: path.to_path_buf(),
        message: e.to_string(),
    };
    let mut w = csv::Writer::from_writer(Vec::new());
    w.write_record([
        "vehicle",
        "leg",
        "street",
        "from",
        "to",
        "first_segment",
        "last_segment",
        "segments",
        "distance_m",
        "start_s",
        "duration_s",
        "start_time",
    ])
    .map_err(err)?;
    for (a, r) in s.agents.iter().zip(routes) {
        let legs = legs(r, segs);
        let key = |k: usize| segs[r[k].seg].key();
        for (i, l) in legs.iter().enumerate() {
            // A leg runs from the street it turns off to the street it turns into; without a
            // named street there, the segment key says where.
            let from = i
                .checked_sub(1)
                .map(|p| legs[p].street.clone())
                .filter(|n| !n.is_empty())
                .unwrap_or_else(|| key(l.first));
            let to = legs
                .get(i + 1)
                .map(|n| n.street.clone())
                .filter(|n| !n.is_empty())
                .unwrap_or_else(|| key(l.last));
            w.write_record([
                a.agent.to_string(),
                i.to_string(),
                l.street.clone(),
                from,
                to,
                key(l.first),
                key(l.last),
                (l.last - l.first + 1).to_string(),
                format!("{:.1}", l.distance_m),
                format!("{:.1}", l.start_s),
                format!("{:.1}", l.duration_s),
                rfc3339(at(t0, l.start_s)),
            ])
            .map_err(err)?;
        }
    }
    let bytes = w.into_inner().map_err(|e| Error::Export {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    write_atomic(path, &bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn seg(id: u32, way: i64, name: Option<&str>, geometry: Vec<[f64; 2]>) -> Segment {
        Segment {
            id,
            way_id: way,
            piece: id,
            forward: true,
            from_node: 0,
            to_node: 0,
            length_m: 100.0,
            speed_mps: 10.0,
            lanes: 1,
            class: marvin_graph::graph::road::HighwayClass::Residential,
            name: name.map(Into::into),
            geometry,
            midpoint: [0.0, 0.0],
            twin: None,
        }
    }

    fn step(seg: usize, entry_s: f64) -> Step {
        Step {
            seg,
            entry_s,
            exit_s: entry_s + 10.0,
            driven_m: 100.0,
        }
    }

    /// Two named pieces of one street are one leg, an unnamed way is its own, and a segment
    /// that does not start where the last one ended begins a new line.
    #[test]
    fn streets_merge_into_legs_and_gaps_split_lines() {
        let segs = vec![
            seg(0, 1, Some("Hauptstraße"), vec![[0.0, 0.0], [0.001, 0.0]]),
            seg(1, 2, Some("Hauptstraße"), vec![[0.001, 0.0], [0.002, 0.0]]),
            seg(2, 3, None, vec![[0.002, 0.0], [0.002, 0.001]]),
            seg(3, 4, None, vec![[0.005, 0.005], [0.006, 0.005]]),
        ];
        let steps: Vec<Step> = (0..4).map(|k| step(k, 10.0 * k as f64)).collect();
        let l = legs(&steps, &segs);
        assert_eq!(l.len(), 3, "{l:?}");
        assert_eq!(
            (l[0].first, l[0].last, l[0].street.as_str()),
            (0, 1, "Hauptstraße")
        );
        assert_eq!((l[0].distance_m, l[0].duration_s), (200.0, 20.0));
        assert_eq!(l[2].start_s, 30.0);
        let lines = route_lines(&steps, &segs);
        assert_eq!(lines.len(), 2);
        assert_eq!(
            lines[0].len(),
            4,
            "joined segments share their junction point"
        );
    }
}
