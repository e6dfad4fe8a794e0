//! Weights files: safetensors with the [`ModelConfig`] as JSON in the header's metadata, so one
//! file is enough to rebuild the network.
//!
//! Every file written carries [`CHECKSUM_KEY`], a CRC-32 over the configuration and every
//! tensor's name and values; a read recomputes it, so a flipped bit anywhere that matters is
//! an error, not silently different weights (files written before it existed have none and are
//! read as they are). Reads also refuse non-finite values, and a weights file whose tensors are
//! not exactly its configuration's (say, MARVIN's tensors under a GAT configuration).

use super::{model_err, Marvin, ModelConfig};
use candle_core::{DType, Device, Tensor};
use marvin_base::error::{Error, Result};
use marvin_base::fsutil::write_atomic;
use std::collections::HashMap;
use std::path::Path;

/// Metadata key of the network configuration.
pub const CONFIG_KEY: &str = "marvin_config";
/// Metadata key naming the file kind.
pub const FORMAT_KEY: &str = "format";
/// Value of [`FORMAT_KEY`] in weights files.
pub const FORMAT: &str = "marvin-weights-v1";
/// Metadata key of the checksum over the configuration and the tensors.
pub const CHECKSUM_KEY: &str = "crc32";

/// A tensor's values as f32, in row-major order.
fn f32_values(t: &Tensor) -> Result<Vec<f32>> {
    t.flatten_all()
        .and_then(|t| t.to_dtype(DType::F32))
        .and_then(|t| t.to_vec1::<f32>())
        .map_err(model_err)
}

/// CRC-32 of the configuration text and of every tensor (sorted by name): its name, shape and
/// f32 values (as [`f32_values`] gives them).
fn tensors_checksum(config: &str, tensors: &[(&str, &[usize], &[f32])]) -> String {
    let mut h = crc32fast::Hasher::new();
    h.update(config.as_bytes());
    for (name, dims, values) in tensors {
        h.update(name.as_bytes());
        for d in *dims {
            h.update(&(*d as u64).to_le_bytes());
        }
        for v in *values {
            h.update(&v.to_le_bytes());
        }
    }
    format!("{:08x}", h.finalize())
}

/// Serialises named tensors (as f32) with string metadata.
pub fn to_bytes(tensors: Vec<(String, Tensor)>, meta: HashMap<String, String>) -> Result<Vec<u8>> {
    let mut f32s = Vec::with_capacity(tensors.len());
    for (name, t) in tensors {
        f32s.push((name, t.to_dtype(DType::F32).map_err(model_err)?));
    }
    f32s.sort_by(|a, b| a.0.cmp(&b.0));
    let mut meta = meta;
    let values = f32s
        .iter()
        .map(|(_, t)| f32_values(t))
        .collect::<Result<Vec<_>>>()?;
    let named: Vec<(&str, &[usize], &[f32])> = f32s
        .iter()
        .zip(&values)
        .map(|((n, t), v)| (n.as_str(), t.dims(), v.as_slice()))
        .collect();
    let config = meta.get(CONFIG_KEY).cloned().unwrap_or_default();
    meta.insert(CHECKSUM_KEY.into(), tensors_checksum(&config, &named));
    safetensors::tensor::serialize(f32s.iter().map(|(n, t)| (n.as_str(), t)), Some(meta)).map_err(
        |e| Error::Model {
            message: format!("cannot serialise tensors: {e}"),
        },
    )
}

/// Parses safetensors bytes into tensors of `dtype` and the metadata.
pub(crate) fn from_bytes(
    path: &Path,
    bytes: &[u8],
    dtype: DType,
    device: &Device,
) -> Result<(HashMap<String, Tensor>, HashMap<String, String>)> {
    let bad = |message: String| Error::Dataset {
        path: path.to_path_buf(),
        message,
    };
    let (_, meta) = safetensors::SafeTensors::read_metadata(bytes)
        .map_err(|e| bad(format!("not a safetensors file: {e}")))?;
    let meta = meta.metadata().clone().unwrap_or_default();
    let raw = candle_core::safetensors::load_buffer(bytes, device)
        .map_err(|e| bad(format!("cannot read tensors: {e}")))?;
    let mut sorted: Vec<(&String, &Tensor)> = raw.iter().collect();
    sorted.sort_by(|a, b| a.0.cmp(b.0));
    // Each tensor's values are read once, for the checksum and the finiteness check.
    let values = sorted
        .iter()
        .map(|(_, t)| f32_values(t))
        .collect::<Result<Vec<_>>>()?;
    if let Some(want) = meta.get(CHECKSUM_KEY) {
        let named: Vec<(&str, &[usize], &[f32])> = sorted
            .iter()
            .zip(&values)
            .map(|((n, t), v)| (n.as_str(), t.dims(), v.as_slice()))
            .collect();
        let config = meta.get(CONFIG_KEY).cloned().unwrap_or_default();
        let got = tensors_checksum(&config, &named);
        if &got != want {
            return Err(bad(format!(
                "its tensors or configuration do not match its checksum ({got}, stored {want}): \
                 the file is corrupt or was changed"
            )));
        }
    }
    for ((name, _), v) in sorted.iter().zip(&values) {
        if !v.iter().all(|x| x.is_finite()) {
            return Err(bad(format!("tensor {name} holds NaN or infinite values")));
        }
    }
    let mut out = HashMap::with_capacity(raw.len());
    for (k, t) in raw {
        out.insert(k, t.to_dtype(dtype).map_err(model_err)?);
    }
    Ok((out, meta))
}

/// The weights of a model as safetensors bytes (parameters under `prefix`).
pub(crate) fn model_tensors(model: &Marvin, prefix: &str) -> Vec<(String, Tensor)> {
    model
        .named_vars()
        .into_iter()
        .map(|(n, v)| (format!("{prefix}{n}"), v.as_detached_tensor()))
        .collect()
}

/// Copies the parameters found under `prefix` into `model`, checking every shape.
pub(crate) fn assign(
    path: &Path,
    model: &Marvin,
    tensors: &HashMap<String, Tensor>,
    prefix: &str,
) -> Result<()> {
    for (name, var) in model.named_vars() {
        let key = format!("{prefix}{name}");
        let t = tensors.get(&key).ok_or_else(|| Error::Dataset {
            path: path.to_path_buf(),
            message: format!("tensor {key} is missing"),
        })?;
        if t.dims() != var.dims() {
            return Err(Error::Dataset {
                path: path.to_path_buf(),
                message: format!(
                    "tensor {key} has shape {:?}, the network expects {:?}",
                    t.dims(),
                    var.dims()
                ),
            });
        }
        var.set(t).map_err(model_err)?;
    }
    Ok(())
}

/// Reads the network configuration from metadata.
pub(crate) fn config_from_meta(path: &Path, meta: &HashMap<String, String>) -> Result<ModelConfig> {
    let raw = meta.get(CONFIG_KEY).ok_or_else(|| Error::Dataset {
        path: path.to_path_buf(),
        message: format!("no {CONFIG_KEY} in the safetensors metadata: not a marvin weights file"),
    })?;
    let config: ModelConfig = serde_json::from_str(raw).map_err(|e| Error::Dataset {
        path: path.to_path_buf(),
        message: format!("bad {CONFIG_KEY}: {e}"),
    })?;
    // Sizes in the metadata are bounded: `iterations = 1e9` would never finish a decision.
    let bounded = [
        ("iterations", config.iterations, super::MAX_ITERATIONS),
        ("hidden", config.hidden, MAX_WIDTH),
        ("channels", config.channels, MAX_WIDTH),
    ];
    for (key, value, max) in bounded {
        if !(1..=max).contains(&value) {
            return Err(Error::Dataset {
                path: path.to_path_buf(),
                message: format!("{CONFIG_KEY}: {key} = {value} is outside 1..={max}"),
            });
        }
    }
    Ok(config)
}

/// Widest hidden layer or channel count a weights file may ask for.
const MAX_WIDTH: usize = 1024;

/// The metadata every weights file carries, plus `extra`.
pub(crate) fn base_meta(
    model: &Marvin,
    extra: &[(&str, String)],
) -> Result<HashMap<String, String>> {
    let mut meta = HashMap::new();
    meta.insert(FORMAT_KEY.into(), FORMAT.into());
    meta.insert(
        CONFIG_KEY.into(),
        serde_json::to_string(&model.config).map_err(|e| Error::Model {
            message: e.to_string(),
        })?,
    );
    for (k, v) in extra {
        meta.insert((*k).into(), v.clone());
    }
    Ok(meta)
}

/// A weights file as bytes.
pub fn save_bytes(model: &Marvin, extra: &[(&str, String)]) -> Result<Vec<u8>> {
    to_bytes(model_tensors(model, ""), base_meta(model, extra)?)
}

/// Writes a weights file atomically; `extra` metadata (e.g. the training command) rides along.
pub fn save(model: &Marvin, path: &Path, extra: &[(&str, String)]) -> Result<()> {
    write_atomic(path, &save_bytes(model, extra)?)
}

/// Rebuilds a network from weights-file bytes; returns it with the file's metadata.
pub fn load_bytes(
    path: &Path,
    bytes: &[u8],
    dtype: DType,
    device: &Device,
) -> Result<(Marvin, HashMap<String, String>)> {
    let (tensors, mut meta) = from_bytes(path, bytes, dtype, device)?;
    let config = config_from_meta(path, &meta)?;
    let model = Marvin::new(config, dtype, device)?;
    // A training checkpoint holds the network under "param." beside the Adam moments: it
    // evaluates like the weights file of its epoch.
    let checkpoint = meta.get("kind").map(String::as_str) == Some(CHECKPOINT_KIND);
    if checkpoint {
        checkpoint_provenance(&mut meta);
    }
    let prefix = if checkpoint { CHECKPOINT_PARAM } else { "" };
    assign(path, &model, &tensors, prefix)?;
    let names: std::collections::HashSet<String> =
        model.named_vars().into_iter().map(|(n, _)| n).collect();
    let expected = |k: &str| match k.strip_prefix(prefix) {
        Some(name) if names.contains(name) => true,
        _ => checkpoint && k.starts_with(CHECKPOINT_ADAM),
    };
    let mut extra: Vec<&String> = tensors.keys().filter(|k| !expected(k)).collect();
    extra.sort();
    if let Some(first) = extra.first() {
        return Err(Error::Dataset {
            path: path.to_path_buf(),
            message: format!(
                "holds {} tensor(s) its configuration (variant {:?}) has no place for, e.g. \
                 {first}: the tensors are another network's",
                extra.len(),
                model.config.variant
            ),
        });
    }
    Ok((model, meta))
}

/// Provenance keys a checkpoint lacks (those written before checkpoints carried them), read
/// from its own `train_config`, so that it is not taken for a network of another objective or
/// mode. A configuration without an objective is of a run from before objectives existed,
/// which trained for `fleet-hours`.
fn checkpoint_provenance(meta: &mut HashMap<String, String>) {
    let Some(cfg) = meta
        .get("train_config")
        .and_then(|s| serde_json::from_str::<serde_json::Value>(s).ok())
    else {
        return;
    };
    for key in [
        "mode",
        super::learned::OBJECTIVE_KEY,
        "seed",
        "batch",
        "agents",
    ] {
        if meta.contains_key(key) {
            continue;
        }
        let value = match cfg.get(key) {
            Some(serde_json::Value::String(s)) => s.clone(),
            Some(v) => v.to_string(),
            None if key == super::learned::OBJECTIVE_KEY => {
                marvin_core::objective::Objective::FleetHours
                    .name()
                    .to_string()
            }
            None => continue,
        };
        meta.insert(key.to_string(), value);
    }
}

/// The `kind` metadata of a training checkpoint (`train::save_checkpoint`), which holds the
/// network's tensors under [`CHECKPOINT_PARAM`] and Adam's under [`CHECKPOINT_ADAM`].
pub const CHECKPOINT_KIND: &str = "marvin-checkpoint-v1";
/// Prefix of a checkpoint's network tensors.
pub const CHECKPOINT_PARAM: &str = "param.";
/// Prefix of a checkpoint's Adam moments (`adam.m.<name>`, `adam.v.<name>`).
pub const CHECKPOINT_ADAM: &str = "adam.";

/// Reads a weights file, or the network of a training checkpoint (f32, CPU).
pub fn load(path: &Path) -> Result<(Marvin, HashMap<String, String>)> {
    let bytes = marvin_base::fsutil::read_input(path)?;
    load_bytes(path, &bytes, DType::F32, &Device::Cpu)
}

/// The parameter called `name` (shares storage with the network), if there is one.
pub fn named(model: &Marvin, name: &str) -> Option<candle_core::Var> {
    model
        .named_vars()
        .into_iter()
        .find(|(n, _)| n == name)
        .map(|(_, v)| v.clone())
}

/// Metadata key listing the files an averaged network was made from.
pub const AVERAGED_FROM_KEY: &str = "averaged_from";

/// The element-wise mean of the parameters of several weights files of one network shape
/// (e.g. the networks a run kept at its last validations), as in stochastic weight averaging
/// (within one MARVIN run it measured no better than the best single network; two runs from one
/// start averaged into the shipped `paper/marvin-rl`: models/README.md). Every file must have
/// the first one's configuration (the seed of the initial weights aside). The result carries
/// the first file's provenance (mode, objective, agents, batch), no validation cost (nothing
/// validated it), and under [`AVERAGED_FROM_KEY`] each source's file name and epoch.
pub fn average(paths: &[std::path::PathBuf]) -> Result<(Marvin, Vec<(&'static str, String)>)> {
    let (first, rest) = paths.split_first().ok_or_else(|| Error::Model {
        message: "nothing to average: name at least one weights file".into(),
    })?;
    let (model, meta) = load(first)?;
    let mut sums: Vec<Tensor> = model
        .named_vars()
        .iter()
        .map(|(_, v)| v.as_detached_tensor())
        .collect();
    let mut sources = vec![source_label(first, &meta)];
    for path in rest {
        let (other, other_meta) = load(path)?;
        let same_shape = ModelConfig {
            seed: model.config.seed,
            ..other.config.clone()
        } == model.config;
        if !same_shape {
            return Err(Error::Dataset {
                path: path.clone(),
                message: format!(
                    "its network ({}) is not the one of {} ({}): only one network shape can be \
                     averaged",
                    config_text(&other.config),
                    first.display(),
                    config_text(&model.config)
                ),
            });
        }
        for (sum, (_, v)) in sums.iter_mut().zip(other.named_vars()) {
            *sum = (&*sum + v.as_detached_tensor()).map_err(model_err)?;
        }
        sources.push(source_label(path, &other_meta));
    }
    let scale = 1.0 / paths.len() as f64;
    for (sum, (_, var)) in sums.iter().zip(model.named_vars()) {
        var.set(&(sum * scale).map_err(model_err)?)
            .map_err(model_err)?;
    }
    let mut extra: Vec<(&'static str, String)> = ["mode", "objective", "agents", "batch"]
        .into_iter()
        .filter_map(|k| meta.get(k).map(|v| (k, v.clone())))
        .collect();
    extra.push((AVERAGED_FROM_KEY, sources.join(",")));
    Ok((model, extra))
}

/// `name@epoch` of a weights file, for [`AVERAGED_FROM_KEY`].
fn source_label(path: &Path, meta: &HashMap<String, String>) -> String {
    let name = path.file_name().map_or_else(
        || path.display().to_string(),
        |n| n.to_string_lossy().into_owned(),
    );
    match meta.get("epoch") {
        Some(e) => format!("{name}@{e}"),
        None => name,
    }
}

/// A configuration as the JSON it is stored as.
fn config_text(config: &ModelConfig) -> String {
    serde_json::to_string(config).unwrap_or_else(|_| format!("{config:?}"))
}
