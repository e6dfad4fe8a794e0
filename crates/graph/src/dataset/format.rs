//! The dataset files: one compact binary file per split, plus a JSON manifest.
//!
//! # Layout of a dataset folder
//! - `train.bin`, `val.bin`, `test.bin`: each is
//!   1. the 8 bytes [`MAGIC`] (`MARVINDS`),
//!   2. the format version as a little-endian `u32` ([`FORMAT_VERSION`]),
//!   3. a [postcard](https://docs.rs/postcard) encoding of `(Header, Split, Vec<GraphRecord>)`:
//!      the generation header (the same in all three files), which split the file holds, and its
//!      graphs in id order.
//! - `manifest.json`: the header, and per split the file name, graph count, size in bytes and
//!   CRC-32 of the file's bytes; written last, so its presence means the folder is complete.
//!
//! Every read checks the manifest first: a folder without one is incomplete (a generation that
//! did not finish), and a file whose size or CRC-32 differs from its entry is corrupt or was
//! changed after generation; both are refused, naming the file. [`write`] builds the new folder
//! as a hidden sibling and swaps it in only when complete, so an interrupted regeneration
//! leaves the previous dataset as it was.
//!
//! Matrices are stored as `{rows, cols, data}` with `data` in row-major order (entry (i, j) at
//! `i * cols + j`), both in postcard and in the JSON export. Readers refuse files whose magic or
//! version differ, naming the file and both versions; a change to any stored type must bump
//! [`FORMAT_VERSION`].

use super::{Dataset, GraphRecord, Header, Split};
use marvin_base::error::{Error, Result};
use marvin_base::fsutil::{checksum, write_atomic};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// First bytes of every dataset file.
pub const MAGIC: &[u8; 8] = b"MARVINDS";

/// Version of the binary layout and of every type stored in it.
///
/// 2: records carry `cycle_s`, and `dense_norm` has the shortest cycles on D's diagonal.
pub const FORMAT_VERSION: u32 = 2;

/// File name of the manifest.
pub const MANIFEST: &str = "manifest.json";

/// Path of one split's file inside a dataset folder.
pub fn split_file(dir: &Path, split: Split) -> PathBuf {
    dir.join(format!("{}.bin", split.as_str()))
}

/// Serde adapter storing a `DMatrix` as `{rows, cols, data}` in row-major order (the order of
/// numpy and of the reference implementation, unlike nalgebra's column-major storage).
pub mod matrix {
    use nalgebra::{DMatrix, Scalar};
    use serde::de::Error as _;
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    #[derive(Serialize, Deserialize)]
    struct Wire<T> {
        rows: u32,
        cols: u32,
        data: Vec<T>,
    }

    /// Serialises a matrix.
    pub fn serialize<S, T>(m: &DMatrix<T>, s: S) -> Result<S::Ok, S::Error>
    where
        S: Serializer,
        T: Scalar + Serialize,
    {
        Wire {
            rows: m.nrows() as u32,
            cols: m.ncols() as u32,
            data: m.transpose().as_slice().to_vec(),
        }
        .serialize(s)
    }

    /// Deserialises a matrix, checking that the data fill it exactly.
    pub fn deserialize<'de, D, T>(d: D) -> Result<DMatrix<T>, D::Error>
    where
        D: Deserializer<'de>,
        T: Scalar + Deserialize<'de>,
    {
        let w = Wire::<T>::deserialize(d)?;
        let (r, c) = (w.rows as usize, w.cols as usize);
        if w.data.len() != r * c {
            return Err(D::Error::custom(format!(
                "a {r} x {c} matrix with {} entries",
                w.data.len()
            )));
        }
        Ok(DMatrix::from_row_iterator(r, c, w.data))
    }
}

#[derive(Serialize)]
struct PayloadRef<'a> {
    header: &'a Header,
    split: Split,
    graphs: &'a [GraphRecord],
}

#[derive(Deserialize)]
struct Payload {
    header: Header,
    split: Split,
    graphs: Vec<GraphRecord>,
}

/// Encodes one split's file.
pub fn encode_split(header: &Header, split: Split, graphs: &[GraphRecord]) -> Result<Vec<u8>> {
    let mut out = Vec::with_capacity(64 + graphs.len() * 4096);
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
    let payload = PayloadRef {
        header,
        split,
        graphs,
    };
    postcard::to_extend(&payload, out).map_err(|e| Error::Invalid(format!("cannot encode: {e}")))
}

/// Decodes one split's file; `path` is only used in messages.
pub fn decode_split(path: &Path, bytes: &[u8]) -> Result<(Header, Split, Vec<GraphRecord>)> {
    let fail = |message: String| Error::Dataset {
        path: path.to_path_buf(),
        message,
    };
    if bytes.len() < MAGIC.len() + 4 || &bytes[..MAGIC.len()] != MAGIC {
        return Err(fail(format!(
            "not a marvin dataset file (it does not start with {:?})",
            String::from_utf8_lossy(MAGIC)
        )));
    }
    let mut v = [0u8; 4];
    v.copy_from_slice(&bytes[MAGIC.len()..MAGIC.len() + 4]);
    let version = u32::from_le_bytes(v);
    if version != FORMAT_VERSION {
        return Err(fail(format!(
            "dataset format version {version}, but this marvin reads version {FORMAT_VERSION}; \
             regenerate it with `marvin dataset generate`"
        )));
    }
    let p: Payload = postcard::from_bytes(&bytes[MAGIC.len() + 4..])
        .map_err(|e| fail(format!("corrupt dataset file: {e}")))?;
    for g in &p.graphs {
        g.check()
            .map_err(|m| fail(format!("graph {}: {m}", g.id)))?;
    }
    Ok((p.header, p.split, p.graphs))
}

impl GraphRecord {
    /// Checks that every stored vector and matrix has the size `n` says.
    pub fn check(&self) -> std::result::Result<(), String> {
        let n = self.len();
        let lens = [
            ("segment_ids", self.segment_ids.len()),
            ("segment_keys", self.segment_keys.len()),
            ("lengths_m", self.lengths_m.len()),
            ("speeds_mps", self.speeds_mps.len()),
            ("free_flow_s", self.free_flow_s.len()),
            ("lanes", self.lanes.len()),
            ("positions", self.positions.len()),
            ("lonlat", self.lonlat.len()),
            ("features", self.features.nrows()),
            ("cycle_s", self.cycle_s.len()),
        ];
        for (name, len) in lens {
            if len != n {
                return Err(format!("{name} has {len} entries for {n} nodes"));
            }
        }
        for (name, m) in [("dist_s", &self.dist_s), ("dense_norm", &self.dense_norm)] {
            if m.shape() != (n, n) {
                return Err(format!("{name} is {:?}, expected {n} x {n}", m.shape()));
            }
        }
        if self.next_hop.shape() != (n, n) || self.next_hop.iter().any(|&h| h as usize >= n) {
            return Err("next_hop is not an n x n matrix of node indices".into());
        }
        if self
            .edges
            .iter()
            .any(|e| e.from as usize >= n || e.to as usize >= n)
        {
            return Err("an edge names a node outside the graph".into());
        }
        Ok(())
    }
}

/// Reads one split's file from a dataset folder, checked against the folder's manifest.
pub fn read_split(dir: &Path, split: Split) -> Result<(Header, Vec<GraphRecord>)> {
    let manifest = read_manifest(dir)?;
    read_checked(dir, &manifest, split)
}

/// Reads a dataset file on its own, without a manifest to check it against (for inspecting a
/// loose file; [`read`] and [`read_split`] check).
pub fn read_file(path: &Path) -> Result<(Header, Split, Vec<GraphRecord>)> {
    let bytes = marvin_base::fsutil::read_input(path)?;
    decode_split(path, &bytes)
}

/// Reads and checks `manifest.json`.
pub fn read_manifest(dir: &Path) -> Result<Manifest> {
    let path = dir.join(MANIFEST);
    if !path.exists() {
        return Err(Error::Dataset {
            path,
            message: "missing: the folder is not a complete dataset (a generation that did not \
                      finish, or not a dataset folder); run `marvin dataset generate` again"
                .into(),
        });
    }
    let bytes = marvin_base::fsutil::read_input(&path)?;
    let m: Manifest = serde_json::from_slice(&bytes).map_err(|source| Error::Json {
        path: path.clone(),
        source,
    })?;
    if m.format != "marvin-dataset" || m.format_version != FORMAT_VERSION {
        return Err(Error::Dataset {
            path,
            message: format!(
                "describes {} version {}, but this marvin reads marvin-dataset version \
                 {FORMAT_VERSION}; regenerate the dataset",
                m.format, m.format_version
            ),
        });
    }
    if let Some((s, _)) = m.files.iter().find(|(_, f)| f.checksum.is_empty()) {
        return Err(Error::Dataset {
            path,
            message: format!(
                "has no checksum for {} (written by an older marvin); regenerate the dataset",
                s.as_str()
            ),
        });
    }
    Ok(m)
}

/// Reads one split's file and checks it against its manifest entry before decoding it.
fn read_checked(
    dir: &Path,
    manifest: &Manifest,
    split: Split,
) -> Result<(Header, Vec<GraphRecord>)> {
    let path = split_file(dir, split);
    let entry = manifest
        .files
        .iter()
        .find(|(s, _)| *s == split)
        .map(|(_, f)| f)
        .ok_or_else(|| Error::Dataset {
            path: dir.join(MANIFEST),
            message: format!("has no entry for {}", split.as_str()),
        })?;
    let bytes = marvin_base::fsutil::read_input(&path)?;
    if bytes.len() != entry.bytes || checksum(&bytes) != entry.checksum {
        return Err(Error::Dataset {
            path,
            message: format!(
                "does not match manifest.json ({} bytes, {}; the manifest says {} bytes, {}): \
                 the file is corrupt or was changed after generation",
                bytes.len(),
                checksum(&bytes),
                entry.bytes,
                entry.checksum
            ),
        });
    }
    let (header, found, graphs) = decode_split(&path, &bytes)?;
    if found != split {
        return Err(Error::Dataset {
            path,
            message: format!("holds the {} split", found.as_str()),
        });
    }
    Ok((header, graphs))
}

/// Reads a whole dataset folder, every file checked against the manifest.
pub fn read(dir: &Path) -> Result<Dataset> {
    let manifest = read_manifest(dir)?;
    let (header, train) = read_checked(dir, &manifest, Split::Train)?;
    let (h_val, val) = read_checked(dir, &manifest, Split::Val)?;
    let (h_test, test) = read_checked(dir, &manifest, Split::Test)?;
    for (h, s) in [(&h_val, Split::Val), (&h_test, Split::Test)] {
        if *h != header {
            return Err(Error::Dataset {
                path: split_file(dir, s),
                message: format!(
                    "comes from another generation than {}",
                    split_file(dir, Split::Train).display()
                ),
            });
        }
    }
    Ok(Dataset {
        header,
        train,
        val,
        test,
    })
}

/// One split's entry in the manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ManifestFile {
    /// File name inside the folder.
    pub file: String,
    /// Graphs in the file.
    pub graphs: usize,
    /// File size in bytes.
    pub bytes: usize,
    /// `crc32:<8 hex digits>` of the file's bytes (empty in manifests of older marvins).
    #[serde(default)]
    pub checksum: String,
}

/// `manifest.json`: what the folder holds, readable without marvin.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    /// Always `marvin-dataset`.
    pub format: String,
    /// Binary format version of the `.bin` files.
    pub format_version: u32,
    /// Files per split, in the order train, val, test.
    pub files: Vec<(Split, ManifestFile)>,
    /// The generation header.
    pub header: Header,
}

impl Manifest {
    /// The dataset's identity: the CRC-32 of its files' checksums, so two folders with the same
    /// identity hold the same bytes (what training runs and the imitation cache are keyed on).
    pub fn identity(&self) -> String {
        let all: Vec<&str> = self
            .files
            .iter()
            .map(|(_, f)| f.checksum.as_str())
            .collect();
        checksum(all.join(",").as_bytes())
    }
}

/// The identity of the dataset in `dir` ([`Manifest::identity`]).
pub fn identity(dir: &Path) -> Result<String> {
    Ok(read_manifest(dir)?.identity())
}

/// Writes a dataset folder: the three split files, then the manifest, into a hidden sibling
/// that then replaces `dir` whole ([`marvin_base::fsutil::write_folder`]). Whatever `dir` held
/// before (an older dataset and its imitation caches) stays untouched until the new folder is
/// complete; a failed write removes its partial folder.
pub fn write(dir: &Path, ds: &Dataset) -> Result<Manifest> {
    marvin_base::fsutil::write_folder(dir, &FOLDER, |partial| write_into(partial, ds), |_| false)
}

/// A dataset folder: the split files, the manifest, and the imitation caches training keeps
/// beside them.
pub const FOLDER: marvin_base::fsutil::FolderKind = marvin_base::fsutil::FolderKind {
    what: "a dataset",
    markers: &["manifest.json"],
    entries: &[
        "manifest.json",
        "train.bin",
        "val.bin",
        "test.bin",
        "il-cache-*.bin",
    ],
};

/// The files of [`write`], written straight into `dir`.
fn write_into(dir: &Path, ds: &Dataset) -> Result<Manifest> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let mut files = Vec::new();
    for split in Split::ALL {
        let path = split_file(dir, split);
        let bytes =
            encode_split(&ds.header, split, ds.split(split)).map_err(|e| Error::Dataset {
                path: path.clone(),
                message: e.to_string(),
            })?;
        write_atomic(&path, &bytes)?;
        files.push((
            split,
            ManifestFile {
                file: format!("{}.bin", split.as_str()),
                graphs: ds.split(split).len(),
                bytes: bytes.len(),
                checksum: checksum(&bytes),
            },
        ));
    }
    let manifest = Manifest {
        format: "marvin-dataset".into(),
        format_version: FORMAT_VERSION,
        files,
        header: ds.header.clone(),
    };
    let path = dir.join(MANIFEST);
    let json = serde_json::to_vec_pretty(&manifest).map_err(|source| Error::Json {
        path: path.clone(),
        source,
    })?;
    write_atomic(&path, &json)?;
    Ok(manifest)
}

#[derive(Serialize)]
struct JsonExport<'a> {
    header: &'a Header,
    graphs: Vec<&'a GraphRecord>,
}

/// Writes the dataset (or one split of it) as one JSON document `{header, graphs}` for inspection;
/// returns the number of graphs written.
pub fn export_json(ds: &Dataset, split: Option<Split>, out: &Path) -> Result<usize> {
    let graphs: Vec<&GraphRecord> = ds
        .graphs()
        .filter(|g| split.is_none_or(|s| g.split == s))
        .collect();
    let n = graphs.len();
    let json = serde_json::to_vec(&JsonExport {
        header: &ds.header,
        graphs,
    })
    .map_err(|source| Error::Json {
        path: out.to_path_buf(),
        source,
    })?;
    write_atomic(out, &json)?;
    Ok(n)
}
