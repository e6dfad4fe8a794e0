//! The route files of a result folder (`routes.geojson`, `routes.gpx`, `legs.csv`), read back
//! with the GIS crates that other tools are built on, against `routes.csv` and `summary.json`
//! of the same run: a macro run of a shipped scenario and a SUMO run (through the binary, one
//! process per simulation, as in tests/sumo.rs).

use marvin::scenario::{Region, Scenario};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::str::FromStr;
use time::format_description::well_known::Rfc3339;
use time::OffsetDateTime;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn marvin(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_marvin"))
        .args(args)
        .env("MARVIN_VENV", marvin::project::venv().path)
        .output()
        .expect("run marvin")
}

fn run(scenario: &Path, out: &Path, traffic: &str) {
    let o = marvin(&[
        "run",
        scenario.to_str().expect("utf8"),
        "--traffic",
        traffic,
        "--out",
        out.to_str().expect("utf8"),
        "--quiet",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

fn read(dir: &Path, name: &str) -> String {
    std::fs::read_to_string(dir.join(name)).unwrap_or_else(|e| panic!("{name}: {e}"))
}

/// `routes.csv` per vehicle: (time_s, segment) in order.
fn routes_csv(dir: &Path) -> BTreeMap<usize, Vec<(f64, String)>> {
    let mut r = csv::Reader::from_path(dir.join("routes.csv")).expect("routes.csv");
    let mut out: BTreeMap<usize, Vec<(f64, String)>> = BTreeMap::new();
    for row in r.records() {
        let row = row.expect("row");
        let order: usize = row[1].parse().expect("order");
        let v = out.entry(row[0].parse().expect("agent")).or_default();
        assert_eq!(order, v.len(), "routes.csv in order");
        v.push((row[2].parse().expect("time"), row[3].to_string()));
    }
    out
}

fn numbers(v: &serde_json::Value) -> Vec<f64> {
    v.as_array()
        .expect("array")
        .iter()
        .map(|x| x.as_f64().expect("number"))
        .collect()
}

/// Checks the three route files of `dir` against its routes.csv and summary.json: one
/// feature, track and set of legs per vehicle, every segment entered present in order, times
/// non-decreasing and counted from the fleet's start, GPX stamped from `start`, legs summing to
/// the route's distance.
fn check(dir: &Path, region: &Region, start: OffsetDateTime) {
    let summary: serde_json::Value =
        serde_json::from_str(&read(dir, "summary.json")).expect("json");
    let agents = summary["agents"].as_array().expect("agents");
    let warmup = summary["warmup_s"].as_f64().expect("warmup_s");
    let sumo = summary["traffic"] == "sumo";
    let csv_routes = routes_csv(dir);
    assert_eq!(csv_routes.len(), agents.len());

    let fc = geojson::FeatureCollection::from_str(&read(dir, "routes.geojson")).expect("geojson");
    assert_eq!(fc.features.len(), agents.len(), "one feature per vehicle");
    let gpx = gpx::read(std::fs::File::open(dir.join("routes.gpx")).expect("gpx")).expect("gpx");
    assert_eq!(gpx.tracks.len(), agents.len(), "one track per vehicle");
    let mut legs: BTreeMap<usize, Vec<csv::StringRecord>> = BTreeMap::new();
    let mut lr = csv::Reader::from_path(dir.join("legs.csv")).expect("legs.csv");
    assert_eq!(
        lr.headers().expect("header").iter().collect::<Vec<_>>()[..5],
        ["vehicle", "leg", "street", "from", "to"]
    );
    for row in lr.records() {
        let row = row.expect("leg");
        legs.entry(row[0].parse().expect("vehicle"))
            .or_default()
            .push(row);
    }

    let mut moved = 0;
    for (i, f) in fc.features.iter().enumerate() {
        let p = f.properties.as_ref().expect("properties");
        assert_eq!(p["vehicle"].as_u64(), Some(i as u64));
        let csv_route = &csv_routes[&i];
        let keys: Vec<&str> = p["segments"]
            .as_array()
            .expect("segments")
            .iter()
            .map(|k| k.as_str().expect("key"))
            .collect();
        let want: Vec<&str> = csv_route.iter().map(|(_, k)| k.as_str()).collect();
        assert_eq!(
            keys, want,
            "vehicle {i}: every segment of routes.csv, in order"
        );
        assert_eq!(p["start"].as_str(), Some(want[0]));
        let segs: Vec<&marvin::graph::Segment> = keys
            .iter()
            .map(|k| &region.segments[region.by_key[*k]])
            .collect();
        let ways: Vec<i64> = p["way_ids"]
            .as_array()
            .expect("way ids")
            .iter()
            .map(|w| w.as_i64().expect("way id"))
            .collect();
        assert_eq!(ways, segs.iter().map(|s| s.way_id).collect::<Vec<_>>());
        assert_eq!(p["street_names"].as_array().map(Vec::len), Some(keys.len()));
        let entry = numbers(&p["entry_s"]);
        let exit = numbers(&p["exit_s"]);
        assert_eq!((entry.len(), exit.len()), (keys.len(), keys.len()));
        assert!(
            entry.windows(2).all(|w| w[0] <= w[1]),
            "vehicle {i}: {entry:?}"
        );
        assert!(entry.iter().zip(&exit).all(|(a, b)| a <= b));
        assert!(entry[0] >= 0.0);
        // Times count from the fleet's start: SUMO's entry times less the warm-up; the
        // built-in models record the end of each segment.
        for (k, (t, _)) in csv_route.iter().enumerate() {
            let mine = if sumo { entry[k] + warmup } else { exit[k] };
            assert!(
                (mine - t).abs() <= 0.11,
                "vehicle {i} step {k}: {mine} vs {t}"
            );
        }
        // The geometry runs from the start segment's first point to the last segment's end.
        let coords: Vec<Vec<f64>> = match &f.geometry.as_ref().expect("geometry").value {
            geojson::GeometryValue::LineString { coordinates } => {
                coordinates.iter().map(|c| c.as_slice().to_vec()).collect()
            }
            geojson::GeometryValue::MultiLineString { coordinates } => {
                assert!(coordinates.len() > 1, "a MultiLineString only for gaps");
                coordinates
                    .iter()
                    .flatten()
                    .map(|c| c.as_slice().to_vec())
                    .collect()
            }
            other => panic!("vehicle {i}: {other:?}"),
        };
        let first = segs[0].geometry[0];
        let last = *segs[segs.len() - 1].geometry.last().expect("points");
        // Coordinates travel as decimal text: equal up to the last bits of a double.
        let near =
            |a: [f64; 2], b: [f64; 2]| (a[0] - b[0]).abs() < 1e-9 && (a[1] - b[1]).abs() < 1e-9;
        let xy = |c: &[f64]| [c[0], c[1]];
        assert!(
            near(xy(&coords[0]), first),
            "vehicle {i} starts at its start segment"
        );
        assert!(
            near(xy(&coords[coords.len() - 1]), last),
            "vehicle {i} ends at its last"
        );
        let points: usize = segs.iter().map(|s| s.geometry.len()).sum();
        assert!(coords.len() <= points && coords.len() + segs.len() > points);

        let track = &gpx.tracks[i];
        assert_eq!(track.name.as_deref(), Some(format!("vehicle {i}").as_str()));
        assert_eq!(track.segments.len(), 1);
        let times: Vec<OffsetDateTime> = track.segments[0]
            .points
            .iter()
            .map(|w| w.time.expect("timestamped").into())
            .collect();
        assert_eq!(times.len(), coords.len(), "a trackpoint per vertex");
        assert!(times.windows(2).all(|w| w[0] <= w[1]), "vehicle {i}");
        let ms = |s: f64| time::Duration::milliseconds((s * 1000.0).round() as i64);
        let off = |t: OffsetDateTime, s: f64| (t - (start + ms(s))).abs();
        assert!(
            off(times[0], entry[0]) <= ms(0.05),
            "{} vs {start}",
            times[0]
        );
        let end = *exit.last().expect("steps");
        assert!(off(times[times.len() - 1], end) <= ms(0.05));
        for (w, c) in track.segments[0].points.iter().zip(&coords) {
            assert!(
                near([w.point().x(), w.point().y()], [c[0], c[1]]),
                "vehicle {i}"
            );
        }

        let distance = p["distance_m"].as_f64().expect("distance");
        let vl = &legs[&i];
        let leg_m: f64 = vl.iter().map(|r| r[8].parse::<f64>().expect("m")).sum();
        assert!(
            (leg_m - distance).abs() <= 0.05 * vl.len() as f64 + 0.1,
            "vehicle {i}: legs {leg_m} m, route {distance} m"
        );
        let leg_segs: usize = vl.iter().map(|r| r[7].parse::<usize>().expect("n")).sum();
        assert_eq!(leg_segs, keys.len(), "legs cover the route");
        assert_eq!(&vl[0][5], want[0]);
        assert_eq!(&vl[vl.len() - 1][6], want[want.len() - 1]);
        let t0 = OffsetDateTime::parse(&vl[0][11], &Rfc3339).expect("start_time");
        assert_eq!(t0, start + ms(entry[0]));
        let summary_m = agents[i]["distance_m"].as_f64().expect("distance_m");
        // SUMO's summary counts a segment once the vehicle has left it, so a last segment that
        // did not end at home is driven in the route files but not yet in the summary.
        let tail = if sumo {
            segs[segs.len() - 1].length_m
        } else {
            0.0
        };
        if agents[i]["teleports"] == 0 {
            let d = distance - summary_m;
            assert!(
                d.abs() < 0.5 || (d - tail).abs() < 0.5,
                "vehicle {i}: {distance} m in the route files, {summary_m} m in the summary"
            );
        }
        if keys.len() > 1 {
            moved += 1;
        }
    }
    assert!(moved > 0, "some vehicle drove");
}

/// A macro run of a shipped scenario, its start time the documented default.
#[test]
fn a_macro_run_writes_route_files_that_gis_crates_read_back() {
    let sc = root().join("scenarios/bautzen.toml");
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("res");
    run(&sc, &out, "macro");
    let scenario = Scenario::load(&sc).expect("scenario");
    assert_eq!(
        scenario.fleet.start_time, None,
        "the test is of the default"
    );
    let start =
        OffsetDateTime::parse(marvin::scenario::DEFAULT_START_TIME, &Rfc3339).expect("time");
    check(&out, &scenario.region().expect("region"), start);
}

/// A SUMO run: its route files count from the end of the warm-up, and the GPX clock is the
/// scenario's own start time, offset included.
#[cfg(feature = "sumo")]
#[test]
fn a_sumo_run_writes_route_files_counted_from_the_fleet_start() {
    assert!(
        marvin::sumo::venv_ready(&marvin::project::venv().path),
        "SUMO venv missing: run scripts/setup-sumo.sh (CI does)"
    );
    let dir = tempfile::tempdir().expect("tempdir");
    let text = format!(
        r#"name = "aberdeen-routes"
network = "{}"
seed = 4
passes = "uniform:2"

[region]
segments = 60
seed = 5

[fleet]
size = 2
start_time = "2026-03-02T06:30:00+01:00"

[traffic]
demand = "light"
warmup_s = 60
"#,
        root().join("networks/aberdeen.osm.pbf").display()
    );
    let sc = dir.path().join("routes.toml");
    std::fs::write(&sc, text).expect("write scenario");
    let out = dir.path().join("res");
    run(&sc, &out, "sumo");
    let scenario = Scenario::load(&sc).expect("scenario");
    let start = OffsetDateTime::parse("2026-03-02T05:30:00Z", &Rfc3339).expect("time");
    let csv_routes = routes_csv(&out);
    assert!(
        csv_routes.values().all(|r| r[0].0 >= 60.0),
        "routes.csv keeps SUMO's clock"
    );
    check(&out, &scenario.region().expect("region"), start);
}
