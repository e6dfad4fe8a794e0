//! OSM PBF reader: blobs are split off sequentially, then decoded and scanned in parallel.
//!
//! This is what `osmpbf::ElementReader::par_map_reduce` does internally; we drive the
//! `BlobReader` ourselves so that a corrupt block is reported with its index and byte offset.

use super::{keep_relation_tag, keep_way_tag, Coord, Member, MemberKind, OsmData, Partial};
use crate::error::{Error, Result};
use osmpbf::{BlobDecode, BlobReader, Element, RelMemberType};
use rayon::prelude::*;
use std::io::Cursor;
use std::path::Path;

pub(super) fn read(path: &Path, bytes: &[u8]) -> Result<OsmData> {
    let pbf_err = |block: usize, offset: u64, message: String| Error::Pbf {
        path: path.to_path_buf(),
        block,
        offset,
        message,
    };
    let reader = BlobReader::new_seekable(Cursor::new(bytes))
        .map_err(|e| pbf_err(0, 0, e.to_string()))?;
    let mut blobs = Vec::new();
    let mut next_offset = 0u64;
    for (i, blob) in reader.enumerate() {
        let blob = blob.map_err(|e| pbf_err(i, next_offset, e.to_string()))?;
        let offset = blob.offset().map_or(next_offset, |o| o.0);
        next_offset = offset;
        blobs.push((i, offset, blob));
    }
    if blobs.is_empty() {
        return Err(pbf_err(0, 0, "no blocks in the file".into()));
    }
    let parts = blobs
        .par_iter()
        .map(|(i, offset, blob)| {
            let decoded = blob
                .decode()
                .map_err(|e| pbf_err(*i, *offset, e.to_string()))?;
            match decoded {
                BlobDecode::OsmData(block) => scan_block(&block)
                    .map_err(|e| pbf_err(*i, *offset, format!("bad string table entry: {e}"))),
                BlobDecode::OsmHeader(_) | BlobDecode::Unknown(_) => Ok(Partial::default()),
            }
        })
        .collect::<Result<Vec<_>>>()?;
    Ok(Partial::merge(parts))
}

fn scan_block(block: &osmpbf::PrimitiveBlock) -> osmpbf::Result<Partial> {
    let mut p = Partial::default();
    for element in block.elements() {
        match element {
            Element::DenseNode(n) => {
                let signal = n.tags().any(|t| t == ("highway", "traffic_signals"));
                let coord = Coord {
                    lat: n.decimicro_lat(),
                    lon: n.decimicro_lon(),
                };
                p.push_node(n.id(), coord, signal);
            }
            Element::Node(n) => {
                let signal = n.tags().any(|t| t == ("highway", "traffic_signals"));
                let coord = Coord {
                    lat: n.decimicro_lat(),
                    lon: n.decimicro_lon(),
                };
                p.push_node(n.id(), coord, signal);
            }
            Element::Way(w) => {
                let tags = w
                    .tags()
                    .filter(|(k, _)| keep_way_tag(k))
                    .map(|(k, v)| (k.to_string(), v.to_string()))
                    .collect();
                p.push_way(w.id(), w.refs().collect(), tags);
            }
            Element::Relation(r) => {
                let tags = r
                    .tags()
                    .filter(|(k, _)| keep_relation_tag(k))
                    .map(|(k, v)| (k.to_string(), v.to_string()))
                    .collect();
                let mut members = Vec::new();
                for m in r.members() {
                    members.push(Member {
                        kind: match m.member_type {
                            RelMemberType::Node => MemberKind::Node,
                            RelMemberType::Way => MemberKind::Way,
                            RelMemberType::Relation => MemberKind::Relation,
                        },
                        id: m.member_id,
                        role: m.role()?.to_string(),
                    });
                }
                p.push_relation(r.id(), members, tags);
            }
        }
    }
    Ok(p)
}
