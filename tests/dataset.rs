//! Dataset generation on real extracts: connectivity, all-pairs times, determinism, splits,
//! formats and bad input. Uses a handful of small shipped cities so that it stays fast.

use indicatif::ProgressBar;
use marvin::dataset::apsp::{self, Method};
use marvin::dataset::format::{split_file, FORMAT_VERSION};
use marvin::dataset::reference::{self, RefGraph};
use marvin::dataset::sampler::{self, CityIndex};
use marvin::dataset::{self, City, Dataset, Edge, GenerateParams, GraphRecord, Role, Split};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::collections::{BTreeMap, BinaryHeap, HashSet, VecDeque};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

const CITIES: [&str; 8] = [
    "aberdeen",
    "bautzen",
    "bristol",
    "heidelberg",
    "moscow",
    "new-york",
    "nuremberg-laufamholz",
    "rome",
];

fn shipped(city: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("networks")
        .join(format!("{city}.osm.pbf"))
}

/// A networks folder holding only the small cities (rome and bristol are tiny on purpose).
fn networks() -> &'static Path {
    static DIR: OnceLock<tempfile::TempDir> = OnceLock::new();
    DIR.get_or_init(|| {
        let d = tempfile::tempdir().expect("temp dir");
        for c in CITIES {
            std::fs::copy(shipped(c), d.path().join(format!("{c}.osm.pbf"))).expect("copy");
        }
        d
    })
    .path()
}

fn params(seed: u64) -> GenerateParams {
    GenerateParams {
        networks: networks().to_path_buf(),
        train_graphs: 60,
        min_size: 10,
        max_size: 25,
        test_cities: vec!["aberdeen".into()],
        test_graphs: 10,
        test_buckets: vec![25, 50, 100],
        val_fraction: 0.1,
        seed,
    }
}

fn generate(p: &GenerateParams) -> marvin::Result<Dataset> {
    dataset::generate(p, &ProgressBar::hidden())
}

/// The dataset of seed 7, written once to a temp folder.
fn written() -> &'static (tempfile::TempDir, Dataset) {
    static DS: OnceLock<(tempfile::TempDir, Dataset)> = OnceLock::new();
    DS.get_or_init(|| {
        let ds = generate(&params(7)).expect("generation succeeds");
        let dir = tempfile::tempdir().expect("temp dir");
        dataset::write(dir.path(), &ds).expect("write");
        (dir, ds)
    })
}

fn ds() -> &'static Dataset {
    &written().1
}

fn dir() -> &'static Path {
    written().0.path()
}

fn reach(n: usize, edges: &[Edge], forward: bool) -> usize {
    let mut adj = vec![Vec::new(); n];
    for e in edges {
        let (a, b) = if forward {
            (e.from, e.to)
        } else {
            (e.to, e.from)
        };
        adj[a as usize].push(b as usize);
    }
    let mut seen = vec![false; n];
    seen[0] = true;
    let mut q = VecDeque::from([0usize]);
    let mut count = 1;
    while let Some(v) = q.pop_front() {
        for &w in &adj[v] {
            if !seen[w] {
                seen[w] = true;
                count += 1;
                q.push_back(w);
            }
        }
    }
    count
}

/// Plain textbook Dijkstra from one source, independent of the library's.
fn dijkstra(n: usize, edges: &[Edge], s: usize) -> Vec<f64> {
    #[derive(PartialEq)]
    struct E(f64, usize);
    impl Eq for E {}
    impl PartialOrd for E {
        fn partial_cmp(&self, o: &Self) -> Option<std::cmp::Ordering> {
            Some(self.cmp(o))
        }
    }
    impl Ord for E {
        fn cmp(&self, o: &Self) -> std::cmp::Ordering {
            o.0.total_cmp(&self.0)
        }
    }
    let mut d = vec![f64::INFINITY; n];
    d[s] = 0.0;
    let mut h = BinaryHeap::from([E(0.0, s)]);
    while let Some(E(du, u)) = h.pop() {
        if du > d[u] {
            continue;
        }
        for e in edges.iter().filter(|e| e.from as usize == u) {
            let v = e.to as usize;
            if du + e.weight_s < d[v] {
                d[v] = du + e.weight_s;
                h.push(E(d[v], v));
            }
        }
    }
    d
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-9 * a.abs().max(b.abs()).max(1.0)
}

/// Following next hops from i to j sums to D[i][j], for every pair.
fn assert_next_hop_reproduces(n: usize, edges: &[Edge], ap: &apsp::AllPairs) {
    let w: BTreeMap<(usize, usize), f64> = edges
        .iter()
        .map(|e| ((e.from as usize, e.to as usize), e.weight_s))
        .collect();
    for i in 0..n {
        assert_eq!(ap.next_hop[(i, i)] as usize, i);
        assert_eq!(ap.dist[(i, i)], 0.0);
        for j in 0..n {
            let p = apsp::path(&ap.next_hop, i, j).expect("a path exists");
            let t: f64 = p.windows(2).map(|s| w[&(s[0], s[1])]).sum();
            assert!(
                close(t, ap.dist[(i, j)]),
                "{i}->{j}: {t} vs {}",
                ap.dist[(i, j)]
            );
        }
    }
}

fn all_pairs_of(g: &GraphRecord) -> apsp::AllPairs {
    apsp::AllPairs {
        dist: g.dist_s.clone(),
        next_hop: g.next_hop.clone(),
    }
}

#[test]
fn generates_the_requested_counts() {
    let ds = ds();
    assert_eq!(ds.train.len(), 60);
    assert_eq!(
        ds.val.len(),
        7,
        "ceil(60 / 0.9) = 67 drawn, 7 of them for validation"
    );
    assert_eq!(ds.test.len(), 30);
    assert_eq!(ds.header.counts.train, 60);
    assert!(
        ds.header.warnings.iter().any(|w| w.contains("rome")),
        "tiny cities are reported: {:?}",
        ds.header.warnings
    );
    let ids: HashSet<u32> = ds.graphs().map(|g| g.id).collect();
    assert_eq!(ids.len(), ds.graphs().count());
    for g in ds.graphs() {
        g.check().expect("consistent shapes");
    }
}

#[test]
fn every_graph_is_strongly_connected_and_in_range() {
    for g in ds().graphs() {
        let n = g.len();
        assert_eq!(reach(n, &g.edges, true), n, "graph {} forward", g.id);
        assert_eq!(reach(n, &g.edges, false), n, "graph {} backward", g.id);
        let (lo, hi) = match g.bucket {
            None => (10, 25),
            Some(25) => (10, 25),
            Some(50) => (26, 50),
            Some(100) => (51, 100),
            Some(b) => panic!("unexpected bucket {b}"),
        };
        assert!((lo..=hi).contains(&n), "graph {} has {n} nodes", g.id);
        assert_eq!(g.split == Split::Test, g.bucket.is_some());
        let mut sorted = g.segment_ids.clone();
        sorted.sort_unstable();
        sorted.dedup();
        assert_eq!(sorted, g.segment_ids, "ascending, distinct segments");
    }
}

#[test]
fn all_pairs_matches_independent_dijkstra_and_next_hops() {
    for g in ds().graphs() {
        let n = g.len();
        for s in 0..n {
            for (t, d) in dijkstra(n, &g.edges, s).into_iter().enumerate() {
                assert!(close(d, g.dist_s[(s, t)]), "graph {} {s}->{t}", g.id);
            }
        }
        assert_next_hop_reproduces(n, &g.edges, &all_pairs_of(g));
    }
}

#[test]
fn stored_matrices_follow_their_definitions() {
    for g in ds().graphs() {
        let n = g.len();
        let cells = (n * n) as f64;
        // D is dist_s with the shortest cycles on its diagonal (docs/design.md §8).
        for i in 0..n {
            assert!(
                close(g.cycle_s[i], brute_force_cycle(g, i)),
                "graph {} cycle {i}",
                g.id
            );
            assert_eq!(g.dist_s[(i, i)], 0.0);
        }
        let mean = (g.dist_s.sum() + g.cycle_s.iter().sum::<f64>()) / cells;
        assert!(close(mean, g.dense_mean));
        let std = g.dense_std;
        for (i, j) in [(0, 0), (0, n - 1), (n - 1, n - 1)] {
            let d = if i == j {
                g.cycle_s[i]
            } else {
                g.dist_s[(i, j)]
            };
            assert!(close(g.dense_norm[(i, j)], (d - mean) / std));
        }
        let a_mean = g.dense_norm.iter().sum::<f64>() / cells;
        let a_var = g.dense_norm.iter().map(|a| a * a).sum::<f64>() / cells - a_mean * a_mean;
        assert!(a_mean.abs() < 1e-9 && (a_var - 1.0).abs() < 1e-9);
        let edges = g.edges.len() as f64;
        let col = |k: usize| g.features.column(k).sum();
        assert_eq!(col(2), edges);
        assert_eq!(col(3), edges);
        let wsum: f64 = g.edges.iter().map(|e| e.weight_s).sum();
        assert!(close(col(0), wsum) && close(col(1), wsum));
        for e in &g.edges {
            assert!(close(e.weight_s, g.free_flow_s[e.to as usize]));
        }
        for v in 0..n {
            assert!(close(g.free_flow_s[v], g.lengths_m[v] / g.speeds_mps[v]));
            assert!(g.segment_keys[v].contains('_'));
        }
    }
}

#[test]
fn floyd_warshall_equals_parallel_dijkstra_on_real_graphs() {
    let city = City::load(&shipped("moscow")).expect("moscow imports");
    let mut buf = sampler::Buffers::new(city.index.len());
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let draw = (0..200)
        .find_map(|_| sampler::draw(&city.index, 110, 130, &mut rng, &mut buf))
        .expect("moscow has a strongly connected subgraph of 110..130 segments");
    let edges = induced(&city.index, &draw.nodes);
    let n = draw.nodes.len();
    compare_methods(n, &edges);

    // The whole SCC of aberdeen (213 segments) is above the Floyd–Warshall threshold.
    let city = City::load(&shipped("aberdeen")).expect("aberdeen imports");
    let all: Vec<u32> = (0..city.index.len() as u32).collect();
    assert!(all.len() > apsp::FLOYD_WARSHALL_MAX_N);
    compare_methods(all.len(), &induced(&city.index, &all));
}

fn induced(index: &CityIndex, nodes: &[u32]) -> Vec<Edge> {
    let mut edges = Vec::new();
    for (i, &u) in nodes.iter().enumerate() {
        for &(v, w) in &index.out[u as usize] {
            if let Ok(j) = nodes.binary_search(&v) {
                edges.push(Edge {
                    from: i as u32,
                    to: j as u32,
                    weight_s: w,
                });
            }
        }
    }
    edges
}

fn compare_methods(n: usize, edges: &[Edge]) {
    let fw = apsp::all_pairs(n, edges, Method::FloydWarshall);
    let dj = apsp::all_pairs(n, edges, Method::Dijkstra);
    let auto = apsp::all_pairs(n, edges, Method::Auto);
    assert_eq!(
        auto,
        if n <= apsp::FLOYD_WARSHALL_MAX_N {
            fw.clone()
        } else {
            dj.clone()
        }
    );
    for i in 0..n {
        for j in 0..n {
            assert!(close(fw.dist[(i, j)], dj.dist[(i, j)]), "{i}->{j}");
            assert!(fw.dist[(i, j)].is_finite());
        }
    }
    assert_next_hop_reproduces(n, edges, &fw);
    assert_next_hop_reproduces(n, edges, &dj);
}

fn file_bytes(dir: &Path) -> Vec<Vec<u8>> {
    Split::ALL
        .iter()
        .map(|&s| std::fs::read(split_file(dir, s)).expect("split file"))
        .collect()
}

#[test]
fn same_seed_gives_identical_files_whatever_the_threads() {
    let again = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .expect("pool")
        .install(|| generate(&params(7)))
        .expect("generation succeeds");
    let d2 = tempfile::tempdir().expect("temp dir");
    dataset::write(d2.path(), &again).expect("write");
    assert_eq!(file_bytes(dir()), file_bytes(d2.path()));
    assert_eq!(
        std::fs::read(dir().join("manifest.json")).expect("manifest"),
        std::fs::read(d2.path().join("manifest.json")).expect("manifest")
    );

    let other = generate(&params(8)).expect("generation succeeds");
    let d3 = tempfile::tempdir().expect("temp dir");
    dataset::write(d3.path(), &other).expect("write");
    assert_ne!(file_bytes(dir())[0], file_bytes(d3.path())[0]);
}

#[test]
fn files_round_trip_and_splits_keep_cities_apart() {
    let back = dataset::read(dir()).expect("reads back");
    assert_eq!(&back, ds());
    let test_cities: HashSet<&str> = back.test.iter().map(|g| g.city.as_str()).collect();
    assert_eq!(test_cities, HashSet::from(["aberdeen"]));
    for g in back.train.iter().chain(&back.val) {
        assert!(
            !test_cities.contains(g.city.as_str()),
            "graph {} from {}",
            g.id,
            g.city
        );
    }
    for c in &back.header.cities {
        assert_eq!(c.role == Role::Test, c.name == "aberdeen");
        if c.role == Role::Train {
            assert_eq!(c.test, 0);
        } else {
            assert_eq!(c.train + c.val, 0);
        }
    }
    let st = dataset::stats::compute(&back);
    let total = |s: Split| st.totals.iter().find(|r| r.split == s).map(|r| r.graphs);
    assert_eq!(total(Split::Train), Some(60));
    assert_eq!(total(Split::Test), Some(30));
    assert!(dataset::stats::table(&st).contains("aberdeen"));
}

#[test]
fn reader_refuses_other_versions_and_other_files() {
    let src = split_file(dir(), Split::Test);
    let mut bytes = std::fs::read(&src).expect("test.bin");
    bytes[8..12].copy_from_slice(&99u32.to_le_bytes());
    let d = tempfile::tempdir().expect("temp dir");
    let bad = d.path().join("test.bin");
    std::fs::write(&bad, &bytes).expect("write");
    let e = dataset::format::read_file(&bad)
        .expect_err("version 99 is refused")
        .to_string();
    assert!(e.contains("test.bin"), "{e}");
    assert!(
        e.contains("99") && e.contains(&format!("version {FORMAT_VERSION}")),
        "{e}"
    );

    std::fs::write(&bad, b"PK\x03\x04 not a dataset").expect("write");
    let e = dataset::format::read_file(&bad)
        .expect_err("refused")
        .to_string();
    assert!(e.contains("not a marvin dataset"), "{e}");

    // A truncated file is reported, not a panic.
    std::fs::write(&bad, &std::fs::read(&src).expect("test.bin")[..200]).expect("write");
    let e = dataset::format::read_file(&bad)
        .expect_err("refused")
        .to_string();
    assert!(e.contains("corrupt"), "{e}");
}

/// A copy of the written dataset folder to damage.
fn copy_of_dataset() -> tempfile::TempDir {
    let d = tempfile::tempdir().expect("temp dir");
    for f in ["train.bin", "val.bin", "test.bin", "manifest.json"] {
        std::fs::copy(dir().join(f), d.path().join(f)).expect("copy");
    }
    d
}

/// Random 3-byte corruptions of `val.bin` (without checksums most of them read without
/// complaint, some changing travel times silently) are all refused, naming the file.
#[test]
fn corrupt_files_are_refused() {
    let d = copy_of_dataset();
    let val = d.path().join("val.bin");
    let good = std::fs::read(&val).expect("val.bin");
    let mut rng = ChaCha8Rng::seed_from_u64(17);
    for _ in 0..60 {
        let mut bytes = good.clone();
        for _ in 0..3 {
            let i = rand::Rng::random_range(&mut rng, 0..bytes.len());
            bytes[i] ^= rand::Rng::random_range(&mut rng, 1..=255u8);
        }
        std::fs::write(&val, &bytes).expect("write");
        let e = dataset::read(d.path())
            .expect_err("corruption is refused")
            .to_string();
        assert!(e.contains("val.bin") && e.contains("corrupt"), "{e}");
        assert!(dataset::read_split(d.path(), Split::Val).is_err());
    }
    std::fs::write(&val, &good).expect("restore");
    assert_eq!(&dataset::read(d.path()).expect("intact again"), ds());
}

/// Readers trust only what `manifest.json` vouches for: a folder without one (a generation that
/// did not finish) or with a garbage one is refused.
#[test]
fn a_folder_without_a_valid_manifest_is_refused() {
    let d = copy_of_dataset();
    let m = d.path().join("manifest.json");
    std::fs::write(&m, b"{ not json").expect("write");
    let e = dataset::read(d.path()).expect_err("garbage").to_string();
    assert!(e.contains("manifest.json"), "{e}");
    std::fs::remove_file(&m).expect("remove");
    let e = dataset::read(d.path()).expect_err("missing").to_string();
    assert!(
        e.contains("manifest.json") && e.contains("not a complete dataset"),
        "{e}"
    );
    // A manifest of an older marvin (no checksums) asks for a regeneration.
    let mut old: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir().join("manifest.json")).expect("read"))
            .expect("json");
    for f in old["files"].as_array_mut().expect("files") {
        f[1].as_object_mut().expect("entry").remove("checksum");
    }
    std::fs::write(&m, serde_json::to_vec(&old).expect("json")).expect("write");
    let e = dataset::read(d.path())
        .expect_err("no checksums")
        .to_string();
    assert!(e.contains("regenerate"), "{e}");
}

/// A regeneration over an existing dataset is written beside it and
/// swapped in whole: what the folder held before (the old files, an imitation cache) is gone
/// only once the new dataset is complete, and no partial folder is left behind, also not one
/// that a killed writer left.
#[test]
fn a_regeneration_replaces_the_folder_whole() {
    let parent = tempfile::tempdir().expect("temp dir");
    let target = parent.path().join("data");
    dataset::write(&target, ds()).expect("first write");
    std::fs::write(target.join("il-cache-0-paper.bin"), b"stale").expect("cache");
    // What a writer killed mid-way leaves: a partial folder named after a pid that is gone.
    let dead = parent.path().join(".data.partial-999999999");
    std::fs::create_dir_all(&dead).expect("partial");
    let other = generate(&params(8)).expect("generation succeeds");
    let before = dataset::identity(&target).expect("identity");
    dataset::write(&target, &other).expect("second write");
    assert_eq!(&dataset::read(&target).expect("reads"), &other);
    assert_ne!(dataset::identity(&target).expect("identity"), before);
    assert!(
        !target.join("il-cache-0-paper.bin").exists(),
        "a stale cache survived"
    );
    let left: Vec<String> = std::fs::read_dir(parent.path())
        .expect("list")
        .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(left, ["data"], "left behind: {left:?}");
}

/// Through the binary: `dataset generate` killed at any moment while it
/// regenerates over an existing dataset leaves a folder that reads as the old dataset or the new
/// one, never a mix and never nothing.
#[test]
fn a_killed_regeneration_keeps_a_whole_dataset() {
    let parent = tempfile::tempdir().expect("temp dir");
    let target = parent.path().join("data");
    dataset::write(&target, ds()).expect("first write");
    let old = dataset::identity(&target).expect("identity");
    let exe = env!("CARGO_BIN_EXE_marvin");
    let generate = |seed: u64| {
        std::process::Command::new(exe)
            .args(["dataset", "generate", "--out"])
            .arg(&target)
            .arg("--networks")
            .arg(networks())
            .args(["--train-graphs", "300", "--test-cities", "aberdeen"])
            .args(["--test-graphs", "20", "--seed", &seed.to_string()])
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .expect("marvin starts")
    };
    // A whole run first, to place the kills: the files are written at the end.
    let t = std::time::Instant::now();
    assert!(generate(1).wait().expect("runs").success());
    let full = t.elapsed();
    dataset::write(&target, ds()).expect("back to the first dataset");
    let mut outcomes = Vec::new();
    let shares = [0.5, 0.8, 0.9, 0.93, 0.96, 0.98, 0.99, 1.0, 1.02, 1.05];
    for (k, share) in shares.into_iter().enumerate() {
        let mut child = generate(10 + k as u64);
        std::thread::sleep(full.mul_f64(share));
        let _ = child.kill();
        let _ = child.wait();
        let ds = dataset::read(&target).expect("the folder still holds a whole dataset");
        assert!(!ds.train.is_empty());
        let id = dataset::identity(&target).expect("identity");
        outcomes.push(if id == old { "old" } else { "new" });
    }
    println!("after each kill: {outcomes:?}");
}

#[test]
fn reference_export_round_trips_its_keys() {
    let out = tempfile::tempdir().expect("temp dir");
    let n = reference::export(ds(), out.path()).expect("export");
    assert_eq!(n, ds().graphs().count());
    let manifest: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(out.path().join("marvin/data/marvin-ref.json"))
            .expect("version file"),
    )
    .expect("valid JSON");
    assert_eq!(
        manifest,
        serde_json::json!({"format": "marvin-ref", "version": reference::REF_VERSION, "graphs": n})
    );
    assert_eq!(reference::REF_VERSION, 2);
    const KEYS: [&str; 9] = [
        "points",
        "speeds",
        "adj",
        "transition_matrix",
        "norm_trans",
        "pred",
        "dense",
        "actual_distance",
        "dense_norm",
    ];
    for g in ds().graphs() {
        let path = reference::graph_file(out.path(), g);
        assert!(path.starts_with(out.path().join("marvin/data")));
        assert_eq!(
            path.file_name().and_then(|f| f.to_str()),
            Some(format!("{}_{}.json", g.n, g.id).as_str())
        );
        let text = std::fs::read_to_string(&path).expect("exported file");
        let v: serde_json::Value = serde_json::from_str(&text).expect("valid JSON");
        let obj = v.as_object().expect("an object");
        assert_eq!(obj.len(), KEYS.len());
        let n = g.len();
        for k in KEYS {
            let a = obj
                .get(k)
                .and_then(|x| x.as_array())
                .unwrap_or_else(|| panic!("{k}"));
            assert_eq!(a.len(), n, "{k}");
            let width = match k {
                "points" => Some(2),
                "speeds" => None,
                _ => Some(n),
            };
            if let Some(w) = width {
                assert!(
                    a.iter().all(|r| r.as_array().map(Vec::len) == Some(w)),
                    "{k}"
                );
            }
        }
        // serde_json parses floats to within an ulp or so (exact parsing needs its
        // `float_roundtrip` feature), so values are compared with a tolerance.
        let r: RefGraph = serde_json::from_value(v).expect("reads as RefGraph");
        for (a, b) in r.points.iter().zip(&g.positions) {
            assert!(close(a[0], b[0]) && close(a[1], b[1]));
        }
        for (a, b) in r.speeds.iter().zip(&g.speeds_mps) {
            assert!(close(*a, *b));
        }
        for i in 0..n {
            let row_sum: f64 = r.norm_trans[i].iter().sum();
            assert!(close(row_sum, 1.0));
        }
    }
}

/// The shortest cycle through node i by brute force: a self-loop (some segments end where they
/// start), or out to some k and back.
fn brute_force_cycle(g: &GraphRecord, i: usize) -> f64 {
    let self_loop = g
        .edges
        .iter()
        .find(|e| e.from as usize == i && e.to as usize == i)
        .map_or(f64::INFINITY, |e| e.weight_s);
    (0..g.len())
        .filter(|&k| k != i)
        .map(|k| g.dist_s[(i, k)] + g.dist_s[(k, i)])
        .fold(self_loop, f64::min)
}

/// Each key of the reference export against the original's `ProcessedGraph` (see
/// `dataset::reference`): W = the dataset's edge weights (free-flow seconds to drive the target),
/// `adj` = W / max(W), `transition_matrix` = 0/1 adjacency i -> j, `dense` = D / max(W) with the
/// shortest cycle on the diagonal, `actual_distance` = dense * max(W) in W's seconds, `pred` the
/// next hops (first hop of the cycle on the diagonal), `dense_norm` torch's z-score of `dense`.
#[test]
fn reference_export_matches_the_original_definitions() {
    let out = tempfile::tempdir().expect("temp dir");
    reference::export(ds(), out.path()).expect("export");
    let mut asymmetric = 0;
    for g in ds().graphs() {
        let text = std::fs::read_to_string(reference::graph_file(out.path(), g)).expect("file");
        let r: RefGraph = serde_json::from_str(&text).expect("reads as RefGraph");
        let n = g.len();
        let weight = |i: usize, j: usize| {
            g.edges
                .iter()
                .find(|e| e.from as usize == i && e.to as usize == j)
                .map(|e| e.weight_s)
        };
        let max_w = g.edges.iter().map(|e| e.weight_s).fold(0.0, f64::max);
        assert!(max_w > 0.0);
        for e in &g.edges {
            // The weight of i -> j is the free-flow time of j (what the environment charges).
            assert!(close(e.weight_s, g.free_flow_s[e.to as usize]));
        }
        let cycle = |i: usize| brute_force_cycle(g, i);
        let max_actual = r
            .actual_distance
            .iter()
            .flatten()
            .fold(0.0, |a, &b| f64::max(a, b));
        let max_dense = r.dense.iter().flatten().fold(0.0, |a, &b| f64::max(a, b));
        // The original's `solution_matrix = adj * actual_distance.max() / dense.max()` must be W.
        let scale = max_actual / max_dense;
        assert!(
            close(scale, max_w),
            "graph {}: {scale} vs max W {max_w}",
            g.id
        );
        let mut ones = 0;
        let mut top = 0;
        for i in 0..n {
            for j in 0..n {
                let w = weight(i, j);
                assert!(
                    close(r.adj[i][j], w.map_or(0.0, |w| w / max_w)),
                    "adj[{i}][{j}] of graph {}",
                    g.id
                );
                top += usize::from(close(r.adj[i][j], 1.0));
                assert!(close(r.adj[i][j] * scale, w.unwrap_or(0.0)));
                let t = r.transition_matrix[i][j];
                assert!(t == 0.0 || t == 1.0);
                assert_eq!(t, if w.is_some() { 1.0 } else { 0.0 }, "direction i -> j");
                ones += usize::from(t == 1.0);
                let want = if i == j { cycle(i) } else { g.dist_s[(i, j)] };
                assert!(want > 0.0 && want.is_finite());
                assert!(
                    close(r.actual_distance[i][j], want),
                    "actual_distance[{i}][{j}] of graph {}: {} vs {want} s",
                    g.id,
                    r.actual_distance[i][j]
                );
                assert!(close(r.dense[i][j], want / max_w));
                assert!(close(r.dense[i][j] * max_w, r.actual_distance[i][j]));
                if i != j {
                    assert_eq!(r.pred[i][j], g.next_hop[(i, j)]);
                }
                // Walking the next hops as the original's trainers do (at least one hop) costs
                // actual_distance, hop by hop.
                let (mut pos, mut walked, mut hops) = (i, 0.0, 0);
                loop {
                    let next = r.pred[pos][j] as usize;
                    walked += weight(pos, next).expect("a next hop follows an edge");
                    assert!(close(
                        r.actual_distance[pos][next],
                        weight(pos, next).unwrap()
                    ));
                    pos = next;
                    hops += 1;
                    assert!(hops <= n, "pred does not lead from {i} to {j}");
                    if pos == j {
                        break;
                    }
                }
                assert!(close(walked, r.actual_distance[i][j]));
            }
        }
        assert_eq!(ones, g.edges.len());
        assert!(top >= 1);
        asymmetric += usize::from(
            g.edges
                .iter()
                .any(|e| weight(e.to as usize, e.from as usize).is_none()),
        );
        // torch's (dense - dense.mean()) / (1e-5 + dense.std()), unbiased std over n² entries.
        let all: Vec<f64> = r.dense.iter().flatten().copied().collect();
        let m = all.iter().sum::<f64>() / all.len() as f64;
        let sd = (all.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (all.len() - 1) as f64).sqrt();
        for i in 0..n {
            for j in 0..n {
                let want = (r.dense[i][j] - m) / (1e-5 + sd);
                assert!((r.dense_norm[i][j] - want).abs() < 1e-9);
            }
        }
    }
    // Transitions without their reverse exist, so a transposed matrix would fail above.
    assert!(asymmetric > 0);
}

#[test]
fn json_export_and_show_work() {
    let out = tempfile::tempdir().expect("temp dir");
    let file = out.path().join("test.json");
    let n = dataset::format::export_json(ds(), Some(Split::Test), &file).expect("export");
    assert_eq!(n, 30);
    let v: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&file).expect("json")).expect("valid JSON");
    assert_eq!(v["graphs"].as_array().map(Vec::len), Some(30));
    assert_eq!(v["header"]["format_version"], FORMAT_VERSION);

    let g = &ds().test[0];
    let city = City::load(&shipped(&g.city)).expect("imports");
    let spec = dataset::show::graph_map(g, &city.graph, Some(300.0), 600).expect("map");
    assert!(
        spec.lines.len() > g.len(),
        "the city is drawn under the graph"
    );
    assert!(spec.markers.len() >= g.len());
    let png = out.path().join("g.png");
    marvin::viz::map::render(&spec, &png, marvin::viz::map::ImageFormat::Png).expect("render");
    assert!(std::fs::metadata(&png).expect("png").len() > 1000);
}

#[test]
fn bad_input_gives_clear_errors() {
    let err = |p: GenerateParams| match generate(&p) {
        Ok(_) => panic!("{p:?} must fail"),
        Err(e) => e.to_string(),
    };

    let mut p = params(1);
    p.test_cities = vec!["atlantis".into()];
    let e = err(p);
    assert!(
        e.contains("atlantis") && e.contains("aberdeen") && e.contains("bautzen"),
        "{e}"
    );

    let empty = tempfile::tempdir().expect("temp dir");
    let mut p = params(1);
    p.networks = empty.path().to_path_buf();
    assert!(err(p).contains("no *.osm.pbf"));

    let mut p = params(1);
    p.networks = empty.path().join("missing");
    assert!(err(p).contains("missing"));

    let mut p = params(1);
    (p.min_size, p.max_size) = (400, 500);
    let e = err(p);
    assert!(e.contains("400..=500") && e.contains("0 of"), "{e}");

    // Bautzen's SCC has 47 segments: no graph of 51..=100.
    let mut p = params(1);
    p.test_cities = vec!["bautzen".into()];
    let e = err(p);
    assert!(
        e.contains("test bucket 51..=100") && e.contains("bautzen 47"),
        "{e}"
    );

    let mut p = params(1);
    (p.min_size, p.max_size) = (30, 20);
    assert!(err(p).contains("larger than"));

    let mut p = params(1);
    p.train_graphs = 0;
    assert!(err(p).contains("--train-graphs"));

    let mut p = params(1);
    p.test_graphs = 0;
    assert!(err(p).contains("--test-graphs"));

    let mut p = params(1);
    p.val_fraction = 1.0;
    assert!(err(p).contains("--val-fraction"));

    // An unreadable extract is named.
    let broken = tempfile::tempdir().expect("temp dir");
    std::fs::copy(shipped("bautzen"), broken.path().join("bautzen.osm.pbf")).expect("copy");
    std::fs::write(broken.path().join("junk.osm.pbf"), b"not a pbf at all").expect("write");
    let mut p = params(1);
    p.networks = broken.path().to_path_buf();
    p.test_cities = vec!["bautzen".into()];
    assert!(err(p).contains("junk.osm.pbf"));
}

#[test]
fn cli_generate_stats_and_errors() {
    let exe = env!("CARGO_BIN_EXE_marvin");
    let out = tempfile::tempdir().expect("temp dir");
    let ds_dir = out.path().join("ds");
    let st = std::process::Command::new(exe)
        .args(["dataset", "generate", "--networks"])
        .arg(networks())
        .arg("--out")
        .arg(&ds_dir)
        .args([
            "--train-graphs",
            "20",
            "--test-cities",
            "aberdeen",
            "--test-graphs",
            "3",
        ])
        .output()
        .expect("runs");
    assert!(
        st.status.success(),
        "{}",
        String::from_utf8_lossy(&st.stderr)
    );
    assert!(ds_dir.join("manifest.json").is_file());
    let stats = std::process::Command::new(exe)
        .args(["dataset", "stats"])
        .arg(&ds_dir)
        .output()
        .expect("runs");
    let text = String::from_utf8_lossy(&stats.stdout);
    assert!(
        stats.status.success() && text.contains("test<=100") && text.contains("all"),
        "{text}"
    );

    let bad = std::process::Command::new(exe)
        .args(["dataset", "generate", "--out"])
        .arg(out.path().join("x"))
        .args(["--min-size", "30", "--max-size", "20"])
        .output()
        .expect("runs");
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("larger than --max-size"));
}
