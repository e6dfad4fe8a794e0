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

pub(super) fn read(path: &Path, bytes: &[u8]) -> Result<OsmData> {
    let err_at = |offset: u64, message: String| {
        let (line, column) = line_col(bytes, offset);
        Error::Xml {
            path: path.to_path_buf(),
            line,
            column,
            offset,
            message,
        }
    };
    let mut reader = Reader::from_reader(bytes);
    let mut buf = Vec::with_capacity(1024);
    let mut part = Partial::default();
    let mut open = Open::Nothing;
    let mut depth = 0usize;
    let mut seen_root = false;
    loop {
        let pos = reader.buffer_position();
        let event = reader
            .read_event_into(&mut buf)
            .map_err(|e| err_at(reader.error_position(), e.to_string()))?;
        let (start, is_empty) = match &event {
            Event::Start(e) => (Some(e), false),
            Event::Empty(e) => (Some(e), true),
            Event::End(e) => {
                depth = depth.saturating_sub(1);
                if matches!(e.name().as_ref(), "node" | "way" | "relation") {
                    finish(&mut part, std::mem::replace(&mut open, Open::Nothing));
                }
                (None, false)
            }
            Event::Eof => break,
            _ => (None, false),
        };
        let Some(e) = start else {
            buf.clear();
            continue;
        };
        if !is_empty {
            depth += 1;
        }
        let name = e.name();
        if !seen_root {
            if name.as_ref() != "osm" {
                return Err(Error::NotOsm {
                    path: path.to_path_buf(),
                    reason: format!("the root element is <{}>, not <osm>", name.as_ref()),
                });
            }
            seen_root = true;
            buf.clear();
            continue;
        }
        let attrs = Attrs::parse(e).map_err(|m| err_at(pos, m))?;
        match name.as_ref() {
            "node" => {
                let id = attrs
                    .int("id")
                    .map_err(|m| err_at(pos, format!("<node>: {m}")))?;
                let lat = attrs
                    .degrees("lat")
                    .map_err(|m| err_at(pos, format!("node {id}: {m}")))?;
                let lon = attrs
                    .degrees("lon")
                    .map_err(|m| err_at(pos, format!("node {id}: {m}")))?;
                open = Open::Node {
                    id,
                    coord: Coord { lat, lon },
                    signal: false,
                    skip: attrs.deleted(),
                };
            }
            "way" => {
                let id = attrs
                    .int("id")
                    .map_err(|m| err_at(pos, format!("<way>: {m}")))?;
                open = Open::Way {
                    id,
                    refs: Vec::new(),
                    tags: Vec::new(),
                    skip: attrs.deleted(),
                };
            }
            "relation" => {
                let id = attrs
                    .int("id")
                    .map_err(|m| err_at(pos, format!("<relation>: {m}")))?;
                open = Open::Relation {
                    id,
                    members: Vec::new(),
                    tags: Vec::new(),
                    skip: attrs.deleted(),
                };
            }
            "tag" => {
                let k = attrs
                    .text("k")
                    .map_err(|m| err_at(pos, format!("<tag>: {m}")))?;
                let v = attrs
                    .text("v")
                    .map_err(|m| err_at(pos, format!("<tag>: {m}")))?;
                match &mut open {
                    Open::Node { signal, .. } => {
                        *signal |= k == "highway" && v == "traffic_signals";
                    }
                    Open::Way { tags, .. } if keep_way_tag(&k) => tags.push((k, v)),
                    Open::Relation { tags, .. } if keep_relation_tag(&k) => tags.push((k, v)),
                    _ => {}
                }
            }
            "nd" => {
                if let Open::Way { refs, id, .. } = &mut open {
                    let r = attrs
                        .int("ref")
                        .map_err(|m| err_at(pos, format!("way {id}, <nd>: {m}")))?;
                    refs.push(r);
                }
            }
            "member" => {
                if let Open::Relation { members, id, .. } = &mut open {
                    let at = |m: String| err_at(pos, format!("relation {id}, <member>: {m}"));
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
            }
            _ => {}
        }
        if is_empty && matches!(name.as_ref(), "node" | "way" | "relation") {
            finish(&mut part, std::mem::replace(&mut open, Open::Nothing));
        }
        buf.clear();
    }
    if !seen_root {
        return Err(Error::NotOsm {
            path: path.to_path_buf(),
            reason: "the XML holds no <osm> element".into(),
        });
    }
    if depth > 0 {
        return Err(err_at(
            bytes.len() as u64,
            format!("unexpected end of file with {depth} element(s) still open (truncated?)"),
        ));
    }
    Ok(Partial::merge(vec![part]))
}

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
