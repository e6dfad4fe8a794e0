//! `marvin scenario new` and the fleet's starts as a real fleet gives them: a depot, repeated
//! starts, `[lon, lat]` points. Every file is written and run in scratch folders outside the
//! repository, on a copy of a shipped extract, through the binary.

use marvin::graph::{self, road::RoadOptions};
use marvin::scenario::{Region, RegionSpec, Scenario};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// Bautzen: small enough for a run per test, with streets to choose a region from.
fn extract(dir: &Path) -> PathBuf {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("networks/bautzen.osm.pbf");
    let nets = dir.join("nets");
    std::fs::create_dir_all(&nets).expect("mkdir");
    let dst = nets.join("bautzen.osm.pbf");
    std::fs::copy(src, &dst).expect("copy extract");
    dst
}

fn marvin(cwd: &Path, args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_marvin"))
        .current_dir(cwd)
        .args(args)
        .output()
        .expect("run marvin")
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn summary(dir: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(dir.join("summary.json")).expect("summary.json");
    serde_json::from_str(&text).expect("summary parses")
}

/// The whole extract's region (what a scenario without a region key maps).
fn whole(net: &Path) -> Region {
    let g = graph::import(net, RoadOptions::default()).expect("import");
    Region::from_spec(&g, &RegionSpec::default(), net).expect("region")
}

/// A point a few metres beside the middle of segment `i` of `region`.
fn beside(region: &Region, i: usize) -> [f64; 2] {
    let m = graph::geo::polyline_midpoint(&region.segments[i].geometry);
    [m[0] + 0.00003, m[1] + 0.00002]
}

/// Each region form with a depot writes a file that runs as written from another folder: the
/// run completes and every vehicle starts on the depot's segment.
#[test]
fn scenario_new_writes_files_that_run_from_any_folder() {
    let dir = tempfile::tempdir().expect("tempdir");
    let net = extract(dir.path());
    let region = whole(&net);
    let depot = beside(&region, region.len() / 2);
    let depot_arg = format!("{},{}", depot[0], depot[1]);
    let (lo, hi) =
        graph::geo::bbox(region.segments.iter().flat_map(|s| s.geometry.iter())).expect("bbox");
    let pad = 0.001;
    let bbox = format!(
        "{},{},{},{}",
        lo[0] - pad,
        lo[1] - pad,
        hi[0] + pad,
        hi[1] + pad
    );
    // A GeoJSON outline around the same streets: a MultiPolygon of one part.
    let geojson = dir.path().join("area.geojson");
    let ring = format!(
        "[[{a},{b}],[{c},{b}],[{c},{d}],[{a},{d}],[{a},{b}]]",
        a = lo[0] - pad,
        b = lo[1] - pad,
        c = hi[0] + pad,
        d = hi[1] + pad
    );
    std::fs::write(
        &geojson,
        format!(
            r#"{{"type":"Feature","properties":{{}},"geometry":{{"type":"MultiPolygon","coordinates":[[{ring}]]}}}}"#
        ),
    )
    .expect("geojson");
    let centre = format!("{},{}", depot[0], depot[1]);
    let forms: [(&str, Vec<&str>); 3] = [
        ("bbox", vec!["--bbox", &bbox]),
        ("centre", vec!["--centre", &centre, "--segments", "20"]),
        (
            "polygon",
            vec!["--polygon", geojson.to_str().expect("utf8")],
        ),
    ];
    let author = dir.path().join("author");
    let elsewhere = dir.path().join("elsewhere");
    std::fs::create_dir_all(&author).expect("mkdir");
    std::fs::create_dir_all(&elsewhere).expect("mkdir");
    for (form, region_args) in forms {
        let out = format!("scenarios/{form}.toml");
        let mut args = vec![
            "scenario",
            "new",
            net.to_str().expect("utf8"),
            "--fleet",
            "3",
            "--depot",
            &depot_arg,
            "--out",
            &out,
        ];
        args.extend(region_args.iter().copied());
        let o = marvin(&author, &args);
        assert!(o.status.success(), "{form}: {}", stderr(&o));
        let printed = String::from_utf8_lossy(&o.stdout);
        assert!(printed.contains("segments"), "{form}: {printed}");
        let file = author.join(&out);
        let text = std::fs::read_to_string(&file).expect("scenario written");
        // The network is named relative to the scenario file, so the pair moves together.
        assert!(
            text.contains("network = \"../../nets/bautzen.osm.pbf\""),
            "{form}: {text}"
        );
        // The file explains its keys.
        for key in ["size", "depot", "objective", "model", "passes"] {
            let line = text
                .lines()
                .position(|l| l.starts_with(&format!("{key} =")))
                .unwrap_or_else(|| panic!("{form}: no {key} in {text}"));
            assert!(
                text.lines().nth(line - 1).expect("line").starts_with('#'),
                "{form}: {key} has no comment"
            );
        }
        // The region is the one the file's key gives, drivable, and the depot lies on it.
        let sc = Scenario::load(&file).expect("loads");
        assert!(sc.fleet.depot.is_some(), "{form}");
        let cut = sc.region().expect("region");
        assert!(cut.len() >= 2, "{form}");
        if form == "centre" {
            assert!(
                cut.len() >= 20 && cut.len() < region.len(),
                "{form}: {}",
                cut.len()
            );
        }
        let depot_key = cut.segments[cut.nearest(depot).1].key();
        // Run from another folder, by absolute path: results land under that folder.
        let o = marvin(
            &elsewhere,
            &[
                "run",
                file.to_str().expect("utf8"),
                "--traffic",
                "macro",
                "--quiet",
            ],
        );
        assert!(o.status.success(), "{form}: {}", stderr(&o));
        let s = summary(&elsewhere.join("runs").join(form));
        assert_eq!(s["status"], "complete", "{form}: {}", s["statement"]);
        let agents = s["agents"].as_array().expect("agents");
        assert_eq!(agents.len(), 3, "{form}");
        for a in agents {
            assert_eq!(a["start"], depot_key.as_str(), "{form}");
        }
    }
    // An existing file is replaced only with --force.
    let args = [
        "scenario",
        "new",
        net.to_str().expect("utf8"),
        "--bbox",
        &bbox,
        "--fleet",
        "2",
        "--out",
        "scenarios/bbox.toml",
    ];
    let o = marvin(&author, &args);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("--force"), "{}", stderr(&o));
    let before = std::fs::read_to_string(author.join("scenarios/bbox.toml")).expect("read");
    assert!(
        before.contains("size = 3"),
        "the refused write kept the file"
    );
    let mut forced = args.to_vec();
    forced.push("--force");
    let o = marvin(&author, &forced);
    assert!(o.status.success(), "{}", stderr(&o));
    let after = std::fs::read_to_string(author.join("scenarios/bbox.toml")).expect("read");
    assert!(after.contains("size = 2"), "{after}");
}

/// `marvin scenario new` refuses a depot off the region, a region that is not drivable and a
/// polygon file without a polygon, and writes nothing.
#[test]
fn scenario_new_refuses_what_would_not_run() {
    let dir = tempfile::tempdir().expect("tempdir");
    let net = extract(dir.path());
    let net = net.to_str().expect("utf8");
    let region = whole(Path::new(net));
    let m = graph::geo::polyline_midpoint(&region.segments[0].geometry);
    let bbox = format!(
        "{},{},{},{}",
        m[0] - 0.01,
        m[1] - 0.01,
        m[0] + 0.01,
        m[1] + 0.01
    );
    let cases: [(Vec<String>, &str); 4] = [
        // 5 km north of the streets.
        (
            vec![
                "--bbox".into(),
                bbox.clone(),
                "--depot".into(),
                format!("{},{}", m[0], m[1] + 0.045),
            ],
            "--depot",
        ),
        // A box around one segment (44608017_0f, a motorway link): no loop through it.
        (
            vec!["--bbox".into(), "14.4127,51.18769,14.41342,51.18781".into()],
            "1 segment, which no vehicle can drive in a loop",
        ),
        // Longitude and latitude swapped: the message gives the order.
        (
            vec![
                "--bbox".into(),
                format!(
                    "{},{},{},{}",
                    m[1] - 0.01,
                    m[0] - 0.01,
                    m[1] + 0.01,
                    m[0] + 0.01
                ),
            ],
            "the order is [lon_min, lat_min, lon_max, lat_max]",
        ),
        (
            vec!["--polygon".into(), "missing.geojson".into()],
            "missing.geojson",
        ),
    ];
    for (extra, needle) in cases {
        let mut args = vec!["scenario", "new", net, "--fleet", "2", "--out", "x.toml"];
        args.extend(extra.iter().map(String::as_str));
        let o = marvin(dir.path(), &args);
        assert!(!o.status.success(), "{extra:?}");
        let e = stderr(&o);
        assert!(e.contains(needle), "{extra:?}: {e}");
        assert_eq!(e.trim().lines().count(), 1, "one line: {e}");
        assert!(
            !dir.path().join("x.toml").exists(),
            "{extra:?} wrote a file"
        );
    }
}

/// Writes a scenario over the whole extract with `fleet` as its `[fleet]` table.
fn scenario(dir: &Path, net: &Path, fleet: &str) -> PathBuf {
    let text = format!(
        "network = {:?}\npasses = \"only:1\"\n\n[fleet]\n{fleet}\n\n[traffic]\nmodel = \"macro\"\n",
        net.to_str().expect("utf8")
    );
    let p = dir.join("s.toml");
    std::fs::write(&p, text).expect("write");
    p
}

/// The 1-based line of `s.toml` that starts with `prefix`.
fn line_of(file: &Path, prefix: &str) -> usize {
    let text = std::fs::read_to_string(file).expect("read");
    1 + text
        .lines()
        .position(|l| l.trim_start().starts_with(prefix))
        .unwrap_or_else(|| panic!("no {prefix} in {text}"))
}

/// Starts may repeat and may be points: the run starts each vehicle where the file says.
#[test]
fn repeated_starts_and_points_are_accepted() {
    let dir = tempfile::tempdir().expect("tempdir");
    let net = extract(dir.path());
    let region = whole(&net);
    let key = region.segments[3].key();
    let p = beside(&region, 10);
    let at_p = region.segments[region.nearest(p).1].key();
    let fleet = format!(
        "size = 3\nstarts = [\n  {key:?},\n  {key:?},\n  [{}, {}],\n]",
        p[0], p[1]
    );
    let sc = scenario(dir.path(), &net, &fleet);
    let out = dir.path().join("res");
    let o = marvin(
        dir.path(),
        &["run", sc.to_str().expect("utf8"), "--out", "res", "--quiet"],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let s = summary(&out);
    assert_eq!(s["status"], "complete", "{}", s["statement"]);
    let starts: Vec<&str> = s["agents"]
        .as_array()
        .expect("agents")
        .iter()
        .map(|a| a["start"].as_str().expect("start"))
        .collect();
    assert_eq!(starts, [key.as_str(), key.as_str(), at_p.as_str()]);
    // A depot given by key starts every vehicle there.
    let sc = scenario(dir.path(), &net, &format!("size = 2\ndepot = {key:?}"));
    let o = marvin(
        dir.path(),
        &[
            "run",
            sc.to_str().expect("utf8"),
            "--out",
            "res2",
            "--quiet",
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    for a in summary(&dir.path().join("res2"))["agents"]
        .as_array()
        .expect("agents")
    {
        assert_eq!(a["start"], key.as_str());
    }
}

/// A depot or start off the region, a key that is no segment, and keys that conflict are
/// refused on one line naming the file, the key and its own line.
#[test]
fn bad_starts_and_conflicting_keys_name_their_line() {
    let dir = tempfile::tempdir().expect("tempdir");
    let net = extract(dir.path());
    let region = whole(&net);
    let m = graph::geo::polyline_midpoint(&region.segments[0].geometry);
    let key = region.segments[0].key();
    let far = format!("[{}, {}]", m[0], m[1] + 0.045);
    let cases: Vec<(String, &str, &str)> = vec![
        // 5 km off the extract's streets.
        (format!("size = 2\ndepot = {far}"), "depot =", "fleet.depot"),
        // Swapped coordinates: the message says the order.
        (
            format!("size = 2\ndepot = [{}, {}]", m[1], m[0]),
            "depot =",
            "fleet.depot",
        ),
        (
            format!("size = 2\nstarts = [\n  {key:?},\n  {far},\n]"),
            &far,
            "fleet.starts[1]",
        ),
        (
            "size = 2\nstarts = [\"1_0f\", \"1_0f\"]".to_string(),
            "starts =",
            "fleet.starts[0]",
        ),
        (
            format!("size = 2\nstarts = [{key:?}, {key:?}]\ndepot = {key:?}"),
            "depot =",
            "fleet.depot",
        ),
        (
            "size = 2\ndepot = [200.0, 10.0]".to_string(),
            "depot =",
            "fleet.depot",
        ),
    ];
    for (fleet, line_start, key_name) in cases {
        let sc = scenario(dir.path(), &net, &fleet);
        let line = line_of(&sc, line_start);
        let o = marvin(
            dir.path(),
            &["run", sc.to_str().expect("utf8"), "--out", "res", "--quiet"],
        );
        assert!(!o.status.success(), "{fleet}");
        let e = stderr(&o);
        assert!(
            e.contains(&format!("s.toml:{line}: {key_name}")),
            "{fleet}: {e}"
        );
        assert_eq!(e.trim().lines().count(), 1, "one line: {e}");
        if fleet.contains(&format!("[{}, {}]", m[1], m[0])) {
            assert!(e.contains("[lon, lat]"), "{e}");
        }
        assert!(!dir.path().join("res").exists(), "{fleet}: a result folder");
    }
    // Region keys that conflict or lack their partner.
    let base = scenario(dir.path(), &net, "size = 2");
    let text = std::fs::read_to_string(&base).expect("read");
    for (region, line_start, key_name) in [
        (
            "bbox = [14.0, 51.0, 15.0, 52.0]\npolygon = [[14.0, 51.0], [15.0, 51.0], [15.0, 52.0]]",
            "bbox =",
            "region.bbox",
        ),
        ("centre = [14.41, 51.19]", "centre =", "region.centre"),
        (
            "polygon = [[14.0, 51.0], [15.0, 51.0]]",
            "polygon =",
            "region.polygon",
        ),
        (
            "centre = [14.41, 51.19]\nsegments = 10\nseed = 3",
            "seed =",
            "region.seed",
        ),
    ] {
        let p = dir.path().join("s.toml");
        std::fs::write(&p, format!("{text}\n[region]\n{region}\n")).expect("write");
        let line = line_of(&p, line_start);
        let o = marvin(
            dir.path(),
            &["run", p.to_str().expect("utf8"), "--out", "res", "--quiet"],
        );
        assert!(!o.status.success(), "{region}");
        let e = stderr(&o);
        assert!(
            e.contains(&format!("s.toml:{line}: {key_name}")),
            "{region}: {e}"
        );
    }
}
