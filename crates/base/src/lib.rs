//! The plumbing every layer of marvin shares: the one [`Error`] type (every variant about a file
//! names it), reading inputs and writing output folders without ever removing what marvin did not
//! write ([`fsutil`]), the serde names of enums on the command line and in files ([`names`]),
//! seeds ([`seed`]), where the project's models and venv are ([`project`]), child processes that
//! die with their parent ([`process`]) and progress on a terminal or in a log ([`progress`]).

pub mod error;
pub mod fsutil;
pub mod names;
pub mod process;
pub mod progress;
pub mod project;
pub mod seed;

pub use error::{Error, Result};
