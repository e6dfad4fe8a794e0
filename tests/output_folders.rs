//! marvin never destroys what it did not write: every command that writes a folder refuses a
//! foreign one (and the special places: the current folder, the root, a link, a file, a folder
//! holding its inputs) before any work starts, replaces only a folder of its own kind, keeps
//! the previous result when a write fails, and tells an unfinished run by its exit code.

mod common;

use std::os::unix::process::CommandExt as _;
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

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn ok(o: &Output) {
    assert!(
        o.status.success(),
        "{}\n{}",
        String::from_utf8_lossy(&o.stdout),
        stderr(o)
    );
}

/// The command failed with one line that refuses `path`, and left no trace of work.
fn refused(o: &Output, path: &str) -> String {
    let e = stderr(o);
    assert_eq!(o.status.code(), Some(1), "{e}");
    assert!(!e.contains("panicked"), "{e}");
    assert_eq!(e.trim().lines().count(), 1, "one line: {e}");
    assert!(
        e.contains("refusing to write into ") && e.contains(&format!("{path}: it ")),
        "names {path}: {e}"
    );
    e
}

/// A folder holding a file of the user's, as `mkdir d; echo x > d/thesis.tex` makes it.
fn foreign(dir: &Path, name: &str) -> PathBuf {
    let d = dir.join(name);
    std::fs::create_dir_all(&d).expect("mkdir");
    std::fs::write(d.join("thesis.tex"), "x").expect("thesis");
    d
}

/// The user's file is still there, untouched, and marvin wrote nothing beside it.
fn untouched(d: &Path) {
    assert_eq!(
        std::fs::read_to_string(d.join("thesis.tex")).expect("thesis.tex survives"),
        "x"
    );
    let names: Vec<_> = std::fs::read_dir(d)
        .expect("dir")
        .map(|e| e.expect("entry").file_name())
        .collect();
    assert_eq!(names.len(), 1, "nothing written beside it: {names:?}");
}

fn bautzen() -> String {
    root().join("scenarios/bautzen.toml").display().to_string()
}

/// A copy of the Bautzen scenario in `dir` with `extra` appended to its `[traffic]` table.
fn bautzen_copy(dir: &Path, name: &str, traffic: &str) -> PathBuf {
    let net = root().join("networks/bautzen.osm.pbf");
    let text = format!(
        "name = \"bautzen\"\nnetwork = \"{}\"\nseed = 1\npasses = \"uniform:3\"\n[region]\n\
         [fleet]\nsize = 2\nobjective = \"paper\"\n[traffic]\nmodel = \"macro\"\n{traffic}\n\
         [policy]\nname = \"greedy\"\n",
        net.display()
    );
    let p = dir.join(name);
    std::fs::create_dir_all(p.parent().expect("parent")).expect("mkdir");
    std::fs::write(&p, text).expect("scenario");
    p
}

#[test]
fn run_refuses_a_folder_with_foreign_files_and_the_special_places() {
    let dir = tempfile::tempdir().expect("tempdir");
    let d = foreign(dir.path(), "d");
    let o = marvin(
        &["run", &bautzen(), "--traffic", "macro", "--out", "d"],
        dir.path(),
    );
    let e = refused(&o, "d");
    assert!(
        e.contains("thesis.tex") && e.contains("choose a new folder"),
        "{e}"
    );
    assert!(
        !e.contains("--overwrite"),
        "no way to force a foreign folder: {e}"
    );
    untouched(&d);

    // The current folder, one above it, the root.
    let sub = dir.path().join("work");
    std::fs::create_dir_all(&sub).expect("mkdir");
    for out in [".", "..", "/"] {
        let o = marvin(
            &["run", &bautzen(), "--traffic", "macro", "--out", out],
            &sub,
        );
        refused(&o, out);
    }
    // A mount point, and a home folder (even an empty one).
    let o = marvin(
        &["run", &bautzen(), "--traffic", "macro", "--out", "/proc"],
        &sub,
    );
    assert!(refused(&o, "/proc").contains("mount point"));
    let home = dir.path().join("home");
    std::fs::create_dir_all(&home).expect("home");
    let o = Command::new(env!("CARGO_BIN_EXE_marvin"))
        .args(["run", &bautzen(), "--traffic", "macro", "--out", "home"])
        .env("HOME", &home)
        .current_dir(dir.path())
        .output()
        .expect("marvin runs");
    assert!(refused(&o, "home").contains("home folder"));
    // A file, a symbolic link (even to a result folder of marvin's own).
    std::fs::write(dir.path().join("f"), "data").expect("file");
    let o = marvin(
        &["run", &bautzen(), "--traffic", "macro", "--out", "f"],
        dir.path(),
    );
    assert!(refused(&o, "f").contains("is a file"));
    assert_eq!(
        std::fs::read_to_string(dir.path().join("f")).expect("f"),
        "data"
    );
    ok(&marvin(
        &["run", &bautzen(), "--traffic", "macro", "--out", "r"],
        dir.path(),
    ));
    std::os::unix::fs::symlink("r", dir.path().join("link")).expect("symlink");
    let o = marvin(
        &["run", &bautzen(), "--traffic", "macro", "--out", "link"],
        dir.path(),
    );
    assert!(refused(&o, "link").contains("symbolic link"));
    // A folder holding the scenario or its network.
    let sc = bautzen_copy(dir.path(), "mine/city.toml", "");
    let o = marvin(
        &["run", sc.to_str().expect("utf8"), "--out", "mine"],
        dir.path(),
    );
    assert!(refused(&o, "mine").contains("an input of this command"));
    let o = marvin(
        &[
            "run",
            sc.to_str().expect("utf8"),
            "--out",
            root().join("networks").to_str().expect("utf8"),
        ],
        dir.path(),
    );
    refused(&o, &root().join("networks").display().to_string());
    // No hidden partial folder is left anywhere for a refused run.
    let hidden: Vec<_> = std::fs::read_dir(dir.path())
        .expect("dir")
        .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains("partial"))
        .collect();
    assert!(hidden.is_empty(), "{hidden:?}");
}

#[test]
fn a_run_replaces_its_own_result_folder_but_not_one_with_an_extra_file() {
    let dir = tempfile::tempdir().expect("tempdir");
    let run = |seed: &str| {
        marvin(
            &[
                "run",
                &bautzen(),
                "--traffic",
                "macro",
                "--out",
                "r",
                "--seed",
                seed,
            ],
            dir.path(),
        )
    };
    ok(&run("1"));
    ok(&run("2"));
    let summary = std::fs::read_to_string(dir.path().join("r/summary.json")).expect("summary");
    assert!(
        summary.contains("\"seed\": 2"),
        "replaced by the second run"
    );
    std::fs::write(dir.path().join("r/notes.txt"), "mine").expect("notes");
    refused(&run("3"), "r");
    assert!(dir.path().join("r/notes.txt").is_file());
    // A dataset folder is marvin's, but not a run result.
    let nets = dir.path().join("nets");
    std::fs::create_dir_all(&nets).expect("nets");
    common::tiny_dataset(&nets, &dir.path().join("data"));
    let o = marvin(
        &["run", &bautzen(), "--traffic", "macro", "--out", "data"],
        dir.path(),
    );
    refused(&o, "data");
    assert!(dir.path().join("data/manifest.json").is_file());
}

#[test]
fn a_write_failure_keeps_the_previous_result_whole() {
    let dir = tempfile::tempdir().expect("tempdir");
    ok(&marvin(
        &["run", &bautzen(), "--traffic", "macro", "--out", "r"],
        dir.path(),
    ));
    let before = std::fs::read(dir.path().join("r/summary.json")).expect("summary");
    // A file-size limit makes the images fail to write, as a full disk would (with the
    // limit's signal ignored, the write fails with EFBIG instead of killing the process).
    let o = Command::new(env!("CARGO_BIN_EXE_marvin"))
        .args([
            "run",
            &bautzen(),
            "--traffic",
            "macro",
            "--out",
            "r",
            "--seed",
            "5",
        ])
        .current_dir(dir.path())
        .pre_exec_limit_file_size(40 * 1024)
        .output()
        .expect("marvin runs");
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).contains("File too large"), "{}", stderr(&o));
    assert_eq!(
        std::fs::read(dir.path().join("r/summary.json")).expect("summary kept"),
        before
    );
    for f in ["map.png", "coverage.png", "routes.csv", "coverage.csv"] {
        assert!(dir.path().join("r").join(f).is_file(), "{f} kept");
    }
    let left: Vec<_> = std::fs::read_dir(dir.path())
        .expect("dir")
        .map(|e| e.expect("entry").file_name())
        .collect();
    assert_eq!(left.len(), 1, "no partial folder left: {left:?}");
}

/// Limits the size of any file the child writes ([`libc::RLIMIT_FSIZE`]) and ignores
/// `SIGXFSZ`, so that a write past the limit fails with an error the child reports.
trait LimitFileSize {
    fn pre_exec_limit_file_size(&mut self, bytes: u64) -> &mut Self;
}

impl LimitFileSize for Command {
    fn pre_exec_limit_file_size(&mut self, bytes: u64) -> &mut Self {
        // SAFETY: setrlimit and signal are async-signal-safe and touch no parent memory.
        unsafe {
            self.pre_exec(move || {
                libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
                let lim = libc::rlimit {
                    rlim_cur: bytes,
                    rlim_max: bytes,
                };
                if libc::setrlimit(libc::RLIMIT_FSIZE, &lim) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
                Ok(())
            })
        }
    }
}

#[test]
fn scenarios_that_would_share_a_result_folder_are_refused_before_any_starts() {
    let dir = tempfile::tempdir().expect("tempdir");
    let a = bautzen_copy(dir.path(), "a/bautzen.toml", "");
    let b = bautzen_copy(dir.path(), "b/bautzen.toml", "");
    for jobs in ["1", "2"] {
        let o = marvin(
            &[
                "run",
                a.to_str().expect("utf8"),
                b.to_str().expect("utf8"),
                "--out",
                "multi",
                "--jobs",
                jobs,
            ],
            dir.path(),
        );
        let e = stderr(&o);
        assert_eq!(o.status.code(), Some(1), "{e}");
        assert!(
            e.contains("would both write") && e.contains("multi/bautzen"),
            "{e}"
        );
        assert!(!dir.path().join("multi").exists(), "nothing ran");
    }
}

#[test]
fn an_unfinished_run_has_its_own_exit_code() {
    let dir = tempfile::tempdir().expect("tempdir");
    let sc = bautzen_copy(dir.path(), "short.toml", "max_time_s = 120");
    let o = marvin(
        &["run", sc.to_str().expect("utf8"), "--out", "r"],
        dir.path(),
    );
    assert_eq!(o.status.code(), Some(3), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("unfinished (incomplete)"),
        "{}",
        stderr(&o)
    );
    let s = std::fs::read_to_string(dir.path().join("r/summary.json")).expect("summary");
    assert!(s.contains("\"status\": \"incomplete\""), "{s}");
    // Several scenarios: the worst outcome decides.
    let full = bautzen_copy(dir.path(), "full.toml", "");
    let o = marvin(
        &[
            "run",
            full.to_str().expect("utf8"),
            sc.to_str().expect("utf8"),
            "--out",
            "both",
        ],
        dir.path(),
    );
    assert_eq!(o.status.code(), Some(3), "{}", stderr(&o));
    let help = marvin(&["--help"], dir.path());
    let text = String::from_utf8_lossy(&help.stdout);
    assert!(
        text.contains("Exit codes") && text.contains("3 a run ended unfinished"),
        "{text}"
    );
}

#[test]
fn dataset_generate_refuses_a_foreign_folder_before_drawing() {
    let dir = tempfile::tempdir().expect("tempdir");
    let d = foreign(dir.path(), "d");
    let nets = root().join("networks");
    let o = marvin(
        &[
            "dataset",
            "generate",
            "--networks",
            nets.to_str().expect("utf8"),
            "--out",
            "d",
        ],
        dir.path(),
    );
    refused(&o, "d");
    untouched(&d);
    // Nor the folder of the extracts it reads.
    let copy = dir.path().join("nets");
    std::fs::create_dir_all(&copy).expect("nets");
    std::fs::copy(nets.join("bautzen.osm.pbf"), copy.join("bautzen.osm.pbf")).expect("copy");
    let o = marvin(
        &["dataset", "generate", "--networks", "nets", "--out", "nets"],
        dir.path(),
    );
    refused(&o, "nets");
    assert!(copy.join("bautzen.osm.pbf").is_file());
}

#[test]
fn train_refuses_a_foreign_folder_and_a_second_writer() {
    let dir = tempfile::tempdir().expect("tempdir");
    let nets = dir.path().join("nets");
    std::fs::create_dir_all(&nets).expect("nets");
    common::tiny_dataset(&nets, &dir.path().join("data"));
    let d = foreign(dir.path(), "d");
    let train = |out: &str, extra: &[&str]| {
        let mut args = vec![
            "train",
            "--mode",
            "rl",
            "--dataset",
            "data",
            "--out",
            out,
            "--batch",
            "2",
            "--val-episodes",
            "0",
        ];
        args.extend_from_slice(extra);
        args.iter().map(|s| s.to_string()).collect::<Vec<_>>()
    };
    let o = Command::new(env!("CARGO_BIN_EXE_marvin"))
        .args(train("d", &["--epochs", "1"]))
        .current_dir(dir.path())
        .output()
        .expect("marvin runs");
    refused(&o, "d");
    untouched(&d);
    // Nor with --overwrite: that is for a folder marvin wrote.
    let o = Command::new(env!("CARGO_BIN_EXE_marvin"))
        .args(train("d", &["--epochs", "1", "--overwrite"]))
        .current_dir(dir.path())
        .output()
        .expect("marvin runs");
    refused(&o, "d");
    untouched(&d);

    // Two trainings into one folder at once: the second is refused while the first runs.
    let mut first = Command::new(env!("CARGO_BIN_EXE_marvin"))
        .args(train("run", &["--epochs", "100000"]))
        .current_dir(dir.path())
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("first training starts");
    let lock = dir.path().join(".run.lock");
    let t0 = std::time::Instant::now();
    while !dir.path().join("run/train.json").is_file() {
        assert!(
            t0.elapsed().as_secs() < 120,
            "the first training never started"
        );
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    assert!(lock.is_file(), "the training holds the folder's lock");
    let o = Command::new(env!("CARGO_BIN_EXE_marvin"))
        .args(train(
            "run",
            &["--epochs", "1", "--overwrite", "--seed", "9"],
        ))
        .current_dir(dir.path())
        .output()
        .expect("marvin runs");
    first.kill().expect("kill");
    let _ = first.wait();
    let e = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{e}");
    assert!(e.contains("another marvin (pid"), "{e}");
    let cfg = std::fs::read_to_string(dir.path().join("run/train.json")).expect("train.json");
    assert!(
        !cfg.contains("\"seed\": 9"),
        "the second run wrote nothing: {cfg}"
    );
}

#[test]
fn sweep_report_and_bench_refuse_a_foreign_folder() {
    let dir = tempfile::tempdir().expect("tempdir");
    let d = foreign(dir.path(), "d");
    std::fs::write(
        dir.path().join("s.toml"),
        format!(
            "kind = \"run\"\nmetric = \"fleet_cost_h\"\n[fixed]\ntraffic = \"macro\"\n[axes]\n\
             scenario = [\"{}\"]\npolicy = [\"greedy\"]\n",
            bautzen()
        ),
    )
    .expect("sweep file");
    let o = marvin(&["sweep", "s.toml", "--out", "d"], dir.path());
    refused(&o, "d");
    untouched(&d);
    let o = marvin(
        &[
            "bench",
            "scenarios",
            "--scenarios",
            &bautzen(),
            "--policies",
            "greedy",
            "--traffic",
            "macro",
            "--seeds",
            "1",
            "--out",
            "d",
        ],
        dir.path(),
    );
    refused(&o, "d");
    untouched(&d);
    let nets = dir.path().join("nets");
    std::fs::create_dir_all(&nets).expect("nets");
    common::tiny_dataset(&nets, &dir.path().join("data"));
    let o = marvin(
        &[
            "report",
            "--dataset",
            "data",
            "--out",
            "d",
            "--quick",
            "--only",
            "table1",
        ],
        dir.path(),
    );
    refused(&o, "d");
    untouched(&d);
    // Nor the dataset it reads.
    let o = marvin(
        &[
            "report",
            "--dataset",
            "data",
            "--out",
            "data",
            "--quick",
            "--only",
            "table1",
        ],
        dir.path(),
    );
    refused(&o, "data");
    // Each writes into a folder of its own kind again (a resume).
    ok(&marvin(&["sweep", "s.toml", "--out", "sw"], dir.path()));
    ok(&marvin(
        &["sweep", "s.toml", "--out", "sw", "--resume"],
        dir.path(),
    ));
    let bench = [
        "bench",
        "scenarios",
        "--scenarios",
        &bautzen(),
        "--policies",
        "greedy",
        "--traffic",
        "macro",
        "--seeds",
        "1",
        "--out",
        "b",
    ];
    ok(&marvin(&bench, dir.path()));
    ok(&marvin(&bench, dir.path()));
    std::fs::write(dir.path().join("b/todo.txt"), "mine").expect("todo");
    refused(&marvin(&bench, dir.path()), "b");
}

#[test]
fn sumo_setup_refuses_a_foreign_folder_as_its_venv() {
    let dir = tempfile::tempdir().expect("tempdir");
    let d = foreign(dir.path(), "d");
    let o = Command::new(env!("CARGO_BIN_EXE_marvin"))
        .args(["sumo", "setup"])
        .env("MARVIN_VENV", &d)
        .current_dir(dir.path())
        .output()
        .expect("marvin runs");
    refused(&o, &d.display().to_string());
    untouched(&d);
}

#[test]
fn compare_writes_json_and_markdown_to_two_files_and_refuses_a_fifo() {
    let dir = tempfile::tempdir().expect("tempdir");
    ok(&marvin(
        &["run", &bautzen(), "--traffic", "macro", "--out", "a"],
        dir.path(),
    ));
    ok(&marvin(
        &[
            "run",
            &bautzen(),
            "--traffic",
            "macro",
            "--out",
            "b",
            "--seed",
            "2",
        ],
        dir.path(),
    ));
    ok(&marvin(
        &["compare", "a", "b", "--out", "x.json"],
        dir.path(),
    ));
    let json = std::fs::read_to_string(dir.path().join("x.json")).expect("x.json");
    serde_json::from_str::<serde_json::Value>(&json).expect("x.json is JSON");
    let md = std::fs::read_to_string(dir.path().join("x.md")).expect("x.md");
    assert!(md.contains('|'), "x.md is the Markdown table: {md}");

    // A FIFO as summary.json: refused at once instead of blocking for ever.
    let fifo_dir = dir.path().join("f");
    std::fs::create_dir_all(&fifo_dir).expect("mkdir");
    let c = std::ffi::CString::new(fifo_dir.join("summary.json").to_str().expect("utf8"))
        .expect("path");
    // SAFETY: mkfifo with a valid NUL-terminated path.
    assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o644) }, 0, "mkfifo");
    let o = marvin(&["compare", "a", "f"], dir.path());
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("FIFO"), "{}", stderr(&o));
    let o = marvin(&["compare", "a", "/dev/zero"], dir.path());
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("device"), "{}", stderr(&o));
}

/// `marvin dataset show` draws one graph of a dataset, and refuses a negative margin unless
/// the whole city is drawn.
#[test]
fn dataset_show_draws_a_graph_and_checks_its_margin() {
    let dir = tempfile::tempdir().expect("tempdir");
    let nets = dir.path().join("nets");
    std::fs::create_dir_all(&nets).expect("nets");
    common::tiny_dataset(&nets, &dir.path().join("data"));
    let show = |extra: &[&str]| {
        let mut args = vec!["dataset", "show", "data", "0", "-o", "g.png"];
        args.extend_from_slice(extra);
        marvin(&args, dir.path())
    };
    ok(&show(&[]));
    let png = std::fs::read(dir.path().join("g.png")).expect("g.png");
    assert_eq!(&png[1..4], b"PNG");
    let o = show(&["--margin=-1"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains("--margin must be at least 0"),
        "{}",
        stderr(&o)
    );
    ok(&show(&["--margin=-1", "--whole-city"]));
    let o = show(&["--margin=nan"]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
}
