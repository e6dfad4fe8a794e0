//! marvin: routing a fleet of mapping vehicles across real cities.
//!
//! This crate is the top of the workspace: the command line's library parts (the paper's
//! [`report`], [`sweep`]s, and [`viz`], the plotters painter of every picture) over the layers,
//! which it re-exports under their module names so that one path names each thing:
//! `marvin-base` (error, fsutil, names, seed, project, process, progress), `marvin-graph`
//! ([`osm`], [`graph`], [`dataset`], [`picture`]), `marvin-core` ([`env`](mod@env),
//! [`traffic`], [`objective`], [`solver`], [`policy`], [`eval`]), `marvin-model` ([`model`],
//! [`train`]) and `marvin-sim` ([`scenario`], [`sumo`], [`run`](mod@run)). See ARCHITECTURE.md for the map.

pub mod report;
pub mod sweep;
pub mod viz;

pub use marvin_base::{error, fsutil, names, process, progress, project, seed};
pub use marvin_core::{env, eval, objective, policy, solver, traffic};
pub use marvin_graph::{dataset, graph, osm, picture};
pub use marvin_model::{model, train};
pub use marvin_sim::{run, scenario, sumo};

pub use error::{Error, Result};
