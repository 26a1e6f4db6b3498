//! Reading an ONNX file into a checked, prepared protobuf: the first step of every command.
//!
//! Loading validates what the session relies on (a graph, one image input 1x3xHxW, an output)
//! and runs the graph-preparation pass, so foreign exports and our own graphs arrive in the same
//! form. Errors name the file.

use std::collections::BTreeMap;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Component, Path, PathBuf};

use prost::Message;
use tract_onnx::pb::tensor_proto::DataLocation;
use tract_onnx::pb::{
    tensor_shape_proto::dimension, type_proto, ModelProto, TensorProto, ValueInfoProto,
};

use crate::limits::{tensor_elements, MAX_TENSOR_ELEMENTS};
use crate::prepare::{self, PrepareReport};
use crate::{Error, Result};

/// A dimension of the model's input: fixed, or symbolic (to be fixed by the user).
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub enum Dim {
    Fixed(usize),
    Symbolic(String),
}

impl std::fmt::Display for Dim {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Dim::Fixed(d) => write!(f, "{d}"),
            Dim::Symbolic(s) if s.is_empty() => write!(f, "?"),
            Dim::Symbolic(s) => write!(f, "{s}"),
        }
    }
}

#[derive(Debug, Clone)]
pub struct LoadedModel {
    pub path: PathBuf,
    pub proto: ModelProto,
    pub input_name: String,
    pub input_dims: Vec<Dim>,
    pub output_name: String,
    pub metadata: BTreeMap<String, String>,
    pub prepare_report: PrepareReport,
    /// Size of the file on disk.
    pub file_bytes: u64,
}

fn dims_of(v: &ValueInfoProto) -> Option<Vec<Dim>> {
    let Some(type_proto::Value::TensorType(t)) = v.r#type.as_ref()?.value.as_ref() else {
        return None;
    };
    let shape = t.shape.as_ref()?;
    Some(
        shape
            .dim
            .iter()
            .map(|d| match &d.value {
                // A zero or negative size is fixed (and refused by the caller), not "symbolic".
                Some(dimension::Value::DimValue(v)) => Dim::Fixed(usize::try_from(*v).unwrap_or(0)),
                Some(dimension::Value::DimParam(p)) => Dim::Symbolic(p.clone()),
                _ => Dim::Symbolic(String::new()),
            })
            .collect(),
    )
}

/// Reads, decodes, validates and prepares the ONNX file at `path`. Tensors kept in external
/// data files (ONNX's `data_location: EXTERNAL`, for models past protobuf's 2 GB) are read from
/// beside the model and inlined, so everything after loading sees one self-contained graph.
pub fn load_model(path: &Path) -> Result<LoadedModel> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    crate::memory::trace("file read");
    // The file's bytes go as soon as they are decoded, before preparation adds its tensors.
    let proto = decode_model(path, &bytes)?;
    let file_bytes = bytes.len() as u64;
    drop(bytes);
    crate::memory::trace("decoded");
    let model = from_decoded(path, proto, file_bytes);
    crate::memory::trace("prepared");
    model
}

/// The most bytes of external tensor data one model may pull in: above the largest MonoFormer
/// (hybrid, fp32, 600 MB) several times over, below what would exhaust a board.
pub const MAX_EXTERNAL_DATA_BYTES: u64 = 4 << 30;

/// `tensor`'s external data, read from `model_dir` (ONNX keys `location`, `offset`, `length`).
/// The location must be a relative path that stays inside the model's folder once resolved.
fn read_external(
    model_path: &Path,
    model_dir: &Path,
    tensor: &TensorProto,
    budget: &mut u64,
) -> Result<Vec<u8>> {
    let bad = |reason: String| Error::InvalidModel {
        path: model_path.to_path_buf(),
        reason: format!("tensor {:?} (external data): {reason}", tensor.name),
    };
    let entry =
        |key: &str| tensor.external_data.iter().find(|e| e.key == key).map(|e| e.value.as_str());
    let location = entry("location").ok_or_else(|| bad("no `location` entry".into()))?;
    let relative = Path::new(location);
    if location.is_empty()
        || relative.components().any(|c| !matches!(c, Component::Normal(_) | Component::CurDir))
    {
        return Err(bad(format!(
            "location {location:?} is not a relative path inside the model's folder"
        )));
    }
    let dir = model_dir.canonicalize().map_err(|e| Error::io(model_dir, e))?;
    let file_path = dir.join(relative);
    let resolved =
        file_path.canonicalize().map_err(|e| bad(format!("{}: {e}", file_path.display())))?;
    if !resolved.starts_with(&dir) {
        return Err(bad(format!(
            "{} resolves outside the model's folder {}",
            file_path.display(),
            dir.display()
        )));
    }
    let number = |key: &str| -> Result<Option<u64>> {
        entry(key)
            .map(|v| {
                v.trim().parse::<u64>().map_err(|_| bad(format!("{key} {v:?} is not a byte count")))
            })
            .transpose()
    };
    let offset = number("offset")?.unwrap_or(0);
    let mut file = std::fs::File::open(&resolved).map_err(|e| Error::io(&resolved, e))?;
    let size = file.metadata().map_err(|e| Error::io(&resolved, e))?.len();
    let length = match number("length")? {
        Some(n) => n,
        None => size.saturating_sub(offset),
    };
    let end = offset.checked_add(length).filter(|&end| end <= size).ok_or_else(|| {
        bad(format!(
            "bytes {offset}..{offset}+{length} are past the end of {} ({size} bytes)",
            resolved.display()
        ))
    })?;
    if length > *budget {
        return Err(bad(format!(
            "more than the {MAX_EXTERNAL_DATA_BYTES} bytes of external data accepted for one model"
        )));
    }
    *budget -= length;
    let mut data = Vec::new();
    file.seek(SeekFrom::Start(offset))
        .and_then(|_| (&mut file).take(end - offset).read_to_end(&mut data))
        .map_err(|e| Error::io(&resolved, e))?;
    Ok(data)
}

/// Replaces every external tensor of the graph (initializers, Constant node values) by its bytes.
/// Returns how many were inlined.
fn inline_external_data(proto: &mut ModelProto, model_path: &Path) -> Result<usize> {
    let external = DataLocation::External as i32;
    let Some(graph) = proto.graph.as_mut() else { return Ok(0) };
    let model_dir = match model_path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let mut budget = MAX_EXTERNAL_DATA_BYTES;
    let mut inlined = 0;
    let attribute_tensors = graph
        .node
        .iter_mut()
        .flat_map(|n| n.attribute.iter_mut())
        .flat_map(|a| a.t.iter_mut().chain(a.tensors.iter_mut()));
    for tensor in graph.initializer.iter_mut().chain(attribute_tensors) {
        if tensor.data_location != Some(external) {
            continue;
        }
        tensor.raw_data = read_external(model_path, &model_dir, tensor, &mut budget)?;
        tensor.data_location = Some(DataLocation::Default as i32);
        tensor.external_data.clear();
        inlined += 1;
    }
    Ok(inlined)
}

pub fn load_model_bytes(path: &Path, bytes: &[u8]) -> Result<LoadedModel> {
    let proto = decode_model(path, bytes)?;
    from_decoded(path, proto, bytes.len() as u64)
}

/// The protobuf of a model file's bytes.
fn decode_model(path: &Path, bytes: &[u8]) -> Result<ModelProto> {
    let invalid = |reason: String| Error::InvalidModel { path: path.to_path_buf(), reason };
    if bytes.is_empty() {
        return Err(invalid("the file is empty".into()));
    }
    ModelProto::decode(bytes).map_err(|e| {
        invalid(format!("protobuf decoding failed ({e}); the file is truncated or not ONNX"))
    })
}

/// Validates a decoded model (external data inlined) and prepares its graph for tract.
fn from_decoded(path: &Path, mut proto: ModelProto, file_bytes: u64) -> Result<LoadedModel> {
    let invalid = |reason: String| Error::InvalidModel { path: path.to_path_buf(), reason };
    inline_external_data(&mut proto, path)?;
    let Some(graph) = proto.graph.as_ref() else {
        return Err(invalid("no graph in the model (is this an ONNX file?)".into()));
    };
    if graph.node.is_empty() {
        return Err(invalid("the graph has no nodes".into()));
    }
    if proto.opset_import.is_empty() {
        return Err(invalid("no opset_import: the file is truncated or not ONNX".into()));
    }
    let unsupported = |reason: String| Error::UnsupportedModel { path: path.to_path_buf(), reason };
    let initializers: std::collections::HashSet<&str> =
        graph.initializer.iter().map(|t| t.name.as_str()).collect();
    let inputs: Vec<&ValueInfoProto> =
        graph.input.iter().filter(|i| !initializers.contains(i.name.as_str())).collect();
    let [input] = inputs[..] else {
        return Err(unsupported(format!("expected one image input, found {}", inputs.len())));
    };
    let input_dims = dims_of(input)
        .ok_or_else(|| unsupported(format!("input {:?} has no tensor shape", input.name)))?;
    // At most a few dimensions in messages: a hostile file can declare a million.
    let shape_text = || {
        let shown: Vec<String> = input_dims.iter().take(6).map(|d| d.to_string()).collect();
        let more = input_dims.len().saturating_sub(shown.len());
        if more > 0 {
            format!("{}x... ({} dimensions)", shown.join("x"), input_dims.len())
        } else {
            shown.join("x")
        }
    };
    if input_dims.len() != 4 {
        return Err(unsupported(format!(
            "input {:?} is {}, expected 1x3xHxW",
            input.name,
            shape_text()
        )));
    }
    if matches!(input_dims[0], Dim::Fixed(n) if n != 1) || input_dims[1] != Dim::Fixed(3) {
        return Err(unsupported(format!(
            "input {:?} is {}, expected 1x3xHxW",
            input.name,
            shape_text()
        )));
    }
    if input_dims.contains(&Dim::Fixed(0)) {
        return Err(unsupported(format!(
            "input {:?} is {}: a dimension is zero (or negative)",
            input.name,
            shape_text()
        )));
    }
    if let (Dim::Fixed(h), Dim::Fixed(w)) = (&input_dims[2], &input_dims[3]) {
        if tensor_elements(&[3, *h, *w]).is_none() {
            return Err(unsupported(format!(
                "input {:?} is {}: more than the {MAX_TENSOR_ELEMENTS} values accepted for one image tensor (3x8192x8192)",
                input.name,
                shape_text()
            )));
        }
    }
    let Some(output) = graph.output.first() else {
        return Err(invalid("the graph has no output".into()));
    };
    let input_name = input.name.clone();
    let output_name = output.name.clone();
    let metadata = proto.metadata_props.iter().map(|p| (p.key.clone(), p.value.clone())).collect();
    let prepare_report = prepare::prepare(&mut proto)?;
    Ok(LoadedModel {
        path: path.to_path_buf(),
        proto,
        input_name,
        input_dims,
        output_name,
        metadata,
        prepare_report,
        file_bytes,
    })
}

impl LoadedModel {
    /// Per-channel (mean, std) from edge-depth's metadata; identity for foreign models.
    pub fn normalisation(&self) -> Result<([f32; 3], [f32; 3])> {
        let parse = |key: &str, default: [f32; 3]| -> Result<[f32; 3]> {
            let Some(text) = self.metadata.get(key) else { return Ok(default) };
            let vals: Vec<f32> = text
                .split(',')
                .map(|s| s.trim().parse::<f32>())
                .collect::<std::result::Result<_, _>>()
                .map_err(|_| Error::InvalidModel {
                    path: self.path.clone(),
                    reason: format!("metadata {key}={text:?} is not three numbers"),
                })?;
            <[f32; 3]>::try_from(vals).map_err(|_| Error::InvalidModel {
                path: self.path.clone(),
                reason: format!("metadata {key}={text:?} is not three numbers"),
            })
        };
        let mean = parse("edge_depth.mean", [0.0; 3])?;
        let std = parse("edge_depth.std", [1.0; 3])?;
        if std.iter().any(|&s| s == 0.0 || !s.is_finite()) {
            return Err(Error::InvalidModel {
                path: self.path.clone(),
                reason: format!("metadata std {std:?} has a zero"),
            });
        }
        Ok((mean, std))
    }

    /// The input's (height, width) when the model fixes them.
    pub fn fixed_size(&self) -> Option<(usize, usize)> {
        match (&self.input_dims[2], &self.input_dims[3]) {
            (Dim::Fixed(h), Dim::Fixed(w)) => Some((*h, *w)),
            _ => None,
        }
    }

    /// The name shown in logs and HUDs: the file stem.
    pub fn name(&self) -> String {
        self.path
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| "model".into())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tract_onnx::pb::{GraphProto, StringStringEntryProto};

    fn external(location: &str, offset: Option<u64>, length: Option<u64>) -> ModelProto {
        let mut entries =
            vec![StringStringEntryProto { key: "location".into(), value: location.into() }];
        entries.extend(
            offset.map(|o| StringStringEntryProto { key: "offset".into(), value: o.to_string() }),
        );
        entries.extend(
            length.map(|l| StringStringEntryProto { key: "length".into(), value: l.to_string() }),
        );
        let w = TensorProto {
            name: "w".into(),
            dims: vec![2],
            data_type: 1,
            data_location: Some(DataLocation::External as i32),
            external_data: entries,
            ..Default::default()
        };
        ModelProto {
            graph: Some(GraphProto { initializer: vec![w], ..Default::default() }),
            ..Default::default()
        }
    }

    /// Row 11: external tensors are read from beside the model, bounded, inside its folder only.
    #[cfg(unix)]
    #[test]
    fn row_11_external_data_is_inlined_within_the_model_folder() {
        let dir = tempfile::tempdir().unwrap();
        let models = dir.path().join("models");
        std::fs::create_dir(&models).unwrap();
        let model = models.join("m.onnx");
        let data: Vec<u8> = [1.5f32, -2.0].iter().flat_map(|v| v.to_le_bytes()).collect();
        std::fs::write(models.join("m.data"), [vec![0u8; 4], data.clone()].concat()).unwrap();
        std::fs::write(dir.path().join("secret.bin"), [0u8; 64]).unwrap();

        let secret = dir.path().join("secret.bin").display().to_string();
        let mut proto = external("m.data", Some(4), Some(8));
        assert_eq!(inline_external_data(&mut proto, &model).unwrap(), 1);
        let w = &proto.graph.as_ref().unwrap().initializer[0];
        assert_eq!(
            (w.raw_data.as_slice(), w.data_location, w.external_data.len()),
            (data.as_slice(), Some(0), 0)
        );
        // Without a length: to the end of the file.
        let mut proto = external("./m.data", Some(4), None);
        inline_external_data(&mut proto, &model).unwrap();
        assert_eq!(proto.graph.unwrap().initializer[0].raw_data, data);

        std::os::unix::fs::symlink(dir.path().join("secret.bin"), models.join("link.bin")).unwrap();
        for (location, offset, length, why) in [
            ("../secret.bin", None, None, "not a relative path inside"),
            (secret.as_str(), None, None, "not a relative path inside"),
            ("missing.data", None, None, "missing.data"),
            ("m.data", Some(8), Some(8), "past the end"),
            ("m.data", Some(u64::MAX), Some(2), "past the end"),
            ("link.bin", None, None, "outside the model's folder"),
        ] {
            let err = inline_external_data(&mut external(location, offset, length), &model)
                .unwrap_err()
                .to_string();
            assert!(
                err.contains("m.onnx") && err.contains("\"w\"") && err.contains(why),
                "{location}: {err}"
            );
        }
    }
}
