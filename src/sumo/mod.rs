//! SUMO co-simulation (SPEC §9): the region as a SUMO network ([`net`]), background traffic
//! ([`demand`]), the co-simulation loop that dispatches fleet vehicles by a [`Policy`]
//! ([`cosim`]), and the result folder ([`report`]).
//!
//! SUMO itself is reached through the `marvin-bridge` crate (libsumo in an embedded CPython);
//! its Python packages live in a virtual environment the project creates (`marvin sumo setup`).
//!
//! [`Policy`]: crate::policy::Policy

pub mod cosim;
pub mod demand;
pub mod net;
pub mod report;

use crate::error::{Error, Result};
pub use marvin_bridge::{Install, ReadMode, Versions, SUMO_VERSION};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// The venv to use: `$MARVIN_VENV` if set, else `<root>/.venv`.
pub fn venv_path(root: &Path) -> PathBuf {
    match std::env::var_os("MARVIN_VENV") {
        Some(v) if !v.is_empty() => PathBuf::from(v),
        _ => root.join(".venv"),
    }
}

/// The repository root when running from a checkout (where `bridge/requirements.txt` is), else
/// the current directory.
pub fn project_root() -> PathBuf {
    let manifest = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    if manifest.join("bridge").join("requirements.txt").is_file() {
        manifest
    } else {
        PathBuf::from(".")
    }
}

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
    let lines: Vec<&str> = text.lines().filter(|l| !l.trim().is_empty()).collect();
    lines[lines.len().saturating_sub(8)..].join("\n")
}

/// True if the venv holds an eclipse-sumo installation (`site-packages/sumo/bin`), found without
/// starting the interpreter. Its version is not checked here: [`setup`] checks it, and so does
/// the bridge when it starts SUMO.
pub fn venv_ready(venv: &Path) -> bool {
    Install::locate(venv).is_ok()
}

/// Creates the venv with the pinned packages, streaming pip's progress to the terminal.
pub fn setup(venv: &Path, python: &str) -> Result<()> {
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
        eprintln!("creating {} with {python}", venv.display());
        run(
            Command::new(python).arg("-m").arg("venv").arg(venv),
            &format!("{python} -m venv {}", venv.display()),
        )?;
    }
    crate::fsutil::write_atomic(&req, marvin_bridge::REQUIREMENTS.as_bytes())?;
    eprintln!(
        "installing eclipse-sumo and libsumo {SUMO_VERSION} into {}",
        venv.display()
    );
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
    let (_, v) = marvin_bridge::probe(venv).map_err(bridge_err)?;
    if v.libsumo != SUMO_VERSION {
        return Err(sumo_err(format!(
            "installed libsumo {} but marvin needs {SUMO_VERSION}",
            v.libsumo
        )));
    }
    Ok(())
}
