//! Plan, then check: `marvin plan` on a shipped extract with every street driven once, the plan
//! driven by `marvin run --follow` in the built-in models and in SUMO, and the plan's times
//! beside the run's.

mod common;

use common::marvin;
use std::path::{Path, PathBuf};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn ok(args: &[&str]) -> String {
    let o = marvin(args);
    assert!(
        o.status.success(),
        "marvin {args:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn s(p: &Path) -> &str {
    p.to_str().expect("utf8 path")
}

/// Bautzen's scenario, every street driven once, in `dir`.
fn scenario(dir: &Path) -> PathBuf {
    let path = dir.join("bautzen-once.toml");
    let net = root().join("networks/bautzen.osm.pbf");
    std::fs::write(
        &path,
        format!(
            "name = \"bautzen-once\"\nnetwork = {net:?}\nseed = 3\npasses = \"only:1\"\n\n\
             [fleet]\nsize = 2\nobjective = \"makespan\"\n\n[traffic]\nmodel = \"macro\"\n\
             demand = \"medium\"\nseed = 3\nwarmup_s = 60\n"
        ),
    )
    .expect("write scenario");
    path
}

/// The arguments of `marvin run SCENARIO --traffic TRAFFIC --follow PLAN --out OUT`, then
/// `extra`.
fn follow<'a>(
    sc: &'a Path,
    traffic: &'a str,
    plan: &'a Path,
    out: &'a Path,
    extra: &[&'a str],
) -> Vec<&'a str> {
    let mut args = vec![
        "run",
        s(sc),
        "--traffic",
        traffic,
        "--follow",
        s(plan),
        "--out",
        s(out),
    ];
    args.extend_from_slice(extra);
    args
}

fn json(path: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).expect("json")
}

/// The planned routes of `plan.json`: every segment of the region is in one (or is a start),
/// in the order the plan's summary drives them.
fn check_plan(plan_dir: &Path) -> serde_json::Value {
    let plan = json(&plan_dir.join("plan.json"));
    let summary = json(&plan_dir.join("summary.json"));
    assert_eq!(summary["status"], "complete", "{summary}");
    assert_eq!(summary["traffic"], "plan");
    let vehicles = plan["vehicles"].as_array().expect("vehicles");
    assert_eq!(vehicles.len(), 2);
    let mut covered = std::collections::BTreeSet::new();
    for (v, a) in vehicles
        .iter()
        .zip(summary["agents"].as_array().expect("agents"))
    {
        covered.insert(v["start"].as_str().expect("start").to_string());
        let route = v["route"].as_array().expect("route");
        assert_eq!(route.len(), v["times_s"].as_array().expect("times").len());
        assert_eq!(&a["route"].as_array().expect("route")[1..], &route[..]);
        for k in route {
            covered.insert(k.as_str().expect("key").to_string());
        }
    }
    assert_eq!(
        covered.len() as u64,
        summary["segments"].as_u64().expect("segments")
    );
    for f in ["routes.geojson", "routes.gpx", "legs.csv", "map.png"] {
        assert!(plan_dir.join(f).is_file(), "{f}");
    }
    plan
}

#[test]
fn a_plan_is_driven_as_planned_and_its_times_stand_beside_the_run() {
    let dir = tempfile::tempdir().expect("tempdir");
    let sc = scenario(dir.path());
    let plan_dir = dir.path().join("plan");
    let out = ok(&["plan", s(&sc), "--out", s(&plan_dir), "--quiet"]);
    assert!(out.contains("--follow"), "{out}");
    check_plan(&plan_dir);

    // Free flow is never slower than the traffic the plan expected: every vehicle drives its
    // planned route in its planned order, no later than planned.
    let run_dir = dir.path().join("free");
    let out = ok(&follow(&sc, "none", &plan_dir, &run_dir, &["--quiet"]));
    assert!(out.contains("| vehicle | planned h | driven h |"), "{out}");
    let summary = json(&run_dir.join("summary.json"));
    assert_eq!(summary["status"], "complete");
    assert_eq!(summary["policy"], "follow");
    assert_eq!(summary["objective"], "makespan");
    let f = &summary["follow"];
    assert_eq!(f["replanned"], 0, "{f}");
    assert!(f["followed"].as_u64().expect("followed") > 10, "{f}");
    assert_eq!(f["segments"], summary["segments"], "{f}");
    for v in f["vehicles"].as_array().expect("vehicles") {
        let (p, d) = (v["planned_s"].as_f64(), v["driven_s"].as_f64());
        assert!(d.expect("driven") <= p.expect("planned") + 1e-6, "{v}");
    }
    assert!(f["delay_s"]["max"].as_f64().expect("max") <= 1e-6, "{f}");
    let csv = std::fs::read_to_string(run_dir.join("follow.csv")).expect("follow.csv");
    assert_eq!(
        csv.lines().count() as u64 - 1,
        summary["segments"].as_u64().expect("segments"),
        "{csv}"
    );

    // The macro model's own congestion: the plan's order all the same, other times.
    let run_dir = dir.path().join("macro");
    ok(&follow(&sc, "macro", &plan_dir, &run_dir, &["--quiet"]));
    let summary = json(&run_dir.join("summary.json"));
    assert_eq!(summary["status"], "complete");
    assert_eq!(summary["follow"]["replanned"], 0);
}

#[test]
fn a_plan_made_for_another_draw_or_not_a_plan_is_refused_before_anything_runs() {
    let dir = tempfile::tempdir().expect("tempdir");
    let sc = scenario(dir.path());
    let plan_dir = dir.path().join("plan");
    ok(&["plan", s(&sc), "--out", s(&plan_dir), "--quiet"]);
    let run_dir = dir.path().join("run");
    let o = marvin(&follow(&sc, "none", &plan_dir, &run_dir, &["--seed", "4"]));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(e.contains("seed 3") && e.contains("--seed 3"), "{e}");
    assert!(!run_dir.exists());

    let o = marvin(&follow(&sc, "none", dir.path(), &run_dir, &[]));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(e.contains("no plan.json"), "{e}");

    // The plan folder is an input of the run: the run never writes over it.
    let o = marvin(&follow(&sc, "none", &plan_dir, &plan_dir, &[]));
    assert!(!o.status.success());
    assert!(plan_dir.join("plan.json").is_file());
}

#[cfg(feature = "sumo")]
#[test]
fn a_plan_is_followed_in_sumo_with_the_plan_and_sumo_times_side_by_side() {
    assert!(
        marvin::sumo::venv_ready(&marvin::project::venv().path),
        "SUMO venv missing: run scripts/setup-sumo.sh (CI does)"
    );
    let dir = tempfile::tempdir().expect("tempdir");
    let sc = scenario(dir.path());
    let plan_dir = dir.path().join("plan");
    ok(&["plan", s(&sc), "--out", s(&plan_dir), "--quiet"]);
    let plan = check_plan(&plan_dir);
    let run_dir = dir.path().join("sumo");
    let out = ok(&follow(&sc, "sumo", &plan_dir, &run_dir, &["--quiet"]));
    assert!(out.contains("planned h"), "{out}");
    let summary = json(&run_dir.join("summary.json"));
    assert_eq!(summary["status"], "complete", "{summary}");
    let f = &summary["follow"];
    let mapped = summary["segments"].as_u64().expect("segments")
        - summary["dropped_segments"]
            .as_array()
            .expect("dropped")
            .len() as u64;
    assert_eq!(f["segments"].as_u64(), Some(mapped), "{f}");
    assert!(f["followed"].as_u64().expect("followed") > 10, "{f}");
    let vehicles = f["vehicles"].as_array().expect("vehicles");
    assert_eq!(
        vehicles.len(),
        plan["vehicles"].as_array().expect("v").len()
    );
    for (v, p) in vehicles.iter().zip(plan["vehicles"].as_array().expect("v")) {
        assert_eq!(v["planned_s"], p["time_s"]);
        assert!(v["driven_s"].as_f64().expect("driven") > 0.0, "{v}");
    }
}
