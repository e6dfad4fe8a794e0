//! `marvin compare`: two result folders of the same scenario (typically `--traffic macro` and
//! `--traffic sumo`) side by side, so that the effect of the traffic model on the fleet is one
//! table instead of two JSON files read by eye.
//!
//! The summaries are read as JSON values rather than as [`crate::scenario::result::Summary`], so
//! that folders written by an older or newer marvin still compare on the keys they share. Beside
//! the table it checks the draw by segment key: the starts, every segment's hidden pass count
//! and the segments each run left out.

use marvin_base::error::{Error, Result};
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
    /// Whether the two runs drew the same starts and pass counts, and which segments each left
    /// out.
    pub draw: DrawCheck,
    /// The compared quantities.
    pub rows: Vec<Row>,
}

/// The two runs' draws compared by segment key: starts, hidden pass counts, dropped segments.
#[derive(Debug, Clone, Default, Serialize)]
pub struct DrawCheck {
    /// True when the starts and the pass counts agree on every key; `None` when a summary does
    /// not record them (written by an older marvin).
    pub same: Option<bool>,
    /// Vehicles whose start differs: vehicle, start in A, start in B (`-` where a run has no
    /// such vehicle).
    pub starts_differ: Vec<(usize, String, String)>,
    /// Segments whose pass count differs, or that only one run drew.
    pub passes_differ: Vec<String>,
    /// Segments A left out and B did not.
    pub dropped_in_a_only: Vec<String>,
    /// Segments B left out and A did not.
    pub dropped_in_b_only: Vec<String>,
    /// What the table says about the draw, one finding a line.
    pub lines: Vec<String>,
}

/// Keys listed in one line of the table before the rest is left to the JSON.
const LISTED: usize = 20;

/// Up to [`LISTED`] items, and how many more there are.
fn listed(items: &[String]) -> String {
    let mut s = items[..items.len().min(LISTED)].join(", ");
    if items.len() > LISTED {
        let _ = write!(s, " and {} more (all in the JSON)", items.len() - LISTED);
    }
    s
}

/// The run's starts by key: `starts`, or the agents' `start` in summaries that predate it.
fn starts_of(v: &Value) -> Option<Vec<String>> {
    let strings = |list: &Vec<Value>, f: &dyn Fn(&Value) -> Option<String>| {
        list.iter().map(f).collect::<Option<Vec<String>>>()
    };
    if let Some(list) = v.get("starts").and_then(Value::as_array) {
        return strings(list, &|x| x.as_str().map(str::to_string));
    }
    let agents = v.get("agents").and_then(Value::as_array)?;
    strings(agents, &|a| {
        a.get("start").and_then(Value::as_str).map(str::to_string)
    })
}

/// The hidden pass counts by key (`passes`), absent from summaries that predate them.
fn passes_of(v: &Value) -> Option<std::collections::BTreeMap<String, Option<u64>>> {
    let map = v.get("passes").and_then(Value::as_object)?;
    Some(map.iter().map(|(k, n)| (k.clone(), n.as_u64())).collect())
}

/// The segments the run left out, with their reasons: `dropped_segments`, or the bare keys of
/// `not_in_sumo` in summaries that predate it.
fn dropped_of(v: &Value) -> std::collections::BTreeMap<String, String> {
    if let Some(list) = v.get("dropped_segments").and_then(Value::as_array) {
        return list
            .iter()
            .filter_map(|d| {
                let key = d.get("key").and_then(Value::as_str)?;
                Some((key.to_string(), text(d, "reason")))
            })
            .collect();
    }
    v.get("not_in_sumo")
        .and_then(Value::as_array)
        .map(|list| {
            list.iter()
                .filter_map(Value::as_str)
                .map(|k| (k.to_string(), "?".to_string()))
                .collect()
        })
        .unwrap_or_default()
}

/// A summary's hidden pass counts by segment key (`None`: a segment it drew no count for).
type Passes = std::collections::BTreeMap<String, Option<u64>>;
/// A summary's left-out segments by key, with the reason.
type Dropped = std::collections::BTreeMap<String, String>;

/// Compares the draws of two summaries; `names` are how the lines name the runs. The lines
/// come in a fixed order: same draw, starts, pass counts, missing pass counts, left out.
fn check_draw(va: &Value, vb: &Value, names: [&str; 2]) -> DrawCheck {
    let mut c = DrawCheck::default();
    let [na, nb] = names;
    let (sa, sb) = (starts_of(va), starts_of(vb));
    if let (Some(x), Some(y)) = (&sa, &sb) {
        c.starts_differ = starts_differ(x, y);
    }
    let (pa, pb) = (passes_of(va), passes_of(vb));
    if let (Some(x), Some(y)) = (&pa, &pb) {
        c.passes_differ = passes_differ(x, y);
    }
    if sa.is_some() && sb.is_some() && pa.is_some() && pb.is_some() {
        c.same = Some(c.starts_differ.is_empty() && c.passes_differ.is_empty());
    }
    if c.same == Some(true) {
        let n = pa.as_ref().map_or(0, |m| m.len());
        c.lines.push(format!(
            "same draw: the same starts and pass counts on all {n} segments"
        ));
    }
    let (da, db) = (dropped_of(va), dropped_of(vb));
    if !c.starts_differ.is_empty() {
        c.lines
            .push(starts_line(&c.starts_differ, [&da, &db], names));
    }
    if let (Some(x), Some(y)) = (&pa, &pb) {
        if !c.passes_differ.is_empty() {
            c.lines.push(passes_line(&c.passes_differ, x, y));
        }
    }
    for (name, have) in [(na, &pa), (nb, &pb)] {
        if have.is_none() {
            c.lines.push(format!(
                "{name} records no pass counts (written by an older marvin): the draw is \
                 compared by its starts only"
            ));
        }
    }
    left_out(&mut c, &da, &db, names);
    c
}

/// Vehicles whose starts differ, in vehicle order: vehicle, start in A, start in B (`-` for a
/// vehicle one run does not have).
fn starts_differ(x: &[String], y: &[String]) -> Vec<(usize, String, String)> {
    let mut differ = Vec::new();
    for i in 0..x.len().max(y.len()) {
        let get = |l: &[String]| l.get(i).cloned().unwrap_or_else(|| "-".into());
        let (p, q) = (get(x), get(y));
        if p != q {
            differ.push((i, p, q));
        }
    }
    differ
}

/// Segments (of either run) whose pass counts differ, in key order.
fn passes_differ(x: &Passes, y: &Passes) -> Vec<String> {
    let keys: std::collections::BTreeSet<&String> = x.keys().chain(y.keys()).collect();
    keys.into_iter()
        .filter(|k| x.get(*k) != y.get(*k))
        .cloned()
        .collect()
}

/// The line listing the differing starts, each noting where the other run left the start's
/// segment out (the start was moved there, not redrawn).
fn starts_line(
    starts_differ: &[(usize, String, String)],
    dropped: [&Dropped; 2],
    names: [&str; 2],
) -> String {
    let [da, db] = dropped;
    let [na, nb] = names;
    let items: Vec<String> = starts_differ
        .iter()
        .map(|(i, p, q)| {
            // A start on a segment the other run left out was moved there, not redrawn.
            let moved = if db.contains_key(p) {
                format!(" ({nb} left {p} out and moved the start)")
            } else if da.contains_key(q) {
                format!(" ({na} left {q} out and moved the start)")
            } else {
                String::new()
            };
            format!("vehicle {i} {p} vs {q}{moved}")
        })
        .collect();
    format!(
        "starts differ for {} vehicle(s): {}",
        items.len(),
        listed(&items)
    )
}

/// The line listing the differing pass counts, A's against B's (`-` where a run drew none).
fn passes_line(passes_differ: &[String], x: &Passes, y: &Passes) -> String {
    let count = |m: &Passes, k: &String| {
        m.get(k)
            .copied()
            .flatten()
            .map_or("-".to_string(), |n| n.to_string())
    };
    let items: Vec<String> = passes_differ
        .iter()
        .map(|k| format!("{k} {} vs {}", count(x, k), count(y, k)))
        .collect();
    format!(
        "pass counts differ on {} segment(s): {}",
        items.len(),
        listed(&items)
    )
}

/// The segments only one run left out, and a line for each run that did, with the reasons:
/// its coverage and passes needed count without them.
fn left_out(c: &mut DrawCheck, da: &Dropped, db: &Dropped, names: [&str; 2]) {
    let [na, nb] = names;
    c.dropped_in_a_only = da
        .keys()
        .filter(|k| !db.contains_key(*k))
        .cloned()
        .collect();
    c.dropped_in_b_only = db
        .keys()
        .filter(|k| !da.contains_key(*k))
        .cloned()
        .collect();
    for (name, other, only, reasons) in [
        (na, nb, &c.dropped_in_a_only, da),
        (nb, na, &c.dropped_in_b_only, db),
    ] {
        if only.is_empty() {
            continue;
        }
        let items: Vec<String> = only
            .iter()
            .map(|k| format!("{k} ({})", reasons[k]))
            .collect();
        c.lines.push(format!(
            "{name} left out {} segment(s) {other} kept, so its coverage and passes needed \
             count without them: {}",
            items.len(),
            listed(&items)
        ));
    }
}

/// Reads `summary.json` from a result folder (or the file itself).
pub(crate) fn read_summary(path: &Path) -> Result<(PathBuf, Value)> {
    let file = if path.is_dir() {
        path.join("summary.json")
    } else {
        path.to_path_buf()
    };
    // Through the reader that refuses FIFOs and devices (a FIFO would block for ever,
    // /dev/zero would fill memory).
    let text = marvin_base::fsutil::read_input_text(&file)?;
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
    let names = [
        format!("A ({})", text(&va, "traffic")),
        format!("B ({})", text(&vb, "traffic")),
    ];
    let draw = check_draw(&va, &vb, [&names[0], &names[1]]);
    if draw.same == Some(false) && seed(&va) == seed(&vb) {
        warnings.push("same seed, different starts or pass counts (see the draw)".into());
    }
    Ok(Comparison {
        a: fa,
        b: fb,
        traffic: [text(&va, "traffic"), text(&vb, "traffic")],
        scenario: [text(&va, "scenario"), text(&vb, "scenario")],
        policy: [text(&va, "policy"), text(&vb, "policy")],
        seed: [seed(&va), seed(&vb)],
        warnings,
        draw,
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
        for l in &self.draw.lines {
            let _ = writeln!(s, "**Draw:** {l}  ");
        }
        if !self.draw.lines.is_empty() {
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
        // Neither records its draw: nothing is claimed about it.
        assert_eq!(c.draw.same, None);
        std::fs::write(tmp.join("junk.json"), "{\"a\": 1}").unwrap();
        let e = compare(&tmp.join("a"), &tmp.join("junk.json")).unwrap_err();
        assert!(e.to_string().contains("not a marvin run summary"), "{e}");
        let _ = std::fs::remove_dir_all(&tmp);
    }

    /// Starts, pass counts and dropped segments are compared by key; a summary that predates
    /// them still compares, on its agents' starts and `not_in_sumo`.
    #[test]
    fn the_draw_is_compared_by_key() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = |n: &str| tmp.path().join(n);
        let macro_run = serde_json::json!({"scenario": "x", "traffic": "macro", "seed": 1,
            "coverage": 1.0, "starts": ["1_0f", "2_0b"], "dropped_segments": [],
            "passes": {"1_0f": 2, "2_0b": 1, "3_0f": 3},
            "agents": [{"start": "1_0f"}, {"start": "2_0b"}]});
        let mut sumo = macro_run.clone();
        sumo["traffic"] = "sumo".into();
        sumo["dropped_segments"] = serde_json::json!([{"key": "3_0f", "reason": "self-loop"}]);
        write(&dir("m"), &macro_run);
        write(&dir("s"), &sumo);
        let c = compare(&dir("m"), &dir("s")).unwrap();
        assert_eq!(c.draw.same, Some(true), "{:?}", c.draw);
        assert_eq!(c.draw.dropped_in_b_only, ["3_0f"]);
        let md = c.markdown();
        assert!(md.contains("same draw: the same starts and pass counts on all 3 segments"));
        assert!(
            md.contains("B (sumo) left out 1 segment(s) A (macro) kept"),
            "{md}"
        );
        assert!(md.contains("3_0f (self-loop)"), "{md}");
        assert!(c.warnings.is_empty(), "{:?}", c.warnings);
        // One count and one start off: named by key, and the runs are not like for like.
        sumo["passes"]["2_0b"] = 4.into();
        sumo["starts"][1] = "3_0f".into();
        write(&dir("s"), &sumo);
        let c = compare(&dir("m"), &dir("s")).unwrap();
        assert_eq!(c.draw.same, Some(false));
        assert_eq!(c.draw.passes_differ, ["2_0b"]);
        assert_eq!(c.draw.starts_differ, [(1, "2_0b".into(), "3_0f".into())]);
        let md = c.markdown();
        assert!(
            md.contains("pass counts differ on 1 segment(s): 2_0b 1 vs 4"),
            "{md}"
        );
        assert!(
            md.contains("starts differ for 1 vehicle(s): vehicle 1 2_0b vs 3_0f"),
            "{md}"
        );
        assert!(!md.contains("same draw"), "{md}");
        assert!(md.contains("Not like for like"), "{md}");
        // An older summary: starts from its agents, dropped segments from `not_in_sumo`, and no
        // pass counts to check.
        let old = serde_json::json!({"scenario": "x", "traffic": "sumo", "seed": 1,
            "coverage": 1.0, "not_in_sumo": ["3_0f"],
            "agents": [{"start": "1_0f"}, {"start": "9_0f"}]});
        write(&dir("old"), &old);
        let c = compare(&dir("m"), &dir("old")).unwrap();
        assert_eq!(c.draw.same, None);
        assert_eq!(c.draw.starts_differ, [(1, "2_0b".into(), "9_0f".into())]);
        assert_eq!(c.draw.dropped_in_b_only, ["3_0f"]);
        let md = c.markdown();
        assert!(md.contains("B (sumo) records no pass counts"), "{md}");
        assert!(!md.contains("same draw"), "{md}");
    }
}
