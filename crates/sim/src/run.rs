//! One scenario run, whatever it runs on: [`run`] checks the result folder, builds the
//! scenario's policy, runs it on its [`Backend`] (the built-in episode simulation, or SUMO,
//! setting up SUMO's venv first where asked) and puts the result folder in place whole. What
//! `marvin run` does for one scenario; the command line only parses, prints and picks the exit
//! code from the [`RunResult`]. [`plan`] makes a plan folder (`marvin plan`), and a run with
//! [`RunOptions::follow`] drives one.

use crate::scenario::plan::{self, Plan};
use crate::scenario::result::Calibration;
use crate::scenario::result::{Summary, FOLDER};
use crate::scenario::{Backend, Region, Scenario};
use crate::sumo::{self, calibrate, cosim, ReadMode};
use marvin_base::error::{Error, Result};
use marvin_core::policy::{Follow, Policy};
use marvin_graph::picture::Painter;
use std::cell::Cell;
use std::path::{Path, PathBuf};

/// How a run goes beyond what its scenario file says.
pub struct RunOptions<'a> {
    /// The result folder.
    pub out: PathBuf,
    /// SUMO's virtual environment (default: the project's, [`marvin_base::project::venv`]).
    pub venv: Option<PathBuf>,
    /// Create the venv with the pinned SUMO where it is missing (`marvin sumo setup`), with
    /// this Python; `None` makes a missing venv an error.
    pub setup_with: Option<String>,
    /// How fleet vehicles are read from SUMO each step.
    pub read: ReadMode,
    /// Override of the scenario's `time_to_teleport_s`.
    pub time_to_teleport_s: Option<f64>,
    /// Progress lines on stderr during a SUMO run.
    pub progress: bool,
    /// Draws the result folder's pictures.
    pub painter: &'a dyn Painter,
    /// A plan to drive instead of the scenario's policy (its `plan.json`, and the plan as
    /// read): the run re-plans only where it cannot be followed, and its summary's `follow`
    /// says how far it went from the plan.
    pub follow: Option<(PathBuf, Plan)>,
}

impl<'a> RunOptions<'a> {
    /// A run into `out` with the project's venv (set up with `python3` where missing), polled
    /// reads and no progress.
    pub fn new(out: &Path, painter: &'a dyn Painter) -> Self {
        RunOptions {
            out: out.to_path_buf(),
            venv: None,
            setup_with: Some("python3".into()),
            read: ReadMode::Poll,
            time_to_teleport_s: None,
            progress: false,
            painter,
            follow: None,
        }
    }
}

/// How a run ended. Its result folder is in place in both cases.
#[derive(Debug)]
pub enum RunResult {
    /// The run ran to its end: `summary.status` says whether everything was mapped and the
    /// fleet home (`complete`) or the time limit came first.
    Ended(Box<Summary>),
    /// The run aborted part-way; its folder says `aborted` and holds what was mapped.
    Aborted(Error),
}

/// Runs `scenario` (its policy, as `Scenario::override_policy` left it) on `backend` into
/// `opts.out`. The folder is checked before any work (a run replaces only a result folder
/// marvin wrote) and filled as a hidden sibling that replaces it whole at the end, under a
/// lock, so a kill or a second writer never leaves a mixed folder. An error means nothing
/// replaced the previous result.
pub fn run(scenario: &Scenario, backend: Backend, opts: &RunOptions<'_>) -> Result<RunResult> {
    check_folder(scenario, opts)?;
    if let Some((file, plan)) = &opts.follow {
        return run_following(scenario, backend, file, plan, opts);
    }
    let mut policy = scenario.policy()?;
    replace_folder(opts, |dir| {
        drive(scenario, backend, policy.as_mut(), dir, opts)
    })
}

/// Makes the plan of `scenario` (`marvin plan`) into the plan folder `out`, checked and
/// replaced whole like a run's result folder; returns the plan's summary.
pub fn plan(scenario: &Scenario, out: &Path, painter: &dyn Painter) -> Result<Summary> {
    let (summary, _) = write_new(scenario, out, &FOLDER, |dir| {
        plan::make(scenario, dir, painter)
    })?;
    Ok(summary)
}

/// Calibrates the background demand of `scenario` (`marvin sumo calibrate`) into the folder
/// `opts.out`, checked and replaced whole like a result folder: the SUMO network, each short
/// run's routes, `calibration.json`, `calibration.md` and `calibration.png`.
pub fn calibrate(
    scenario: &Scenario,
    opts: &RunOptions<'_>,
    cal: &calibrate::Options,
) -> Result<Calibration> {
    write_new(scenario, &opts.out, &calibrate::FOLDER, |dir| {
        let run = sumo_options(dir, opts)?;
        let install = marvin_bridge::Install::locate(&run.venv).map_err(sumo::bridge_err)?;
        let net = cosim::build_network(scenario, &install, &run)?;
        let found = calibrate::measure(scenario, &net.region, &run, cal)?;
        calibrate::write(dir, &found, &scenario.file, opts.painter)?;
        Ok(found)
    })
}

/// Fills the folder `out` of `kind` with `write` and puts it in place whole, after checking
/// that marvin may write it and that it holds neither the scenario nor its network; nothing
/// of a failed write is kept.
fn write_new<T>(
    scenario: &Scenario,
    out: &Path,
    kind: &marvin_base::fsutil::FolderKind,
    write: impl FnOnce(&Path) -> Result<T>,
) -> Result<T> {
    let network = scenario.network_path();
    let inputs = [scenario.file.as_path(), network.as_path()];
    marvin_base::fsutil::check_output(out, kind, &inputs)?;
    marvin_base::fsutil::write_folder(out, kind, write, |_| false)
}

/// A run that drives the plan in `file` with [`Follow`], its summary's `follow` and
/// `follow.csv` comparing the two.
fn run_following(
    scenario: &Scenario,
    backend: Backend,
    file: &Path,
    plan: &Plan,
    opts: &RunOptions<'_>,
) -> Result<RunResult> {
    plan.check(scenario, file)?;
    let full = scenario.region()?;
    // The plan by segment key, placed on the region the backend holds.
    let held: Region = match backend {
        Backend::Episode(_) => full.clone(),
        Backend::Sumo => {
            let quiet = cosim::RunOptions::new(&opts.out);
            cosim::sumo_region_of(scenario, full.clone(), &quiet)?.region
        }
    };
    let mut follow = Follow::new(plan.queues(&held), scenario.seed);
    let plan_dir = file.parent().unwrap_or(Path::new("."));
    replace_folder(opts, |dir| {
        let mut summary = drive(scenario, backend, &mut follow, dir, opts)?;
        // The comparison goes in before the summary is rewritten, so a failure leaves no
        // summary and the previous result stands.
        let written = plan::follow_report(plan_dir, plan, &summary, follow.stats(), &full)
            .and_then(|(report, csv)| {
                marvin_base::fsutil::write_atomic(&dir.join(plan::FOLLOW_FILE), csv.as_bytes())?;
                summary.follow = Some(report);
                crate::scenario::result::write_summary(dir, &summary)
            });
        if let Err(e) = written {
            let _ = std::fs::remove_file(dir.join("summary.json"));
            return Err(e);
        }
        Ok(summary)
    })
}

/// [`run`] with `policy` deciding instead of the scenario's own (a policy written in Python,
/// from the `marvin` package). The result folder, the summary and the aborted runs are
/// [`run`]'s; the summary's `policy` is `policy.name()`.
pub fn run_with_policy(
    scenario: &Scenario,
    backend: Backend,
    policy: &mut dyn Policy,
    opts: &RunOptions<'_>,
) -> Result<RunResult> {
    check_folder(scenario, opts)?;
    replace_folder(opts, |dir| {
        drive(scenario, backend, &mut *policy, dir, opts)
    })
}

/// Checks the result folder before any work: a run replaces only a result folder marvin wrote,
/// and never the one holding what it reads (the scenario, its network, a followed plan).
fn check_folder(scenario: &Scenario, opts: &RunOptions<'_>) -> Result<()> {
    let network = scenario.network_path();
    let mut inputs = vec![scenario.file.as_path(), network.as_path()];
    if let Some((plan, _)) = &opts.follow {
        inputs.push(plan.as_path());
    }
    marvin_base::fsutil::check_output(&opts.out, &FOLDER, &inputs)?;
    Ok(())
}

/// Runs `policy` on `backend` into `dir` (a folder being written).
fn drive(
    scenario: &Scenario,
    backend: Backend,
    policy: &mut dyn Policy,
    dir: &Path,
    opts: &RunOptions<'_>,
) -> Result<Summary> {
    match backend {
        Backend::Episode(traffic) => {
            crate::scenario::run_macro(scenario, traffic, policy, dir, opts.painter)
        }
        Backend::Sumo => {
            let run = sumo_options(dir, opts)?;
            cosim::run(scenario, policy, &run, opts.painter)
        }
    }
}

/// Fills the result folder with `into` and puts it in place whole.
fn replace_folder(
    opts: &RunOptions<'_>,
    into: impl FnOnce(&Path) -> Result<Summary>,
) -> Result<RunResult> {
    // A failed run that still wrote its summary (status `aborted`; the summary is written
    // last) replaces the folder too: it holds what was mapped. A failure to write is not an
    // aborted run, and the previous result stays.
    let kept = Cell::new(false);
    let aborted = |dir: &Path| {
        kept.set(dir.join("summary.json").is_file());
        kept.get()
    };
    match marvin_base::fsutil::write_folder(&opts.out, &FOLDER, into, aborted) {
        Ok(summary) => Ok(RunResult::Ended(Box::new(summary))),
        Err(e) if kept.get() => Ok(RunResult::Aborted(e)),
        Err(e) => Err(e),
    }
}

/// The co-simulation's options for a run into `dir`, the venv set up first where it is missing
/// and the options allow it.
fn sumo_options(dir: &Path, opts: &RunOptions<'_>) -> Result<cosim::RunOptions> {
    if !sumo::available() {
        return Err(sumo::without_feature());
    }
    // SUMO reads a log file name with a colon as HOST:PORT and refuses it; the logs are
    // written inside the result folder.
    let abs = std::path::absolute(dir).map_err(|e| Error::io(dir, e))?;
    if abs.to_string_lossy().contains(':') {
        return Err(Error::Invalid(format!(
            "--out {}: SUMO takes a file name with ':' for a network address, so a SUMO run \
             cannot write its logs there; choose a folder whose path has no ':'",
            opts.out.display()
        )));
    }
    let venv = opts
        .venv
        .clone()
        .unwrap_or_else(|| marvin_base::project::venv().path);
    if !sumo::venv_ready(&venv) {
        let Some(python) = &opts.setup_with else {
            return Err(Error::Sumo {
                message: format!(
                    "SUMO is not set up: {} is missing; run `marvin sumo setup`",
                    venv.display()
                ),
            });
        };
        marvin_base::progress::note(format!(
            "SUMO is not set up yet ({} is missing): running `marvin sumo setup` first",
            venv.display()
        ));
        sumo::setup(&venv, python).map_err(|e| Error::Invalid(format!("setting up SUMO: {e}")))?;
    }
    let mut run = cosim::RunOptions::new(dir);
    run.venv = venv;
    run.read = opts.read;
    run.time_to_teleport_s = opts.time_to_teleport_s;
    run.progress = opts.progress;
    Ok(run)
}
