//! The dataset files: one compact binary file per split, plus a JSON manifest.
//!
//! # Layout of a dataset folder
//! - `train.bin`, `val.bin`, `test.bin`: each is
//!   1. the 8 bytes [`MAGIC`] (`MARVINDS`),
//!   2. the format version as a little-endian `u32` ([`FORMAT_VERSION`]),
//!   3. a [postcard](https://docs.rs/postcard) encoding of `(Header, Split, Vec<GraphRecord>)`:
//!      the generation header (the same in all three files), which split the file holds, and its
//!      graphs in id order.
//! - `manifest.json`: the header, and per split the file name, graph count and size in bytes;
//!   written last, so its presence means the folder is complete.
//!
//! Matrices are stored as `{rows, cols, data}` with `data` in row-major order (entry (i, j) at
//! `i * cols + j`), both in postcard and in the JSON export. Readers refuse files whose magic or
//! version differ, naming the file and both versions; a change to any stored type must bump
//! [`FORMAT_VERSION`].

use super::{Dataset, GraphRecord, Header, Split};
use crate::error::{Error, Result};
use crate::fsutil::write_atomic;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// First bytes of every dataset file.
pub const MAGIC: &[u8; 8] = b"MARVINDS";

/// Version of the binary layout and of every type stored in it.
pub const FORMAT_VERSION: u32 = 1;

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

/// Reads one split's file from a dataset folder.
pub fn read_split(dir: &Path, split: Split) -> Result<(Header, Vec<GraphRecord>)> {
    let path = split_file(dir, split);
    let bytes = std::fs::read(&path).map_err(|e| Error::io(&path, e))?;
    let (header, found, graphs) = decode_split(&path, &bytes)?;
    if found != split {
        return Err(Error::Dataset {
            path,
            message: format!("holds the {} split", found.as_str()),
        });
    }
    Ok((header, graphs))
}

/// Reads a whole dataset folder.
pub fn read(dir: &Path) -> Result<Dataset> {
    let (header, train) = read_split(dir, Split::Train)?;
    let (h_val, val) = read_split(dir, Split::Val)?;
    let (h_test, test) = read_split(dir, Split::Test)?;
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

/// Writes a dataset folder: the three split files, then the manifest (each atomically).
pub fn write(dir: &Path, ds: &Dataset) -> Result<Manifest> {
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
