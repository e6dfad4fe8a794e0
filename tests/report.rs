//! `marvin report --quick` on a tiny generated dataset: every experiment writes its JSON with
//! finite numbers, the report and its HTML page are assembled, learned methods without weights
//! are listed as such, and a second run resumes every experiment instead of running it again.

mod common;

use common::tiny_dataset;
use indicatif::ProgressBar;
use marvin::report::{self, ReportConfig, EXPERIMENTS};
use serde_json::Value;
use std::path::Path;

fn read_json(p: &Path) -> Value {
    let bytes = std::fs::read(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    serde_json::from_slice(&bytes).expect("valid JSON")
}

/// Every number under `v` that is a float or integer.
fn numbers(v: &Value, out: &mut Vec<f64>) {
    match v {
        Value::Number(n) => out.extend(n.as_f64()),
        Value::Array(a) => a.iter().for_each(|x| numbers(x, out)),
        Value::Object(o) => o.values().for_each(|x| numbers(x, out)),
        _ => {}
    }
}

#[test]
fn quick_report_runs_every_experiment_and_resumes() {
    let nets = tempfile::tempdir().unwrap();
    let data = tempfile::tempdir().unwrap();
    let models = tempfile::tempdir().unwrap();
    let out = tempfile::tempdir().unwrap();
    tiny_dataset(nets.path(), data.path());
    let cfg = ReportConfig {
        dataset: data.path().to_path_buf(),
        models: models.path().to_path_buf(),
        out: out.path().to_path_buf(),
        quick: true,
        seed: 1,
        train_epochs: 2,
        networks: nets.path().to_path_buf(),
        city: "aberdeen".into(),
        city_segments: Some(60),
        only: Vec::new(),
        objective: marvin::objective::Objective::Paper,
    };
    let first = report::run(&cfg, &ProgressBar::hidden()).expect("report runs");
    assert_eq!(first.ran.len(), EXPERIMENTS.len(), "ran {:?}", first.ran);

    for (id, _) in EXPERIMENTS {
        let s = read_json(&out.path().join(format!("{id}.json")));
        assert_eq!(s["id"], id);
        assert!(s["not_run"].is_null(), "{id} not run: {}", s["not_run"]);
        let mut xs = Vec::new();
        numbers(&s["data"], &mut xs);
        assert!(!xs.is_empty(), "{id} has no numbers");
        assert!(xs.iter().all(|x| x.is_finite()), "{id}: {xs:?}");
        for img in s["images"].as_array().unwrap() {
            let f = out.path().join(img.as_str().unwrap());
            assert!(
                std::fs::metadata(&f).unwrap().len() > 1000,
                "{}",
                f.display()
            );
        }
    }

    // Table 1, n <= 25 with 1 agent: every baseline has a row with a positive finite cost, the
    // oracle has gap 0, and the learned methods are listed as missing, not dropped.
    let t1 = read_json(&out.path().join("table1.json"));
    let first_setting = &t1["data"][0];
    let rows = first_setting["report"]["methods"].as_array().unwrap();
    let names: Vec<&str> = rows.iter().map(|r| r["name"].as_str().unwrap()).collect();
    assert_eq!(
        names,
        [
            "oracle",
            "random",
            "greedy",
            "replan-rounds",
            "replan",
            "replan-expected",
            "rollout"
        ]
    );
    for r in rows {
        let c = r["mean_cost_h"].as_f64().unwrap();
        assert!(c.is_finite() && c > 0.0);
        assert_eq!(r["episodes"], 3);
    }
    assert_eq!(rows[0]["gap"].as_f64(), Some(0.0));
    let missing = first_setting["missing"].as_array().unwrap();
    assert_eq!(missing.len(), 4);
    // The dataset has only the n <= 25 bucket: the larger settings say why they did not run.
    assert!(t1["data"][2]["skipped"]
        .as_str()
        .unwrap()
        .contains("bucket"));

    let md = std::fs::read_to_string(&first.markdown).unwrap();
    assert!(md.contains("Test city: **aberdeen**"));
    assert!(md.contains("paper (their data)"));
    assert!(md.contains("no weights file"));
    assert!(md.contains("report-trained"));
    assert!(md.contains("| oracle | "));
    // The paper's LKH3 numbers stand beside the baseline built as the paper describes it, and
    // our own re-planner is labelled as ours.
    let lkh3 = md
        .lines()
        .find(|l| l.starts_with("| re-planning in rounds (paper: LKH3) |"))
        .expect("a replan-rounds row");
    assert!(lkh3.contains("| 1.26 | 8.8% | 71.2 |"), "{lkh3}");
    assert!(md.contains("| re-planning when a vehicle is done (ours) |"));
    let html = std::fs::read_to_string(&first.html).unwrap();
    assert!(html.contains("<table>") && html.contains("data:image/png;base64,"));

    // The rollout section: every effort variant paired with re-planning on the same episodes,
    // with a time per decision.
    let ro = read_json(&out.path().join("rollout.json"));
    let effort = &ro["data"]["effort"]["report"];
    let variants: Vec<&str> = effort["methods"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["name"].as_str().unwrap())
        .collect();
    assert!(variants.contains(&"rollout:w=1") && variants.contains(&"rollout:it=300"));
    assert_eq!(
        effort["paired"].as_array().unwrap().len(),
        variants.len() - 1
    );
    for r in effort["methods"].as_array().unwrap() {
        let ms = r["ms_per_decision"].as_f64().unwrap();
        assert!(ms.is_finite() && ms >= 0.0, "{r}");
    }

    // The toy TSP: the heuristics are no better than the reference optimum.
    let tsp = read_json(&out.path().join("tsp.json"));
    let rows = tsp["data"].as_array().unwrap();
    let opt = rows[0]["cost"].as_f64().unwrap();
    assert!(rows
        .iter()
        .all(|r| r["cost"].as_f64().unwrap() >= opt - 1e-9));
    assert!(rows.iter().any(|r| r["method"] == "MARVIN"));

    // Table 1 under each objective: the paper's columns only beside the paper's protocol,
    // every row with fleet-hours and makespan, and under makespan the cost is the makespan.
    assert!(t1["markdown"]
        .as_str()
        .unwrap()
        .contains("paper (their data)"));
    assert!(t1["markdown"]
        .as_str()
        .unwrap()
        .contains("Objective **paper**"));
    for (id, objective) in [
        ("table1-fleet-hours", "fleet-hours"),
        ("table1-makespan", "makespan"),
    ] {
        let t = read_json(&out.path().join(format!("{id}.json")));
        let md = t["markdown"].as_str().unwrap();
        assert!(!md.contains("paper (their data)"), "{id}");
        assert!(md.contains(&format!("Objective **{objective}**")), "{id}");
        let report = &t["data"][1]["report"];
        assert_eq!(report["setting"]["objective"], objective);
        for r in report["methods"].as_array().unwrap() {
            let key = if objective == "makespan" {
                "mean_makespan_h"
            } else {
                "mean_fleet_hours"
            };
            assert_eq!(r["mean_cost_h"], r[key], "{id}: {}", r["name"]);
        }
    }

    // A second run finds every experiment finished and runs none of them again.
    let second = report::run(&cfg, &ProgressBar::hidden()).expect("resumes");
    assert!(second.ran.is_empty(), "ran again: {:?}", second.ran);
    assert_eq!(second.resumed.len(), EXPERIMENTS.len());
    assert!(std::fs::read_to_string(&second.markdown)
        .unwrap()
        .contains("Table 1"));
}

/// A stored section counts only on the inputs it read, by content: `--only table3` resumes it
/// while nothing changed, and runs it again (saying why) after the dataset was regenerated in
/// place, and after a weights file was rewritten with other weights and its old modification
/// time.
#[test]
fn a_section_runs_again_when_its_dataset_or_weights_change() {
    let nets = tempfile::tempdir().unwrap();
    let data = tempfile::tempdir().unwrap();
    let models = tempfile::tempdir().unwrap();
    let out = tempfile::tempdir().unwrap();
    tiny_dataset(nets.path(), data.path());
    let shipped = Path::new(env!("CARGO_MANIFEST_DIR")).join("models");
    let weights = models.path().join("marvin-rl.safetensors");
    std::fs::copy(shipped.join("marvin-rl.safetensors"), &weights).unwrap();
    let cfg = ReportConfig {
        dataset: data.path().to_path_buf(),
        models: models.path().to_path_buf(),
        out: out.path().to_path_buf(),
        quick: true,
        seed: 1,
        train_epochs: 0,
        networks: nets.path().to_path_buf(),
        city: "aberdeen".into(),
        city_segments: Some(60),
        only: vec!["table3".into()],
        objective: marvin::objective::Objective::Paper,
    };
    let table3 = || read_json(&out.path().join("table3.json"))["data"].clone();
    let first = report::run(&cfg, &ProgressBar::hidden()).expect("report runs");
    assert_eq!(first.ran, ["table3"]);
    let before = table3();
    let same = report::run(&cfg, &ProgressBar::hidden()).expect("resumes");
    assert!(
        same.ran.is_empty() && same.rerun.is_empty(),
        "{:?}",
        same.ran
    );
    assert!(same.resumed.contains(&"table3".to_string()));

    common::tiny_dataset_seeded(nets.path(), data.path(), 11);
    let regenerated = report::run(&cfg, &ProgressBar::hidden()).expect("runs again");
    assert_eq!(regenerated.ran, ["table3"]);
    assert_eq!(regenerated.rerun.len(), 1, "{:?}", regenerated.rerun);
    assert_eq!(regenerated.rerun[0].0, "table3");
    assert!(
        regenerated.rerun[0].1.contains("dataset_manifest"),
        "{:?}",
        regenerated.rerun
    );
    let after = table3();
    assert_ne!(before, after, "the old dataset's numbers");

    // Other weights under the same name and modification time.
    let stamp = std::fs::metadata(&weights).unwrap().modified().unwrap();
    std::fs::copy(shipped.join("paper/marvin-rl.safetensors"), &weights).unwrap();
    std::fs::File::options()
        .write(true)
        .open(&weights)
        .unwrap()
        .set_modified(stamp)
        .unwrap();
    let rewritten = report::run(&cfg, &ProgressBar::hidden()).expect("runs again");
    assert_eq!(rewritten.ran, ["table3"]);
    assert!(
        rewritten
            .rerun
            .iter()
            .any(|(id, what)| id == "table3" && what.contains("nets")),
        "{:?}",
        rewritten.rerun
    );
}
