//! Streaming OSM XML reader (quick-xml): one pass, no DOM, bounded memory per element.

use super::{keep_relation_tag, keep_way_tag, Coord, Member, MemberKind, OsmData, Partial};
use marvin_base::error::{Error, Result};
use quick_xml::events::{BytesStart, Event};
use quick_xml::Reader;
use std::io::BufRead as _;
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

/// A reader that counts what the XML parser has consumed, so that an error deep in a stream
/// (a gzip inflating into gigabytes) is still located by line and column without the whole
/// document in memory, and that bounds memory and time: no more than `limit` bytes in all,
/// and no more than [`MAX_EVENT`] in one parser event (the parser buffers a whole tag or
/// text run, so a run of gigabytes without a `<` would otherwise be held whole).
pub(super) struct Counted<R> {
    inner: R,
    limit: u64,
    consumed: u64,
    /// Bytes consumed since the parser's last event.
    in_event: u64,
    /// Newlines before `consumed`.
    lines: u64,
    /// The last consumed bytes, to locate an error a little behind `consumed`.
    recent: std::collections::VecDeque<u8>,
}

/// How far behind the read position an error is located exactly.
const RECENT: usize = 1 << 16;

/// The largest tag or text run between two tags that an extract may hold: OSM elements are a
/// few hundred bytes.
const MAX_EVENT: u64 = 64 << 20;

impl<R: std::io::BufRead> Counted<R> {
    pub(super) fn new(inner: R, limit: u64) -> Self {
        Counted {
            inner,
            limit,
            consumed: 0,
            in_event: 0,
            lines: 0,
            recent: std::collections::VecDeque::with_capacity(RECENT),
        }
    }

    /// 1-based line and column of byte `offset`, exact within the last [`RECENT`] bytes read.
    fn line_col(&self, offset: u64) -> (usize, usize) {
        let start = self.consumed - self.recent.len() as u64;
        let at = offset.clamp(start, self.consumed);
        let behind = (self.consumed - at) as usize;
        let cut = self.recent.len() - behind;
        let after = self.recent.range(cut..).filter(|&&b| b == b'\n').count() as u64;
        let line = self.lines - after + 1;
        // A line that began before the bytes kept is counted from the oldest one.
        let col = match self.recent.range(..cut).rposition(|&b| b == b'\n') {
            Some(p) => cut - p,
            None => cut + 1,
        };
        (line as usize, col)
    }
}

impl<R: std::io::BufRead> std::io::Read for Counted<R> {
    fn read(&mut self, out: &mut [u8]) -> std::io::Result<usize> {
        let n = {
            let buf = self.fill_buf()?;
            let n = buf.len().min(out.len());
            out[..n].copy_from_slice(&buf[..n]);
            n
        };
        self.consume(n);
        Ok(n)
    }
}

impl<R: std::io::BufRead> std::io::BufRead for Counted<R> {
    fn fill_buf(&mut self) -> std::io::Result<&[u8]> {
        if self.in_event > MAX_EVENT {
            return Err(std::io::Error::other(format!(
                "more than {} MiB without a complete tag at line {}; not OSM XML",
                MAX_EVENT >> 20,
                self.lines + 1
            )));
        }
        if self.consumed >= self.limit {
            // Whether anything lies beyond the limit decides between a complete document and
            // one too large to read.
            if !self.inner.fill_buf()?.is_empty() {
                return Err(std::io::Error::other(format!(
                    "the XML is larger than {} GiB; marvin reads extracts up to that size",
                    self.limit >> 30
                )));
            }
        }
        self.inner.fill_buf()
    }

    fn consume(&mut self, amt: usize) {
        if let Ok(buf) = self.inner.fill_buf() {
            let taken = &buf[..amt.min(buf.len())];
            self.lines += taken.iter().filter(|&&b| b == b'\n').count() as u64;
            let keep = &taken[taken.len().saturating_sub(RECENT)..];
            let overflow = (self.recent.len() + keep.len()).saturating_sub(RECENT);
            self.recent.drain(..overflow);
            self.recent.extend(keep);
        }
        self.consumed += amt as u64;
        self.in_event += amt as u64;
        self.inner.consume(amt);
    }
}

/// Reads a whole OSM XML document in one streaming pass from `input`, never holding more than
/// one element of it in memory.
pub(super) fn read<R: std::io::BufRead>(path: &Path, input: Counted<R>) -> Result<OsmData> {
    let mut doc = Document::new(path);
    let mut reader = Reader::from_reader(input);
    let mut buf = Vec::with_capacity(1024);
    loop {
        let pos = reader.buffer_position();
        let event = match reader.read_event_into(&mut buf) {
            Ok(e) => e,
            // Reading failed, not parsing: a disk error, a damaged gzip stream, the size bound.
            Err(quick_xml::Error::Io(e)) => {
                return Err(Error::io(
                    path,
                    std::io::Error::new(e.kind(), e.to_string()),
                ))
            }
            Err(e) => {
                let at = reader.error_position();
                return Err(doc.err_at(reader.get_ref(), at, e.to_string()));
            }
        };
        let done = match event {
            Event::Start(e) => doc.start(&e, pos, false),
            Event::Empty(e) => doc.start(&e, pos, true),
            Event::End(e) => {
                doc.end(e.name().as_ref());
                Ok(())
            }
            Event::Eof => break,
            _ => Ok(()),
        };
        reader.get_mut().in_event = 0;
        done.map_err(|m| match m {
            Located::At(pos, message) => doc.err_at(reader.get_ref(), pos, message),
            Located::Whole(e) => e,
        })?;
        buf.clear();
    }
    let end = reader.get_ref().consumed;
    doc.into_data(reader.get_ref(), end)
}

/// An error of one element: at a byte offset (located by line when reported), or already whole.
enum Located {
    At(u64, String),
    Whole(Error),
}

/// Whether an element is one of the three OSM objects (its children belong to it).
fn is_object(name: &str) -> bool {
    matches!(name, "node" | "way" | "relation")
}

/// The reader's state between events: what has been kept so far, the object whose children are
/// being read, and how many elements are open (so that a truncated file is noticed).
struct Document<'a> {
    path: &'a Path,
    part: Partial,
    open: Open,
    depth: usize,
    seen_root: bool,
}

impl<'a> Document<'a> {
    /// Before the first event: nothing kept, nothing open, no root seen.
    fn new(path: &'a Path) -> Self {
        Document {
            path,
            part: Partial::default(),
            open: Open::Nothing,
            depth: 0,
            seen_root: false,
        }
    }

    /// An XML error at a byte offset, located by line and column for the message.
    fn err_at<R: std::io::BufRead>(
        &self,
        input: &Counted<R>,
        offset: u64,
        message: String,
    ) -> Error {
        let (line, column) = input.line_col(offset);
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
    fn start(
        &mut self,
        e: &BytesStart<'_>,
        pos: u64,
        is_empty: bool,
    ) -> std::result::Result<(), Located> {
        if !is_empty {
            self.depth += 1;
        }
        let name = e.name();
        if !self.seen_root {
            if name.as_ref() != "osm" {
                return Err(Located::Whole(Error::NotOsm {
                    path: self.path.to_path_buf(),
                    reason: format!("the root element is <{}>, not <osm>", name.as_ref()),
                }));
            }
            self.seen_root = true;
            return Ok(());
        }
        let attrs = Attrs::parse(e).map_err(|m| Located::At(pos, m))?;
        self.element(name.as_ref(), &attrs)
            .map_err(|m| Located::At(pos, m))?;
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
    fn into_data<R: std::io::BufRead>(self, input: &Counted<R>, end: u64) -> Result<OsmData> {
        if !self.seen_root {
            return Err(Error::NotOsm {
                path: self.path.to_path_buf(),
                reason: "the XML holds no <osm> element".into(),
            });
        }
        if self.depth > 0 {
            return Err(self.err_at(
                input,
                end,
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
