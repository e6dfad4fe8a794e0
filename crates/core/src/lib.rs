//! Fleet episodes: the mapping environment ([`env`](mod@env)) with hidden pass counts and
//! congestion ([`traffic`]), what a fleet is judged by ([`objective`]), the tour solver
//! ([`solver`]), the [`Policy`](env::Policy) interface with the baselines and the planners
//! ([`policy`]), and evaluation on a dataset's graphs ([`eval`]). Neither a network library nor
//! Python: the learned policies are `marvin-model`'s, SUMO is `marvin-sim`'s.

pub mod env;
pub mod eval;
pub mod objective;
pub mod policy;
pub mod solver;
pub mod traffic;

pub use marvin_base::error::{Error, Result};
