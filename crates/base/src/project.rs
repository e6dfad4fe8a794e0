//! Where marvin finds the files of its project: the shipped weights (`models/`), the Python venv
//! with SUMO and Ray (`.venv`) and the helper scripts (`scripts/`).
//!
//! Each is found the same way, first match wins: an explicit option (`--models DIR`), then an
//! environment variable (`MARVIN_MODELS`, `MARVIN_VENV`; `MARVIN_HOME` names the project folder
//! holding all three), then the checkout the running binary belongs to (walking up from the
//! executable to the folder holding `bridge/requirements.txt` and `models/`, so that
//! `target/release/marvin` finds its repository from any current folder), then the checkout the
//! binary was built from, then the current folder.

use std::fmt;
use std::path::{Path, PathBuf};

/// Folder of the shipped weights, inside the project folder.
pub const MODELS: &str = "models";
/// Folder of the Python venv, inside the project folder.
pub const VENV: &str = ".venv";
/// Folder of the helper scripts, inside the project folder.
pub const SCRIPTS: &str = "scripts";

/// Environment variable naming the project folder.
pub const HOME_VAR: &str = "MARVIN_HOME";
/// Environment variable naming the models folder.
pub const MODELS_VAR: &str = "MARVIN_MODELS";
/// Environment variable naming the venv.
pub const VENV_VAR: &str = "MARVIN_VENV";

/// Why a folder was chosen, for messages that must say where marvin looked.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Source {
    /// A command-line option (its flag).
    Option(&'static str),
    /// An environment variable (its name).
    Env(&'static str),
    /// The checkout holding the running executable (its path).
    Executable(PathBuf),
    /// The checkout the binary was compiled in.
    Build,
    /// The current folder: no project was found.
    CurrentFolder,
}

impl fmt::Display for Source {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Source::Option(flag) => write!(f, "from {flag}"),
            Source::Env(var) => write!(f, "from ${var}"),
            Source::Executable(exe) => {
                write!(f, "in the checkout of the running {}", exe.display())
            }
            Source::Build => f.write_str("in the checkout marvin was built from"),
            Source::CurrentFolder => {
                f.write_str("in the current folder (no marvin checkout found)")
            }
        }
    }
}

/// A folder of the project and why it is the one.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Located {
    /// The folder.
    pub path: PathBuf,
    /// Where it came from.
    pub source: Source,
}

impl fmt::Display for Located {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} ({})", self.path.display(), self.source)
    }
}

/// The project folder: `$MARVIN_HOME`, else the checkout of the running executable, else the
/// checkout marvin was built from, else the current folder.
pub fn root() -> Located {
    if let Some(home) = env_path(HOME_VAR) {
        return Located {
            path: home,
            source: Source::Env(HOME_VAR),
        };
    }
    if let Ok(exe) = std::env::current_exe() {
        // The link's target: a symlink in ~/bin still belongs to its checkout.
        let exe = exe.canonicalize().unwrap_or(exe);
        if let Some(dir) = exe.ancestors().skip(1).find(|d| is_checkout(d)) {
            return Located {
                path: dir.to_path_buf(),
                source: Source::Executable(exe.clone()),
            };
        }
    }
    // Only where the binary was installed elsewhere (cargo install) and the checkout it was
    // built in is still there.
    let built = build_checkout();
    if is_checkout(&built) {
        return Located {
            path: built,
            source: Source::Build,
        };
    }
    Located {
        path: PathBuf::from("."),
        source: Source::CurrentFolder,
    }
}

/// The models folder: `explicit` (the `--models` option), else `$MARVIN_MODELS`, else
/// `models/` of the [`root`].
pub fn models(explicit: Option<&Path>) -> Located {
    inside(explicit.map(|p| (p, "--models")), MODELS_VAR, MODELS)
}

/// The Python venv: `$MARVIN_VENV`, else `.venv` of the [`root`].
pub fn venv() -> Located {
    inside(None, VENV_VAR, VENV)
}

/// A helper script of the project: `scripts/<name>` of the [`root`].
pub fn script(name: &str) -> Located {
    let root = root();
    Located {
        path: root.path.join(SCRIPTS).join(name),
        source: root.source,
    }
}

/// `explicit`, else the variable `var`, else `name` inside the [`root`].
fn inside(explicit: Option<(&Path, &'static str)>, var: &'static str, name: &str) -> Located {
    if let Some((path, flag)) = explicit {
        return Located {
            path: path.to_path_buf(),
            source: Source::Option(flag),
        };
    }
    if let Some(path) = env_path(var) {
        return Located {
            path,
            source: Source::Env(var),
        };
    }
    let root = root();
    Located {
        path: root.path.join(name),
        source: root.source,
    }
}

/// The path in the environment variable `var`; an empty one counts as unset.
fn env_path(var: &str) -> Option<PathBuf> {
    std::env::var_os(var)
        .filter(|v| !v.is_empty())
        .map(PathBuf::from)
}

/// Whether `dir` is a marvin checkout: it holds the bridge's requirements and the models.
fn is_checkout(dir: &Path) -> bool {
    dir.join("bridge").join("requirements.txt").is_file() && dir.join(MODELS).is_dir()
}

/// The checkout this crate was built in: two folders above its manifest (`crates/base`).
fn build_checkout() -> PathBuf {
    let manifest = Path::new(env!("CARGO_MANIFEST_DIR"));
    manifest
        .ancestors()
        .nth(2)
        .unwrap_or(manifest)
        .to_path_buf()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_build_checkout_is_a_checkout_and_an_empty_folder_is_not() {
        assert!(is_checkout(&build_checkout()));
        let dir = tempfile::tempdir().unwrap();
        assert!(!is_checkout(dir.path()));
    }

    #[test]
    fn an_explicit_folder_wins_and_says_so() {
        let m = models(Some(Path::new("/x/models")));
        assert_eq!(m.path, Path::new("/x/models"));
        assert_eq!(m.to_string(), "/x/models (from --models)");
    }
}
