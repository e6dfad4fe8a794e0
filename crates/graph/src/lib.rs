//! A city as graphs: OSM extracts ([`osm`]) become the directed segment graph ([`graph`]); small
//! strongly connected graphs are drawn from it into datasets, with their shortest paths and the
//! graph an episode drives on ([`dataset`]); pictures are built here as data ([`picture`]) and
//! drawn by the layer that owns a drawing library.

pub mod dataset;
pub mod graph;
pub mod osm;
pub mod picture;

pub use marvin_base::error::{Error, Result};
