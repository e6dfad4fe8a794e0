//! marvin: routing a fleet of mapping vehicles across real cities.
//!
//! The data flows OSM extract ([`osm`]) -> directed segment graph ([`graph`]) -> datasets of
//! small city graphs ([`dataset`]) -> fleet episodes ([`env`](mod@env), with [`traffic`], the
//! baseline [`policy`]s and the tour [`solver`]) -> the learned network ([`model`], [`train`])
//! -> evaluation, scenario runs and the paper's report ([`eval`], [`scenario`], [`sumo`],
//! [`report`]); [`viz`] draws and exports along the way. See ARCHITECTURE.md for the whole map.

pub mod dataset;
pub mod env;
pub mod error;
pub mod eval;
pub mod fsutil;
pub mod graph;
pub mod model;
pub mod names;
pub mod objective;
pub mod osm;
pub mod policy;
pub mod process;
pub mod progress;
pub mod project;
pub mod report;
pub mod scenario;
pub mod seed;
pub mod solver;
pub mod sumo;
pub mod sweep;
pub mod traffic;
pub mod train;
pub mod viz;

pub use error::{Error, Result};
