//! Streaming OSM XML reader (quick-xml): one pass, no DOM, bounded memory per element.

use super::{keep_relation_tag, keep_way_tag, Coord, Member, MemberKind, OsmData, Partial};
use crate::error::{Error, Result};
use quick_xml::events::{BytesStart, Event};
use quick_xml::Reader;
use std::path::Path;

/// The element whose children (`tag`, `nd`, `member`) are being read.
enum Open {
    Nothing,
    Node {
        id: i64,
        coord: Coord,
        signal: bool,
        skip: bool,
    },
    Way {
        id: i64,
        refs: Vec<i64>,
        tags: Vec<(String, String)>,
        skip: bool,
    },
    Relation {
        id: i64,
        members: Vec<Member>,
        tags: Vec<(String, String)>,
        skip: bool,
    },
}

/// 1-based line and column of a byte offset.
fn line_col(bytes: &[u8], offset: u64) -> (usize, usize) {
    let end = (offset as usize).min(bytes.len());
    let before = &bytes[..end];
    let line = before.iter().filter(|&&b| b == b'\n').count() + 1;
    let col = end
        - before
            .iter()
            .rposition(|&b| b == b'\n')
            .map_or(0, |p| p + 1)
        + 1;
    (line, col)
}

/// Reads a whole OSM XML document in one streaming pass.
pub(super) fn read(path: &Path, bytes: &[u8]) -> Result<OsmData> {
    let mut doc = Document::new(path, bytes);
    let mut reader = Reader::from_reader(bytes);
    let mut buf = Vec::with_capacity(1024);
    loop {
        let pos = reader.buffer_position();
        let event = reader
            .read_event_into(&mut buf)
            .map_err(|e| doc.err_at(reader.error_position(), e.to_string()))?;
        match event {
            Event::Start(e) => doc.start(&e, pos, false)?,
            Event::Empty(e) => doc.start(&e, pos, true)?,
            Event::End(e) => doc.end(e.name().as_ref()),
            Event::Eof => break,
            _ => {}
        }
        buf.clear();
    }
    doc.into_data()
}

/// Whether an element is one of the three OSM objects (its children belong to it).
fn is_object(name: &str) -> bool {
    matches!(name, "node" | "way" | "relation")
}

/// The reader's state between events: what has been kept so far, the object whose children are
/// being read, and how many elements are open (so that a truncated file is noticed).
struct Document<'a> {
    path: &'a Path,
    bytes: &'a [u8],
    part: Partial,
    open: Open,
    depth: usize,
    seen_root: bool,
}

impl<'a> Document<'a> {
    /// Before the first event: nothing kept, nothing open, no root seen.
    fn new(path: &'a Path, bytes: &'a [u8]) -> Self {
        Document {
            path,
            bytes,
            part: Partial::default(),
            open: Open::Nothing,
            depth: 0,
            seen_root: false,
        }
    }

    /// An XML error at a byte offset, located by line and column for the message.
    fn err_at(&self, offset: u64, message: String) -> Error {
        let (line, column) = line_col(self.bytes, offset);
        Error::Xml {
            path: self.path.to_path_buf(),
            line,
            column,
            offset,
            message,
        }
    }

    /// A start (or empty) tag at byte `pos`: the root is checked, anything else is read as an
    /// object or as a child of the open one; an empty object is complete at once.
    fn start(&mut self, e: &BytesStart<'_>, pos: u64, is_empty: bool) -> Result<()> {
        if !is_empty {
            self.depth += 1;
        }
        let name = e.name();
        if !self.seen_root {
            if name.as_ref() != "osm" {
                return Err(Error::NotOsm {
                    path: self.path.to_path_buf(),
                    reason: format!("the root element is <{}>, not <osm>", name.as_ref()),
                });
            }
            self.seen_root = true;
            return Ok(());
        }
        let attrs = Attrs::parse(e).map_err(|m| self.err_at(pos, m))?;
        self.element(name.as_ref(), &attrs)
            .map_err(|m| self.err_at(pos, m))?;
        if is_empty && is_object(name.as_ref()) {
            self.close_object();
        }
        Ok(())
    }

    /// An end tag: one element fewer open, and an object is complete.
    fn end(&mut self, name: &str) {
        self.depth = self.depth.saturating_sub(1);
        if is_object(name) {
            self.close_object();
        }
    }

    /// Hands the open object (if any) to the data read so far.
    fn close_object(&mut self) {
        finish(
            &mut self.part,
            std::mem::replace(&mut self.open, Open::Nothing),
        );
    }

    /// One element below the root: an object opens, a child adds to the open object, anything
    /// else is ignored. Errors are the message without its position.
    fn element(&mut self, name: &str, attrs: &Attrs) -> std::result::Result<(), String> {
        match name {
            "node" => self.open = open_node(attrs)?,
            "way" => self.open = open_way(attrs)?,
            "relation" => self.open = open_relation(attrs)?,
            "tag" => add_tag(&mut self.open, attrs)?,
            "nd" => add_node_ref(&mut self.open, attrs)?,
            "member" => add_member(&mut self.open, attrs)?,
            _ => {}
        }
        Ok(())
    }

    /// The end of the document: it must have had an `<osm>` root and closed every element.
    fn into_data(self) -> Result<OsmData> {
        if !self.seen_root {
            return Err(Error::NotOsm {
                path: self.path.to_path_buf(),
                reason: "the XML holds no <osm> element".into(),
            });
        }
        if self.depth > 0 {
            return Err(self.err_at(
                self.bytes.len() as u64,
                format!(
                    "unexpected end of file with {} element(s) still open (truncated?)",
                    self.depth
                ),
            ));
        }
        Ok(Partial::merge(vec![self.part]))
    }
}

/// `<node id lat lon>`: a node is open until its end tag (its tags may mark a signal).
fn open_node(attrs: &Attrs) -> std::result::Result<Open, String> {
    let id = attrs.int("id").map_err(|m| format!("<node>: {m}"))?;
    let lat = attrs
        .degrees("lat")
        .map_err(|m| format!("node {id}: {m}"))?;
    let lon = attrs
        .degrees("lon")
        .map_err(|m| format!("node {id}: {m}"))?;
    Ok(Open::Node {
        id,
        coord: Coord { lat, lon },
        signal: false,
        skip: attrs.deleted(),
    })
}

/// `<way id>`: its `nd` and `tag` children follow.
fn open_way(attrs: &Attrs) -> std::result::Result<Open, String> {
    let id = attrs.int("id").map_err(|m| format!("<way>: {m}"))?;
    Ok(Open::Way {
        id,
        refs: Vec::new(),
        tags: Vec::new(),
        skip: attrs.deleted(),
    })
}

/// `<relation id>`: its `member` and `tag` children follow.
fn open_relation(attrs: &Attrs) -> std::result::Result<Open, String> {
    let id = attrs.int("id").map_err(|m| format!("<relation>: {m}"))?;
    Ok(Open::Relation {
        id,
        members: Vec::new(),
        tags: Vec::new(),
        skip: attrs.deleted(),
    })
}

/// `<tag k v>`: on a node only the traffic-signal mark is kept, on ways and relations only the
/// keys the road and turn-restriction models read.
fn add_tag(open: &mut Open, attrs: &Attrs) -> std::result::Result<(), String> {
    let k = attrs.text("k").map_err(|m| format!("<tag>: {m}"))?;
    let v = attrs.text("v").map_err(|m| format!("<tag>: {m}"))?;
    match open {
        Open::Node { signal, .. } => {
            *signal |= k == "highway" && v == "traffic_signals";
        }
        Open::Way { tags, .. } if keep_way_tag(&k) => tags.push((k, v)),
        Open::Relation { tags, .. } if keep_relation_tag(&k) => tags.push((k, v)),
        _ => {}
    }
    Ok(())
}

/// `<nd ref>` of a way (ignored elsewhere).
fn add_node_ref(open: &mut Open, attrs: &Attrs) -> std::result::Result<(), String> {
    if let Open::Way { refs, id, .. } = open {
        let r = attrs
            .int("ref")
            .map_err(|m| format!("way {id}, <nd>: {m}"))?;
        refs.push(r);
    }
    Ok(())
}

/// `<member type ref role>` of a relation (ignored elsewhere).
fn add_member(open: &mut Open, attrs: &Attrs) -> std::result::Result<(), String> {
    if let Open::Relation { members, id, .. } = open {
        let at = |m: String| format!("relation {id}, <member>: {m}");
        let kind = match attrs.text("type").map_err(at)?.as_str() {
            "node" => MemberKind::Node,
            "way" => MemberKind::Way,
            "relation" => MemberKind::Relation,
            other => return Err(at(format!("unknown member type {other:?}"))),
        };
        members.push(Member {
            kind,
            id: attrs.int("ref").map_err(at)?,
            role: attrs.text("role").unwrap_or_default(),
        });
    }
    Ok(())
}

/// Adds a complete object to the data unless it is marked deleted.
fn finish(part: &mut Partial, open: Open) {
    match open {
        Open::Nothing => {}
        Open::Node {
            id,
            coord,
            signal,
            skip,
        } => {
            if !skip {
                part.push_node(id, coord, signal);
            }
        }
        Open::Way {
            id,
            refs,
            tags,
            skip,
        } => {
            if !skip {
                part.push_way(id, refs, tags);
            }
        }
        Open::Relation {
            id,
            members,
            tags,
            skip,
        } => {
            if !skip {
                part.push_relation(id, members, tags);
            }
        }
    }
}

/// The attributes of one element, decoded once.
struct Attrs(Vec<(String, String)>);

impl Attrs {
    fn parse(e: &BytesStart<'_>) -> std::result::Result<Self, String> {
        let mut out = Vec::new();
        for a in e.attributes() {
            let a = a.map_err(|e| format!("bad attribute: {e}"))?;
            let raw: &str = &a.value;
            let value = quick_xml::escape::unescape(raw)
                .map_err(|e| format!("bad escape in attribute value {raw:?}: {e}"))?;
            out.push((a.key.as_ref().to_string(), value.into_owned()));
        }
        Ok(Attrs(out))
    }

    fn get(&self, key: &str) -> Option<&str> {
        self.0
            .iter()
            .find(|(k, _)| k == key)
            .map(|(_, v)| v.as_str())
    }

    fn text(&self, key: &str) -> std::result::Result<String, String> {
        self.get(key)
            .map(str::to_string)
            .ok_or_else(|| format!("missing attribute {key:?}"))
    }

    fn int(&self, key: &str) -> std::result::Result<i64, String> {
        let v = self
            .get(key)
            .ok_or_else(|| format!("missing attribute {key:?}"))?;
        v.trim()
            .parse()
            .map_err(|_| format!("attribute {key}={v:?} is not an integer"))
    }

    /// A coordinate in 1e-7 degrees, the unit PBF stores, so both formats agree exactly.
    fn degrees(&self, key: &str) -> std::result::Result<i32, String> {
        let v = self
            .get(key)
            .ok_or_else(|| format!("missing attribute {key:?}"))?;
        let deg: f64 = v
            .trim()
            .parse()
            .map_err(|_| format!("attribute {key}={v:?} is not a number"))?;
        if !(-180.0..=180.0).contains(&deg) {
            return Err(format!("attribute {key}={v:?} is out of range"));
        }
        Ok((deg * 1e7).round() as i32)
    }

    /// JOSM marks deleted objects with `action="delete"`; history files use `visible="false"`.
    fn deleted(&self) -> bool {
        self.get("action") == Some("delete") || self.get("visible") == Some("false")
    }
}
