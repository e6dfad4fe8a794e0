//! Whole scenario runs from Python: `marvin.run_scenario` runs a scenario file as `marvin run`
//! does (`marvin_sim::run`), into the same result folder, under SUMO or the built-in models, with
//! the policy a method of `marvin eval` or a Python object asked for each decision.
//!
//! SUMO runs in this process: the bridge's pyo3 code (`marvin-bridge` feature `python`, without
//! `embed`) imports libsumo into the interpreter that loaded this extension, and the GIL is held
//! for the whole run (the helper's per-step calls and the policy's decisions need it anyway).
//! libsumo holds one simulation per process, so a second SUMO run while one is going (from
//! another thread, or from inside the policy) is refused with a `MarvinError`.
//!
//! A Python policy sees the observation dictionary of the package's environments: the Python
//! half (`marvin/run.py`, `_Decider`) builds it from the bytes given here and calls the user's
//! object. An exception it raises (or an action outside the mask) ends the run as an aborted
//! run: the result folder is written with what was mapped, and the exception comes back to the
//! caller as the cause of a `RunAbortedError`.

use crate::episode::{adjacency_matrix, distance_matrix, f32_bytes, mask_into, FEATURES};
use crate::error::{invalid, Error, Result};
use marvin_core::env::{Env, Policy};
use marvin_graph::picture::NoPictures;
use marvin_model::model::may_retire;
use marvin_sim::run::{RunOptions, RunResult};
use marvin_sim::scenario::{Backend, Scenario};
use marvin_sim::sumo::ReadMode;
use pyo3::prelude::*;
use pyo3::types::PyBytes;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};

pyo3::create_exception!(
    _marvin,
    RunAbortedError,
    crate::error::MarvinError,
    "A scenario run that aborted part-way (its policy raised, chose an action outside the mask, \
     or SUMO failed). Its result folder is written with what was mapped: `out` is the folder, \
     `summary` its summary (status `aborted`); where the policy raised, its exception is the \
     `__cause__`."
);

/// A SUMO run is going on in this process (libsumo holds one simulation).
static SUMO_RUNNING: AtomicBool = AtomicBool::new(false);

/// Clears [`SUMO_RUNNING`] however the run ends.
pub(crate) struct SumoSlot;

impl SumoSlot {
    pub(crate) fn take() -> Result<SumoSlot> {
        if SUMO_RUNNING.swap(true, Ordering::SeqCst) {
            return Err(invalid(
                "a SUMO run is already going on in this process (libsumo holds one simulation \
                 per process): wait for it to end, or run scenarios in separate processes \
                 (`marvin run --jobs N`)",
            ));
        }
        Ok(SumoSlot)
    }
}

impl Drop for SumoSlot {
    fn drop(&mut self) {
        SUMO_RUNNING.store(false, Ordering::SeqCst);
    }
}

/// A policy written in Python: `decider` is `marvin.run._Decider`, which builds the observation
/// dictionary and asks the user's object.
struct PyPolicy {
    decider: Py<PyAny>,
    name: String,
    /// Decisions asked so far (the co-simulation's `Env` does not count them).
    decisions: usize,
    /// What the Python side raised, kept to be the cause of the error the caller sees.
    raised: Option<PyErr>,
}

impl PyPolicy {
    /// Keeps `e` and turns it into the library error that aborts the run.
    fn fail(&mut self, py: Python<'_>, e: PyErr) -> marvin_base::error::Error {
        let kind = e
            .get_type(py)
            .name()
            .map(|n| n.to_string())
            .unwrap_or_else(|_| "exception".into());
        let message = format!("the Python policy raised {kind}: {}", e.value(py));
        self.raised = Some(e);
        marvin_base::error::Error::Invalid(message)
    }
}

impl Policy for PyPolicy {
    fn name(&self) -> &str {
        &self.name
    }

    fn reset(&mut self, env: &Env<'_>) -> marvin_base::error::Result<()> {
        Python::attach(|py| {
            let g = env.graph();
            let args = (
                g.n,
                env.agents(),
                FEATURES,
                f32_bytes(py, &distance_matrix(g)),
                PyBytes::new(py, &adjacency_matrix(g)),
            );
            self.decisions = 0;
            match self.decider.bind(py).call_method1("reset", args) {
                Ok(_) => Ok(()),
                Err(e) => Err(self.fail(py, e)),
            }
        })
    }

    fn act(&mut self, env: &Env<'_>, agent: usize) -> marvin_base::error::Result<Option<usize>> {
        let n = env.graph().n;
        let mut features = vec![0f32; n * FEATURES];
        env.observe_into(agent, FEATURES, &mut features);
        let mut mask = vec![0u8; n + 1];
        mask_into(env, agent, false, &mut mask);
        self.decisions += 1;
        let action = Python::attach(|py| {
            let args = (
                agent,
                env.position(agent),
                self.decisions,
                f32_bytes(py, &features),
                PyBytes::new(py, &mask),
            );
            let r = self
                .decider
                .bind(py)
                .call_method1("decide", args)
                .and_then(|r| r.extract::<Option<i64>>());
            r.map_err(|e| self.fail(py, e))
        })?;
        let invalid = |what: String| {
            marvin_base::error::Error::Invalid(format!(
                "the Python policy chose {what} for vehicle {agent}: the action mask forbids it \
                 (0..{n} are the segments not yet mapped, {n} is retire)"
            ))
        };
        match action {
            None => Err(invalid("None".into())),
            Some(a) => match usize::try_from(a) {
                Ok(v) if v < n && !env.is_mapped(v) => Ok(Some(v)),
                Ok(v) if v == n && may_retire(env, agent) => Ok(None),
                _ => Err(invalid(format!("action {a}"))),
            },
        }
    }
}

/// Which policy a run asks.
enum Chosen {
    /// The scenario file's own.
    Scenario,
    /// A method of `marvin eval` by name (as `marvin run --policy NAME`).
    Method {
        name: String,
        weights: Option<PathBuf>,
        models: Option<PathBuf>,
    },
    /// A Python object behind `marvin.run._Decider`.
    Python(PyPolicy),
}

/// What a run returns to `marvin/run.py`: the summary as JSON, the result folder, and for an
/// aborted run the error and the exception the policy raised (the Python side raises
/// `RunAbortedError` from it).
type Outcome = (
    String,
    PathBuf,
    Option<String>,
    Option<Py<pyo3::exceptions::PyBaseException>>,
);

/// Runs scenario file `scenario` as `marvin run` does into `out` (default: the scenario's
/// folder), under `traffic` (default: the scenario's), with method `method` (with `weights` or
/// `models`), or the Python `decider`, or the scenario's own policy. Errors before any result
/// was written (a bad file, a folder marvin did not write, SUMO not set up, a SUMO run already
/// going on) raise `MarvinError`.
#[pyfunction]
#[pyo3(signature = (scenario, traffic=None, out=None, seed=None, method=None, weights=None, models=None, decider=None, name=None, venv=None))]
#[allow(clippy::too_many_arguments)]
pub fn run_scenario(
    py: Python<'_>,
    scenario: PathBuf,
    traffic: Option<&str>,
    out: Option<PathBuf>,
    seed: Option<u64>,
    method: Option<&str>,
    weights: Option<PathBuf>,
    models: Option<PathBuf>,
    decider: Option<Py<PyAny>>,
    name: Option<String>,
    venv: Option<PathBuf>,
) -> PyResult<Outcome> {
    let mut chosen = match (method, decider) {
        (Some(_), Some(_)) => {
            return Err(invalid("give a method name or a Python policy, not both").into())
        }
        (Some(m), None) => Chosen::Method {
            name: m.to_string(),
            weights,
            models,
        },
        (None, Some(d)) => Chosen::Python(PyPolicy {
            decider: d,
            name: name.unwrap_or_else(|| "python".into()),
            decisions: 0,
            raised: None,
        }),
        (None, None) => Chosen::Scenario,
    };
    let mut sc = Scenario::load(&scenario).map_err(Error::from)?;
    if let Some(s) = seed {
        sc.override_seed(s);
    }
    if let Chosen::Method {
        name,
        weights,
        models,
    } = &chosen
    {
        let m: marvin_core::policy::Method = name.parse().map_err(Error::from)?;
        sc.override_policy(Some(&m), weights.as_deref())
            .map_err(Error::from)?;
        if models.is_some() {
            sc.models.clone_from(models);
        }
    }
    let backend = match traffic {
        Some(t) => t.parse::<Backend>().map_err(Error::from)?,
        None => sc.traffic.model,
    };
    let out = sc.output_dir(out.as_deref());
    let _slot = match backend {
        Backend::Sumo => Some(SumoSlot::take()?),
        Backend::Episode(_) => None,
    };
    let venv = match venv {
        Some(v) => v,
        None => default_venv(py),
    };
    let opts = RunOptions {
        venv: Some(venv),
        // Never pip-install from inside a Python program: say what to run instead.
        setup_with: None,
        read: ReadMode::Poll,
        ..RunOptions::new(&out, &NoPictures)
    };
    let result = match &mut chosen {
        Chosen::Python(p) => marvin_sim::run::run_with_policy(&sc, backend, p, &opts),
        _ => marvin_sim::run::run(&sc, backend, &opts),
    };
    let raised = match &mut chosen {
        Chosen::Python(p) => p.raised.take(),
        _ => None,
    };
    let summary_of = |s: &marvin_sim::scenario::result::Summary| {
        serde_json::to_string(s).map_err(|e| invalid(format!("the summary as JSON: {e}")))
    };
    match result {
        Ok(RunResult::Ended(s)) => Ok((summary_of(&s)?, out, None, None)),
        Ok(RunResult::Aborted(e)) => {
            let path = out.join("summary.json");
            let text = std::fs::read_to_string(&path)
                .map_err(|source| Error::from(marvin_base::error::Error::Io { path, source }))?;
            let message = format!(
                "the run aborted: {e}; what was mapped is in {}",
                out.display()
            );
            let cause = raised.map(|e| e.into_value(py));
            Ok((text, out, Some(message), cause))
        }
        Err(e) => Err(Error::from(e).into()),
    }
}

/// SUMO's venv for a run from Python: the running interpreter's own environment where it holds
/// eclipse-sumo (`sys.prefix`), else the project's (`$MARVIN_VENV`, else `.venv` of the project).
pub(crate) fn default_venv(py: Python<'_>) -> PathBuf {
    let prefix = py
        .import("sys")
        .and_then(|s| s.getattr("prefix"))
        .and_then(|p| p.extract::<PathBuf>());
    match prefix {
        Ok(p) if marvin_sim::sumo::venv_ready(&p) => p,
        _ => marvin_base::project::venv().path,
    }
}
