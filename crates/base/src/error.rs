//! The library's error type: every variant about a file names it and what is wrong with it;
//! `Invalid` (a bad argument), `Model` and `Sumo` carry a message instead.

use std::path::PathBuf;

/// Errors raised while reading inputs or writing outputs.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The file could not be opened or read.
    #[error("{}: {source}", path.display())]
    Io {
        /// File that failed.
        path: PathBuf,
        /// Underlying I/O error.
        source: std::io::Error,
    },
    /// The file exists but holds no bytes.
    #[error("{}: the file is empty", path.display())]
    Empty {
        /// File that is empty.
        path: PathBuf,
    },
    /// The file is neither OSM XML (plain or gzip) nor OSM PBF.
    #[error("{}: not an OpenStreetMap file ({reason})", path.display())]
    NotOsm {
        /// Offending file.
        path: PathBuf,
        /// What was found instead.
        reason: String,
    },
    /// OSM XML that does not parse.
    #[error("{}: XML error at line {line}, column {column} (byte {offset}): {message}", path.display())]
    Xml {
        /// Offending file.
        path: PathBuf,
        /// 1-based line of the error.
        line: usize,
        /// 1-based column of the error.
        column: usize,
        /// Byte offset (of the decompressed stream for `.gz`).
        offset: u64,
        /// What the parser reported.
        message: String,
    },
    /// A PBF file whose block cannot be read or decoded.
    #[error("{}: PBF block {block} (byte offset {offset}): {message}", path.display())]
    Pbf {
        /// Offending file.
        path: PathBuf,
        /// 0-based index of the block.
        block: usize,
        /// Byte offset of the block in the file.
        offset: u64,
        /// What the decoder reported.
        message: String,
    },
    /// The file parsed but has no drivable roads at all.
    #[error("{}: no drivable roads in this extract ({detail})", path.display())]
    NoRoads {
        /// Offending file.
        path: PathBuf,
        /// What was found.
        detail: String,
    },
    /// An invalid argument or option value.
    #[error("{0}")]
    Invalid(String),
    /// Drawing a picture failed.
    #[error("{}: cannot draw: {message}", path.display())]
    Draw {
        /// Output file.
        path: PathBuf,
        /// What the drawing backend reported.
        message: String,
    },
    /// Encoding a route file (GPX, CSV) failed.
    #[error("{}: cannot write: {message}", path.display())]
    Export {
        /// Output file.
        path: PathBuf,
        /// What the encoder reported.
        message: String,
    },
    /// A dataset file that cannot be read: wrong magic, other format version, or corrupt.
    #[error("{}: {message}", path.display())]
    Dataset {
        /// Offending file.
        path: PathBuf,
        /// What is wrong with it.
        message: String,
    },
    /// Writing JSON failed.
    #[error("{}: {source}", path.display())]
    Json {
        /// Output file.
        path: PathBuf,
        /// Underlying serde error.
        source: serde_json::Error,
    },
    /// A network or training failure (tensor shapes, numerical errors, bad weights).
    #[error("model: {message}")]
    Model {
        /// What went wrong.
        message: String,
    },
    /// A scenario file that cannot be used: the key and line say where.
    #[error("{}", at_line(path, *line, message))]
    Scenario {
        /// Scenario file.
        path: PathBuf,
        /// 1-based line of the offending key (0 if unknown).
        line: usize,
        /// What is wrong, naming the key.
        message: String,
    },
    /// SUMO (netconvert, the simulation or the bridge to it) failed.
    #[error("SUMO: {message}")]
    Sumo {
        /// What SUMO or the bridge reported.
        message: String,
    },
}

/// Result alias for the library.
pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    /// Wraps an I/O error with the path it concerns.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            source,
        }
    }
}

/// `file:line: message`, or `file: message` where the line is not known.
fn at_line(path: &std::path::Path, line: usize, message: &str) -> String {
    match line {
        0 => format!("{}: {message}", path.display()),
        l => format!("{}:{l}: {message}", path.display()),
    }
}

/// The message a panic carried (a `&str` or `String` payload, as `panic!` and the standard
/// library's checks give), for an error that reports the panic instead of crashing.
pub fn panic_text(payload: &(dyn std::any::Any + Send)) -> String {
    payload
        .downcast_ref::<&str>()
        .map(|s| (*s).to_string())
        .or_else(|| payload.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "unknown".into())
}
