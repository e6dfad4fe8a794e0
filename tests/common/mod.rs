//! Helpers shared by several test binaries.

use indicatif::ProgressBar;
use marvin::dataset::{self, GenerateParams};
use std::path::Path;

/// A tiny dataset in `out` from three shipped extracts copied into `nets`: 16 training graphs
/// of at most 14 segments, 4 test graphs of the held-out Aberdeen.
#[allow(dead_code)] // not every test binary that shares this module needs it
pub fn tiny_dataset(nets: &Path, out: &Path) {
    tiny_dataset_seeded(nets, out, 5);
}

/// [`tiny_dataset`] drawn with another seed: the same sizes, other graphs.
#[allow(dead_code)] // not every test binary that shares this module needs it
pub fn tiny_dataset_seeded(nets: &Path, out: &Path, seed: u64) {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("networks");
    for c in ["bautzen", "nuremberg-laufamholz", "aberdeen"] {
        std::fs::copy(
            src.join(format!("{c}.osm.pbf")),
            nets.join(format!("{c}.osm.pbf")),
        )
        .expect("copy");
    }
    let params = GenerateParams {
        networks: nets.to_path_buf(),
        train_graphs: 16,
        max_size: 14,
        test_cities: vec!["aberdeen".into()],
        test_graphs: 4,
        test_buckets: vec![25],
        seed,
        ..GenerateParams::default()
    };
    let ds = dataset::generate(&params, &ProgressBar::hidden()).expect("generates");
    dataset::write(out, &ds).expect("writes");
}

/// Runs the `marvin` binary with SUMO's venv where the project keeps it.
#[allow(dead_code)] // not every test binary that shares this module needs it
pub fn marvin(args: &[&str]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_marvin"))
        .args(args)
        .env("MARVIN_VENV", marvin::project::venv().path)
        .output()
        .expect("run marvin")
}
