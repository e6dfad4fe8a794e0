//! SUMO co-simulation (docs/design.md §12): the region as a SUMO network ([`net`]), background
//! traffic ([`demand`]), and the co-simulation loop that dispatches fleet vehicles by a [`Policy`]
//! ([`cosim`]); the result folder is the scenario's ([`crate::scenario::result`]), the same
//! whichever traffic model ran.
//!
//! SUMO itself is reached through the `marvin-bridge` crate (libsumo in an embedded CPython);
//! its Python packages live in a virtual environment the project creates (`marvin sumo setup`).
//!
//! [`Policy`]: marvin_core::policy::Policy

pub mod calibrate;
pub mod cosim;
pub mod demand;
#[cfg(test)]
mod fake;
pub mod net;
pub mod simulation;
pub mod travel_time;

use marvin_base::error::{Error, Result};
pub use marvin_bridge::{Install, ReadMode, Versions, SUMO_VERSION};
use std::path::Path;
use std::process::{Command, Output};

pub(crate) fn sumo_err(message: impl Into<String>) -> Error {
    Error::Sumo {
        message: message.into(),
    }
}

/// Turns a bridge error into the library's error, keeping SUMO's message.
pub(crate) fn bridge_err(e: marvin_bridge::BridgeError) -> Error {
    sumo_err(e.to_string())
}

/// The last lines of a tool's stderr and stdout, for error messages.
pub(crate) fn tool_output(out: &Output) -> String {
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stderr),
        String::from_utf8_lossy(&out.stdout)
    );
    marvin_base::process::last_lines(&text, 8)
}

/// Sets the environment libsumo reads (SUMO_HOME, PROJ_LIB, PROJ_DATA) for the project's venv,
/// if it is set up. Call it before any thread starts: libsumo's import would otherwise set them
/// from Python while rayon's threads run, and changing the environment of a multi-threaded
/// process is undefined behaviour in C. `SUMO_HOME` always names the pinned install; the
/// projection paths are left alone where the user set them.
///
/// # Safety
/// No other thread may be running (or reading the environment) when this is called.
pub unsafe fn prepare_process_environment() {
    let Ok(install) = Install::locate(&marvin_base::project::venv().path) else {
        return;
    };
    for (key, value) in install.environment() {
        if key == "SUMO_HOME" || std::env::var_os(key).is_none() {
            std::env::set_var(key, value);
        }
    }
}

/// Imports libsumo from `venv` in the embedded interpreter and reports the versions, without
/// starting a simulation.
#[cfg(feature = "sumo-in-process")]
pub fn probe(venv: &Path) -> Result<(Install, Versions)> {
    marvin_bridge::probe(venv).map_err(bridge_err)
}

/// Without the `sumo` feature there is no interpreter to import libsumo into.
#[cfg(not(feature = "sumo-in-process"))]
pub fn probe(_venv: &Path) -> Result<(Install, Versions)> {
    Err(without_feature())
}

/// Whether this process can co-simulate with SUMO: a marvin built with feature `sumo` embeds its
/// own interpreter; one built with `sumo-in-process` alone (the Python package) runs libsumo in
/// the interpreter that loaded it, so it can only where one is running. (A workspace build that
/// unifies `sumo-in-process` into a CLI without `sumo` has no interpreter, and says so.)
pub fn available() -> bool {
    cfg!(feature = "sumo") || (cfg!(feature = "sumo-in-process") && interpreter_running())
}

#[cfg(feature = "sumo-in-process")]
fn interpreter_running() -> bool {
    marvin_bridge::interpreter_running()
}

#[cfg(not(feature = "sumo-in-process"))]
fn interpreter_running() -> bool {
    false
}

/// The error of a SUMO co-simulation asked of a marvin built without the `sumo` feature.
pub fn without_feature() -> Error {
    sumo_err(
        "this marvin was built without the `sumo` feature (cargo build --no-default-features), \
         so it has no embedded Python to run libsumo in: build it with the default features \
         (`cargo build --release`, or `--features sumo`) to co-simulate with SUMO, or run the \
         scenario with `--traffic macro`",
    )
}

/// True if the venv holds an eclipse-sumo installation (`site-packages/sumo/bin`), found without
/// starting the interpreter. Its version is not checked here: [`setup`] checks it, and so does
/// the bridge when it starts SUMO.
pub fn venv_ready(venv: &Path) -> bool {
    Install::locate(venv).is_ok()
}

/// A Python venv that `marvin sumo setup` creates or installs into: what `python -m venv` and
/// pip put at its top level, and the requirements file marvin writes there.
pub const VENV_FOLDER: marvin_base::fsutil::FolderKind = marvin_base::fsutil::FolderKind {
    what: "a Python venv",
    markers: &["pyvenv.cfg"],
    entries: &[
        "pyvenv.cfg",
        "bin",
        "include",
        "lib",
        "lib64",
        "share",
        "etc",
        ".gitignore",
        "marvin-requirements.txt",
    ],
};

/// Creates the venv with the pinned packages, streaming pip's progress to the terminal.
/// Refuses, before installing anything, a folder that is neither absent, empty nor a venv.
pub fn setup(venv: &Path, python: &str) -> Result<()> {
    // A venv is installed into, never replaced, so a link to one is as good as the venv.
    let real = std::fs::canonicalize(venv).unwrap_or_else(|_| venv.to_path_buf());
    marvin_base::fsutil::check_output(&real, &VENV_FOLDER, &[])?;
    let req = venv.join("marvin-requirements.txt");
    let run = |cmd: &mut Command, what: &str| -> Result<()> {
        let status = cmd
            .status()
            .map_err(|e| sumo_err(format!("{what}: cannot run: {e}")))?;
        if status.success() {
            Ok(())
        } else {
            Err(sumo_err(format!("{what} failed ({status})")))
        }
    };
    if !venv.join("bin").join("python").exists() {
        marvin_base::progress::note(format!("creating {} with {python}", venv.display()));
        run(
            Command::new(python).arg("-m").arg("venv").arg(venv),
            &format!("{python} -m venv {}", venv.display()),
        )?;
    }
    marvin_base::fsutil::write_atomic(&req, marvin_bridge::REQUIREMENTS.as_bytes())?;
    marvin_base::progress::note(format!(
        "installing eclipse-sumo and libsumo {SUMO_VERSION} into {}",
        venv.display()
    ));
    run(
        Command::new(venv.join("bin").join("python"))
            .args([
                "-m",
                "pip",
                "install",
                "--disable-pip-version-check",
                "--progress-bar",
                "on",
                "-r",
            ])
            .arg(&req),
        "pip install",
    )?;
    let (_, v) = probe(venv)?;
    if v.libsumo != SUMO_VERSION {
        return Err(sumo_err(format!(
            "installed libsumo {} but marvin needs {SUMO_VERSION}",
            v.libsumo
        )));
    }
    Ok(())
}
