#![cfg(feature = "sumo")]
//! SUMO co-simulation with real SUMO (the venv at `<repo>/.venv`, made by
//! `scripts/setup-sumo.sh` or `marvin sumo setup`).
//!
//! libsumo allows one simulation per process and the test harness runs tests on threads, so every
//! test that runs SUMO does it through the binary (one process each), which also exercises the
//! CLI; the rest (netconvert's round trip, scenario checks) needs no simulation. The loop's fault
//! paths are unit tests against a scripted fake (`sumo::cosim`).

use marvin::scenario::Scenario;
use marvin::sumo::{self, net};
use std::path::{Path, PathBuf};
use std::process::Command;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The venv the binary uses: `$MARVIN_VENV`, else this checkout's `.venv`.
fn venv() -> PathBuf {
    marvin::project::venv().path
}

fn require_venv() {
    assert!(
        sumo::venv_ready(&venv()),
        "SUMO venv missing at {}: run scripts/setup-sumo.sh (CI does)",
        venv().display()
    );
}

/// A small aberdeen region: about 60 segments, light traffic, two vehicles.
fn small_scenario(dir: &Path, extra_traffic: &str) -> PathBuf {
    let net = root().join("networks/aberdeen.osm.pbf");
    let text = format!(
        r#"name = "aberdeen-small"
network = "{}"
seed = 4
passes = "uniform:2"

[region]
segments = 60
seed = 5

[fleet]
size = 2

[traffic]
demand = "light"
warmup_s = 60
{extra_traffic}
"#,
        net.display()
    );
    let p = dir.join("small.toml");
    std::fs::write(&p, text).expect("write scenario");
    p
}

fn marvin(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_marvin"))
        .args(args)
        .env("MARVIN_VENV", venv())
        .output()
        .expect("run marvin")
}

/// `marvin sumo calibrate SCENARIO --out OUT --quiet`, with `--window-s` where given.
fn calibrate(scenario: &Path, out: &Path, window_s: Option<&str>) -> std::process::Output {
    let mut args = vec![
        "sumo",
        "calibrate",
        scenario.to_str().expect("utf8"),
        "--out",
        out.to_str().expect("utf8"),
        "--quiet",
    ];
    if let Some(w) = window_s {
        args.extend(["--window-s", w]);
    }
    marvin(&args)
}

/// `marvin run SCENARIO --traffic TRAFFIC --out OUT --quiet`.
fn run(scenario: &Path, traffic: &str, out: &Path) -> std::process::Output {
    marvin(&[
        "run",
        scenario.to_str().expect("utf8"),
        "--traffic",
        traffic,
        "--out",
        out.to_str().expect("utf8"),
        "--quiet",
    ])
}

/// [`run`], which must succeed; its summary.
fn run_ok(scenario: &Path, traffic: &str, out: &Path) -> serde_json::Value {
    let o = run(scenario, traffic, out);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    summary(out)
}

fn summary(dir: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(dir.join("summary.json")).expect("summary.json");
    serde_json::from_str(&text).expect("summary parses")
}

#[test]
fn unknown_key_is_rejected_with_key_and_line() {
    let dir = tempfile::tempdir().expect("tempdir");
    let p = dir.path().join("bad.toml");
    std::fs::write(
        &p,
        "network = \"x.osm.pbf\"\n[fleet]\nsize = 2\n[traffic]\ndemand = \"light\"\nwarmup = 10\n",
    )
    .expect("write");
    let e = Scenario::load(&p).expect_err("unknown key must fail");
    let msg = e.to_string();
    assert!(msg.contains("warmup"), "{msg}");
    assert!(msg.contains(":6:"), "line 6 expected: {msg}");
    let out = marvin(&["run", p.to_str().expect("utf8")]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("warmup") && err.contains(":6:"), "{err}");
}

#[test]
fn every_shipped_scenario_parses() {
    let mut n = 0;
    for e in std::fs::read_dir(root().join("scenarios")).expect("scenarios/") {
        let p = e.expect("entry").path();
        if p.extension().is_some_and(|x| x == "toml") {
            let s = Scenario::load(&p).unwrap_or_else(|e| panic!("{e}"));
            assert!(s.network_path().is_file(), "{}", s.network_path().display());
            n += 1;
        }
    }
    assert!(n >= 8, "only {n} scenarios shipped");
}

#[test]
fn segment_edge_mapping_round_trips() {
    require_venv();
    let dir = tempfile::tempdir().expect("tempdir");
    let sc = Scenario::load(&small_scenario(dir.path(), "")).expect("scenario");
    let region = sc.region().expect("region");
    let install = sumo::Install::locate(&venv()).expect("install");
    let rep = net::build(&region, &install, dir.path()).expect("netconvert");
    rep.check(&region).expect("nothing lost");
    assert!(rep.missing_edges.is_empty(), "{:?}", rep.missing_edges);
    assert!(
        rep.missing_connections.is_empty(),
        "{:?}",
        rep.missing_connections
    );
    let built = net::read_net(&rep.net_file).expect("read back");
    for s in &region.segments {
        let e = built.edges.get(&s.key()).expect("edge per segment");
        assert_eq!(e.lanes, usize::from(s.lanes.max(1)), "{}", s.key());
        assert!(
            e.length > 0.0 && e.length <= s.length_m + 1.0,
            "{}",
            s.key()
        );
    }
    for &(a, b) in &region.transitions {
        let pair = (region.segments[a].key(), region.segments[b].key());
        assert!(built.connections.contains(&pair), "{pair:?}");
    }
}

#[test]
fn small_city_runs_to_full_coverage_under_sumo() {
    require_venv();
    let dir = tempfile::tempdir().expect("tempdir");
    let sc = small_scenario(dir.path(), "");
    let out = dir.path().join("res");
    let o = marvin(&[
        "run",
        sc.to_str().expect("utf8"),
        "--out",
        out.to_str().expect("utf8"),
        "--json",
        "--quiet",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let s = summary(&out);
    assert_eq!(s["coverage"], 1.0, "{}", s["statement"]);
    assert_eq!(s["status"], "complete", "{}", s["statement"]);
    assert!(s["fleet_cost_h"].as_f64().expect("cost") > 0.0);
    // Speed is measured by the benchmarks, not asserted here (a slow machine is no failure).
    assert!(s["real_time_factor"].as_f64().expect("rtf") > 0.0);
    for a in s["agents"].as_array().expect("agents") {
        assert!(a["time_s"].as_f64().expect("time") > 0.0);
        assert!(a["distance_m"].as_f64().expect("dist") > 0.0);
    }
    for f in [
        "summary.json",
        "coverage.csv",
        "coverage.png",
        "map.png",
        "routes.csv",
        "tripinfo.xml",
        "sumo-summary.xml",
    ] {
        let p = out.join(f);
        assert!(
            p.is_file() && std::fs::metadata(&p).expect("meta").len() > 0,
            "{f}"
        );
    }
    // The CSVs hold rows, not only their headers.
    for f in ["coverage.csv", "routes.csv"] {
        let text = std::fs::read_to_string(out.join(f)).expect("csv");
        assert!(text.lines().count() > 2, "{f} has no data rows");
    }
    // Atomic writes leave no temporary siblings behind.
    for e in std::fs::read_dir(&out).expect("out") {
        let name = e.expect("entry").file_name().to_string_lossy().into_owned();
        assert!(!name.contains(".tmp"), "{name}");
    }
    // The JSON on stdout is the summary.
    let printed: serde_json::Value = serde_json::from_slice(&o.stdout).expect("stdout is JSON");
    assert_eq!(printed["coverage"], s["coverage"]);
    // Same seed, same result.
    let out2 = dir.path().join("res2");
    let o2 = marvin(&[
        "run",
        sc.to_str().expect("utf8"),
        "--out",
        out2.to_str().expect("utf8"),
        "--quiet",
    ]);
    assert!(o2.status.success());
    assert_eq!(summary(&out2)["fleet_cost_h"], s["fleet_cost_h"]);
}

/// A SUMO run writes what its fleet drove (travel-times.csv), `marvin sumo fit-travel-time`
/// fits the travel-time model on it, and a run with `--expect learned` plans by that model and
/// still maps everything; the fit replaces only a model file.
#[test]
fn a_travel_time_model_fitted_on_a_run_times_the_next_run() {
    require_venv();
    let dir = tempfile::tempdir().expect("tempdir");
    let sc = small_scenario(dir.path(), "");
    let first = dir.path().join("first");
    let s = run_ok(&sc, "sumo", &first);
    assert_eq!(s["expect"], "free-flow");
    let table = std::fs::read_to_string(first.join("travel-times.csv")).expect("table");
    let mut lines = table.lines();
    let header = lines.next().expect("header");
    assert!(
        header.starts_with("segment,free_flow_s,driven,median_s,ln_length_m"),
        "{header}"
    );
    let rows: Vec<Vec<f64>> = lines
        .map(|l| {
            l.split(',')
                .skip(1)
                .map(|c| c.parse().expect("number"))
                .collect()
        })
        .collect();
    // Every segment was mapped, so nearly every one was driven and timed.
    assert!(rows.len() * 10 >= s["segments"].as_u64().expect("segments") as usize * 9);
    assert!(
        rows.iter().all(|r| r[1] >= 1.0 && r[2] > 0.0),
        "driven and timed"
    );
    // Background traffic and junctions make the fleet slower than free flow on the whole.
    let (ff, taken): (f64, f64) = rows
        .iter()
        .fold((0.0, 0.0), |(a, b), r| (a + r[0], b + r[2]));
    assert!(taken > ff, "observed {taken} s against free flow {ff} s");

    let models = dir.path().join("models");
    let model = models.join("sumo/travel-time.json");
    let fit = marvin(&[
        "sumo",
        "fit-travel-time",
        first.to_str().expect("utf8"),
        "--out",
        model.to_str().expect("utf8"),
    ]);
    assert!(
        fit.status.success(),
        "{}",
        String::from_utf8_lossy(&fit.stderr)
    );
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&model).expect("model")).expect("json");
    assert_eq!(m["features"].as_array().expect("features").len(), 11);
    assert!(
        m["intercept"].as_f64().expect("intercept") > 0.0,
        "slower than free flow"
    );

    let second = dir.path().join("second");
    let o = Command::new(env!("CARGO_BIN_EXE_marvin"))
        .args([
            "run",
            sc.to_str().expect("utf8"),
            "--expect",
            "learned",
            "--out",
        ])
        .arg(&second)
        .arg("--quiet")
        .env("MARVIN_VENV", venv())
        .env("MARVIN_MODELS", &models)
        .output()
        .expect("run marvin");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let s2 = summary(&second);
    assert_eq!(s2["status"], "complete", "{}", s2["statement"]);
    assert!(
        s2["expect"]
            .as_str()
            .expect("expect")
            .starts_with("learned ("),
        "{}",
        s2["expect"]
    );
    assert!(
        s2["inputs"]["travel-time model"].is_string(),
        "{}",
        s2["inputs"]
    );
    // Observed over free flow is still measured against free flow, not the expected times.
    let ratio = s2["observed_over_free_flow"].as_f64().expect("ratio");
    assert!(ratio > 1.0 && ratio < 3.0, "{ratio}");

    // The table is part of the result folder: a run replaces a folder that holds it.
    let again = run(&sc, "sumo", &first);
    assert!(
        again.status.success(),
        "{}",
        String::from_utf8_lossy(&again.stderr)
    );
    assert!(first.join("travel-times.csv").is_file());

    // A file that is not a travel-time model is never replaced.
    let before = std::fs::read(&sc).expect("scenario");
    let refused = marvin(&[
        "sumo",
        "fit-travel-time",
        first.to_str().expect("utf8"),
        "--out",
        sc.to_str().expect("utf8"),
    ]);
    assert!(!refused.status.success());
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(err.contains("is not a travel-time model"), "{err}");
    assert_eq!(std::fs::read(&sc).expect("scenario"), before);
}

#[test]
fn forced_teleports_are_handled() {
    require_venv();
    let dir = tempfile::tempdir().expect("tempdir");
    // Heavy traffic and a 1-second teleport limit: vehicles waiting at junctions teleport.
    let sc = small_scenario(dir.path(), "time_to_teleport_s = 1\n");
    let text = std::fs::read_to_string(&sc)
        .expect("read")
        .replace("demand = \"light\"", "demand = \"heavy\"");
    std::fs::write(&sc, text).expect("write");
    let out = dir.path().join("res");
    let o = marvin(&[
        "run",
        sc.to_str().expect("utf8"),
        "--out",
        out.to_str().expect("utf8"),
        "--quiet",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let s = summary(&out);
    assert!(
        s["teleports"].as_u64().expect("teleports") > 0,
        "no fleet teleport was forced"
    );
    assert_eq!(s["coverage"], 1.0, "{}", s["statement"]);
    assert_eq!(s["status"], "complete", "{}", s["statement"]);
    let kinds: Vec<&str> = s["incidents"]
        .as_array()
        .expect("incidents")
        .iter()
        .filter_map(|i| i["kind"].as_str())
        .collect();
    assert!(kinds.contains(&"teleport"), "{kinds:?}");
}

#[test]
fn learned_policy_drives_a_scenario_and_compare_shows_both_traffic_models() {
    require_venv();
    let dir = tempfile::tempdir().expect("tempdir");
    // Any weights file works as `name = "marvin"`; a seeded fresh network keeps the test
    // independent of what models/ ships. Its retire head always wants to retire: under
    // fleet-hours the first vehicle to decide stays home, the other (which may not retire) maps
    // everything, under both traffic models; under the paper's protocol nobody may retire.
    let w = dir.path().join("w.safetensors");
    let m = marvin::model::Marvin::new(
        marvin::model::ModelConfig {
            retire: true,
            ..marvin::model::ModelConfig::default()
        },
        candle_core::DType::F32,
        &candle_core::Device::Cpu,
    )
    .expect("network");
    marvin::model::weights::named(&m, "ret.b")
        .expect("retire head")
        .set(&candle_core::Tensor::new(&[50.0f32], &candle_core::Device::Cpu).expect("tensor"))
        .expect("set");
    marvin::model::save(&m, &w, &[]).expect("save weights");
    let sc = small_scenario(dir.path(), "");
    let mut text = std::fs::read_to_string(&sc).expect("read");
    text.push_str("\n[policy]\nname = \"marvin\"\nweights = \"w.safetensors\"\n");
    std::fs::write(&sc, text).expect("write");
    let mut outs = Vec::new();
    for traffic in ["macro", "sumo"] {
        let out = dir.path().join(traffic);
        let o = marvin(&[
            "run",
            sc.to_str().expect("utf8"),
            "--traffic",
            traffic,
            "--out",
            out.to_str().expect("utf8"),
            "--objective",
            "fleet-hours",
            "--quiet",
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let s = summary(&out);
        assert_eq!(s["policy"], "marvin");
        assert_eq!(s["traffic"], traffic);
        assert_eq!(s["objective"], "fleet-hours");
        // The summary names the weights file that ran.
        assert!(s["weights"]
            .as_str()
            .expect("weights")
            .ends_with("w.safetensors"));
        assert_eq!(s["coverage"], 1.0, "{}", s["statement"]);
        // Two vehicles, one of them home all along: the makespan is the fleet's time.
        let gini = s["gini"].as_f64().expect("gini");
        assert!((gini - 0.5).abs() < 1e-6, "{traffic}: gini {gini}");
        let (fleet, makespan) = (s["fleet_cost_h"].as_f64(), s["makespan_h"].as_f64());
        assert!(fleet.is_some() && (fleet.unwrap() - makespan.unwrap()).abs() < 1e-9);
        outs.push(out);
    }
    // The scenario names no objective, so it is judged by the paper's protocol: the retire head
    // is masked and both vehicles work; the makespan is then below the fleet's hours.
    let s = run_ok(&sc, "macro", &dir.path().join("paper"));
    assert_eq!(s["objective"], "paper");
    assert_eq!(s["coverage"], 1.0, "{}", s["statement"]);
    for a in s["agents"].as_array().expect("agents") {
        assert!(a["time_s"].as_f64().expect("time") > 0.0, "{a}");
    }
    assert!(s["makespan_h"].as_f64().expect("makespan") < s["fleet_cost_h"].as_f64().expect("h"));
    let md = dir.path().join("cmp.md");
    let o = marvin(&[
        "compare",
        outs[0].to_str().expect("utf8"),
        outs[1].to_str().expect("utf8"),
        "--out",
        md.to_str().expect("utf8"),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let table = std::fs::read_to_string(&md).expect("compare wrote its table");
    assert!(table.contains("| fleet cost (h) |"), "{table}");
    assert!(table.contains("macro vs sumo"), "{table}");
    assert!(!table.contains("Not like for like"), "{table}");
    let cmp: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(md.with_extension("json")).expect("json"))
            .expect("compare JSON");
    let row = cmp["rows"]
        .as_array()
        .expect("rows")
        .iter()
        .find(|r| r["key"] == "fleet_cost_h")
        .expect("cost row");
    assert!(row["a"].as_f64().expect("a") > 0.0 && row["b"].as_f64().expect("b") > 0.0);
    // A missing weights file is a clear error naming it.
    let bad = std::fs::read_to_string(&sc)
        .expect("read")
        .replace("w.safetensors", "missing.safetensors");
    std::fs::write(&sc, bad).expect("write");
    let o = marvin(&[
        "run",
        sc.to_str().expect("utf8"),
        "--traffic",
        "macro",
        "--quiet",
    ]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("missing.safetensors"), "{err}");
}

/// A corner of Monaco holding way 176334440, a closed way with a single junction: SUMO cannot
/// hold its two self-loops and leaves the whole way out (its other piece is cut off with them).
/// The way sits in the middle of the region's order, and the seed's random starts after it.
fn monaco_corner(dir: &Path) -> PathBuf {
    let net = root().join("networks/monaco.osm.pbf");
    let text = format!(
        r#"name = "monaco-corner"
network = "{}"
seed = 4
passes = "uniform:2"

[region]
bbox = [7.4372, 43.7440, 7.4514, 43.7582]

[fleet]
size = 2

[traffic]
demand = "light"
warmup_s = 60
"#,
        net.display()
    );
    let p = dir.join("corner.toml");
    std::fs::write(&p, text).expect("write scenario");
    p
}

/// The macro and the SUMO run of one scenario are the same draw when SUMO leaves segments out:
/// the starts and every segment's pass count agree by key, the segments left out are listed
/// and are no work for the fleet, and `marvin compare` says so.
#[test]
fn macro_and_sumo_draw_the_same_when_sumo_leaves_segments_out() {
    require_venv();
    let dir = tempfile::tempdir().expect("tempdir");
    let sc = monaco_corner(dir.path());
    let mut outs = Vec::new();
    for traffic in ["macro", "sumo"] {
        let out = dir.path().join(traffic);
        run_ok(&sc, traffic, &out);
        outs.push(out);
    }
    let (m, s) = (summary(&outs[0]), summary(&outs[1]));
    let dropped: Vec<(&str, &str)> = s["dropped_segments"]
        .as_array()
        .expect("dropped_segments")
        .iter()
        .map(|d| {
            let text = |k: &str| d[k].as_str().expect("text");
            (text("key"), text("reason"))
        })
        .collect();
    let keys: Vec<&str> = dropped.iter().map(|d| d.0).collect();
    assert_eq!(
        keys,
        [
            "176334440_0f",
            "176334440_0b",
            "176334440_1f",
            "176334440_1b"
        ]
    );
    for (key, reason) in &dropped {
        let why = if key.starts_with("176334440_1") {
            "self-loop"
        } else {
            "cut off"
        };
        assert!(reason.contains(why), "{key}: {reason}");
    }
    assert_eq!(m["dropped_segments"], serde_json::json!([]));
    assert_eq!(m["segments"], 73);
    assert_eq!(s["segments"], 69);
    // The same starts, and the same count on every segment of the scenario's region.
    assert_eq!(
        m["starts"],
        serde_json::json!(["353889383_0f", "199714864_0b"])
    );
    assert_eq!(s["starts"], m["starts"]);
    for run in [&m, &s] {
        let agents: Vec<&serde_json::Value> = run["agents"]
            .as_array()
            .expect("agents")
            .iter()
            .map(|a| &a["start"])
            .collect();
        assert_eq!(serde_json::json!(agents), run["starts"]);
    }
    let passes = m["passes"].as_object().expect("passes");
    assert_eq!(passes.len(), 73);
    assert_eq!(s["passes"], m["passes"]);
    // What is left out is no work: SUMO's run needs the passes of what it kept, and maps all of
    // it.
    let count = |k: &str| passes[k].as_u64().expect("count");
    let all: u64 = passes.keys().map(|k| count(k)).sum();
    let out: u64 = keys.iter().map(|k| count(k)).sum();
    assert_eq!(m["passes_needed"], all);
    assert_eq!(s["passes_needed"], all - out);
    assert_eq!(s["coverage"], 1.0, "{}", s["statement"]);
    assert_eq!(s["unmapped"], serde_json::json!([]));
    let o = marvin(&[
        "compare",
        outs[0].to_str().expect("utf8"),
        outs[1].to_str().expect("utf8"),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let table = String::from_utf8_lossy(&o.stdout);
    assert!(
        table.contains("same draw: the same starts and pass counts on all 73 segments"),
        "{table}"
    );
    assert!(
        table.contains("B (sumo) left out 4 segment(s) A (macro) kept"),
        "{table}"
    );
    assert!(!table.contains("Not like for like"), "{table}");
    // Seed 3 draws vehicle 1's start on a segment SUMO leaves out: under SUMO it starts on the
    // nearest kept segment, the summary and compare say so, and the pass counts still agree.
    let text = std::fs::read_to_string(&sc).expect("read");
    std::fs::write(&sc, text.replace("seed = 4", "seed = 3")).expect("write");
    let mut outs = Vec::new();
    for traffic in ["macro", "sumo"] {
        let out = dir.path().join(format!("{traffic}-3"));
        run_ok(&sc, traffic, &out);
        outs.push(out);
    }
    let (m, s) = (summary(&outs[0]), summary(&outs[1]));
    assert_eq!(m["starts"][1], "176334440_0b");
    let moved: Vec<&serde_json::Value> = s["incidents"]
        .as_array()
        .expect("incidents")
        .iter()
        .filter(|i| i["kind"] == "start_moved")
        .collect();
    assert_eq!(moved.len(), 1, "{}", s["incidents"]);
    assert_eq!(moved[0]["agent"], 1);
    let to = s["starts"][1].as_str().expect("start");
    assert!(
        to != "176334440_0b" && !to.starts_with("176334440_"),
        "{to}"
    );
    let detail = moved[0]["detail"].as_str().expect("detail");
    assert!(
        detail.contains("176334440_0b") && detail.contains(to),
        "{detail}"
    );
    assert_eq!(s["starts"][0], m["starts"][0]);
    assert_eq!(s["passes"], m["passes"]);
    let o = marvin(&[
        "compare",
        outs[0].to_str().expect("utf8"),
        outs[1].to_str().expect("utf8"),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let table = String::from_utf8_lossy(&o.stdout);
    let line = format!(
        "starts differ for 1 vehicle(s): vehicle 1 176334440_0b vs {to} (B (sumo) left \
         176334440_0b out and moved the start)"
    );
    assert!(table.contains(&line), "{table}");
    assert!(!table.contains("same draw"), "{table}");
}

/// A fleet larger than its region is a clear error naming the scenario and the key, before any
/// simulation starts.
#[test]
fn a_fleet_larger_than_its_region_is_refused() {
    let dir = tempfile::tempdir().expect("tempdir");
    let sc = small_scenario(dir.path(), "");
    let text = std::fs::read_to_string(&sc)
        .expect("read")
        .replace("size = 2", "size = 500");
    std::fs::write(&sc, text).expect("write");
    for traffic in ["macro", "sumo"] {
        let o = marvin(&[
            "run",
            sc.to_str().expect("utf8"),
            "--traffic",
            traffic,
            "--quiet",
        ]);
        assert!(!o.status.success());
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            err.contains("small.toml") && err.contains("fleet.size") && err.contains("500"),
            "{traffic}: {err}"
        );
    }
}

/// SUMO reads a log file name with ':' as HOST:PORT: a SUMO run into such a folder is refused
/// before any work with what to do, and leaves nothing behind; the macroscopic run may go
/// there.
#[test]
fn a_sumo_run_into_a_folder_with_a_colon_says_why_it_cannot() {
    let dir = tempfile::tempdir().expect("tempdir");
    let sc = small_scenario(dir.path(), "");
    let out = dir.path().join("marvin-rl:window=64");
    let o = run(&sc, "sumo", &out);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("marvin-rl:window=64") && err.contains("no ':'"),
        "{err}"
    );
    assert!(!out.exists(), "a refused run leaves no folder");
    let s = run_ok(&sc, "macro", &out);
    assert_eq!(s["status"], "complete");
}

/// The macroscopic run keeps `max_time_s` as SUMO does (it once reported full coverage where
/// SUMO stopped at 4%): it stops the fleet at the limit, says so, and exits with the code of an
/// unfinished run.
#[test]
fn the_macro_run_keeps_the_time_limit() {
    let dir = tempfile::tempdir().expect("tempdir");
    let sc = small_scenario(dir.path(), "max_time_s = 120");
    let out = dir.path().join("out");
    let o = run(&sc, "macro", &out);
    assert_eq!(
        o.status.code(),
        Some(marvin::process::EXIT_UNFINISHED),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let s = summary(&out);
    assert_eq!(s["status"], "incomplete", "{}", s["statement"]);
    let coverage = s["coverage"].as_f64().expect("coverage");
    assert!(coverage > 0.0 && coverage < 1.0, "{coverage}");
    assert!(s["statement"]
        .as_str()
        .expect("text")
        .contains("max_time_s"));
    assert!(!s["unmapped"].as_array().expect("list").is_empty());
    for a in s["agents"].as_array().expect("agents") {
        // A decision under way when the limit passes is finished, so a little past it.
        assert!(a["time_s"].as_f64().expect("time") < 120.0 + 600.0, "{a}");
    }
}

/// Well-formed XML: quick-xml reads it to the end without an error.
fn well_formed(path: &Path) -> bool {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let mut r = quick_xml::Reader::from_str(&text);
    loop {
        match r.read_event() {
            Ok(quick_xml::events::Event::Eof) => return !text.is_empty(),
            Ok(_) => {}
            Err(_) => return false,
        }
    }
}

fn spawn_run(sc: &Path, out: &Path, seed: &str) -> std::process::Child {
    Command::new(env!("CARGO_BIN_EXE_marvin"))
        .args([
            "run",
            sc.to_str().expect("utf8"),
            "--traffic",
            "sumo",
            "--quiet",
        ])
        .args(["--out", out.to_str().expect("utf8"), "--seed", seed])
        .env("MARVIN_VENV", venv())
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("marvin starts")
}

/// A SUMO run killed mid-way leaves the previous result whole (never the previous run's
/// summary.json beside its own truncated XML), and of two runs into one `--out` the second
/// stops: a run writes a hidden sibling folder under a lock and swaps it in whole at its end.
#[test]
fn killed_and_concurrent_runs_never_mix_a_result_folder() {
    require_venv();
    let dir = tempfile::tempdir().expect("tempdir");
    let sc = small_scenario(dir.path(), "");
    let out = dir.path().join("out");
    let mut first = spawn_run(&sc, &out, "4");
    assert!(first.wait().expect("runs").success());
    assert_eq!(summary(&out)["seed"], 4);
    let consistent = |what: &str| {
        let s = summary(&out);
        assert_eq!(s["status"], "complete", "{what}: {}", s["statement"]);
        for f in ["tripinfo.xml", "sumo-summary.xml"] {
            assert!(well_formed(&out.join(f)), "{what}: {f} is not well-formed");
        }
        s["seed"].as_u64().expect("seed")
    };
    for delay_ms in [200u64, 600, 1200] {
        let mut child = spawn_run(&sc, &out, "7");
        std::thread::sleep(std::time::Duration::from_millis(delay_ms));
        let _ = child.kill();
        let _ = child.wait();
        let seed = consistent(&format!("killed after {delay_ms} ms"));
        assert!(seed == 4 || seed == 7);
    }
    // Two at once: the second is refused while the first holds the folder.
    let a = spawn_run(&sc, &out, "8");
    std::thread::sleep(std::time::Duration::from_millis(20));
    let b = spawn_run(&sc, &out, "9");
    let (oa, ob) = (
        a.wait_with_output().expect("a"),
        b.wait_with_output().expect("b"),
    );
    let refused: Vec<String> = [&oa, &ob]
        .iter()
        .filter(|o| !o.status.success())
        .map(|o| String::from_utf8_lossy(&o.stderr).into_owned())
        .collect();
    assert_eq!(refused.len(), 1, "exactly one run is refused: {refused:?}");
    assert!(refused[0].contains("another marvin"), "{}", refused[0]);
    assert_eq!(consistent("after two at once"), 8);
    let left: Vec<String> = std::fs::read_dir(dir.path())
        .expect("list")
        .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with(".out.lock"))
        .collect();
    assert!(left.is_empty(), "the lock was not released: {left:?}");
}

/// A macro run's `routes.csv` and coverage curve come from every pass and its time (not a bare
/// header and a two-point curve).
#[test]
fn a_macro_result_folder_has_real_routes_and_coverage() {
    let dir = tempfile::tempdir().expect("tempdir");
    let sc = small_scenario(dir.path(), "");
    let out = dir.path().join("out");
    let o = run(&sc, "macro", &out);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let s = summary(&out);
    let segments = s["segments"].as_u64().expect("segments") as usize;
    let routes = std::fs::read_to_string(out.join("routes.csv")).expect("routes.csv");
    let passes = s["passes_made"].as_u64().expect("passes") as usize;
    assert_eq!(
        routes.lines().count(),
        passes + 1,
        "one row per pass and a header"
    );
    let coverage = std::fs::read_to_string(out.join("coverage.csv")).expect("coverage.csv");
    let rows: Vec<&str> = coverage.lines().skip(1).collect();
    assert_eq!(
        rows.len(),
        segments + 1,
        "a point per mapped segment and the start"
    );
    let times: Vec<f64> = rows
        .iter()
        .map(|r| r.split(',').next().expect("time").parse().expect("number"))
        .collect();
    assert!(times.windows(2).all(|w| w[0] <= w[1]), "in time order");
    assert!(
        rows.last().expect("last").contains(",1"),
        "ends at full coverage: {rows:?}"
    );
}

/// `--policy` overrides the scenario's policy, and `marvin run --jobs N` forwards
/// every option to its child processes and prints each child's output whole (two JSON
/// summaries that parse one after the other, not interleaved lines).
#[test]
fn policy_override_and_jobs_forward_every_option() {
    let dir = tempfile::tempdir().expect("tempdir");
    let a = small_scenario(dir.path(), "");
    let b = dir.path().join("other.toml");
    let text = std::fs::read_to_string(&a)
        .expect("read")
        .replace("aberdeen-small", "aberdeen-other");
    std::fs::write(&b, text).expect("write");
    let out = dir.path().join("runs");
    let o = marvin(&[
        "run",
        a.to_str().expect("utf8"),
        b.to_str().expect("utf8"),
        "--jobs",
        "2",
        "--traffic",
        "macro",
        "--policy",
        "replan",
        "--objective",
        "makespan",
        "--seed",
        "3",
        "--json",
        "--out",
        out.to_str().expect("utf8"),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let docs: Vec<serde_json::Value> = serde_json::Deserializer::from_slice(&o.stdout)
        .into_iter()
        .collect::<Result<_, _>>()
        .expect("whole JSON documents, one after the other");
    assert_eq!(docs.len(), 2);
    let mut names: Vec<&str> = docs
        .iter()
        .map(|d| d["scenario"].as_str().expect("name"))
        .collect();
    names.sort_unstable();
    assert_eq!(names, ["aberdeen-other", "aberdeen-small"]);
    for d in &docs {
        assert_eq!(d["policy"], "replan");
        assert_eq!(d["objective"], "makespan");
        assert_eq!(d["seed"], 3);
        assert_eq!(d["traffic"], "macro");
    }
    assert!(out.join("small/summary.json").exists() && out.join("other/summary.json").exists());
    // Weights for a baseline are refused.
    let o = marvin(&[
        "run",
        a.to_str().expect("utf8"),
        "--traffic",
        "macro",
        "--policy",
        "greedy",
        "--weights",
        "w.safetensors",
    ]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("baseline"));
}

/// Several vehicles departing from one depot segment: SUMO inserts them one after another on
/// that edge, and the run completes with every vehicle starting and ending there.
#[test]
fn a_shared_depot_runs_under_sumo() {
    require_venv();
    let dir = tempfile::tempdir().expect("tempdir");
    let net = dir.path().join("bautzen.osm.pbf");
    std::fs::copy(root().join("networks/bautzen.osm.pbf"), &net).expect("copy");
    let g = marvin::graph::import(&net, Default::default()).expect("import");
    let region =
        marvin::scenario::Region::from_spec(&g, &Default::default(), &net).expect("region");
    // A point beside a street in the middle of the town: the depot's yard.
    let m = marvin::graph::geo::polyline_midpoint(&region.segments[region.len() / 2].geometry);
    let depot = [m[0] + 0.00003, m[1] + 0.00002];
    let sc = dir.path().join("depot.toml");
    let o = marvin(&[
        "scenario",
        "new",
        net.to_str().expect("utf8"),
        "--bbox",
        "14.3,51.1,14.5,51.3",
        "--fleet",
        "3",
        "--depot",
        &format!("{},{}", depot[0], depot[1]),
        "--passes",
        "uniform:2",
        "--out",
        sc.to_str().expect("utf8"),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let out = dir.path().join("res");
    let s = run_ok(&sc, "sumo", &out);
    assert_eq!(s["status"], "complete", "{}", s["statement"]);
    let agents = s["agents"].as_array().expect("agents");
    assert_eq!(agents.len(), 3);
    let first = agents[0]["start"].as_str().expect("start");
    for a in agents {
        assert_eq!(a["start"], first, "every vehicle leaves the depot");
        assert_eq!(a["status"], "home", "{a}");
        assert_eq!(a["reinserts"], 0, "inserted without the watchdog: {a}");
        assert!(a["time_s"].as_f64().expect("time") > 0.0);
    }
    // SUMO inserted the three one after another on the depot's edge.
    let trips = std::fs::read_to_string(out.join("tripinfo.xml")).expect("tripinfo");
    let mut departs: Vec<f64> = trips
        .lines()
        .filter(|l| l.contains("<tripinfo id=\"fleet"))
        .filter_map(|l| {
            let at = l.find(" depart=\"")? + 9;
            l[at..].split('"').next()?.parse().ok()
        })
        .collect();
    departs.sort_by(f64::total_cmp);
    assert_eq!(departs.len(), 3, "{trips}");
    assert!(
        departs[0] < departs[1] && departs[1] < departs[2],
        "{departs:?}"
    );
}

/// `marvin sumo calibrate` on Krems: the short runs bracket the onset of jams (a rate that
/// flowed, a higher one that did not, each verdict naming its numbers), the chosen rate is the
/// highest that flowed, and the folder holds the record, the table with the scenario's line and
/// the picture. A folder with someone else's file in it is refused before any work.
#[test]
fn calibration_brackets_the_onset_of_jams() {
    require_venv();
    let dir = tempfile::tempdir().expect("tempdir");
    let sc = root().join("scenarios/krems.toml");
    let foreign = dir.path().join("theirs");
    std::fs::create_dir_all(&foreign).expect("mkdir");
    std::fs::write(foreign.join("notes.txt"), "mine").expect("write");
    let o = calibrate(&sc, &foreign, None);
    assert!(!o.status.success());
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("notes.txt"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(foreign.join("notes.txt").is_file());
    let out = dir.path().join("cal");
    // Half an hour measured (the default is the scenario's run length): enough to see Krems
    // jam, and quick.
    let o = calibrate(&sc, &out, Some("1800"));
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let stdout = String::from_utf8_lossy(&o.stdout);
    let text = std::fs::read_to_string(out.join("calibration.json")).expect("calibration.json");
    let c: marvin::scenario::result::Calibration = serde_json::from_str(&text).expect("parses");
    assert!(c.per_lane_km > 0.0 && !c.at_cap, "{c:?}");
    assert!(
        stdout.contains(&format!("demand = {:.0}", c.vehicles_per_hour)),
        "{stdout}"
    );
    let chosen = c
        .trials
        .iter()
        .find(|t| t.per_lane_km == c.per_lane_km)
        .expect("the chosen rate was run");
    assert!(chosen.flows, "{}", chosen.verdict);
    assert!(chosen.departed > 100, "{chosen:?}");
    let failed: Vec<_> = c.trials.iter().filter(|t| !t.flows).collect();
    assert!(!failed.is_empty(), "nothing jammed: {:?}", c.trials);
    for t in &c.trials {
        assert_eq!(t.flows, t.per_lane_km <= c.per_lane_km, "{t:?}");
        assert!(!t.on_network.is_empty());
    }
    for t in failed {
        assert!(
            ["jams:", "fills up:", "entries blocked:"]
                .iter()
                .any(|k| t.verdict.starts_with(k)),
            "{}",
            t.verdict
        );
    }
    let md = std::fs::read_to_string(out.join("calibration.md")).expect("calibration.md");
    assert!(md.contains("marvin sumo calibrate") && md.contains("demand ="));
    assert!(out.join("calibration.png").is_file());
    // Run again, it replaces its own folder.
    let again = calibrate(&sc, &out, Some("600"));
    assert!(
        again.status.success(),
        "{}",
        String::from_utf8_lossy(&again.stderr)
    );
}

/// `demand = "auto"`: the run calibrates on its seed first, drives at the rate found, and says
/// so in its summary.
#[test]
fn auto_demand_runs_at_the_calibrated_rate() {
    require_venv();
    let dir = tempfile::tempdir().expect("tempdir");
    // Two hours: the calibration measures as long as a run lasts.
    let sc = small_scenario(dir.path(), "max_time_s = 7200");
    let text = std::fs::read_to_string(&sc).expect("read");
    std::fs::write(&sc, text.replace("demand = \"light\"", "demand = \"auto\"")).expect("write");
    let s = run_ok(&sc, "sumo", &dir.path().join("res"));
    assert_eq!(s["status"], "complete", "{}", s["statement"]);
    let d = &s["demand"];
    let cal = &d["calibration"];
    assert!(
        cal["trials"].as_array().is_some_and(|t| !t.is_empty()),
        "{d}"
    );
    assert_eq!(cal["seeds"], serde_json::json!([1]));
    assert_eq!(cal["window_s"], 7200.0);
    let found = cal["vehicles_per_hour"].as_f64().expect("rate");
    assert!(found > 0.0);
    assert!(
        (d["vehicles_per_hour"].as_f64().expect("vph") - found).abs() < 1e-9,
        "{d}"
    );
    // The macroscopic model has no background vehicles: `auto` needs nothing there.
    run_ok(&sc, "macro", &dir.path().join("macro"));
}
