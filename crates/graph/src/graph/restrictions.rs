//! Turn-restriction relations (`type=restriction`) turned into forbidden segment transitions.
//!
//! Via-node restrictions map exactly onto transitions between two segments and are applied.
//! Via-way restrictions forbid a *sequence* of three or more segments, which a plain segment graph
//! cannot express without duplicating nodes; they are counted as skipped (reason `via_way`).

use super::Segment;
use crate::osm::{MemberKind, OsmData, Relation};
use std::collections::{BTreeMap, HashMap, HashSet};

/// The transitions turn restrictions forbid, and what happened to each relation.
#[derive(Debug, Default)]
pub struct Rules {
    forbidden: HashSet<(u32, u32)>,
    only: HashMap<u32, HashSet<u32>>,
    /// Relations applied.
    pub applied: usize,
    /// Relations skipped, by reason.
    pub skipped: BTreeMap<String, usize>,
}

impl Rules {
    /// Whether the transition a -> b survives every restriction.
    pub fn allows(&self, a: u32, b: u32) -> bool {
        if self.forbidden.contains(&(a, b)) {
            return false;
        }
        self.only.get(&a).is_none_or(|allowed| allowed.contains(&b))
    }

    fn skip(&mut self, reason: &str) {
        *self.skipped.entry(reason.to_string()).or_insert(0) += 1;
    }
}

/// The restriction value that applies to cars, if any (`restriction`, or its motorcar or
/// motor_vehicle variant); `None` for restrictions of other vehicles or with a car exception.
fn car_restriction(rel: &Relation) -> Option<&str> {
    let except = rel.tag("except").unwrap_or("");
    if except
        .split(';')
        .any(|e| matches!(e.trim(), "motorcar" | "motor_vehicle"))
    {
        return None;
    }
    rel.tag("restriction:motorcar")
        .or_else(|| rel.tag("restriction:motor_vehicle"))
        .or_else(|| rel.tag("restriction"))
}

/// Reads every restriction relation and resolves it against the segments.
pub fn collect(data: &OsmData, segments: &[Segment]) -> Rules {
    let mut by_way: HashMap<i64, Vec<u32>> = HashMap::new();
    for s in segments {
        by_way.entry(s.way_id).or_default().push(s.id);
    }
    let mut rules = Rules::default();
    for rel in &data.restrictions {
        let Some(value) = car_restriction(rel) else {
            continue;
        };
        let only = if value.starts_with("only_") {
            true
        } else if value.starts_with("no_") {
            false
        } else {
            rules.skip("unknown_kind");
            continue;
        };
        let ways = |role: &str| -> Vec<i64> {
            rel.members
                .iter()
                .filter(|m| m.role == role && m.kind == MemberKind::Way)
                .map(|m| m.id)
                .collect()
        };
        let (from, to) = (ways("from"), ways("to"));
        let via: Vec<_> = rel.members.iter().filter(|m| m.role == "via").collect();
        if via.iter().any(|m| m.kind == MemberKind::Way) {
            rules.skip("via_way");
            continue;
        }
        if from.is_empty() || to.is_empty() || via.len() != 1 {
            rules.skip("bad_members");
            continue;
        }
        let via = via[0].id;
        if !from.iter().chain(&to).all(|w| by_way.contains_key(w)) {
            rules.skip("way_not_in_graph");
            continue;
        }
        let mut pairs = 0usize;
        for &f in &from {
            let from_segs: Vec<u32> = by_way[&f]
                .iter()
                .copied()
                .filter(|&s| segments[s as usize].to_node == via)
                .collect();
            for &t in &to {
                let to_segs: Vec<u32> = by_way[&t]
                    .iter()
                    .copied()
                    .filter(|&s| segments[s as usize].from_node == via)
                    .collect();
                for &a in &from_segs {
                    let twin = segments[a as usize].twin;
                    let targets: Vec<u32> = if f == t {
                        // Same way on both sides: a U-turn restriction means the reverse twin;
                        // anything else means carrying on along the way.
                        if value == "no_u_turn" || value == "only_u_turn" {
                            twin.into_iter().collect()
                        } else {
                            to_segs
                                .iter()
                                .copied()
                                .filter(|&b| Some(b) != twin)
                                .collect()
                        }
                    } else {
                        to_segs.clone()
                    };
                    pairs += targets.len();
                    if only {
                        rules.only.entry(a).or_default().extend(targets);
                    } else {
                        rules.forbidden.extend(targets.into_iter().map(|b| (a, b)));
                    }
                }
            }
        }
        if pairs == 0 {
            rules.skip("members_do_not_meet");
        } else {
            rules.applied += 1;
        }
    }
    rules
}
