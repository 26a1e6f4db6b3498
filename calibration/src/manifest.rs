//! The calibration manifest: everything needed to know, later, what a quantized model was made
//! from and how — the source model's hash, the calibration files and their hashes, the method,
//! every tensor's measured range and chosen scale, and which nodes stayed float.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};

use crate::plan::Exclusion;
use crate::{Error, Result};

pub const FORMAT: &str = "edge-depth-calibration/1";

pub fn sha256_hex(bytes: &[u8]) -> String {
    let d = Sha256::digest(bytes);
    d.iter().map(|b| format!("{b:02x}")).collect()
}

pub fn sha256_file(path: &Path) -> Result<String> {
    let bytes = std::fs::read(path).map_err(|e| Error::Io { path: path.into(), source: e })?;
    Ok(sha256_hex(&bytes))
}

#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct FileHash {
    pub path: String,
    pub sha256: String,
}

fn nearest_name() -> String {
    "nearest".into()
}

fn int8_name() -> String {
    "int8".into()
}

#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct TensorRange {
    pub name: String,
    pub min: f32,
    pub max: f32,
    pub abs_max: f32,
    /// The clipping threshold the method chose for the positive side.
    pub threshold: f32,
    /// "int8" (range [-threshold, threshold], zero point 0) or "uint8" (range [low, threshold]).
    #[serde(default = "int8_name")]
    pub dtype: String,
    /// The lowest value the codes reach (-threshold for int8).
    #[serde(default)]
    pub low: Option<f32>,
    pub scale: f32,
    pub zero_point: i32,
    /// Why the range was not chosen by the manifest's method, when it was not.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub note: Option<String>,
    /// Values seen over all calibration frames.
    pub count: u64,
}

/// One activation tensor quantized to 16-bit codes.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct WideActivation {
    pub tensor: String,
    pub nodes: Vec<String>,
}

#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct Manifest {
    pub format: String,
    pub producer: String,
    pub method: String,
    pub percentile: Option<f64>,
    pub source_model: FileHash,
    pub quantized_model: FileHash,
    pub input_size: (usize, usize),
    pub calibration_frames: Vec<FileHash>,
    pub activation_scheme: String,
    pub weight_scheme: String,
    /// Convolutions whose bias absorbed their mean quantization error (see `bias`).
    #[serde(default)]
    pub bias_corrected_nodes: Vec<String>,
    /// Convolution pairs whose channel ranges were equalised before the ranges were measured
    /// (see `equalize`): the quantized file's weights are the rewritten ones.
    #[serde(default)]
    pub equalized: Vec<crate::equalize::Equalized>,
    /// Activations with 16-bit codes and the quantized nodes reading them (`crate::wide`).
    #[serde(default)]
    pub wide_activations: Vec<WideActivation>,
    /// Convolutions with 16-bit weights (two int8 planes on the kernels; `--max-drift`).
    #[serde(default)]
    pub wide_weight_nodes: Vec<String>,
    /// Products with 6-bit weights (int8 codes within +-32; `--weight-bits 6`): AVX2's faster
    /// exact step, a quarter of the weight resolution.
    #[serde(default)]
    pub six_bit_weight_nodes: Vec<String>,
    /// With 6-bit weights: the products kept at 8 bits because their 6-bit output error was
    /// above `six_bit_max_error` of their output energy (GPTQ rounding measures it).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub eight_bit_by_error: Vec<String>,
    /// How the weight codes were chosen: "nearest", or "gptq" (by each layer's output error on
    /// the calibration frames; `rounded_weights` per layer).
    #[serde(default = "nearest_name")]
    pub weight_rounding: String,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub rounded_weights: Vec<crate::gptq::LayerRounding>,
    pub quantized_nodes: Vec<String>,
    pub excluded_nodes: Vec<Exclusion>,
    pub float_ops: BTreeMap<String, usize>,
    pub tensors: Vec<TensorRange>,
    /// The `--max-drift` scan, when one ran.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sensitivity: Option<crate::sensitivity::SensitivityReport>,
}

impl Manifest {
    /// Where the manifest of `model` lives: beside it, `<model>.manifest.json`.
    pub fn path_for(model: &Path) -> PathBuf {
        let mut s = model.as_os_str().to_owned();
        s.push(".manifest.json");
        PathBuf::from(s)
    }

    pub fn read(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|e| Error::Io { path: path.into(), source: e })?;
        serde_json::from_slice(&bytes).map_err(|e| Error::ManifestMismatch {
            manifest: path.into(),
            reason: format!("not a calibration manifest: {e}"),
        })
    }

    /// Checks that `model_bytes` is the quantized model this manifest describes.
    pub fn verify(&self, manifest_path: &Path, model_bytes: &[u8]) -> Result<()> {
        if self.format != FORMAT {
            return Err(Error::ManifestMismatch {
                manifest: manifest_path.into(),
                reason: format!("format {:?}, expected {FORMAT:?}", self.format),
            });
        }
        let h = sha256_hex(model_bytes);
        if h != self.quantized_model.sha256 {
            return Err(Error::ManifestMismatch {
                manifest: manifest_path.into(),
                reason: format!(
                    "the model's sha256 is {h}, the manifest records {} for {}",
                    self.quantized_model.sha256, self.quantized_model.path
                ),
            });
        }
        Ok(())
    }
}
