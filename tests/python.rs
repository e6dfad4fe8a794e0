//! The Python package's tests (python/tests, pytest) run from `cargo test`: the environments,
//! the parity of episodes driven from Python with `marvin eval`, the errors, VecEnv and the
//! example. They need the package installed into the project's venv
//! (`./scripts/setup-sumo.sh` does it, or `.venv/bin/pip install ./python`).
//!
//! They run with the `sumo` feature only: some compare a SUMO run from Python with `marvin run
//! --traffic sumo`, which a CLI built without the feature cannot run (the package itself does
//! not depend on the CLI's features; the default-features test run covers it).
#![cfg(feature = "sumo")]

use std::path::Path;
use std::process::Command;

#[test]
fn python_package_tests_pass() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let venv = std::env::var_os("MARVIN_VENV").map_or_else(|| root.join(".venv"), Into::into);
    let python = venv.join("bin").join("python");
    let probe = Command::new(&python)
        .args(["-c", "import marvin._marvin, pettingzoo, gymnasium, pytest"])
        .output();
    let installed = probe.as_ref().is_ok_and(|o| o.status.success());
    assert!(
        installed,
        "the Python package marvin is not installed in {}: run ./scripts/setup-sumo.sh, or \
         `{} -m pip install pettingzoo gymnasium pytest ./python` ({})",
        venv.display(),
        python.display(),
        probe.map_or_else(
            |e| e.to_string(),
            |o| String::from_utf8_lossy(&o.stderr).trim().to_string()
        )
    );
    let status = Command::new(&python)
        .args([
            "-m",
            "pytest",
            "-q",
            "-p",
            "no:cacheprovider",
            "python/tests",
        ])
        .env("MARVIN_BIN", env!("CARGO_BIN_EXE_marvin"))
        .current_dir(root)
        .status()
        .expect("pytest starts");
    assert!(status.success(), "python/tests failed (output above)");
}
