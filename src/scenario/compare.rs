//! `marvin compare`: two result folders of the same scenario (typically `--traffic macro` and
//! `--traffic sumo`) side by side, so that the effect of the traffic model on the fleet is one
//! table instead of two JSON files read by eye.
//!
//! The summaries are read as JSON values rather than as [`crate::scenario::result::Summary`], so
//! that folders written by an older or newer marvin still compare on the keys they share.

use crate::error::{Error, Result};
use serde::Serialize;
use serde_json::Value;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// The summary keys compared, with their labels, in table order.
const KEYS: [(&str, &str); 16] = [
    ("coverage", "coverage (fraction)"),
    ("fleet_cost_h", "fleet cost (h)"),
    ("makespan_h", "makespan (h)"),
    ("gini", "Gini of agent times"),
    ("passes_made", "passes made"),
    ("passes_needed", "passes needed"),
    ("observed_over_free_flow", "observed / free-flow time"),
    ("teleports", "fleet teleports"),
    ("background_teleports", "background teleports"),
    ("collisions", "collisions"),
    ("sim_time_s", "simulated time (s)"),
    ("warmup_s", "warm-up (s)"),
    ("wall_s", "wall time (s)"),
    ("real_time_factor", "real-time factor"),
    ("policy_s", "policy time (s)"),
    ("segments", "segments"),
];

/// One compared quantity.
#[derive(Debug, Clone, Serialize)]
pub struct Row {
    /// Summary key (agent rows: `agents[i].time_s` and so on).
    pub key: String,
    /// Label.
    pub label: String,
    /// Value in the first folder.
    pub a: Option<f64>,
    /// Value in the second folder.
    pub b: Option<f64>,
    /// b − a.
    pub diff: Option<f64>,
    /// b / a (when a ≠ 0).
    pub ratio: Option<f64>,
}

/// Two summaries compared.
#[derive(Debug, Clone, Serialize)]
pub struct Comparison {
    /// First folder.
    pub a: PathBuf,
    /// Second folder.
    pub b: PathBuf,
    /// `traffic` of each (e.g. `macro`, `sumo`).
    pub traffic: [String; 2],
    /// Scenario name of each.
    pub scenario: [String; 2],
    /// Policy of each.
    pub policy: [String; 2],
    /// Seed of each.
    pub seed: [Option<u64>; 2],
    /// Differences that make the two runs not like for like (different scenario, seed, ...).
    pub warnings: Vec<String>,
    /// The compared quantities.
    pub rows: Vec<Row>,
}

/// Reads `summary.json` from a result folder (or the file itself).
fn read_summary(path: &Path) -> Result<(PathBuf, Value)> {
    let file = if path.is_dir() {
        path.join("summary.json")
    } else {
        path.to_path_buf()
    };
    // Through the reader that refuses FIFOs and devices (a FIFO would block for ever,
    // /dev/zero would fill memory).
    let text = crate::fsutil::read_input_text(&file)?;
    let v: Value = serde_json::from_str(&text).map_err(|e| Error::Json {
        path: file.clone(),
        source: e,
    })?;
    if !v.is_object() || v.get("coverage").is_none() {
        return Err(Error::Invalid(format!(
            "{}: not a marvin run summary (no \"coverage\" key)",
            file.display()
        )));
    }
    Ok((file, v))
}

fn text(v: &Value, key: &str) -> String {
    v.get(key)
        .and_then(Value::as_str)
        .unwrap_or("?")
        .to_string()
}

fn row(key: String, label: String, a: Option<f64>, b: Option<f64>) -> Row {
    let diff = a.zip(b).map(|(x, y)| y - x);
    let ratio = a.zip(b).and_then(|(x, y)| (x != 0.0).then(|| y / x));
    Row {
        key,
        label,
        a,
        b,
        diff,
        ratio,
    }
}

/// Compares the summaries of two result folders.
pub fn compare(a: &Path, b: &Path) -> Result<Comparison> {
    let (fa, va) = read_summary(a)?;
    let (fb, vb) = read_summary(b)?;
    let mut rows = Vec::new();
    for (key, label) in KEYS {
        let x = va.get(key).and_then(Value::as_f64);
        let y = vb.get(key).and_then(Value::as_f64);
        if x.is_some() || y.is_some() {
            rows.push(row(key.into(), label.into(), x, y));
        }
    }
    let agents = |v: &Value| v.get("agents").and_then(Value::as_array).cloned();
    let (aa, ab) = (
        agents(&va).unwrap_or_default(),
        agents(&vb).unwrap_or_default(),
    );
    for i in 0..aa.len().max(ab.len()) {
        for (key, label) in [("time_s", "time (s)"), ("distance_m", "distance (m)")] {
            let get = |list: &[Value]| list.get(i).and_then(|x| x.get(key)).and_then(Value::as_f64);
            rows.push(row(
                format!("agents[{i}].{key}"),
                format!("agent {i} {label}"),
                get(&aa),
                get(&ab),
            ));
        }
    }
    let seed = |v: &Value| v.get("seed").and_then(Value::as_u64);
    let mut warnings = Vec::new();
    for (key, what) in [("scenario", "scenarios"), ("policy", "policies")] {
        let (x, y) = (text(&va, key), text(&vb, key));
        if x != y {
            warnings.push(format!("different {what}: {x} vs {y}"));
        }
    }
    if seed(&va) != seed(&vb) {
        warnings.push(format!(
            "different seeds ({:?} vs {:?}): pass counts and starts differ",
            seed(&va),
            seed(&vb)
        ));
    }
    if aa.len() != ab.len() {
        warnings.push(format!("fleet sizes differ: {} vs {}", aa.len(), ab.len()));
    }
    Ok(Comparison {
        a: fa,
        b: fb,
        traffic: [text(&va, "traffic"), text(&vb, "traffic")],
        scenario: [text(&va, "scenario"), text(&vb, "scenario")],
        policy: [text(&va, "policy"), text(&vb, "policy")],
        seed: [seed(&va), seed(&vb)],
        warnings,
        rows,
    })
}

fn num(x: Option<f64>) -> String {
    match x {
        None => "–".into(),
        Some(v) if v == v.trunc() && v.abs() < 1e9 => format!("{v:.0}"),
        Some(v) if v.abs() >= 100.0 => format!("{v:.1}"),
        Some(v) => format!("{v:.4}"),
    }
}

impl Comparison {
    /// The comparison as a Markdown table.
    pub fn markdown(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(
            s,
            "# {} — {} vs {}\n",
            self.scenario[0], self.traffic[0], self.traffic[1]
        );
        let _ = writeln!(
            s,
            "A: `{}` ({}, policy {})  \nB: `{}` ({}, policy {})\n",
            self.a.display(),
            self.traffic[0],
            self.policy[0],
            self.b.display(),
            self.traffic[1],
            self.policy[1]
        );
        for w in &self.warnings {
            let _ = writeln!(s, "**Not like for like:** {w}  ");
        }
        if !self.warnings.is_empty() {
            s.push('\n');
        }
        let _ = writeln!(
            s,
            "| quantity | A ({}) | B ({}) | B − A | B / A |",
            self.traffic[0], self.traffic[1]
        );
        s.push_str("|---|---:|---:|---:|---:|\n");
        for r in &self.rows {
            let _ = writeln!(
                s,
                "| {} | {} | {} | {} | {} |",
                r.label,
                num(r.a),
                num(r.b),
                num(r.diff),
                r.ratio.map_or("–".into(), |x| format!("{x:.3}"))
            );
        }
        s
    }

    /// The row of a summary key, if both or either folder has it.
    pub fn get(&self, key: &str) -> Option<&Row> {
        self.rows.iter().find(|r| r.key == key)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(dir: &Path, v: &Value) {
        std::fs::create_dir_all(dir).unwrap();
        std::fs::write(dir.join("summary.json"), v.to_string()).unwrap();
    }

    #[test]
    fn compares_shared_keys_and_flags_mismatches() {
        let tmp = std::env::temp_dir().join(format!("marvin-compare-{}", std::process::id()));
        let a = serde_json::json!({"scenario": "x", "traffic": "macro", "policy": "greedy",
            "seed": 1, "coverage": 1.0, "fleet_cost_h": 0.5,
            "agents": [{"time_s": 900.0, "distance_m": 5000.0}]});
        let b = serde_json::json!({"scenario": "x", "traffic": "sumo", "policy": "greedy",
            "seed": 2, "coverage": 1.0, "fleet_cost_h": 0.75, "teleports": 0,
            "agents": [{"time_s": 1350.0, "distance_m": 5100.0}]});
        write(&tmp.join("a"), &a);
        write(&tmp.join("b"), &b);
        let c = compare(&tmp.join("a"), &tmp.join("b")).unwrap();
        let cost = c.get("fleet_cost_h").unwrap();
        assert!((cost.diff.unwrap() - 0.25).abs() < 1e-12);
        assert!((cost.ratio.unwrap() - 1.5).abs() < 1e-12);
        assert_eq!(c.get("teleports").unwrap().a, None);
        assert_eq!(c.get("agents[0].time_s").unwrap().b, Some(1350.0));
        assert_eq!(c.warnings.len(), 1, "{:?}", c.warnings);
        assert!(c
            .markdown()
            .contains("| fleet cost (h) | 0.5000 | 0.7500 | 0.2500 | 1.500 |"));
        std::fs::write(tmp.join("junk.json"), "{\"a\": 1}").unwrap();
        let e = compare(&tmp.join("a"), &tmp.join("junk.json")).unwrap_err();
        assert!(e.to_string().contains("not a marvin run summary"), "{e}");
        let _ = std::fs::remove_dir_all(&tmp);
    }
}
