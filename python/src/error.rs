//! The package's errors and the Python exceptions they become: a library error (a dataset folder
//! that is not one, a bad pass distribution, too many agents) is a `MarvinError`; an action the
//! mask forbids an `InvalidActionError`; stepping an episode that has ended an
//! `EpisodeFinishedError`. All three are `ValueError`s, so `except ValueError` catches them.

use pyo3::create_exception;
use pyo3::exceptions::PyValueError;
use pyo3::PyErr;

create_exception!(
    _marvin,
    MarvinError,
    PyValueError,
    "An error of marvin's library: bad settings, a folder that is not a dataset, a method \
     without weights."
);
create_exception!(
    _marvin,
    InvalidActionError,
    MarvinError,
    "An action outside the action mask, or a vehicle that is not the one deciding."
);
create_exception!(
    _marvin,
    EpisodeFinishedError,
    MarvinError,
    "A step or a decision asked of an episode that has ended."
);

/// What can go wrong below Python.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// From the library crates.
    #[error(transparent)]
    Marvin(#[from] marvin_base::error::Error),
    /// An action the mask forbids.
    #[error("{0}")]
    Action(String),
    /// The episode has ended.
    #[error("{0}")]
    Finished(String),
}

/// Results of this crate.
pub type Result<T> = std::result::Result<T, Error>;

impl From<Error> for PyErr {
    fn from(e: Error) -> PyErr {
        match &e {
            Error::Marvin(_) => MarvinError::new_err(e.to_string()),
            Error::Action(_) => InvalidActionError::new_err(e.to_string()),
            Error::Finished(_) => EpisodeFinishedError::new_err(e.to_string()),
        }
    }
}

/// A library error with this message.
pub fn invalid(msg: impl Into<String>) -> Error {
    Error::Marvin(marvin_base::error::Error::Invalid(msg.into()))
}
