//! The workspace's shape, checked: every crate sits on a layer and depends only on lower ones;
//! the lower crates stay free of the command line, the drawing library, the network library and
//! Python; and no two top-level modules of one crate import each other, directly or round a loop
//! (ARCHITECTURE.md, "Invariants").

use serde_json::Value;
use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::{Path, PathBuf};
use std::process::Command;

/// Each workspace crate's layer: a crate may depend on crates of lower layers only.
const LAYERS: [(&str, u32); 8] = [
    ("marvin-base", 0),
    ("marvin-bridge", 0),
    ("marvin-graph", 1),
    ("marvin-core", 2),
    ("marvin-model", 3),
    ("marvin-sim", 4),
    ("marvin", 5),
    // The Python package stands on the library crates beside the CLI, never on it.
    ("marvin-python", 5),
];

/// Crates a workspace crate must not have in its dependency tree, and why.
const KEPT_OUT: [(&str, &[&str], &str); 5] = [
    (
        "marvin-base",
        &["clap", "plotters", "candle-core", "candle-nn", "pyo3"],
        "the plumbing",
    ),
    (
        "marvin-graph",
        &["clap", "plotters", "candle-core", "candle-nn", "pyo3"],
        "graphs",
    ),
    (
        "marvin-core",
        &["clap", "plotters", "candle-core", "candle-nn", "pyo3"],
        "the core",
    ),
    ("marvin-model", &["clap", "plotters", "pyo3"], "the network"),
    ("marvin-sim", &["clap", "plotters"], "scenarios and SUMO"),
];

fn metadata() -> Value {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let out = Command::new(cargo)
        .args(["metadata", "--format-version", "1", "--offline"])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .expect("cargo metadata runs");
    assert!(
        out.status.success(),
        "cargo metadata: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("cargo metadata prints JSON")
}

fn layer(name: &str) -> Option<u32> {
    LAYERS.iter().find(|(n, _)| *n == name).map(|&(_, l)| l)
}

/// Workspace packages by id: name and normal dependencies (by name).
fn members(meta: &Value) -> BTreeMap<String, (String, Vec<String>)> {
    let ids: BTreeSet<&str> = meta["workspace_members"]
        .as_array()
        .expect("workspace_members")
        .iter()
        .filter_map(Value::as_str)
        .collect();
    let mut out = BTreeMap::new();
    for p in meta["packages"].as_array().expect("packages") {
        let id = p["id"].as_str().expect("package id");
        if !ids.contains(id) {
            continue;
        }
        let deps = p["dependencies"]
            .as_array()
            .expect("dependencies")
            .iter()
            .filter(|d| d["kind"].is_null())
            .filter_map(|d| d["name"].as_str().map(String::from))
            .collect();
        let name = p["name"].as_str().expect("package name").to_string();
        out.insert(id.to_string(), (name, deps));
    }
    out
}

#[test]
fn every_crate_depends_only_on_lower_layers() {
    let meta = metadata();
    let members = members(&meta);
    let names: BTreeSet<&str> = members.values().map(|(n, _)| n.as_str()).collect();
    let mut wrong = Vec::new();
    for (name, deps) in members.values() {
        let Some(own) = layer(name) else {
            wrong.push(format!("{name} is not on a layer: add it to LAYERS"));
            continue;
        };
        for d in deps.iter().filter(|d| names.contains(d.as_str())) {
            let theirs = layer(d).unwrap_or(u32::MAX);
            if theirs >= own {
                wrong.push(format!(
                    "{name} (layer {own}) depends on {d} (layer {theirs})"
                ));
            }
        }
    }
    assert!(
        wrong.is_empty(),
        "dependency edges that go up:\n{}",
        wrong.join("\n")
    );
    for (name, _) in LAYERS {
        assert!(
            names.contains(name),
            "{name} is on a layer but not in the workspace"
        );
    }
}

/// The normal and build dependencies of every resolved package, by id.
fn resolve_graph(meta: &Value) -> HashMap<String, Vec<String>> {
    let mut g = HashMap::new();
    for node in meta["resolve"]["nodes"].as_array().expect("resolve nodes") {
        let deps = node["deps"]
            .as_array()
            .expect("deps")
            .iter()
            .filter(|d| {
                d["dep_kinds"]
                    .as_array()
                    .is_some_and(|k| k.iter().any(|k| k["kind"].as_str() != Some("dev")))
            })
            .filter_map(|d| d["pkg"].as_str().map(String::from))
            .collect();
        g.insert(node["id"].as_str().expect("node id").to_string(), deps);
    }
    g
}

#[test]
fn the_lower_crates_keep_the_cli_the_drawing_and_the_network_out() {
    let meta = metadata();
    let graph = resolve_graph(&meta);
    let name_of: HashMap<&str, &str> = meta["packages"]
        .as_array()
        .expect("packages")
        .iter()
        .filter_map(|p| Some((p["id"].as_str()?, p["name"].as_str()?)))
        .collect();
    for (krate, banned, what) in KEPT_OUT {
        let root = members(&meta)
            .into_iter()
            .find(|(_, (n, _))| n == krate)
            .map(|(id, _)| id)
            .unwrap_or_else(|| panic!("{krate} is in the workspace"));
        let mut seen = BTreeSet::new();
        let mut stack = vec![root];
        while let Some(id) = stack.pop() {
            if seen.insert(id.clone()) {
                stack.extend(graph.get(&id).into_iter().flatten().cloned());
            }
        }
        let tree: BTreeSet<&str> = seen
            .iter()
            .filter_map(|id| name_of.get(id.as_str()).copied())
            .collect();
        let found: Vec<&&str> = banned.iter().filter(|b| tree.contains(**b)).collect();
        assert!(
            found.is_empty(),
            "{krate} ({what}) has {found:?} in its dependency tree"
        );
    }
}

/// The top-level modules of a crate's `src` and the `.rs` files of each.
fn modules(src: &Path) -> BTreeMap<String, Vec<PathBuf>> {
    fn files(p: &Path, out: &mut Vec<PathBuf>) {
        if p.is_dir() {
            let mut entries: Vec<PathBuf> = std::fs::read_dir(p)
                .expect("read_dir")
                .map(|e| e.expect("entry").path())
                .collect();
            entries.sort();
            for e in entries {
                files(&e, out);
            }
        } else if p.extension().is_some_and(|e| e == "rs") {
            out.push(p.to_path_buf());
        }
    }
    let mut out = BTreeMap::new();
    for e in std::fs::read_dir(src).expect("read src") {
        let p = e.expect("entry").path();
        let Some(stem) = p.file_stem().and_then(|s| s.to_str()).map(String::from) else {
            continue;
        };
        if stem == "lib" || stem == "main" {
            continue;
        }
        let mut fs = Vec::new();
        files(&p, &mut fs);
        out.insert(stem, fs);
    }
    out
}

/// `crate::NAME` references outside comments.
fn crate_refs(text: &str) -> BTreeSet<String> {
    let mut out = BTreeSet::new();
    for line in text.lines() {
        let code = line.split("//").next().unwrap_or("");
        let mut rest = code;
        while let Some(i) = rest.find("crate::") {
            let before = rest[..i].chars().last();
            let tail = &rest[i + "crate::".len()..];
            let name: String = tail
                .chars()
                .take_while(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || *c == '_')
                .collect();
            // `$crate::` and `marvin_crate::` are not this crate's paths.
            if !matches!(before, Some(c) if c.is_alphanumeric() || c == '_' || c == '$') {
                out.insert(name);
            }
            rest = tail;
        }
    }
    out
}

/// A loop in `g`, as the modules along it, if there is one.
fn find_cycle(g: &BTreeMap<String, BTreeSet<String>>) -> Option<Vec<String>> {
    fn visit(
        u: &str,
        g: &BTreeMap<String, BTreeSet<String>>,
        state: &mut HashMap<String, u8>,
        path: &mut Vec<String>,
    ) -> Option<Vec<String>> {
        state.insert(u.to_string(), 1);
        path.push(u.to_string());
        for v in g.get(u).into_iter().flatten() {
            match state.get(v.as_str()) {
                Some(1) => {
                    let at = path.iter().position(|p| p == v).unwrap_or(0);
                    let mut c = path[at..].to_vec();
                    c.push(v.clone());
                    return Some(c);
                }
                Some(_) => {}
                None => {
                    if let Some(c) = visit(v, g, state, path) {
                        return Some(c);
                    }
                }
            }
        }
        path.pop();
        state.insert(u.to_string(), 2);
        None
    }
    let mut state = HashMap::new();
    for u in g.keys() {
        if !state.contains_key(u.as_str()) {
            if let Some(c) = visit(u, g, &mut state, &mut Vec::new()) {
                return Some(c);
            }
        }
    }
    None
}

#[test]
fn no_crate_has_a_module_cycle() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let srcs = [
        "crates/base/src",
        "crates/graph/src",
        "crates/core/src",
        "crates/model/src",
        "crates/sim/src",
        "bridge/src",
        "src",
    ];
    let mut counted = 0;
    for src in srcs {
        let mods = modules(&root.join(src));
        let mut g: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
        for (m, files) in &mods {
            for f in files {
                let text = std::fs::read_to_string(f).expect("read source");
                for r in crate_refs(&text) {
                    if r != *m && mods.contains_key(&r) {
                        g.entry(m.clone()).or_default().insert(r);
                        counted += 1;
                    }
                }
            }
        }
        if let Some(c) = find_cycle(&g) {
            panic!(
                "{src}: modules import each other in a loop: {}",
                c.join(" -> ")
            );
        }
    }
    // The scan sees the imports there are (a scan that finds none checks nothing).
    assert!(counted > 10, "only {counted} module imports found");
}

#[test]
fn the_cycle_finder_finds_a_loop() {
    let g: BTreeMap<String, BTreeSet<String>> = [
        ("env", vec!["traffic"]),
        ("traffic", vec!["policy"]),
        ("policy", vec!["env"]),
        ("solver", vec![]),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v.into_iter().map(String::from).collect()))
    .collect();
    let c = find_cycle(&g).expect("a loop");
    assert_eq!(c.first(), c.last());
    assert_eq!(c.len(), 4, "{c:?}");
    assert_eq!(
        crate_refs("use crate::env::Env; // crate::policy\n$crate::names::x; marvin_crate::a"),
        ["env".to_string()].into_iter().collect()
    );
}
