//! Geodesy helpers: great-circle lengths and a local metric projection for drawing.

use serde::{Deserialize, Serialize};

/// Mean Earth radius (IUGG), metres.
pub const EARTH_RADIUS_M: f64 = 6_371_008.8;

/// Great-circle distance in metres between two (lon, lat) points in degrees.
pub fn haversine_m(a: [f64; 2], b: [f64; 2]) -> f64 {
    let (lon1, lat1) = (a[0].to_radians(), a[1].to_radians());
    let (lon2, lat2) = (b[0].to_radians(), b[1].to_radians());
    let h = ((lat2 - lat1) / 2.0).sin().powi(2)
        + lat1.cos() * lat2.cos() * ((lon2 - lon1) / 2.0).sin().powi(2);
    2.0 * EARTH_RADIUS_M * h.sqrt().min(1.0).asin()
}

/// Length in metres of a (lon, lat) polyline.
pub fn polyline_length_m(points: &[[f64; 2]]) -> f64 {
    points.windows(2).map(|w| haversine_m(w[0], w[1])).sum()
}

/// Local equirectangular projection around a reference point: metres east and north.
///
/// Distortion stays below 0.1% across a city-sized extract, which is plenty for drawing and for
/// SUMO's planar coordinates; lengths themselves always come from [`haversine_m`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Projection {
    /// Reference longitude, degrees.
    pub lon0: f64,
    /// Reference latitude, degrees.
    pub lat0: f64,
}

/// The bounding box of some points, (lower left, upper right); `None` for no points. Degrees or
/// metres alike: every picture and projection takes its box from here.
pub fn bbox<'a>(points: impl IntoIterator<Item = &'a [f64; 2]>) -> Option<([f64; 2], [f64; 2])> {
    let mut lo = [f64::INFINITY; 2];
    let mut hi = [f64::NEG_INFINITY; 2];
    for p in points {
        for k in 0..2 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    lo[0].is_finite().then_some((lo, hi))
}

impl Projection {
    /// Projection centred on the middle of a set of (lon, lat) points.
    pub fn centred_on<'a>(points: impl IntoIterator<Item = &'a [f64; 2]>) -> Self {
        match bbox(points) {
            Some((lo, hi)) => Projection {
                lon0: (lo[0] + hi[0]) / 2.0,
                lat0: (lo[1] + hi[1]) / 2.0,
            },
            None => Projection {
                lon0: 0.0,
                lat0: 0.0,
            },
        }
    }

    /// Projects (lon, lat) degrees to (x east, y north) metres.
    pub fn project(&self, p: [f64; 2]) -> [f64; 2] {
        let k = EARTH_RADIUS_M * std::f64::consts::PI / 180.0;
        [
            (p[0] - self.lon0) * k * self.lat0.to_radians().cos(),
            (p[1] - self.lat0) * k,
        ]
    }
}

/// The point halfway along a (lon, lat) polyline (by length).
pub fn polyline_midpoint(points: &[[f64; 2]]) -> [f64; 2] {
    let total = polyline_length_m(points);
    let mut left = total / 2.0;
    for w in points.windows(2) {
        let d = haversine_m(w[0], w[1]);
        if d >= left && d > 0.0 {
            let t = left / d;
            return [
                w[0][0] + t * (w[1][0] - w[0][0]),
                w[0][1] + t * (w[1][1] - w[0][1]),
            ];
        }
        left -= d;
    }
    points.first().copied().unwrap_or([0.0, 0.0])
}

/// Metres from `p` to the nearest point of the (lon, lat) polyline `line`, in `proj`'s plane
/// (a start point is snapped to the street it is nearest to, not to the street's nearest
/// vertex: long straight segments have few vertices).
pub fn distance_to_polyline_m(proj: &Projection, p: [f64; 2], line: &[[f64; 2]]) -> f64 {
    let q = proj.project(p);
    let pts: Vec<[f64; 2]> = line.iter().map(|&v| proj.project(v)).collect();
    let to_point = |a: [f64; 2]| ((q[0] - a[0]).powi(2) + (q[1] - a[1]).powi(2)).sqrt();
    match pts.as_slice() {
        [] => f64::INFINITY,
        [a] => to_point(*a),
        _ => pts
            .windows(2)
            .map(|w| {
                let (a, b) = (w[0], w[1]);
                let d = [b[0] - a[0], b[1] - a[1]];
                let len2 = d[0] * d[0] + d[1] * d[1];
                let t = if len2 > 0.0 {
                    (((q[0] - a[0]) * d[0] + (q[1] - a[1]) * d[1]) / len2).clamp(0.0, 1.0)
                } else {
                    0.0
                };
                to_point([a[0] + t * d[0], a[1] + t * d[1]])
            })
            .fold(f64::INFINITY, f64::min),
    }
}

/// Whether (lon, lat) `p` lies inside the area the rings enclose, by the even-odd rule: inside
/// an odd number of rings. A GeoJSON Polygon's holes and a MultiPolygon's parts need no
/// bookkeeping that way. Rings need not repeat their first point at the end.
pub fn inside_rings(rings: &[Vec<[f64; 2]>], p: [f64; 2]) -> bool {
    let mut inside = false;
    for ring in rings {
        let n = ring.len();
        for i in 0..n {
            let (a, b) = (ring[i], ring[(i + 1) % n]);
            if (a[1] > p[1]) != (b[1] > p[1])
                && p[0] < a[0] + (p[1] - a[1]) * (b[0] - a[0]) / (b[1] - a[1])
            {
                inside = !inside;
            }
        }
    }
    inside
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn haversine_one_degree_of_latitude() {
        let d = haversine_m([0.0, 0.0], [0.0, 1.0]);
        assert!((d - 111_195.0).abs() < 1.0, "{d}");
    }

    #[test]
    fn midpoint_of_straight_line() {
        let m = polyline_midpoint(&[[0.0, 0.0], [0.0, 0.001], [0.0, 0.003]]);
        assert!((m[1] - 0.0015).abs() < 1e-9);
    }
}
