//! How the binary finds its project (the shipped weights) from any current folder, and how the
//! long commands report progress when nobody watches a terminal.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// `marvin ARGS` in `cwd` with none of the project's environment variables set, its stderr a
/// pipe (not a terminal).
fn marvin(cwd: &Path, args: &[&str], env: &[(&str, &str)]) -> Output {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_marvin"));
    cmd.current_dir(cwd).args(args);
    for var in ["MARVIN_MODELS", "MARVIN_HOME", "MARVIN_VENV"] {
        cmd.env_remove(var);
    }
    for (k, v) in env {
        cmd.env(k, v);
    }
    cmd.output().expect("marvin runs")
}

fn text(bytes: &[u8]) -> String {
    String::from_utf8_lossy(bytes).into_owned()
}

/// From a scratch folder outside the repository, a learned policy's default weights are found
/// in the models/ of the checkout the binary belongs to.
#[test]
fn run_finds_the_shipped_weights_from_any_folder() {
    let scratch = tempfile::tempdir().expect("tempdir");
    let scenario = repo().join("scenarios/bautzen.toml");
    let scenario = scenario.to_str().expect("utf-8 path");
    let args = [
        "run",
        scenario,
        "--traffic",
        "macro",
        "--policy",
        "marvin-rl",
        "--out",
        "r",
    ];
    let o = marvin(scratch.path(), &args, &[]);
    assert!(o.status.success(), "{}", text(&o.stderr));
    let summary = std::fs::read_to_string(scratch.path().join("r/summary.json")).expect("summary");
    let summary: serde_json::Value = serde_json::from_str(&summary).expect("json");
    let weights = summary["weights"].as_str().expect("weights named");
    assert!(
        Path::new(weights).starts_with(repo().join("models")),
        "weights {weights} are not the shipped ones"
    );

    // A models folder that is not there: the error names each file it looked for and the
    // ways to get one, and no result is written.
    let o = marvin(
        scratch.path(),
        &args.map(|a| if a == "r" { "r2" } else { a }),
        &[("MARVIN_MODELS", "/nonexistent")],
    );
    assert_eq!(o.status.code(), Some(1));
    let e = text(&o.stderr);
    for part in [
        "/nonexistent/paper/marvin-rl.safetensors, then /nonexistent/marvin-rl.safetensors",
        "$MARVIN_MODELS",
        "--models DIR",
        "--weights FILE",
        "marvin train",
    ] {
        assert!(e.contains(part), "no {part:?} in: {e}");
    }
    assert!(!scratch.path().join("r2").exists());

    // --models wins over the variable.
    let models = repo().join("models");
    let mut with_models = args.map(|a| if a == "r" { "r3" } else { a }).to_vec();
    with_models.extend(["--models", models.to_str().expect("utf-8 path")]);
    let o = marvin(
        scratch.path(),
        &with_models,
        &[("MARVIN_MODELS", "/nonexistent")],
    );
    assert!(o.status.success(), "{}", text(&o.stderr));
}

/// `marvin train` with its stderr piped writes progress lines (where it is and how long it
/// took); with --quiet it writes none.
#[test]
fn train_talks_on_a_pipe_unless_quiet() {
    let scratch = tempfile::tempdir().expect("tempdir");
    let nets = scratch.path().join("nets");
    std::fs::create_dir(&nets).expect("mkdir");
    let ds = scratch.path().join("ds");
    common::tiny_dataset(&nets, &ds);
    let ds = ds.to_str().expect("utf-8 path");
    let train = |out: &str, quiet: bool| {
        let mut args = vec!["train", "--mode", "il", "--dataset", ds, "--out", out];
        args.extend(["--epochs", "3", "--batch", "2", "--val-episodes", "0"]);
        if quiet {
            args.push("--quiet");
        }
        marvin(scratch.path(), &args, &[])
    };
    let o = train("loud", false);
    assert!(o.status.success(), "{}", text(&o.stderr));
    let e = text(&o.stderr);
    let lines: Vec<&str> = e.lines().filter(|l| l.contains(" elapsed")).collect();
    assert!(
        lines.iter().any(|l| l.starts_with("3/3 (100%)")),
        "no line for the last epoch in: {e}"
    );
    let o = train("quiet", true);
    assert!(o.status.success(), "{}", text(&o.stderr));
    let e = text(&o.stderr);
    assert!(!e.contains(" elapsed"), "progress despite --quiet: {e}");
    assert!(Path::new(&scratch.path().join("quiet/best.safetensors")).is_file());
}
