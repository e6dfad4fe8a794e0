//! A scripted stand-in for SUMO, so that the co-simulation loop's fault paths run in unit tests
//! without Python: vehicles drive their routes at a fixed speed over the region's real segment
//! lengths, and a [`Script`] makes chosen vehicles fail to insert, freeze, vanish or teleport,
//! blocks an edge for a while, or makes a step fail.

use super::simulation::{
    BridgeError, ReadMode, SimResult, Simulation, StepReport, VehicleState, Versions,
};
use std::collections::HashMap;

/// What goes wrong, and when (simulation seconds).
#[derive(Debug, Clone, Default)]
pub struct Script {
    /// Vehicle ids (exact, or a prefix ending in `*`) SUMO never inserts.
    pub never_insert: Vec<String>,
    /// A vehicle stops moving from this time on (it stays in the network).
    pub freeze: Vec<(String, f64)>,
    /// A vehicle leaves the network at this time, wherever it is.
    pub vanish: Vec<(String, f64)>,
    /// A vehicle starts a teleport at this time and reappears two edges on, one step later.
    pub teleport: Vec<(String, f64)>,
    /// The first step at or after this time fails, as a SUMO error would.
    pub fail_step_at: Option<f64>,
    /// An edge blocked from the first time to the second (a jam, an accident, a closed road):
    /// meanwhile no vehicle on it makes progress, a vehicle about to enter it waits at the end
    /// of its own edge, and no vehicle is inserted onto it.
    pub block: Vec<(String, f64, f64)>,
}

impl Script {
    /// Whether `edge` is blocked at time `t`.
    pub fn blocked(&self, edge: &str, t: f64) -> bool {
        self.block
            .iter()
            .any(|(e, from, until)| e == edge && t >= *from && t < *until)
    }
}

fn matches(pattern: &str, vid: &str) -> bool {
    match pattern.strip_suffix('*') {
        Some(prefix) => vid.starts_with(prefix),
        None => pattern == vid,
    }
}

#[derive(Debug, Clone)]
struct Vehicle {
    route: Vec<String>,
    idx: usize,
    /// Metres driven along the current edge.
    along_m: f64,
    inserted: bool,
    /// Time at which a teleport that started ends.
    teleport_until: Option<f64>,
}

/// The fake simulation.
#[derive(Debug)]
pub struct FakeSumo {
    time: f64,
    step_s: f64,
    speed_mps: f64,
    lengths: HashMap<String, f64>,
    vehicles: HashMap<String, Vehicle>,
    script: Script,
}

impl FakeSumo {
    /// A network of `edges` (id and length in metres), stepped every `step_s` seconds, every
    /// vehicle driving at `speed_mps`.
    pub fn new(edges: Vec<(String, f64)>, step_s: f64, speed_mps: f64, script: Script) -> Self {
        FakeSumo {
            time: 0.0,
            step_s,
            speed_mps,
            lengths: edges.into_iter().collect(),
            vehicles: HashMap::new(),
            script,
        }
    }

    fn vehicle(&mut self, id: &str) -> SimResult<&mut Vehicle> {
        self.vehicles.get_mut(id).ok_or_else(|| BridgeError::Sumo {
            call: "vehicle".into(),
            message: format!("Vehicle '{id}' is not known."),
        })
    }

    fn length(&self, edge: &str) -> f64 {
        self.lengths.get(edge).copied().unwrap_or(1.0).max(0.1)
    }

    fn at(list: &[(String, f64)], vid: &str, t0: f64, t1: f64) -> bool {
        list.iter()
            .any(|(p, t)| matches(p, vid) && *t > t0 - 1e-9 && *t <= t1 + 1e-9)
    }

    /// Moves one vehicle by one step; true when it reached the end of its route.
    fn drive(&mut self, vid: &str, rep: &mut StepReport, t0: f64) -> bool {
        let frozen = self
            .script
            .freeze
            .iter()
            .any(|(p, t)| matches(p, vid) && self.time >= *t);
        let teleport = Self::at(&self.script.teleport, vid, t0, self.time);
        let step_m = self.speed_mps * self.step_s;
        let lengths: Vec<f64> = self.vehicles[vid]
            .route
            .iter()
            .map(|e| self.length(e))
            .collect();
        let now = self.time;
        let v = self.vehicles.get_mut(vid).expect("driven vehicle exists");
        if let Some(until) = v.teleport_until {
            if now + 1e-9 >= until {
                v.teleport_until = None;
                v.idx = (v.idx + 2).min(v.route.len() - 1);
                v.along_m = 0.0;
                rep.teleport_end.push(vid.to_string());
            }
            return false;
        }
        if teleport {
            v.teleport_until = Some(now + self.step_s);
            rep.teleport_start.push(vid.to_string());
            return false;
        }
        if frozen || self.script.blocked(&v.route[v.idx], now) {
            return false;
        }
        v.along_m += step_m;
        while v.along_m >= lengths[v.idx] {
            if v.idx + 1 == v.route.len() {
                return true;
            }
            if self.script.blocked(&v.route[v.idx + 1], now) {
                // Waiting at the end of its edge to enter the blocked one.
                v.along_m = lengths[v.idx];
                return false;
            }
            v.along_m -= lengths[v.idx];
            v.idx += 1;
        }
        false
    }
}

impl Simulation for FakeSumo {
    fn step(&mut self, watch: &[String]) -> SimResult<StepReport> {
        let t0 = self.time;
        self.time += self.step_s;
        if self.script.fail_step_at.is_some_and(|t| self.time >= t) {
            return Err(BridgeError::Sumo {
                call: "step".into(),
                message: format!("scripted failure at t={}", self.time),
            });
        }
        let mut rep = StepReport {
            time: self.time,
            ..StepReport::default()
        };
        let mut ids: Vec<String> = self.vehicles.keys().cloned().collect();
        ids.sort();
        for vid in ids {
            let inserted = self.vehicles[&vid].inserted;
            if !inserted {
                if self.script.never_insert.iter().any(|p| matches(p, &vid)) {
                    continue;
                }
                let onto = self.vehicles[&vid].route.first();
                if onto.is_some_and(|e| self.script.blocked(e, self.time)) {
                    continue;
                }
                self.vehicles.get_mut(&vid).expect("listed").inserted = true;
                rep.departed.push(vid.clone());
                continue;
            }
            let vanish = Self::at(&self.script.vanish, &vid, t0, self.time);
            if vanish || self.drive(&vid, &mut rep, t0) {
                self.vehicles.remove(&vid);
                rep.arrived.push(vid);
            }
        }
        rep.vehicles = watch
            .iter()
            .map(|id| {
                self.vehicles.get(id).filter(|v| v.inserted).map(|v| {
                    let teleporting = v.teleport_until.is_some();
                    VehicleState {
                        road: if teleporting {
                            String::new()
                        } else {
                            v.route[v.idx].clone()
                        },
                        route_index: v.idx as i32,
                    }
                })
            })
            .collect();
        rep.min_expected = self.vehicles.len() as i32;
        Ok(rep)
    }

    fn time(&mut self) -> SimResult<f64> {
        Ok(self.time)
    }

    fn add_type(&mut self, _id: &str, _rgba: [u8; 4]) -> SimResult<()> {
        Ok(())
    }

    fn add_vehicle(
        &mut self,
        id: &str,
        _route_id: &str,
        edges: &[String],
        _vtype: &str,
        _depart: &str,
    ) -> SimResult<()> {
        if self.vehicles.contains_key(id) {
            return Err(BridgeError::Sumo {
                call: format!("vehicle.add({id})"),
                message: format!("The vehicle '{id}' to add already exists."),
            });
        }
        if let Some(e) = edges.iter().find(|e| !self.lengths.contains_key(*e)) {
            return Err(BridgeError::Sumo {
                call: format!("vehicle.add({id})"),
                message: format!("Unknown edge '{e}'"),
            });
        }
        self.vehicles.insert(
            id.to_string(),
            Vehicle {
                route: edges.to_vec(),
                idx: 0,
                along_m: 0.0,
                inserted: false,
                teleport_until: None,
            },
        );
        Ok(())
    }

    fn subscribe(&mut self, _id: &str) -> SimResult<()> {
        Ok(())
    }

    /// As SUMO does: the edges already driven stay at the head of the route and the route index
    /// runs on, so the new route starts at the current index.
    fn set_route(&mut self, id: &str, edges: &[String]) -> SimResult<()> {
        let v = self.vehicle(id)?;
        if edges.first() != Some(&v.route[v.idx]) {
            return Err(BridgeError::Sumo {
                call: "vehicle.setRoute".into(),
                message: format!(
                    "Route replacement failed for {id}: the route does not start at {}",
                    v.route[v.idx]
                ),
            });
        }
        let idx = v.idx;
        v.route.truncate(idx);
        v.route.extend_from_slice(edges);
        Ok(())
    }

    fn remove_vehicle(&mut self, id: &str) -> SimResult<()> {
        self.vehicle(id)?;
        self.vehicles.remove(id);
        Ok(())
    }

    fn road_id(&mut self, id: &str) -> SimResult<String> {
        let v = self.vehicle(id)?;
        Ok(v.route[v.idx].clone())
    }

    fn route_index(&mut self, id: &str) -> SimResult<i32> {
        Ok(self.vehicle(id)?.idx as i32)
    }

    fn route(&mut self, id: &str) -> SimResult<Vec<String>> {
        Ok(self.vehicle(id)?.route.clone())
    }

    fn close(&mut self) -> SimResult<()> {
        Ok(())
    }

    fn mode(&self) -> ReadMode {
        ReadMode::Poll
    }

    fn versions(&self) -> Option<Versions> {
        None
    }

    fn timings(&self) -> (f64, f64) {
        (0.0, 0.0)
    }
}
