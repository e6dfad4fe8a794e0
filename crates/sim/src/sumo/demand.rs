//! Background traffic: random origin-destination routes over the region's verified transitions,
//! each a SUMO `<flow>` with exponential headways.
//!
//! Our own generator instead of randomTrips.py + duarouter: routes are shortest free-flow paths
//! over exactly the transitions netconvert was checked to have built, so no trip can be
//! unroutable, the file stays small however long the run (flows, not one entry per vehicle), and
//! the same seed gives the same file without a Python process.

use crate::scenario::Region;
use marvin_base::error::Result;
use marvin_graph::graph::Segment;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::BinaryHeap;
use std::fmt::Write as _;
use std::path::Path;

/// Longest free-flow trip of a background vehicle, seconds: about 3 km of city driving, the
/// length of a typical urban car trip.
pub const MAX_TRIP_S: f64 = 240.0;

pub use crate::scenario::result::DemandReport;

use marvin_graph::dataset::apsp::dijkstra;

/// Dijkstra over segments from the end of `from` (the cost of a segment is paid on entering
/// it): distances and predecessors, stopping once `stop` is settled.
fn tree(
    out: &[Vec<usize>],
    from: usize,
    stop: Option<usize>,
    cost: impl Fn(usize) -> f64,
) -> (Vec<f64>, Vec<usize>) {
    let n = out.len();
    let mut dist = vec![f64::INFINITY; n];
    let mut prev = vec![usize::MAX; n];
    let step = |v: usize| out[v].iter().map(|&u| (u, cost(u)));
    let sources = step(from).map(|(u, d)| (u, d, from));
    dijkstra(
        &mut dist,
        &mut BinaryHeap::new(),
        sources,
        step,
        stop,
        |v, via| prev[v] = via,
    );
    (dist, prev)
}

/// Shortest path from segment `from` to segment `to` (both included) by the entry costs;
/// `leave`: a path from a segment to itself must leave it and come back.
pub fn shortest_path(
    out: &[Vec<usize>],
    from: usize,
    to: usize,
    leave: bool,
    cost: impl Fn(usize) -> f64,
) -> Option<Vec<usize>> {
    if from == to && !leave {
        return Some(vec![from]);
    }
    let (dist, prev) = tree(out, from, Some(to), cost);
    path_to(&dist, &prev, from, to)
}

/// The path from the root of a [`tree`] to `to`.
fn path_to(dist: &[f64], prev: &[usize], from: usize, to: usize) -> Option<Vec<usize>> {
    let n = dist.len();
    if !dist[to].is_finite() {
        return None;
    }
    let mut path = vec![to];
    let mut v = to;
    loop {
        let p = prev[v];
        if p == usize::MAX {
            return None;
        }
        if p == from {
            break;
        }
        path.push(p);
        v = p;
        if path.len() > n + 1 {
            return None;
        }
    }
    path.push(from);
    path.reverse();
    Some(path)
}

/// Successor lists of a region.
pub fn successors(region: &Region) -> Vec<Vec<usize>> {
    let mut out = vec![Vec::new(); region.len()];
    for &(a, b) in &region.transitions {
        out[a].push(b);
    }
    out
}

/// Writes `background.rou.xml`: `vehicles_per_hour` spread over random OD routes from `begin`
/// to `end` seconds. Returns its report and the vehicles per hour routed through each segment
/// (what the travel-time model reads of the demand).
pub fn write(
    region: &Region,
    vehicles_per_hour: f64,
    seed: u64,
    end_s: f64,
    path: &Path,
) -> Result<(DemandReport, Vec<f64>)> {
    let mut xml = String::from(
        "<routes>\n  <vType id=\"background\" vClass=\"passenger\" color=\"0.6,0.6,0.6\"/>\n",
    );
    let mut rep = DemandReport {
        vehicles_per_hour,
        ..DemandReport::default()
    };
    let mut through_vph = vec![0.0; region.len()];
    if vehicles_per_hour > 0.0 && region.len() > 1 {
        let out = successors(region);
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed_0fb6);
        // Origins and destinations weighted by lane length, as trips start and end along streets.
        let weights: Vec<f64> = region
            .segments
            .iter()
            .map(|s| s.length_m * f64::from(s.lanes.max(1)))
            .collect();
        let total: f64 = weights.iter().sum();
        let pick = |rng: &mut ChaCha8Rng| {
            let mut x = rng.random::<f64>() * total;
            for (i, w) in weights.iter().enumerate() {
                x -= w;
                if x <= 0.0 {
                    return i;
                }
            }
            weights.len() - 1
        };
        let routes = (region.len() * 2).clamp(20, 600);
        let rate = vehicles_per_hour / 3600.0 / routes as f64;
        let mut total_len = 0.0;
        let ff: Vec<f64> = region.segments.iter().map(Segment::free_flow_s).collect();
        for r in 0..routes {
            // Destinations within MAX_TRIP_S of free-flow driving: trips between random
            // points of a whole large region would be region-wide, so the same rate per
            // lane-km would put far more vehicles on the road at once in a big region than in
            // a small one (a 2,000-segment Monaco region gridlocked at "medium").
            let a = pick(&mut rng);
            let (dist, prev) = tree(&out, a, None, |v| ff[v]);
            let near = |v: usize| v != a && dist[v] <= MAX_TRIP_S;
            let total_near: f64 = (0..region.len())
                .filter(|&v| near(v))
                .map(|v| weights[v])
                .sum();
            let b = if total_near > 0.0 {
                let mut x = rng.random::<f64>() * total_near;
                let mut pick_b = a;
                for v in (0..region.len()).filter(|&v| near(v)) {
                    pick_b = v;
                    x -= weights[v];
                    if x <= 0.0 {
                        break;
                    }
                }
                pick_b
            } else {
                loop {
                    let b = pick(&mut rng);
                    if b != a {
                        break b;
                    }
                }
            };
            // The region is strongly connected, so a path always exists.
            let Some(path) = path_to(&dist, &prev, a, b) else {
                continue;
            };
            total_len += path
                .iter()
                .map(|&v| region.segments[v].length_m)
                .sum::<f64>();
            for &v in &path {
                through_vph[v] += rate * 3600.0;
            }
            let edges: Vec<String> = path.iter().map(|&v| region.segments[v].key()).collect();
            let _ = writeln!(
                xml,
                "  <flow id=\"bg{r}\" type=\"background\" begin=\"0\" end=\"{end_s:.0}\" period=\"exp({rate:.8})\" departLane=\"best\" departPos=\"random_free\" departSpeed=\"max\">\n    <route edges=\"{}\"/>\n  </flow>",
                edges.join(" ")
            );
            rep.routes += 1;
        }
        rep.mean_route_m = if rep.routes > 0 {
            total_len / rep.routes as f64
        } else {
            0.0
        };
    }
    xml.push_str("</routes>\n");
    marvin_base::fsutil::write_atomic(path, xml.as_bytes())?;
    Ok((rep, through_vph))
}
