//! OSM PBF reader: blobs are split off sequentially, then decoded and scanned in parallel.
//!
//! This is what `osmpbf::ElementReader::par_map_reduce` does internally; we drive the
//! `BlobReader` ourselves so that a corrupt block is reported with its index and byte offset.

use super::{keep_relation_tag, keep_way_tag, Coord, Member, MemberKind, OsmData, Partial};
use marvin_base::error::{Error, Result};
use osmpbf::{BlobDecode, BlobReader, Element, RelMemberType};
use rayon::prelude::*;
use std::cell::Cell;
use std::io::Cursor;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::Path;
use std::sync::Once;

thread_local! {
    /// Set while a block is decoded, so the panic hook stays quiet for panics we turn into errors.
    static DECODING: Cell<bool> = const { Cell::new(false) };
}
static QUIET_HOOK: Once = Once::new();

/// Runs `f`, turning a panic inside osmpbf into an error message.
///
/// osmpbf trusts the numbers in a block: crafted deltas or granularities overflow its integer
/// arithmetic (found by the `osm_pbf` fuzz target), which panics in builds with overflow checks.
/// A bad file must give an error naming the block, never a crash.
fn guarded<T>(f: impl FnOnce() -> T) -> std::result::Result<T, String> {
    QUIET_HOOK.call_once(|| {
        let previous = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            if !DECODING.with(Cell::get) {
                previous(info);
            }
        }));
    });
    DECODING.with(|d| d.set(true));
    let out = catch_unwind(AssertUnwindSafe(f));
    DECODING.with(|d| d.set(false));
    out.map_err(|p| {
        format!(
            "malformed block ({})",
            marvin_base::error::panic_text(p.as_ref())
        )
    })
}

/// Where the block starting at `offset` ends (so the next one starts): a 4-byte big-endian
/// header length, the header, then the blob whose size the header gives. osmpbf's `Blob` does
/// not expose its size, so a header-only reader positioned at the block reads it.
fn block_end(bytes: &[u8], offset: u64) -> Option<u64> {
    let at = usize::try_from(offset).ok()?;
    let len = u32::from_be_bytes(bytes.get(at..at + 4)?.try_into().ok()?);
    let mut r = BlobReader::new_seekable(Cursor::new(bytes)).ok()?;
    r.seek(osmpbf::ByteOffset(offset)).ok()?;
    let (header, _) = r.next_header_skip_blob()?.ok()?;
    let size = u64::try_from(header.get_blob_size()).ok()?;
    Some(offset + 4 + u64::from(len) + size)
}

pub(super) fn read(path: &Path, bytes: &[u8]) -> Result<OsmData> {
    let pbf_err = |block: usize, offset: u64, message: String| Error::Pbf {
        path: path.to_path_buf(),
        block,
        offset,
        message,
    };
    let reader =
        BlobReader::new_seekable(Cursor::new(bytes)).map_err(|e| pbf_err(0, 0, e.to_string()))?;
    let mut blobs = Vec::new();
    // Where the next block starts: 0 at first, then just past the block read last.
    let mut next_offset = 0u64;
    for (i, blob) in reader.enumerate() {
        let blob = blob.map_err(|e| pbf_err(i, next_offset, e.to_string()))?;
        let offset = blob.offset().map_or(next_offset, |o| o.0);
        next_offset = block_end(bytes, offset).unwrap_or(offset);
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
                BlobDecode::OsmData(block) => guarded(|| scan_block(&block))
                    .map_err(|m| pbf_err(*i, *offset, m))?
                    .map_err(|e| pbf_err(*i, *offset, e)),
                BlobDecode::OsmHeader(_) | BlobDecode::Unknown(_) => Ok(Partial::default()),
            }
        })
        .collect::<Vec<Result<Partial>>>()
        // Collected in block order, so the error reported is always that of the first bad block.
        .into_iter()
        .collect::<Result<Vec<_>>>()?;
    Ok(Partial::merge(parts))
}

/// A coordinate in range, or the reason it is not.
fn coord(id: i64, lat: i32, lon: i32) -> std::result::Result<Coord, String> {
    if !(-900_000_000..=900_000_000).contains(&lat)
        || !(-1_800_000_000..=1_800_000_000).contains(&lon)
    {
        return Err(format!("node {id} has coordinates out of range"));
    }
    Ok(Coord { lat, lon })
}

fn scan_block(block: &osmpbf::PrimitiveBlock) -> std::result::Result<Partial, String> {
    let mut p = Partial::default();
    for element in block.elements() {
        match element {
            Element::DenseNode(n) => {
                let signal = n.tags().any(|t| t == ("highway", "traffic_signals"));
                let c = coord(n.id(), n.decimicro_lat(), n.decimicro_lon())?;
                p.push_node(n.id(), c, signal);
            }
            Element::Node(n) => {
                let signal = n.tags().any(|t| t == ("highway", "traffic_signals"));
                let c = coord(n.id(), n.decimicro_lat(), n.decimicro_lon())?;
                p.push_node(n.id(), c, signal);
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
                        role: m
                            .role()
                            .map_err(|e| format!("bad string table entry: {e}"))?
                            .to_string(),
                    });
                }
                p.push_relation(r.id(), members, tags);
            }
        }
    }
    Ok(p)
}
