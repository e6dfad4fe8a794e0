//! Whole-city scenarios ([`scenario`]): scenario files, the fleet's draw, the run in the built-in
//! macroscopic model, result folders, route files and comparisons; and the SUMO co-simulation
//! through `marvin-bridge` ([`sumo`]): the region's network, background demand, and the loop
//! that hands SUMO's travel times to the fleet policy; and one run of a scenario on either
//! ([`run`]), which is what `marvin run` does.

pub mod run;
pub mod scenario;
pub mod sumo;

pub use marvin_base::error::{Error, Result};
