//! Pass distributions: how many times a segment must be driven before it counts as mapped.

use crate::error::{Error, Result};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use std::fmt;
use std::str::FromStr;

/// Most passes a segment may need: every distribution is bounded by it (the paper's go up to
/// 10; an unbounded count would only grow memory and time without end).
pub const MAX_PASSES: u32 = 100;

/// A distribution of the hidden pass count M_v (always at least 1 and at most [`MAX_PASSES`]),
/// paper Table 3.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PassDist {
    /// Uniform on 1..=k (`uniform:3`, the training default).
    Uniform(u32),
    /// Normal with the given mean and standard deviation, rounded and truncated to 1..=max
    /// (`tgauss:2:1:3`; `tgauss` alone is mean 2, sd 1, max 3: the paper's "TruncGaussian 1-3").
    TruncGaussian {
        /// Mean before truncation.
        mean: f64,
        /// Standard deviation before truncation.
        sd: f64,
        /// Largest value kept.
        max: u32,
    },
    /// 2 or 4 with equal probability (`2or4`).
    TwoOrFour,
    /// Always k (`only:3`).
    Only(u32),
    /// Exponential with the given mean, rounded up to an integer >= 1 (`exp:2`).
    Exponential(f64),
}

impl Default for PassDist {
    fn default() -> Self {
        PassDist::Uniform(3)
    }
}

impl PassDist {
    /// Draws one pass count.
    pub fn sample(&self, rng: &mut ChaCha8Rng) -> u32 {
        match *self {
            PassDist::Uniform(k) => rng.random_range(1..=k.max(1)),
            PassDist::TruncGaussian { mean, sd, max } => {
                // Rejection keeps the shape of the normal inside the window.
                for _ in 0..1000 {
                    let z = standard_normal(rng);
                    let v = (mean + sd * z).round();
                    if v >= 1.0 && v <= f64::from(max) {
                        return v as u32;
                    }
                }
                mean.round().clamp(1.0, f64::from(max.max(1))) as u32
            }
            PassDist::TwoOrFour => {
                if rng.random::<bool>() {
                    2
                } else {
                    4
                }
            }
            PassDist::Only(k) => k.max(1),
            PassDist::Exponential(mean) => {
                let u: f64 = rng.random::<f64>();
                let x = -mean * (1.0 - u).ln();
                x.ceil().clamp(1.0, f64::from(MAX_PASSES)) as u32
            }
        }
    }

    /// The largest value the distribution can produce (for scaling and bounds).
    pub fn max_value(&self) -> u32 {
        match *self {
            PassDist::Uniform(k) | PassDist::Only(k) => k.max(1),
            PassDist::TruncGaussian { max, .. } => max.max(1),
            PassDist::TwoOrFour => 4,
            PassDist::Exponential(_) => MAX_PASSES,
        }
    }
}

fn standard_normal(rng: &mut ChaCha8Rng) -> f64 {
    // Box–Muller: exact, and keeps the dependency list short.
    let u1: f64 = rng.random::<f64>().max(f64::MIN_POSITIVE);
    let u2: f64 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
}

impl FromStr for PassDist {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        let bad = |why: &str| {
            Error::Invalid(format!(
                "pass distribution {s:?}: {why} (expected uniform:K, tgauss[:MEAN:SD:MAX], 2or4, only:K or exp:MEAN)"
            ))
        };
        let parts: Vec<&str> = s.trim().split(':').collect();
        let int = |p: &str| -> Result<u32> {
            p.parse::<u32>()
                .ok()
                .filter(|&k| (1..=MAX_PASSES).contains(&k))
                .ok_or_else(|| bad(&format!("counts must be integers from 1 to {MAX_PASSES}")))
        };
        let num = |p: &str| -> Result<f64> {
            p.parse::<f64>()
                .ok()
                .filter(|x| x.is_finite() && *x > 0.0 && *x <= f64::from(MAX_PASSES))
                .ok_or_else(|| {
                    bad(&format!(
                        "parameters must be positive numbers of at most {MAX_PASSES}"
                    ))
                })
        };
        match parts.as_slice() {
            ["uniform", k] => Ok(PassDist::Uniform(int(k)?)),
            ["tgauss"] => Ok(PassDist::TruncGaussian {
                mean: 2.0,
                sd: 1.0,
                max: 3,
            }),
            ["tgauss", m, sd, max] => Ok(PassDist::TruncGaussian {
                mean: num(m)?,
                sd: num(sd)?,
                max: int(max)?,
            }),
            ["2or4"] => Ok(PassDist::TwoOrFour),
            ["only", k] => Ok(PassDist::Only(int(k)?)),
            ["exp", m] => Ok(PassDist::Exponential(num(m)?)),
            _ => Err(bad("unknown distribution")),
        }
    }
}

impl fmt::Display for PassDist {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            PassDist::Uniform(k) => write!(f, "uniform:{k}"),
            PassDist::TruncGaussian { mean, sd, max } => write!(f, "tgauss:{mean}:{sd}:{max}"),
            PassDist::TwoOrFour => write!(f, "2or4"),
            PassDist::Only(k) => write!(f, "only:{k}"),
            PassDist::Exponential(m) => write!(f, "exp:{m}"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn parses_and_samples_in_range() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        for (s, lo, hi) in [
            ("uniform:3", 1, 3),
            ("tgauss", 1, 3),
            ("2or4", 2, 4),
            ("only:3", 3, 3),
            ("exp:2", 1, MAX_PASSES),
        ] {
            let d: PassDist = s.parse().expect("parses");
            assert_eq!(d.to_string().parse::<PassDist>().expect("round trip"), d);
            for _ in 0..500 {
                let v = d.sample(&mut rng);
                assert!((lo..=hi).contains(&v), "{s}: {v}");
                if d == PassDist::TwoOrFour {
                    assert!(v == 2 || v == 4);
                }
            }
        }
        let mean: f64 = (0..20_000)
            .map(|_| f64::from(PassDist::Exponential(2.0).sample(&mut rng)))
            .sum::<f64>()
            / 20_000.0;
        assert!(
            (mean - 2.5).abs() < 0.1,
            "ceil(Exp(2)) has mean ~2.5: {mean}"
        );
        assert!("uniform:0".parse::<PassDist>().is_err());
        // Issue 17, finding 8: `uniform:4294967295` grew memory without end.
        for huge in [
            "uniform:4294967295",
            "only:101",
            "tgauss:2:1:5000",
            "exp:1e9",
        ] {
            let e = huge.parse::<PassDist>().expect_err(huge).to_string();
            assert!(e.contains("100"), "{e}");
        }
        assert_eq!(
            "uniform:100".parse::<PassDist>().ok(),
            Some(PassDist::Uniform(100))
        );
        assert!("poisson:2".parse::<PassDist>().is_err());
    }
}
