//! What a segment nobody has driven yet is expected to take under SUMO: a learned travel-time
//! model (docs/design.md §12, "Expected travel times").
//!
//! Under SUMO a segment takes longer than its free-flow time: the background traffic slows it
//! and the junction at its end makes vehicles wait, more on a minor road yielding to a major
//! one and at a signal. A fleet that plans on free-flow times underrates every segment it has
//! not driven (by about a half on the shipped cities, more on short minor-road segments) and
//! believes the segments it has driven at what SUMO showed, so its plans and its routes lean
//! towards what it has not seen. With `expect = "learned"` in the scenario's `[traffic]`, the
//! run times the fleet's graph by this model instead: every segment's expected time is its
//! free-flow time times the predicted slowdown, and a driven segment is believed at what it
//! took (never below free flow). Every planner, router and network then reads the same
//! expected times.
//!
//! The model is a ridge regression of the log slowdown (observed over free-flow time) on a
//! dozen features of the segment, its end junction and the background demand routed through it
//! ([`FEATURES`]). Each SUMO run writes its segments' features and observed times to
//! [`TABLE_FILE`] in its result folder; `marvin sumo fit-travel-time` fits on such folders and
//! reports its error on each scenario with that scenario left out. It is hand-written on
//! nalgebra because it is one regularised least-squares solve of a 12 x 12 system: a
//! learning crate would add nothing but weight.

use crate::scenario::Region;
use marvin_base::error::{Error, Result};
use marvin_graph::graph::road::HighwayClass;
use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

/// The per-segment table every SUMO run writes into its result folder.
pub const TABLE_FILE: &str = crate::scenario::result::TRAVEL_TIMES_FILE;
/// The slowdowns a prediction is kept within: SUMO rarely drives a segment faster than its
/// limit, and the fleet's believed slowdowns stop at 4 (`marvin_core::traffic::slowdown`).
pub const SLOWDOWN_RANGE: (f64, f64) = (0.8, 4.0);
/// Ridge penalty on the standardised weights (not on the intercept), per segment fitted on.
const RIDGE: f64 = 0.01;
/// Segments shorter than this in free-flow time are left out of the fit: a 1 s simulation
/// step is most of their observed time.
const MIN_FREE_FLOW_S: f64 = 1.0;

/// One segment's inputs, in the order of [`FEATURES`].
pub type Features = [f64; FEATURES.len()];

/// Names of the model's inputs, in order.
pub const FEATURES: [&str; 11] = [
    "ln_length_m",
    "inv_free_flow_s",
    "speed_mps",
    "lanes",
    "ln1p_background_vph",
    "end_in_degree",
    "end_out_degree",
    "end_signal",
    "end_minor",
    "end_equal",
    "class_priority",
];

/// The features of every segment of `region`, given the background demand routed through each
/// (vehicles per hour).
pub fn features(region: &Region, background_vph: &[f64]) -> Vec<Features> {
    let mut ending: HashMap<i64, Vec<usize>> = HashMap::new();
    let mut leaving: HashMap<i64, usize> = HashMap::new();
    for (i, s) in region.segments.iter().enumerate() {
        ending.entry(s.to_node).or_default().push(i);
        *leaving.entry(s.from_node).or_default() += 1;
    }
    region
        .segments
        .iter()
        .enumerate()
        .map(|(i, s)| {
            let own = class_priority(s.class);
            let others = ending[&s.to_node]
                .iter()
                .filter(|&&j| j != i)
                .map(|&j| class_priority(region.segments[j].class))
                .max();
            let ff = s.free_flow_s().max(1e-3);
            [
                s.length_m.max(0.1).ln(),
                1.0 / ff,
                s.speed_mps,
                f64::from(s.lanes.max(1)),
                background_vph
                    .get(i)
                    .copied()
                    .unwrap_or(0.0)
                    .max(0.0)
                    .ln_1p(),
                ending[&s.to_node].len() as f64,
                leaving.get(&s.to_node).copied().unwrap_or(0) as f64,
                f64::from(u8::from(region.signal_nodes.contains(&s.to_node))),
                f64::from(u8::from(others.is_some_and(|o| o > own))),
                f64::from(u8::from(others == Some(own))),
                f64::from(own),
            ]
        })
        .collect()
}

/// SUMO's priority of a road class (higher wins at an unsignalised junction); the network is
/// built with the same ranks.
pub(crate) fn class_priority(c: HighwayClass) -> u32 {
    match c {
        HighwayClass::Motorway | HighwayClass::MotorwayLink => 13,
        HighwayClass::Trunk | HighwayClass::TrunkLink => 12,
        HighwayClass::Primary | HighwayClass::PrimaryLink => 11,
        HighwayClass::Secondary | HighwayClass::SecondaryLink => 10,
        HighwayClass::Tertiary | HighwayClass::TertiaryLink => 9,
        _ => 7,
    }
}

/// A fitted travel-time model (the shipped one: [`crate::scenario::Expect::model_file`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TravelTimeModel {
    /// The inputs, by name, in the order of `weights` (checked against [`FEATURES`]).
    pub features: Vec<String>,
    /// Means and standard deviations the inputs are standardised by.
    pub mean: Vec<f64>,
    /// See `mean`.
    pub scale: Vec<f64>,
    /// Intercept of the log slowdown.
    pub intercept: f64,
    /// Weight of each standardised input.
    pub weights: Vec<f64>,
    /// The result folders it was fitted on, and how many segments each gave.
    pub trained_on: BTreeMap<String, usize>,
    /// Error of the log slowdown on each scenario with that scenario left out of the fit.
    pub held_out: Vec<HeldOut>,
}

/// A scenario's error when the model is fitted without it (mean squared error of the log
/// slowdown over its segments).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HeldOut {
    /// The scenario left out.
    pub scenario: String,
    /// Segments it has.
    pub segments: usize,
    /// Error of free flow (log slowdown 0).
    pub free_flow: f64,
    /// Error of one slowdown for every segment (the other scenarios' mean).
    pub constant: f64,
    /// Error of the model.
    pub model: f64,
}

impl TravelTimeModel {
    /// Reads and checks a model file.
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        let m: TravelTimeModel = serde_json::from_str(&text)
            .map_err(|e| Error::Invalid(format!("{}: {e}", path.display())))?;
        let k = FEATURES.len();
        if m.features != FEATURES {
            return Err(Error::Invalid(format!(
                "{}: `features` is {:?}; this marvin reads {:?} (fit the model again with \
                 `marvin sumo fit-travel-time`)",
                path.display(),
                m.features,
                FEATURES
            )));
        }
        for (key, len) in [
            ("mean", m.mean.len()),
            ("scale", m.scale.len()),
            ("weights", m.weights.len()),
        ] {
            if len != k {
                return Err(Error::Invalid(format!(
                    "{}: `{key}` has {len} values, one per feature ({k}) expected",
                    path.display()
                )));
            }
        }
        let finite = m.intercept.is_finite()
            && m.mean.iter().chain(&m.weights).all(|x| x.is_finite())
            && m.scale.iter().all(|s| s.is_finite() && *s > 0.0);
        if !finite {
            return Err(Error::Invalid(format!(
                "{}: the weights, means and scales must be finite and the scales positive",
                path.display()
            )));
        }
        Ok(m)
    }

    /// The predicted slowdown of a segment with features `x`.
    pub fn slowdown(&self, x: &Features) -> f64 {
        let z: f64 = x
            .iter()
            .zip(&self.mean)
            .zip(&self.scale)
            .zip(&self.weights)
            .map(|(((x, m), s), w)| (x - m) / s * w)
            .sum();
        (self.intercept + z)
            .exp()
            .clamp(SLOWDOWN_RANGE.0, SLOWDOWN_RANGE.1)
    }

    /// The expected time of every segment of `region`, seconds, given their [`features`]: free
    /// flow times the predicted slowdown.
    pub fn expected_times(&self, region: &Region, features: &[Features]) -> Vec<f64> {
        features
            .iter()
            .zip(&region.segments)
            .map(|(x, s)| s.free_flow_s() * self.slowdown(x))
            .collect()
    }
}

/// One segment of a run's [`TABLE_FILE`].
#[derive(Debug, Clone, PartialEq)]
pub struct Observed {
    /// Features ([`FEATURES`]).
    pub x: Features,
    /// Free-flow time, seconds.
    pub free_flow_s: f64,
    /// Median time the fleet took over it, seconds.
    pub median_s: f64,
}

/// The columns of [`TABLE_FILE`] before the features.
const TABLE_HEAD: [&str; 4] = ["segment", "free_flow_s", "driven", "median_s"];

/// Writes a run's table: every segment the fleet drove at least once with its [`features`],
/// its free-flow time and the median time it took.
pub fn write_table(
    dir: &Path,
    region: &Region,
    features: &[Features],
    driven_s: &[Vec<f64>],
) -> Result<()> {
    let path = dir.join(TABLE_FILE);
    let err = |e: csv::Error| Error::Invalid(format!("{}: {e}", path.display()));
    let mut w = csv::Writer::from_writer(Vec::new());
    w.write_record(TABLE_HEAD.into_iter().chain(FEATURES))
        .map_err(err)?;
    for ((s, x), times) in region.segments.iter().zip(features).zip(driven_s) {
        let Some(median) = median(times) else {
            continue;
        };
        let mut row = vec![
            s.key(),
            format!("{:.3}", s.free_flow_s()),
            times.len().to_string(),
            format!("{median:.3}"),
        ];
        row.extend(x.iter().map(|v| format!("{v:.6}")));
        w.write_record(&row).map_err(err)?;
    }
    let bytes = w
        .into_inner()
        .map_err(|e| Error::Invalid(format!("{}: {e}", path.display())))?;
    marvin_base::fsutil::write_atomic(&path, &bytes)
}

fn median(times: &[f64]) -> Option<f64> {
    if times.is_empty() {
        return None;
    }
    let mut t = times.to_vec();
    t.sort_by(f64::total_cmp);
    let m = t.len() / 2;
    Some(if t.len() % 2 == 1 {
        t[m]
    } else {
        0.5 * (t[m - 1] + t[m])
    })
}

/// Reads a run's table (its result folder's [`TABLE_FILE`]) and the scenario it ran.
pub fn read_table(dir: &Path) -> Result<(String, Vec<Observed>)> {
    let path = dir.join(TABLE_FILE);
    let (summary, s) = crate::scenario::compare::read_summary(dir)?;
    let scenario = s
        .get("scenario")
        .and_then(|s| s.as_str())
        .map(str::to_string)
        .ok_or_else(|| Error::Invalid(format!("{}: no `scenario`", summary.display())))?;
    let text = marvin_base::fsutil::read_input_text(&path).map_err(|e| {
        Error::Invalid(format!(
            "{e} (a SUMO run writes {TABLE_FILE} into its result folder)"
        ))
    })?;
    let mut r = csv::Reader::from_reader(text.as_bytes());
    let expected: Vec<&str> = TABLE_HEAD.into_iter().chain(FEATURES).collect();
    let header = r
        .headers()
        .map_err(|e| Error::Invalid(format!("{}: line 1: {e}", path.display())))?;
    if header.iter().collect::<Vec<_>>() != expected {
        return Err(Error::Invalid(format!(
            "{}: line 1: the header is not {}",
            path.display(),
            expected.join(",")
        )));
    }
    let mut rows = Vec::new();
    for rec in r.records() {
        let rec = rec.map_err(|e| Error::Invalid(format!("{}: {e}", path.display())))?;
        let line = rec.position().map_or(0, |p| p.line());
        let num = |k: usize| -> Result<f64> {
            let cell = rec.get(k).unwrap_or("");
            cell.parse::<f64>()
                .ok()
                .filter(|v| v.is_finite())
                .ok_or_else(|| {
                    Error::Invalid(format!(
                        "{}: line {line}: `{}` is not a number: {cell:?}",
                        path.display(),
                        expected[k]
                    ))
                })
        };
        let mut x = [0.0; FEATURES.len()];
        for (j, slot) in x.iter_mut().enumerate() {
            *slot = num(TABLE_HEAD.len() + j)?;
        }
        rows.push(Observed {
            x,
            free_flow_s: num(1)?,
            median_s: num(3)?,
        });
    }
    Ok((scenario, rows))
}

/// The rows that teach the model: long enough to time, with a positive time.
fn usable(rows: &[Observed]) -> impl Iterator<Item = (&Features, f64)> {
    rows.iter()
        .filter(|r| r.free_flow_s >= MIN_FREE_FLOW_S && r.median_s > 0.0)
        .map(|r| {
            let s = (r.median_s / r.free_flow_s).clamp(SLOWDOWN_RANGE.0, SLOWDOWN_RANGE.1);
            (&r.x, s.ln())
        })
}

/// Fits the model on the tables of `runs` (result folders of SUMO runs), with each scenario's
/// error when it is left out.
pub fn fit(runs: &[PathBuf]) -> Result<TravelTimeModel> {
    let mut tables: Vec<(String, PathBuf, Vec<Observed>)> = Vec::new();
    for dir in runs {
        let (scenario, rows) = read_table(dir)?;
        tables.push((scenario, dir.clone(), rows));
    }
    // The rows of the scenarios `keep` takes.
    let rows_of = |keep: &dyn Fn(&str) -> bool| -> Vec<Observed> {
        tables
            .iter()
            .filter(|t| keep(&t.0))
            .flat_map(|t| t.2.iter().cloned())
            .collect()
    };
    let mut scenarios: Vec<&str> = tables.iter().map(|t| t.0.as_str()).collect();
    scenarios.sort_unstable();
    scenarios.dedup();
    let mut held_out = Vec::new();
    if scenarios.len() > 1 {
        for &name in &scenarios {
            let m = ridge(&rows_of(&|s| s != name))?;
            held_out.push(m.error_on(name, &rows_of(&|s| s == name)));
        }
    }
    let mut model = ridge(&rows_of(&|_| true))?;
    model.trained_on = tables
        .iter()
        .map(|(_, dir, rows)| (dir.display().to_string(), usable(rows).count()))
        .collect();
    model.held_out = held_out;
    Ok(model)
}

impl TravelTimeModel {
    /// Errors of free flow, of this model's mean slowdown and of the model on `rows`.
    fn error_on(&self, scenario: &str, rows: &[Observed]) -> HeldOut {
        let mut n = 0usize;
        let (mut ff, mut cst, mut model) = (0.0, 0.0, 0.0);
        for (x, y) in usable(rows) {
            n += 1;
            ff += y * y;
            cst += (y - self.intercept).powi(2);
            model += (y - self.slowdown(x).ln()).powi(2);
        }
        let d = n.max(1) as f64;
        HeldOut {
            scenario: scenario.to_string(),
            segments: n,
            free_flow: ff / d,
            constant: cst / d,
            model: model / d,
        }
    }
}

/// Ridge regression of the log slowdown on the standardised features.
fn ridge(rows: &[Observed]) -> Result<TravelTimeModel> {
    let data: Vec<(&Features, f64)> = usable(rows).collect();
    let (n, k) = (data.len(), FEATURES.len());
    if n < 2 * k {
        return Err(Error::Invalid(format!(
            "{n} segments to fit on; at least {} are needed",
            2 * k
        )));
    }
    let mut mean = vec![0.0; k];
    for (x, _) in &data {
        for j in 0..k {
            mean[j] += x[j] / n as f64;
        }
    }
    let mut scale = vec![0.0; k];
    for (x, _) in &data {
        for j in 0..k {
            scale[j] += (x[j] - mean[j]).powi(2) / n as f64;
        }
    }
    // A feature constant over the data (no signal in this city) keeps weight 0.
    let scale: Vec<f64> = scale
        .into_iter()
        .map(|v| if v > 1e-12 { v.sqrt() } else { 1.0 })
        .collect();
    let y_mean = data.iter().map(|d| d.1).sum::<f64>() / n as f64;
    let x = DMatrix::from_fn(n, k, |i, j| (data[i].0[j] - mean[j]) / scale[j]);
    let y = DVector::from_iterator(n, data.iter().map(|d| d.1 - y_mean));
    let a = x.transpose() * &x + DMatrix::identity(k, k) * (RIDGE * n as f64);
    let w = a
        .cholesky()
        .ok_or_else(|| Error::Invalid("the fit's normal equations are singular".into()))?
        .solve(&(x.transpose() * y));
    Ok(TravelTimeModel {
        features: FEATURES.iter().map(|s| s.to_string()).collect(),
        mean,
        scale,
        intercept: y_mean,
        weights: w.iter().copied().collect(),
        trained_on: BTreeMap::new(),
        held_out: Vec::new(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(x0: f64, slowdown: f64) -> Observed {
        let mut x = [0.0; FEATURES.len()];
        x[0] = x0;
        x[7] = f64::from(u8::from(x0 > 0.5));
        Observed {
            x,
            free_flow_s: 10.0,
            median_s: 10.0 * slowdown,
        }
    }

    #[test]
    fn the_fit_recovers_a_slowdown_that_depends_on_a_feature() {
        // Signalised segments (x0 > 0.5) take twice as long as the others.
        let rows: Vec<Observed> = (0..100)
            .map(|i| {
                let x0 = f64::from(i % 10) / 10.0;
                row(x0, if x0 > 0.5 { 2.0 } else { 1.0 })
            })
            .collect();
        let m = ridge(&rows).expect("enough rows");
        let slow = m.slowdown(&row(0.8, 1.0).x);
        let fast = m.slowdown(&row(0.2, 1.0).x);
        assert!(slow > 1.6 && fast < 1.25, "slow {slow}, fast {fast}");
    }

    /// The shipped model reads, and on each city left out of its fit it is nearer SUMO than
    /// free flow and than one slowdown for every segment.
    #[test]
    fn the_shipped_model_loads_and_beats_one_slowdown_on_held_out_cities() {
        let file = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../models")
            .join(crate::scenario::Expect::MODEL_FILE);
        let m = TravelTimeModel::load(&file).expect("the shipped model loads");
        assert!(m.held_out.len() >= 2, "{:?}", m.held_out);
        for h in &m.held_out {
            assert!(h.segments > 1000, "{h:?}");
            assert!(h.model < h.constant && h.constant < h.free_flow, "{h:?}");
        }
        let mean = m.slowdown(&m.mean.clone().try_into().expect("one mean per feature"));
        assert!(mean > 1.0 && mean < 2.0, "{mean}");
    }

    #[test]
    fn a_model_file_with_other_features_is_refused_by_name() {
        let dir = tempfile::tempdir().expect("tempdir");
        let p = dir.path().join("m.json");
        let mut m = ridge(
            &(0..40)
                .map(|i| row(f64::from(i % 7), 1.3))
                .collect::<Vec<_>>(),
        )
        .expect("fit");
        m.features[0] = "length_km".into();
        std::fs::write(&p, serde_json::to_string(&m).expect("json")).expect("write");
        let err = TravelTimeModel::load(&p)
            .expect_err("other features")
            .to_string();
        assert!(err.contains("m.json") && err.contains("length_km"), "{err}");
    }

    #[test]
    fn too_few_rows_are_refused_with_the_count() {
        let rows: Vec<Observed> = (0..5).map(|i| row(f64::from(i), 1.2)).collect();
        let err = ridge(&rows).expect_err("too few").to_string();
        assert!(err.contains("5 segments"), "{err}");
    }
}
