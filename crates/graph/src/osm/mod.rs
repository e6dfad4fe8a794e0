//! Reading OpenStreetMap extracts (PBF, OSM XML, gzip-compressed OSM XML) into one raw model.
//!
//! Both readers produce the same [`OsmData`] for the same objects: coordinates are kept as the
//! integer 1e-7 degree units both formats store, ways and relations are sorted by id, and only
//! the tags the road model reads are kept. That is what makes "the same data in two formats
//! gives the identical graph" hold bit for bit.

mod pbf;
mod xml;

use marvin_base::error::{Error, Result};
use std::collections::HashMap;
use std::io::Read;
use std::path::Path;

/// Tags kept on ways; everything else is dropped at parse time to save memory.
const WAY_KEYS: &[&str] = &[
    "highway",
    "oneway",
    "junction",
    "maxspeed",
    "maxspeed:forward",
    "maxspeed:backward",
    "maxspeed:type",
    "source:maxspeed",
    "zone:maxspeed",
    "lanes",
    "lanes:forward",
    "lanes:backward",
    "access",
    "vehicle",
    "motor_vehicle",
    "motorcar",
    "area",
    "name",
    "ref",
    "service",
];

/// Whether a way tag is one the road model reads.
pub(crate) fn keep_way_tag(key: &str) -> bool {
    WAY_KEYS.contains(&key)
}

/// Whether a relation tag is one the turn-restriction model reads.
pub(crate) fn keep_relation_tag(key: &str) -> bool {
    matches!(key, "type" | "except") || key == "restriction" || key.starts_with("restriction:")
}

/// The container format of an extract, detected from its first bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Format {
    /// OSM PBF (protocol buffers).
    Pbf,
    /// Plain OSM XML.
    Xml,
    /// Gzip-compressed OSM XML.
    XmlGz,
}

/// A node position in 1e-7 degrees, the fixed-point unit of both PBF and OSM XML.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Coord {
    /// Latitude in 1e-7 degrees.
    pub lat: i32,
    /// Longitude in 1e-7 degrees.
    pub lon: i32,
}

impl Coord {
    /// Latitude in degrees.
    pub fn lat_deg(self) -> f64 {
        f64::from(self.lat) * 1e-7
    }
    /// Longitude in degrees.
    pub fn lon_deg(self) -> f64 {
        f64::from(self.lon) * 1e-7
    }
}

/// An OSM way carrying a `highway` tag (the only ways the road model can use).
#[derive(Debug, Clone, PartialEq)]
pub struct Way {
    /// OSM id.
    pub id: i64,
    /// Node references in order.
    pub refs: Vec<i64>,
    /// The kept tags, sorted by key.
    pub tags: Vec<(String, String)>,
}

impl Way {
    /// Value of a tag, if present.
    pub fn tag(&self, key: &str) -> Option<&str> {
        self.tags
            .iter()
            .find(|(k, _)| k == key)
            .map(|(_, v)| v.as_str())
    }
}

/// Kind of a relation member.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MemberKind {
    /// A node member.
    Node,
    /// A way member.
    Way,
    /// A relation member.
    Relation,
}

/// One member of a relation.
#[derive(Debug, Clone, PartialEq)]
pub struct Member {
    /// Kind of the referenced object.
    pub kind: MemberKind,
    /// Id of the referenced object.
    pub id: i64,
    /// Role string (`from`, `via`, `to`, ...).
    pub role: String,
}

/// A relation that may be a turn restriction.
#[derive(Debug, Clone, PartialEq)]
pub struct Relation {
    /// OSM id.
    pub id: i64,
    /// Members in order.
    pub members: Vec<Member>,
    /// The kept tags, sorted by key.
    pub tags: Vec<(String, String)>,
}

impl Relation {
    /// Value of a tag, if present.
    pub fn tag(&self, key: &str) -> Option<&str> {
        self.tags
            .iter()
            .find(|(k, _)| k == key)
            .map(|(_, v)| v.as_str())
    }
}

/// Everything the road model needs from an extract.
#[derive(Debug, Default)]
pub struct OsmData {
    /// Position of every node in the file.
    pub nodes: HashMap<i64, Coord>,
    /// Nodes tagged `highway=traffic_signals`, sorted.
    pub signals: Vec<i64>,
    /// Ways with a `highway` tag, sorted by id.
    pub ways: Vec<Way>,
    /// Relations with `type=restriction`, sorted by id.
    pub restrictions: Vec<Relation>,
    /// Number of ways of any kind in the file.
    pub way_count: usize,
    /// Number of relations of any kind in the file.
    pub relation_count: usize,
}

/// Records kept by one parser chunk; merged into [`OsmData`] at the end.
#[derive(Default)]
pub(crate) struct Partial {
    pub nodes: Vec<(i64, Coord)>,
    pub signals: Vec<i64>,
    pub ways: Vec<Way>,
    pub restrictions: Vec<Relation>,
    pub way_count: usize,
    pub relation_count: usize,
}

impl Partial {
    fn merge(parts: Vec<Partial>) -> OsmData {
        let n: usize = parts.iter().map(|p| p.nodes.len()).sum();
        let mut data = OsmData {
            nodes: HashMap::with_capacity(n),
            ..OsmData::default()
        };
        for p in parts {
            data.nodes.extend(p.nodes);
            data.signals.extend(p.signals);
            data.ways.extend(p.ways);
            data.restrictions.extend(p.restrictions);
            data.way_count += p.way_count;
            data.relation_count += p.relation_count;
        }
        data.signals.sort_unstable();
        data.signals.dedup();
        data.ways.sort_by_key(|w| w.id);
        data.ways.dedup_by_key(|w| w.id);
        data.restrictions.sort_by_key(|r| r.id);
        data.restrictions.dedup_by_key(|r| r.id);
        data
    }

    /// Records a node position (and whether it carries traffic signals).
    pub(crate) fn push_node(&mut self, id: i64, coord: Coord, signal: bool) {
        self.nodes.push((id, coord));
        if signal {
            self.signals.push(id);
        }
    }

    /// Keeps a way if it has a highway tag; always counts it.
    pub(crate) fn push_way(&mut self, id: i64, refs: Vec<i64>, mut tags: Vec<(String, String)>) {
        self.way_count += 1;
        if tags.iter().any(|(k, _)| k == "highway") {
            tags.sort();
            self.ways.push(Way { id, refs, tags });
        }
    }

    /// Keeps a relation if it is a turn restriction; always counts it.
    pub(crate) fn push_relation(
        &mut self,
        id: i64,
        members: Vec<Member>,
        mut tags: Vec<(String, String)>,
    ) {
        self.relation_count += 1;
        if tags.iter().any(|(k, v)| k == "type" && v == "restriction") {
            tags.sort();
            self.restrictions.push(Relation { id, members, tags });
        }
    }
}

/// Detects the format of a file from its leading bytes.
pub fn detect_format(path: &Path, head: &[u8]) -> Result<Format> {
    if head.is_empty() {
        return Err(Error::Empty {
            path: path.to_path_buf(),
        });
    }
    if head.starts_with(&[0x1f, 0x8b]) {
        return Ok(Format::XmlGz);
    }
    let trimmed = head
        .strip_prefix(&[0xef, 0xbb, 0xbf][..])
        .unwrap_or(head)
        .iter()
        .position(|b| !b.is_ascii_whitespace())
        .map(|i| &head[i..])
        .unwrap_or(&[]);
    if trimmed.first() == Some(&b'<') {
        return Ok(Format::Xml);
    }
    // A PBF file opens with a 4-byte big-endian header length and a BlobHeader whose first
    // field is the string "OSMHeader".
    if head.len() >= 8
        && head[..64.min(head.len())]
            .windows(9)
            .any(|w| w == b"OSMHeader")
    {
        return Ok(Format::Pbf);
    }
    Err(Error::NotOsm {
        path: path.to_path_buf(),
        reason: "neither XML, gzip nor PBF (no OSMHeader block at the start)".into(),
    })
}

/// The most bytes an XML extract may hold once inflated: far above any city's extract, and a
/// bound on how long a gzip bomb keeps the parser busy.
pub const MAX_XML_BYTES: u64 = 16 << 30;

/// Reads an extract in any supported format. XML, plain or gzip, is streamed from the file
/// (one element in memory at a time); PBF is read whole, as its decoder needs.
pub fn read(path: &Path) -> Result<(OsmData, Format)> {
    let mut file = std::io::BufReader::new(marvin_base::fsutil::open_input(path)?);
    let head = std::io::BufRead::fill_buf(&mut file).map_err(|e| Error::io(path, e))?;
    let format = detect_format(path, &head[..head.len().min(64)])?;
    let data = match format {
        Format::Pbf => {
            let mut bytes = Vec::new();
            file.read_to_end(&mut bytes)
                .map_err(|e| Error::io(path, e))?;
            pbf::read(path, &bytes)?
        }
        Format::Xml => xml::read(path, xml::Counted::new(file, MAX_XML_BYTES))?,
        Format::XmlGz => read_gz(path, file)?,
    };
    Ok((data, format))
}

/// Parses an extract already in memory; `path` only names it in errors.
pub fn read_bytes(path: &Path, bytes: &[u8]) -> Result<(OsmData, Format)> {
    let format = detect_format(path, &bytes[..bytes.len().min(64)])?;
    let data = match format {
        Format::Pbf => pbf::read(path, bytes)?,
        Format::Xml => xml::read(path, xml::Counted::new(bytes, MAX_XML_BYTES))?,
        Format::XmlGz => read_gz(path, bytes)?,
    };
    Ok((data, format))
}

/// Streams gzip-compressed XML through the parser, inflating as it goes and never past
/// [`MAX_XML_BYTES`]; a damaged stream is reported as such, not as an XML error.
fn read_gz(path: &Path, input: impl std::io::BufRead) -> Result<OsmData> {
    let inflated = std::io::BufReader::new(flate2::bufread::MultiGzDecoder::new(input));
    xml::read(path, xml::Counted::new(inflated, MAX_XML_BYTES)).map_err(|e| match e {
        // The size bound is the one error of kind `Other` ([`xml::Counted`]).
        Error::Io { source, .. } if source.kind() != std::io::ErrorKind::Other => Error::NotOsm {
            path: path.to_path_buf(),
            reason: format!("gzip stream is damaged: {source}"),
        },
        e => e,
    })
}
