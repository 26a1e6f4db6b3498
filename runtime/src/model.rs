//! Reading an ONNX file into a checked, prepared protobuf: the first step of every command.
//!
//! Loading validates what the session relies on (a graph, one image input 1x3xHxW, an output)
//! and runs the graph-preparation pass, so foreign exports and our own graphs arrive in the same
//! form. Errors name the file.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use prost::Message;
use tract_onnx::pb::{tensor_shape_proto::dimension, type_proto, ModelProto, ValueInfoProto};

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
    let Some(type_proto::Value::TensorType(t)) = v.r#type.as_ref()?.value.as_ref() else { return None };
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

/// Reads, decodes, validates and prepares the ONNX file at `path`.
pub fn load_model(path: &Path) -> Result<LoadedModel> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    load_model_bytes(path, &bytes)
}

pub fn load_model_bytes(path: &Path, bytes: &[u8]) -> Result<LoadedModel> {
    let invalid = |reason: String| Error::InvalidModel { path: path.to_path_buf(), reason };
    if bytes.is_empty() {
        return Err(invalid("the file is empty".into()));
    }
    let mut proto = ModelProto::decode(bytes)
        .map_err(|e| invalid(format!("protobuf decoding failed ({e}); the file is truncated or not ONNX")))?;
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
    let initializers: std::collections::HashSet<&str> = graph.initializer.iter().map(|t| t.name.as_str()).collect();
    let inputs: Vec<&ValueInfoProto> = graph.input.iter().filter(|i| !initializers.contains(i.name.as_str())).collect();
    let [input] = inputs[..] else {
        return Err(unsupported(format!("expected one image input, found {}", inputs.len())));
    };
    let input_dims = dims_of(input).ok_or_else(|| unsupported(format!("input {:?} has no tensor shape", input.name)))?;
    // At most a few dimensions in messages: a hostile file can declare a million.
    let shape_text = || {
        let shown: Vec<String> = input_dims.iter().take(6).map(|d| d.to_string()).collect();
        let more = input_dims.len().saturating_sub(shown.len());
        if more > 0 { format!("{}x... ({} dimensions)", shown.join("x"), input_dims.len()) } else { shown.join("x") }
    };
    if input_dims.len() != 4 {
        return Err(unsupported(format!("input {:?} is {}, expected 1x3xHxW", input.name, shape_text())));
    }
    if matches!(input_dims[0], Dim::Fixed(n) if n != 1) || input_dims[1] != Dim::Fixed(3) {
        return Err(unsupported(format!("input {:?} is {}, expected 1x3xHxW", input.name, shape_text())));
    }
    if input_dims.contains(&Dim::Fixed(0)) {
        return Err(unsupported(format!("input {:?} is {}: a dimension is zero (or negative)", input.name, shape_text())));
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
        file_bytes: bytes.len() as u64,
    })
}

impl LoadedModel {
    /// Per-channel (mean, std) from edge-depth's metadata; identity for foreign models.
    pub fn normalisation(&self) -> Result<([f32; 3], [f32; 3])> {
        let parse = |key: &str, default: [f32; 3]| -> Result<[f32; 3]> {
            let Some(text) = self.metadata.get(key) else { return Ok(default) };
            let vals: Vec<f32> = text.split(',').map(|s| s.trim().parse::<f32>()).collect::<std::result::Result<_, _>>().map_err(|_| {
                Error::InvalidModel { path: self.path.clone(), reason: format!("metadata {key}={text:?} is not three numbers") }
            })?;
            <[f32; 3]>::try_from(vals).map_err(|_| Error::InvalidModel {
                path: self.path.clone(),
                reason: format!("metadata {key}={text:?} is not three numbers"),
            })
        };
        let mean = parse("edge_depth.mean", [0.0; 3])?;
        let std = parse("edge_depth.std", [1.0; 3])?;
        if std.iter().any(|&s| s == 0.0 || !s.is_finite()) {
            return Err(Error::InvalidModel { path: self.path.clone(), reason: format!("metadata std {std:?} has a zero") });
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
        self.path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "model".into())
    }
}
