//! [`Backend`]: what a scenario run drives its fleet in — an episode model of
//! `marvin-core` (`none`, `macro`) in the built-in simulation, or SUMO through the
//! co-simulation. One typed name for the three words a scenario file and `--traffic` take, so
//! that "SUMO is not an episode model" is a type, not an error at run time.

use marvin_base::error::{Error, Result};
use marvin_core::traffic::EpisodeTraffic;
use std::fmt;
use std::str::FromStr;

/// Where a scenario runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Backend {
    /// The built-in episode simulation, its congestion from this model.
    Episode(EpisodeTraffic),
    /// SUMO's microscopic simulation, through the co-simulation.
    Sumo,
}

impl Backend {
    /// The built-in macroscopic model.
    pub const MACRO: Backend = Backend::Episode(EpisodeTraffic::Macro);

    /// Every backend, in the order lists show them.
    pub const ALL: [Backend; 3] = [
        Backend::Sumo,
        Backend::MACRO,
        Backend::Episode(EpisodeTraffic::None),
    ];

    /// The name in files and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Backend::Episode(t) => t.name(),
            Backend::Sumo => "sumo",
        }
    }

    /// The traffic model the fleet believes before it looks (its prior): the episode model, or
    /// under SUMO, whose congestion cannot be drawn offline, the macroscopic model.
    pub fn prior_traffic(self) -> EpisodeTraffic {
        match self {
            Backend::Episode(t) => t,
            Backend::Sumo => EpisodeTraffic::Macro,
        }
    }
}

impl fmt::Display for Backend {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Backend {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        Backend::ALL
            .into_iter()
            .find(|b| b.name() == s)
            .ok_or_else(|| {
                Error::Invalid(format!(
                    "unknown traffic model {s:?}; known: sumo, macro, none"
                ))
            })
    }
}

impl serde::Serialize for Backend {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        s.serialize_str(self.name())
    }
}

impl<'de> serde::Deserialize<'de> for Backend {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip() {
        for b in Backend::ALL {
            assert_eq!(b.name().parse::<Backend>().expect("known"), b);
        }
        assert_eq!(Backend::Sumo.prior_traffic(), EpisodeTraffic::Macro);
        let e = "vissim"
            .parse::<Backend>()
            .expect_err("unknown")
            .to_string();
        assert!(e.contains("\"vissim\"") && e.contains("sumo"), "{e}");
    }
}
