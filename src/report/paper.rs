//! The paper's own numbers (Sykora et al., ICML 2020), shown beside ours for orientation only:
//! they were measured on the authors' data, cities and hardware, not on ours.

/// Label put on every column of the paper's numbers.
pub const LABEL: &str = "paper (their data)";

/// Paper Table 1: (cost h, gap %, runtime ms) per setting (n≤25/1, n≤25/2, n≤50/2, n≤100/5).
pub fn table1(method: &str) -> Option<[(f64, f64, f64); 4]> {
    Some(match method {
        "oracle" => [
            (1.16, 0.0, 71.3),
            (1.28, 0.0, 438.0),
            (1.85, 0.0, 902.0),
            (3.19, 0.0, 2430.0),
        ],
        "random" => [
            (4.45, 284.9, 3.15),
            (4.47, 249.4, 1.50),
            (8.25, 345.2, 1.82),
            (18.9, 492.2, 2.83),
        ],
        "greedy" => [
            (2.12, 73.7, 3.37),
            (2.33, 81.8, 2.11),
            (3.55, 91.5, 3.57),
            (10.4, 227.0, 22.3),
        ],
        // The paper's re-planning baseline, LKH3: a new plan only when the last one is driven
        // (our `replan-rounds`; our `replan` has no row in the paper).
        "replan-rounds" => [
            (1.26, 8.84, 71.2),
            (1.80, 40.5, 438.0),
            (2.54, 37.3, 902.0),
            (6.14, 92.5, 2430.0),
        ],
        "gvin" => [
            (1.37, 18.8, 52.5),
            (1.48, 15.9, 44.2),
            (2.45, 32.1, 63.4),
            (5.41, 69.6, 48.6),
        ],
        "gat" => [
            (1.53, 32.5, 43.0),
            (1.56, 21.6, 29.1),
            (2.58, 39.7, 38.0),
            (5.43, 70.2, 38.2),
        ],
        "marvin-il" => [
            (1.37, 18.0, 62.8),
            (1.42, 11.3, 66.6),
            (2.21, 19.0, 71.5),
            (4.36, 36.7, 72.8),
        ],
        "marvin-rl" => [
            (1.25, 8.17, 62.8),
            (1.32, 2.87, 56.6),
            (2.12, 14.5, 71.4),
            (4.62, 44.9, 72.8),
        ],
        _ => return None,
    })
}

/// Paper Table 3: cost (h) of oracle, LKH3 (re-planning), MARVIN RL, MARVIN IL per pass
/// distribution (n≤25, 2 agents).
pub fn table3(passes: &str) -> Option<[f64; 4]> {
    Some(match passes {
        "uniform:3" => [1.28, 1.80, 1.32, 1.42],
        "uniform:5" => [1.92, 3.05, 2.11, 2.20],
        "uniform:10" => [3.50, 5.72, 3.82, 4.24],
        "tgauss" => [1.51, 2.52, 1.75, 1.79],
        "2or4" => [1.72, 2.49, 1.84, 2.01],
        "only:3" => [1.52, 1.92, 1.68, 1.68],
        "exp:2" => [1.67, 3.26, 1.73, 1.84],
        _ => return None,
    })
}

/// Paper Table 5 (toy TSP, 25 points): (method, cost, gap %, runtime ms).
pub const TABLE5: [(&str, f64, f64, f64); 8] = [
    ("Concorde (oracle)", 4.22, 0.0, 40.1),
    ("Random insertion", 4.44, 5.12, 2.31),
    ("Nearest insertion", 4.84, 14.7, 15.4),
    ("Farthest insertion", 4.34, 2.36, 4.66),
    ("Nearest neighbour", 5.02, 19.0, 14.2),
    ("MARVIN", 4.54, 7.56, 61.7),
    ("MARVIN (SS)", 4.32, 2.38, 18.9),
    ("MARVIN (SS + SP)", 4.23, 0.10, 1714.0),
];

/// Paper Table 6: action-prediction accuracy (%) of the IL-trained value-iteration variants.
pub fn table6(variant: &str) -> Option<f64> {
    Some(match variant {
        "gvin" => 65.4,
        "gat" => 23.5,
        "nolstm" => 71.7,
        "marvin" => 75.8,
        _ => return None,
    })
}

/// Paper section 6 (load distribution): Gini of 2-agent MARVIN, mean and max.
pub const GINI: (f64, f64) = (0.075, 0.169);
