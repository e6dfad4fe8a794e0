//! `marvin._marvin`, the compiled half of the Python package `marvin` (python/marvin): the
//! episodes of `marvin eval` stepped one decision at a time, the methods the CLI knows as
//! policies over them, and many episodes stepped at once in Rust without the GIL.
//!
//! The Python half builds the PettingZoo environments, the observation dictionaries and the
//! spaces on top of this module; everything that decides what an episode is (its graph, its hidden
//! draws, its costs) lives in the library crates and is only called from here, so an episode
//! driven from Python is the episode `marvin eval` runs.
//!
//! [`run`] runs whole scenario files as `marvin run` does, SUMO included, in this process: the
//! bridge's pyo3 code runs in the interpreter that loaded the extension (`marvin-sim` feature
//! `sumo-in-process`, no embedded interpreter).
//! [`sumo`] steps such a SUMO co-simulation one decision at a time for the PettingZoo
//! environments (`marvin.env(scenario=FILE, traffic="sumo")`): the run on a background thread.
//!
//! Every failure a user can cause comes back as a Python exception ([`error`]); nothing here
//! unwraps on user input.

mod buf;
mod data;
mod episode;
mod error;
mod run;
mod sumo;
mod vec;

use pyo3::prelude::*;

/// The extension module.
#[pymodule]
fn _marvin(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    m.add("MarvinError", py.get_type::<error::MarvinError>())?;
    m.add(
        "InvalidActionError",
        py.get_type::<error::InvalidActionError>(),
    )?;
    m.add(
        "EpisodeFinishedError",
        py.get_type::<error::EpisodeFinishedError>(),
    )?;
    m.add("RunAbortedError", py.get_type::<run::RunAbortedError>())?;
    m.add_class::<episode::Episode>()?;
    m.add_class::<episode::RustPolicy>()?;
    m.add_class::<vec::VecCore>()?;
    m.add_class::<sumo::SumoRun>()?;
    m.add_function(wrap_pyfunction!(episode::methods, m)?)?;
    m.add_function(wrap_pyfunction!(episode::feature_names, m)?)?;
    m.add_function(wrap_pyfunction!(data::episode_count, m)?)?;
    m.add_function(wrap_pyfunction!(vec::run_rust, m)?)?;
    m.add_function(wrap_pyfunction!(run::run_scenario, m)?)?;
    Ok(())
}
