//! Graph and segment counts per split and city: the table of `marvin dataset stats` (paper Table 4).

use super::{Dataset, GraphRecord, Split};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::fmt::Write as _;

/// Counts of one group of graphs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Row {
    /// Split.
    pub split: Split,
    /// City, or `all` for a split's total.
    pub city: String,
    /// Test bucket bound, for per-bucket rows.
    pub bucket: Option<u32>,
    /// Graphs.
    pub graphs: usize,
    /// Segments (nodes) over all graphs.
    pub segments: usize,
    /// Mean segments per graph.
    pub mean: f64,
    /// Smallest graph.
    pub min: usize,
    /// Largest graph.
    pub max: usize,
}

/// Everything `marvin dataset stats` prints.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Stats {
    /// One row per split (city `all`), like paper Table 4.
    pub totals: Vec<Row>,
    /// One row per split and city.
    pub by_city: Vec<Row>,
    /// One row per test bucket and city.
    pub by_bucket: Vec<Row>,
}

fn row<'a>(
    split: Split,
    city: &str,
    bucket: Option<u32>,
    graphs: impl Iterator<Item = &'a GraphRecord>,
) -> Row {
    let sizes: Vec<usize> = graphs.map(GraphRecord::len).collect();
    let segments: usize = sizes.iter().sum();
    Row {
        split,
        city: city.to_string(),
        bucket,
        graphs: sizes.len(),
        segments,
        mean: if sizes.is_empty() {
            0.0
        } else {
            segments as f64 / sizes.len() as f64
        },
        min: sizes.iter().copied().min().unwrap_or(0),
        max: sizes.iter().copied().max().unwrap_or(0),
    }
}

/// Computes the counts of a dataset.
pub fn compute(ds: &Dataset) -> Stats {
    let mut totals = Vec::new();
    let mut by_city = Vec::new();
    let mut by_bucket = Vec::new();
    for s in Split::ALL {
        let graphs = ds.split(s);
        totals.push(row(s, "all", None, graphs.iter()));
        let mut cities: BTreeMap<&str, Vec<&GraphRecord>> = BTreeMap::new();
        for g in graphs {
            cities.entry(g.city.as_str()).or_default().push(g);
        }
        for (c, gs) in &cities {
            by_city.push(row(s, c, None, gs.iter().copied()));
            let mut buckets: BTreeMap<u32, Vec<&GraphRecord>> = BTreeMap::new();
            for g in gs {
                if let Some(b) = g.bucket {
                    buckets.entry(b).or_default().push(g);
                }
            }
            for (b, bg) in buckets {
                by_bucket.push(row(s, c, Some(b), bg.into_iter()));
            }
        }
    }
    Stats {
        totals,
        by_city,
        by_bucket,
    }
}

/// The counts as a plain-text table.
pub fn table(st: &Stats) -> String {
    let mut out = String::new();
    let header = format!(
        "{:<24} {:<10} {:>8} {:>10} {:>7} {:>5} {:>5}\n",
        "city", "split", "graphs", "segments", "mean", "min", "max"
    );
    let line = |out: &mut String, r: &Row| {
        let split = match r.bucket {
            Some(b) => format!("{}<={b}", r.split.as_str()),
            None => r.split.as_str().to_string(),
        };
        let _ = writeln!(
            out,
            "{:<24} {:<10} {:>8} {:>10} {:>7.1} {:>5} {:>5}",
            r.city, split, r.graphs, r.segments, r.mean, r.min, r.max
        );
    };
    out.push_str(&header);
    for r in &st.by_city {
        line(&mut out, r);
        if r.split == Split::Test {
            for b in st
                .by_bucket
                .iter()
                .filter(|b| b.city == r.city && b.split == r.split)
            {
                line(&mut out, b);
            }
        }
    }
    out.push_str(&"-".repeat(header.len() - 1));
    out.push('\n');
    for r in &st.totals {
        line(&mut out, r);
    }
    out
}
