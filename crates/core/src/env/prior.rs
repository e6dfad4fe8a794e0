//! What the fleet knows about the hidden state before it looks: the pass distribution and the
//! traffic model an episode was drawn from. Methods that reason about what they have not seen
//! (the rollout planner, the expected-cost re-planner) read it from [`crate::env::Env::prior`];
//! it is public knowledge, like the objective.

use super::graph::EnvGraph;
use super::passes::PassDist;
use crate::traffic::EpisodeTraffic;
use marvin_base::error::Result;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// Congestion fields the prior's expected slowdown averages.
const MEAN_FIELDS: usize = 8;

/// The distributions of an episode's hidden state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Prior {
    /// Distribution of each segment's pass count.
    pub passes: PassDist,
    /// Where the congestion comes from (under SUMO, whose congestion cannot be drawn offline,
    /// the macroscopic model stands in: the fleet believes what it measures in SUMO the moment
    /// it drives a segment).
    pub traffic: EpisodeTraffic,
}

impl Default for Prior {
    /// The training setting: uniform 1–3 passes, the macroscopic model.
    fn default() -> Self {
        Prior {
            passes: PassDist::default(),
            traffic: EpisodeTraffic::Macro,
        }
    }
}

impl Prior {
    /// Draws one congestion field of `g` from the traffic prior.
    pub fn draw_congestion(&self, g: &EnvGraph, rng: &mut ChaCha8Rng) -> Result<Vec<f64>> {
        Ok(self.traffic.model().congestion(g, rng)?.rho)
    }

    /// The expected slowdown of each segment of `g` under the traffic prior (1 = free flow):
    /// the mean over a few congestion fields drawn with `seed`. What a plan made before the
    /// fleet drives anything expects of the traffic.
    pub fn mean_slowdown(&self, g: &EnvGraph, seed: u64) -> Result<Vec<f64>> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut sum = vec![0.0; g.n];
        for _ in 0..MEAN_FIELDS {
            for (s, r) in sum.iter_mut().zip(self.draw_congestion(g, &mut rng)?) {
                *s += crate::traffic::slowdown(r);
            }
        }
        Ok(sum.into_iter().map(|s| s / MEAN_FIELDS as f64).collect())
    }
}
