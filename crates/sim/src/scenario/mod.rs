//! Scenario files (docs/design.md §11): one TOML file per city run, and the region of the city
//! it covers.
//!
//! Paths inside a scenario are relative to the scenario file's folder, so a scenario and its
//! network can be moved together. Every table rejects unknown keys; errors name the file, the key
//! and its line.

mod backend;
pub mod bench;
pub mod compare;
mod macro_run;
pub mod new;
pub mod plan;
pub mod result;
pub mod routes;

pub use macro_run::{episode as macro_episode, run_macro};

pub use backend::Backend;
use marvin_base::error::{Error, Result};
use marvin_core::env::graph::EnvGraph;
use marvin_core::env::passes::PassDist;
use marvin_core::objective::Objective;
use marvin_core::policy::{Method, Network, NoNetworks};
use marvin_graph::dataset::sampler::{self, Buffers, CityIndex};
use marvin_graph::dataset::Edge;
use marvin_graph::graph::geo::Projection;
use marvin_graph::graph::road::RoadOptions;
use marvin_graph::graph::{self, RoadGraph, Segment};
use petgraph::graph::NodeIndex;
use petgraph::visit::EdgeRef;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap, HashSet};
use std::path::{Path, PathBuf};

/// A parsed scenario file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    /// Name in reports (defaults to the file stem).
    #[serde(default)]
    pub name: String,
    /// OSM extract, relative to the scenario file.
    pub network: PathBuf,
    /// Master seed: pass counts and anything not seeded more specifically.
    #[serde(default = "default_seed")]
    pub seed: u64,
    /// Pass distribution (`uniform:3`, `only:2`, ...; see `env::passes`).
    #[serde(default = "default_passes")]
    pub passes: String,
    /// Which part of the city.
    #[serde(default)]
    pub region: RegionSpec,
    /// The mapping fleet.
    pub fleet: FleetSpec,
    /// Where congestion comes from.
    #[serde(default)]
    pub traffic: TrafficSpec,
    /// How vehicles choose targets.
    #[serde(default)]
    pub policy: PolicySpec,
    /// Where results go.
    #[serde(default)]
    pub output: OutputSpec,
    /// Folder of the scenario file (paths are resolved against it); not part of the file.
    #[serde(skip)]
    pub base: PathBuf,
    /// The file itself; not part of the file.
    #[serde(skip)]
    pub file: PathBuf,
    /// The file's text as parsed, so that errors found later (once the region is known) name
    /// their key's line in what was read; not part of the file.
    #[serde(skip)]
    text: String,
    /// Folder of the default weights given on the command line (`marvin run --models`); not
    /// part of the file. Without it [`marvin_base::project::models`] finds one.
    #[serde(skip)]
    pub models: Option<PathBuf>,
}

fn default_model() -> Backend {
    Backend::Sumo
}
fn default_seed() -> u64 {
    1
}
fn default_passes() -> String {
    "uniform:3".into()
}

/// The region of the city: the whole SCC, a bounding box, a polygon, a grown compact region,
/// or the segments nearest a centre.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RegionSpec {
    /// `[lon_min, lat_min, lon_max, lat_max]`: segments whose geometry lies inside.
    pub bbox: Option<[f64; 4]>,
    /// Grow a compact region of about this many segments breadth-first from a seed segment;
    /// with `centre`, the segments nearest the centre.
    pub segments: Option<usize>,
    /// Seed of the growth (which segment it starts from).
    pub seed: Option<u64>,
    /// `[lon, lat]`: with `segments`, the region is the segments nearest this point.
    pub centre: Option<[f64; 2]>,
    /// Segments whose geometry lies inside this polygon.
    pub polygon: Option<Polygon>,
}

/// A region's outline: one ring of `[lon, lat]` points, or several rings (a GeoJSON Polygon's
/// outline and holes, a MultiPolygon's parts), where a point is inside if it is inside an odd
/// number of rings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Polygon {
    /// One ring.
    Ring(Vec<[f64; 2]>),
    /// Several rings.
    Rings(Vec<Vec<[f64; 2]>>),
}

impl Polygon {
    /// The rings, one or several.
    pub fn rings(&self) -> Vec<Vec<[f64; 2]>> {
        match self {
            Polygon::Ring(r) => vec![r.clone()],
            Polygon::Rings(rs) => rs.clone(),
        }
    }

    /// Why the outline cannot enclose anything, if it cannot: every ring needs three distinct
    /// points, each a finite longitude and latitude.
    pub fn check(&self) -> std::result::Result<(), String> {
        let rings = self.rings();
        if rings.is_empty() {
            return Err("holds no ring of [lon, lat] points".into());
        }
        for (i, r) in rings.iter().enumerate() {
            if let Some(p) = r.iter().find(|p| !valid_lon_lat(**p)) {
                return Err(format!(
                    "ring {i}: {p:?} is not a [lon, lat] point (lon -180..180, lat -90..90)"
                ));
            }
            // Three are enough: an outline of thousands of points is not compared pairwise.
            let mut distinct: Vec<[f64; 2]> = Vec::new();
            for p in r {
                if !distinct.contains(p) {
                    distinct.push(*p);
                    if distinct.len() == 3 {
                        break;
                    }
                }
            }
            if distinct.len() < 3 {
                return Err(format!(
                    "ring {i} has {} distinct points; a ring needs at least 3",
                    distinct.len()
                ));
            }
        }
        Ok(())
    }
}

/// Whether a scenario name may name its result folder: it becomes a folder under runs/, so one
/// plain path component only.
pub(crate) fn valid_name(name: &str) -> bool {
    let plain = |c: char| c.is_ascii_alphanumeric() || "._-".contains(c);
    !name.is_empty() && name.chars().all(plain) && !name.starts_with('.') && name.len() <= 100
}

/// Whether `[lon, lat]` is a point on Earth.
fn valid_lon_lat(p: [f64; 2]) -> bool {
    (-180.0..=180.0).contains(&p[0]) && (-90.0..=90.0).contains(&p[1])
}

/// A place on the network: a segment key (`"3515023_0f"`) or a `[lon, lat]` point, which
/// stands for the region's segment nearest to it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Place {
    /// A segment key `<way>_<piece><f|b>`.
    Key(String),
    /// A `[lon, lat]` point.
    Point([f64; 2]),
}

impl std::fmt::Display for Place {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Place::Key(k) => write!(f, "{k:?}"),
            Place::Point(p) => write!(f, "[{}, {}]", p[0], p[1]),
        }
    }
}

/// A start point may lie this far from the nearest street of the region, metres: a depot yard
/// or a car park is off the street graph, but a point further away is a typo or the wrong city.
pub const MAX_SNAP_M: f64 = 300.0;

/// One vehicle's start as the scenario gives it, and where the file gives it (for errors found
/// only once the region is known).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(transparent)]
pub struct Start {
    /// The place.
    pub place: Place,
    /// The file, key and line it came from; empty for a start made in code.
    #[serde(skip)]
    pub origin: Origin,
}

impl From<Place> for Start {
    fn from(place: Place) -> Self {
        Start {
            place,
            origin: Origin::default(),
        }
    }
}

/// Where a value stands in a scenario file.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Origin {
    /// The scenario file.
    pub file: PathBuf,
    /// The dotted key (`fleet.depot`, `fleet.starts[2]`).
    pub key: String,
    /// Its 1-based line (0 when unknown).
    pub line: usize,
}

impl Origin {
    /// An error about the value: at its key's line of the file, or a plain one for a value
    /// made in code.
    fn error(&self, message: String) -> Error {
        if self.file.as_os_str().is_empty() {
            Error::Invalid(message)
        } else {
            Error::Scenario {
                path: self.file.clone(),
                line: self.line,
                message: format!("{}: {message}", self.key),
            }
        }
    }
}

/// The fleet.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FleetSpec {
    /// Number of vehicles.
    pub size: usize,
    /// One start per vehicle: a segment key (`<way>_<piece><f|b>`) or a `[lon, lat]` point
    /// (the region's nearest segment); the same one may repeat. Random distinct segments if
    /// empty. With `depot`, every vehicle's start (filled in when the file is read).
    #[serde(default)]
    pub starts: Vec<Start>,
    /// Where every vehicle starts: a segment key or a `[lon, lat]` point. Instead of `starts`.
    pub depot: Option<Place>,
    /// Seed of the random starts.
    pub seed: Option<u64>,
    /// What the run is judged by and the policy plans for: `paper` (default), `fleet-hours`
    /// or `makespan` (see [`Objective`]). The summary reports fleet-hours and makespan
    /// whatever it is.
    #[serde(default)]
    pub objective: Objective,
    /// When the fleet starts, RFC 3339 (`2026-01-05T08:00:00Z`): the clock of the GPX tracks
    /// and of the legs. Default [`DEFAULT_START_TIME`], a fixed time so that the route files
    /// of a run are reproducible.
    #[serde(default)]
    pub start_time: Option<String>,
}

/// The fleet's start time where a scenario gives none: a Monday morning, fixed so that two
/// runs of one scenario write the same route files.
pub const DEFAULT_START_TIME: &str = "2026-01-05T08:00:00Z";

/// Parses an RFC 3339 time (`2026-01-05T08:00:00Z`, `2026-01-05T09:00:00+01:00`).
pub fn parse_start_time(text: &str) -> std::result::Result<time::OffsetDateTime, String> {
    time::OffsetDateTime::parse(text, &time::format_description::well_known::Rfc3339).map_err(|e| {
        format!("{text:?} is not an RFC 3339 time such as \"{DEFAULT_START_TIME}\" ({e})")
    })
}

impl FleetSpec {
    /// The moment the fleet starts: `start_time`, or [`DEFAULT_START_TIME`].
    pub fn start_time(&self) -> Result<time::OffsetDateTime> {
        parse_start_time(self.start_time.as_deref().unwrap_or(DEFAULT_START_TIME))
            .map_err(|m| Error::Invalid(format!("fleet.start_time: {m}")))
    }
}

/// Background demand: a level, vehicles per hour, or `auto`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Demand {
    /// `light`, `medium`, `heavy` or `none`; or `auto`: the highest rate at which the region
    /// keeps flowing, found under SUMO by short runs of the background traffic before the run
    /// (`sumo::calibrate`).
    Level(String),
    /// Vehicles inserted per hour over the whole region.
    PerHour(f64),
}

impl Default for Demand {
    fn default() -> Self {
        Demand::Level("medium".into())
    }
}

/// Vehicles per hour per lane-kilometre of the region at each named level (trips of at most
/// `sumo::demand::MAX_TRIP_S` free-flow seconds).
///
/// Calibrated under SUMO on the densest shipped network, the Monaco region of monaco.toml: at
/// "heavy" queues grow at junctions and the region slowly fills up, but traffic still moves for
/// the length of a run; "medium" stays stable for hours; "light" barely slows the fleet. The
/// onset of gridlock is sharp and city-dependent (sparser networks such as Manhattan's take
/// more), so give vehicles per hour for more.
pub const DEMAND_LEVELS: [(&str, f64); 4] = [
    ("none", 0.0),
    ("light", 10.0),
    ("medium", 20.0),
    ("heavy", 40.0),
];

/// Most background vehicles per hour a scenario may ask for by number (Monaco's "heavy" is
/// about 6,000; SUMO slows to a crawl long before 20,000).
pub const MAX_DEMAND_VPH: f64 = 20_000.0;

/// Largest fleet a scenario may have.
pub const MAX_FLEET: usize = 1_000;

/// Limits of the scenario's time settings, seconds: (key, lower bound (exclusive unless 0 is
/// allowed), upper bound). Every one is checked before any work.
const TIME_LIMITS: [(&str, f64, f64); 4] = [
    ("warmup_s", 0.0, 86_400.0),
    ("max_time_s", 0.0, 7.0 * 86_400.0),
    ("stuck_limit_s", 0.0, 86_400.0),
    ("time_to_teleport_s", 0.0, 86_400.0),
];

/// Checks a SUMO `--time-to-teleport` value (scenario key or command-line override).
pub fn check_time_to_teleport(t: f64) -> Result<()> {
    let (key, lo, hi) = TIME_LIMITS[3];
    if t > lo && t <= hi {
        Ok(())
    } else {
        Err(Error::Invalid(format!(
            "{key} must be in ({lo}, {hi}] seconds, got {t}"
        )))
    }
}

/// The demand that is found by calibration rather than given.
pub const AUTO_DEMAND: &str = "auto";

impl Demand {
    /// Whether the rate is to be found by calibration (`demand = "auto"`).
    pub fn is_auto(&self) -> bool {
        matches!(self, Demand::Level(l) if l == AUTO_DEMAND)
    }

    /// Vehicles per hour for a region with `lane_km` lane-kilometres; `auto` has none until a
    /// calibration finds it.
    pub fn per_hour(&self, lane_km: f64) -> Result<f64> {
        match self {
            d if d.is_auto() => Err(Error::Invalid(
                "traffic.demand = \"auto\" is found by calibration under SUMO (marvin sumo calibrate)"
                    .into(),
            )),
            Demand::PerHour(q) if (0.0..=MAX_DEMAND_VPH).contains(q) => Ok(*q),
            Demand::PerHour(q) => Err(Error::Invalid(format!(
                "traffic.demand must be from 0 to {MAX_DEMAND_VPH} vehicles per hour, got {q}"
            ))),
            Demand::Level(l) => DEMAND_LEVELS
                .iter()
                .find(|(n, _)| n == l)
                .map(|(_, k)| k * lane_km)
                .ok_or_else(|| {
                    Error::Invalid(format!(
                        "unknown traffic.demand {l:?}; known: none, light, medium, heavy, auto, or vehicles per hour"
                    ))
                }),
        }
    }
}

/// Traffic parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrafficSpec {
    /// `sumo` (the default), `macro` or `none`.
    #[serde(default = "default_model")]
    pub model: Backend,
    /// Background demand.
    #[serde(default)]
    pub demand: Demand,
    /// Seed of the background trips and of SUMO.
    #[serde(default = "default_seed")]
    pub seed: u64,
    /// Seconds of background traffic before the fleet is inserted.
    #[serde(default = "default_warmup")]
    pub warmup_s: f64,
    /// SUMO step length, seconds.
    #[serde(default = "default_step")]
    pub step_s: f64,
    /// SUMO's `--time-to-teleport` (seconds a vehicle may wait before SUMO teleports it).
    #[serde(default = "default_teleport")]
    pub time_to_teleport_s: f64,
    /// A fleet vehicle that does not advance along its route for this long is re-inserted.
    #[serde(default = "default_stuck")]
    pub stuck_limit_s: f64,
    /// Simulated seconds after which the run stops, whatever is left.
    #[serde(default = "default_max_time")]
    pub max_time_s: f64,
    /// Under SUMO, what the fleet expects of the segments it has not driven: `free-flow` (the
    /// default) or `learned` (the shipped travel-time model, `sumo::travel_time`).
    #[serde(default)]
    pub expect: Expect,
}

/// What the fleet expects a segment nobody has driven to take under SUMO.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Expect {
    /// Its free-flow time.
    #[default]
    FreeFlow,
    /// Free flow times the slowdown the travel-time model predicts
    /// (`models/sumo/travel-time.json`).
    Learned,
}

impl Expect {
    /// Where `learned` finds its model, under the models folder.
    pub const MODEL_FILE: &'static str = "sumo/travel-time.json";

    /// The model file `learned` reads: [`Expect::MODEL_FILE`] in the models folder
    /// (`$MARVIN_MODELS`, else `models/` of marvin's project).
    pub fn model_file() -> std::path::PathBuf {
        marvin_base::project::models(None)
            .path
            .join(Self::MODEL_FILE)
    }
}

impl std::fmt::Display for Expect {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&marvin_base::names::name(self))
    }
}

marvin_base::from_str_by_name!(Expect);

fn default_warmup() -> f64 {
    300.0
}
fn default_step() -> f64 {
    1.0
}
fn default_teleport() -> f64 {
    300.0
}
fn default_stuck() -> f64 {
    900.0
}
fn default_max_time() -> f64 {
    6.0 * 3600.0
}

impl Default for TrafficSpec {
    fn default() -> Self {
        TrafficSpec {
            model: Backend::Sumo,
            demand: Demand::default(),
            seed: 1,
            warmup_s: default_warmup(),
            step_s: default_step(),
            time_to_teleport_s: default_teleport(),
            stuck_limit_s: default_stuck(),
            max_time_s: default_max_time(),
            expect: Expect::FreeFlow,
        }
    }
}

/// Policy and its weights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicySpec {
    /// `greedy` (or another method's name), as written; [`PolicySpec::method`] is what it names.
    #[serde(default = "default_policy")]
    pub name: String,
    /// The method `name` names, parsed with the rest of the file.
    #[serde(skip, default = "default_method")]
    pub method: Method,
    /// Trained weights (for learned policies), relative to the scenario file.
    pub weights: Option<PathBuf>,
    /// Whether a learned policy may keep vehicles home (default true: the fleet-hours
    /// objective); false makes every vehicle work, which finishes sooner.
    #[serde(default = "default_retire")]
    pub retire: bool,
}

impl PolicySpec {
    /// Weights are only for learned policies: the message when a baseline is given some.
    fn check_weights(&self) -> std::result::Result<(), String> {
        if self.weights.is_some() && !self.method.is_learned() {
            return Err(format!(
                "policy {:?} is a baseline and takes no weights; name a learned policy ({}) or \
                 remove the weights",
                self.name,
                Method::learned_names().join(", ")
            ));
        }
        Ok(())
    }
}

fn default_retire() -> bool {
    true
}

fn default_policy() -> String {
    default_method().to_string()
}

fn default_method() -> Method {
    Method::Greedy
}

impl Default for PolicySpec {
    fn default() -> Self {
        PolicySpec {
            name: default_policy(),
            method: default_method(),
            weights: None,
            retire: true,
        }
    }
}

/// Output folder.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OutputSpec {
    /// Result folder, relative to the current directory (default `runs/<name>`).
    pub dir: Option<PathBuf>,
}

fn line_of(text: &str, offset: usize) -> usize {
    text[..offset.min(text.len())].matches('\n').count() + 1
}

/// Parses a TOML file's text into `T`; a syntax or schema error names the file and its line.
/// Scenario and sweep files are read through it.
pub fn parse_toml<T: serde::de::DeserializeOwned>(text: &str, path: &Path) -> Result<T> {
    toml::from_str(text).map_err(|e| Error::Scenario {
        path: path.to_path_buf(),
        line: e.span().map(|r| line_of(text, r.start)).unwrap_or(0),
        message: e.message().trim().to_string(),
    })
}

/// A bad value in a TOML file: names the file, the dotted key (`policy.name`) and the key's own
/// line.
pub fn key_error(text: &str, path: &Path, key: &str, message: String) -> Error {
    let parts: Vec<&str> = key.split('.').collect();
    Error::Scenario {
        path: path.to_path_buf(),
        line: key_line(text, &parts),
        message: format!("{key}: {message}"),
    }
}

/// Checks the fleet's starts and depot as written and records where each stands in the file;
/// a depot becomes every vehicle's start, so that starts are resolved in one place
/// ([`Region::starts`]) whichever way the file gives them.
fn check_places(fleet: &mut FleetSpec, text: &str, path: &Path) -> Result<()> {
    let check = |place: &Place, key: &str, line: usize| -> Result<()> {
        let why = match place {
            Place::Key(k) if k.trim().is_empty() => "a segment key is not empty".to_string(),
            Place::Point(p) if !valid_lon_lat(*p) => {
                format!("{place} is not a [lon, lat] point (lon -180..180, lat -90..90)")
            }
            _ => return Ok(()),
        };
        Err(Error::Scenario {
            path: path.to_path_buf(),
            line,
            message: format!("{key}: {why}"),
        })
    };
    for (i, st) in fleet.starts.iter_mut().enumerate() {
        st.origin = Origin {
            file: path.to_path_buf(),
            key: format!("fleet.starts[{i}]"),
            line: item_line(text, &["fleet", "starts"], i),
        };
        check(&st.place, &st.origin.key, st.origin.line)?;
    }
    if let Some(d) = &fleet.depot {
        let origin = Origin {
            file: path.to_path_buf(),
            key: "fleet.depot".into(),
            line: key_line(text, &["fleet", "depot"]),
        };
        check(d, &origin.key, origin.line)?;
        fleet.starts = vec![
            Start {
                place: d.clone(),
                origin,
            };
            fleet.size
        ];
    }
    Ok(())
}

/// The 1-based line of element `index` of the array at `path` in the TOML `text` (an array
/// written over several lines names the element's own line); the key's line where the element
/// has no span.
fn item_line(text: &str, path: &[&str], index: usize) -> usize {
    let at_key = key_line(text, path);
    let Ok(doc) = toml_edit::ImDocument::parse(text) else {
        return at_key;
    };
    let mut item: Option<&toml_edit::Item> = None;
    let mut table: &dyn toml_edit::TableLike = doc.as_table();
    for (i, name) in path.iter().enumerate() {
        let Some(it) = table.get(name) else {
            return at_key;
        };
        if i + 1 == path.len() {
            item = Some(it);
        } else if let Some(t) = it.as_table_like() {
            table = t;
        } else {
            return at_key;
        }
    }
    item.and_then(|it| it.as_array())
        .and_then(|a| a.get(index))
        .and_then(|v| v.span())
        .map_or(at_key, |r| line_of(text, r.start))
}

/// The 1-based line of the key at `path` (`["policy", "name"]`) in the TOML `text`, from the
/// parser's spans; 0 where the key is not in the file (its value is the default).
fn key_line(text: &str, path: &[&str]) -> usize {
    let Ok(doc) = toml_edit::ImDocument::parse(text) else {
        return 0;
    };
    let mut table: &dyn toml_edit::TableLike = doc.as_table();
    for (i, name) in path.iter().enumerate() {
        let Some((key, item)) = table.get_key_value(name) else {
            return 0;
        };
        if i + 1 == path.len() {
            return key.span().map_or(0, |r| line_of(text, r.start));
        }
        let Some(t) = item.as_table_like() else {
            return 0;
        };
        table = t;
    }
    0
}

/// How `Scenario::parse` reports a bad key: its dotted path and the message.
type Bad<'a> = dyn Fn(&str, String) -> Error + 'a;

/// `[fleet]`'s own checks, before its places are resolved: a size in range, depot or starts
/// (not both), one start per vehicle, a readable start time.
fn check_fleet(fleet: &FleetSpec, bad: &Bad<'_>) -> Result<()> {
    if fleet.size == 0 || fleet.size > MAX_FLEET {
        return Err(bad(
            "fleet.size",
            format!(
                "the fleet needs 1 to {MAX_FLEET} vehicles, not {}",
                fleet.size
            ),
        ));
    }
    if fleet.depot.is_some() && !fleet.starts.is_empty() {
        return Err(bad(
            "fleet.depot",
            "give either depot (every vehicle starts there) or starts (one per vehicle), \
             not both"
                .into(),
        ));
    }
    if !fleet.starts.is_empty() && fleet.starts.len() != fleet.size {
        return Err(bad(
            "fleet.starts",
            format!(
                "{} starts for a fleet of {}",
                fleet.starts.len(),
                fleet.size
            ),
        ));
    }
    if let Some(st) = &fleet.start_time {
        parse_start_time(st).map_err(|m| bad("fleet.start_time", m))?;
    }
    Ok(())
}

/// `[region]`: exactly one way of giving it (bbox, polygon, or segments with centre or seed),
/// and that one well formed.
fn check_region(r: &RegionSpec, bad: &Bad<'_>) -> Result<()> {
    if r.bbox.is_some() && (r.segments.is_some() || r.polygon.is_some() || r.centre.is_some()) {
        return Err(bad(
            "region.bbox",
            "give one of bbox, polygon or segments (with centre or seed), not several".into(),
        ));
    }
    if let Some(p) = &r.polygon {
        if r.segments.is_some() || r.centre.is_some() {
            return Err(bad(
                "region.polygon",
                "give either polygon or segments (with centre or seed), not both".into(),
            ));
        }
        p.check().map_err(|m| bad("region.polygon", m))?;
    }
    if let Some(c) = r.centre {
        if !valid_lon_lat(c) {
            return Err(bad(
                "region.centre",
                format!("{c:?} is not a [lon, lat] point (lon -180..180, lat -90..90)"),
            ));
        }
        if r.segments.is_none() {
            return Err(bad(
                "region.centre",
                "needs region.segments: how many segments nearest the centre the region \
                 holds"
                    .into(),
            ));
        }
        if r.seed.is_some() {
            return Err(bad(
                "region.seed",
                "a region around a centre is not drawn at random: remove the seed (or the \
                 centre)"
                    .into(),
            ));
        }
    }
    if let Some(b) = r.bbox {
        if !(b[0] < b[2] && b[1] < b[3]) {
            return Err(bad(
                "region.bbox",
                "must be [lon_min, lat_min, lon_max, lat_max]".into(),
            ));
        }
    }
    if r.segments == Some(0) {
        return Err(bad("region.segments", "must be at least 1".into()));
    }
    Ok(())
}

/// `[traffic]`: a demand that reads, SUMO's step bounds, and every time limit in its range.
fn check_traffic(t: &TrafficSpec, bad: &Bad<'_>) -> Result<()> {
    if !t.demand.is_auto() {
        t.demand
            .per_hour(1.0)
            .map_err(|e| bad("traffic.demand", e.to_string()))?;
    }
    // SUMO's own bounds: steps below a millisecond are refused by SUMO itself.
    if !(t.step_s >= 0.001 && t.step_s <= 10.0) {
        return Err(bad(
            "traffic.step_s",
            format!("must be in [0.001, 10] seconds, got {}", t.step_s),
        ));
    }
    let values = [
        t.warmup_s,
        t.max_time_s,
        t.stuck_limit_s,
        t.time_to_teleport_s,
    ];
    for ((key, lo, hi), v) in TIME_LIMITS.into_iter().zip(values) {
        // NaN fails both comparisons; warm-up alone may be 0.
        let above = if key == "warmup_s" { v >= lo } else { v > lo };
        if !(above && v <= hi) {
            let open = if key == "warmup_s" { "[" } else { "(" };
            return Err(bad(
                &format!("traffic.{key}"),
                format!("must be in {open}{lo}, {hi}] seconds, got {v}"),
            ));
        }
    }
    Ok(())
}

impl Scenario {
    /// Reads and checks a scenario file.
    pub fn load(path: &Path) -> Result<Scenario> {
        let text = marvin_base::fsutil::read_input_text(path)?;
        Self::parse(&text, path)
    }

    /// Parses scenario text; `path` names the file in errors and anchors relative paths.
    /// The checks run in the file's order: name, passes, `[fleet]`, `[region]`, `[traffic]`,
    /// `[policy]`; the first that fails is the error.
    pub fn parse(text: &str, path: &Path) -> Result<Scenario> {
        let mut s: Scenario = parse_toml(text, path)?;
        let named = s.anchor(text, path);
        // `key` is the dotted path of the offending key (`policy.name`): the error names it and
        // points at its line.
        let bad = |key: &str, message: String| key_error(text, path, key, message);
        if named && !valid_name(&s.name) {
            return Err(bad(
                "name",
                format!(
                    "{:?} must be 1 to 100 letters, digits, '.', '_' or '-', not starting with \
                     '.' (it names the result folder runs/<name>)",
                    s.name
                ),
            ));
        }
        s.pass_dist().map_err(|e| bad("passes", e.to_string()))?;
        check_fleet(&s.fleet, &bad)?;
        check_places(&mut s.fleet, text, path)?;
        check_region(&s.region, &bad)?;
        check_traffic(&s.traffic, &bad)?;
        s.policy.method = s
            .policy
            .name
            .parse()
            .map_err(|e: Error| bad("policy.name", e.to_string()))?;
        s.policy
            .check_weights()
            .map_err(|m| bad("policy.weights", m))?;
        Ok(s)
    }

    /// Ties a freshly parsed scenario to its file: the path, the text (so late errors can name
    /// their line) and the folder relative paths start from; a scenario without a name takes
    /// the file's stem. Returns whether the file named it (only a given name is checked).
    fn anchor(&mut self, text: &str, path: &Path) -> bool {
        self.file = path.to_path_buf();
        self.text = text.to_string();
        self.base = path
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(Path::new("."))
            .to_path_buf();
        let named = !self.name.is_empty();
        if !named {
            self.name = path
                .file_stem()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_else(|| "scenario".into());
        }
        named
    }

    /// Puts `seed` in place of the file's seeds: the scenario's draw of starts and pass counts,
    /// the fleet's, and the background traffic's (what `--seed` means everywhere).
    pub fn override_seed(&mut self, seed: u64) {
        self.seed = seed;
        self.traffic.seed = seed;
        self.fleet.seed = Some(seed);
    }

    /// Runs another policy than the file names (`marvin run --policy NAME [--weights FILE]`):
    /// the same checks as the file's `[policy]`. Weights are taken as given (relative to the
    /// current folder), not relative to the scenario file.
    pub fn override_policy(
        &mut self,
        method: Option<&Method>,
        weights: Option<&Path>,
    ) -> Result<()> {
        if let Some(m) = method {
            if m.network() == Some(Network::Marvin) && weights.is_none() {
                return Err(Error::Invalid(
                    "--policy marvin needs --weights FILE (marvin-il, marvin-rl and marvin-plan \
                     run with the shipped weights)"
                        .into(),
                ));
            }
            self.policy.name = m.to_string();
            self.policy.method = m.clone();
            self.policy.weights = None;
        }
        if let Some(w) = weights {
            // Absolute, so that resolving against the scenario's folder leaves it as given.
            let abs = std::path::absolute(w).map_err(|e| Error::io(w, e))?;
            self.policy.weights = Some(abs);
            self.policy
                .check_weights()
                .map_err(|m| Error::Invalid(format!("--weights {}: {m}", w.display())))?;
        }
        Ok(())
    }

    /// The fleet policy the scenario names: a baseline, or a learned method with its weights
    /// (`policy.weights`, relative to the scenario file, else the file for the scenario's
    /// objective in the models folder, found like `marvin eval`'s). Weights
    /// trained for another objective are used with a note on stderr.
    pub fn policy(&self) -> Result<Box<dyn marvin_core::policy::Policy>> {
        if let Some(why) = self.policy.method.unsupported(self.fleet.objective) {
            return Err(self.key_err("policy.name", why));
        }
        let name = self.policy.name.as_str();
        let Some(path) = self.weights_path()? else {
            return self.policy.method.build(self.seed, &NoNetworks);
        };
        let (model, meta) = marvin_model::model::load(&path)?;
        let network: &str = match self.policy.method.network() {
            Some(n) => n.name(),
            None => name,
        };
        marvin_model::model::learned::check_variant(network, &model, &path)?;
        let trained = marvin_model::model::learned::trained_objective(&meta);
        if trained != self.fleet.objective {
            marvin_base::progress::warn(format!(
                "note: {}: the weights {} were trained for the {trained} objective; the scenario \
                 is judged by {}",
                self.file.display(),
                path.display(),
                self.fleet.objective
            ));
        }
        if let Method::Rollout { name, options } = &self.policy.method {
            // The weights are those of the rollout's learned prior.
            let prior = marvin_model::model::NetworkPrior::new(model, None, self.seed);
            let rollout = marvin_core::policy::Rollout::new(name, options.clone(), self.seed);
            return Ok(Box::new(rollout.with_prior(Box::new(prior))));
        }
        Ok(Box::new(marvin_model::model::MarvinPolicy::new(
            model,
            marvin_model::model::PolicyOptions {
                name: name.to_string(),
                seed: self.seed,
                retire: self.policy.retire,
                window: self.policy.method.window(),
                ..marvin_model::model::PolicyOptions::default()
            },
        )))
    }

    /// The weights file a learned policy runs with (`None` for a baseline): `policy.weights`
    /// relative to the scenario file, else the file for the scenario's objective in the models
    /// folder ([`Scenario::models`], else [`marvin_base::project::models`]); an error naming where
    /// it looked where that folder has none.
    pub fn weights_path(&self) -> Result<Option<PathBuf>> {
        let Some(network) = self.policy.method.network() else {
            return Ok(None);
        };
        let name = network.name();
        Ok(Some(match (&self.policy.weights, network) {
            (Some(w), _) => self.base.join(w),
            (None, Network::Marvin) => {
                return Err(self.key_err(
                    "policy.name",
                    "policy \"marvin\" needs `weights = \"FILE\"` in [policy] (or run it \
                     with --weights FILE)"
                        .into(),
                ))
            }
            (None, _) => {
                let models = marvin_base::project::models(self.models.as_deref());
                let path = marvin_model::model::learned::weights_for(
                    &models.path,
                    name,
                    self.fleet.objective,
                );
                if !path.is_file() {
                    return Err(marvin_model::model::learned::missing_weights(
                        name,
                        self.fleet.objective,
                        &models,
                    ));
                }
                path
            }
        }))
    }

    /// Checksums of the files a run of the scenario reads: the scenario file itself, its
    /// network and, for a learned policy, its weights (where that file exists), each resolved
    /// against `cwd` (the folder the run starts in). A finished run whose inputs differ from
    /// these is out of date.
    pub fn inputs(&self, cwd: &Path) -> Result<BTreeMap<String, String>> {
        let mut inputs = BTreeMap::new();
        let sum = marvin_base::fsutil::file_checksum;
        inputs.insert("scenario".to_string(), sum(&cwd.join(&self.file))?);
        inputs.insert("network".to_string(), sum(&cwd.join(self.network_path()))?);
        // A learned policy without a weights file has nothing to checksum; the run itself
        // reports what is missing.
        if let Some(w) = self.weights_path().ok().flatten().map(|w| cwd.join(w)) {
            if w.is_file() {
                inputs.insert("weights".to_string(), sum(&w)?);
            }
        }
        // Under SUMO a learned expectation reads the travel-time model: a new fit is a new run.
        if self.traffic.expect == Expect::Learned {
            let m = cwd.join(Expect::model_file());
            if m.is_file() {
                inputs.insert("travel-time model".to_string(), sum(&m)?);
            }
        }
        Ok(inputs)
    }

    /// The network file, resolved against the scenario's folder.
    pub fn network_path(&self) -> PathBuf {
        self.base.join(&self.network)
    }

    /// The pass distribution.
    pub fn pass_dist(&self) -> Result<PassDist> {
        self.passes.parse::<PassDist>()
    }

    /// What the fleet knows of its hidden state before it looks, under `traffic`: the
    /// scenario's pass distribution and traffic model.
    pub fn prior(&self, traffic: Backend) -> Result<marvin_core::env::Prior> {
        Ok(marvin_core::env::Prior {
            passes: self.pass_dist()?,
            traffic: traffic.prior_traffic(),
        })
    }

    /// The fleet's start segments and every segment's hidden pass count, drawn over the
    /// scenario's whole region (what [`Scenario::region`] returns) and keyed by segment, so
    /// that every traffic model runs the same draw: a backend that has to leave segments out
    /// maps it onto what it keeps with [`FleetDraw::onto`], never draws again over less.
    pub fn fleet_draw(&self, region: &Region) -> Result<FleetDraw> {
        // Random starts are distinct segments; a depot or given starts may be shared.
        if self.fleet.starts.is_empty() && self.fleet.size > region.len() {
            return Err(self.key_err(
                "fleet.size",
                format!(
                    "{} vehicles for a region of {} segments; every vehicle drawn at random \
                     needs its own start segment (objective {}); a `depot` or `starts` may \
                     share one",
                    self.fleet.size,
                    region.len(),
                    self.fleet.objective
                ),
            ));
        }
        let starts = region.starts(
            &self.fleet.starts,
            self.fleet.size,
            self.fleet.seed.unwrap_or(self.seed),
        )?;
        let dist = self.pass_dist()?;
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed);
        // One count per segment in the region's order: the region's order is fixed by the
        // network and the region spec alone, so the same scenario always draws the same counts.
        let passes = region
            .segments
            .iter()
            .map(|s| (s.key(), dist.sample(&mut rng)))
            .collect();
        Ok(FleetDraw {
            starts: starts.iter().map(|&i| region.segments[i].key()).collect(),
            passes,
        })
    }

    /// The result folder: `--out`, the scenario's `output.dir`, or `runs/<name>`.
    pub fn output_dir(&self, over: Option<&Path>) -> PathBuf {
        match (over, &self.output.dir) {
            (Some(o), _) => o.to_path_buf(),
            (None, Some(d)) => d.clone(),
            (None, None) => PathBuf::from("runs").join(&self.name),
        }
    }

    /// A folder beside the scenario's result folder, its name with `suffix` appended
    /// (`runs/krems-plan`): where `marvin plan` and `marvin sumo calibrate` write by default.
    pub fn sibling_dir(&self, suffix: &str) -> PathBuf {
        let run = self.output_dir(None);
        let mut name = run.file_name().unwrap_or_default().to_os_string();
        name.push(suffix);
        run.with_file_name(name)
    }

    /// Imports the network and cuts the scenario's region out of it. A region a fleet cannot
    /// drive is refused: a bbox that misses the extract (the error says where the extract
    /// is), or a region of fewer than two segments, which has no cycle through its segments.
    pub fn region(&self) -> Result<Region> {
        let path = self.network_path();
        let g = graph::import(&path, RoadOptions::default())?;
        if let Some(b) = self.region.bbox {
            self.check_bbox_meets(&g, b, &path)?;
        }
        let region = Region::from_spec(&g, &self.region, &path)?;
        if region.len() < 2 {
            let key = if self.region.bbox.is_some() {
                "region.bbox"
            } else if self.region.polygon.is_some() {
                "region.polygon"
            } else {
                "region.segments"
            };
            return Err(self.key_err(
                key,
                format!(
                    "the region's largest strongly connected part is {} segment, which no \
                     vehicle can drive in a loop; a region needs at least two segments that \
                     reach each other: widen it",
                    region.len()
                ),
            ));
        }
        Ok(region)
    }

    /// Refuses a bbox that holds no segment of the extract, saying where the extract's roads
    /// are and whether the bbox reads as lat/lon instead of lon/lat.
    fn check_bbox_meets(&self, g: &RoadGraph, b: [f64; 4], network: &Path) -> Result<()> {
        match bbox_miss(g, b, network) {
            Some(m) => Err(self.key_err("region.bbox", m)),
            None => Ok(()),
        }
    }

    /// An error at `key`'s line of the scenario file (line 0 where the file does not hold the
    /// key).
    fn key_err(&self, key: &str, message: String) -> Error {
        key_error(&self.text, &self.file, key, message)
    }
}

/// Why a bbox holds no segment of the extract, if it holds none: where the extract's roads are,
/// and whether the bbox reads as lat/lon instead of lon/lat.
pub(crate) fn bbox_miss(g: &RoadGraph, b: [f64; 4], network: &Path) -> Option<String> {
    let inside = |b: [f64; 4]| {
        g.graph.node_weights().any(|s| {
            s.geometry
                .iter()
                .all(|p| p[0] >= b[0] && p[0] <= b[2] && p[1] >= b[1] && p[1] <= b[3])
        })
    };
    if inside(b) {
        return None;
    }
    let mut span = [
        f64::INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::NEG_INFINITY,
    ];
    for p in g.graph.node_weights().flat_map(|s| s.geometry.iter()) {
        span = [
            span[0].min(p[0]),
            span[1].min(p[1]),
            span[2].max(p[0]),
            span[3].max(p[1]),
        ];
    }
    let swapped = if inside([b[1], b[0], b[3], b[2]]) {
        " — read as [lat_min, lon_min, lat_max, lon_max] it would: the order is \
         [lon_min, lat_min, lon_max, lat_max]"
    } else {
        ""
    };
    Some(format!(
        "{b:?} holds no road segment of {}, whose roads span lon {:.4}..{:.4}, lat \
         {:.4}..{:.4}{swapped}",
        network.display(),
        span[0],
        span[2],
        span[1],
        span[3]
    ))
}

/// A strongly connected part of a city: what one run maps. Indices are local (0..n).
#[derive(Debug, Clone)]
pub struct Region {
    /// Segments of the region.
    pub segments: Vec<Segment>,
    /// Transitions (local indices).
    pub transitions: Vec<(usize, usize)>,
    /// Signalised junctions inside the region.
    pub signal_nodes: HashSet<i64>,
    /// Projection for SUMO coordinates and maps.
    pub projection: Projection,
    /// Local index of each segment key.
    pub by_key: HashMap<String, usize>,
    /// Segments of the whole city not in the region (for drawing).
    pub outside: Vec<Segment>,
    /// Network file it came from.
    pub source: PathBuf,
}

impl Region {
    /// Cuts the region a spec asks for out of a city graph, keeping its largest SCC.
    pub fn from_spec(g: &RoadGraph, spec: &RegionSpec, path: &Path) -> Result<Region> {
        let n = g.graph.node_count();
        let chosen: Vec<u32> = if let Some(poly) = &spec.polygon {
            let rings = poly.rings();
            // Most of a city lies outside a detailed outline's box: test the box first.
            let (lo, hi) = graph::geo::bbox(rings.iter().flatten()).unwrap_or_default();
            let in_box =
                |p: [f64; 2]| p[0] >= lo[0] && p[0] <= hi[0] && p[1] >= lo[1] && p[1] <= hi[1];
            g.graph
                .node_indices()
                .filter(|&i| {
                    let geometry = &g.graph[i].geometry;
                    geometry.iter().all(|&p| in_box(p))
                        && geometry
                            .iter()
                            .all(|&p| graph::geo::inside_rings(&rings, p))
                })
                .map(|i| i.index() as u32)
                .collect()
        } else if let (Some(c), Some(k)) = (spec.centre, spec.segments) {
            return Self::around(g, c, k, path);
        } else if let Some(b) = spec.bbox {
            let mut keep = Vec::new();
            for i in g.graph.node_indices() {
                let s = &g.graph[i];
                let inside = s
                    .geometry
                    .iter()
                    .all(|p| p[0] >= b[0] && p[0] <= b[2] && p[1] >= b[1] && p[1] <= b[3]);
                if inside {
                    keep.push(i.index() as u32);
                }
            }
            keep
        } else if let Some(k) = spec.segments {
            if k >= n {
                (0..n as u32).collect()
            } else {
                let city = CityIndex::new(&g.graph);
                let mut buf = Buffers::new(n);
                let mut rng = ChaCha8Rng::seed_from_u64(spec.seed.unwrap_or(1));
                let lo = (k * 9 / 10).max(1);
                let hi = (k * 11 / 10).max(lo);
                let mut found = None;
                for _ in 0..200 {
                    if let Some(d) = sampler::draw(&city, lo, hi, &mut rng, &mut buf) {
                        found = Some(d.nodes);
                        break;
                    }
                }
                found.ok_or_else(|| Error::NoRoads {
                    path: path.to_path_buf(),
                    detail: format!(
                        "no strongly connected region of {lo}..{hi} segments found in 200 tries"
                    ),
                })?
            }
        } else {
            (0..n as u32).collect()
        };
        let region = Self::induced(g, &chosen, path)?;
        if region.segments.is_empty() {
            return Err(Error::NoRoads {
                path: path.to_path_buf(),
                detail: "the scenario's region holds no drivable, strongly connected roads".into(),
            });
        }
        Ok(region)
    }

    /// The region of at least `k` segments (or the whole city) nearest `centre`: the largest
    /// strongly connected part of the nearest segments, taking in more of them until it holds
    /// `k`. Nearness is the distance to a segment's geometry, so the region is a compact patch
    /// of streets around the centre.
    fn around(g: &RoadGraph, centre: [f64; 2], k: usize, path: &Path) -> Result<Region> {
        let proj = Projection {
            lon0: centre[0],
            lat0: centre[1],
        };
        let mut order: Vec<(f64, u32)> = g
            .graph
            .node_indices()
            .map(|i| {
                let d = graph::geo::distance_to_polyline_m(&proj, centre, &g.graph[i].geometry);
                (d, i.index() as u32)
            })
            .collect();
        order.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        let nodes: Vec<u32> = order.iter().map(|&(_, v)| v).collect();
        let mut take = k.min(nodes.len());
        loop {
            let region = Self::induced(g, &nodes[..take], path)?;
            if region.len() >= k || take == nodes.len() {
                return Ok(region);
            }
            // Streets at the edge of the patch lack their way back until more of the patch is
            // in: grow by a quarter at a time, so that the region overshoots `k` little.
            take = (take + take / 4 + 1).min(nodes.len());
        }
    }

    /// The largest SCC of the subgraph induced by `nodes` (petgraph indices).
    fn induced(g: &RoadGraph, nodes: &[u32], path: &Path) -> Result<Region> {
        let set: HashSet<u32> = nodes.iter().copied().collect();
        let mut sub = petgraph::graph::DiGraph::<u32, ()>::new();
        let mut local = HashMap::new();
        for &v in nodes {
            local.insert(v, sub.add_node(v));
        }
        for e in g.graph.edge_references() {
            let (a, b) = (e.source().index() as u32, e.target().index() as u32);
            if set.contains(&a) && set.contains(&b) {
                sub.add_edge(local[&a], local[&b], ());
            }
        }
        let mut comps = petgraph::algo::kosaraju_scc(&sub);
        comps.sort_by_key(|c| std::cmp::Reverse(c.len()));
        let Some(best) = comps.into_iter().next() else {
            return Err(Error::NoRoads {
                path: path.to_path_buf(),
                detail: "the scenario's region is empty".into(),
            });
        };
        let mut keep: Vec<u32> = best.iter().map(|&i| sub[i]).collect();
        keep.sort_unstable();
        let index: HashMap<u32, usize> = keep.iter().enumerate().map(|(i, &v)| (v, i)).collect();
        let segments: Vec<Segment> = keep
            .iter()
            .map(|&v| g.graph[NodeIndex::new(v as usize)].clone())
            .collect();
        let mut transitions = Vec::new();
        for e in g.graph.edge_references() {
            let (a, b) = (e.source().index() as u32, e.target().index() as u32);
            if let (Some(&x), Some(&y)) = (index.get(&a), index.get(&b)) {
                transitions.push((x, y));
            }
        }
        transitions.sort_unstable();
        let junctions: HashSet<i64> = segments
            .iter()
            .flat_map(|s| [s.from_node, s.to_node])
            .collect();
        let signal_nodes = g
            .signal_nodes
            .iter()
            .copied()
            .filter(|n| junctions.contains(n))
            .collect();
        let projection = Projection::centred_on(segments.iter().flat_map(|s| s.geometry.iter()));
        let by_key = segments
            .iter()
            .enumerate()
            .map(|(i, s)| (s.key(), i))
            .collect();
        let outside = g
            .graph
            .node_indices()
            .filter(|i| !index.contains_key(&(i.index() as u32)))
            .map(|i| g.graph[i].clone())
            .chain(g.dropped.iter().cloned())
            .collect();
        Ok(Region {
            segments,
            transitions,
            signal_nodes,
            projection,
            by_key,
            outside,
            source: path.to_path_buf(),
        })
    }

    /// The largest SCC of the region without the segments `drop` rejects; the rejected and
    /// cut-off segments move to `outside`. Returns the new region and the keys it lost.
    pub fn without(&self, drop: impl Fn(&Segment) -> bool) -> (Region, Vec<String>) {
        let mut g = petgraph::graph::DiGraph::<usize, ()>::new();
        let nodes: Vec<_> = (0..self.len()).map(|i| g.add_node(i)).collect();
        for &(a, b) in &self.transitions {
            if !drop(&self.segments[a]) && !drop(&self.segments[b]) {
                g.add_edge(nodes[a], nodes[b], ());
            }
        }
        let mut comps = petgraph::algo::kosaraju_scc(&g);
        comps.sort_by_key(|c| std::cmp::Reverse(c.len()));
        let mut keep = vec![false; self.len()];
        if let Some(best) = comps.first() {
            for &n in best {
                if !drop(&self.segments[g[n]]) {
                    keep[g[n]] = true;
                }
            }
        }
        let mut index = vec![usize::MAX; self.len()];
        let mut segments = Vec::new();
        let mut lost = Vec::new();
        let mut outside = self.outside.clone();
        for (i, s) in self.segments.iter().enumerate() {
            if keep[i] {
                index[i] = segments.len();
                segments.push(s.clone());
            } else {
                lost.push(s.key());
                outside.push(s.clone());
            }
        }
        let transitions = self
            .transitions
            .iter()
            .filter(|&&(a, b)| keep[a] && keep[b])
            .map(|&(a, b)| (index[a], index[b]))
            .collect();
        let by_key = segments
            .iter()
            .enumerate()
            .map(|(i, s)| (s.key(), i))
            .collect();
        let region = Region {
            segments,
            transitions,
            signal_nodes: self.signal_nodes.clone(),
            projection: self.projection,
            by_key,
            outside,
            source: self.source.clone(),
        };
        (region, lost)
    }

    /// Number of segments.
    pub fn len(&self) -> usize {
        self.segments.len()
    }

    /// True if the region has no segments.
    pub fn is_empty(&self) -> bool {
        self.segments.is_empty()
    }

    /// Lane-kilometres of the region (demand levels scale with it).
    pub fn lane_km(&self) -> f64 {
        self.segments
            .iter()
            .map(|s| s.length_m * f64::from(s.lanes.max(1)))
            .sum::<f64>()
            / 1000.0
    }

    /// The environment graph of the region (all-pairs free-flow times included).
    pub fn env_graph(&self) -> EnvGraph {
        self.env_graph_timed(self.segments.iter().map(Segment::free_flow_s).collect())
    }

    /// [`Region::env_graph`] with each segment taking `ff[v]` seconds instead of its free-flow
    /// time (the expected times of `sumo::travel_time`): every planner, router and network of
    /// the episode then reads these times.
    pub fn env_graph_timed(&self, ff: Vec<f64>) -> EnvGraph {
        let edges: Vec<Edge> = self
            .transitions
            .iter()
            .map(|&(a, b)| Edge {
                from: a as u32,
                to: b as u32,
                weight_s: ff[b],
            })
            .collect();
        EnvGraph::from_parts(
            self.len(),
            &edges,
            ff,
            self.segments.iter().map(|s| s.length_m).collect(),
            self.segments.iter().map(|s| s.speed_mps).collect(),
            self.segments.iter().map(|s| s.lanes).collect(),
            None,
        )
    }

    /// Start segments: the given places (keys, or points snapped to the nearest segment of the
    /// region; several vehicles may share one), or distinct random ones drawn with `seed`.
    pub fn starts(&self, places: &[Start], size: usize, seed: u64) -> Result<Vec<usize>> {
        marvin_core::env::check_agents(self.len(), size)?;
        if places.is_empty() {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            return Ok(rand::seq::index::sample(&mut rng, self.len(), size).into_vec());
        }
        let mut out = Vec::with_capacity(places.len());
        // A depot is one place given for every vehicle: snap it once.
        let mut last: Option<(&Place, usize)> = None;
        for st in places {
            let i = match last {
                Some((p, i)) if *p == st.place => i,
                _ => self.resolve(st)?,
            };
            last = Some((&st.place, i));
            out.push(i);
        }
        Ok(out)
    }

    /// The segment a start stands for: its key's, or the region's segment nearest its point
    /// (within [`MAX_SNAP_M`]).
    fn resolve(&self, st: &Start) -> Result<usize> {
        match &st.place {
            Place::Key(k) => self.by_key.get(k).copied().ok_or_else(|| {
                let whole = if self.outside.iter().any(|s| s.key() == *k) {
                    "is a segment of the extract outside the scenario's region"
                } else {
                    "is no segment of the extract (keys read <way>_<piece><f|b>, as in \
                     `marvin graph export`)"
                };
                st.origin.error(format!(
                    "start segment {k:?} {whole} ({} segments in the region)",
                    self.len()
                ))
            }),
            Place::Point(p) => {
                let (d, i) = self.nearest(*p);
                if d <= MAX_SNAP_M {
                    return Ok(i);
                }
                let outside = self
                    .outside
                    .iter()
                    .map(|s| graph::geo::distance_to_polyline_m(&self.projection, *p, &s.geometry))
                    .fold(f64::INFINITY, f64::min);
                let mut why = format!(
                    "{} is {d:.0} m from the nearest street of the scenario's region ({} \
                     segments, nearest {}); a start must lie within {MAX_SNAP_M:.0} m of one",
                    st.place,
                    self.len(),
                    self.segments[i].key()
                );
                if outside <= MAX_SNAP_M {
                    why.push_str(&format!(
                        "; it is {outside:.0} m from a street of the extract outside the region: \
                         widen the region or move the start"
                    ));
                }
                if self.nearest([p[1], p[0]]).0 <= MAX_SNAP_M {
                    why.push_str(
                        "; read as [lat, lon] it would lie in the region: points are [lon, lat]",
                    );
                }
                Err(st.origin.error(why))
            }
        }
    }

    /// Metres from `p` (`[lon, lat]`) to the nearest segment of the region, and that segment
    /// (the first of equals: a two-way street's two directions share their geometry).
    pub fn nearest(&self, p: [f64; 2]) -> (f64, usize) {
        let mut best = (f64::INFINITY, 0);
        for (i, s) in self.segments.iter().enumerate() {
            let d = graph::geo::distance_to_polyline_m(&self.projection, p, &s.geometry);
            if d < best.0 {
                best = (d, i);
            }
        }
        best
    }
}

/// The fleet's draw over a scenario's whole region, by segment key: what makes two runs of one
/// scenario comparable whichever traffic model ran them.
#[derive(Debug, Clone, PartialEq)]
pub struct FleetDraw {
    /// Start segment of each vehicle.
    pub starts: Vec<String>,
    /// Hidden pass count of every segment of the region.
    pub passes: BTreeMap<String, u32>,
}

/// A vehicle whose drawn start is a segment the run's region left out, and where it starts
/// instead.
#[derive(Debug, Clone, PartialEq)]
pub struct MovedStart {
    /// The vehicle.
    pub agent: usize,
    /// The drawn start, left out of the run's region.
    pub from: String,
    /// The segment it starts on instead.
    pub to: String,
    /// Free-flow seconds of driving from `from` to `to`.
    pub away_s: f64,
}

/// A [`FleetDraw`] placed on the region a run holds (local indices of that region).
#[derive(Debug, Clone)]
pub struct PlacedDraw {
    /// The draw itself, over the scenario's whole region.
    pub draw: FleetDraw,
    /// Start segment of each vehicle in the run's region.
    pub starts: Vec<usize>,
    /// Hidden pass count of each segment of the run's region.
    pub passes: Vec<u32>,
    /// Starts that fell on a segment the run's region left out, moved to the nearest kept one.
    pub moved: Vec<MovedStart>,
}

impl FleetDraw {
    /// Places the draw on `kept`, a part of the scenario's region `full` (the segments a backend
    /// can hold): pass counts by key, so every kept segment keeps its own count and the
    /// segments left out are no work for the fleet. A start on a segment left out moves to the
    /// nearest kept segment no other vehicle starts on (fewest free-flow seconds of driving from
    /// it through `full`, ties to the lower index of `full`): deterministic, so every run of the
    /// scenario on that backend starts there, and each move is returned for the record.
    pub fn onto(&self, full: &Region, kept: &Region) -> Result<PlacedDraw> {
        let passes = kept
            .segments
            .iter()
            .map(|s| {
                let k = s.key();
                self.passes.get(&k).copied().ok_or_else(|| {
                    Error::Invalid(format!(
                        "segment {k} of the run's region is not in the scenario's region"
                    ))
                })
            })
            .collect::<Result<Vec<u32>>>()?;
        let distinct: HashSet<&String> = self.starts.iter().collect();
        if distinct.len() > kept.len() {
            return Err(Error::Invalid(format!(
                "{} start segments for the {} segments this traffic model can hold of the \
                 region's {}; every start needs a segment of its own",
                distinct.len(),
                kept.len(),
                full.len()
            )));
        }
        let mut starts: Vec<Option<usize>> = self
            .starts
            .iter()
            .map(|k| kept.by_key.get(k).copied())
            .collect();
        let mut taken: HashSet<usize> = starts.iter().flatten().copied().collect();
        let mut moved: Vec<MovedStart> = Vec::new();
        for (agent, (start, from)) in starts.iter_mut().zip(&self.starts).enumerate() {
            if start.is_some() {
                continue;
            }
            // Vehicles that share a left-out start (a depot) move together.
            if let Some(m) = moved.iter().find(|m| &m.from == from).cloned() {
                *start = kept.by_key.get(&m.to).copied();
                moved.push(MovedStart { agent, ..m });
                continue;
            }
            let &src = full.by_key.get(from).ok_or_else(|| {
                Error::Invalid(format!(
                    "start segment {from:?} is not in the scenario's region"
                ))
            })?;
            let (to, away_s) = nearest(full, src, |s| {
                kept.by_key
                    .get(&s.key())
                    .copied()
                    .filter(|i| !taken.contains(i))
            })
            .ok_or_else(|| {
                Error::Invalid(format!(
                    "vehicle {agent}'s start {from} is left out and no free segment of the \
                     run's region can be reached from it"
                ))
            })?;
            taken.insert(to);
            *start = Some(to);
            moved.push(MovedStart {
                agent,
                from: from.clone(),
                to: kept.segments[to].key(),
                away_s,
            });
        }
        Ok(PlacedDraw {
            draw: self.clone(),
            starts: starts.into_iter().flatten().collect(),
            passes,
            moved,
        })
    }
}

/// The segment nearest `src` in free-flow seconds of driving through `region` for which `pick`
/// answers (what it answers, and the seconds); ties go to the lower index of `region`.
fn nearest(
    region: &Region,
    src: usize,
    pick: impl Fn(&Segment) -> Option<usize>,
) -> Option<(usize, f64)> {
    use std::cmp::Reverse;
    let mut out = vec![Vec::new(); region.len()];
    for &(a, b) in &region.transitions {
        out[a].push(b);
    }
    let mut best = vec![f64::INFINITY; region.len()];
    // Non-negative finite seconds order like their bit patterns.
    let mut heap = std::collections::BinaryHeap::new();
    best[src] = 0.0;
    heap.push(Reverse((0.0f64.to_bits(), src)));
    while let Some(Reverse((bits, v))) = heap.pop() {
        let d = f64::from_bits(bits);
        if d > best[v] {
            continue;
        }
        if let Some(found) = pick(&region.segments[v]) {
            return Some((found, d));
        }
        for &u in &out[v] {
            let du = d + region.segments[u].free_flow_s().max(0.0);
            if du < best[u] {
                best[u] = du;
                heap.push(Reverse((du.to_bits(), u)));
            }
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    const OK: &str = r#"
network = "../networks/bautzen.osm.pbf"
[fleet]
size = 2
"#;

    #[test]
    fn minimal_file_parses_with_defaults() {
        let s = Scenario::parse(OK, Path::new("scenarios/x.toml")).expect("parses");
        assert_eq!(s.name, "x");
        assert_eq!(s.traffic.model, Backend::Sumo);
        assert_eq!(s.policy.name, "greedy");
        assert_eq!(
            s.network_path(),
            Path::new("scenarios/../networks/bautzen.osm.pbf")
        );
    }

    /// The start time is RFC 3339 with its offset kept; a bad one names its key and line.
    #[test]
    fn the_fleet_start_time_is_checked_on_its_line() {
        let s = Scenario::parse(OK, Path::new("x.toml")).expect("parses");
        let default = s.fleet.start_time().expect("default");
        assert_eq!(
            default.unix_timestamp(),
            1_767_600_000,
            "2026-01-05T08:00:00Z"
        );
        let text = OK.replace(
            "size = 2",
            "size = 2\nstart_time = \"2026-03-02T06:30:00+01:00\"",
        );
        let s = Scenario::parse(&text, Path::new("x.toml")).expect("parses");
        let t = s.fleet.start_time().expect("given");
        assert_eq!(t.unix_timestamp(), 1_772_429_400);
        let text = OK.replace("size = 2", "size = 2\nstart_time = \"2026-03-02 06:30\"");
        let e = Scenario::parse(&text, Path::new("x.toml")).expect_err("not RFC 3339");
        let msg = e.to_string();
        assert!(
            msg.contains("x.toml:5") && msg.contains("fleet.start_time"),
            "{msg}"
        );
    }

    #[test]
    fn the_fleet_names_its_objective() {
        let s = Scenario::parse(OK, Path::new("x.toml")).expect("parses");
        assert_eq!(s.fleet.objective, Objective::Paper, "the default");
        let text = OK.replace("size = 2", "size = 2\nobjective = \"makespan\"");
        let s = Scenario::parse(&text, Path::new("x.toml")).expect("parses");
        assert_eq!(s.fleet.objective, Objective::Makespan);
        let text = OK.replace("size = 2", "size = 2\nobjective = \"min-max\"");
        let msg = Scenario::parse(&text, Path::new("x.toml"))
            .unwrap_err()
            .to_string();
        assert!(msg.starts_with("x.toml:5:"), "{msg}");
        for name in ["paper", "fleet-hours", "makespan"] {
            assert!(msg.contains(name), "{msg}");
        }
    }

    /// Every number has a range: absurd values that would hang a run (`warmup_s = 1e9`,
    /// `demand = 1e7`) or mean nothing (`time_to_teleport_s = nan`, negative) are refused with
    /// their key.
    #[test]
    fn every_number_has_a_range() {
        let with = |section: &str, line: &str| {
            let text = if section == "fleet" {
                OK.replace("size = 2", line)
            } else {
                format!("{OK}[{section}]\n{line}\n")
            };
            Scenario::parse(&text, Path::new("x.toml"))
                .map(|_| ())
                .map_err(|e| e.to_string())
        };
        for (section, line, key) in [
            ("traffic", "warmup_s = 1e9", "warmup_s"),
            ("traffic", "max_time_s = 1e12", "max_time_s"),
            ("traffic", "demand = 1e7", "demand"),
            ("traffic", "time_to_teleport_s = nan", "time_to_teleport_s"),
            ("traffic", "time_to_teleport_s = -5", "time_to_teleport_s"),
            ("traffic", "stuck_limit_s = inf", "stuck_limit_s"),
            ("fleet", "size = 100000", "size"),
        ] {
            let e = with(section, line).expect_err(line);
            assert!(e.contains(key), "{line}: {e}");
        }
        assert!(with("traffic", "warmup_s = 0").is_ok());
        assert!(with("traffic", "step_s = 1e-9")
            .expect_err("tiny step")
            .contains("step_s"));
        let e =
            with("policy", "name = \"greedy\"\nweights = \"w.safetensors\"").expect_err("weights");
        assert!(e.contains("weights") && e.contains("baseline"), "{e}");
        for name in ["../../etc", "a/b", ".hidden", ""] {
            let text = format!("name = {name:?}\n{OK}");
            let e = Scenario::parse(&text, Path::new("x.toml"))
                .map(|_| ())
                .map_err(|e| e.to_string());
            if name.is_empty() {
                // An empty name falls back to the file stem.
                assert!(e.is_ok(), "{e:?}");
            } else {
                assert!(e.expect_err(name).contains("name"), "{name}");
            }
        }
        assert!(with("traffic", "demand = 500").is_ok());
        assert!(check_time_to_teleport(f64::NAN).is_err());
        assert!(check_time_to_teleport(120.0).is_ok());
    }

    #[test]
    fn unknown_key_names_key_and_line() {
        let text = format!("{OK}colour = \"red\"\n");
        let e = Scenario::parse(&text, Path::new("s.toml")).unwrap_err();
        let msg = e.to_string();
        assert!(msg.contains("colour"), "{msg}");
        assert!(msg.starts_with("s.toml:5:"), "{msg}");
    }

    /// An error in `[policy] name` names the line of that key, not the top-level `name` (the
    /// first line starting with the key's name): the parser's spans point at the key itself.
    #[test]
    fn errors_point_at_the_offending_key_not_a_namesake() {
        let text = format!("name = \"x\"\n{OK}[traffic]\nstep_s = 0\n[policy]\nname = \"nope\"\n");
        let lines: Vec<&str> = text.lines().collect();
        let line_of = |needle: &str| 1 + lines.iter().position(|l| *l == needle).expect(needle);
        let e = Scenario::parse(&text, Path::new("s.toml"))
            .unwrap_err()
            .to_string();
        let step = line_of("step_s = 0");
        assert!(
            e.starts_with(&format!("s.toml:{step}: traffic.step_s")),
            "{e}"
        );
        let text = text.replace("step_s = 0", "step_s = 1");
        let e = Scenario::parse(&text, Path::new("s.toml"))
            .unwrap_err()
            .to_string();
        let policy = line_of("name = \"nope\"");
        assert!(policy > 1);
        assert!(
            e.starts_with(&format!("s.toml:{policy}: policy.name")),
            "{e}"
        );
    }

    /// A corner of Monaco around way 176334440, a closed way with one junction: SUMO cannot
    /// hold its two self-loops and leaves out the way's other piece, cut off with them. The
    /// seed's random starts put vehicle 1 on one of the self-loops.
    const MONACO_CORNER: &str = r#"
network = "../networks/monaco.osm.pbf"
seed = 4
passes = "uniform:5"
[region]
bbox = [7.4392, 43.7460, 7.4494, 43.7562]
[fleet]
size = 2
"#;

    /// Free-flow seconds of driving from `src` to every segment of `r` (entering a segment costs
    /// its free-flow time), by plain relaxation: the reference the nearest start is checked by.
    fn driving_s(r: &Region, src: usize) -> Vec<f64> {
        let mut d = vec![f64::INFINITY; r.len()];
        d[src] = 0.0;
        for _ in 0..r.len() {
            for &(a, b) in &r.transitions {
                d[b] = d[b].min(d[a] + r.segments[b].free_flow_s());
            }
        }
        d
    }

    #[test]
    fn the_draw_is_placed_on_a_trimmed_region_by_key() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../scenarios/corner.toml");
        let sc = Scenario::parse(MONACO_CORNER, &path).expect("parses");
        let full = sc.region().expect("region");
        let draw = sc.fleet_draw(&full).expect("draw");
        assert_eq!(draw.passes.len(), full.len());
        assert_eq!(
            draw.starts[1], "176334440_1f",
            "the seed starts on the self-loop"
        );
        let (kept, lost) = full.without(|s| s.from_node == s.to_node);
        assert_eq!(
            lost,
            [
                "176334440_0f",
                "176334440_0b",
                "176334440_1f",
                "176334440_1b"
            ]
        );
        // Segments after the left-out ones sit at other positions: a draw by position would
        // give them other counts.
        assert_ne!(full.segments[17].key(), kept.segments[17].key());
        let placed = draw.onto(&full, &kept).expect("placed");
        assert_eq!(placed.passes.len(), kept.len());
        for (i, s) in kept.segments.iter().enumerate() {
            assert_eq!(placed.passes[i], draw.passes[&s.key()], "{}", s.key());
        }
        // Vehicle 0 keeps its start; vehicle 1 moves to the nearest kept segment that is not
        // vehicle 0's.
        assert_eq!(kept.segments[placed.starts[0]].key(), draw.starts[0]);
        assert_eq!(placed.moved.len(), 1, "{:?}", placed.moved);
        let m = &placed.moved[0];
        assert_eq!((m.agent, m.from.as_str()), (1, "176334440_1f"));
        assert_eq!(kept.segments[placed.starts[1]].key(), m.to);
        assert_ne!(placed.starts[0], placed.starts[1]);
        let d = driving_s(&full, full.by_key["176334440_1f"]);
        let to = full.by_key[&m.to];
        assert!((d[to] - m.away_s).abs() < 1e-9, "{} vs {}", d[to], m.away_s);
        assert!(m.away_s > 0.0);
        for s in &kept.segments {
            let k = s.key();
            if k != m.to && k != draw.starts[0] {
                assert!(
                    d[full.by_key[&k]] >= m.away_s,
                    "{k} is nearer than {}",
                    m.to
                );
            }
        }
        // Placing again gives the same; on the whole region the draw stays as drawn.
        let again = draw.onto(&full, &kept).expect("placed");
        assert_eq!((again.starts, again.moved), (placed.starts, placed.moved));
        let whole = draw.onto(&full, &full).expect("placed");
        assert!(whole.moved.is_empty());
        assert_eq!(
            whole.starts,
            draw.starts
                .iter()
                .map(|k| full.by_key[k])
                .collect::<Vec<_>>()
        );
        let counts: Vec<u32> = full
            .segments
            .iter()
            .map(|s| draw.passes[&s.key()])
            .collect();
        assert_eq!(whole.passes, counts);
        // A fleet larger than what is kept cannot be placed.
        let mut big = draw.clone();
        big.starts = full
            .segments
            .iter()
            .take(kept.len() + 1)
            .map(|s| s.key())
            .collect();
        let e = big.onto(&full, &kept).expect_err("too few segments");
        assert!(
            e.to_string()
                .contains("every start needs a segment of its own"),
            "{e}"
        );
    }

    /// A depot becomes every vehicle's start; each start keeps its own line for errors found
    /// once the region is known.
    #[test]
    fn starts_and_depots_keep_their_lines() {
        let text = OK.replace("size = 2", "size = 3\ndepot = [14.41, 51.19]");
        let s = Scenario::parse(&text, Path::new("x.toml")).expect("parses");
        assert_eq!(s.fleet.starts.len(), 3);
        assert!(s
            .fleet
            .starts
            .iter()
            .all(|st| st.place == Place::Point([14.41, 51.19])
                && st.origin.key == "fleet.depot"
                && st.origin.line == 5));
        let text = OK.replace(
            "size = 2",
            "size = 2\nstarts = [\n  \"1_0f\",\n  [14.4, 51.2],\n]",
        );
        let s = Scenario::parse(&text, Path::new("x.toml")).expect("parses");
        assert_eq!(s.fleet.starts[0].place, Place::Key("1_0f".into()));
        assert_eq!(s.fleet.starts[1].origin.line, 7);
        assert_eq!(s.fleet.starts[1].origin.key, "fleet.starts[1]");
        let text = OK.replace(
            "size = 2",
            "size = 2\nstarts = [\"a\", \"b\"]\ndepot = \"a\"",
        );
        let e = Scenario::parse(&text, Path::new("x.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("x.toml:6: fleet.depot"), "{e}");
        let text = OK.replace("size = 2", "size = 2\nstarts = [\"a\", [95.0, 200.0]]");
        let e = Scenario::parse(&text, Path::new("x.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("x.toml:5: fleet.starts[1]"), "{e}");
    }

    #[test]
    fn polygons_need_three_points_on_earth() {
        let with = |r: &str| Scenario::parse(&format!("{OK}[region]\n{r}\n"), Path::new("x.toml"));
        assert!(with("polygon = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]]").is_ok());
        assert!(with("polygon = [[[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]], [[0.2, 0.2], [0.3, 0.2], [0.3, 0.3]]]").is_ok());
        for bad in [
            "polygon = [[0.0, 0.0], [1.0, 0.0], [0.0, 0.0]]",
            "polygon = [[0.0, 0.0], [1.0, 0.0], [1.0, 99.0]]",
            "polygon = []",
        ] {
            let e = with(bad).unwrap_err().to_string();
            assert!(e.contains("region.polygon"), "{bad}: {e}");
        }
        let rings = vec![
            vec![[0.0, 0.0], [4.0, 0.0], [4.0, 4.0], [0.0, 4.0]],
            vec![[1.0, 1.0], [2.0, 1.0], [2.0, 2.0], [1.0, 2.0]],
        ];
        assert!(graph::geo::inside_rings(&rings, [3.0, 3.0]));
        assert!(!graph::geo::inside_rings(&rings, [1.5, 1.5]), "in the hole");
        assert!(!graph::geo::inside_rings(&rings, [5.0, 1.5]));
    }

    #[test]
    fn bad_values_are_rejected() {
        let text = OK.replace("size = 2", "size = 0");
        assert!(Scenario::parse(&text, Path::new("s.toml")).is_err());
        let text = format!("{OK}[traffic]\ndemand = \"insane\"\n");
        let e = Scenario::parse(&text, Path::new("s.toml")).unwrap_err();
        assert!(e.to_string().contains("demand"), "{e}");
    }
}
