//! The MARVIN network on candle ([`model`]): the value-iteration network with learned
//! communication, its weights files and the learned policies; and its training by imitation,
//! DAgger and reinforcement ([`train`]).

pub mod model;
pub mod train;

pub use marvin_base::error::{Error, Result};
