//! What the fleet is judged by: the one definition of each objective, used by the solver, the
//! baselines, the learned policies' rewards, `marvin eval`, `marvin report` and the scenarios.
//!
//! - [`Objective::Paper`] — the paper's protocol (and the original implementation's): cost is the
//!   sum of the vehicles' travel times, returns home included; every vehicle keeps working until
//!   every segment is mapped (no retire action), and the oracle's and the re-planner's tours are
//!   balanced: of the S pass-expanded sites each vehicle covers ⌊S/L⌋ or ⌈S/L⌉ ([`Balance`]).
//! - [`Objective::FleetHours`] — the sum of the travel times with vehicles free to stay home:
//!   under it the cheapest fleet at small sizes is often one vehicle.
//! - [`Objective::Makespan`] — the time at which the last vehicle is back home, ties broken by
//!   the sum (the search key is `max + MAKESPAN_TIE · sum`, see [`Objective::search_key`]).
//!
//! Whatever the objective, results always report both the fleet-hours and the makespan.

use marvin_base::error::{Error, Result};
use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

/// Weight of the sum in the makespan objective's search key: small enough that a second of
/// makespan outweighs any realistic difference of the sum (1,000 s), large enough that the
/// vehicles that do not set the makespan still drive short tours.
pub const MAKESPAN_TIE: f64 = 1e-3;

/// The fleet's objective.
#[derive(
    Debug, Clone, Copy, Default, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize,
)]
#[serde(rename_all = "kebab-case")]
pub enum Objective {
    /// The paper's protocol: min-sum, every vehicle working, balanced oracle tours.
    #[default]
    Paper,
    /// Min-sum with vehicles free to stay home.
    FleetHours,
    /// Min-max: the last vehicle home, ties broken by the sum.
    Makespan,
}

impl Objective {
    /// Every objective, in report order.
    pub const ALL: [Objective; 3] = [Objective::Paper, Objective::FleetHours, Objective::Makespan];

    /// The name used on the command line, in files and in reports.
    pub fn name(self) -> &'static str {
        match self {
            Objective::Paper => "paper",
            Objective::FleetHours => "fleet-hours",
            Objective::Makespan => "makespan",
        }
    }

    /// One line for tables and help texts.
    pub fn describe(self) -> &'static str {
        match self {
            Objective::Paper => {
                "the paper's protocol: sum of travel times, every vehicle working, balanced tours"
            }
            Objective::FleetHours => "sum of travel times, vehicles free to stay home",
            Objective::Makespan => "time until the last vehicle is home, ties broken by the sum",
        }
    }

    /// Whether a policy may retire a vehicle (send it home for good) whenever work remains.
    /// Under `paper` it may not: a vehicle goes home only where the balance rule leaves it no
    /// share of what remains (the balanced solvers' plans, and `model::may_retire`).
    pub fn allows_retire(self) -> bool {
        !matches!(self, Objective::Paper)
    }

    /// The balance rule for `sites` sites over `vehicles` vehicles, or `None` where the
    /// objective has none.
    pub fn balance(self, sites: usize, vehicles: usize) -> Option<Balance> {
        match self {
            Objective::Paper if vehicles > 0 => Some(Balance::new(sites, vehicles)),
            _ => None,
        }
    }

    /// The cost of a fleet whose vehicles each took `times` (seconds, return home included):
    /// the sum, or for `makespan` the largest. The one definition every table uses.
    pub fn cost(self, times: &[f64]) -> f64 {
        match self {
            Objective::Paper | Objective::FleetHours => times.iter().sum(),
            Objective::Makespan => times.iter().copied().fold(0.0, f64::max),
        }
    }

    /// What the solver minimises: [`Objective::cost`], plus for `makespan` the sum weighted by
    /// [`MAKESPAN_TIE`] to break ties.
    pub fn search_key(self, times: &[f64]) -> f64 {
        match self {
            Objective::Makespan => self.cost(times) + MAKESPAN_TIE * times.iter().sum::<f64>(),
            _ => self.cost(times),
        }
    }
}

impl fmt::Display for Objective {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Objective {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        Objective::ALL
            .into_iter()
            .find(|o| o.name() == s)
            .ok_or_else(|| {
                Error::Invalid(format!(
                    "unknown objective {s:?}; known: {}",
                    Objective::ALL.map(Objective::name).join(", ")
                ))
            })
    }
}

/// The paper's balance rule: each vehicle covers `lo` = ⌊S/L⌋ or `hi` = ⌈S/L⌉ sites, so exactly
/// `S mod L` vehicles take `hi`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Balance {
    /// Fewest sites a vehicle covers.
    pub lo: usize,
    /// Most sites a vehicle covers.
    pub hi: usize,
    /// How many vehicles cover `hi` sites when `hi > lo`.
    pub at_hi: usize,
}

impl Balance {
    /// The rule for `sites` sites over `vehicles` (at least one) vehicles.
    pub fn new(sites: usize, vehicles: usize) -> Self {
        let v = vehicles.max(1);
        let (lo, r) = (sites / v, sites % v);
        Balance {
            lo,
            hi: lo + usize::from(r > 0),
            at_hi: r,
        }
    }

    /// Whether a complete assignment of these route lengths keeps the rule.
    pub fn holds(&self, lengths: &[usize]) -> bool {
        let full = lengths.iter().filter(|&&l| l == self.hi).count();
        lengths.iter().all(|&l| l >= self.lo && l <= self.hi)
            && (self.hi == self.lo || full == self.at_hi)
    }

    /// Whether a partial assignment may give one more site to a route of `len` sites when
    /// `full` routes already hold `hi` (a route may reach `hi` only while fewer than `at_hi`
    /// do, so that the rest can still reach `lo`).
    pub fn may_grow(&self, len: usize, full: usize) -> bool {
        len < self.lo || (len < self.hi && full < self.at_hi)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_unknown_names_list_the_three() {
        for o in Objective::ALL {
            assert_eq!(o.name().parse::<Objective>().ok(), Some(o));
        }
        let err = "min-max".parse::<Objective>().unwrap_err().to_string();
        assert!(err.contains("paper, fleet-hours, makespan"), "{err}");
    }

    #[test]
    fn costs_are_sum_or_max() {
        let t = [100.0, 300.0, 0.0];
        assert_eq!(Objective::Paper.cost(&t), 400.0);
        assert_eq!(Objective::FleetHours.cost(&t), 400.0);
        assert_eq!(Objective::Makespan.cost(&t), 300.0);
        assert!((Objective::Makespan.search_key(&t) - 300.4).abs() < 1e-9);
    }

    #[test]
    fn balance_splits_floor_and_ceil() {
        let b = Balance::new(10, 3);
        assert_eq!((b.lo, b.hi, b.at_hi), (3, 4, 1));
        assert!(b.holds(&[3, 4, 3]));
        assert!(!b.holds(&[4, 4, 2]));
        assert!(!b.holds(&[2, 4, 4]));
        assert!(b.may_grow(3, 0) && !b.may_grow(3, 1) && b.may_grow(2, 1));
        let even = Balance::new(8, 2);
        assert!(even.holds(&[4, 4]) && !even.holds(&[3, 5]));
        assert!(!even.may_grow(4, 0));
        assert_eq!(Objective::FleetHours.balance(8, 2), None);
    }
}
