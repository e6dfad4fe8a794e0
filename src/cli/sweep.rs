//! `marvin sweep`: a sweep file's grid of eval, run or train cells on this machine or a Ray
//! cluster; `marvin sweep-cell`: one attempt of one cell (what either engine runs).

use anyhow::{bail, Context};
use clap::{Args, ValueEnum};
use marvin::sweep::{self, Cell, SweepFile};
use std::path::{Path, PathBuf};
use std::process::Command;

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Engine {
    /// A process pool on this machine.
    Local,
    /// Every cell a Ray task, on whichever node Ray picks (driver: scripts/ray_sweep.py).
    Ray,
}

#[derive(Debug, Args)]
pub struct SweepArgs {
    /// Sweep file (`sweeps/*.toml`).
    file: PathBuf,
    /// Where the cells run.
    #[arg(long, value_enum, default_value = "local")]
    engine: Engine,
    /// Ray cluster to join (`ray start --head` prints it); without it a local cluster is started
    /// and stopped.
    #[arg(long)]
    address: Option<String>,
    /// Output folder: cells/<id>/ and results.{csv,json,md,png} (default runs/sweeps/<name>).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Continue a sweep whose folder already holds finished cells (they are never run again).
    #[arg(long)]
    resume: bool,
    /// Cells at once (local engine).
    #[arg(long, default_value_t = 2)]
    jobs: usize,
    /// CPUs of the local Ray cluster started without --address (default: all).
    #[arg(long)]
    ray_cpus: Option<usize>,
    /// Copy the best cell's weights (`out/best.safetensors` of a train cell) to this file.
    #[arg(long)]
    copy_best: Option<PathBuf>,
}

#[derive(Debug, Args)]
pub struct SweepCellArgs {
    /// The cell's folder (holding cell.json).
    dir: PathBuf,
    /// Record a training cell the scheduler stopped (its best validation point so far) instead
    /// of running it; the sweep's Ray driver runs this on the cell's node.
    #[arg(long)]
    stopped_early: bool,
    /// With --stopped-early: how long the stopped cell ran, s.
    #[arg(long, default_value_t = 0.0, requires = "stopped_early")]
    wall_s: f64,
}

pub fn cell(a: SweepCellArgs) -> anyhow::Result<()> {
    let d = if a.stopped_early {
        sweep::finish_stopped(&a.dir, a.wall_s)?
    } else {
        let exe = std::env::current_exe().context("finding the marvin binary")?;
        match sweep::run_cell(&exe, &a.dir) {
            Ok(d) => d,
            // Its own status, so that engines know another attempt would fail the same way.
            Err(sweep::AttemptError::Usage(m)) => {
                eprintln!("error: {m}");
                std::process::exit(sweep::EXIT_USAGE);
            }
            Err(sweep::AttemptError::Other(e)) => return Err(e.into()),
        }
    };
    println!(
        "{} {} (attempt {}, {:.1} s)",
        d.cell.id,
        if d.stopped_early {
            "stopped early"
        } else {
            "done"
        },
        d.attempt,
        d.wall_s
    );
    Ok(())
}

/// `marvin sweep`: checks the sweep and its output folder, readies the cells, runs them on
/// the chosen engine, then writes and prints the results (and copies the best weights).
pub fn run(a: SweepArgs) -> anyhow::Result<()> {
    super::check_jobs(a.jobs)?;
    let sw = SweepFile::load(&a.file)?;
    let (cwd, out) = output_folder(&a)?;
    marvin::fsutil::check_output(&out, &sweep::FOLDER, &[a.file.as_path()])?;
    check_copy_best(a.copy_best.as_deref())?;
    let cells = sw.cells(&cwd);
    check_options(&sw, &cells, &out)?;
    let finished = prepare_cells(&cells, &out, a.resume)?;
    marvin::progress::note(format!(
        "{}: {} cells ({finished} finished) with the {:?} engine; results in {}",
        a.file.display(),
        cells.len(),
        a.engine,
        out.display()
    ));
    let exe = std::env::current_exe().context("finding the marvin binary")?;
    if sw.scheduler.is_some() && a.engine == Engine::Local {
        eprintln!(
            "note: {}'s [scheduler] stops trials early only under --engine ray; the local engine \
             runs every cell to its last epoch",
            a.file.display()
        );
    }
    let t0 = std::time::Instant::now();
    match a.engine {
        Engine::Local => local(&sw, &cells, &out, &exe, a.jobs)?,
        Engine::Ray => ray(&sw, &cells, &out, &exe, a.address.as_deref(), a.ray_cpus)?,
    }
    let results = sweep::collect(&sw, &cells, &out);
    results.write(&out)?;
    print!("{}", results.markdown());
    marvin::progress::note(format!(
        "{} cells in {:.1} s; results in {}",
        cells.len(),
        t0.elapsed().as_secs_f64(),
        out.join("results.md").display()
    ));
    report_best(&results, &out, a.copy_best.as_deref())?;
    if !results.failed.is_empty() {
        bail!("{} cell(s) failed (see results.md)", results.failed.len());
    }
    Ok(())
}

/// The current folder and the sweep's output folder made absolute: `--out`, or
/// runs/sweeps/<the sweep file's stem>.
fn output_folder(a: &SweepArgs) -> anyhow::Result<(PathBuf, PathBuf)> {
    let name = a
        .file
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "sweep".into());
    let out = a
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from("runs/sweeps").join(&name));
    let cwd = std::env::current_dir().context("the current folder")?;
    let out = if out.is_absolute() {
        out
    } else {
        cwd.join(out)
    };
    Ok((cwd, out))
}

/// `--copy-best` must name a file that does not exist yet: weights are never overwritten, and
/// finding that out after the sweep ran would waste it.
fn check_copy_best(copy_best: Option<&Path>) -> anyhow::Result<()> {
    if let Some(dest) = copy_best {
        if std::fs::symlink_metadata(dest).is_ok() {
            bail!(
                "--copy-best {}: the file exists; remove it first or name another file (a \
             weights file is never overwritten)",
                dest.display()
            );
        }
    }
    Ok(())
}

/// Readies every cell's folder: refuses finished cells without `resume`, runs again a finished
/// cell whose inputs changed, and clears the failure mark of an earlier sweep that gave up.
/// Returns how many cells are finished (and will not run).
fn prepare_cells(cells: &[Cell], out: &Path, resume: bool) -> anyhow::Result<usize> {
    let finished = cells
        .iter()
        .filter(|c| sweep::done(&c.dir(out)).is_some())
        .count();
    if finished > 0 && !resume {
        bail!(
            "{}: {finished} of its {} cells already finished; --resume continues the sweep \
             (finished cells are never run again), or choose another --out",
            out.display(),
            cells.len()
        );
    }
    // A finished cell answers for its options only on the inputs it read.
    for c in cells {
        if let Some(d) = sweep::done(&c.dir(out)) {
            if let Some(why) = sweep::changed_inputs(c, &d) {
                eprintln!("cell {}: {why}; running it again", c.id);
                sweep::reset_cell(c, out)?;
            }
        }
    }
    let finished = cells
        .iter()
        .filter(|c| sweep::done(&c.dir(out)).is_some())
        .count();
    for c in cells {
        sweep::prepare_cell(c, out)?;
        // A retry after an earlier sweep gave up starts afresh.
        let _ = std::fs::remove_file(c.dir(out).join("failed.json"));
    }
    Ok(finished)
}

/// Names the best cell and copies its weights to `--copy-best`'s file.
fn report_best(
    results: &sweep::Results,
    out: &Path,
    copy_best: Option<&Path>,
) -> anyhow::Result<()> {
    if let Some(best) = results.best() {
        eprintln!(
            "best: cell {} ({}{}) {} = {}",
            best.cell,
            best.axes
                .iter()
                .map(|(k, v)| format!("{k}={v}"))
                .collect::<Vec<_>>()
                .join(" "),
            best.method
                .as_deref()
                .map(|m| format!(" method={m}"))
                .unwrap_or_default(),
            results.metric,
            best.value
        );
        if let Some(dest) = copy_best {
            let src = out
                .join("cells")
                .join(&best.cell)
                .join("out/best.safetensors");
            copy_new(&src, dest)
                .with_context(|| format!("copying {} to {}", src.display(), dest.display()))?;
            eprintln!("copied {} to {}", src.display(), dest.display());
        }
    }
    Ok(())
}

/// Copies `src` to `dest`, which must not exist (checked before the sweep ran; a file that
/// appeared since is not overwritten either).
fn copy_new(src: &Path, dest: &Path) -> std::io::Result<()> {
    let mut from = std::fs::File::open(src)?;
    let mut to = std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(dest)?;
    let copied = std::io::copy(&mut from, &mut to).and_then(|_| to.sync_all());
    if copied.is_err() {
        // Half a weights file is worse than none.
        let _ = std::fs::remove_file(dest);
    }
    copied
}

/// Checks every cell's command line with the CLI's own parser before anything runs: an option
/// the command does not take, or a value it cannot parse, is an error naming the sweep file
/// and the line of the key that sets it.
fn check_options(sw: &SweepFile, cells: &[Cell], out: &Path) -> anyhow::Result<()> {
    use clap::error::{ContextKind, ContextValue};
    use clap::Parser;
    for c in cells {
        let args = c.command_args(&c.dir(out));
        let Err(e) = super::Cli::try_parse_from(std::iter::once("marvin".to_string()).chain(args))
        else {
            continue;
        };
        let flag = match e.get(ContextKind::InvalidArg) {
            Some(ContextValue::String(s)) => s.clone(),
            Some(ContextValue::Strings(v)) => v.first().cloned().unwrap_or_default(),
            _ => String::new(),
        };
        let flag = flag.split([' ', '=']).next().unwrap_or_default();
        let option = c
            .options
            .keys()
            .find(|k| flag == format!("--{}", k.replace('_', "-")))
            .cloned()
            .unwrap_or_default();
        // clap's message up to its usage block, on one line.
        let said = e.to_string();
        let first = said
            .lines()
            .take_while(|l| !l.trim().is_empty() && !l.starts_with("Usage:"))
            .map(str::trim)
            .collect::<Vec<_>>()
            .join(" ");
        let first = first.trim_start_matches("error: ");
        return Err(sw
            .option_error(
                &option,
                format!("marvin {} refuses it: {first}", c.kind.name()),
            )
            .into());
    }
    Ok(())
}

/// The local engine: `marvin sweep-cell` processes, `jobs` at a time, each failed cell retried
/// up to the sweep's limit (a cell whose command refused its arguments is not: it would fail
/// the same way again); the results are rewritten as cells finish. The cells' processes die
/// with this one, so a killed sweep leaves nothing running in their folders.
fn local(
    sw: &SweepFile,
    cells: &[Cell],
    out: &Path,
    exe: &Path,
    jobs: usize,
) -> anyhow::Result<()> {
    // Runs of each cell in this sweep; the attempt numbers are those of the cell's folder,
    // counted over every sweep that ran it (what the cell's own messages say).
    let mut runs = vec![0u32; cells.len()];
    let mut collector = sweep::Collector::new(cells.len());
    for i in 0..cells.len() {
        collector.refresh(sw, cells, out, i);
    }
    let mut todo: Vec<usize> = (0..cells.len())
        .filter(|&i| !collector.is_done(i))
        .collect();
    let bar = cells_bar(cells.len(), cells.len() - todo.len());
    for &i in &todo {
        if let Some(pid) = sweep::busy(&cells[i].dir(out)) {
            eprintln!(
                "cell {}: another process (pid {pid}) is running it; its runner waits for it",
                cells[i].id
            );
        }
    }
    while !todo.is_empty() {
        let commands = todo
            .iter()
            .map(|&i| {
                let mut c = Command::new(exe);
                c.arg("sweep-cell").arg(cells[i].dir(out));
                // Spawned from this thread, which outlives every cell of the pool.
                marvin::process::die_with_parent(&mut c);
                c
            })
            .collect();
        let mut again = Vec::new();
        marvin::process::pool(commands, jobs, |k, res| {
            let i = todo[k];
            runs[i] += 1;
            let (why, usage) = match res {
                Ok(o) if o.status.success() => (None, false),
                Ok(o) => (
                    Some(marvin::process::stderr_tail(&o, 3)),
                    o.status.code() == Some(sweep::EXIT_USAGE),
                ),
                Err(e) => (Some(format!("cannot start: {e}")), false),
            };
            let id = &cells[i].id;
            let attempt = sweep::attempts_made(&cells[i].dir(out)).max(1);
            match why {
                None => {
                    collector.refresh(sw, cells, out, i);
                    let _ = collector.results(sw).write(out);
                    bar.inc(1);
                    bar.set_message(format!("cell {id} done"));
                }
                Some(w) if !usage && runs[i] <= sw.resources.retries => {
                    eprintln!(
                        "cell {id} attempt {attempt} failed ({w}); retrying ({} of {} retries)",
                        runs[i], sw.resources.retries
                    );
                    again.push(i);
                }
                Some(w) => {
                    if usage {
                        eprintln!(
                            "cell {id} failed at attempt {attempt}, not retried (its command \
                             refused its arguments): {w}"
                        );
                    } else {
                        eprintln!("cell {id} failed after {attempt} attempts: {w}");
                    }
                    let _ = sweep::record_failure(&cells[i], out, attempt, &w);
                    collector.refresh(sw, cells, out, i);
                    bar.inc(1);
                    bar.set_message(format!("cell {id} failed"));
                }
            }
        });
        todo = again;
    }
    bar.finish_and_clear();
    Ok(())
}

/// The bar of a sweep's cells, `done` of `len` already finished.
fn cells_bar(len: usize, done: usize) -> marvin::progress::Bar {
    let bar = marvin::progress::bar(len as u64, "{bar:40} {pos}/{len} cells {elapsed} {msg}");
    bar.set_position(done as u64);
    bar
}

/// The Ray engine: writes the plan and runs the project's driver in the venv's Python.
fn ray(
    sw: &SweepFile,
    cells: &[Cell],
    out: &Path,
    exe: &Path,
    address: Option<&str>,
    cpus: Option<usize>,
) -> anyhow::Result<()> {
    let venv = marvin::project::venv();
    let python = venv.path.join("bin/python");
    let driver = marvin::project::script("ray_sweep.py");
    if !python.is_file() {
        bail!(
            "{} is missing (the venv {venv}): run scripts/setup-sumo.sh (it installs Ray into \
             the venv), or name another venv with ${}",
            python.display(),
            marvin::project::VENV_VAR
        );
    }
    if !driver.path.is_file() {
        bail!(
            "the Ray driver {} is missing ({}); set ${} to a marvin checkout",
            driver.path.display(),
            driver.source,
            marvin::project::HOME_VAR
        );
    }
    let driver = driver.path;
    let scheduler = sw.scheduler.as_ref().map(|s| {
        serde_json::json!({
            "kind": s.kind,
            "grace_period": s.grace_period,
            "reduction_factor": s.reduction_factor,
            "max_t": sw.max_t(),
        })
    });
    let plan = serde_json::json!({
        "exe": exe,
        "out": out,
        "metric": sw.metric,
        "mode": if sw.maximize { "max" } else { "min" },
        "scheduler": scheduler,
        "num_cpus": sw.resources.num_cpus,
        "num_gpus": sw.resources.num_gpus,
        "retries": sw.resources.retries,
        "local_cpus": cpus,
        "cells": cells.iter().map(|c| serde_json::json!({
            "id": c.id,
            "dir": c.dir(out),
        })).collect::<Vec<_>>(),
    });
    let plan_path = out.join("plan.json");
    marvin::fsutil::write_atomic(&plan_path, serde_json::to_string_pretty(&plan)?.as_bytes())?;
    let mut cmd = Command::new(&python);
    cmd.arg(&driver).arg(&plan_path);
    if let Some(a) = address {
        cmd.arg("--address").arg(a);
    }
    let mut child = cmd
        .spawn()
        .with_context(|| format!("running {}", driver.display()))?;
    // The results are rewritten as cells finish, as under the local engine: the driver's
    // cells write their complete markers into the shared folder, which is watched here.
    let mut collector = sweep::Collector::new(cells.len());
    let mut open: Vec<usize> = (0..cells.len()).collect();
    let bar = cells_bar(cells.len(), 0);
    let status = loop {
        let exited = child
            .try_wait()
            .with_context(|| format!("waiting for {}", driver.display()))?;
        let before = open.len();
        open.retain(|&i| {
            let dir = cells[i].dir(out);
            if dir.join("done.json").is_file() || dir.join("failed.json").is_file() {
                collector.refresh(sw, cells, out, i);
                bar.inc(1);
                bar.set_message(format!("cell {} ended", cells[i].id));
                false
            } else {
                true
            }
        });
        if open.len() < before {
            let _ = collector.results(sw).write(out);
        }
        match exited {
            Some(status) => {
                bar.finish_and_clear();
                break status;
            }
            None => std::thread::sleep(std::time::Duration::from_millis(500)),
        }
    };
    if !status.success() {
        bail!("the Ray driver {} failed ({status})", driver.display());
    }
    Ok(())
}
