//! What the co-simulation loop asks of a microscopic simulator, as a trait: the bridge's
//! [`Sumo`](marvin_bridge::Sumo) is the real one (feature `sumo`), and the unit tests drive the
//! loop's state machine (insertion failures, stuck, removed and lost vehicles, teleports, blocked
//! edges, the time limit, an aborted run) against a scripted fake, without Python.

pub use marvin_bridge::{BridgeError, ReadMode, StepReport, VehicleState, Versions};

/// Result of a simulator call; errors carry the simulator's own message.
pub type SimResult<T> = std::result::Result<T, BridgeError>;

/// The calls of one running simulation, in the bridge's terms (edge ids are our segment keys).
pub trait Simulation {
    /// Advances one step and reads the watched vehicles and the step's events.
    fn step(&mut self, watch: &[String]) -> SimResult<StepReport>;
    /// Simulation time, seconds.
    fn time(&mut self) -> SimResult<f64>;
    /// Defines a vehicle type for the fleet, with a colour.
    fn add_type(&mut self, id: &str, rgba: [u8; 4]) -> SimResult<()>;
    /// Adds a vehicle on the first edge of `edges` (a new route `route_id`), departing `depart`.
    fn add_vehicle(
        &mut self,
        id: &str,
        route_id: &str,
        edges: &[String],
        vtype: &str,
        depart: &str,
    ) -> SimResult<()>;
    /// Subscribes to a vehicle's edge and route index ([`ReadMode::Subscribe`]).
    fn subscribe(&mut self, id: &str) -> SimResult<()>;
    /// Replaces a vehicle's route; the first edge must be the one it is on.
    fn set_route(&mut self, id: &str, edges: &[String]) -> SimResult<()>;
    /// Removes a vehicle from the network.
    fn remove_vehicle(&mut self, id: &str) -> SimResult<()>;
    /// A vehicle's current edge.
    fn road_id(&mut self, id: &str) -> SimResult<String>;
    /// A vehicle's index along its route.
    fn route_index(&mut self, id: &str) -> SimResult<i32>;
    /// A vehicle's current route.
    fn route(&mut self, id: &str) -> SimResult<Vec<String>>;
    /// Ends the simulation; safe to call twice.
    fn close(&mut self) -> SimResult<()>;
    /// How fleet vehicles are read.
    fn mode(&self) -> ReadMode;
    /// Versions of the simulator, for the record (none for a fake).
    fn versions(&self) -> Option<Versions>;
    /// Seconds spent in simulator calls in all, and of those in stepping itself.
    fn timings(&self) -> (f64, f64);
}

#[cfg(feature = "sumo-in-process")]
impl Simulation for marvin_bridge::Sumo {
    fn step(&mut self, watch: &[String]) -> SimResult<StepReport> {
        marvin_bridge::Sumo::step(self, watch)
    }
    fn time(&mut self) -> SimResult<f64> {
        marvin_bridge::Sumo::time(self)
    }
    fn add_type(&mut self, id: &str, rgba: [u8; 4]) -> SimResult<()> {
        marvin_bridge::Sumo::add_type(self, id, rgba)
    }
    fn add_vehicle(
        &mut self,
        id: &str,
        route_id: &str,
        edges: &[String],
        vtype: &str,
        depart: &str,
    ) -> SimResult<()> {
        marvin_bridge::Sumo::add_vehicle(self, id, route_id, edges, vtype, depart)
    }
    fn subscribe(&mut self, id: &str) -> SimResult<()> {
        marvin_bridge::Sumo::subscribe(self, id)
    }
    fn set_route(&mut self, id: &str, edges: &[String]) -> SimResult<()> {
        marvin_bridge::Sumo::set_route(self, id, edges)
    }
    fn remove_vehicle(&mut self, id: &str) -> SimResult<()> {
        marvin_bridge::Sumo::remove_vehicle(self, id)
    }
    fn road_id(&mut self, id: &str) -> SimResult<String> {
        marvin_bridge::Sumo::road_id(self, id)
    }
    fn route_index(&mut self, id: &str) -> SimResult<i32> {
        marvin_bridge::Sumo::route_index(self, id)
    }
    fn route(&mut self, id: &str) -> SimResult<Vec<String>> {
        marvin_bridge::Sumo::route(self, id)
    }
    fn close(&mut self) -> SimResult<()> {
        marvin_bridge::Sumo::close(self)
    }
    fn mode(&self) -> ReadMode {
        marvin_bridge::Sumo::mode(self)
    }
    fn versions(&self) -> Option<Versions> {
        Some(marvin_bridge::Sumo::versions(self).clone())
    }
    fn timings(&self) -> (f64, f64) {
        (self.call_s, self.sumo_s)
    }
}
