//! The road model: which OSM ways a car may drive, in which directions, how fast, on how many lanes.
//!
//! Default free-flow speeds by class, used when a way has no usable `maxspeed` (km/h):
//!
//! | class | km/h | class | km/h |
//! |---|---|---|---|
//! | motorway | 110 | motorway_link | 60 |
//! | trunk | 90 | trunk_link | 50 |
//! | primary | 65 | primary_link | 45 |
//! | secondary | 55 | secondary_link | 40 |
//! | tertiary | 45 | tertiary_link | 35 |
//! | unclassified | 40 | residential | 30 |
//! | living_street | 10 | service | 20 |
//!
//! The values are urban European averages (close to OSRM's car profile); they only matter
//! where the map is silent.

use crate::osm::Way;
use serde::{Deserialize, Serialize};

/// The drivable `highway` classes, most important first.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HighwayClass {
    /// `highway=motorway`
    Motorway,
    /// `highway=trunk`
    Trunk,
    /// `highway=primary`
    Primary,
    /// `highway=secondary`
    Secondary,
    /// `highway=tertiary`
    Tertiary,
    /// `highway=unclassified`
    Unclassified,
    /// `highway=residential`
    Residential,
    /// `highway=living_street`
    LivingStreet,
    /// `highway=motorway_link`
    MotorwayLink,
    /// `highway=trunk_link`
    TrunkLink,
    /// `highway=primary_link`
    PrimaryLink,
    /// `highway=secondary_link`
    SecondaryLink,
    /// `highway=tertiary_link`
    TertiaryLink,
    /// `highway=service` (only with `--include-service`)
    Service,
}

impl HighwayClass {
    /// Every class, in display order.
    pub const ALL: [HighwayClass; 14] = [
        HighwayClass::Motorway,
        HighwayClass::Trunk,
        HighwayClass::Primary,
        HighwayClass::Secondary,
        HighwayClass::Tertiary,
        HighwayClass::Unclassified,
        HighwayClass::Residential,
        HighwayClass::LivingStreet,
        HighwayClass::MotorwayLink,
        HighwayClass::TrunkLink,
        HighwayClass::PrimaryLink,
        HighwayClass::SecondaryLink,
        HighwayClass::TertiaryLink,
        HighwayClass::Service,
    ];

    /// Parses an OSM `highway` value.
    pub fn from_tag(v: &str) -> Option<Self> {
        Self::ALL.iter().copied().find(|c| c.as_str() == v)
    }

    /// The OSM tag value.
    pub fn as_str(self) -> &'static str {
        match self {
            HighwayClass::Motorway => "motorway",
            HighwayClass::Trunk => "trunk",
            HighwayClass::Primary => "primary",
            HighwayClass::Secondary => "secondary",
            HighwayClass::Tertiary => "tertiary",
            HighwayClass::Unclassified => "unclassified",
            HighwayClass::Residential => "residential",
            HighwayClass::LivingStreet => "living_street",
            HighwayClass::MotorwayLink => "motorway_link",
            HighwayClass::TrunkLink => "trunk_link",
            HighwayClass::PrimaryLink => "primary_link",
            HighwayClass::SecondaryLink => "secondary_link",
            HighwayClass::TertiaryLink => "tertiary_link",
            HighwayClass::Service => "service",
        }
    }

    /// Default free-flow speed in km/h (the table in the module docs).
    pub fn default_speed_kmh(self) -> f64 {
        match self {
            HighwayClass::Motorway => 110.0,
            HighwayClass::Trunk => 90.0,
            HighwayClass::Primary => 65.0,
            HighwayClass::Secondary => 55.0,
            HighwayClass::Tertiary => 45.0,
            HighwayClass::Unclassified => 40.0,
            HighwayClass::Residential => 30.0,
            HighwayClass::LivingStreet => 10.0,
            HighwayClass::MotorwayLink => 60.0,
            HighwayClass::TrunkLink => 50.0,
            HighwayClass::PrimaryLink => 45.0,
            HighwayClass::SecondaryLink => 40.0,
            HighwayClass::TertiaryLink => 35.0,
            HighwayClass::Service => 20.0,
        }
    }
}

/// Which directions of a way may be driven.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Directions {
    /// Along the node order.
    pub forward: bool,
    /// Against the node order.
    pub backward: bool,
}

/// Options of the road model.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RoadOptions {
    /// Also drive `highway=service` ways (parking aisles, driveways): off by default.
    pub include_service: bool,
    /// Also cut drivable ways where any other `highway` way (footway, path, ...) meets them.
    ///
    /// Off by default: a footway crossing is not a junction for a car. On, the segmentation is
    /// the one OSMnx produces when it simplifies the full highway graph before filtering it,
    /// which is how the reference counts in `networks/README.md` were made.
    pub split_at_all_highways: bool,
}

/// What the road model makes of one way: `None` if a car may not drive it at all.
#[derive(Debug, Clone, PartialEq)]
pub struct RoadInfo {
    /// Highway class.
    pub class: HighwayClass,
    /// Allowed directions.
    pub directions: Directions,
    /// Free-flow speed along the way, m/s.
    pub speed_forward: f64,
    /// Free-flow speed against the way, m/s.
    pub speed_backward: f64,
    /// Lanes along the way.
    pub lanes_forward: u8,
    /// Lanes against the way.
    pub lanes_backward: u8,
}

/// Whether an access value shuts out ordinary cars.
fn denies(v: &str) -> bool {
    matches!(v.trim(), "no" | "private")
}

/// Classifies a way; `None` if it is not drivable by car.
pub fn classify(way: &Way, opts: RoadOptions) -> Option<RoadInfo> {
    let class = HighwayClass::from_tag(way.tag("highway")?)?;
    if class == HighwayClass::Service && !opts.include_service {
        return None;
    }
    if way.tag("area") == Some("yes") {
        return None;
    }
    // The most specific access key present decides (motorcar > motor_vehicle > vehicle > access),
    // so `access=no` + `motor_vehicle=yes` stays drivable.
    let access = ["motorcar", "motor_vehicle", "vehicle", "access"]
        .iter()
        .find_map(|k| way.tag(k));
    if access.is_some_and(denies) {
        return None;
    }
    let directions = directions(way, class)?;
    let base = parse_maxspeed(way.tag("maxspeed"))
        .or_else(|| parse_maxspeed(way.tag("maxspeed:type")))
        .or_else(|| parse_maxspeed(way.tag("source:maxspeed")))
        .or_else(|| parse_maxspeed(way.tag("zone:maxspeed")))
        .map(|s| s.resolve(class))
        .unwrap_or_else(|| class.default_speed_kmh());
    let dir_speed = |key: &str| {
        parse_maxspeed(way.tag(key))
            .map(|s| s.resolve(class))
            .unwrap_or(base)
            / 3.6
    };
    let (lanes_forward, lanes_backward) = lanes(way, directions);
    Some(RoadInfo {
        class,
        directions,
        speed_forward: dir_speed("maxspeed:forward"),
        speed_backward: dir_speed("maxspeed:backward"),
        lanes_forward,
        lanes_backward,
    })
}

/// One-way rules: explicit `oneway`, else implied by roundabouts and motorways.
fn directions(way: &Way, class: HighwayClass) -> Option<Directions> {
    let both = Directions {
        forward: true,
        backward: true,
    };
    let fwd = Directions {
        forward: true,
        backward: false,
    };
    match way.tag("oneway").map(str::trim) {
        Some("yes" | "true" | "1") => Some(fwd),
        Some("-1" | "reverse") => Some(Directions {
            forward: false,
            backward: true,
        }),
        Some("no" | "false" | "0") => Some(both),
        // Direction changes with the time of day: a router cannot rely on either.
        Some("reversible" | "alternating") => None,
        _ => {
            let roundabout = matches!(way.tag("junction"), Some("roundabout" | "circular"));
            let motorway = matches!(class, HighwayClass::Motorway | HighwayClass::MotorwayLink);
            Some(if roundabout || motorway { fwd } else { both })
        }
    }
}

/// Lanes per direction: `lanes:forward`/`lanes:backward` if given, else `lanes` split over the
/// open directions (rounded down, at least one).
fn lanes(way: &Way, d: Directions) -> (u8, u8) {
    let num = |k: &str| {
        way.tag(k)
            .and_then(|v| v.split(';').next())
            .and_then(|v| v.trim().parse::<f64>().ok())
            .filter(|n| n.is_finite() && *n >= 1.0)
            .map(|n| n.min(16.0) as u8)
    };
    let total = num("lanes");
    let open = u8::from(d.forward) + u8::from(d.backward);
    let share = total.map(|t| (t / open.max(1)).max(1));
    let fwd = num("lanes:forward").or(share).unwrap_or(1);
    let bwd = num("lanes:backward").or(share).unwrap_or(1);
    (
        if d.forward { fwd } else { 0 },
        if d.backward { bwd } else { 0 },
    )
}

/// A parsed `maxspeed` value before the class is known.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum MaxSpeed {
    /// A number in km/h.
    Kmh(f64),
    /// `none`: no limit; we use the class default, at least 130 km/h for motorways.
    Unlimited,
    /// `walk`: walking pace.
    Walk,
}

impl MaxSpeed {
    /// The speed in km/h for a way of this class.
    pub fn resolve(self, class: HighwayClass) -> f64 {
        match self {
            MaxSpeed::Kmh(v) => v,
            MaxSpeed::Unlimited => class.default_speed_kmh().max(
                if matches!(class, HighwayClass::Motorway | HighwayClass::Trunk) {
                    130.0
                } else {
                    0.0
                },
            ),
            MaxSpeed::Walk => 7.0,
        }
    }
}

const MPH: f64 = 1.609_344;
const KNOT: f64 = 1.852;

/// The implicit national codes (`DE:urban`, `GB:nsl_single`, ...) in km/h.
fn implicit_code(code: &str) -> Option<MaxSpeed> {
    let (country, kind) = code.split_once(':')?;
    let kind = kind.trim().to_ascii_lowercase();
    let country = country.trim().to_ascii_uppercase();
    if let Some(z) = kind
        .strip_prefix("zone")
        .map(|z| z.trim_start_matches(':'))
        .filter(|z| !z.is_empty())
    {
        // DE:zone30, DE:zone:30. Only a positive, finite number is a speed: the fuzzer's
        // `FR:zone-0` (and `zone0`, `zonenan`, `zoneinf`) would give a segment that takes
        // for ever to drive.
        if let Ok(v) = z.parse::<f64>() {
            return (v.is_finite() && v > 0.0).then_some(MaxSpeed::Kmh(v));
        }
    }
    let kmh = match (country.as_str(), kind.as_str()) {
        ("GB" | "UK", "nsl_single") => 60.0 * MPH,
        ("GB" | "UK", "nsl_dual") => 70.0 * MPH,
        ("GB" | "UK", "motorway") => 70.0 * MPH,
        ("GB" | "UK", "nsl_restricted" | "urban") => 30.0 * MPH,
        ("US", "urban") => 25.0 * MPH,
        ("US", "rural") => 55.0 * MPH,
        ("RU", "urban") => 60.0,
        ("RU", "rural") => 90.0,
        ("RU", "motorway") => 110.0,
        ("RU", "living_street") => 20.0,
        ("FR", "rural") => 80.0,
        ("FR", "motorway") => 130.0,
        ("FR", "zone30") => 30.0,
        ("DE", "rural") => 100.0,
        ("DE", "motorway") => return Some(MaxSpeed::Unlimited),
        ("AT", "rural") => 100.0,
        ("AT", "motorway") => 130.0,
        ("IT", "rural") => 90.0,
        ("IT", "motorway") => 130.0,
        ("CH", "rural") => 80.0,
        ("CH", "motorway") => 120.0,
        ("NL", "rural") => 80.0,
        ("NL", "motorway") => 130.0,
        ("FI", "urban") => 50.0,
        ("FI", "rural") => 80.0,
        ("FI", "motorway") => 120.0,
        ("SG", "urban" | "rural") => 50.0,
        (_, "living_street") => 7.0,
        (_, "urban") => 50.0,
        (_, "rural") => 90.0,
        (_, "motorway") => 120.0,
        (_, "walk") => return Some(MaxSpeed::Walk),
        _ => return None,
    };
    Some(MaxSpeed::Kmh(kmh))
}

/// Parses one `maxspeed` value: numbers with units (km/h, mph, knots), `none`, `walk`, implicit
/// codes, and several values separated by `;` (the lowest wins: the safe reading).
pub fn parse_maxspeed(value: Option<&str>) -> Option<MaxSpeed> {
    let value = value?;
    let mut best: Option<MaxSpeed> = None;
    for part in value.split(';') {
        let Some(s) = parse_one(part.trim()) else {
            continue;
        };
        best = Some(match (best, s) {
            (None, s) => s,
            (Some(MaxSpeed::Kmh(a)), MaxSpeed::Kmh(b)) => MaxSpeed::Kmh(a.min(b)),
            (Some(MaxSpeed::Walk), _) | (_, MaxSpeed::Walk) => MaxSpeed::Walk,
            (Some(MaxSpeed::Unlimited), s) => s,
            (Some(k), MaxSpeed::Unlimited) => k,
        });
    }
    best
}

fn parse_one(s: &str) -> Option<MaxSpeed> {
    let lower = s.to_ascii_lowercase();
    match lower.as_str() {
        "" => return None,
        "none" | "unlimited" => return Some(MaxSpeed::Unlimited),
        "walk" => return Some(MaxSpeed::Walk),
        // "signals", "variable", "implicit": no number to read, fall back to the class default.
        "signals" | "variable" | "implicit" => return None,
        _ => {}
    }
    if lower.contains(':') {
        return implicit_code(s);
    }
    let split = lower
        .find(|c: char| !(c.is_ascii_digit() || c == '.' || c == ','))
        .unwrap_or(lower.len());
    let (num, unit) = lower.split_at(split);
    let v: f64 = num.replace(',', ".").parse().ok()?;
    if !(v.is_finite() && v > 0.0) {
        return None;
    }
    let factor = match unit.trim() {
        "" | "km/h" | "kmh" | "kph" | "km/hr" => 1.0,
        "mph" => MPH,
        "knots" | "knot" | "kn" => KNOT,
        _ => return None,
    };
    Some(MaxSpeed::Kmh(v * factor))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn kmh(v: &str) -> Option<f64> {
        parse_maxspeed(Some(v)).map(|s| s.resolve(HighwayClass::Residential))
    }

    #[test]
    fn maxspeed_forms() {
        assert_eq!(kmh("50"), Some(50.0));
        assert_eq!(kmh("50 km/h"), Some(50.0));
        assert!((kmh("30 mph").unwrap() - 48.28).abs() < 0.01);
        assert!((kmh("10 knots").unwrap() - 18.52).abs() < 0.01);
        assert_eq!(kmh("walk"), Some(7.0));
        assert_eq!(kmh("50;30"), Some(30.0));
        assert_eq!(kmh("DE:urban"), Some(50.0));
        assert_eq!(kmh("DE:zone30"), Some(30.0));
        assert_eq!(kmh("DE:zone:30"), Some(30.0));
        assert_eq!(kmh("FR:rural"), Some(80.0));
        assert_eq!(kmh("RU:urban"), Some(60.0));
        assert!((kmh("GB:nsl_single").unwrap() - 96.56).abs() < 0.01);
        assert_eq!(kmh("signals"), None);
        assert_eq!(kmh("fast"), None);
        assert_eq!(kmh("-5"), None);
        // Found by the maxspeed fuzz target: a zone with no positive speed is no speed.
        for bad in [
            "FR:zone-0",
            "DE:zone0",
            "DE:zonenan",
            "DE:zone:inf",
            "DE:zone-30",
        ] {
            assert_eq!(kmh(bad), None, "{bad}");
        }
        assert_eq!(
            parse_maxspeed(Some("none")).map(|s| s.resolve(HighwayClass::Motorway)),
            Some(130.0)
        );
    }
}
