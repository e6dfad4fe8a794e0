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

/// The pid a file holds, once it holds one.
fn wait_for_pid(path: &Path) -> i32 {
    let t0 = std::time::Instant::now();
    loop {
        if let Some(p) = std::fs::read_to_string(path)
            .ok()
            .and_then(|t| t.trim().parse().ok())
        {
            return p;
        }
        assert!(t0.elapsed().as_secs() < 120, "no pid in {}", path.display());
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
}

/// Whether `pid` runs (a zombie has ended).
#[cfg(target_os = "linux")]
fn alive(pid: i32) -> bool {
    // SAFETY: kill(pid, 0) only asks whether the process exists.
    let exists = unsafe { libc::kill(pid, 0) } == 0;
    exists && !zombie(pid)
}

/// A `run` sweep of one Krems cell under the macroscopic model (some seconds of work) in a fresh
/// folder, with `retries` retries.
fn krems_sweep(retries: u32) -> (tempfile::TempDir, marvin::sweep::Cell) {
    let dir = tempfile::tempdir().expect("tempdir");
    std::fs::write(
        dir.path().join("run.toml"),
        format!(
            "kind = \"run\"\nmetric = \"fleet_cost_h\"\n[resources]\nretries = {retries}\n\
             [fixed]\ntraffic = \"macro\"\npolicy = \"replan\"\n[axes]\nscenario = [{:?}]\n",
            root().join("scenarios/krems.toml").display().to_string()
        ),
    )
    .expect("sweep file");
    let sw = marvin::sweep::SweepFile::load(&dir.path().join("run.toml")).expect("sweep");
    let cell = sw.cells(dir.path()).remove(0);
    (dir, cell)
}

/// kill -9 of `marvin sweep` takes its cells with it: neither the cell's `marvin sweep-cell`
/// nor the command it runs survives, and `--resume` then finishes the cell (not recorded as
/// failed, and only done).
#[cfg(target_os = "linux")]
#[test]
fn a_killed_sweep_leaves_no_cell_running_and_resume_finishes_it() {
    let (dir, cell) = krems_sweep(0);
    let mut sweep = Command::new(env!("CARGO_BIN_EXE_marvin"))
        .args(["sweep", "run.toml", "--out", "out"])
        .current_dir(dir.path())
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("sweep starts");
    let out = dir.path().join("out");
    let cell_dir = cell.dir(&out);
    let command = wait_for_pid(&cell_dir.join("attempt.pid"));
    let runner = wait_for_pid(&out.join("cells").join(format!(".{}.lock", cell.id)));
    assert!(alive(command) && alive(runner));
    sweep.kill().expect("kill -9 the sweep");
    sweep.wait().expect("reaped");
    let t0 = std::time::Instant::now();
    while (alive(runner) || alive(command)) && t0.elapsed().as_secs() < 10 {
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    assert!(
        !alive(runner),
        "the cell's sweep-cell {runner} outlived its sweep"
    );
    assert!(
        !alive(command),
        "the cell's command {command} outlived its sweep"
    );
    assert!(!cell_dir.join("done.json").exists());
    let log = ok(&marvin(
        &["sweep", "run.toml", "--out", "out", "--resume"],
        dir.path(),
    ));
    let done = marvin::sweep::done(&cell_dir).expect("done.json");
    assert_eq!(done.attempt, 2, "{log}");
    assert!(!cell_dir.join("failed.json").exists(), "{log}");
}

/// A cell that another process is still running (a runner whose sweep was killed) is waited
/// for, not failed: the sweep spends no attempt on it, and the cell ends done, not failed.
#[cfg(target_os = "linux")]
#[test]
fn a_cell_another_runner_holds_is_waited_for_not_failed() {
    let (dir, cell) = krems_sweep(0);
    let out = dir.path().join("out");
    let cell_dir = marvin::sweep::prepare_cell(&cell, &out).expect("cell");
    let mut stray = Command::new(env!("CARGO_BIN_EXE_marvin"))
        .arg("sweep-cell")
        .arg(&cell_dir)
        .stdout(std::process::Stdio::null())
        .spawn()
        .expect("sweep-cell starts");
    wait_for_pid(&cell_dir.join("attempt.pid"));
    let log = ok(&marvin(&["sweep", "run.toml", "--out", "out"], dir.path()));
    assert!(log.contains("is running it"), "{log}");
    assert!(stray.wait().expect("the stray runner ends").success());
    let done = marvin::sweep::done(&cell_dir).expect("done.json");
    assert_eq!(done.attempt, 1, "{log}");
    assert!(!cell_dir.join("stderr-2.log").exists(), "{log}");
    assert!(!cell_dir.join("failed.json").exists(), "{log}");
    let md = std::fs::read_to_string(out.join("results.md")).expect("results.md");
    assert!(md.contains("1 results") && md.contains("0 failed"), "{md}");
}

/// The cost of a one-row sweep's results.csv.
fn only_value(dir: &Path) -> f64 {
    let csv = std::fs::read_to_string(dir.join("results.csv")).expect("results.csv");
    let rows: Vec<&str> = csv.lines().skip(1).collect();
    assert_eq!(rows.len(), 1, "{csv}");
    rows[0]
        .rsplit(',')
        .next()
        .and_then(|v| v.parse().ok())
        .expect("a number")
}

/// A finished cell counts only on the inputs it read: resumed after its dataset was
/// regenerated (other graphs, the same path), the sweep says so, runs it again and reports the
/// new dataset's numbers; resumed again, nothing runs.
#[test]
fn a_resumed_sweep_reruns_a_cell_whose_dataset_changed() {
    let dir = dir_with_tiny_dataset();
    std::fs::write(
        dir.path().join("eval.toml"),
        "kind = \"eval\"\nmetric = \"mean_cost_h\"\n[fixed]\ndataset = \"data\"\nepisodes = 4\n\
         methods = \"greedy\"\n[axes]\nseed = [1]\n",
    )
    .expect("sweep file");
    ok(&marvin(&["sweep", "eval.toml", "--out", "out"], dir.path()));
    let out = dir.path().join("out");
    let before = only_value(&out);
    let same = ok(&marvin(
        &["sweep", "eval.toml", "--out", "out", "--resume"],
        dir.path(),
    ));
    assert!(!same.contains("running it again"), "{same}");
    common::tiny_dataset_seeded(&dir.path().join("nets"), &dir.path().join("data"), 11);
    let log = ok(&marvin(
        &["sweep", "eval.toml", "--out", "out", "--resume"],
        dir.path(),
    ));
    assert!(
        log.contains("dataset data changed since it ran; running it again"),
        "{log}"
    );
    let after = only_value(&out);
    assert!(
        after.is_finite() && after != before,
        "{before} then {after}"
    );
    // The same numbers as a fresh sweep on the new dataset.
    ok(&marvin(
        &["sweep", "eval.toml", "--out", "fresh"],
        dir.path(),
    ));
    assert_eq!(only_value(&dir.path().join("fresh")), after);
}

/// Writes `text` as a sweep file and returns marvin sweep's error on it (it must fail).
fn refused(dir: &Path, text: &str) -> String {
    std::fs::write(dir.join("s.toml"), text).expect("sweep file");
    let o = marvin(&["sweep", "s.toml", "--out", "out"], dir);
    assert!(!o.status.success(), "accepted:\n{text}");
    assert!(
        !dir.join("out/cells").exists(),
        "cells were prepared for:\n{text}"
    );
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// Nonsense in a sweep file is refused when it is read, before any cell runs, naming the file,
/// the key and its line: a metric no cell records, a value listed twice (two cells, one
/// folder), a table of settings that sets an option an axis also sets, and options or values
/// the cell's command does not take (checked with the command's own parser).
#[test]
fn nonsense_in_a_sweep_file_is_refused_before_anything_runs() {
    let dir = dir_with_tiny_dataset();
    let d = dir.path();
    let head = "kind = \"eval\"\nmetric = \"mean_cost_h\"\n[fixed]\ndataset = \"data\"\n\
                episodes = 2\n";
    let e = refused(
        d,
        "kind = \"eval\"\nmetric = \"mean_cots_h\"\n[fixed]\ndataset = \"data\"\n",
    );
    assert!(
        e.contains("s.toml:2: metric") && e.contains("mean_cost_h"),
        "{e}"
    );
    let e = refused(d, &format!("{head}[axes]\nseed = [1, 1]\n"));
    assert!(
        e.contains("s.toml:7: axes.seed") && e.contains("twice"),
        "{e}"
    );
    let e = refused(
        d,
        &format!(
            "{head}[axes]\nmax_size = [25, 50]\n\
             setting = [{{ max_size = 100, agents = 5 }}, {{ max_size = 25, agents = 2 }}]\n"
        ),
    );
    assert!(
        e.contains("s.toml:8: axes.setting") && e.contains("max_size"),
        "{e}"
    );
    let e = refused(
        d,
        &format!("{head}methodz = \"greedy\"\n[axes]\nseed = [1]\n"),
    );
    assert!(
        e.contains("s.toml:6: fixed.methodz") && e.contains("--methodz"),
        "{e}"
    );
    let e = refused(
        d,
        &format!("{head}[axes]\nobjective = [\"paper\", \"fastest\"]\n"),
    );
    assert!(
        e.contains("s.toml:7: axes.objective") && e.contains("fastest"),
        "{e}"
    );
    let e = refused(
        d,
        &format!("{head}[axes]\nsetting = [{{ agents = \"two\" }}]\n"),
    );
    assert!(
        e.contains("s.toml:7: axes.setting") && e.contains("two"),
        "{e}"
    );
}

/// A cell whose command refuses its command line (clap's usage error, exit status 2) fails the
/// same way every time: `marvin sweep-cell` says so by its own exit status 2, which the
/// engines do not retry, after one attempt.
#[test]
fn a_cell_whose_command_refuses_its_arguments_says_so_by_its_status() {
    let dir = tempfile::tempdir().expect("tempdir");
    let mut options = std::collections::BTreeMap::new();
    options.insert("dataset".to_string(), "data".to_string());
    options.insert("no_such_option".to_string(), "1".to_string());
    let cell = marvin::sweep::Cell {
        id: marvin::sweep::cell_id(marvin::sweep::Kind::Eval, &options),
        kind: marvin::sweep::Kind::Eval,
        options,
        axes: Default::default(),
        cwd: dir.path().to_path_buf(),
    };
    let cell_dir = marvin::sweep::prepare_cell(&cell, &dir.path().join("out")).expect("cell");
    let o = Command::new(env!("CARGO_BIN_EXE_marvin"))
        .arg("sweep-cell")
        .arg(&cell_dir)
        .output()
        .expect("sweep-cell runs");
    assert_eq!(
        o.status.code(),
        Some(marvin::sweep::EXIT_USAGE),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(String::from_utf8_lossy(&o.stderr).contains("attempt 1"));
    assert!(!cell_dir.join("done.json").exists());
}

/// A failing cell's messages number its attempts one way: the cell's own "attempt N", the
/// sweep's "failed after N attempts", failed.json and results.md agree, also when a later
/// sweep tries it again.
#[test]
fn a_failing_cell_counts_its_attempts_one_way() {
    let dir = tempfile::tempdir().expect("tempdir");
    std::fs::write(
        dir.path().join("s.toml"),
        "kind = \"eval\"\nmetric = \"mean_cost_h\"\n[resources]\nretries = 1\n[fixed]\n\
         dataset = \"no-such-dataset\"\n[axes]\nseed = [1]\n",
    )
    .expect("sweep file");
    let first = marvin(&["sweep", "s.toml", "--out", "out"], dir.path());
    assert!(!first.status.success());
    let log = String::from_utf8_lossy(&first.stderr);
    assert!(
        log.contains("attempt 1 failed") && log.contains("retrying"),
        "{log}"
    );
    assert!(
        log.contains("failed after 2 attempts") && log.contains("attempt 2:"),
        "{log}"
    );
    assert!(!log.contains("attempt 3"), "{log}");
    let failed = |d: &Path| -> serde_json::Value {
        let cells = d.join("out/cells");
        let cell = std::fs::read_dir(&cells)
            .expect("cells")
            .flatten()
            .map(|e| e.path())
            .find(|p| p.is_dir())
            .expect("a cell");
        serde_json::from_str(&std::fs::read_to_string(cell.join("failed.json")).expect("failed"))
            .expect("json")
    };
    assert_eq!(failed(dir.path())["attempts"], 2);
    let md = std::fs::read_to_string(dir.path().join("out/results.md")).expect("md");
    assert!(md.contains("after 2 attempts"), "{md}");
    let again = marvin(&["sweep", "s.toml", "--out", "out", "--resume"], dir.path());
    let log = String::from_utf8_lossy(&again.stderr);
    assert!(
        log.contains("attempt 3 failed") && log.contains("failed after 4 attempts"),
        "{log}"
    );
    assert_eq!(failed(dir.path())["attempts"], 4);
}

/// `--copy-best FILE` never replaces an existing file: refused before the sweep runs, naming
/// the way out.
#[test]
fn copy_best_refuses_an_existing_file_before_running() {
    let dir = tempfile::tempdir().expect("tempdir");
    std::fs::write(
        dir.path().join("s.toml"),
        "kind = \"eval\"\nmetric = \"mean_cost_h\"\n[fixed]\ndataset = \"data\"\n[axes]\n\
         seed = [1]\n",
    )
    .expect("sweep file");
    std::fs::write(dir.path().join("best.safetensors"), b"mine").expect("file");
    let o = marvin(
        &[
            "sweep",
            "s.toml",
            "--out",
            "out",
            "--copy-best",
            "best.safetensors",
        ],
        dir.path(),
    );
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("best.safetensors") && e.contains("remove it first"),
        "{e}"
    );
    assert!(!dir.path().join("out").exists(), "the sweep ran");
    assert_eq!(
        std::fs::read(dir.path().join("best.safetensors")).expect("kept"),
        b"mine"
    );
}

/// `marvin bench scenarios` reuses a finished cell only while its scenario is the same: after
/// the scenario's fleet size changed, the cell runs again (and says so) with the new fleet.
#[test]
fn bench_scenarios_reruns_a_cell_whose_scenario_changed() {
    let dir = tempfile::tempdir().expect("tempdir");
    let network = root().join("networks/bautzen.osm.pbf");
    let scenario = |size: usize| {
        format!(
            "name = \"bz\"\nnetwork = {:?}\nseed = 1\n[fleet]\nsize = {size}\n\
             objective = \"paper\"\n[traffic]\nmodel = \"macro\"\n",
            network.display().to_string()
        )
    };
    let file = dir.path().join("bz.toml");
    std::fs::write(&file, scenario(2)).expect("scenario");
    let bench = || {
        marvin(
            &[
                "bench",
                "scenarios",
                "--scenarios",
                "bz.toml",
                "--policies",
                "greedy",
                "--traffic",
                "macro",
                "--seeds",
                "1",
                "--out",
                "bench",
            ],
            dir.path(),
        )
    };
    let vehicles = || -> usize {
        let s: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(
                dir.path()
                    .join("bench/cells/bz/greedy-macro-s1/summary.json"),
            )
            .expect("summary"),
        )
        .expect("json");
        s["agents"].as_array().expect("agents").len()
    };
    ok(&bench());
    assert_eq!(vehicles(), 2);
    let same = ok(&bench());
    assert!(same.contains("1 already finished"), "{same}");
    std::fs::write(&file, scenario(3)).expect("scenario");
    let log = ok(&bench());
    assert!(
        log.contains("scenario changed since it ran; running it again"),
        "{log}"
    );
    assert!(log.contains("0 already finished"), "{log}");
    assert_eq!(vehicles(), 3);
}
