//! Bridge from marvin to SUMO's libsumo through an embedded Python interpreter (pyo3).
//!
//! libsumo is SUMO compiled into a Python extension: one simulation per process, driven by
//! direct calls instead of TraCI's socket protocol. The bridge embeds CPython, puts the project's
//! virtual environment on `sys.path`, imports libsumo, and exposes the calls the co-simulation
//! loop needs. Per-step work goes through one helper function (`helper.py`) that steps SUMO and
//! reads every watched vehicle in one interpreter crossing, so the bridge's cost does not grow
//! with one Python call per vehicle.
//!
//! Features: `python` holds the pyo3 code and runs in whatever interpreter the process has (a
//! Python extension's); `embed` adds pyo3's `auto-initialize`, so that a program (the CLI) gets
//! an interpreter embedded on first use. Neither: nothing links libpython.
//!
//! Every Python or SUMO exception becomes a [`BridgeError`] carrying SUMO's own message.

use std::path::{Path, PathBuf};

#[cfg(feature = "python")]
mod python;
#[cfg(feature = "python")]
pub use python::{interpreter_running, probe, Sumo};

/// The SUMO version `bridge/requirements.txt` pins; the bridge refuses any other.
pub const SUMO_VERSION: &str = "1.28.0";

/// The pinned requirements file, so the tool can create the venv without the source tree.
pub const REQUIREMENTS: &str = include_str!("../requirements.txt");

/// What can go wrong between marvin and SUMO.
#[derive(Debug, thiserror::Error)]
pub enum BridgeError {
    /// The virtual environment is missing or has no site-packages.
    #[error("SUMO virtual environment {}: {message}", path.display())]
    Venv {
        /// Venv folder that was looked at.
        path: PathBuf,
        /// What is wrong with it.
        message: String,
    },
    /// The installed SUMO is not the pinned version.
    #[error("SUMO version mismatch: {found} installed in {}, marvin needs {SUMO_VERSION} (run `marvin sumo setup`)", venv.display())]
    Version {
        /// Version libsumo reports.
        found: String,
        /// Venv it came from.
        venv: PathBuf,
    },
    /// A libsumo call raised: SUMO's message is kept verbatim.
    #[error("SUMO {call}: {message}")]
    Sumo {
        /// Which bridge call failed.
        call: String,
        /// SUMO's (or Python's) message.
        message: String,
    },
    /// A second simulation was started in the same process.
    #[error("a SUMO simulation is already running in this process (libsumo allows one)")]
    AlreadyRunning,
}

/// Result alias of the bridge.
pub type Result<T, E = BridgeError> = std::result::Result<T, E>;

/// Paths of a SUMO installation inside a virtual environment.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Install {
    /// The venv folder.
    pub venv: PathBuf,
    /// Its `site-packages`.
    pub site_packages: PathBuf,
    /// SUMO_HOME (`site-packages/sumo`).
    pub sumo_home: PathBuf,
    /// Python version the venv was made with (from `pyvenv.cfg`).
    pub venv_python: Option<String>,
}

impl Install {
    /// Locates site-packages and SUMO_HOME in `venv` without starting Python.
    pub fn locate(venv: &Path) -> Result<Install> {
        let lib = venv.join("lib");
        let entries = std::fs::read_dir(&lib).map_err(|e| BridgeError::Venv {
            path: venv.to_path_buf(),
            message: format!(
                "cannot read {}: {e} (run `marvin sumo setup`)",
                lib.display()
            ),
        })?;
        let mut site = None;
        for e in entries.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            let sp = e.path().join("site-packages");
            if name.starts_with("python") && sp.is_dir() {
                site = Some(sp);
                break;
            }
        }
        let site_packages = site.ok_or_else(|| BridgeError::Venv {
            path: venv.to_path_buf(),
            message: "no lib/python*/site-packages (run `marvin sumo setup`)".into(),
        })?;
        let sumo_home = site_packages.join("sumo");
        if !sumo_home.join("bin").is_dir() {
            return Err(BridgeError::Venv {
                path: venv.to_path_buf(),
                message: "eclipse-sumo is not installed (run `marvin sumo setup`)".into(),
            });
        }
        let venv_python = std::fs::read_to_string(venv.join("pyvenv.cfg"))
            .ok()
            .and_then(|cfg| {
                cfg.lines()
                    .filter_map(|l| l.split_once('='))
                    .find(|(k, _)| matches!(k.trim(), "version" | "version_info"))
                    .map(|(_, v)| v.trim().to_string())
            });
        Ok(Install {
            venv: venv.to_path_buf(),
            site_packages,
            sumo_home,
            venv_python,
        })
    }

    /// A SUMO command-line tool shipped with eclipse-sumo (`netconvert`, `sumo`, `duarouter`).
    pub fn binary(&self, name: &str) -> PathBuf {
        self.sumo_home.join("bin").join(name)
    }

    /// The process environment libsumo reads: `SUMO_HOME` (this install), and `PROJ_LIB` and
    /// `PROJ_DATA` (its projection data). Importing libsumo sets whichever of these is missing
    /// from Python, and setting the environment while other threads run is undefined behaviour
    /// in C; so a program sets them before it starts any thread (marvin's `main` does), and the
    /// import then changes nothing.
    pub fn environment(&self) -> [(&'static str, PathBuf); 3] {
        let proj = self.sumo_home.join("data").join("proj");
        [
            ("SUMO_HOME", self.sumo_home.clone()),
            ("PROJ_LIB", proj.clone()),
            ("PROJ_DATA", proj),
        ]
    }

    /// A Python tool under SUMO_HOME/tools (e.g. `randomTrips.py`).
    pub fn tool(&self, name: &str) -> PathBuf {
        self.sumo_home.join("tools").join(name)
    }
}

/// Versions found when the bridge imported libsumo.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Versions {
    /// `libsumo.__version__`.
    pub libsumo: String,
    /// SUMO's own version string (`libsumo.getVersion()`).
    pub sumo: String,
    /// Version of the embedded interpreter.
    pub python: String,
    /// Where libsumo was imported from.
    pub libsumo_path: String,
}

/// One fleet vehicle as seen after a step: its edge (`:...` inside junctions, empty while
/// teleporting) and its index along its current route.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct VehicleState {
    /// Current edge id.
    pub road: String,
    /// Index of the current edge in the vehicle's route.
    pub route_index: i32,
}

/// What one simulation step produced.
#[derive(Debug, Clone, Default)]
pub struct StepReport {
    /// Simulation time after the step, seconds.
    pub time: f64,
    /// Seconds SUMO itself spent in `simulationStep` (measured inside Python).
    pub sumo_s: f64,
    /// Seconds the whole bridge call took (step, reads, conversions).
    pub call_s: f64,
    /// One entry per watched vehicle, `None` if it is not in the network.
    pub vehicles: Vec<Option<VehicleState>>,
    /// Vehicles that entered the network this step.
    pub departed: Vec<String>,
    /// Vehicles that left the network this step.
    pub arrived: Vec<String>,
    /// Vehicles that started a teleport this step.
    pub teleport_start: Vec<String>,
    /// Vehicles that ended a teleport this step.
    pub teleport_end: Vec<String>,
    /// Vehicles involved in a collision this step.
    pub colliding: Vec<String>,
    /// Vehicles in the network or still waiting to be inserted.
    pub min_expected: i32,
    /// Vehicles loaded this step.
    pub loaded: i32,
}

/// How fleet vehicles are read each step.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ReadMode {
    /// `vehicle.getRoadID` / `getRouteIndex` per vehicle, inside the one helper call.
    #[default]
    Poll,
    /// libsumo variable subscriptions, read with `getAllSubscriptionResults`.
    Subscribe,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fails(venv: &Path) -> String {
        match Install::locate(venv) {
            Err(e) => e.to_string(),
            Ok(i) => panic!("located {i:?}"),
        }
    }

    /// `Install::locate` on hand-made folders: each missing piece is named with what to do,
    /// and a complete venv gives its paths and the Python it was made with.
    #[test]
    fn locate_names_what_is_missing() {
        let dir = tempfile::tempdir().expect("tempdir");
        let venv = dir.path().join(".venv");
        let e = fails(&venv);
        assert!(
            e.contains("cannot read") && e.contains("marvin sumo setup"),
            "{e}"
        );
        let site = venv.join("lib/python3.11/site-packages");
        std::fs::create_dir_all(&site).expect("mkdir");
        let e = fails(&venv);
        assert!(e.contains("eclipse-sumo is not installed"), "{e}");
        std::fs::create_dir_all(site.join("sumo/bin")).expect("mkdir");
        std::fs::write(
            venv.join("pyvenv.cfg"),
            "home = /usr/bin\nversion = 3.11.7\ninclude-system-site-packages = false\n",
        )
        .expect("cfg");
        let i = Install::locate(&venv).expect("a complete venv");
        assert_eq!(i.site_packages, site);
        assert_eq!(i.sumo_home, site.join("sumo"));
        assert_eq!(i.venv_python.as_deref(), Some("3.11.7"));
        assert_eq!(i.binary("sumo"), site.join("sumo/bin/sumo"));
    }

    /// Without site-packages under lib/python*, the venv is refused.
    #[test]
    fn locate_needs_site_packages() {
        let dir = tempfile::tempdir().expect("tempdir");
        std::fs::create_dir_all(dir.path().join("lib/python3.11")).expect("mkdir");
        let e = fails(dir.path());
        assert!(e.contains("no lib/python*/site-packages"), "{e}");
    }
}
