//! The engines that run a sweep's cells, each cell one `marvin sweep-cell DIR` process: on this
//! machine ([`local`]: a [`process::pool`](crate::process::pool), failed cells retried) or on a
//! Ray cluster ([`ray`]: a plan handed to `scripts/ray_sweep.py`, which makes each cell a Ray
//! task or a Tune trial). Both rewrite the results as cells finish and say what happens as
//! [`Event`]s; the caller prints them.

use super::{Cell, Collector, SweepFile};
use crate::error::{Error, Result};
use std::fmt;
use std::path::Path;
use std::process::Command;

/// What happens to a sweep's cells, as it happens.
#[derive(Debug, Clone, PartialEq)]
pub enum Event {
    /// The sweep starts with `done` of its `total` cells already finished.
    Started {
        /// Cells of the sweep.
        total: usize,
        /// Cells finished by earlier runs.
        done: usize,
    },
    /// Another process runs the cell; its runner waits for it.
    Busy {
        /// The cell's id.
        cell: String,
        /// The process holding the cell's folder.
        pid: i32,
    },
    /// The cell finished.
    Done {
        /// The cell's id.
        cell: String,
    },
    /// The cell's attempt failed and it runs again.
    Retry {
        /// The cell's id.
        cell: String,
        /// The attempt that failed (over every sweep that ran the cell).
        attempt: u32,
        /// Retries of this sweep so far, and its limit.
        retry: (u32, u32),
        /// Why it failed (the end of its stderr).
        why: String,
    },
    /// The cell failed for good.
    Failed {
        /// The cell's id.
        cell: String,
        /// Its last attempt.
        attempt: u32,
        /// Whether its command refused its arguments (never retried: it would fail again).
        usage: bool,
        /// Why it failed.
        why: String,
    },
    /// A cell the Ray driver ran has ended (done or failed: its folder says which).
    Ended {
        /// The cell's id.
        cell: String,
    },
}

impl Event {
    /// Whether the event ends a cell (for a count of the cells done).
    pub fn ends_a_cell(&self) -> bool {
        matches!(
            self,
            Event::Done { .. } | Event::Failed { .. } | Event::Ended { .. }
        )
    }
}

impl fmt::Display for Event {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Event::Started { total, done } => write!(f, "{done} of {total} cells done"),
            Event::Busy { cell, pid } => write!(
                f,
                "cell {cell}: another process (pid {pid}) is running it; its runner waits for it"
            ),
            Event::Done { cell } => write!(f, "cell {cell} done"),
            Event::Retry {
                cell,
                attempt,
                retry: (n, of),
                why,
            } => write!(
                f,
                "cell {cell} attempt {attempt} failed ({why}); retrying ({n} of {of} retries)"
            ),
            Event::Failed {
                cell,
                attempt,
                usage: true,
                why,
            } => write!(
                f,
                "cell {cell} failed at attempt {attempt}, not retried (its command refused its \
                 arguments): {why}"
            ),
            Event::Failed {
                cell, attempt, why, ..
            } => write!(f, "cell {cell} failed after {attempt} attempts: {why}"),
            Event::Ended { cell } => write!(f, "cell {cell} ended"),
        }
    }
}

/// The local engine: `marvin sweep-cell` processes of `exe`, `jobs` at a time, each failed cell
/// retried up to the sweep's limit (a cell whose command refused its arguments is not: it would
/// fail the same way again); the results are rewritten as cells finish. The cells' processes
/// die with this one, so a killed sweep leaves nothing running in their folders.
pub fn local(
    sw: &SweepFile,
    cells: &[Cell],
    out: &Path,
    exe: &Path,
    jobs: usize,
    on: &mut dyn FnMut(Event),
) -> Result<()> {
    // Runs of each cell in this sweep; the attempt numbers are those of the cell's folder,
    // counted over every sweep that ran it (what the cell's own messages say).
    let mut runs = vec![0u32; cells.len()];
    let mut collector = Collector::new(cells.len());
    for i in 0..cells.len() {
        collector.refresh(sw, cells, out, i);
    }
    let mut todo: Vec<usize> = (0..cells.len())
        .filter(|&i| !collector.is_done(i))
        .collect();
    on(Event::Started {
        total: cells.len(),
        done: cells.len() - todo.len(),
    });
    for &i in &todo {
        if let Some(pid) = super::busy(&cells[i].dir(out)) {
            on(Event::Busy {
                cell: cells[i].id.clone(),
                pid,
            });
        }
    }
    while !todo.is_empty() {
        let commands = todo
            .iter()
            .map(|&i| {
                let mut c = Command::new(exe);
                c.arg("sweep-cell").arg(cells[i].dir(out));
                // Spawned from this thread, which outlives every cell of the pool.
                crate::process::die_with_parent(&mut c);
                c
            })
            .collect();
        let mut again = Vec::new();
        crate::process::pool(commands, jobs, |k, res| {
            let i = todo[k];
            runs[i] += 1;
            let (why, usage) = match res {
                Ok(o) if o.status.success() => (None, false),
                Ok(o) => (
                    Some(crate::process::stderr_tail(&o, 3)),
                    o.status.code() == Some(super::EXIT_USAGE),
                ),
                Err(e) => (Some(format!("cannot start: {e}")), false),
            };
            let cell = cells[i].id.clone();
            let attempt = super::attempts_made(&cells[i].dir(out)).max(1);
            match why {
                None => {
                    collector.refresh(sw, cells, out, i);
                    let _ = collector.results(sw).write(out);
                    on(Event::Done { cell });
                }
                Some(why) if !usage && runs[i] <= sw.resources.retries => {
                    on(Event::Retry {
                        cell,
                        attempt,
                        retry: (runs[i], sw.resources.retries),
                        why,
                    });
                    again.push(i);
                }
                Some(why) => {
                    let _ = super::record_failure(&cells[i], out, attempt, &why);
                    collector.refresh(sw, cells, out, i);
                    on(Event::Failed {
                        cell,
                        attempt,
                        usage,
                        why,
                    });
                }
            }
        });
        todo = again;
    }
    Ok(())
}

/// The Ray engine: writes the plan into `out` and runs the project's driver
/// (`scripts/ray_sweep.py`) in the venv's Python, on the cluster at `address` (else a local
/// one of `cpus` CPUs); the results are rewritten as the driver's cells finish.
pub fn ray(
    sw: &SweepFile,
    cells: &[Cell],
    out: &Path,
    exe: &Path,
    (address, cpus): (Option<&str>, Option<usize>),
    on: &mut dyn FnMut(Event),
) -> Result<()> {
    let driver = ray_driver()?;
    let plan_path = out.join("plan.json");
    let plan = ray_plan(sw, cells, out, exe, cpus);
    let text = serde_json::to_string_pretty(&plan).map_err(|e| Error::Json {
        path: plan_path.clone(),
        source: e,
    })?;
    crate::fsutil::write_atomic(&plan_path, text.as_bytes())?;
    let mut cmd = Command::new(&driver.0);
    cmd.arg(&driver.1).arg(&plan_path);
    if let Some(a) = address {
        cmd.arg("--address").arg(a);
    }
    let mut child = cmd.spawn().map_err(|e| Error::io(&driver.1, e))?;
    // The results are rewritten as cells finish, as under the local engine: the driver's
    // cells write their complete markers into the shared folder, which is watched here.
    let mut collector = Collector::new(cells.len());
    let mut open: Vec<usize> = (0..cells.len()).collect();
    on(Event::Started {
        total: cells.len(),
        done: 0,
    });
    let status = loop {
        let exited = child.try_wait().map_err(|e| Error::io(&driver.1, e))?;
        let before = open.len();
        open.retain(|&i| {
            let dir = cells[i].dir(out);
            if dir.join("done.json").is_file() || dir.join("failed.json").is_file() {
                collector.refresh(sw, cells, out, i);
                on(Event::Ended {
                    cell: cells[i].id.clone(),
                });
                false
            } else {
                true
            }
        });
        if open.len() < before {
            let _ = collector.results(sw).write(out);
        }
        match exited {
            Some(status) => break status,
            None => std::thread::sleep(std::time::Duration::from_millis(500)),
        }
    };
    if !status.success() {
        return Err(Error::Invalid(format!(
            "the Ray driver {} failed ({status})",
            driver.1.display()
        )));
    }
    Ok(())
}

/// The venv's Python and the Ray driver script, or an error saying how to get each.
fn ray_driver() -> Result<(std::path::PathBuf, std::path::PathBuf)> {
    let venv = crate::project::venv();
    let python = venv.path.join("bin/python");
    let driver = crate::project::script("ray_sweep.py");
    if !python.is_file() {
        return Err(Error::Invalid(format!(
            "{} is missing (the venv {venv}): run scripts/setup-sumo.sh (it installs Ray into \
             the venv), or name another venv with ${}",
            python.display(),
            crate::project::VENV_VAR
        )));
    }
    if !driver.path.is_file() {
        return Err(Error::Invalid(format!(
            "the Ray driver {} is missing ({}); set ${} to a marvin checkout",
            driver.path.display(),
            driver.source,
            crate::project::HOME_VAR
        )));
    }
    Ok((python, driver.path))
}

/// The plan the Ray driver reads: the binary, the folder, the metric, the scheduler, the
/// resources and every cell's folder.
fn ray_plan(
    sw: &SweepFile,
    cells: &[Cell],
    out: &Path,
    exe: &Path,
    cpus: Option<usize>,
) -> serde_json::Value {
    let scheduler = sw.scheduler.as_ref().map(|s| {
        serde_json::json!({
            "kind": s.kind,
            "grace_period": s.grace_period,
            "reduction_factor": s.reduction_factor,
            "max_t": sw.max_t(),
        })
    });
    serde_json::json!({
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
    })
}
