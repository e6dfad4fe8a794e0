//! libsumo driven from Rust (feature `python`): imported from the venv and driven through
//! `helper.py`, one interpreter crossing per simulation step. Every call goes through
//! `Python::attach`, so the same code runs in an interpreter pyo3 embeds on first use (feature
//! `embed`, the CLI) and in the interpreter that loaded a Python extension (the `marvin`
//! package), where the GIL is usually held already.

use crate::{
    BridgeError, Install, ReadMode, Result, StepReport, VehicleState, Versions, SUMO_VERSION,
};
use pyo3::prelude::*;
use pyo3::types::{PyList, PyModule, PyTuple};
use std::ffi::CString;
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

static HELPER: &str = include_str!("helper.py");

/// libsumo holds one global simulation per process.
static RUNNING: AtomicBool = AtomicBool::new(false);

fn sumo_err(call: &str, py: Python<'_>, e: PyErr) -> BridgeError {
    let kind = e
        .get_type(py)
        .name()
        .map(|n| n.to_string())
        .unwrap_or_default();
    let value = e.value(py).to_string();
    let message = if kind == "TraCIException" || kind == "FatalTraCIError" || kind.is_empty() {
        value
    } else {
        format!("{kind}: {value}")
    };
    BridgeError::Sumo {
        call: call.to_string(),
        message,
    }
}

/// Whether a Python interpreter runs in this process (the one that loaded an extension built
/// on this bridge, or one this bridge embedded): what an in-process co-simulation needs.
pub fn interpreter_running() -> bool {
    // SAFETY: `Py_IsInitialized` may be called at any time, before initialisation and without
    // holding the GIL (CPython's documentation says so); it only reads a flag.
    unsafe { pyo3::ffi::Py_IsInitialized() != 0 }
}

/// Imports libsumo from a venv and reports versions, without starting a simulation.
pub fn probe(venv: &Path) -> Result<(Install, Versions)> {
    let install = Install::locate(venv)?;
    let versions = Python::attach(|py| -> Result<Versions> {
        let helper = load_helper(py)?;
        import(py, &helper, &install)
    })?;
    Ok((install, versions))
}

fn load_helper(py: Python<'_>) -> Result<Py<PyModule>> {
    let code = CString::new(HELPER).map_err(|e| BridgeError::Sumo {
        call: "load helper".into(),
        message: e.to_string(),
    })?;
    let m = PyModule::from_code(
        py,
        &code,
        c"marvin_bridge_helper.py",
        c"marvin_bridge_helper",
    )
    .map_err(|e| sumo_err("load helper", py, e))?;
    Ok(m.unbind())
}

/// Checks that the venv was made with the embedded interpreter's Python (major.minor): a venv of
/// another Python holds compiled extensions this interpreter cannot load, which would surface as
/// an opaque ImportError.
fn check_python(py: Python<'_>, install: &Install) -> Result<()> {
    let v = py.version_info();
    let embedded = format!("{}.{}", v.major, v.minor);
    match &install.venv_python {
        Some(made) if !made.starts_with(&format!("{embedded}.")) && made != &embedded => {
            Err(BridgeError::Venv {
                path: install.venv.clone(),
                message: format!(
                    "was made with Python {made}, but marvin embeds Python {embedded}; remove it \
                     and run `marvin sumo setup` (or scripts/setup-sumo.sh with \
                     PYTHON=python{embedded})"
                ),
            })
        }
        _ => Ok(()),
    }
}

fn import(py: Python<'_>, helper: &Py<PyModule>, install: &Install) -> Result<Versions> {
    check_python(py, install)?;
    let site = install.site_packages.to_string_lossy().into_owned();
    let home = install.sumo_home.to_string_lossy().into_owned();
    let r = helper
        .bind(py)
        .call_method1("init", (site, home))
        .map_err(|e| sumo_err("import libsumo", py, e))?;
    let (libsumo, sumo, python, libsumo_path): (String, String, String, String) =
        r.extract().map_err(|e| sumo_err("import libsumo", py, e))?;
    Ok(Versions {
        libsumo,
        sumo,
        python,
        libsumo_path,
    })
}

/// A running libsumo simulation. Closed on drop.
pub struct Sumo {
    helper: Py<PyModule>,
    install: Install,
    versions: Versions,
    mode: ReadMode,
    open: bool,
    /// Total seconds spent in bridge calls (including SUMO's stepping).
    pub call_s: f64,
    /// Total seconds SUMO spent stepping.
    pub sumo_s: f64,
}

impl std::fmt::Debug for Sumo {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Sumo")
            .field("install", &self.install)
            .field("versions", &self.versions)
            .field("mode", &self.mode)
            .finish()
    }
}

impl Sumo {
    /// Starts SUMO with command-line `args` (without the program name) from the venv's libsumo.
    pub fn start(venv: &Path, args: &[String], mode: ReadMode) -> Result<Sumo> {
        let install = Install::locate(venv)?;
        if RUNNING.swap(true, Ordering::SeqCst) {
            return Err(BridgeError::AlreadyRunning);
        }
        let started = Python::attach(|py| -> Result<(Py<PyModule>, Versions)> {
            let helper = load_helper(py)?;
            let versions = import(py, &helper, &install)?;
            if versions.libsumo != SUMO_VERSION {
                return Err(BridgeError::Version {
                    found: versions.libsumo.clone(),
                    venv: install.venv.clone(),
                });
            }
            let mut full = vec![install.binary("sumo").to_string_lossy().into_owned()];
            full.extend(args.iter().cloned());
            helper
                .bind(py)
                .call_method1("start", (full,))
                .map_err(|e| sumo_err("start", py, e))?;
            Ok((helper, versions))
        });
        match started {
            Ok((helper, versions)) => Ok(Sumo {
                helper,
                install,
                versions,
                mode,
                open: true,
                call_s: 0.0,
                sumo_s: 0.0,
            }),
            Err(e) => {
                RUNNING.store(false, Ordering::SeqCst);
                Err(e)
            }
        }
    }

    /// Versions of the imported libsumo and interpreter.
    pub fn versions(&self) -> &Versions {
        &self.versions
    }

    /// How fleet vehicles are read.
    pub fn mode(&self) -> ReadMode {
        self.mode
    }

    /// Advances one step and reads the watched vehicles and the step's event lists.
    pub fn step(&mut self, watch: &[String]) -> Result<StepReport> {
        let t0 = Instant::now();
        let mode = match self.mode {
            ReadMode::Poll => 0,
            ReadMode::Subscribe => 1,
        };
        let mut rep = Python::attach(|py| -> Result<StepReport> {
            let ids = PyList::new(py, watch).map_err(|e| sumo_err("step", py, e))?;
            let r = self
                .helper
                .bind(py)
                .call_method1("step", (ids, mode))
                .map_err(|e| sumo_err("step", py, e))?;
            let t = r.cast::<PyTuple>().map_err(|e| BridgeError::Sumo {
                call: "step".into(),
                message: e.to_string(),
            })?;
            let get = |i: usize| t.get_item(i).map_err(|e| sumo_err("step", py, e));
            let ex = |e: PyErr| sumo_err("step", py, e);
            let states: Vec<Option<(String, i32)>> = get(2)?.extract().map_err(ex)?;
            Ok(StepReport {
                time: get(0)?.extract().map_err(ex)?,
                sumo_s: get(1)?.extract().map_err(ex)?,
                call_s: 0.0,
                vehicles: states
                    .into_iter()
                    .map(|s| s.map(|(road, route_index)| VehicleState { road, route_index }))
                    .collect(),
                departed: get(3)?.extract().map_err(ex)?,
                arrived: get(4)?.extract().map_err(ex)?,
                teleport_start: get(5)?.extract().map_err(ex)?,
                teleport_end: get(6)?.extract().map_err(ex)?,
                colliding: get(7)?.extract().map_err(ex)?,
                min_expected: get(8)?.extract().map_err(ex)?,
                loaded: get(9)?.extract().map_err(ex)?,
            })
        })?;
        rep.call_s = t0.elapsed().as_secs_f64();
        self.call_s += rep.call_s;
        self.sumo_s += rep.sumo_s;
        Ok(rep)
    }

    fn call<A>(&mut self, name: &str, what: &str, args: A) -> Result<Py<PyAny>>
    where
        A: for<'py> pyo3::call::PyCallArgs<'py>,
    {
        let t0 = Instant::now();
        let r = Python::attach(|py| {
            self.helper
                .bind(py)
                .call_method1(name, args)
                .map(|b| b.unbind())
                .map_err(|e| sumo_err(what, py, e))
        });
        self.call_s += t0.elapsed().as_secs_f64();
        r
    }

    /// Evaluates `libsumo.<domain>.<func>(*args)`, e.g. `("vehicle", "setRoute", (id, edges))`.
    fn libsumo<A>(&mut self, domain: &str, func: &str, args: A) -> Result<Py<PyAny>>
    where
        A: for<'py> pyo3::call::PyCallArgs<'py>,
    {
        let t0 = Instant::now();
        let what = format!("{domain}.{func}");
        let r = Python::attach(|py| {
            let ls = self
                .helper
                .bind(py)
                .getattr("ls")
                .map_err(|e| sumo_err(&what, py, e))?;
            ls.getattr(domain)
                .and_then(|d| d.call_method1(func, args))
                .map(|b| b.unbind())
                .map_err(|e| sumo_err(&what, py, e))
        });
        self.call_s += t0.elapsed().as_secs_f64();
        r
    }

    fn extract<T>(&self, what: &str, v: Py<PyAny>) -> Result<T>
    where
        T: for<'a, 'py> FromPyObject<'a, 'py>,
    {
        Python::attach(|py| {
            v.bind(py).extract::<T>().map_err(|e| BridgeError::Sumo {
                call: what.to_string(),
                message: e.into().to_string(),
            })
        })
    }

    /// Simulation time, seconds.
    pub fn time(&mut self) -> Result<f64> {
        let v = self.libsumo("simulation", "getTime", ())?;
        self.extract("simulation.getTime", v)
    }

    /// Defines a vehicle type copied from SUMO's default passenger car, with a colour.
    pub fn add_type(&mut self, id: &str, rgba: [u8; 4]) -> Result<()> {
        self.call("add_type", "vehicletype.copy", (id, rgba.to_vec()))?;
        Ok(())
    }

    /// Inserts a vehicle on the first edge of `edges` (a new route `route_id`), departing `depart`
    /// (`"now"` or seconds), from the start of the edge at speed 0.
    pub fn add_vehicle(
        &mut self,
        id: &str,
        route_id: &str,
        edges: &[String],
        vtype: &str,
        depart: &str,
    ) -> Result<()> {
        self.call(
            "add",
            &format!("vehicle.add({id})"),
            (id, route_id, edges.to_vec(), vtype, depart),
        )?;
        Ok(())
    }

    /// Subscribes to a vehicle's edge and route index (for [`ReadMode::Subscribe`]).
    pub fn subscribe(&mut self, id: &str) -> Result<()> {
        self.call("subscribe", &format!("vehicle.subscribe({id})"), (id,))?;
        Ok(())
    }

    /// Replaces a vehicle's route; the first edge must be the one it is on.
    pub fn set_route(&mut self, id: &str, edges: &[String]) -> Result<()> {
        self.libsumo("vehicle", "setRoute", (id, edges.to_vec()))?;
        Ok(())
    }

    /// Removes a vehicle from the network (reason: SUMO's REMOVE_VAPORIZED).
    pub fn remove_vehicle(&mut self, id: &str) -> Result<()> {
        self.libsumo("vehicle", "remove", (id, 2))?;
        Ok(())
    }

    /// A vehicle's current edge.
    pub fn road_id(&mut self, id: &str) -> Result<String> {
        let v = self.libsumo("vehicle", "getRoadID", (id,))?;
        self.extract("vehicle.getRoadID", v)
    }

    /// A vehicle's index along its route.
    pub fn route_index(&mut self, id: &str) -> Result<i32> {
        let v = self.libsumo("vehicle", "getRouteIndex", (id,))?;
        self.extract("vehicle.getRouteIndex", v)
    }

    /// A vehicle's current route.
    pub fn route(&mut self, id: &str) -> Result<Vec<String>> {
        let v = self.libsumo("vehicle", "getRoute", (id,))?;
        self.extract("vehicle.getRoute", v)
    }

    /// Vehicles on the network now.
    pub fn vehicle_count(&mut self) -> Result<usize> {
        let v = self.libsumo("vehicle", "getIDCount", ())?;
        self.extract("vehicle.getIDCount", v)
    }

    /// Ends the simulation (writes SUMO's output files). Safe to call twice.
    pub fn close(&mut self) -> Result<()> {
        if !self.open {
            return Ok(());
        }
        self.open = false;
        RUNNING.store(false, Ordering::SeqCst);
        self.call("close", "close", ())?;
        Ok(())
    }
}

impl Drop for Sumo {
    fn drop(&mut self) {
        let _ = self.close();
    }
}

#[cfg(all(test, feature = "embed"))]
mod tests {
    use super::*;
    use std::path::PathBuf;

    /// A venv made with another Python is refused before libsumo is imported, saying what to do.
    #[test]
    fn a_venv_of_another_python_is_refused() {
        let install = |v: &str| Install {
            venv: PathBuf::from("/tmp/venv"),
            site_packages: PathBuf::from("/tmp/venv/lib/python/site-packages"),
            sumo_home: PathBuf::from("/tmp/venv/lib/python/site-packages/sumo"),
            venv_python: Some(v.to_string()),
        };
        Python::attach(|py| {
            let v = py.version_info();
            let own = format!("{}.{}.{}", v.major, v.minor, v.patch);
            assert!(check_python(py, &install(&own)).is_ok());
            let e = check_python(py, &install("2.7.18"))
                .expect_err("another Python")
                .to_string();
            assert!(
                e.contains("2.7.18") && e.contains("marvin sumo setup"),
                "{e}"
            );
        });
    }
}
