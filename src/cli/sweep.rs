//! `marvin sweep`: a sweep file's grid of eval, run or train cells on this machine or a Ray
//! cluster; `marvin sweep-cell`: one attempt of one cell (what either engine runs).

use anyhow::{bail, Context};
use clap::{Args, ValueEnum};
use marvin::sweep::engine::{self, Event};
use marvin::sweep::{self, Cell, SweepFile};
use std::path::{Path, PathBuf};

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
    let mut printer = Printer::default();
    let mut on = |e| printer.event(e);
    match a.engine {
        Engine::Local => engine::local(&sw, &cells, &out, &exe, a.jobs, &mut on)?,
        Engine::Ray => {
            let at = (a.address.as_deref(), a.ray_cpus);
            engine::ray(&sw, &cells, &out, &exe, at, &mut on)?
        }
    }
    printer.finish();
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

/// Prints a sweep's events: a bar of its cells, and a line for each busy, retried or failed
/// cell.
#[derive(Default)]
struct Printer {
    bar: Option<marvin::progress::Bar>,
}

impl Printer {
    fn event(&mut self, e: Event) {
        match &e {
            Event::Started { total, done } => {
                let bar = marvin::progress::bar(
                    *total as u64,
                    "{bar:40} {pos}/{len} cells {elapsed} {msg}",
                );
                bar.set_position(*done as u64);
                self.bar = Some(bar);
            }
            Event::Busy { .. } | Event::Retry { .. } => eprintln!("{e}"),
            Event::Failed { cell, .. } => {
                eprintln!("{e}");
                self.advance(format!("cell {cell} failed"));
            }
            Event::Done { .. } | Event::Ended { .. } => self.advance(e.to_string()),
        }
    }

    fn advance(&self, message: String) {
        if let Some(bar) = &self.bar {
            bar.inc(1);
            bar.set_message(message);
        }
    }

    fn finish(self) {
        if let Some(bar) = self.bar {
            bar.finish_and_clear();
        }
    }
}
