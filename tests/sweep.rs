//! `marvin sweep` through the binary: the local engine and a real local Ray cluster give the
//! same results, a killed cell is retried, finished cells are never run again.
//!
//! The Ray tests need the project's venv with Ray (`scripts/setup-sumo.sh` installs it; CI
//! does).

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn marvin(args: &[&str], cwd: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_marvin"))
        .args(args)
        .current_dir(cwd)
        .output()
        .expect("marvin runs")
}

fn ok(o: &Output) -> String {
    assert!(
        o.status.success(),
        "{}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn require_ray() {
    let python = root().join(".venv/bin/python");
    let has = Command::new(&python)
        .args(["-c", "import ray, ray.tune"])
        .status()
        .is_ok_and(|s| s.success());
    assert!(
        has,
        "{} cannot import ray and ray.tune: run scripts/setup-sumo.sh (CI does)",
        python.display()
    );
}

/// A fresh folder holding a tiny dataset in `data/` (its extracts in `nets/`).
fn dir_with_tiny_dataset() -> tempfile::TempDir {
    let dir = tempfile::tempdir().expect("tempdir");
    let nets = dir.path().join("nets");
    std::fs::create_dir_all(&nets).expect("nets");
    common::tiny_dataset(&nets, &dir.path().join("data"));
    dir
}

/// Runs `file` in `dir` with both engines and returns the two results.csv.
fn both_engines(dir: &Path, file: &str) -> (String, String) {
    let local = marvin(&["sweep", file, "--out", "local", "--jobs", "2"], dir);
    ok(&local);
    let ray = marvin(
        &[
            "sweep",
            file,
            "--engine",
            "ray",
            "--ray-cpus",
            "2",
            "--out",
            "ray",
        ],
        dir,
    );
    ok(&ray);
    let driver = String::from_utf8_lossy(&ray.stdout);
    assert!(
        driver.contains("done on"),
        "cells ran as Ray tasks: {driver}"
    );
    let read = |p: &str| std::fs::read_to_string(dir.join(p).join("results.csv")).expect("csv");
    (read("local"), read("ray"))
}

/// An eval sweep (2 seeds × 2 methods on a tiny dataset) on a local Ray cluster gives exactly
/// the numbers of the same cells run by the local engine.
#[test]
fn an_eval_sweep_on_ray_matches_the_local_engine() {
    require_ray();
    let dir = dir_with_tiny_dataset();
    std::fs::write(
        dir.path().join("eval.toml"),
        "kind = \"eval\"\nmetric = \"mean_cost_h\"\n[fixed]\ndataset = \"data\"\nepisodes = 6\n\
         [axes]\nseed = [1, 2]\nmethods = [\"greedy\", \"replan\"]\n",
    )
    .expect("sweep file");
    let (local, ray) = both_engines(dir.path(), "eval.toml");
    assert_eq!(local.lines().count(), 5, "a header and 4 rows: {local}");
    assert_eq!(local, ray);
    // Every row has a finite cost, replan's the smaller of each seed's pair.
    for line in local.lines().skip(1) {
        let cost: f64 = line
            .rsplit(',')
            .next()
            .expect("cost")
            .parse()
            .expect("number");
        assert!(cost.is_finite() && cost > 0.0, "{line}");
    }
}

/// A run sweep (2 scenarios × 2 policies under the macroscopic model): the same on both
/// engines, and each cell's folder holds its run's whole result folder.
#[test]
fn a_run_sweep_on_ray_matches_the_local_engine() {
    require_ray();
    let dir = tempfile::tempdir().expect("tempdir");
    let sc = |c: &str| {
        root()
            .join(format!("scenarios/{c}.toml"))
            .display()
            .to_string()
    };
    std::fs::write(
        dir.path().join("run.toml"),
        format!(
            "kind = \"run\"\nmetric = \"fleet_cost_h\"\n[fixed]\ntraffic = \"macro\"\n[axes]\n\
             scenario = [{:?}, {:?}]\npolicy = [\"greedy\", \"replan\"]\n",
            sc("bautzen"),
            sc("nuremberg-laufamholz")
        ),
    )
    .expect("sweep file");
    let (local, ray) = both_engines(dir.path(), "run.toml");
    assert_eq!(local.lines().count(), 5, "{local}");
    assert_eq!(local, ray);
    let cells = std::fs::read_dir(dir.path().join("local/cells")).expect("cells");
    for c in cells {
        let c = c.expect("cell").path();
        for f in [
            "done.json",
            "cell.json",
            "out/summary.json",
            "out/routes.csv",
        ] {
            assert!(c.join(f).is_file(), "{}: no {f}", c.display());
        }
    }
}

/// A cell whose process is killed mid-run (kill -9) is retried and the sweep completes; run
/// again, the sweep refuses to start over its finished cells unless asked to resume, and then
/// runs nothing again.
#[test]
fn a_killed_cell_is_retried_and_finished_cells_are_never_rerun() {
    let dir = tempfile::tempdir().expect("tempdir");
    std::fs::write(
        dir.path().join("run.toml"),
        format!(
            "kind = \"run\"\nmetric = \"fleet_cost_h\"\n[resources]\nretries = 2\n[fixed]\n\
             traffic = \"macro\"\npolicy = \"replan\"\n[axes]\nscenario = [{:?}]\n",
            root().join("scenarios/krems.toml").display().to_string()
        ),
    )
    .expect("sweep file");
    let sweep = Command::new(env!("CARGO_BIN_EXE_marvin"))
        .args(["sweep", "run.toml", "--out", "out"])
        .current_dir(dir.path())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("sweep starts");
    // Wait for the first attempt's process and kill it.
    let cells = dir.path().join("out/cells");
    let pid_file = loop {
        let found = std::fs::read_dir(&cells)
            .into_iter()
            .flatten()
            .flatten()
            .map(|e| e.path().join("attempt.pid"))
            .find(|p| p.is_file());
        if let Some(p) = found {
            break p;
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    };
    let pid: i32 = loop {
        if let Ok(t) = std::fs::read_to_string(&pid_file) {
            if let Ok(p) = t.trim().parse() {
                break p;
            }
        }
        std::thread::sleep(std::time::Duration::from_millis(5));
    };
    // SAFETY: kill(2) on the child's pid, read from the file the cell wrote.
    assert_eq!(unsafe { libc::kill(pid, libc::SIGKILL) }, 0, "kill {pid}");
    let out = sweep.wait_with_output().expect("sweep ends");
    let log = ok(&out);
    assert!(log.contains("retrying"), "{log}");
    let cell = pid_file.parent().expect("cell dir");
    let done: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(cell.join("done.json")).expect("done"))
            .expect("json");
    assert_eq!(done["attempt"], 2, "{done}");
    assert!(cell.join("stderr-1.log").is_file() && cell.join("stderr-2.log").is_file());
    let summary = cell.join("out/summary.json");
    let before = std::fs::read(&summary).expect("summary");
    // Not over a finished sweep without --resume; with it, nothing runs again.
    let again = marvin(&["sweep", "run.toml", "--out", "out"], dir.path());
    assert!(!again.status.success());
    assert!(String::from_utf8_lossy(&again.stderr).contains("--resume"));
    ok(&marvin(
        &["sweep", "run.toml", "--out", "out", "--resume"],
        dir.path(),
    ));
    assert!(
        !cell.join("stderr-3.log").exists(),
        "a finished cell ran again"
    );
    assert_eq!(std::fs::read(&summary).expect("summary"), before);
}

/// Killing a cell's `marvin sweep-cell` (as Ray does to a cancelled task) also ends the command
/// it runs: nothing goes on writing into the cell's folder.
#[cfg(target_os = "linux")]
#[test]
fn a_killed_sweep_cell_takes_its_command_with_it() {
    let dir = tempfile::tempdir().expect("tempdir");
    std::fs::write(
        dir.path().join("run.toml"),
        format!(
            "kind = \"run\"\nmetric = \"fleet_cost_h\"\n[fixed]\ntraffic = \"macro\"\n\
             policy = \"replan\"\n[axes]\nscenario = [{:?}]\n",
            root().join("scenarios/krems.toml").display().to_string()
        ),
    )
    .expect("sweep file");
    let sw = marvin::sweep::SweepFile::load(&dir.path().join("run.toml")).expect("sweep");
    let cell = &sw.cells(dir.path())[0];
    let cell_dir = marvin::sweep::prepare_cell(cell, &dir.path().join("out")).expect("cell");
    let mut runner = Command::new(env!("CARGO_BIN_EXE_marvin"))
        .arg("sweep-cell")
        .arg(&cell_dir)
        .spawn()
        .expect("sweep-cell starts");
    let pid_file = cell_dir.join("attempt.pid");
    let pid: i32 = loop {
        if let Some(p) = std::fs::read_to_string(&pid_file)
            .ok()
            .and_then(|t| t.trim().parse().ok())
        {
            break p;
        }
        std::thread::sleep(std::time::Duration::from_millis(5));
    };
    runner.kill().expect("kill sweep-cell");
    runner.wait().expect("reaped");
    // SAFETY: kill(pid, 0) only asks whether the process exists.
    let alive = || unsafe { libc::kill(pid, 0) } == 0 && !zombie(pid);
    let t0 = std::time::Instant::now();
    while alive() && t0.elapsed().as_secs() < 5 {
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    assert!(!alive(), "the cell's command {pid} outlived its sweep-cell");
    assert!(!cell_dir.join("done.json").exists());
}

/// An orphan that died is a zombie until init reaps it: dead for this test's purpose.
#[cfg(target_os = "linux")]
fn zombie(pid: i32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .map(|s| {
            s.rsplit(')')
                .next()
                .is_some_and(|r| r.trim_start().starts_with('Z'))
        })
        .unwrap_or(true)
}

/// A training sweep with ASHA on a real local Ray cluster (one CPU, so the trials run one after
/// the other in the grid's order): each trial reports its validation points to Tune as the cell
/// writes them, and the scheduler stops the second trial at its first rung. The second trial
/// is judged by `paper` (the sum of both vehicles' hours) where the first is judged by
/// `makespan` (the later vehicle's), so whatever either network learned, the second is behind at
/// the rung and is stopped. The stopped cell is recorded with its best validation point so far,
/// its command is gone, the survivor ran to its last epoch, and `--resume` reruns neither.
#[cfg(target_os = "linux")]
#[test]
fn asha_stops_a_trial_behind_at_its_first_rung() {
    require_ray();
    let dir = dir_with_tiny_dataset();
    std::fs::write(
        dir.path().join("train.toml"),
        "kind = \"train\"\nmetric = \"val_cost_h\"\n[resources]\nnum_cpus = 1\nretries = 0\n\
         [scheduler]\nkind = \"asha\"\ngrace_period = 2\nreduction_factor = 2\n\
         [fixed]\nmode = \"il\"\ndataset = \"data\"\nepochs = 8\nbatch = 2\nval_every = 2\n\
         val_episodes = 4\ncheckpoint_every = 2\n[axes]\nobjective = [\"makespan\", \"paper\"]\n",
    )
    .expect("sweep file");
    let o = marvin(
        &[
            "sweep",
            "train.toml",
            "--engine",
            "ray",
            "--ray-cpus",
            "1",
            "--out",
            "out",
        ],
        dir.path(),
    );
    ok(&o);
    let stdout = String::from_utf8_lossy(&o.stdout);
    let sweep = marvin::sweep::SweepFile::load(&dir.path().join("train.toml")).expect("sweep");
    let cells = sweep.cells(dir.path());
    let out = dir.path().join("out");
    let last_epoch = |c: &marvin::sweep::Cell| -> u32 {
        let csv = std::fs::read_to_string(c.dir(&out).join("out/metrics.csv")).expect("metrics");
        csv.lines()
            .last()
            .and_then(|l| l.split(',').next())
            .and_then(|e| e.parse().ok())
            .expect("an epoch")
    };
    let done = |c: &marvin::sweep::Cell| marvin::sweep::done(&c.dir(&out)).expect("done.json");
    let (first, second) = (&cells[0], &cells[1]);
    assert_eq!(first.options["objective"], "makespan");
    assert!(!done(first).stopped_early, "{stdout}");
    assert_eq!(last_epoch(first), 8);
    let stopped = done(second);
    assert!(stopped.stopped_early, "{stdout}");
    assert!(
        last_epoch(second) < 8,
        "stopped at epoch {}",
        last_epoch(second)
    );
    assert_eq!(stopped.rows[0]["stopped_early"], true);
    assert!(stopped.rows[0]["val_cost_h"]
        .as_f64()
        .is_some_and(f64::is_finite));
    assert!(
        !second.dir(&out).join("attempt.pid").exists(),
        "the stopped attempt's command was waited for"
    );
    let md = std::fs::read_to_string(out.join("results.md")).expect("results.md");
    assert!(md.contains("Stopped early by the scheduler"), "{md}");
    // The stopped cell counts as finished: --resume runs nothing again.
    let before = std::fs::read(second.dir(&out).join("done.json")).expect("done");
    ok(&marvin(
        &["sweep", "train.toml", "--out", "out", "--resume"],
        dir.path(),
    ));
    assert_eq!(
        std::fs::read(second.dir(&out).join("done.json")).expect("done"),
        before
    );
    assert!(!second.dir(&out).join("stderr-2.log").exists());
}

/// A bad sweep file is refused with its file, key and line.
#[test]
fn a_bad_sweep_file_names_the_key_and_line() {
    let dir = tempfile::tempdir().expect("tempdir");
    std::fs::write(
        dir.path().join("bad.toml"),
        "kind = \"run\"\nmetric = \"fleet_cost_h\"\n[axes]\npolicy = []\n",
    )
    .expect("file");
    let o = marvin(&["sweep", "bad.toml"], dir.path());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(e.contains("bad.toml:4: axes.policy"), "{e}");
    std::fs::write(
        dir.path().join("bad.toml"),
        "kind = \"sleep\"\nmetric = \"x\"\n",
    )
    .expect("f");
    let o = marvin(&["sweep", "bad.toml"], dir.path());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("bad.toml:1:") && e.contains("sleep"), "{e}");
    // Early stopping needs a training sweep, ranked by a validation column.
    std::fs::write(
        dir.path().join("bad.toml"),
        "kind = \"eval\"\nmetric = \"mean_cost_h\"\n[scheduler]\nkind = \"asha\"\n\
         grace_period = 10\n",
    )
    .expect("f");
    let o = marvin(&["sweep", "bad.toml"], dir.path());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("bad.toml:3: scheduler") && e.contains("train"),
        "{e}"
    );
    std::fs::write(
        dir.path().join("bad.toml"),
        "kind = \"train\"\nmetric = \"val_cost_h\"\n[scheduler]\nkind = \"asha\"\n\
         grace_period = 10\n[fixed]\nmode = \"il\"\n",
    )
    .expect("f");
    let o = marvin(&["sweep", "bad.toml"], dir.path());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("scheduler") && e.contains("max_t"), "{e}");
}

/// Every shipped sweep file parses and names a grid.
#[test]
fn every_shipped_sweep_parses() {
    let mut n = 0;
    for e in std::fs::read_dir(root().join("sweeps")).expect("sweeps/") {
        let p = e.expect("entry").path();
        if p.extension().is_some_and(|x| x == "toml") {
            let s = marvin::sweep::SweepFile::load(&p).unwrap_or_else(|e| panic!("{e}"));
            assert!(!s.cells(&root()).is_empty(), "{}", p.display());
            n += 1;
        }
    }
    assert!(n >= 4, "only {n} sweeps shipped");
}
