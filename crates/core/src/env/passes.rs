//! Pass distributions: how many times a segment must be driven before it counts as mapped.

use marvin_base::error::{Error, Result};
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
    /// Probability of each pass count: `pmf()[m]` is P(M = m) for m in 0..=[`PassDist::max_value`]
    /// (entry 0 is always 0). Exact for every distribution, so that a posterior built on it
    /// draws what [`PassDist::sample`] draws.
    pub fn pmf(&self) -> Vec<f64> {
        let max = self.max_value() as usize;
        let mut p = vec![0.0; max + 1];
        match *self {
            PassDist::Uniform(k) => p[1..].fill(1.0 / f64::from(k.max(1))),
            PassDist::Only(k) => p[k.max(1) as usize] = 1.0,
            PassDist::TwoOrFour => {
                p[2] = 0.5;
                p[4] = 0.5;
            }
            PassDist::Exponential(mean) => {
                // ceil(X) = m for X in (m - 1, m]; the clamp puts the tail on the largest value.
                for (m, q) in p.iter_mut().enumerate().skip(1) {
                    let lo = (-((m - 1) as f64) / mean).exp();
                    *q = if m == max {
                        lo
                    } else {
                        lo - (-(m as f64) / mean).exp()
                    };
                }
            }
            PassDist::TruncGaussian { mean, sd, .. } => {
                // Rejection keeps round(mean + sd·z) inside 1..=max: the normal's mass on each
                // rounding window, renormalised.
                for (m, q) in p.iter_mut().enumerate().skip(1) {
                    let at = |x: f64| normal_cdf((x - mean) / sd);
                    *q = at(m as f64 + 0.5) - at(m as f64 - 0.5);
                }
                let total: f64 = p.iter().sum();
                if total > 0.0 {
                    p.iter_mut().for_each(|q| *q /= total);
                } else {
                    p[mean.round().clamp(1.0, max as f64) as usize] = 1.0;
                }
            }
        }
        p
    }
}

/// The standard normal distribution function, through erf (Abramowitz & Stegun 7.1.26,
/// absolute error below 1.5e-7: std has no erf, and this is the only use).
fn normal_cdf(z: f64) -> f64 {
    let x = z.abs() / std::f64::consts::SQRT_2;
    let t = 1.0 / (1.0 + 0.327_591_1 * x);
    let poly = t
        * (0.254_829_592
            + t * (-0.284_496_736
                + t * (1.421_413_741 + t * (-1.453_152_027 + t * 1.061_405_429))));
    let erf = 1.0 - poly * (-x * x).exp();
    if z >= 0.0 {
        0.5 * (1.0 + erf)
    } else {
        0.5 * (1.0 - erf)
    }
}

/// What the fleet can infer about a segment's remaining passes: the pass distribution
/// conditioned on the passes it has had without being mapped (M − k given M > k).
#[derive(Debug, Clone, PartialEq)]
pub struct PassPosterior {
    /// P(M = m).
    pmf: Vec<f64>,
    /// P(M > k) for each k.
    tail: Vec<f64>,
    /// E[M − k | M > k] for each k (1 where the tail is empty).
    expected: Vec<f64>,
}

impl PassPosterior {
    /// The posterior of a distribution.
    pub fn new(dist: PassDist) -> Self {
        let pmf = dist.pmf();
        let n = pmf.len();
        let mut tail = vec![0.0; n];
        let mut expected = vec![1.0; n];
        for k in 0..n {
            let mass: f64 = pmf[k + 1..].iter().sum();
            tail[k] = mass;
            if mass > 1e-12 {
                let sum: f64 = (k + 1..n).map(|m| (m - k) as f64 * pmf[m]).sum();
                expected[k] = sum / mass;
            }
        }
        PassPosterior {
            pmf,
            tail,
            expected,
        }
    }

    /// Draws the passes still needed by a segment that had `made` passes and is not mapped
    /// (at least 1). Where the distribution says it should have been mapped by now (a scenario
    /// whose truth is not the prior), one more pass.
    pub fn sample_remaining(&self, made: u32, rng: &mut ChaCha8Rng) -> u32 {
        let k = made as usize;
        let Some(&mass) = self.tail.get(k).filter(|&&m| m > 1e-12) else {
            return 1;
        };
        let mut u = rng.random::<f64>() * mass;
        for m in k + 1..self.pmf.len() {
            u -= self.pmf[m];
            if u <= 0.0 {
                return (m - k) as u32;
            }
        }
        // Rounding left u a hair above zero: the largest count with mass.
        let last = (k + 1..self.pmf.len())
            .rev()
            .find(|&m| self.pmf[m] > 0.0)
            .unwrap_or(k + 1);
        (last - k) as u32
    }

    /// The expected passes still needed by a segment that had `made` passes and is not mapped.
    pub fn expected_remaining(&self, made: u32) -> f64 {
        self.expected.get(made as usize).copied().unwrap_or(1.0)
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
        // Counts beyond MAX_PASSES are refused: `uniform:4294967295` would grow memory without
        // end.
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

    #[test]
    fn pmf_matches_the_sampler_and_the_posterior_conditions_on_not_done() {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        for s in [
            "uniform:3",
            "tgauss",
            "tgauss:3:2:6",
            "2or4",
            "only:2",
            "exp:2",
        ] {
            let d: PassDist = s.parse().expect("parses");
            let pmf = d.pmf();
            assert!((pmf.iter().sum::<f64>() - 1.0).abs() < 1e-9, "{s}: {pmf:?}");
            assert_eq!(pmf[0], 0.0);
            let draws = 40_000;
            let mut seen = vec![0usize; pmf.len()];
            for _ in 0..draws {
                seen[d.sample(&mut rng) as usize] += 1;
            }
            for (m, &p) in pmf.iter().enumerate() {
                let f = seen[m] as f64 / draws as f64;
                assert!(
                    (f - p).abs() < 0.01,
                    "{s}: P(M = {m}) is {p:.4}, sampled {f:.4}"
                );
            }
        }
        let post = PassPosterior::new(PassDist::Uniform(3));
        assert_eq!(post.expected_remaining(0), 2.0);
        assert_eq!(post.expected_remaining(1), 1.5);
        assert_eq!(post.expected_remaining(2), 1.0);
        // Mapped after 3 at the latest: a fourth pass can only be a prior that was wrong.
        assert_eq!(post.expected_remaining(3), 1.0);
        assert_eq!(post.sample_remaining(7, &mut rng), 1);
        let twice: Vec<u32> = (0..2000)
            .map(|_| post.sample_remaining(1, &mut rng))
            .collect();
        assert!(twice.iter().all(|&r| r == 1 || r == 2));
        let ones = twice.iter().filter(|&&r| r == 1).count();
        assert!(
            (900..1100).contains(&ones),
            "M = 2 or 3 given M > 1: {ones} of 2000 need one more"
        );
        let two_or_four = PassPosterior::new(PassDist::TwoOrFour);
        assert_eq!(two_or_four.expected_remaining(2), 2.0);
        assert_eq!(two_or_four.expected_remaining(1), 2.0);
    }
}
